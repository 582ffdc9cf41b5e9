//! The `demo` command (one grasp, every frame shown and written) and the
//! `servo-eval` command (many grasps over the four categories, the servo's
//! success statistics of docs/evaluation.md, with plots).

use std::fmt::Write as _;
use std::path::Path;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use phytac_image::plot::{LinePlot, Series};
use phytac_proto::v1::{self as pb, phytac_client::PhytacClient};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tonic::transport::Channel;

use crate::episode::{run_episode, EpisodeConfig, EpisodeResult, GoalSource};
use crate::sim::objects::{library, Category};
use crate::sim::trial::Scene;

fn mode_name(m: pb::ServoMode) -> &'static str {
    match m {
        pb::ServoMode::Servo => "SERVO",
        pb::ServoMode::Hold => "HOLD",
        pb::ServoMode::Abort => "ABORT",
        pb::ServoMode::Tighten => "TIGHTEN",
        pb::ServoMode::Skipped => "SKIPPED",
        pb::ServoMode::Relax => "RELAX",
        pb::ServoMode::Unspecified => "?",
    }
}

fn write(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))
}

fn d_series(label: String, r: &EpisodeResult) -> Series {
    Series {
        label,
        points: r.frames.iter().map(|f| (f.step as f64, f.error)).collect(),
    }
}

/// One grasp of `object` (a library name), printed frame by frame, its
/// frames, goal and D plot written to `out`.
pub async fn demo(
    client: &mut PhytacClient<Channel>,
    object: &str,
    seed: u64,
    cfg: EpisodeConfig,
    out: &Path,
) -> anyhow::Result<EpisodeResult> {
    let spec = library()
        .into_iter()
        .find(|o| o.name == object)
        .with_context(|| {
            format!(
                "no object {object:?} in the library; objects: {}",
                library()
                    .iter()
                    .map(|o| o.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        })?;
    let scene = Scene::new(spec)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let cfg = EpisodeConfig {
        record_frames: true,
        ..cfg
    };
    let r = run_episode(client, &scene, &cfg, &mut rng, seed).await?;
    println!(
        "{} ({}, {:.1} g, {}): candidate {} ranked first (lever arm {:.1} mm); first contact after {} frames; goal in {:.0} ms",
        r.object, r.category, scene.spec.mass_g, scene.spec.material, r.chosen, r.lever_arm_mm, r.approach_frames, r.goal_ms
    );
    println!(
        "{:>5} {:>8} {:>9} {:>8} {:>8} {:>9}  mode",
        "step", "D", "Δu (mm)", "F (N)", "F̂ (N)", "u_f (mm)"
    );
    for f in &r.frames {
        println!(
            "{:>5} {:>8.3} {:>9.3} {:>8.3} {:>8.3} {:>9.2}  {}",
            f.step,
            f.error,
            f.delta_u_mm,
            f.force_n,
            f.estimated_force_n,
            f.feedback_mm,
            mode_name(f.mode)
        );
    }
    if !r.preload.is_empty() {
        let raised: Vec<String> = r
            .preload
            .iter()
            .enumerate()
            .filter(|(_, a)| a.mode == pb::ServoMode::Tighten)
            .map(|(k, a)| {
                format!(
                    "raised at preload frame {} by {:.3} mm: {}",
                    k + 1,
                    -a.delta_u_mm,
                    a.reason
                )
            })
            .collect();
        println!(
            "preload: {} frames, the arm still; {}",
            r.preload.len(),
            if raised.is_empty() {
                "no raise".to_string()
            } else {
                raised.join("; ")
            }
        );
    }
    if !r.lift.is_empty() {
        println!(
            "lift: {:>4} {:>8} {:>8} {:>9} {:>9} {:>7} {:>6}  answer",
            "frame", "a (m/s²)", "load (N)", "shift (mm)", "slide (mm)", "stick", "F (N)"
        );
        for (k, (f, mode)) in r.lift.iter().enumerate() {
            println!(
                "      {:>4} {:>8.2} {:>8.3} {:>9.3} {:>9.3} {:>6.0}% {:>6.3}  {}{}",
                k + 1,
                f.accel,
                f.load_n,
                f.shift_mm,
                f.slide_mm,
                100.0 * f.stick_fraction,
                f.force_n,
                mode.as_ref().map_or("—", |m| mode_name(m.mode)),
                if f.dropped { " (dropped)" } else { "" }
            );
        }
        let mut tightened = false;
        let mut relaxed = Vec::new();
        for (k, (_, answer)) in r.lift.iter().enumerate() {
            let Some(a) = answer.as_ref() else { continue };
            let line = format!(
                "at lift frame {} by {:.3} mm: {}",
                k + 1,
                a.delta_u_mm.abs(),
                a.reason
            );
            match a.mode {
                pb::ServoMode::Tighten => {
                    println!("tightened {line}");
                    tightened = true;
                }
                pb::ServoMode::Relax => relaxed.push(format!("relaxed {line}")),
                _ => {}
            }
        }
        if !tightened {
            println!("no tightening in the lift");
        }
        for line in relaxed {
            println!("{line}");
        }
    }
    println!(
        "before the lift {:.3} N = {:.2}·F_slip; after it {:.3} N = {:.2}·F_slip (F_slip {:.3} N under the lift's peak); HOLD after {}; ended {}{}",
        r.hold_force_n,
        r.hold_force_n / r.slip_force_n,
        r.final_force_n,
        r.force_ratio(),
        r.slip_force_n,
        r.frames_to_hold
            .map_or("never".into(), |n| format!("{n} frames")),
        mode_name(r.end_mode),
        if r.reason.is_empty() {
            String::new()
        } else {
            format!(" ({})", r.reason)
        }
    );
    println!(
        "outcome: lifted {}, stable {}, force-optimal (FOSG) {}",
        r.outcome.success, r.outcome.stable, r.outcome.force_optimal
    );
    let frames_dir = out.join("frames");
    std::fs::create_dir_all(&frames_dir)
        .with_context(|| format!("creating {}", frames_dir.display()))?;
    for (name, img) in ["first_contact", "goal", "final"].iter().zip(&r.images) {
        write(&out.join(format!("{name}.png")), &img.to_png()?)?;
    }
    for (f, img) in r.frames.iter().zip(&r.frame_images) {
        write(&frames_dir.join(format!("{}.png", f.step)), &img.to_png()?)?;
    }
    let plot = LinePlot {
        title: format!("{}: D over the grasp", r.object),
        x_label: "servo frame (40 Hz)".into(),
        y_label: "D = ‖e‖₂".into(),
        series: vec![d_series("D".into(), &r)],
        hlines: vec![(0.15, "δ_in = 0.15".into())],
    };
    write(&out.join("d_curve.svg"), plot.to_svg().as_bytes())?;
    let mut csv = String::from(
        "step,d,e_force,e_area,e_indentation,delta_u_mm,force_n,estimated_force_n,feedback_mm,mode\n",
    );
    for f in &r.frames {
        let e = |k: usize| f.error_vector.get(k).copied().unwrap_or(f64::NAN);
        let _ = writeln!(
            csv,
            "{},{},{},{},{},{},{},{},{},{}",
            f.step,
            f.error,
            e(0),
            e(1),
            e(2),
            f.delta_u_mm,
            f.force_n,
            f.estimated_force_n,
            f.feedback_mm,
            mode_name(f.mode)
        );
    }
    write(&out.join("servo.csv"), csv.as_bytes())?;
    println!(
        "wrote {} frames, first_contact.png, goal.png, final.png, servo.csv and d_curve.svg to {}",
        r.frame_images.len(),
        out.display()
    );
    Ok(r)
}

/// Aggregates of a set of grasps.
#[derive(Debug, Clone, Default)]
pub struct EvalSummary {
    /// Grasps.
    pub grasps: usize,
    /// HOLD reached within the frame budget.
    pub held: usize,
    /// Median frames to HOLD over the grasps that held.
    pub median_frames_to_hold: Option<f64>,
    /// Final force within [1.0, 1.3]·F_slip.
    pub in_band: usize,
    /// Median F_final / F_slip.
    pub median_force_ratio: f64,
    /// Lifted (SuG), stable (StG), force-optimal (FOSG).
    pub success: usize,
    /// StG.
    pub stable: usize,
    /// FOSG.
    pub force_optimal: usize,
    /// ABORTs.
    pub aborts: usize,
    /// Tightenings in all.
    pub tightenings: u32,
    /// Grasps tightened whose lift would have held without it.
    pub false_tightenings: usize,
    /// Grasps that reached the object's damage force.
    pub damaged: usize,
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    })
}

/// Counts and medians over `results`.
pub fn summarize(results: &[&EpisodeResult]) -> EvalSummary {
    EvalSummary {
        grasps: results.len(),
        held: results
            .iter()
            .filter(|r| r.frames_to_hold.is_some())
            .count(),
        median_frames_to_hold: median(
            results
                .iter()
                .filter_map(|r| r.frames_to_hold.map(f64::from))
                .collect(),
        ),
        in_band: results.iter().filter(|r| r.force_in_band()).count(),
        median_force_ratio: median(results.iter().map(|r| r.force_ratio()).collect())
            .unwrap_or(f64::NAN),
        success: results.iter().filter(|r| r.outcome.success).count(),
        stable: results.iter().filter(|r| r.outcome.stable).count(),
        force_optimal: results.iter().filter(|r| r.outcome.force_optimal).count(),
        aborts: results
            .iter()
            .filter(|r| r.end_mode == pb::ServoMode::Abort)
            .count(),
        tightenings: results.iter().map(|r| r.tightenings).sum(),
        false_tightenings: results
            .iter()
            .filter(|r| r.would_have_held == Some(true))
            .count(),
        damaged: results.iter().filter(|r| r.damaged).count(),
    }
}

fn pct(n: usize, d: usize) -> String {
    format!("{:.0} %", 100.0 * n as f64 / d.max(1) as f64)
}

/// The summary table, one row per category and one for all.
pub fn summary_table(results: &[EpisodeResult]) -> String {
    let mut md = String::from(
        "| category | grasps | HOLD ≤ 80 frames | median frames to HOLD | F in [1.0, 1.3]·F_slip | median F/F_slip | SuG | StG | FOSG | damaged | ABORT | tightenings per grasp | false tightenings |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    let rows = Category::ALL
        .iter()
        .map(|c| c.folder())
        .chain(std::iter::once("all"));
    for cat in rows {
        let sel: Vec<&EpisodeResult> = results
            .iter()
            .filter(|r| cat == "all" || r.category == cat)
            .collect();
        if sel.is_empty() {
            continue;
        }
        let s = summarize(&sel);
        let _ = writeln!(
            md,
            "| {cat} | {} | {} | {} | {} | {:.2} | {} | {} | {} | {} | {} | {:.2} | {} |",
            s.grasps,
            pct(s.held, s.grasps),
            s.median_frames_to_hold
                .map_or("—".into(), |m| format!("{m:.0}")),
            pct(s.in_band, s.grasps),
            s.median_force_ratio,
            pct(s.success, s.grasps),
            pct(s.stable, s.grasps),
            pct(s.force_optimal, s.grasps),
            s.damaged,
            s.aborts,
            f64::from(s.tightenings) / s.grasps.max(1) as f64,
            s.false_tightenings
        );
    }
    md
}

/// `grasps` grasps spread evenly over the four categories (objects in turn
/// within each), each with fresh candidates, friction and lift; prints a
/// summary and writes `servo_eval.md`, `servo_eval.json` and D curves to
/// `out`.
pub async fn servo_eval(
    client: &mut PhytacClient<Channel>,
    grasps: usize,
    seed: u64,
    cfg: EpisodeConfig,
    out: &Path,
) -> anyhow::Result<Vec<EpisodeResult>> {
    let lib = library();
    let mut by_cat: Vec<Vec<Scene>> = Vec::new();
    for c in Category::ALL {
        let scenes = lib
            .iter()
            .filter(|o| o.category == c)
            .map(|o| Scene::new(o.clone()))
            .collect::<Result<Vec<_>, _>>()?;
        by_cat.push(scenes);
    }
    let pb = ProgressBar::new(grasps as u64);
    pb.set_style(
        ProgressStyle::with_template("{msg:>24} [{bar:30}] {pos}/{len} {elapsed_precise}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut results = Vec::with_capacity(grasps);
    let mut failures = Vec::new();
    for i in 0..grasps {
        let scenes = &by_cat[i % by_cat.len()];
        let scene = &scenes[(i / by_cat.len()) % scenes.len()];
        pb.set_message(scene.spec.name.clone());
        let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_mul(1_000_003) ^ i as u64);
        match run_episode(client, scene, &cfg, &mut rng, seed ^ (i as u64) << 16).await {
            Ok(r) => results.push(r),
            Err(e) => failures.push(format!("{}: {e:#}", scene.spec.name)),
        }
        pb.inc(1);
    }
    pb.finish_and_clear();
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let goal = match (&cfg.goal, cfg.goal_samples) {
        (GoalSource::Predicted, None) => {
            "predicted by PredictTactileGoal, the server's default draws".to_string()
        }
        (GoalSource::Predicted, Some(k)) => {
            format!("predicted by PredictTactileGoal, the mean of {k} draws")
        }
        (GoalSource::Oracle, _) => "the simulator's true frame at 1.1·F_slip (oracle)".into(),
        (GoalSource::OracleThroughVae(_), _) => {
            "the simulator's true frame at 1.1·F_slip through the goal model's VAE".into()
        }
    };
    let refresh = match cfg.refresh_goal_below {
        Some(d) => format!(", predicted again from the servo's frame once D ≤ {d}"),
        None => String::new(),
    };
    let steps = cfg
        .ddim_steps
        .map_or_else(|| "the server's default".to_string(), |n| n.to_string());
    let lift = match cfg.lift_policy {
        pb::LiftPolicy::Blind => "blind (the paper's)".to_string(),
        _ => format!(
            "slip-aware, anticipatory margin {} raised {}, slip tightening {}",
            cfg.lift_margin
                .map_or_else(|| "the server's default".to_string(), |m| format!("{m}")),
            if cfg.preload_frames > 0 {
                format!("over {} PRELOAD frames before the lift", cfg.preload_frames)
            } else {
                "at the lift's first frame".to_string()
            },
            cfg.tighten_ratio
                .map_or_else(|| "the server's default".to_string(), |m| format!("{m}")),
        ),
    };
    let lift = match cfg.known_damage_share {
        Some(share) => format!("{lift}, force limit {share}·the object's damage force"),
        None => lift,
    };
    let mut md = format!(
        "# Servo evaluation\n\n{} grasps ({} failed to run), goal {goal}{refresh}, {steps} DDIM steps, lift {lift}, seed {seed}; sensor {}×{}.\n\n",
        results.len(),
        failures.len(),
        cfg.sensor.width,
        cfg.sensor.height
    );
    md += &summary_table(&results);
    for f in &failures {
        let _ = writeln!(md, "\n- not run: {f}");
    }
    md += "\n![D curves](d_curves.svg)\n";
    print!("{md}");
    write(&out.join("servo_eval.md"), md.as_bytes())?;
    let plot = LinePlot {
        title: format!("D over the grasp, first grasp of each category (goal {goal})"),
        x_label: "servo frame (40 Hz)".into(),
        y_label: "D = ‖e‖₂".into(),
        series: Category::ALL
            .iter()
            .filter_map(|c| results.iter().find(|r| r.category == c.folder()))
            .map(|r| d_series(format!("{} ({})", r.object, r.category), r))
            .collect(),
        hlines: vec![(0.15, "δ_in = 0.15".into())],
    };
    write(&out.join("d_curves.svg"), plot.to_svg().as_bytes())?;
    let json: Vec<serde_json::Value> = results
        .iter()
        .map(|r| {
            serde_json::json!({
                "object": r.object,
                "category": r.category,
                "lever_arm_mm": r.lever_arm_mm,
                "slip_force_n": r.slip_force_n,
                "final_force_n": r.final_force_n,
                "force_ratio": r.force_ratio(),
                "frames_to_hold": r.frames_to_hold,
                "end_mode": mode_name(r.end_mode),
                "reason": r.reason,
                "success": r.outcome.success,
                "stable": r.outcome.stable,
                "force_optimal": r.outcome.force_optimal,
                "goal_ms": r.goal_ms,
                "d": r.frames.iter().map(|f| f.error).collect::<Vec<_>>(),
                "force_n": r.frames.iter().map(|f| f.force_n).collect::<Vec<_>>(),
                "estimated_force_n": r.frames.iter().map(|f| f.estimated_force_n).collect::<Vec<_>>(),
                "error_vector": r.frames.iter().map(|f| &f.error_vector).collect::<Vec<_>>(),
                "delta_u_mm": r.frames.iter().map(|f| f.delta_u_mm).collect::<Vec<_>>(),
                "feedback_mm": r.frames.iter().map(|f| f.feedback_mm).collect::<Vec<_>>(),
                "hold_force_n": r.hold_force_n,
                "tightenings": r.tightenings,
                "would_have_held": r.would_have_held,
                "damaged": r.damaged,
                "preload": r.preload.iter().map(|a| serde_json::json!({
                    "mode": mode_name(a.mode),
                    "reason": a.reason,
                    "delta_u_mm": a.delta_u_mm,
                })).collect::<Vec<_>>(),
                "lift": r.lift.iter().map(|(f, a)| serde_json::json!({
                    "accel": f.accel,
                    "load_n": f.load_n,
                    "force_n": f.force_n,
                    "shift_mm": f.shift_mm,
                    "slide_mm": f.slide_mm,
                    "twist_deg": f.twist_deg,
                    "stick": f.stick_fraction,
                    "dropped": f.dropped,
                    "mode": a.as_ref().map(|a| mode_name(a.mode)),
                    "reason": a.as_ref().map(|a| a.reason.clone()),
                    "delta_u_mm": a.as_ref().map(|a| a.delta_u_mm),
                    "seen_shift_mm": a.as_ref().and_then(|a| a.slip.as_ref()).map(|s| s.shift_x_mm.hypot(s.shift_y_mm)),
                    "seen_unexplained_mm": a.as_ref().and_then(|a| a.slip.as_ref()).map(|s| s.unexplained_mm),
                    "seen_compliance": a.as_ref().and_then(|a| a.slip.as_ref()).map(|s| s.compliance_ratio),
                    "seen_twist_deg": a.as_ref().and_then(|a| a.slip.as_ref()).map(|s| s.twist_deg),
                })).collect::<Vec<_>>(),
            })
        })
        .collect();
    write(
        &out.join("servo_eval.json"),
        serde_json::to_string_pretty(&json)?.as_bytes(),
    )?;
    println!(
        "wrote servo_eval.md, servo_eval.json and d_curves.svg to {}",
        out.display()
    );
    Ok(results)
}

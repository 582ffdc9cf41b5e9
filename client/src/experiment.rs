//! The grasp experiment (docs/grasp_experiment.md): the paper's comparison
//! of grasping methods over the four object categories, on the same trials
//! for every method (object, candidate poses, friction, lift, sensor
//! noise), judged by the simulator: SuG, StG, FOSG, the final force over
//! F_slip, damage, tightenings. And what the ranking is worth: how often
//! the best W_p is not the planner's best S, for 1 to 8 candidates.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use phytac_image::bars::{BarChart, BarGroup};
use phytac_proto::v1::{self as pb, phytac_client::PhytacClient};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tonic::transport::Channel;

use crate::demo::{summarize, EvalSummary};
use crate::episode::{
    draw_candidates, run_baseline, run_episode, Baseline, EpisodeConfig, EpisodeResult, GoalSource,
};
use crate::sim::grasp_physics::slip_force;
use crate::sim::objects::{library, Category};
use crate::sim::trial::{draw_trial, Scene};

/// One grasping method of the experiment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Method {
    /// (a) The planner's top candidate by S, closed to first contact plus a
    /// fixed squeeze.
    PlannerOnly,
    /// (b) The planner's top candidate by S, closed to one constant force.
    FixedForce,
    /// (c) Phy-Tac as in the paper: W_p ranking, the predicted goal, the
    /// LQR, a blind lift.
    PhyTacBlind,
    /// (d) Phy-Tac with the slip-aware lift: the service's own path.
    PhyTac,
    /// (e) The simulator's true goal with the slip-aware lift.
    OracleSlipAware,
}

impl Method {
    /// All five, in the report's order.
    pub const ALL: [Method; 5] = [
        Method::PlannerOnly,
        Method::FixedForce,
        Method::PhyTacBlind,
        Method::PhyTac,
        Method::OracleSlipAware,
    ];

    /// Short label.
    pub fn label(self) -> &'static str {
        match self {
            Method::PlannerOnly => "(a) planner only",
            Method::FixedForce => "(b) fixed force",
            Method::PhyTacBlind => "(c) Phy-Tac, blind lift",
            Method::PhyTac => "(d) Phy-Tac, slip-aware lift",
            Method::OracleSlipAware => "(e) true goal, slip-aware lift",
        }
    }
}

/// Settings of the experiment.
#[derive(Debug, Clone)]
pub struct ExperimentConfig {
    /// Attempts per category and method.
    pub attempts: usize,
    /// Master seed of the trials.
    pub seed: u64,
    /// The grasp's settings (sensor, gripper, candidates, lift, goal
    /// draws), shared by every method.
    pub episode: EpisodeConfig,
    /// (a)'s squeeze past first contact, mm.
    pub squeeze_mm: f64,
    /// Also run (c) and (d) with δ = 1 (the planner's order).
    pub delta_ablation: bool,
    /// Also run (d) without the lift's anticipatory margin, with it raised
    /// at the lift's first frame instead of in a preload, with it kept
    /// after the acceleration, and with stop 41's 10 % kept.
    pub margin_ablation: bool,
}

/// One method's results.
#[derive(Debug, Clone)]
pub struct MethodRun {
    /// Label (with δ for the ablation).
    pub label: String,
    /// Every attempt that ran.
    pub results: Vec<EpisodeResult>,
    /// Attempts that could not run, and why.
    pub failures: Vec<String>,
}

/// (b)'s force: the 90th percentile of F_slip under the lift over the
/// library, five trials an object drawn apart from the experiment's, so
/// that one constant force holds 90 % of such grasps. O(objects · trials ·
/// contact).
pub fn fixed_force(cfg: &EpisodeConfig, seed: u64) -> anyhow::Result<f64> {
    let mut forces = Vec::new();
    for (i, spec) in library().into_iter().enumerate() {
        let scene = Scene::new(spec)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5EED_F0CE ^ (i as u64) << 20);
        for _ in 0..5 {
            let Some(trial) = draw_trial(&scene, &mut rng) else {
                continue;
            };
            let contact = scene.contact(&trial.actual, &cfg.sensor);
            let load = scene.load(&trial.actual, trial.friction);
            if let Some((_, f)) = slip_force(&contact, &load, trial.lift_accel, 15.0) {
                forces.push(f);
            }
        }
    }
    forces.sort_by(f64::total_cmp);
    let k = ((forces.len() as f64 * 0.9).ceil() as usize).clamp(1, forces.len().max(1)) - 1;
    forces
        .get(k)
        .copied()
        .context("no trial of the library holds")
}

/// Runs every method on the same `attempts` × 4 trials, writes the report
/// (markdown, JSON, PNG bar charts) to `out`, and returns the runs.
pub async fn run_experiment(
    client: &mut PhytacClient<Channel>,
    cfg: &ExperimentConfig,
    out: &Path,
) -> anyhow::Result<Vec<MethodRun>> {
    let lib = library();
    let mut by_cat: Vec<Vec<Scene>> = Vec::new();
    for c in Category::ALL {
        by_cat.push(
            lib.iter()
                .filter(|o| o.category == c)
                .map(|o| Scene::new(o.clone()))
                .collect::<Result<Vec<_>, _>>()?,
        );
    }
    let force_n = fixed_force(&cfg.episode, cfg.seed)?;
    let mut plan: Vec<(String, Option<Baseline>, EpisodeConfig)> = Vec::new();
    for m in Method::ALL {
        let base = cfg.episode.clone();
        let (baseline, episode) = match m {
            Method::PlannerOnly => (
                Some(Baseline::PlannerOnly {
                    squeeze_mm: cfg.squeeze_mm,
                }),
                base,
            ),
            Method::FixedForce => (Some(Baseline::FixedForce { force_n }), base),
            Method::PhyTacBlind => (
                None,
                EpisodeConfig {
                    lift_policy: pb::LiftPolicy::Blind,
                    // The paper's lift follows HOLD at once.
                    preload_frames: 0,
                    ..base
                },
            ),
            Method::PhyTac => (None, base),
            Method::OracleSlipAware => (
                None,
                EpisodeConfig {
                    goal: GoalSource::Oracle,
                    ..base
                },
            ),
        };
        plan.push((m.label().to_string(), baseline, episode));
    }
    if cfg.margin_ablation {
        plan.push((
            format!("{}, no margin", Method::PhyTac.label()),
            None,
            EpisodeConfig {
                lift_margin: Some(0.0),
                ..cfg.episode.clone()
            },
        ));
        plan.push((
            format!(
                "{}, raised at the lift's first frame",
                Method::PhyTac.label()
            ),
            None,
            EpisodeConfig {
                preload_frames: 0,
                ..cfg.episode.clone()
            },
        ));
        plan.push((
            format!(
                "{}, raise kept after the acceleration",
                Method::PhyTac.label()
            ),
            None,
            EpisodeConfig {
                lift_margin_kept: Some(1.0),
                ..cfg.episode.clone()
            },
        ));
        plan.push((
            format!("{}, 10 % raise kept (stop 41's)", Method::PhyTac.label()),
            None,
            EpisodeConfig {
                lift_margin: Some(0.1),
                lift_margin_kept: Some(1.0),
                ..cfg.episode.clone()
            },
        ));
    }
    if cfg.delta_ablation {
        for m in [Method::PhyTacBlind, Method::PhyTac] {
            let (_, _, episode) = plan
                .iter()
                .find(|p| p.0 == m.label())
                .cloned()
                .context("method missing")?;
            plan.push((
                format!("{}, δ = 1", m.label()),
                None,
                EpisodeConfig {
                    rank_delta: Some(1.0),
                    ..episode
                },
            ));
        }
    }
    let total = (plan.len() * cfg.attempts * by_cat.len()) as u64;
    let pb = ProgressBar::new(total);
    pb.set_style(
        ProgressStyle::with_template(
            "{msg:>40} [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut runs = Vec::new();
    for (label, baseline, episode) in &plan {
        let mut run = MethodRun {
            label: label.clone(),
            results: Vec::new(),
            failures: Vec::new(),
        };
        for i in 0..cfg.attempts * by_cat.len() {
            let scenes = &by_cat[i % by_cat.len()];
            let scene = &scenes[(i / by_cat.len()) % scenes.len()];
            pb.set_message(format!("{label}: {}", scene.spec.name));
            let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed.wrapping_mul(1_000_003) ^ i as u64);
            let seed = cfg.seed ^ (i as u64) << 16;
            let r = match baseline {
                Some(b) => run_baseline(scene, episode, &mut rng, seed, *b).await,
                None => run_episode(client, scene, episode, &mut rng, seed).await,
            };
            match r {
                Ok(r) => run.results.push(r),
                Err(e) => run.failures.push(format!("{}: {e:#}", scene.spec.name)),
            }
            pb.inc(1);
        }
        runs.push(run);
    }
    pb.finish_and_clear();
    let ranking = ranking_worth(client, cfg, &by_cat).await?;
    write_report(cfg, force_n, &runs, &ranking, out)?;
    Ok(runs)
}

/// The share of trials, per category, whose best W_p is not the planner's
/// best S, for 1..=8 candidates: `shares[n - 1][category]`, the last
/// column over all categories.
pub struct RankingWorth {
    /// Shares, in [0, 1].
    pub shares: Vec<Vec<f64>>,
    /// Trials per category.
    pub trials: usize,
}

async fn ranking_worth(
    client: &mut PhytacClient<Channel>,
    cfg: &ExperimentConfig,
    by_cat: &[Vec<Scene>],
) -> anyhow::Result<RankingWorth> {
    let trials = cfg.attempts;
    let mut shares = Vec::new();
    for n in 1..=8usize {
        let mut differ = vec![0usize; by_cat.len() + 1];
        let mut count = vec![0usize; by_cat.len() + 1];
        let episode = EpisodeConfig {
            candidates: n,
            ..cfg.episode.clone()
        };
        for i in 0..trials * by_cat.len() {
            let c = i % by_cat.len();
            let scenes = &by_cat[c];
            let scene = &scenes[(i / by_cat.len()) % scenes.len()];
            let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed.wrapping_mul(7_000_003) ^ i as u64);
            let plans = draw_candidates(scene, &episode, &mut rng)?;
            let best_s = plans
                .iter()
                .enumerate()
                .max_by(|a, b| a.1.planned.score.total_cmp(&b.1.planned.score))
                .map(|(k, _)| k);
            let ranked = client
                .rank_grasps(pb::RankGraspsRequest {
                    object: Some(pb::ObjectGeometry {
                        shape: Some(pb::object_geometry::Shape::Cloud(pb::PointCloud {
                            positions: scene
                                .cloud
                                .points()
                                .iter()
                                .step_by(4)
                                .flat_map(|p| [p.x as f32, p.y as f32, p.z as f32])
                                .collect(),
                            normals: Vec::new(),
                        })),
                    }),
                    candidates: plans
                        .iter()
                        .map(|p| phytac_geometry::wire::grasp_to_pb(&p.planned))
                        .collect(),
                    pad: Some(pb::PadGeometry {
                        width_mm: episode.sensor.pad_width,
                        height_mm: episode.sensor.pad_height,
                    }),
                    ..Default::default()
                })
                .await
                .map_err(|s| anyhow::anyhow!("RankGrasps failed: {}: {}", s.code(), s.message()))?
                .into_inner();
            let best_w = ranked.ranked.first().map(|r| r.candidate_index as usize);
            for k in [c, by_cat.len()] {
                count[k] += 1;
                if best_w != best_s {
                    differ[k] += 1;
                }
            }
        }
        shares.push(
            differ
                .iter()
                .zip(&count)
                .map(|(&d, &n)| d as f64 / n.max(1) as f64)
                .collect(),
        );
    }
    Ok(RankingWorth { shares, trials })
}

/// The count of grasps an outcome rate is made of.
type Rate = fn(&EvalSummary) -> usize;

fn pct(n: usize, d: usize) -> f64 {
    100.0 * n as f64 / d.max(1) as f64
}

fn write_report(
    cfg: &ExperimentConfig,
    force_n: f64,
    runs: &[MethodRun],
    ranking: &RankingWorth,
    out: &Path,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let cats: Vec<&str> = Category::ALL
        .iter()
        .map(|c| c.folder())
        .chain(std::iter::once("all"))
        .collect();
    let mut md = format!(
        "# Grasp experiment\n\nWritten by `phytac-client grasp-experiment` (`--attempts {} --seed {}{}`) on the shipped weights; the simulator judges every grasp (docs/simulator.md, \"The lift, frame by frame\"). Methods: (a) the planner's top candidate by its score S, closed to first contact plus a fixed squeeze, lifted; (b) the same candidate closed to one constant force; (c) Phy-Tac as in the paper: RankGrasps' W_p, the predicted goal, the LQR servo, a blind lift; (d) the service's own path: (c) with a preload (the arm still, the server raises the grip by its lift margin, {:.0} %, held while the arm accelerates and returned after it as far as the load has fallen) and the slip-aware lift (docs/method.md, \"The lift\"); (e) (d) with the simulator's true goal frame instead of the predicted one. Tightenings count the preload's raise.\n\n{} attempts per category and method, seed {}; the same trials (object, candidates, friction, lift, sensor noise) for every method. (b) closes to {force_n:.2} N, the 90th percentile of F_slip under the lift over the library (5 trials an object, drawn apart). (a) squeezes {:.1} mm past first contact. StG: no slide past {:.1} mm and no turn past {:.0}° in the lift; FOSG: StG, undamaged, final force ≤ 1.3·F_slip.\n\n",
        cfg.attempts,
        cfg.seed,
        match (cfg.margin_ablation, cfg.delta_ablation) {
            (true, true) => " --margin-ablation --delta-ablation",
            (true, false) => " --margin-ablation",
            (false, true) => " --delta-ablation",
            (false, false) => "",
        },
        100.0
            * cfg
                .episode
                .lift_margin
                .unwrap_or(phytac_server::servo::slip::SlipConfig::default().lift_margin),
        cfg.attempts,
        cfg.seed,
        cfg.squeeze_mm,
        cfg.episode.lift_physics.stable_slide_mm,
        cfg.episode.lift_physics.stable_twist_deg,
    );
    md += "| method | category | attempts | SuG | StG | FOSG | median F/F_slip | damaged | tightenings per grasp | false tightenings |\n|---|---|---|---|---|---|---|---|---|---|\n";
    // Each method's summary per category (and over all), once.
    let summaries: Vec<Vec<EvalSummary>> = runs
        .iter()
        .map(|run| {
            cats.iter()
                .map(|cat| {
                    let sel: Vec<&EpisodeResult> = run
                        .results
                        .iter()
                        .filter(|r| *cat == "all" || r.category == *cat)
                        .collect();
                    summarize(&sel)
                })
                .collect()
        })
        .collect();
    let mut json = Vec::new();
    for (run, per_cat) in runs.iter().zip(&summaries) {
        for (cat, s) in cats.iter().zip(per_cat) {
            let _ = writeln!(
                md,
                "| {} | {cat} | {} | {:.0} % | {:.0} % | {:.0} % | {:.2} | {} | {:.2} | {} |",
                run.label,
                s.grasps,
                pct(s.success, s.grasps),
                pct(s.stable, s.grasps),
                pct(s.force_optimal, s.grasps),
                s.median_force_ratio,
                s.damaged,
                f64::from(s.tightenings) / s.grasps.max(1) as f64,
                s.false_tightenings,
            );
            json.push(serde_json::json!({
                "method": run.label,
                "category": cat,
                "attempts": s.grasps,
                "sug": pct(s.success, s.grasps),
                "stg": pct(s.stable, s.grasps),
                "fosg": pct(s.force_optimal, s.grasps),
                "median_force_ratio": s.median_force_ratio,
                "damaged": s.damaged,
                "tightenings": s.tightenings,
                "false_tightenings": s.false_tightenings,
            }));
        }
        for f in &run.failures {
            let _ = writeln!(md, "\n- {}: not run: {f}", run.label);
        }
    }
    let rates: [(&str, &str, Rate); 3] = [
        ("SuG", "sug", |s| s.success),
        ("StG", "stg", |s| s.stable),
        ("FOSG", "fosg", |s| s.force_optimal),
    ];
    for (metric, key, count) in rates {
        let chart = BarChart {
            title: format!("{metric} by category and method"),
            y_label: "%".into(),
            y_max: 100.0,
            series: runs.iter().map(|r| r.label.clone()).collect(),
            groups: cats
                .iter()
                .enumerate()
                .map(|(c, cat)| BarGroup {
                    label: (*cat).to_string(),
                    values: summaries
                        .iter()
                        .map(|per_cat| pct(count(&per_cat[c]), per_cat[c].grasps))
                        .collect(),
                })
                .collect(),
        };
        let name = format!("grasp_experiment_{key}.png");
        std::fs::write(out.join(&name), chart.to_image()?.to_png()?)
            .with_context(|| format!("writing {name}"))?;
        let _ = writeln!(md, "\n![{metric}]({name})");
    }
    md += &format!(
        "\n## What the ranking is worth\n\nShare of trials whose best W_p (RankGrasps, default δ) is not the planner's best S, {} trials per category, by the number of candidates N:\n\n| N | {} |\n|---|{}\n",
        ranking.trials,
        cats.join(" | "),
        "---|".repeat(cats.len())
    );
    for (n, row) in ranking.shares.iter().enumerate() {
        let _ = writeln!(
            md,
            "| {} | {} |",
            n + 1,
            row.iter()
                .map(|s| format!("{:.0} %", 100.0 * s))
                .collect::<Vec<_>>()
                .join(" | ")
        );
    }
    print!("{md}");
    std::fs::write(out.join("grasp_experiment.md"), md.as_bytes())
        .context("writing grasp_experiment.md")?;
    std::fs::write(
        out.join("grasp_experiment.json"),
        serde_json::to_string_pretty(&serde_json::json!({
            "fixed_force_n": force_n,
            "rows": json,
            "ranking_shares": ranking.shares,
        }))?,
    )
    .context("writing grasp_experiment.json")?;
    println!(
        "wrote grasp_experiment.md, grasp_experiment.json and grasp_experiment_{{sug,stg,fosg}}.png to {}",
        out.display()
    );
    Ok(())
}

//! `phytac-ldm control`: E_p trained, (A0, B0) identified, monotonicity measured.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::Device;
use phytac_dataset::Dataset;
use phytac_models::control::{
    save_control, save_control_config, ControlModel, CONTROL_CONFIG_FILE,
    CONTROL_TRAINING_RECORD_FILE,
};
use phytac_train::control::{
    encode_all, identify, monotonicity, train_control, ControlTrainOptions, TrackMonotonicity,
    TrackSet, TrainedControl,
};
use phytac_train::record as training_record;

use phytac_image::plot::{LinePlot, Series};
use phytac_models::phy_ldm::PhyLdm;

use crate::common::*;

#[derive(clap::Args)]
pub(crate) struct Args {
    /// Simulated data set root (frames need the simulator's truth).
    #[arg(long)]
    data: PathBuf,
    /// A real data set to measure monotonicity on (not trained on).
    #[arg(long)]
    real: Option<PathBuf>,
    /// Weights folder to write the control files into.
    #[arg(long, default_value = "out/weights")]
    out: PathBuf,
    /// Reports and plots.
    #[arg(long, default_value = "out/control")]
    report: PathBuf,
    #[command(flatten)]
    split: SplitArgs,
    /// Input resolution WIDTHxHEIGHT (the goal model's, so goal images
    /// encode as they are).
    #[arg(long, default_value = "32x56")]
    resolution: String,
    /// Optimiser steps.
    #[arg(long, default_value_t = ControlTrainOptions::default().steps)]
    steps: usize,
    /// Phy-LDM weights whose VAE the goals are decoded by: E_p also
    /// trains on the training frames through it (see
    /// `--decoded-fraction`). Without it, E_p sees raw frames only.
    #[arg(long)]
    goal_model: Option<PathBuf>,
    /// Share of E_p's training frames shown through the goal model's VAE.
    #[arg(long, default_value_t = ControlTrainOptions::default().decoded_fraction)]
    decoded_fraction: f64,
    /// Keep the E_p already in `--out` and its training record; only
    /// identify A0 and B0 again and measure monotonicity (seconds, not
    /// the training's minutes).
    #[arg(long, conflicts_with = "goal_model")]
    identify_only: bool,
}

impl Args {
    pub(crate) fn run(self) -> Result<()> {
        let Args {
            data,
            real,
            out,
            report,
            split: split_args,
            resolution,
            steps,
            goal_model,
            decoded_fraction,
            identify_only,
        } = self;
        control(
            &data,
            real.as_deref(),
            &out,
            &report,
            &split_args,
            &resolution,
            ControlTrainOptions {
                steps,
                decoded_fraction,
                ..Default::default()
            },
            goal_model.as_deref(),
            identify_only,
        )?;
        Ok(())
    }
}

/// Median, and the share at or above 0.9, of the tracks' Spearman values.
pub(crate) fn spearman_summary(v: &[Option<f64>]) -> (Option<f64>, f64, usize) {
    let mut x: Vec<f64> = v.iter().flatten().copied().collect();
    x.sort_by(f64::total_cmp);
    let median = (!x.is_empty()).then(|| x[x.len() / 2]);
    let share = x.iter().filter(|&&r| r >= 0.9).count() as f64 / x.len().max(1) as f64;
    (median, share, x.len())
}

pub(crate) fn monotonicity_table(name: &str, tracks: &[TrackMonotonicity]) -> String {
    let mut md = format!(
        "### {name}\n\n| category | tracks | median ρ(|frame − best|, D) | ρ ≥ 0.9 | median ρ(|F − F_best|, D) |\n|---|---|---|---|---|\n"
    );
    let mut cats: Vec<&str> = tracks.iter().map(|t| t.category.as_str()).collect();
    cats.sort();
    cats.dedup();
    let fmt = |m: Option<f64>| m.map_or("—".into(), |m| format!("{m:.3}"));
    for cat in cats.iter().copied().chain(std::iter::once("all")) {
        let sel: Vec<&TrackMonotonicity> = tracks
            .iter()
            .filter(|t| cat == "all" || t.category == cat)
            .collect();
        let (mf, share, n) =
            spearman_summary(&sel.iter().map(|t| t.spearman_frames).collect::<Vec<_>>());
        let (mforce, _, _) =
            spearman_summary(&sel.iter().map(|t| t.spearman_force).collect::<Vec<_>>());
        md += &format!(
            "| {cat} | {n} | {} | {:.0} % | {} |\n",
            fmt(mf),
            100.0 * share,
            fmt(mforce)
        );
    }
    md
}

pub(crate) fn d_plot(
    title: &str,
    tracks: &[TrackMonotonicity],
    best: impl Fn(&str) -> Option<u32>,
) -> String {
    LinePlot {
        title: title.into(),
        x_label: "frame − best frame".into(),
        y_label: "D = ‖diag(1/S)(E_p(x) − E_p(x_best))‖".into(),
        series: tracks
            .iter()
            .take(8)
            .map(|t| {
                let b = f64::from(best(&t.id).unwrap_or(0));
                Series {
                    label: t.id.rsplit('/').take(3).collect::<Vec<_>>().join("/"),
                    points: t
                        .frames
                        .iter()
                        .zip(&t.d)
                        .map(|(&f, &d)| (f64::from(f) - b, d))
                        .collect(),
                }
            })
            .collect(),
        hlines: vec![(0.15, "δ_in = 0.15".into())],
    }
    .to_svg()
}

/// E_p trained on `train`, half its frames through the goal model's VAE
/// when one is given; prints its final loss.
pub(crate) fn train_encoder(
    train: &TrackSet,
    opts: &ControlTrainOptions,
    goal_model: Option<&Path>,
    w: usize,
    h: usize,
) -> Result<TrainedControl> {
    let decoded = match goal_model {
        Some(dir) => {
            let ldm = PhyLdm::load(dir, &Device::Cpu)?;
            if (ldm.config.image_width, ldm.config.image_height) != (w, h) {
                bail!(
                    "{}: the goal model is {}x{}, E_p's resolution is {w}x{h}",
                    dir.display(),
                    ldm.config.image_width,
                    ldm.config.image_height
                );
            }
            let t = Instant::now();
            let pb = bar("VAE D(E(x))");
            pb.set_length(train.images.len() as u64);
            let mut out = Vec::with_capacity(train.images.len());
            for chunk in train.images.chunks(64) {
                out.extend(ldm.reconstruct(&chunk.iter().collect::<Vec<_>>())?);
                pb.inc(chunk.len() as u64);
            }
            pb.finish();
            println!(
                "{} frames through the VAE of {} in {:.1} s",
                out.len(),
                dir.display(),
                t.elapsed().as_secs_f64()
            );
            Some(out)
        }
        None => None,
    };
    let pb = bar("E_p");
    let trained = train_control(train, decoded.as_deref(), opts, &pb)?;
    pb.finish();
    let losses = &trained.losses;
    println!(
        "E_p: final MSE {:.4} (standardised)",
        losses.iter().rev().take(100).sum::<f64>() / losses.len().clamp(1, 100) as f64,
    );
    Ok(trained)
}

#[allow(clippy::too_many_arguments)]
pub(crate) fn control(
    data: &Path,
    real: Option<&Path>,
    out: &Path,
    report: &Path,
    split_args: &SplitArgs,
    resolution: &str,
    opts: ControlTrainOptions,
    goal_model: Option<&Path>,
    identify_only: bool,
) -> Result<()> {
    let steps = opts.steps;
    let t_all = Instant::now();
    let (w, h) = parse_resolution(resolution)?;
    let ds = Dataset::open(data).with_context(|| format!("opening {}", data.display()))?;
    let sp = split(&ds, split_args)?;
    let t = Instant::now();
    let train = TrackSet::load(&ds, &sp.train, w, h)?;
    println!(
        "{}: {} training tracks, {} frames at {w}x{h}, decoded in {:.1} s",
        data.display(),
        train.tracks.len(),
        train.images.len(),
        t.elapsed().as_secs_f64()
    );
    let (mut model, varmap, mut record) = if identify_only {
        let model = ControlModel::load(out, &Device::Cpu)
            .with_context(|| format!("--identify-only needs E_p in {}", out.display()))?;
        let (ew, eh) = (model.config.image_width, model.config.image_height);
        if (ew, eh) != (w, h) {
            bail!(
                "the E_p in {} reads {ew}x{eh} frames, not the --resolution {w}x{h}",
                out.display()
            );
        }
        println!("E_p of {} kept as it is", out.display());
        let record = training_record::read(out, CONTROL_CONFIG_FILE, CONTROL_TRAINING_RECORD_FILE)?;
        (model, None, record)
    } else {
        let t = train_encoder(&train, &opts, goal_model, w, h)?;
        (t.model, Some(t.varmap), t.record)
    };
    let z = encode_all(&model, &train)?;
    let id = identify(&model, &train, &z)?;
    println!(
        "S_scale {:?}\nA0 = I, B0 from {} transitions: one-step residual {:.4} (A = I, B = 0: {:.4}; A free: {:.4})\nB0 = {:.4}the free fit's A = {:.4}",
        model.config.s_scale,
        id.samples,
        id.residual_rms,
        id.baseline_rms,
        id.free_residual_rms,
        id.b.transpose(),
        id.free_a,
    );
    model.config.a0 = id.a.transpose().as_slice().to_vec();
    model.config.b0 = id.b.as_slice().to_vec();
    std::fs::create_dir_all(report).with_context(|| format!("creating {}", report.display()))?;
    let trained = if identify_only {
        format!(
            "E_p as trained before (`{}`); A0 and B0 identified again on the {} training frames of {} tracks ({}).",
            record["command"].as_str().unwrap_or("unrecorded"),
            train.images.len(),
            train.tracks.len(),
            sp.description,
        )
    } else {
        let decoded_note = match goal_model {
            Some(dir) => format!(
                " A share {} of each batch was shown through the VAE of {} (D(E(x)), the decoder every goal passes), with the frame's own targets.",
                opts.decoded_fraction,
                dir.display()
            ),
            None => String::new(),
        };
        record["goal_model"] = serde_json::json!(goal_model.map(|d| d.display().to_string()));
        format!(
            "Trained on {} frames of {} tracks ({}), {steps} steps in {:.0} s.{decoded_note}",
            train.images.len(),
            train.tracks.len(),
            sp.description,
            t_all.elapsed().as_secs_f64(),
        )
    };
    let mut md = format!(
        "# Control encoder E_p\n\n{trained} One-step fit of e_{{c+1}} = A·e_c + B·Δu_c on {} transitions, with A = I (the plant cannot depend on the goal): residual RMS {:.4} (A = I, B = 0 gives {:.4}; A fitted freely {:.4}, but a free A makes the frames' motion depend on the goal asked, which no gripper can).\n\nSpearman ρ between the distance to the best frame and D (frames from first contact to slip). The simulator's protocol closes past the goal force, settles, lifts, then opens until slip, and its best frame lies in that release: the closing phase passes the same force earlier, so there the distance in frames is not a distance in state and ρ over |F − F_best| is the measure. The real trials close once and reopen around their best frame, so ρ over frames is.\n\n",
        id.samples,
        id.residual_rms,
        id.baseline_rms,
        id.free_residual_rms,
    );
    let mut results = serde_json::Map::new();
    let mut sets: Vec<(String, TrackSet)> = Vec::new();
    for (name, idx) in &sp.tests {
        sets.push((
            format!("sim test ({name})"),
            TrackSet::load(&ds, idx, w, h)?,
        ));
    }
    if let Some(real) = real {
        let rds = Dataset::open(real).with_context(|| format!("opening {}", real.display()))?;
        let all: Vec<usize> = (0..rds.trials.len()).collect();
        sets.push((
            format!("real ({})", real.display()),
            TrackSet::load(&rds, &all, w, h)?,
        ));
    }
    for (k, (name, set)) in sets.iter().enumerate() {
        let z = encode_all(&model, set)?;
        let tracks = monotonicity(&model, set, &z);
        md += &monotonicity_table(name, &tracks);
        md += "\n";
        let (median, share, n) =
            spearman_summary(&tracks.iter().map(|t| t.spearman_frames).collect::<Vec<_>>());
        let (median_force, _, _) =
            spearman_summary(&tracks.iter().map(|t| t.spearman_force).collect::<Vec<_>>());
        println!(
            "{name}: {n} tracks, median Spearman(|frame − best|, D) {median:?}, {:.0} % ≥ 0.9; median Spearman(|F − F_best|, D) {median_force:?}",
            100.0 * share
        );
        results.insert(
            name.clone(),
            serde_json::json!({
                "tracks": n,
                "median_spearman_frames": median,
                "share_spearman_frames_ge_0_9": share,
                "median_spearman_force": median_force,
                "per_track": tracks.iter().map(|t| serde_json::json!({
                    "id": t.id, "spearman_frames": t.spearman_frames, "spearman_force": t.spearman_force,
                })).collect::<Vec<_>>(),
            }),
        );
        let best = |id: &str| set.tracks.iter().find(|t| t.id == id).map(|t| t.best);
        let svg = d_plot(&format!("D toward the best frame: {name}"), &tracks, best);
        let path = report.join(format!("d_curves_{k}.svg"));
        std::fs::write(&path, svg).with_context(|| format!("writing {}", path.display()))?;
        md += &format!(
            "![D curves]({})\n\n",
            path.file_name()
                .map_or_else(String::new, |f| f.to_string_lossy().into_owned())
        );
    }
    record["split"] = serde_json::json!(sp.description);
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    record["identification"] = serde_json::json!({
        "model": "A = I (goal-invariant plant), B by least squares",
        "samples": id.samples,
        "residual_rms": id.residual_rms,
        "baseline_rms": id.baseline_rms,
        "free_fit": {
            "a": id.free_a.transpose().as_slice(),
            "b": id.free_b.as_slice(),
            "residual_rms": id.free_residual_rms,
        },
        "command": command,
    });
    record["monotonicity"] = serde_json::Value::Object(results);
    match varmap {
        Some(varmap) => {
            record["command"] = serde_json::json!(command);
            record["total_seconds"] = serde_json::json!(t_all.elapsed().as_secs_f64());
            save_control(out, &model.config, &varmap)?;
        }
        None => save_control_config(out, &model.config)?,
    }
    training_record::write(out, CONTROL_TRAINING_RECORD_FILE, &record)?;
    let md_path = report.join("control.md");
    std::fs::write(&md_path, &md).with_context(|| format!("writing {}", md_path.display()))?;
    println!(
        "wrote {} and {} in {:.0} s",
        out.join("control.json").display(),
        md_path.display(),
        t_all.elapsed().as_secs_f64()
    );
    Ok(())
}

//! What several commands share: the data-set split, the option enums,
//! progress bars, and evaluating and recording the test sets.

use std::path::Path;

use anyhow::{bail, Context, Result};
use candle_core::Device;
use clap::ValueEnum;
use indicatif::{ProgressBar, ProgressStyle};
use phytac_dataset::Dataset;
use phytac_models::control::ControlModel;

use phytac_models::phy_ldm::{GoalDecode, PhyLdm};
use phytac_train::eval::{
    evaluate, goal_readout, grid_image, markdown, mean_target, readout_markdown, EvalOptions,
    EvalReport, GridRow, ReadoutQuery,
};
use phytac_train::tensors::TensorSet;
use phytac_train::train::TrainReport;

#[derive(Clone, Copy, ValueEnum)]
pub(crate) enum Stage {
    /// The VAE only.
    Vae,
    /// The U-Net on a trained VAE checkpoint.
    Ldm,
    /// VAE, LDM, then evaluation on the test split; writes the weights folder.
    All,
}

#[derive(Clone, Copy, ValueEnum, PartialEq)]
pub(crate) enum PredictionArg {
    /// The velocity v = √ᾱ·ε − √(1−ᾱ)·z0.
    V,
    /// The noise ε.
    Epsilon,
}

/// What the diffusion samples (see `DiffusionTarget`).
#[derive(Clone, Copy, ValueEnum, PartialEq)]
pub(crate) enum TargetArg {
    /// The change from first contact, scale·(z_s − z_in).
    Change,
    /// The goal latent z_s.
    Goal,
}

/// How goal latents become images (see `GoalDecode`).
#[derive(Clone, Copy, ValueEnum, PartialEq)]
pub(crate) enum DecodeArg {
    /// x_c + D(z_s) − D(z_in): only the change from first contact is decoded.
    Residual,
    /// D(z_s).
    Direct,
}

impl From<DecodeArg> for GoalDecode {
    fn from(d: DecodeArg) -> Self {
        match d {
            DecodeArg::Residual => GoalDecode::Residual,
            DecodeArg::Direct => GoalDecode::Direct,
        }
    }
}

#[derive(Clone, Copy, ValueEnum, PartialEq)]
pub(crate) enum SplitKind {
    /// Whole grasps (trials) held out: the paper's protocol.
    Grasp,
    /// Whole objects held out, one per category.
    Object,
    /// Both at once: one per category of objects held out, and a fraction
    /// of the other objects' grasps; evaluated as two test sets.
    Both,
}

#[derive(clap::Args, Clone)]
pub(crate) struct SplitArgs {
    /// How test data is held out.
    #[arg(long, value_enum, default_value = "both")]
    pub(crate) split: SplitKind,
    /// Fraction of grasps held out (grasp split).
    #[arg(long, default_value_t = 0.2)]
    pub(crate) test_fraction: f64,
    /// Seed of the split.
    #[arg(long, default_value_t = 1)]
    pub(crate) split_seed: u64,
    /// Explicit test trials by id (`Category/Object/trial`), overriding
    /// `--split`; everything else trains.
    #[arg(long, value_delimiter = ',')]
    pub(crate) test_trials: Vec<String>,
}

/// One line on a training stage: steps, time, speed and the loss's first
/// and last 100-step means (or that it had no steps to run).
pub(crate) fn training_summary(stage: &str, r: &TrainReport) -> String {
    if r.steps_run == 0 {
        return format!("{stage}: no steps run");
    }
    format!(
        "{stage}: {} steps in {:.0} s, {:.1} samples/s, loss (100-step means) {:.4} → {:.4}",
        r.steps_run, r.seconds, r.samples_per_second, r.first_loss, r.final_loss
    )
}

pub(crate) fn bar(msg: &str) -> ProgressBar {
    let pb = ProgressBar::new(0);
    pb.set_style(
        ProgressStyle::with_template(
            "{prefix:>10} [{bar:30}] {pos}/{len} {per_sec} eta {eta} {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    pb.set_prefix(msg.to_string());
    pb
}

pub(crate) fn parse_resolution(s: &str) -> Result<(usize, usize)> {
    let (w, h) = s
        .split_once('x')
        .with_context(|| format!("resolution {s:?} is not WIDTHxHEIGHT"))?;
    let (w, h): (usize, usize) = (w.parse()?, h.parse()?);
    if w == 0 || h == 0 || w % 8 != 0 || h % 8 != 0 {
        bail!("resolution {w}x{h}: both sides must be positive multiples of 8");
    }
    Ok((w, h))
}

/// A data set split: training trials and named test sets of trials.
pub(crate) struct Split {
    pub(crate) train: Vec<usize>,
    pub(crate) tests: Vec<(String, Vec<usize>)>,
    pub(crate) description: String,
}

pub(crate) fn split(ds: &Dataset, args: &SplitArgs) -> Result<Split> {
    if !args.test_trials.is_empty() {
        let mut test = Vec::new();
        for id in &args.test_trials {
            let i = ds
                .trials
                .iter()
                .position(|t| &t.id() == id)
                .with_context(|| format!("no trial {id} in {}", ds.root.display()))?;
            test.push(i);
        }
        let train = (0..ds.trials.len()).filter(|i| !test.contains(i)).collect();
        return Ok(Split {
            train,
            tests: vec![("trials".into(), test)],
            description: format!("explicit test trials {:?}", args.test_trials),
        });
    }
    let grasp = |ds: &Dataset| ds.split_by_grasp(args.test_fraction, args.split_seed);
    let grasp_desc = format!(
        "by grasp (test fraction {}, seed {})",
        args.test_fraction, args.split_seed
    );
    Ok(match args.split {
        SplitKind::Grasp => {
            let (train, test) = grasp(ds);
            Split {
                train,
                tests: vec![("grasp".into(), test)],
                description: grasp_desc,
            }
        }
        SplitKind::Object => {
            let (train, test, held) = ds.split_by_object(1, args.split_seed);
            Split {
                train,
                tests: vec![("object".into(), test)],
                description: format!("by object (seed {}): held out {held:?}", args.split_seed),
            }
        }
        SplitKind::Both => {
            // One training set serves both protocols: the held-out objects'
            // trials and the held-out grasps of the other objects are both
            // outside it.
            let (_, object_test, held) = ds.split_by_object(1, args.split_seed);
            let (_, grasp_test) = grasp(ds);
            let grasp_test: Vec<usize> = grasp_test
                .into_iter()
                .filter(|i| !object_test.contains(i))
                .collect();
            let train = (0..ds.trials.len())
                .filter(|i| !object_test.contains(i) && !grasp_test.contains(i))
                .collect();
            Split {
                train,
                tests: vec![("grasp".into(), grasp_test), ("object".into(), object_test)],
                description: format!(
                    "{grasp_desc} and by object (seed {}): held out {held:?}",
                    args.split_seed
                ),
            }
        }
    })
}

/// The name of `eval --train-probe`'s set of training trials.
pub(crate) const TRAIN_PROBE: &str = "train";

/// How an evaluation sampled its goals, for the weights' metadata.
pub(crate) fn sampler_description(
    schedule: &phytac_models::ddim::Schedule,
    opts: &EvalOptions,
) -> String {
    format!(
        "DDIM {} steps from t = {}, mean of {} draws",
        opts.steps,
        schedule.start_timestep(),
        opts.samples
    )
}

/// The servo's E_p in `dir` for the goal readout, or `None` (with a
/// message) when `dir` has no `control.json`.
pub(crate) fn load_control_for_readout(dir: &Path) -> Result<Option<ControlModel>> {
    if !dir
        .join(phytac_models::control::CONTROL_CONFIG_FILE)
        .exists()
    {
        println!(
            "no E_p in {}: the goal readout through the servo's encoder is skipped",
            dir.display()
        );
        return Ok(None);
    }
    Ok(Some(ControlModel::load(dir, &Device::Cpu)?))
}

/// Evaluates every non-empty test set of a split, printing its table and
/// writing its files to `out/<prefix><name>`; the mean training x_s is the
/// trivial baseline. With `control`, also how the first-contact goals read
/// through the servo's E_p (`readout.md`, and the JSON value returned).
#[allow(clippy::too_many_arguments)]
pub(crate) fn evaluate_tests(
    model: &PhyLdm,
    control: Option<&ControlModel>,
    ds: &Dataset,
    sp: &Split,
    train: &TensorSet,
    opts: EvalOptions,
    out: &Path,
    prefix: &str,
) -> Result<Vec<(String, EvalReport, Option<serde_json::Value>)>> {
    let (w, h) = (model.config.image_width, model.config.image_height);
    let mean_x_s = mean_target(train);
    let mut reports = Vec::new();
    for (name, test_idx) in sp.tests.iter().filter(|(_, t)| !t.is_empty()) {
        let test = TensorSet::load(ds, test_idx, w, h)?;
        let pb = bar(&format!("eval {name}"));
        let (report, grid) = evaluate(model, &test, &mean_x_s, opts, &pb)?;
        pb.finish();
        println!(
            "test set {name} ({} trials):\n{}",
            test_idx.len(),
            markdown(&report)
        );
        let dir = out.join(format!("{prefix}{name}"));
        write_eval(&dir, &report, &grid)?;
        let readout = match control {
            Some(ctl) => {
                let pb = bar(&format!("E_p {name}"));
                let (all, per_cat) = goal_readout(
                    model,
                    ctl,
                    &test,
                    ReadoutQuery::FirstContact,
                    opts.steps,
                    opts.samples,
                    &pb,
                )?;
                pb.finish();
                let md = readout_markdown(&all, &per_cat);
                println!("first-contact goals through E_p, test set {name}:\n{md}");
                std::fs::write(dir.join("readout.md"), &md)?;
                Some(serde_json::json!({ "overall": all, "per_category": per_cat }))
            }
            None => None,
        };
        reports.push((name.clone(), report, readout));
    }
    Ok(reports)
}

pub(crate) fn write_eval(dir: &Path, report: &EvalReport, grid: &[GridRow]) -> Result<()> {
    std::fs::create_dir_all(dir)?;
    std::fs::write(dir.join("metrics.json"), serde_json::to_vec_pretty(report)?)?;
    std::fs::write(dir.join("metrics.md"), markdown(report))?;
    if let Some(img) = grid_image(grid, 3) {
        std::fs::write(dir.join("grid.png"), img.to_png()?)?;
    }
    Ok(())
}

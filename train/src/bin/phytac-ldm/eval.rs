//! `phytac-ldm eval`: goal metrics on a split, the readout through E_p, the
//! record.

use std::path::PathBuf;

use anyhow::{Context, Result};
use candle_core::Device;
use phytac_dataset::Dataset;
use phytac_train::record as training_record;

use phytac_models::phy_ldm::{
    PhyLdm, CONFIG_FILE, DEFAULT_DDIM_STEPS, DEFAULT_GOAL_SAMPLES, TRAINING_RECORD_FILE,
};
use phytac_train::eval::{goal_readout, readout_markdown, EvalOptions, ReadoutQuery};
use phytac_train::tensors::TensorSet;

use crate::common::*;

#[derive(clap::Args)]
pub(crate) struct Args {
    #[arg(long, default_value = "models/weights")]
    weights: PathBuf,
    #[arg(long)]
    data: PathBuf,
    #[command(flatten)]
    split: SplitArgs,
    #[arg(long, default_value_t = DEFAULT_DDIM_STEPS as usize)]
    steps: usize,
    /// Evaluate every n-th test pair.
    #[arg(long, default_value_t = 1)]
    stride: usize,
    /// Draws averaged into each goal (the mean estimates the goal's
    /// expectation; 1 is a single sample).
    #[arg(long, default_value_t = DEFAULT_GOAL_SAMPLES, value_parser = clap::value_parser!(u32).range(1..=64))]
    samples: u32,
    /// Output folder (metrics.json, metrics.md, grid.png).
    #[arg(long, default_value = "out/eval")]
    out: PathBuf,
    /// Also record the reports in the weights' training record
    /// (`phy_ldm.training.json`, under `test_metrics`), replacing earlier ones of the same
    /// test set, and the `--decode` used.
    #[arg(long)]
    record: bool,
    /// Evaluate with this goal decoding instead of the config's.
    #[arg(long, value_enum)]
    decode: Option<DecodeArg>,
    /// Folder of the servo's E_p (`control.json`), to report how the
    /// goals read through it; default: the weights folder, when it has
    /// one.
    #[arg(long)]
    control: Option<PathBuf>,
    /// Only the readout through E_p, asked from each test trajectory's
    /// closing frame whose E_p force is nearest this fraction of the true
    /// goal's (a goal predicted again from contact the servo has made);
    /// no pixel metrics.
    #[arg(long, conflicts_with = "record")]
    readout_at: Option<f64>,
    /// Also evaluate this many training trials (evenly spaced over the
    /// training set) as a test set named `train`: the gap between its
    /// metrics and the held-out ones tells fitting from generalising.
    /// Never recorded.
    #[arg(long, default_value_t = 0)]
    train_probe: usize,
}

impl Args {
    pub(crate) fn run(self) -> Result<()> {
        let Args {
            weights,
            data,
            split: split_args,
            steps,
            stride,
            samples,
            out,
            record,
            decode,
            control,
            readout_at,
            train_probe,
        } = self;
        let mut model = PhyLdm::load(&weights, &Device::Cpu)?;
        if let Some(d) = decode {
            model.config.decode = d.into();
        }
        let control = load_control_for_readout(control.as_deref().unwrap_or(&weights))?;
        let (w, h) = (model.config.image_width, model.config.image_height);
        let ds = Dataset::open(&data).with_context(|| format!("opening {}", data.display()))?;
        let mut sp = split(&ds, &split_args)?;
        if train_probe > 0 && !sp.train.is_empty() {
            let n = train_probe.min(sp.train.len());
            let probe = (0..n).map(|k| sp.train[k * sp.train.len() / n]).collect();
            sp.tests.push((TRAIN_PROBE.into(), probe));
        }
        if let Some(fraction) = readout_at {
            let ctl = control
                .as_ref()
                .context("--readout-at needs the servo's E_p (--control)")?;
            for (name, test_idx) in sp.tests.iter().filter(|(_, t)| !t.is_empty()) {
                let test = TensorSet::load(&ds, test_idx, w, h)?;
                let pb = bar(&format!("E_p {name}"));
                let (all, per_cat) = goal_readout(
                    &model,
                    ctl,
                    &test,
                    ReadoutQuery::ForceFraction(fraction),
                    steps,
                    samples as usize,
                    &pb,
                )?;
                pb.finish();
                let md = readout_markdown(&all, &per_cat);
                println!("goals asked at {fraction}·F̂(x_s) through E_p, test set {name}:\n{md}");
                let dir = out.join(name);
                std::fs::create_dir_all(&dir)?;
                std::fs::write(dir.join(format!("readout_at_{fraction}.md")), &md)?;
            }
            return Ok(());
        }
        let mut training = training_record::read(&weights, CONFIG_FILE, TRAINING_RECORD_FILE)?;
        let train = TensorSet::load(&ds, &sp.train, w, h)?;
        println!("{}: {} train trials", sp.description, sp.train.len());
        let opts = EvalOptions {
            steps,
            samples: samples as usize,
            batch: 32,
            stride,
            grid_rows: 4,
        };
        let tests = evaluate_tests(&model, control.as_ref(), &ds, &sp, &train, opts, &out, "")?;
        for (name, report, readout) in tests.into_iter().filter(|(n, ..)| n != TRAIN_PROBE) {
            training["test_metrics"][name.as_str()] = serde_json::to_value(&report)?;
            if let Some(r) = readout {
                training["goal_readout"][name.as_str()] = r;
            }
        }
        if record {
            training["test_eval_stride"] = serde_json::json!(stride);
            training["test_eval_sampler"] =
                serde_json::json!(sampler_description(&model.schedule, &opts));
            training_record::write(&weights, TRAINING_RECORD_FILE, &training)?;
            println!(
                "recorded the metrics in {}",
                weights.join(TRAINING_RECORD_FILE).display()
            );
        }
        println!("wrote {}", out.display());
        Ok(())
    }
}

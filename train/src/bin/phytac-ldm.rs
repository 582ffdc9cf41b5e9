//! `phytac-ldm`: train, run and evaluate Phy-LDM.
//!
//! ```text
//! phytac-ldm train all --data DIR --out models/weights     # VAE, then LDM, then eval
//! phytac-ldm train vae --data DIR --ckpt CKPT
//! phytac-ldm train ldm --data DIR --ckpt CKPT --out DIR
//! phytac-ldm predict --weights DIR --first-contact x.png --depth d.png --mass-g 16.7 --texture PLA --out goal.png
//! phytac-ldm eval --weights DIR --data DIR --split grasp --out DIR
//! phytac-ldm control --data DIR --real ../shared/data/phy-tac-sample --out models/weights
//! ```

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::Device;
use clap::{Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use phytac_dataset::Dataset;
use phytac_models::control::{
    save_control, save_control_config, ControlModel, CONTROL_CONFIG_FILE,
    CONTROL_TRAINING_RECORD_FILE,
};
use phytac_models::ddim::Schedule;
use phytac_train::control::{
    encode_all, identify, monotonicity, train_control, ControlTrainOptions, TrackMonotonicity,
    TrackSet, TrainedControl,
};
use phytac_train::record as training_record;
use std::fmt::Write as _;

use phytac_image::plot::{LinePlot, Series};
use phytac_models::phy_ldm::{
    read_config, save_weights, DiffusionTarget, GoalDecode, GoalInput, ModelConfig, PhyLdm,
    CONFIG_FILE, DEFAULT_DDIM_STEPS, DEFAULT_GOAL_SAMPLES, FORMAT_VERSION, TRAINING_RECORD_FILE,
    UNET_FILE, VAE_FILE,
};
use phytac_models::refiner::RefinerConfig;
use phytac_models::unet::UNetConfig;
use phytac_models::vae::VaeConfig;
use phytac_train::eval::{
    evaluate, goal_readout, grid_image, markdown, mean_target, readout_markdown, EvalOptions,
    EvalReport, FrictionBlind, GridRow, ReadoutQuery,
};
use phytac_train::tensors::{load_resized, TensorSet};
use phytac_train::train::{
    change_scale, encode_set, latent_scale, train_ldm, train_vae, unet_from_tensors,
    vae_from_tensors, PixelDecoder, TrainOptions, TrainReport,
};

#[derive(Parser)]
#[command(
    version,
    about = "Train, run and evaluate Phy-LDM (tactile goal prediction)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, ValueEnum)]
enum Stage {
    /// The VAE only.
    Vae,
    /// The U-Net on a trained VAE checkpoint.
    Ldm,
    /// VAE, LDM, then evaluation on the test split; writes the weights folder.
    All,
}

#[derive(Clone, Copy, ValueEnum, PartialEq)]
enum PredictionArg {
    /// The velocity v = √ᾱ·ε − √(1−ᾱ)·z0.
    V,
    /// The noise ε.
    Epsilon,
}

/// What the diffusion samples (see `DiffusionTarget`).
#[derive(Clone, Copy, ValueEnum, PartialEq)]
enum TargetArg {
    /// The change from first contact, scale·(z_s − z_in).
    Change,
    /// The goal latent z_s.
    Goal,
}

/// How goal latents become images (see `GoalDecode`).
#[derive(Clone, Copy, ValueEnum, PartialEq)]
enum DecodeArg {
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
enum SplitKind {
    /// Whole grasps (trials) held out: the paper's protocol.
    Grasp,
    /// Whole objects held out, one per category.
    Object,
    /// Both at once: one per category of objects held out, and a fraction
    /// of the other objects' grasps; evaluated as two test sets.
    Both,
}

#[derive(clap::Args, Clone)]
struct SplitArgs {
    /// How test data is held out.
    #[arg(long, value_enum, default_value = "both")]
    split: SplitKind,
    /// Fraction of grasps held out (grasp split).
    #[arg(long, default_value_t = 0.2)]
    test_fraction: f64,
    /// Seed of the split.
    #[arg(long, default_value_t = 1)]
    split_seed: u64,
    /// Explicit test trials by id (`Category/Object/trial`), overriding
    /// `--split`; everything else trains.
    #[arg(long, value_delimiter = ',')]
    test_trials: Vec<String>,
}

#[derive(Subcommand)]
enum Command {
    /// Train the networks.
    Train {
        #[arg(value_enum)]
        stage: Stage,
        /// Data set root (real or simulated layout).
        #[arg(long)]
        data: PathBuf,
        /// More data sets to train on (repeatable): each is split as
        /// `--data` is and its training trials join those of `--data`; the
        /// test sets evaluated are `--data`'s. Objects held out by the split
        /// stay held out in every set.
        #[arg(long, conflicts_with = "test_trials")]
        more_data: Vec<PathBuf>,
        /// Checkpoint folder (resumed when present).
        #[arg(long, default_value = "out/ckpt")]
        ckpt: PathBuf,
        /// Weights folder to write (ldm and all).
        #[arg(long, default_value = "out/weights")]
        out: PathBuf,
        /// Model resolution WIDTHxHEIGHT; both multiples of 8.
        #[arg(long, default_value = "32x56")]
        resolution: String,
        #[command(flatten)]
        split: SplitArgs,
        /// VAE steps.
        #[arg(long, default_value_t = TrainOptions::vae().steps)]
        vae_steps: usize,
        /// VAE batch.
        #[arg(long, default_value_t = TrainOptions::vae().batch)]
        vae_batch: usize,
        /// U-Net steps.
        #[arg(long, default_value_t = TrainOptions::ldm().steps)]
        ldm_steps: usize,
        /// U-Net batch.
        #[arg(long, default_value_t = TrainOptions::ldm().batch)]
        ldm_batch: usize,
        /// Peak learning rate of the VAE (lower it for fine-tuning).
        #[arg(long, default_value_t = TrainOptions::vae().lr)]
        vae_lr: f64,
        /// Peak learning rate of the U-Net.
        #[arg(long, default_value_t = TrainOptions::ldm().lr)]
        ldm_lr: f64,
        /// Train only the VAE's decoder (encoder frozen): the latents stay
        /// those the `--init` U-Net was trained on. With `--ldm-steps 0` this
        /// writes the `--init` U-Net with the new decoder.
        #[arg(long)]
        decoder_only: bool,
        /// Seed of the U-Net's batches, noise and timesteps. A fine-tuning
        /// stage with the seed of the one before replays its exact batches.
        #[arg(long, default_value_t = TrainOptions::ldm().seed)]
        ldm_seed: u64,
        /// Seed of the VAE's batches and latent noise. A fine-tuning stage
        /// with the seed of the one before replays its exact batches.
        #[arg(long, default_value_t = TrainOptions::vae().seed)]
        vae_seed: u64,
        /// Evaluate every n-th test pair after training (all).
        #[arg(long, default_value_t = 4)]
        eval_stride: usize,
        /// Start from this weights folder (fine-tuning): its architecture,
        /// texture vocabulary, latent scale and prediction target are kept.
        #[arg(long)]
        init: Option<PathBuf>,
        /// Take the VAE (and latent scale) of this weights folder as it is
        /// and train a fresh U-Net on it (no VAE steps).
        #[arg(long, conflicts_with = "init")]
        vae_from: Option<PathBuf>,
        /// What the U-Net predicts: v (velocity) or epsilon.
        #[arg(long, value_enum, default_value = "v")]
        prediction: PredictionArg,
        /// How the sampled latent becomes the goal image (inference only;
        /// `eval --decode` changes it on trained weights).
        #[arg(long, value_enum, default_value = "residual")]
        decode: DecodeArg,
        /// What the diffusion samples; default: that of `--init`, or the
        /// change from first contact for a new U-Net. The scale of the
        /// change is measured on the training pairs (kept from `--init`
        /// when it samples the change too).
        #[arg(long, value_enum)]
        target: Option<TargetArg>,
        /// Share of each U-Net batch drawn from first-contact pairs.
        #[arg(long, default_value_t = TrainOptions::ldm().first_pair_fraction)]
        first_pair_fraction: f64,
        /// Share of U-Net timesteps drawn from the DDIM schedule of
        /// `--sampler-steps` (the rest uniform): training where the
        /// server's sampler asks.
        #[arg(long, default_value_t = TrainOptions::ldm().sampler_fraction)]
        sampler_fraction: f64,
        /// DDIM steps whose timesteps `--sampler-fraction` draws from
        /// (20 holds the 10-step schedule's too).
        #[arg(long, default_value_t = TrainOptions::ldm().sampler_steps)]
        sampler_steps: usize,
        /// Weight of the pixel loss: the MSE of the goal image the U-Net's
        /// ẑ0 decodes to (residual decoding, frozen VAE) against x_s,
        /// added to the latent loss (0: latent loss alone).
        #[arg(long, default_value_t = TrainOptions::ldm().pixel_weight)]
        pixel_weight: f64,
        /// Samples of each batch the pixel loss decodes (0: all).
        #[arg(long, default_value_t = TrainOptions::ldm().pixel_samples)]
        pixel_samples: usize,
        /// With --init: add the global condition path (zero-initialised)
        /// to a U-Net trained without it.
        #[arg(long, requires = "init")]
        add_global_condition: bool,
        /// With --init: add the lever-arm input (on the global path, its
        /// new weights zero) to a U-Net trained without it.
        #[arg(long, requires = "init")]
        add_lever_arm: bool,
        /// Residual + transformer blocks after each level's first, in the
        /// down and the up path; default: those of `--init`, or none. More
        /// than `--init` has deepens it: the new blocks start as the
        /// identity, so training starts from the trained function.
        #[arg(long)]
        extra_blocks: Option<usize>,
        /// Folder of the servo's E_p, to report after training how the
        /// goals read through it (see `eval --control`).
        #[arg(long)]
        control: Option<PathBuf>,
    },
    /// Train the servo's control encoder E_p, identify A0 and B0, measure
    /// the monotonicity of D on the test split (and a real data set), and
    /// write `control.json` and `control.safetensors` into `--out`.
    Control {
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
    },
    /// Predict one goal image.
    Predict {
        #[arg(long, default_value = "models/weights")]
        weights: PathBuf,
        /// First-contact frame (PNG, any size).
        #[arg(long)]
        first_contact: PathBuf,
        /// Contact-depth image (PNG, any size).
        #[arg(long)]
        depth: PathBuf,
        #[arg(long)]
        mass_g: f32,
        #[arg(long, default_value = "<unk>")]
        texture: String,
        #[arg(long)]
        command_mm: Option<f32>,
        /// Lever arm of the centre of mass about the closing axis, mm
        /// (RankGrasps' `lever_arm_mm`); unset means unknown.
        #[arg(long)]
        lever_arm_mm: Option<f32>,
        #[arg(long, default_value_t = DEFAULT_DDIM_STEPS as usize)]
        steps: usize,
        /// Draws averaged into the goal.
        #[arg(long, default_value_t = DEFAULT_GOAL_SAMPLES, value_parser = clap::value_parser!(u32).range(1..=64))]
        samples: u32,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output PNG.
        #[arg(long, default_value = "goal.png")]
        out: PathBuf,
    },
    /// The image metrics a goal predictor could reach if it knew everything
    /// about each held-out grasp but the trial's friction (simulated data):
    /// the trajectory's own frame at 1.1·F_slip for the object's nominal μ,
    /// against the true goal.
    FrictionBlind {
        #[arg(long)]
        data: PathBuf,
        #[command(flatten)]
        split: SplitArgs,
        /// Model resolution, WxH (the shipped weights' 32x56).
        #[arg(long, default_value_t = 32)]
        width: usize,
        #[arg(long, default_value_t = 56)]
        height: usize,
        /// Output folder (friction_blind.json, friction_blind.md).
        #[arg(long, default_value = "out/friction_blind")]
        out: PathBuf,
    },
    /// Fine-tune the VAE's decoder on the goals the U-Net of `--weights`
    /// predicts for the training pairs of `--data` (best a data set the
    /// U-Net never trained on), against the true goals, and write a
    /// weights folder with that decoder; the U-Net, the encoder and every
    /// latent stay as they were.
    GoalDecoder {
        /// The weights whose U-Net predicts and whose decoder starts.
        #[arg(long, default_value = "models/weights")]
        weights: PathBuf,
        #[arg(long)]
        data: PathBuf,
        /// Its training trials are used (held-out objects and grasps stay out).
        #[command(flatten)]
        split: SplitArgs,
        /// Training pairs predicted and trained on.
        #[arg(long, default_value_t = 12_000)]
        pairs: usize,
        /// Share of them that are first-contact pairs (the servo's query).
        #[arg(long, default_value_t = 0.25)]
        first_pair_fraction: f64,
        /// Share of each batch decoded from the true goal's latent instead
        /// of the prediction.
        #[arg(long, default_value_t = 0.25)]
        truth_fraction: f64,
        /// Weight of 1 − SSIM (the metric's SSIM) added to the L1 loss.
        #[arg(long, default_value_t = 0.0)]
        ssim_weight: f64,
        /// Residual blocks added after each decoder level's first, each
        /// started as the identity (the decoder's cost grows with them;
        /// the encoder and every latent stay as they were).
        #[arg(long, default_value_t = 0)]
        deepen_decoder: usize,
        /// Add a goal refiner of this many channels (0: none), started as
        /// the identity: a residual network at image resolution that
        /// corrects each decoded goal given its first-contact frame.
        #[arg(long, default_value_t = 0)]
        add_refiner: usize,
        /// Residual blocks of an added refiner (two generalised to unseen
        /// objects where four did not; docs/experiments.md, stage 24).
        #[arg(long, default_value_t = 2)]
        refiner_blocks: usize,
        /// Train only the refiner; the decoder stays as it is.
        #[arg(long)]
        freeze_decoder: bool,
        /// Decoder steps.
        #[arg(long, default_value_t = 2000)]
        steps: usize,
        #[arg(long, default_value_t = 32)]
        batch: usize,
        /// Peak learning rate.
        #[arg(long, default_value_t = 1e-4)]
        lr: f64,
        /// Seed of the batches.
        #[arg(long, default_value_t = 71)]
        seed: u64,
        /// Seed of the pairs picked: with the same seed, more `--pairs`
        /// extend the earlier pick (and its cached predictions).
        #[arg(long, default_value_t = 71)]
        pairs_seed: u64,
        /// DDIM steps of the predictions (the server's default).
        #[arg(long, default_value_t = DEFAULT_DDIM_STEPS as usize)]
        goal_steps: usize,
        /// Draws averaged into each prediction (the server's default).
        #[arg(long, default_value_t = DEFAULT_GOAL_SAMPLES, value_parser = clap::value_parser!(u32).range(1..=64))]
        goal_samples: u32,
        /// Checkpoint folder (resumed when present; the predictions are
        /// cached in it).
        #[arg(long, default_value = "out/ckpt_goal_decoder")]
        ckpt: PathBuf,
        /// Weights folder to write.
        #[arg(long, default_value = "out/weights_goal_decoder")]
        out: PathBuf,
    },
    /// MAE, RMSE, PSNR and SSIM on a split, with baselines and an image grid.
    Eval {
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
    },
}

/// One line on a training stage: steps, time, speed and the loss's first
/// and last 100-step means (or that it had no steps to run).
fn training_summary(stage: &str, r: &TrainReport) -> String {
    if r.steps_run == 0 {
        return format!("{stage}: no steps run");
    }
    format!(
        "{stage}: {} steps in {:.0} s, {:.1} samples/s, loss (100-step means) {:.4} → {:.4}",
        r.steps_run, r.seconds, r.samples_per_second, r.first_loss, r.final_loss
    )
}

fn bar(msg: &str) -> ProgressBar {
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

fn parse_resolution(s: &str) -> Result<(usize, usize)> {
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
struct Split {
    train: Vec<usize>,
    tests: Vec<(String, Vec<usize>)>,
    description: String,
}

fn split(ds: &Dataset, args: &SplitArgs) -> Result<Split> {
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

fn main() -> Result<()> {
    phytac_models::compute::init_process()?;
    let cli = Cli::parse();
    // Every command is network work: run it on a compute worker, so the
    // parallel ops inside split in place.
    phytac_models::compute::run(|| dispatch(cli))
}

fn dispatch(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Control {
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
        } => control(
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
        )?,
        Command::Train {
            stage,
            data,
            more_data,
            ckpt,
            out,
            resolution,
            split: split_args,
            vae_steps,
            vae_batch,
            ldm_steps,
            ldm_batch,
            vae_lr,
            ldm_lr,
            ldm_seed,
            vae_seed,
            decoder_only,
            eval_stride,
            init,
            vae_from,
            prediction,
            decode,
            target,
            first_pair_fraction,
            sampler_fraction,
            sampler_steps,
            pixel_weight,
            pixel_samples,
            add_global_condition,
            add_lever_arm,
            extra_blocks,
            control,
        } => {
            let t_all = Instant::now();
            let init_config = init.as_deref().map(read_config).transpose()?;
            let vae_from_config = vae_from.as_deref().map(read_config).transpose()?;
            let (w, h) = parse_resolution(&resolution)?;
            let ds = Dataset::open(&data).with_context(|| format!("opening {}", data.display()))?;
            let sp = split(&ds, &split_args)?;
            let train_idx = sp.train.clone();
            let split_desc = sp.description.clone();
            println!(
                "{}: {} trials ({} train; test {}; {split_desc})",
                data.display(),
                ds.trials.len(),
                train_idx.len(),
                sp.tests
                    .iter()
                    .map(|(n, t)| format!("{n}: {}", t.len()))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
            let t = Instant::now();
            let mut train = TensorSet::load(&ds, &train_idx, w, h)?;
            let held_objects = ds.objects_outside(&train_idx);
            let mut more_record = Vec::new();
            let mut trial_offset = ds.trials.len();
            for dir in &more_data {
                let more =
                    Dataset::open(dir).with_context(|| format!("opening {}", dir.display()))?;
                let more_train: Vec<usize> = split(&more, &split_args)?
                    .train
                    .into_iter()
                    .filter(|&i| !held_objects.contains(&more.trials[i].object_id()))
                    .collect();
                let set = TensorSet::load(&more, &more_train, w, h)?;
                println!(
                    "{}: {} trials, {} train ({} pairs)",
                    dir.display(),
                    more.trials.len(),
                    more_train.len(),
                    set.pairs.len()
                );
                more_record.push(serde_json::json!({
                    "data": dir.display().to_string(),
                    "trials": more.trials.len(),
                    "train_trials": more_train.len(),
                    "train_pairs": set.pairs.len(),
                }));
                train.append(set, trial_offset)?;
                trial_offset += more.trials.len();
            }
            println!(
                "decoded {} images for {} training pairs at {w}x{h} in {:.1} s",
                train.images.len(),
                train.pairs.len(),
                t.elapsed().as_secs_f64()
            );
            let vae_cfg = init_config
                .as_ref()
                .or(vae_from_config.as_ref())
                .map_or_else(VaeConfig::default, |c| c.vae.clone());
            if let Some(c) = init_config.as_ref().or(vae_from_config.as_ref()) {
                if (c.image_width, c.image_height) != (w, h) {
                    bail!(
                        "--init weights are {}x{}, --resolution is {w}x{h}",
                        c.image_width,
                        c.image_height
                    );
                }
            }
            let vae_init = init
                .as_ref()
                .or(vae_from.as_ref())
                .map(|d| d.join(VAE_FILE));
            let unet_init = init.as_ref().map(|d| d.join(UNET_FILE));
            let mut vae_opts = TrainOptions::vae();
            vae_opts.steps = vae_steps;
            vae_opts.batch = vae_batch;
            vae_opts.lr = vae_lr;
            vae_opts.seed = vae_seed;
            vae_opts.decoder_only = decoder_only;
            vae_opts.warmup = vae_opts.warmup.min(vae_steps / 5);
            // Fine-tuning the U-Net of a weights folder keeps its VAE.
            if vae_from.is_some() || (init.is_some() && matches!(stage, Stage::Ldm)) {
                vae_opts.steps = 0;
            }
            let (vae, _vm, vae_ema, vae_report) = if matches!(stage, Stage::Vae | Stage::All) {
                let pb = bar("VAE");
                let r = train_vae(
                    &train,
                    vae_cfg.clone(),
                    &vae_opts,
                    &ckpt,
                    vae_init.as_deref(),
                    &pb,
                )?;
                pb.finish();
                println!("{}", training_summary("VAE", &r.3));
                r
            } else {
                // Restores the finished checkpoint; no step is left to run.
                train_vae(
                    &train,
                    vae_cfg.clone(),
                    &vae_opts,
                    &ckpt,
                    vae_init.as_deref(),
                    &ProgressBar::hidden(),
                )?
            };
            drop(vae);
            if matches!(stage, Stage::Vae) {
                return Ok(());
            }
            let vae_tensors = vae_ema.tensors();
            let frozen = vae_from_tensors(vae_tensors.clone(), vae_cfg.clone())?;
            let scale = match init_config.as_ref().or(vae_from_config.as_ref()) {
                Some(c) => c.latent_scale,
                None => latent_scale(&frozen, &train)?,
            };
            println!("latent scale {scale:.4}");
            let pb = bar("encode");
            let latents = encode_set(&frozen, &train, scale, &pb)?;
            pb.finish();
            if let (Some(c), Some(n)) = (&init_config, extra_blocks) {
                if n < c.unet.extra_blocks {
                    bail!(
                        "--extra-blocks {n} is fewer than the {} of --init: its blocks cannot be dropped",
                        c.unet.extra_blocks
                    );
                }
            }
            let unet_cfg = init_config.as_ref().map_or_else(
                || UNetConfig {
                    latent_channels: vae_cfg.latent_channels,
                    extra_blocks: extra_blocks.unwrap_or(0),
                    ..UNetConfig::with_textures(&train.textures())
                },
                |c| UNetConfig {
                    global_condition: c.unet.global_condition
                        || add_global_condition
                        || add_lever_arm,
                    lever_arm_scale_mm: c.unet.lever_arm_scale_mm.or(add_lever_arm
                        .then_some(UNetConfig::with_textures(&[]).lever_arm_scale_mm)
                        .flatten()),
                    extra_blocks: extra_blocks.unwrap_or(c.unet.extra_blocks),
                    ..c.unet.clone()
                },
            );
            let timesteps = 1000;
            let schedule = Schedule::cosine(timesteps);
            let mut ldm_opts = TrainOptions::ldm();
            ldm_opts.steps = ldm_steps;
            ldm_opts.batch = ldm_batch;
            ldm_opts.lr = ldm_lr;
            ldm_opts.seed = ldm_seed;
            ldm_opts.warmup = ldm_opts.warmup.min(ldm_steps / 5);
            ldm_opts.first_pair_fraction = first_pair_fraction;
            if !(0.0..=1.0).contains(&sampler_fraction) {
                bail!("--sampler-fraction {sampler_fraction} is not in [0, 1]");
            }
            ldm_opts.sampler_fraction = sampler_fraction;
            ldm_opts.sampler_steps = sampler_steps;
            if !(pixel_weight.is_finite() && pixel_weight >= 0.0) {
                bail!("--pixel-weight {pixel_weight} is not a finite weight ≥ 0");
            }
            if pixel_weight > 0.0 && !matches!(decode, DecodeArg::Residual) {
                bail!("--pixel-weight trains on the residual decoding; --decode direct has none");
            }
            ldm_opts.pixel_weight = pixel_weight;
            ldm_opts.pixel_samples = pixel_samples;
            ldm_opts.prediction = match (&init_config, prediction) {
                (Some(c), _) => c.prediction,
                (None, PredictionArg::V) => phytac_models::ddim::Prediction::V,
                (None, PredictionArg::Epsilon) => phytac_models::ddim::Prediction::Epsilon,
            };
            ldm_opts.target = match (init_config.as_ref().map(|c| c.target), target) {
                (Some(t), None) => t,
                (Some(t @ DiffusionTarget::Change { .. }), Some(TargetArg::Change)) => t,
                (_, Some(TargetArg::Goal)) => DiffusionTarget::Goal,
                (_, None | Some(TargetArg::Change)) => DiffusionTarget::Change {
                    scale: change_scale(&train, &latents, first_pair_fraction)?,
                },
            };
            println!("diffusion target {:?}", ldm_opts.target);
            let pb = bar("LDM");
            let (_unet, _um, unet_ema, ldm_report) = train_ldm(
                &train,
                &latents,
                unet_cfg.clone(),
                &schedule,
                &ldm_opts,
                &ckpt,
                unet_init.as_deref(),
                Some(PixelDecoder {
                    vae: &frozen,
                    latent_scale: scale,
                }),
                &pb,
            )?;
            pb.finish();
            println!("{}", training_summary("LDM", &ldm_report));
            let unet_tensors = unet_ema.tensors();
            let config = ModelConfig {
                format_version: FORMAT_VERSION,
                image_width: w,
                image_height: h,
                vae: vae_cfg.clone(),
                unet: unet_cfg.clone(),
                latent_scale: scale,
                timesteps,
                prediction: ldm_opts.prediction,
                decode: decode.into(),
                target: ldm_opts.target,
            };
            let mut record = serde_json::json!({
                    "data": data.display().to_string(),
                    "more_data": more_record,
                    "trials": ds.trials.len(),
                    "train_trials": train_idx.len(),
                    "test_trials": sp.tests.iter().map(|(n, t)| (n.clone(), t.len())).collect::<std::collections::BTreeMap<_, _>>(),
                    "train_pairs": train.pairs.len(),
                    "split": split_desc,
                    "vae_options": vae_opts,
                    "vae_report": vae_report,
                    "ldm_options": ldm_opts,
                    "ldm_report": ldm_report,
                    "machine": format!("{} threads", rayon::current_num_threads()),
                    "init": init.as_ref().map(|p| p.display().to_string()),
                    "vae_from": vae_from.as_ref().map(|p| p.display().to_string()),
            });
            let unet = unet_from_tensors(unet_tensors.clone(), unet_cfg)?;
            let model = PhyLdm::from_parts(config.clone(), frozen, unet, &Device::Cpu);
            let opts = EvalOptions {
                steps: DEFAULT_DDIM_STEPS as usize,
                samples: DEFAULT_GOAL_SAMPLES as usize,
                batch: 32,
                stride: eval_stride,
                grid_rows: 4,
            };
            let control = match &control {
                Some(dir) => load_control_for_readout(dir)?,
                None => None,
            };
            let tests = evaluate_tests(
                &model,
                control.as_ref(),
                &ds,
                &sp,
                &train,
                opts,
                &out,
                "eval-",
            )?;
            for (name, report, readout) in tests {
                record["test_metrics"][name.as_str()] = serde_json::to_value(&report)?;
                if let Some(r) = readout {
                    record["goal_readout"][name.as_str()] = r;
                }
            }
            record["test_eval_stride"] = serde_json::json!(eval_stride);
            record["test_eval_sampler"] =
                serde_json::json!(sampler_description(&model.schedule, &opts));
            record["total_seconds"] = serde_json::json!(t_all.elapsed().as_secs_f64());
            save_weights(&out, &config, &vae_tensors, &unet_tensors)?;
            training_record::write(&out, TRAINING_RECORD_FILE, &record)?;
            println!(
                "wrote {} in {:.0} s total",
                out.display(),
                t_all.elapsed().as_secs_f64()
            );
        }
        Command::Predict {
            weights,
            first_contact,
            depth,
            mass_g,
            texture,
            command_mm,
            lever_arm_mm,
            steps,
            samples,
            seed,
            out,
        } => {
            let model = PhyLdm::load(&weights, &Device::Cpu)?;
            let (w, h) = (
                model.config.image_width as u32,
                model.config.image_height as u32,
            );
            let input = GoalInput {
                first_contact: load_resized(&first_contact, w, h)?,
                contact_depth: load_resized(&depth, w, h)?,
                mass_g,
                texture,
                command_mm,
                lever_arm_mm,
                seed,
                samples: samples as usize,
            };
            let t = Instant::now();
            let goal = model.predict(&[input], steps)?;
            let Some(goal) = goal.into_iter().next() else {
                bail!("the model returned no goal");
            };
            std::fs::write(&out, goal.image.to_png()?)
                .with_context(|| format!("writing {}", out.display()))?;
            println!(
                "wrote {} ({}x{}) in {:.1} ms",
                out.display(),
                w,
                h,
                t.elapsed().as_secs_f64() * 1e3
            );
        }
        Command::FrictionBlind {
            data,
            split: split_args,
            width,
            height,
            out,
        } => {
            let ds = Dataset::open(&data).with_context(|| format!("opening {}", data.display()))?;
            let sp = split(&ds, &split_args)?;
            println!("{}", sp.description);
            let mut md = format!(
                "# The friction-blind bound\n\nThe trajectory's own frame, in the goal frame's phase, nearest in force to 1.1·F_slip for the object's nominal μ (the geometric mean of its trials' μ), against the true goal at 1.1·F_slip for the trial's μ; {width} × {height}, one value per finger trajectory. `phytac-ldm friction-blind --data {}`.\n\nThe goal force's share in [1.0, 1.3]·F_slip, for three goals: 1.1·F_slip at the nominal μ (blind to μ); the same at the data set's mean lift acceleration too (blind to μ and the lift, as the goal model is); 1.1 times the object's typical F_slip (the geometric mean over its trials: blind to μ, the lift and the pose).\n\n| test set | trajectories | MAE | RMSE | PSNR dB | SSIM | picked the goal itself | force / goal force, quartiles | in band: μ-blind | μ- and lift-blind | object only | neighbour frame: RMSE, PSNR |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n",
                data.display()
            );
            let mut json = serde_json::Map::new();
            let bound = FrictionBlind::load(&ds)?;
            for (name, test) in sp.tests.iter().filter(|(_, t)| !t.is_empty()) {
                let r = bound.bound(&ds, test, width, height)?;
                let _ = writeln!(
                    md,
                    "| {name} | {} | {:.4} | {:.4} | {:.2} | {:.4} | {:.0} % | {:.2} / {:.2} / {:.2} | {:.0} % | {:.0} % | {:.0} % | {:.4}, {:.2} |",
                    r.tracks,
                    r.oracle.mae,
                    r.oracle.rmse,
                    r.oracle.psnr,
                    r.oracle.ssim,
                    100.0 * r.exact_share,
                    r.force_ratio_quartiles[0],
                    r.force_ratio_quartiles[1],
                    r.force_ratio_quartiles[2],
                    100.0 * r.force_band_share,
                    100.0 * r.lift_blind_band_share,
                    100.0 * r.object_only_band_share,
                    r.neighbour.rmse,
                    r.neighbour.psnr
                );
                json.insert(name.clone(), serde_json::to_value(&r)?);
            }
            print!("{md}");
            std::fs::create_dir_all(&out)?;
            std::fs::write(out.join("friction_blind.md"), &md)?;
            std::fs::write(
                out.join("friction_blind.json"),
                serde_json::to_vec_pretty(&json)?,
            )?;
            println!("wrote {}", out.display());
        }
        Command::GoalDecoder {
            weights,
            data,
            split: split_args,
            pairs,
            first_pair_fraction,
            truth_fraction,
            ssim_weight,
            deepen_decoder,
            add_refiner,
            refiner_blocks,
            freeze_decoder,
            steps,
            batch,
            lr,
            seed,
            pairs_seed,
            goal_steps,
            goal_samples,
            ckpt,
            out,
        } => goal_decoder(
            &weights,
            &data,
            &split_args,
            GoalDecoderArgs {
                pairs,
                pairs_seed,
                first_pair_fraction,
                goal_steps,
                goal_samples: goal_samples as usize,
                deepen_decoder,
                refiner: (add_refiner > 0).then_some(RefinerConfig {
                    channels: add_refiner,
                    blocks: refiner_blocks,
                }),
            },
            {
                let mut o = TrainOptions::vae();
                o.steps = steps;
                o.batch = batch.max(1);
                o.lr = lr;
                o.seed = seed;
                o.warmup = o.warmup.min(steps / 5);
                o.kl_weight = 0.0;
                o.kl_warmup_epochs = 0.0;
                o.decoder_only = true;
                o.truth_fraction = truth_fraction;
                o.ssim_weight = ssim_weight;
                o.freeze_decoder = freeze_decoder;
                o
            },
            &ckpt,
            &out,
        )?,
        Command::Eval {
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
        } => {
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
                    println!(
                        "goals asked at {fraction}·F̂(x_s) through E_p, test set {name}:\n{md}"
                    );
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
        }
    }
    Ok(())
}

/// What `goal-decoder` predicts its training goals with.
struct GoalDecoderArgs {
    pairs: usize,
    pairs_seed: u64,
    first_pair_fraction: f64,
    goal_steps: usize,
    goal_samples: usize,
    /// Decoder blocks added per level before training.
    deepen_decoder: usize,
    /// A goal refiner added before training.
    refiner: Option<RefinerConfig>,
}

/// `goal-decoder`: predicts (or reads from the checkpoint's cache) the
/// goals of the picked training pairs, trains the decoder on them and
/// writes `out` with the new decoder and `weights`' U-Net and config, the
/// run recorded under `training.goal_decoder`.
fn goal_decoder(
    weights: &Path,
    data: &Path,
    split_args: &SplitArgs,
    args: GoalDecoderArgs,
    opts: TrainOptions,
    ckpt: &Path,
    out: &Path,
) -> Result<()> {
    use phytac_train::goal_decoder::{
        cached_goals, check_options, pick_pairs, train_goal_decoder, GoalsKey,
    };
    check_options(&opts)?;
    let t_all = Instant::now();
    let model = PhyLdm::load(weights, &Device::Cpu)?;
    let (w, h) = (model.config.image_width, model.config.image_height);
    let ds = Dataset::open(data).with_context(|| format!("opening {}", data.display()))?;
    let sp = split(&ds, split_args)?;
    let set = TensorSet::load(&ds, &sp.train, w, h)?;
    println!(
        "{}: {} training trials, {} pairs ({})",
        data.display(),
        sp.train.len(),
        set.pairs.len(),
        sp.description
    );
    let picked = pick_pairs(&set, args.pairs, args.first_pair_fraction, args.pairs_seed);
    let key = GoalsKey {
        data: data.display().to_string(),
        unet_sha256: model
            .files
            .iter()
            .find(|f| f.name == UNET_FILE)
            .map(|f| f.sha256.clone())
            .unwrap_or_default(),
        goal_steps: args.goal_steps,
        goal_samples: args.goal_samples,
    };
    let t = Instant::now();
    let pb = bar("predict");
    let (goals, predicted) = cached_goals(&model, &set, &picked, &key, ckpt, &pb)?;
    pb.finish();
    println!(
        "{} pairs picked: {} read from the cache in {}, {predicted} predicted ({} draws, {} steps) in {:.1} min",
        picked.len(),
        picked.len() - predicted,
        ckpt.display(),
        args.goal_samples,
        args.goal_steps,
        t.elapsed().as_secs_f64() / 60.0
    );
    let predict_seconds = t.elapsed().as_secs_f64();
    let pb = bar("goal decoder");
    let mut vae_config = model.config.vae.clone();
    vae_config.decoder_extra_blocks += args.deepen_decoder;
    if let Some(r) = args.refiner {
        if let Some(have) = vae_config.refiner {
            bail!(
                "{} already has a refiner ({} channels, {} blocks); train it without --add-refiner",
                weights.display(),
                have.channels,
                have.blocks
            );
        }
        vae_config.refiner = Some(r);
    }
    let (_vae, _vm, ema, report) = train_goal_decoder(
        &set,
        &goals,
        vae_config.clone(),
        &weights.join(VAE_FILE),
        &opts,
        ckpt,
        &pb,
    )?;
    pb.finish();
    println!("{}", training_summary("goal decoder", &report));
    let unet_path = weights.join(UNET_FILE);
    let unet_tensors = candle_core::safetensors::load(&unet_path, &Device::Cpu)
        .with_context(|| format!("reading {}", unet_path.display()))?;
    let mut config = model.config.clone();
    config.vae = vae_config;
    config.format_version = FORMAT_VERSION;
    let mut record = training_record::read(weights, CONFIG_FILE, TRAINING_RECORD_FILE)?;
    // A chain of runs keeps every earlier run's record, oldest first.
    if let Some(earlier) = record.get("goal_decoder").cloned() {
        let mut runs = match record.get("goal_decoder_earlier") {
            Some(serde_json::Value::Array(v)) => v.clone(),
            _ => Vec::new(),
        };
        runs.push(earlier);
        record["goal_decoder_earlier"] = serde_json::Value::Array(runs);
    }
    record["goal_decoder"] = serde_json::json!({
        "command": std::env::args().collect::<Vec<_>>().join(" "),
        "from": weights.display().to_string(),
        "data": data.display().to_string(),
        "split": sp.description,
        "pairs": picked.len(),
        "pairs_seed": args.pairs_seed,
        "first_pair_fraction": args.first_pair_fraction,
        "goal_steps": args.goal_steps,
        "goal_samples": args.goal_samples,
        "deepen_decoder": args.deepen_decoder,
        "add_refiner": args.refiner,
        "predict_seconds": predict_seconds,
        "options": opts,
        "report": report,
        "machine": format!("{} threads", rayon::current_num_threads()),
        "total_seconds": t_all.elapsed().as_secs_f64(),
    });
    save_weights(out, &config, &ema.tensors(), &unet_tensors)?;
    training_record::write(out, TRAINING_RECORD_FILE, &record)?;
    println!(
        "wrote {} in {:.1} min total (evaluate it with `eval --weights {}`)",
        out.display(),
        t_all.elapsed().as_secs_f64() / 60.0,
        out.display()
    );
    Ok(())
}

/// The name of `eval --train-probe`'s set of training trials.
const TRAIN_PROBE: &str = "train";

/// How an evaluation sampled its goals, for the weights' metadata.
fn sampler_description(schedule: &phytac_models::ddim::Schedule, opts: &EvalOptions) -> String {
    format!(
        "DDIM {} steps from t = {}, mean of {} draws",
        opts.steps,
        schedule.start_timestep(),
        opts.samples
    )
}

/// The servo's E_p in `dir` for the goal readout, or `None` (with a
/// message) when `dir` has no `control.json`.
fn load_control_for_readout(dir: &Path) -> Result<Option<ControlModel>> {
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
fn evaluate_tests(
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

fn write_eval(dir: &Path, report: &EvalReport, grid: &[GridRow]) -> Result<()> {
    std::fs::create_dir_all(dir)?;
    std::fs::write(dir.join("metrics.json"), serde_json::to_vec_pretty(report)?)?;
    std::fs::write(dir.join("metrics.md"), markdown(report))?;
    if let Some(img) = grid_image(grid, 3) {
        std::fs::write(dir.join("grid.png"), img.to_png()?)?;
    }
    Ok(())
}

/// Median, and the share at or above 0.9, of the tracks' Spearman values.
fn spearman_summary(v: &[Option<f64>]) -> (Option<f64>, f64, usize) {
    let mut x: Vec<f64> = v.iter().flatten().copied().collect();
    x.sort_by(f64::total_cmp);
    let median = (!x.is_empty()).then(|| x[x.len() / 2]);
    let share = x.iter().filter(|&&r| r >= 0.9).count() as f64 / x.len().max(1) as f64;
    (median, share, x.len())
}

fn monotonicity_table(name: &str, tracks: &[TrackMonotonicity]) -> String {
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

fn d_plot(title: &str, tracks: &[TrackMonotonicity], best: impl Fn(&str) -> Option<u32>) -> String {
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
fn train_encoder(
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
fn control(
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

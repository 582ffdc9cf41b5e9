//! `phytac-ldm goal-decoder`: the VAE's decoder (and the refiner) trained on
//! the U-Net's predicted goals.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::Device;
use phytac_dataset::Dataset;
use phytac_train::record as training_record;

use phytac_models::phy_ldm::{
    save_weights, PhyLdm, CONFIG_FILE, DEFAULT_DDIM_STEPS, DEFAULT_GOAL_SAMPLES, FORMAT_VERSION,
    TRAINING_RECORD_FILE, UNET_FILE, VAE_FILE,
};
use phytac_models::refiner::RefinerConfig;
use phytac_train::tensors::TensorSet;
use phytac_train::train::TrainOptions;

use crate::common::*;

#[derive(clap::Args)]
pub(crate) struct Args {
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
}

impl Args {
    pub(crate) fn run(self) -> Result<()> {
        let Args {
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
        } = self;
        goal_decoder(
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
        )?;
        Ok(())
    }
}

/// What `goal-decoder` predicts its training goals with.
pub(crate) struct GoalDecoderArgs {
    pub(crate) pairs: usize,
    pub(crate) pairs_seed: u64,
    pub(crate) first_pair_fraction: f64,
    pub(crate) goal_steps: usize,
    pub(crate) goal_samples: usize,
    /// Decoder blocks added per level before training.
    pub(crate) deepen_decoder: usize,
    /// A goal refiner added before training.
    pub(crate) refiner: Option<RefinerConfig>,
}

/// `goal-decoder`: predicts (or reads from the checkpoint's cache) the
/// goals of the picked training pairs, trains the decoder on them and
/// writes `out` with the new decoder and `weights`' U-Net and config, the
/// run recorded under `training.goal_decoder`.
pub(crate) fn goal_decoder(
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

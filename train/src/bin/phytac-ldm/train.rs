//! `phytac-ldm train`: the VAE, the U-Net, or both, then the test sets.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::Device;
use indicatif::ProgressBar;
use phytac_dataset::Dataset;
use phytac_models::ddim::Schedule;
use phytac_train::record as training_record;

use phytac_models::phy_ldm::{
    read_config, save_weights, DiffusionTarget, ModelConfig, PhyLdm, DEFAULT_DDIM_STEPS,
    DEFAULT_GOAL_SAMPLES, FORMAT_VERSION, TRAINING_RECORD_FILE, UNET_FILE, VAE_FILE,
};
use phytac_models::unet::UNetConfig;
use phytac_models::vae::VaeConfig;
use phytac_train::eval::EvalOptions;
use phytac_train::tensors::TensorSet;
use phytac_train::train::{
    change_scale, encode_set, latent_scale, train_ldm, train_vae, unet_from_tensors,
    vae_from_tensors, PixelDecoder, TrainOptions,
};

use crate::common::*;

#[derive(clap::Args)]
pub(crate) struct Args {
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
}

impl Args {
    pub(crate) fn run(self) -> Result<()> {
        let Args {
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
        } = self;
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
            let more = Dataset::open(dir).with_context(|| format!("opening {}", dir.display()))?;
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
                global_condition: c.unet.global_condition || add_global_condition || add_lever_arm,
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
        Ok(())
    }
}

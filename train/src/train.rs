//! Training of the VAE (L1 + KL with the linear warm-up of Eq. 3) and of the
//! Phy-LDM U-Net (ε-prediction, Eq. 6) on the frozen VAE: AdamW, EMA,
//! warm-up + cosine learning rate, checkpoints every few hundred steps with
//! exact resume (weights, EMA, optimiser moments, step; the batch stream is a
//! function of (seed, step)), a CSV log of losses.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use indicatif::ProgressBar;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::optim::{learning_rate, AdamW, Ema};
use crate::tensors::TensorSet;
use phytac_models::ddim::Schedule;
use phytac_models::phy_ldm::{normal_vec, DiffusionTarget, ModelError};
use phytac_models::unet::{Condition, UNet, UNetConfig};
use phytac_models::vae::{Vae, VaeConfig};

/// Settings of one training run.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainOptions {
    /// Optimiser steps.
    pub steps: usize,
    /// Samples per step.
    pub batch: usize,
    /// Peak learning rate.
    pub lr: f64,
    /// Warm-up steps of the learning rate.
    pub warmup: usize,
    /// Seed of batches, noise and initialisation order.
    pub seed: u64,
    /// EMA decay.
    pub ema_decay: f64,
    /// Checkpoint every this many steps.
    pub checkpoint_every: usize,
    /// λ_KL of Eq. 3 (VAE only).
    pub kl_weight: f64,
    /// E_warm of Eq. 3 in epochs (VAE only).
    pub kl_warmup_epochs: f64,
    /// Probability of replacing the texture by `<unk>` (U-Net only), so the
    /// unknown token is learned.
    pub texture_dropout: f64,
    /// Probability of hiding the command token (U-Net only), so requests
    /// without a command are served.
    pub command_dropout: f64,
    /// Probability of hiding the lever arm (U-Net only), so data and
    /// requests without one (the real sample) are served. Absent in older
    /// options: 0.
    #[serde(default)]
    pub lever_arm_dropout: f64,
    /// The U-Net's target (U-Net only).
    #[serde(default)]
    pub prediction: phytac_models::ddim::Prediction,
    /// Share of each U-Net batch drawn from the first pair of each
    /// trajectory (x_c at first contact: the query the servo makes, and
    /// the one that must be answered from the physics condition alone),
    /// the rest uniformly from all pairs. U-Net only.
    #[serde(default)]
    pub first_pair_fraction: f64,
    /// What the diffusion samples (U-Net only); see [`change_scale`].
    #[serde(default)]
    pub target: DiffusionTarget,
    /// Train the VAE's decoder alone, the encoder frozen (VAE only): the
    /// latents, and with them a U-Net trained on them, stay valid.
    #[serde(default)]
    pub decoder_only: bool,
    /// Share of the U-Net's timesteps drawn from the `sampler_steps`-step
    /// DDIM schedule's own ([`Schedule::ddim_timesteps`]), the rest
    /// uniformly from all: a network of fixed size spends more of itself
    /// where the sampler asks. 0 (the default) draws all uniformly. U-Net
    /// only.
    #[serde(default)]
    pub sampler_fraction: f64,
    /// DDIM step count whose timesteps `sampler_fraction` draws from. The
    /// trailing schedule's 10 timesteps are a subset of its 20, so 20
    /// serves both. U-Net only.
    #[serde(default = "default_sampler_steps")]
    pub sampler_steps: usize,
    /// Weight of the pixel loss (U-Net only; 0, the default, trains on the
    /// latent loss alone): the mean squared error, in [0, 1] pixel units,
    /// of the goal image that the U-Net's ẑ0 decodes to through the
    /// frozen VAE and the residual decoding, `x_c + D(ẑ_s) − D(z_in)`,
    /// against the true x_s ([`pixel_goal_mse`]). The latent loss weighs
    /// every latent coordinate alike; the decoder does not, and the test
    /// metrics are taken in pixels. Costs one decoder pass forward and
    /// back, and one forward, per step.
    #[serde(default)]
    pub pixel_weight: f64,
    /// How many of each batch's samples the pixel loss decodes (the first
    /// ones; the batch is drawn at random, so they are a random subset);
    /// 0, the default, decodes all. The decoder at full resolution costs
    /// more than the U-Net on the latent, so a share of the batch bounds
    /// the step's cost: with 8 of 32 the U-Net trained at about 70
    /// samples/s on two cores, against about 110 without the pixel loss.
    #[serde(default)]
    pub pixel_samples: usize,
    /// Share of a goal-decoder batch ([`crate::goal_decoder`]) decoded
    /// from the true goal's latent E(x_s) instead of the U-Net's
    /// prediction, so that the decoder keeps decoding true latents (the
    /// servo's goals when a caller supplies the image). Goal decoder only;
    /// absent in older options: 0.
    #[serde(default)]
    pub truth_fraction: f64,
    /// Weight of `1 − SSIM` ([`crate::metrics::ssim_tensor`], the metric's
    /// own SSIM) added to a goal decoder's L1 loss, so that the decoder
    /// learns the local structure the SSIM metric scores and not only the
    /// mean error. Goal decoder only; absent in older options: 0.
    #[serde(default)]
    pub ssim_weight: f64,
    /// Keep the decoder as it is and train only the goal refiner
    /// ([`phytac_models::vae::VaeConfig::refiner`]): the decoded goals are
    /// detached, so a step costs the decoder's forward pass alone. Goal
    /// decoder only; absent in older options: false.
    #[serde(default)]
    pub freeze_decoder: bool,
}

/// The server's 20-step schedule, which holds its default 10 steps too.
fn default_sampler_steps() -> usize {
    20
}

impl TrainOptions {
    /// Defaults for the VAE.
    pub fn vae() -> Self {
        Self {
            steps: 1000,
            batch: 16,
            lr: 1e-3,
            warmup: 100,
            seed: 7,
            ema_decay: 0.999,
            checkpoint_every: 250,
            kl_weight: 1e-4,
            kl_warmup_epochs: 0.5,
            texture_dropout: 0.0,
            command_dropout: 0.0,
            lever_arm_dropout: 0.0,
            prediction: phytac_models::ddim::Prediction::Epsilon,
            first_pair_fraction: 0.0,
            target: DiffusionTarget::Goal,
            decoder_only: false,
            sampler_fraction: 0.0,
            sampler_steps: default_sampler_steps(),
            pixel_weight: 0.0,
            pixel_samples: 0,
            truth_fraction: 0.0,
            ssim_weight: 0.0,
            freeze_decoder: false,
        }
    }

    /// Defaults for the U-Net.
    pub fn ldm() -> Self {
        Self {
            steps: 2500,
            batch: 32,
            lr: 1e-3,
            warmup: 200,
            seed: 11,
            ema_decay: 0.999,
            checkpoint_every: 500,
            kl_weight: 0.0,
            kl_warmup_epochs: 0.0,
            texture_dropout: 0.1,
            command_dropout: 0.3,
            lever_arm_dropout: 0.2,
            prediction: phytac_models::ddim::Prediction::V,
            first_pair_fraction: 0.5,
            target: DiffusionTarget::Goal,
            decoder_only: false,
            sampler_fraction: 0.0,
            sampler_steps: default_sampler_steps(),
            pixel_weight: 0.0,
            pixel_samples: 0,
            truth_fraction: 0.0,
            ssim_weight: 0.0,
            freeze_decoder: false,
        }
    }
}

/// What a run measured.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct TrainReport {
    /// Steps run by this process (after a resume, fewer than the total).
    pub steps_run: usize,
    /// Total steps of the model.
    pub steps_total: usize,
    /// Samples per second of the steps run.
    pub samples_per_second: f64,
    /// Seconds of training in this process.
    pub seconds: f64,
    /// Mean loss over the last 100 steps.
    pub final_loss: f64,
    /// Mean loss over the first 100 steps (of this process).
    pub first_loss: f64,
    /// The U-Net's pixel MSE ([`TrainOptions::pixel_weight`]) over the
    /// first and last 100 steps, when it trained with one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pixel_mse: Option<(f64, f64)>,
}

#[derive(Debug, Serialize, Deserialize)]
pub(crate) struct CheckpointState {
    step: usize,
    options: TrainOptions,
}

/// Where one model's checkpoint lives.
pub(crate) struct Checkpoint {
    pub(crate) dir: PathBuf,
}

impl Checkpoint {
    pub(crate) fn weights(&self) -> PathBuf {
        self.dir.join("model.safetensors")
    }
    pub(crate) fn ema(&self) -> PathBuf {
        self.dir.join("ema.safetensors")
    }
    pub(crate) fn adam(&self) -> PathBuf {
        self.dir.join("adam.safetensors")
    }
    pub(crate) fn state(&self) -> PathBuf {
        self.dir.join("state.json")
    }
    pub(crate) fn log(&self) -> PathBuf {
        self.dir.join("losses.csv")
    }

    pub(crate) fn create(&self) -> Result<(), ModelError> {
        std::fs::create_dir_all(&self.dir).map_err(|source| ModelError::Missing {
            path: self.dir.clone(),
            source,
        })
    }

    pub(crate) fn save(
        &self,
        varmap: &VarMap,
        ema: &Ema,
        adam: &AdamW,
        state: &CheckpointState,
    ) -> Result<(), ModelError> {
        std::fs::create_dir_all(&self.dir).map_err(|source| ModelError::Missing {
            path: self.dir.clone(),
            source,
        })?;
        varmap.save(self.weights())?;
        candle_core::safetensors::save(&ema.tensors(), self.ema())?;
        adam.save(&self.adam())?;
        let json = serde_json::to_vec_pretty(state).map_err(|e| ModelError::Corrupt {
            path: self.state(),
            message: e.to_string(),
        })?;
        std::fs::write(self.state(), json).map_err(|source| ModelError::Missing {
            path: self.state(),
            source,
        })
    }

    /// Saves after `done` steps when a checkpoint is due (every
    /// `checkpoint_every` steps and at the end).
    pub(crate) fn save_if_due(
        &self,
        done: usize,
        opts: &TrainOptions,
        varmap: &VarMap,
        ema: &Ema,
        adam: &AdamW,
    ) -> Result<(), ModelError> {
        if done.is_multiple_of(opts.checkpoint_every.max(1)) || done == opts.steps {
            let state = CheckpointState {
                step: done,
                options: opts.clone(),
            };
            self.save(varmap, ema, adam, &state)?;
        }
        Ok(())
    }

    /// Restores a checkpoint if there is one; returns the step to resume at.
    pub(crate) fn restore(
        &self,
        varmap: &mut VarMap,
        ema: &mut Ema,
        adam: &mut AdamW,
    ) -> Result<usize, ModelError> {
        let Ok(bytes) = std::fs::read(self.state()) else {
            return Ok(0);
        };
        let state: CheckpointState =
            serde_json::from_slice(&bytes).map_err(|e| ModelError::Corrupt {
                path: self.state(),
                message: e.to_string(),
            })?;
        varmap.load(self.weights())?;
        ema.load(&self.ema())?;
        adam.load(&self.adam())?;
        Ok(state.step)
    }
}

/// Overwrites every variable with the tensor of the same name in `init`.
/// Variables whose names start with one of `new_prefixes` may be absent
/// from the file (a path added to a trained architecture) and keep their
/// initialisation; a variable named in `widened` may be a matrix with more
/// columns than the file's (an input added to a trained layer): the file's
/// columns come first and the new ones are zero, so the layer computes what
/// it did. Any other absent name, or a shape mismatch, is an error naming
/// the file. Returns the names of the variables the file lacked.
pub(crate) fn load_init(
    varmap: &mut VarMap,
    init: Option<&Path>,
    new_prefixes: &[&str],
    widened: &[&str],
) -> Result<Vec<String>, ModelError> {
    let Some(path) = init else {
        return Ok(Vec::new());
    };
    let mismatch = |message: String| ModelError::Mismatch {
        path: path.to_path_buf(),
        message,
    };
    let file =
        candle_core::safetensors::load(path, &Device::Cpu).map_err(|e| mismatch(e.to_string()))?;
    let mut fresh = Vec::new();
    let vars = varmap
        .data()
        .lock()
        .map_err(|_| mismatch("variable map poisoned".into()))?;
    for (name, var) in vars.iter() {
        match file.get(name) {
            Some(t) if widened.contains(&name.as_str()) && t.dims() != var.dims() => {
                let (rows, cols) = var.dims2().map_err(|e| mismatch(format!("{name}: {e}")))?;
                let widen = || -> candle_core::Result<Tensor> {
                    let (r, c) = t.dims2()?;
                    if r != rows || c > cols {
                        candle_core::bail!("{:?} cannot widen to {:?}", t.dims(), var.dims());
                    }
                    Tensor::cat(
                        &[t, &Tensor::zeros((rows, cols - c), t.dtype(), t.device())?],
                        1,
                    )
                };
                let w = widen().map_err(|e| mismatch(format!("{name}: {e}")))?;
                var.set(&w).map_err(|e| mismatch(format!("{name}: {e}")))?
            }
            Some(t) => var.set(t).map_err(|e| mismatch(format!("{name}: {e}")))?,
            None if new_prefixes.iter().any(|p| name.starts_with(p)) => fresh.push(name.clone()),
            None => return Err(mismatch(format!("no tensor {name}"))),
        }
    }
    Ok(fresh)
}

/// Zeroes the ending variables ([`phytac_models::unet::BLOCK_OUTPUTS`]) of the
/// blocks that `fresh` (from [`load_init`]) shows were added under
/// `prefix` ([`phytac_models::unet::DEPTH_VARS`], [`phytac_models::vae::DECODER_DEPTH_VARS`]),
/// so that each starts as the identity and the deepened network computes
/// what the trained one did. O(new variables).
pub(crate) fn start_new_blocks_at_identity(
    varmap: &VarMap,
    fresh: &[String],
    prefix: &str,
) -> Result<(), ModelError> {
    let vars = varmap
        .data()
        .lock()
        .map_err(|_| ModelError::Input("variable map poisoned".into()))?;
    for name in fresh.iter().filter(|n| {
        n.starts_with(prefix)
            && phytac_models::unet::BLOCK_OUTPUTS
                .iter()
                .any(|s| n.ends_with(s))
    }) {
        if let Some(var) = vars.get(name) {
            var.set(&var.as_tensor().zeros_like()?)?;
        }
    }
    Ok(())
}

pub(crate) fn append_log(path: &Path, header: &str, line: &str) -> Result<(), ModelError> {
    let new = !path.exists();
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|source| ModelError::Missing {
            path: path.to_path_buf(),
            source,
        })?;
    let io = |source| ModelError::Missing {
        path: path.to_path_buf(),
        source,
    };
    if new {
        writeln!(f, "{header}").map_err(io)?;
    }
    writeln!(f, "{line}").map_err(io)
}

pub(crate) fn step_rng(seed: u64, step: usize) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ step as u64)
}

fn randn(rng: &mut ChaCha8Rng, dims: &[usize], device: &Device) -> Result<Tensor, ModelError> {
    let n = dims.iter().product();
    Ok(Tensor::from_vec(normal_vec(rng, n), dims, device)?)
}

/// Trains the VAE on every image of `set` (tactile frames and contact-depth
/// images alike: both are encoded at inference). Checkpoints go to
/// `ckpt_dir/vae`; an existing checkpoint there is resumed.
///
/// `init`, when given, is a safetensors file of the same architecture to
/// start from (fine-tuning) instead of a random initialisation.
pub fn train_vae(
    set: &TensorSet,
    config: VaeConfig,
    opts: &TrainOptions,
    ckpt_dir: &Path,
    init: Option<&Path>,
    progress: &ProgressBar,
) -> Result<(Vae, VarMap, Ema, TrainReport), ModelError> {
    let device = Device::Cpu;
    let mut varmap = VarMap::new();
    let vae = Vae::new(
        VarBuilder::from_varmap(&varmap, DType::F32, &device),
        config,
    )?;
    load_init(&mut varmap, init, &[], &[])?;
    let mut adam = AdamW::new(&varmap, 0.0)?;
    let mut ema = Ema::new(&varmap, opts.ema_decay)?;
    let ckpt = Checkpoint {
        dir: ckpt_dir.join("vae"),
    };
    ckpt.create()?;
    let start = ckpt.restore(&mut varmap, &mut ema, &mut adam)?;
    let n_images = set.images.len().max(1);
    progress.set_length(opts.steps as u64);
    progress.set_position(start as u64);
    let t0 = Instant::now();
    let mut losses = Vec::new();
    let [c, h, w] = {
        let f = vae.config.downsampling();
        [vae.config.latent_channels, set.height / f, set.width / f]
    };
    for step in start..opts.steps {
        let mut rng = step_rng(opts.seed, step);
        let idx: Vec<usize> = (0..opts.batch)
            .map(|_| rng.random_range(0..n_images))
            .collect();
        let x = set.batch(&idx, &device)?;
        let eps = randn(&mut rng, &[opts.batch, c, h, w], &device)?;
        let out = if opts.decoder_only {
            vae.forward_train_decoder(&x, &eps)?
        } else {
            vae.forward_train(&x, &eps)?
        };
        let l1 = (out.reconstruction - &x)?.abs()?.mean_all()?;
        let epoch = (step * opts.batch) as f64 / n_images as f64;
        let w_kl = if opts.kl_warmup_epochs > 0.0 {
            (epoch / opts.kl_warmup_epochs).min(1.0) * opts.kl_weight
        } else {
            opts.kl_weight
        };
        let loss = (&l1 + (&out.kl * w_kl)?)?;
        let lr = learning_rate(step, opts.steps, opts.warmup, opts.lr, 0.05);
        adam.backward_step(&loss, lr)?;
        ema.update(step)?;
        let (l1v, klv, lv) = (
            l1.to_scalar::<f32>()?,
            out.kl.to_scalar::<f32>()?,
            loss.to_scalar::<f32>()?,
        );
        losses.push(f64::from(lv));
        append_log(
            &ckpt.log(),
            "step,loss,l1,kl,kl_weight,lr",
            &format!("{step},{lv},{l1v},{klv},{w_kl},{lr}"),
        )?;
        progress.set_message(format!("L1 {l1v:.4} KL {klv:.3}"));
        progress.inc(1);
        ckpt.save_if_due(step + 1, opts, &varmap, &ema, &adam)?;
    }
    let report = report(&losses, opts, t0);
    Ok((vae, varmap, ema, report))
}

pub(crate) fn report(losses: &[f64], opts: &TrainOptions, t0: Instant) -> TrainReport {
    let seconds = t0.elapsed().as_secs_f64();
    // A fold from +0, not `sum` (which starts at −0): no steps reads 0.
    let mean = |s: &[f64]| s.iter().fold(0.0, |a, b| a + b) / s.len().max(1) as f64;
    let k = losses.len().min(100);
    TrainReport {
        steps_run: losses.len(),
        steps_total: opts.steps,
        samples_per_second: (losses.len() * opts.batch) as f64 / seconds.max(1e-9),
        seconds,
        final_loss: mean(&losses[losses.len() - k..]),
        first_loss: mean(&losses[..k]),
        pixel_mse: None,
    }
}

/// Latents of every image of a set through a frozen VAE (scaled by
/// `latent_scale`), `[N, C_z, h, w]`, in batches of 64.
pub fn encode_set(
    vae: &Vae,
    set: &TensorSet,
    latent_scale: f64,
    progress: &ProgressBar,
) -> Result<Tensor, ModelError> {
    let device = Device::Cpu;
    let n = set.images.len();
    progress.set_length(n as u64);
    let mut parts = Vec::new();
    let mut i = 0;
    while i < n {
        let idx: Vec<usize> = (i..(i + 64).min(n)).collect();
        let z = vae.encode(&set.batch(&idx, &device)?)?.detach();
        parts.push((z * latent_scale)?);
        progress.inc(idx.len() as u64);
        i += idx.len();
    }
    Ok(Tensor::cat(&parts, 0)?)
}

/// `1 / std` of the latents of a sample of a set's images: the scale that
/// gives the diffusion unit-variance data.
pub fn latent_scale(vae: &Vae, set: &TensorSet) -> Result<f64, ModelError> {
    let device = Device::Cpu;
    let n = set.images.len();
    let stride = (n / 512).max(1);
    let idx: Vec<usize> = (0..n).step_by(stride).collect();
    let mut sum = 0.0f64;
    let mut sq = 0.0f64;
    let mut count = 0usize;
    for chunk in idx.chunks(64) {
        let z = vae.encode(&set.batch(chunk, &device)?)?;
        let v = z.flatten_all()?.to_vec1::<f32>()?;
        for x in v {
            sum += f64::from(x);
            sq += f64::from(x) * f64::from(x);
            count += 1;
        }
    }
    let mean = sum / count.max(1) as f64;
    let var = (sq / count.max(1) as f64 - mean * mean).max(1e-12);
    Ok(1.0 / var.sqrt())
}

/// `1 / RMS(z_s − z_in)` of scaled latents (`latents[i]` of
/// `set.images[i]`) over the pairs as [`train_ldm`] draws them: a share
/// `first_pair_fraction` from first-contact pairs, the rest from all
/// pairs. The scale of [`DiffusionTarget::Change`]. Cost: one pass over
/// the latents of every pair.
pub fn change_scale(
    set: &TensorSet,
    latents: &Tensor,
    first_pair_fraction: f64,
) -> Result<f64, ModelError> {
    let per_image = latents.flatten_from(1)?.to_vec2::<f32>()?;
    let second_moment = |pairs: &mut dyn Iterator<Item = usize>| -> Result<f64, ModelError> {
        let (mut sq, mut count) = (0.0f64, 0usize);
        for p in pairs {
            let pair = &set.pairs[p];
            let (Some(s), Some(c)) = (per_image.get(pair.x_s), per_image.get(pair.x_c)) else {
                return Err(ModelError::Input(format!(
                    "pair {p}: image index past the {} latents",
                    per_image.len()
                )));
            };
            sq += s
                .iter()
                .zip(c)
                .map(|(&s, &c)| (f64::from(s) - f64::from(c)).powi(2))
                .sum::<f64>();
            count += s.len();
        }
        Ok(sq / count.max(1) as f64)
    };
    let firsts = set.first_contact_pairs();
    let all = second_moment(&mut (0..set.pairs.len()))?;
    let var = if firsts.is_empty() {
        all
    } else {
        let f = first_pair_fraction.clamp(0.0, 1.0);
        f * second_moment(&mut firsts.into_iter())? + (1.0 - f) * all
    };
    if !(var.is_finite() && var > 0.0) {
        return Err(ModelError::Input(format!(
            "the goal and first-contact latents do not differ (mean square {var})"
        )));
    }
    Ok(1.0 / var.sqrt())
}

/// Condition tensors of a batch of pairs, with the training dropouts.
pub fn pair_condition(
    set: &TensorSet,
    pairs: &[usize],
    config: &UNetConfig,
    rng: &mut ChaCha8Rng,
    opts: &TrainOptions,
    device: &Device,
) -> Result<Condition, ModelError> {
    let b = pairs.len();
    let mut mass = Vec::with_capacity(b);
    let mut tex = Vec::with_capacity(b);
    let mut cmd = Vec::with_capacity(b);
    let mut lever = Vec::with_capacity(b);
    for &p in pairs {
        let pr = &set.pairs[p];
        mass.push(pr.mass_g);
        tex.push(if rng.random::<f64>() < opts.texture_dropout {
            0
        } else {
            config.texture_index(&pr.texture)
        });
        let keep = rng.random::<f64>() >= opts.command_dropout;
        cmd.push(pr.command_mm.filter(|_| keep));
        let keep = rng.random::<f64>() >= opts.lever_arm_dropout;
        lever.push(pr.lever_arm_mm.filter(|_| keep));
    }
    Ok(Condition {
        mass_g: Tensor::from_vec(mass, b, device)?,
        texture: Tensor::from_vec(tex, b, device)?,
        command: Some(Condition::optional(&cmd, device)?),
        lever_arm: Some(Condition::optional(&lever, device)?),
    })
}

/// Trains the U-Net and its condition embedder with ε-prediction (Eq. 6) on
/// precomputed scaled latents (`latents[i]` of `set.images[i]`), per-sample
/// timesteps (uniform, or partly the sampler's: `opts.sampler_fraction`).
/// Checkpoints go to `ckpt_dir/ldm`.
/// `init` as for [`train_vae`].
/// With `opts.pixel_weight > 0` it needs `pixel`, the frozen VAE the
/// latents came from.
#[allow(clippy::too_many_arguments)]
pub fn train_ldm(
    set: &TensorSet,
    latents: &Tensor,
    config: UNetConfig,
    schedule: &Schedule,
    opts: &TrainOptions,
    ckpt_dir: &Path,
    init: Option<&Path>,
    pixel: Option<PixelDecoder<'_>>,
    progress: &ProgressBar,
) -> Result<(UNet, VarMap, Ema, TrainReport), ModelError> {
    let device = Device::Cpu;
    let pixel = match (opts.pixel_weight > 0.0, pixel) {
        (false, _) => None,
        (true, Some(p)) => Some(p),
        (true, None) => {
            return Err(ModelError::Input(
                "a pixel loss weight needs the frozen VAE to decode through".into(),
            ))
        }
    };
    let mut varmap = VarMap::new();
    let unet = UNet::new(
        VarBuilder::from_varmap(&varmap, DType::F32, &device),
        config,
    )?;
    let fresh = load_init(
        &mut varmap,
        init,
        &[
            phytac_models::unet::GLOBAL_CONDITION_VARS,
            phytac_models::unet::LEVER_ARM_VARS,
            phytac_models::unet::DEPTH_VARS,
        ],
        &[phytac_models::unet::GLOBAL_CONDITION_WEIGHT],
    )?;
    start_new_blocks_at_identity(&varmap, &fresh, phytac_models::unet::DEPTH_VARS)?;
    let mut adam = AdamW::new(&varmap, 1e-4)?;
    let mut ema = Ema::new(&varmap, opts.ema_decay)?;
    let ckpt = Checkpoint {
        dir: ckpt_dir.join("ldm"),
    };
    ckpt.create()?;
    let start = ckpt.restore(&mut varmap, &mut ema, &mut adam)?;
    let n_pairs = set.pairs.len();
    if n_pairs == 0 {
        return Err(ModelError::Input("no training pairs".into()));
    }
    progress.set_length(opts.steps as u64);
    progress.set_position(start as u64);
    let t0 = Instant::now();
    let mut losses = Vec::new();
    let mut pixel_losses = Vec::new();
    let dims = latents.dims().to_vec();
    let firsts = set.first_contact_pairs();
    let sampler_ts = schedule.ddim_timesteps(opts.sampler_steps);
    for step in start..opts.steps {
        let mut rng = step_rng(opts.seed, step);
        let pairs: Vec<usize> = (0..opts.batch)
            .map(|_| {
                if !firsts.is_empty() && rng.random::<f64>() < opts.first_pair_fraction {
                    firsts[rng.random_range(0..firsts.len())]
                } else {
                    rng.random_range(0..n_pairs)
                }
            })
            .collect();
        let gather = |f: &dyn Fn(usize) -> usize| -> Result<Tensor, ModelError> {
            let idx: Vec<u32> = pairs.iter().map(|&p| f(p) as u32).collect();
            let idx = Tensor::from_vec(idx, pairs.len(), &device)?;
            Ok(latents.index_select(&idx, 0)?)
        };
        let z_in = gather(&|p| set.pairs[p].x_c)?;
        let z0 = opts
            .target
            .to_diffused(&gather(&|p| set.pairs[p].x_s)?, &z_in)?;
        let z_cdp = gather(&|p| set.pairs[p].depth)?;
        let ts = draw_timesteps(
            &mut rng,
            opts.batch,
            schedule.len(),
            &sampler_ts,
            opts.sampler_fraction,
        );
        let mut shape = dims.clone();
        shape[0] = opts.batch;
        let eps = randn(&mut rng, &shape, &device)?;
        let z_t = schedule.add_noise(&z0, &eps, &ts)?;
        let cond = pair_condition(set, &pairs, &unet.config, &mut rng, opts, &device)?;
        let t = Tensor::from_vec(
            ts.iter().map(|&t| t as f32).collect::<Vec<_>>(),
            opts.batch,
            &device,
        )?;
        let target = match opts.prediction {
            phytac_models::ddim::Prediction::Epsilon => eps,
            phytac_models::ddim::Prediction::V => schedule.velocity(&z0, &eps, &ts)?,
        };
        let lr = learning_rate(step, opts.steps, opts.warmup, opts.lr, 0.05);
        match pixel {
            None => {
                let (lv, grads) =
                    latent_loss_in_lanes(&unet, &[z_t, t, z_in, z_cdp, target], &cond)?;
                adam.step_weighted(&grads, lr)?;
                losses.push(f64::from(lv));
                append_log(&ckpt.log(), "step,loss,lr", &format!("{step},{lv},{lr}"))?;
                progress.set_message(format!("MSE {lv:.4}"));
            }
            Some(decoder) => {
                let ctx = unet.embedder.forward(&cond)?;
                let pred = unet.forward(&z_t, &t, &z_in, &z_cdp, &ctx)?;
                let latent_loss = (&pred - &target)?.sqr()?.mean_all()?;
                let lv = latent_loss.to_scalar::<f32>()?;
                losses.push(f64::from(lv));
                let z0_hat = match opts.prediction {
                    phytac_models::ddim::Prediction::Epsilon => {
                        schedule.z0_from_eps(&z_t, &pred, &ts)?
                    }
                    phytac_models::ddim::Prediction::V => {
                        schedule.z0_from_velocity(&z_t, &pred, &ts)?
                    }
                };
                let k = match opts.pixel_samples {
                    0 => opts.batch,
                    k => k.min(opts.batch),
                };
                let images = |f: &dyn Fn(usize) -> usize| -> Result<Tensor, ModelError> {
                    let idx: Vec<usize> = pairs[..k].iter().map(|&p| f(p)).collect();
                    Ok(set.batch(&idx, &device)?)
                };
                let pixel_mse = pixel_goal_mse(
                    decoder,
                    &opts.target,
                    &z0_hat.narrow(0, 0, k)?,
                    &z_in.narrow(0, 0, k)?,
                    &images(&|p| set.pairs[p].x_c)?,
                    &images(&|p| set.pairs[p].x_s)?,
                )?;
                let loss = (&latent_loss + (&pixel_mse * opts.pixel_weight)?)?;
                adam.backward_step(&loss, lr)?;
                let pv = pixel_mse.to_scalar::<f32>()?;
                pixel_losses.push(f64::from(pv));
                append_log(
                    &ckpt.log(),
                    "step,loss,lr,pixel_mse",
                    &format!("{step},{lv},{lr},{pv}"),
                )?;
                progress.set_message(format!("MSE {lv:.4}, pixel RMSE {:.4}", pv.sqrt()));
            }
        }
        ema.update(step)?;
        progress.inc(1);
        ckpt.save_if_due(step + 1, opts, &varmap, &ema, &adam)?;
    }
    let mut report = report(&losses, opts, t0);
    if !pixel_losses.is_empty() {
        let first = self::report(&pixel_losses, opts, t0);
        report.pixel_mse = Some((first.first_loss, first.final_loss));
    }
    Ok((unet, varmap, ema, report))
}

/// The U-Net's latent loss on a batch (`[z_t, t, z_in, z_cdp, target]`,
/// the rows of `cond`), the mean squared error of its prediction, with the
/// batch's rows split over the compute lanes: each part's forward and
/// backward run on one thread ([`phytac_models::compute::run_in_lanes`]), which
/// two cores do at about the speed of one each, where splitting every op
/// of the whole batch gained little. Returns the batch's mean loss and each
/// part's gradients weighted by its share of the rows, whose sum is the
/// whole batch's gradient ([`AdamW::step_weighted`]).
pub fn latent_loss_in_lanes(
    unet: &UNet,
    rows: &[Tensor; 5],
    cond: &Condition,
) -> Result<(f32, Vec<(f64, GradStore)>), ModelError> {
    loss_in_lanes(rows[0].dim(0)?, |start, len| {
        let [z_t, t, z_in, z_cdp, target] = rows.each_ref().map(|x| x.narrow(0, start, len));
        let ctx = unet.embedder.forward(&cond.narrow(start, len)?)?;
        let pred = unet.forward(&z_t?, &t?, &z_in?, &z_cdp?, &ctx)?;
        Ok((&pred - &target?)?.sqr()?.mean_all()?)
    })
}

/// The mean loss of a batch of `rows` rows, split into one share per
/// compute lane: `part_loss(start, len)` gives the mean loss of rows
/// `start..start + len`, and each share's forward and backward run on its
/// own lane ([`phytac_models::compute::run_in_lanes`]). Returns the batch's mean
/// loss and each share's gradients weighted by its share of the rows,
/// whose sum is the whole batch's gradient ([`AdamW::step_weighted`]).
pub fn loss_in_lanes(
    rows: usize,
    part_loss: impl Fn(usize, usize) -> Result<Tensor, ModelError> + Sync,
) -> Result<(f32, Vec<(f64, GradStore)>), ModelError> {
    let lanes = phytac_models::compute::lane_count().clamp(1, rows.max(1));
    let parts = phytac_models::compute::run_in_lanes(
        phytac_models::compute::shares(rows, lanes),
        |(start, len)| -> Result<(f64, f32, GradStore), ModelError> {
            let loss = part_loss(start, len)?;
            let share = len as f64 / rows.max(1) as f64;
            Ok((share, loss.to_scalar::<f32>()?, loss.backward()?))
        },
    );
    let mut mean = 0.0;
    let mut grads = Vec::with_capacity(parts.len());
    for part in parts {
        let (share, loss, g) = part?;
        mean += share * f64::from(loss);
        grads.push((share, g));
    }
    Ok((mean as f32, grads))
}

/// The frozen VAE a U-Net's pixel loss decodes through
/// ([`TrainOptions::pixel_weight`]), and the scale of the latents it
/// trains on (`latent_scale · E(x)`).
#[derive(Debug, Clone, Copy)]
pub struct PixelDecoder<'a> {
    /// The VAE the latents came from.
    pub vae: &'a Vae,
    /// The config's `latent_scale`.
    pub latent_scale: f64,
}

/// Mean squared error, in [0, 1] pixel units, of the goal images that
/// diffused samples `z0_hat` decode to under the residual decoding,
/// `x_c + D(ẑ_s) − D(z_in)` (refined, when the VAE has a refiner),
/// against the true `x_s` (both `[B, 3, H, W]` in [−1, 1], as
/// [`crate::tensors::rgb_batch_to_tensor`] gives them); `z0_hat` and
/// `z_in` are scaled latents. The gradient reaches `z0_hat` through the
/// decoder (and the refiner); the VAE's weights are constants. Cost: two
/// decoder passes and one refiner pass.
pub fn pixel_goal_mse(
    decoder: PixelDecoder<'_>,
    target: &DiffusionTarget,
    z0_hat: &Tensor,
    z_in: &Tensor,
    x_c: &Tensor,
    x_s: &Tensor,
) -> Result<Tensor, ModelError> {
    let z_s = (target.to_goal(z0_hat, z_in)? / decoder.latent_scale)?;
    let first = decoder
        .vae
        .decode(&(z_in / decoder.latent_scale)?)?
        .detach();
    let goal = ((x_c + decoder.vae.decode(&z_s)?)? - first)?;
    let goal = decoder.vae.refine(x_c, &goal)?;
    // [−1, 1] → [0, 1] halves every difference.
    Ok(((goal - x_s)?.sqr()?.mean_all()? * 0.25)?)
}

/// `batch` training timesteps in `0..steps`: each with probability
/// `fraction` one of `sampler_ts` (none when it is empty), else uniform.
/// With `fraction` 0 or no `sampler_ts` it draws exactly what uniform
/// draws alone would.
fn draw_timesteps(
    rng: &mut ChaCha8Rng,
    batch: usize,
    steps: usize,
    sampler_ts: &[usize],
    fraction: f64,
) -> Vec<usize> {
    (0..batch)
        .map(|_| {
            if fraction > 0.0 && !sampler_ts.is_empty() && rng.random::<f64>() < fraction {
                sampler_ts[rng.random_range(0..sampler_ts.len())]
            } else {
                rng.random_range(0..steps)
            }
        })
        .collect()
}

/// Rebuilds a network from EMA tensors (detached: sampling keeps no graph).
pub fn vae_from_tensors(t: HashMap<String, Tensor>, config: VaeConfig) -> Result<Vae, ModelError> {
    Ok(Vae::new(
        VarBuilder::from_tensors(t, DType::F32, &Device::Cpu),
        config,
    )?)
}

/// Rebuilds the U-Net from EMA tensors.
pub fn unet_from_tensors(
    t: HashMap<String, Tensor>,
    config: UNetConfig,
) -> Result<UNet, ModelError> {
    Ok(UNet::new(
        VarBuilder::from_tensors(t, DType::F32, &Device::Cpu),
        config,
    )?)
}

/// Test helper: every decoder variable of `after` differs from the file
/// `init`, and no encoder variable does (there are some of each).
#[cfg(test)]
pub(crate) fn assert_only_the_decoder_moved(init: &Path, after: &VarMap) -> Result<(), ModelError> {
    let old = candle_core::safetensors::load(init, &Device::Cpu)?;
    let new = after
        .data()
        .lock()
        .map_err(|e| ModelError::Input(e.to_string()))?;
    let (mut encoder, mut decoder) = (0, 0);
    for (name, var) in new.iter() {
        let moved = (var.as_tensor() - &old[name])?
            .abs()?
            .max_all()?
            .to_scalar::<f32>()?;
        if name.starts_with("encoder.") {
            encoder += 1;
            assert_eq!(moved, 0.0, "{name} moved by {moved}");
        } else {
            decoder += 1;
            assert!(name.starts_with("decoder."), "{name}");
            assert!(moved > 0.0, "{name} did not move");
        }
    }
    assert!(encoder > 0 && decoder > 0);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Off, the draws are the uniform ones the trainer always made (a
    /// fine-tuning stage still replays its seed's batches); fully on, every
    /// timestep is one the sampler queries; half on, about half are.
    #[test]
    fn sampler_timesteps_are_drawn_at_their_share() {
        let schedule = Schedule::cosine(1000);
        let sampler = schedule.ddim_timesteps(20);
        let mut a = step_rng(3, 0);
        let mut b = step_rng(3, 0);
        let uniform: Vec<usize> = (0..64).map(|_| a.random_range(0..1000)).collect();
        assert_eq!(draw_timesteps(&mut b, 64, 1000, &[], 0.7), uniform);
        let mut b = step_rng(3, 0);
        assert_eq!(draw_timesteps(&mut b, 64, 1000, &sampler, 0.0), uniform);
        let mut r = step_rng(4, 0);
        let all = draw_timesteps(&mut r, 500, 1000, &sampler, 1.0);
        assert!(all.iter().all(|t| sampler.contains(t)));
        // Every one of the 20 is drawn (500 draws: P(one missing) < 1e-10).
        assert!(sampler.iter().all(|t| all.contains(t)));
        let n = 4000;
        let half = draw_timesteps(&mut r, n, 1000, &sampler, 0.5);
        let hits = half.iter().filter(|t| sampler.contains(t)).count() as f64;
        // Sampler draws plus the uniform ones that land on its 20 of 1000;
        // binomial mean 0.5 + 0.5·0.02, sd ≈ 0.008: ±5 sd.
        let share = hits / n as f64;
        assert!((share - 0.51).abs() < 0.04, "share {share}");
    }

    /// The 10-step schedule's timesteps are among the 20-step one's, so
    /// training on the 20 serves the server's default of 10.
    #[test]
    fn ten_ddim_timesteps_are_among_twenty() {
        let schedule = Schedule::cosine(1000);
        let twenty = schedule.ddim_timesteps(20);
        for t in schedule.ddim_timesteps(10) {
            assert!(twenty.contains(&t), "{t} not among {twenty:?}");
        }
    }

    /// `--init` may lack only the variables of a path added on purpose;
    /// anything else missing is a mismatch naming the file.
    #[test]
    fn init_tolerates_only_the_new_paths_variables() -> Result<(), ModelError> {
        let dev = Device::Cpu;
        let dir = test_dir("init")?;
        let file = dir.join("init.safetensors");
        let old: HashMap<String, Tensor> = [(
            "a.weight".to_string(),
            Tensor::new(&[1f32, 2.0, 3.0], &dev)?,
        )]
        .into();
        candle_core::safetensors::save(&old, &file)?;
        let mut varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let a = vb.get_with_hints(3, "a.weight", candle_nn::Init::Const(0.0))?;
        let _new = vb.get_with_hints(2, "cond_proj.bias", candle_nn::Init::Const(0.0))?;
        load_init(&mut varmap, Some(&file), &["cond_proj."], &[])?;
        assert_eq!(a.to_vec1::<f32>()?, vec![1.0, 2.0, 3.0]);
        match load_init(&mut varmap, Some(&file), &[], &[]) {
            Err(ModelError::Mismatch { path, message }) => {
                assert_eq!(path, file);
                assert!(message.contains("cond_proj.bias"), "{message}");
            }
            other => panic!("expected a mismatch, got {other:?}"),
        }
        let _ = std::fs::remove_dir_all(&dir);
        Ok(())
    }

    /// A fresh per-process temporary folder for one test.
    fn test_dir(tag: &str) -> Result<std::path::PathBuf, ModelError> {
        let dir = std::env::temp_dir().join(format!("phytac-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).map_err(|source| ModelError::Missing {
            path: dir.clone(),
            source,
        })?;
        Ok(dir)
    }

    /// A U-Net small enough to build in a test in milliseconds.
    fn tiny_unet_config() -> phytac_models::unet::UNetConfig {
        phytac_models::unet::UNetConfig {
            latent_channels: 4,
            channels: vec![8, 16],
            context_dim: 8,
            heads: 2,
            time_dim: 8,
            ..phytac_models::unet::UNetConfig::with_textures(&["PLA".into()])
        }
    }

    /// Splitting a batch over the lanes must not change the step: the
    /// shares' weighted gradients sum to the gradient of the whole batch's
    /// mean loss (linearity of the mean), and their weighted losses to its
    /// loss. Every variable is drawn at random, the zero-initialised ones
    /// too, so that their gradients take part; 5 rows split unevenly over
    /// two lanes.
    #[test]
    fn lane_gradients_sum_to_the_whole_batch_gradient() -> Result<(), ModelError> {
        use phytac_models::unet::{Condition, UNet};
        let dev = Device::Cpu;
        let map = VarMap::new();
        let unet = UNet::new(
            VarBuilder::from_varmap(&map, DType::F32, &dev),
            tiny_unet_config(),
        )?;
        for var in map.all_vars() {
            var.set(&Tensor::randn(0f32, 0.3, var.shape(), &dev)?)?;
        }
        let b = 5;
        let z = || Tensor::randn(0f32, 1.0, (b, 4, 8, 14), &dev);
        let rows = [
            z()?,
            Tensor::new(&[5f32, 400.0, 990.0, 120.0, 700.0], &dev)?,
            z()?,
            z()?,
            z()?,
        ];
        let cond = Condition {
            mass_g: Tensor::new(&[20f32, 150.0, 400.0, 60.0, 90.0], &dev)?,
            texture: Tensor::new(&[0u32, 1, 1, 0, 1], &dev)?,
            command: Some(Condition::optional(
                &[None, Some(40.0), Some(12.0), None, Some(3.0)],
                &dev,
            )?),
            lever_arm: Some(Condition::optional(
                &[Some(3.0), None, Some(9.0), Some(1.0), None],
                &dev,
            )?),
        };
        let [z_t, t, z_in, z_cdp, target] = &rows;
        let pred = unet.forward(z_t, t, z_in, z_cdp, &unet.embedder.forward(&cond)?)?;
        let loss = (&pred - target)?.sqr()?.mean_all()?;
        let whole = loss.backward()?;
        let (lane_loss, parts) = latent_loss_in_lanes(&unet, &rows, &cond)?;
        let expected = loss.to_scalar::<f32>()?;
        assert!(
            (lane_loss - expected).abs() <= 1e-5 * expected.abs(),
            "lane loss {lane_loss} against {expected}"
        );
        let weights: f64 = parts.iter().map(|(w, _)| w).sum();
        assert!((weights - 1.0).abs() < 1e-12, "shares sum to {weights}");
        let vars: Vec<(String, candle_core::Var)> = map
            .data()
            .lock()
            .map_err(|_| ModelError::Input("variable map lock".into()))?
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        // A gradient that is zero in exact arithmetic (a per-channel offset
        // right before a group norm of one channel per group) is rounding
        // noise in both sums: its error is judged against the largest
        // gradient, every other one against its own size.
        let mut largest = 0f32;
        for (_, var) in &vars {
            if let Some(g) = whole.get(var) {
                largest = largest.max(g.abs()?.max_all()?.to_scalar::<f32>()?);
            }
        }
        assert!(largest > 0.0, "the whole batch gives no gradient");
        for (name, var) in vars {
            let Some(g) = whole.get(&var) else {
                panic!("{name} got no gradient from the whole batch");
            };
            let mut sum = g.zeros_like()?;
            for (w, store) in &parts {
                if let Some(gi) = store.get(&var) {
                    sum = (sum + (gi * *w)?)?;
                }
            }
            let scale = g.abs()?.max_all()?.to_scalar::<f32>()?;
            let diff = (&sum - g)?.abs()?.max_all()?.to_scalar::<f32>()?;
            assert!(
                diff <= 1e-4 * scale + 1e-6 * largest,
                "{name}: the lanes' gradient differs by {diff} (scale {scale})"
            );
        }
        Ok(())
    }

    /// Trained weights without the lever arm, loaded into a U-Net that
    /// takes it (the new embedder fresh, the global path's weight widened
    /// by zero columns), compute exactly what they did, whatever lever arm
    /// is given; and the widened weight keeps the file's columns.
    #[test]
    fn adding_the_lever_arm_to_trained_weights_keeps_their_function() -> Result<(), ModelError> {
        use phytac_models::unet::{Condition, UNet, UNetConfig};
        let dev = Device::Cpu;
        let dir = test_dir("lever")?;
        let cfg = tiny_unet_config();
        let old_cfg = UNetConfig {
            lever_arm_scale_mm: None,
            ..cfg.clone()
        };
        let old_map = VarMap::new();
        let old = UNet::new(VarBuilder::from_varmap(&old_map, DType::F32, &dev), old_cfg)?;
        // A trained global path: non-zero, so a wrong column order shows.
        for (name, var) in old_map.data().lock().expect("varmap lock").iter() {
            if name == phytac_models::unet::GLOBAL_CONDITION_WEIGHT {
                var.set(&Tensor::randn(0f32, 0.1, var.shape(), &dev)?)?;
            }
        }
        let file = dir.join("old.safetensors");
        old_map.save(&file)?;
        let mut new_map = VarMap::new();
        let new = UNet::new(VarBuilder::from_varmap(&new_map, DType::F32, &dev), cfg)?;
        load_init(
            &mut new_map,
            Some(&file),
            &[
                phytac_models::unet::GLOBAL_CONDITION_VARS,
                phytac_models::unet::LEVER_ARM_VARS,
            ],
            &[phytac_models::unet::GLOBAL_CONDITION_WEIGHT],
        )?;
        let b = 3;
        let z = || Tensor::randn(0f32, 1.0, (b, 4, 8, 14), &dev);
        let (z_t, z_in, z_cdp) = (z()?, z()?, z()?);
        let t = Tensor::new(&[5f32, 400.0, 990.0], &dev)?;
        let cond = |lever| -> candle_core::Result<Condition> {
            Ok(Condition {
                mass_g: Tensor::new(&[20f32, 150.0, 400.0], &dev)?,
                texture: Tensor::new(&[0u32, 1, 1], &dev)?,
                command: None,
                lever_arm: lever,
            })
        };
        let before = old.forward(
            &z_t,
            &t,
            &z_in,
            &z_cdp,
            &old.embedder.forward(&cond(None)?)?,
        )?;
        for lever in [
            None,
            Some(Condition::optional(&[Some(0.0), Some(7.5), None], &dev)?),
        ] {
            let ctx = new.embedder.forward(&cond(lever)?)?;
            assert_eq!(ctx.dim(1)?, 4);
            let after = new.forward(&z_t, &t, &z_in, &z_cdp, &ctx)?;
            let diff = (&after - &before)?.abs()?.max_all()?.to_scalar::<f32>()?;
            assert_eq!(diff, 0.0, "the widened U-Net changed its output by {diff}");
        }
        let file_w = candle_core::safetensors::load(&file, &dev)?;
        let old_w = &file_w[phytac_models::unet::GLOBAL_CONDITION_WEIGHT];
        let data = new_map.data().lock().expect("varmap lock");
        let new_w = data[phytac_models::unet::GLOBAL_CONDITION_WEIGHT].as_tensor();
        let (rows, cols) = old_w.dims2()?;
        assert_eq!(new_w.dims2()?, (rows, cols * 4 / 3));
        let kept = (new_w.narrow(1, 0, cols)? - old_w)?.abs()?.max_all()?;
        assert_eq!(kept.to_scalar::<f32>()?, 0.0);
        let added = new_w.narrow(1, cols, cols / 3)?.abs()?.max_all()?;
        assert_eq!(added.to_scalar::<f32>()?, 0.0);
        drop(data);
        let _ = std::fs::remove_dir_all(&dir);
        Ok(())
    }

    /// Trained weights loaded into a U-Net with an extra block per level
    /// compute exactly what they did (each new block starts as the
    /// identity), while the new blocks' inner variables keep a random
    /// initialisation (else their gradients would stay zero after the
    /// first step too) and a gradient step moves their ending variables.
    #[test]
    fn deepening_trained_weights_keeps_their_function() -> Result<(), ModelError> {
        use phytac_models::unet::{Condition, UNet, UNetConfig, BLOCK_OUTPUTS, DEPTH_VARS};
        let dev = Device::Cpu;
        let dir = test_dir("deepen")?;
        let cfg = tiny_unet_config();
        let old_map = VarMap::new();
        let old = UNet::new(
            VarBuilder::from_varmap(&old_map, DType::F32, &dev),
            cfg.clone(),
        )?;
        let file = dir.join("old.safetensors");
        old_map.save(&file)?;
        let mut new_map = VarMap::new();
        let deep_cfg = UNetConfig {
            extra_blocks: 1,
            ..cfg
        };
        let new = UNet::new(
            VarBuilder::from_varmap(&new_map, DType::F32, &dev),
            deep_cfg,
        )?;
        let fresh = load_init(&mut new_map, Some(&file), &[DEPTH_VARS], &[])?;
        // Two levels, down and up, one residual and one transformer block each.
        assert_eq!(
            fresh
                .iter()
                .filter(|n| BLOCK_OUTPUTS.iter().any(|s| n.ends_with(s)))
                .count(),
            4 * BLOCK_OUTPUTS.len()
        );
        start_new_blocks_at_identity(&new_map, &fresh, DEPTH_VARS)?;
        let b = 3;
        let z = || Tensor::randn(0f32, 1.0, (b, 4, 8, 14), &dev);
        let (z_t, z_in, z_cdp) = (z()?, z()?, z()?);
        let t = Tensor::new(&[5f32, 400.0, 990.0], &dev)?;
        let cond = Condition {
            mass_g: Tensor::new(&[20f32, 150.0, 400.0], &dev)?,
            texture: Tensor::new(&[0u32, 1, 1], &dev)?,
            command: None,
            lever_arm: Some(Condition::optional(&[Some(3.0), None, Some(9.0)], &dev)?),
        };
        let before = old.forward(&z_t, &t, &z_in, &z_cdp, &old.embedder.forward(&cond)?)?;
        let after = new.forward(&z_t, &t, &z_in, &z_cdp, &new.embedder.forward(&cond)?)?;
        let diff = (&after - &before)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert_eq!(diff, 0.0, "the deepened U-Net changed its output by {diff}");
        let loss = after.sqr()?.mean_all()?;
        let grads = loss.backward()?;
        let data = new_map.data().lock().expect("varmap lock");
        for name in &fresh {
            let var = data[name].as_tensor();
            let size = var.abs()?.max_all()?.to_scalar::<f32>()?;
            let ends = BLOCK_OUTPUTS.iter().any(|s| name.ends_with(s));
            if ends {
                assert_eq!(size, 0.0, "{name} does not start at zero");
                let g = grads
                    .get(var)
                    .map_or(Ok(0.0), |g| g.abs()?.max_all()?.to_scalar::<f32>())?;
                assert!(g > 0.0, "{name} receives no gradient");
            } else if name.ends_with("conv1.weight") || name.contains(".q.") {
                assert!(size > 0.0, "{name} is not randomly initialised");
            }
        }
        drop(data);
        let _ = std::fs::remove_dir_all(&dir);
        Ok(())
    }

    /// `decoder_only` moves every decoder variable and no encoder one.
    #[test]
    fn decoder_only_training_leaves_the_encoder_as_it_was() -> Result<(), ModelError> {
        let dir = std::env::temp_dir().join(format!("phytac-dec-{}", std::process::id()));
        let config = VaeConfig {
            in_channels: 3,
            latent_channels: 4,
            channels: vec![8, 8, 8],
            decoder_extra_blocks: 0,
            refiner: None,
        };
        let set = TensorSet {
            width: 8,
            height: 8,
            images: (0..4u8)
                .map(|k| {
                    (0..8 * 8 * 3)
                        .map(|i| (i as u8).wrapping_mul(37).wrapping_add(40 * k))
                        .collect()
                })
                .collect(),
            is_depth: vec![false; 4],
            pairs: Vec::new(),
        };
        let pb = ProgressBar::hidden();
        let mut opts = TrainOptions::vae();
        opts.steps = 0;
        let (_, before, _, _) = train_vae(&set, config.clone(), &opts, &dir.join("a"), None, &pb)?;
        let init = dir.join("init.safetensors");
        before.save(&init)?;
        opts.steps = 3;
        opts.lr = 1e-2;
        opts.warmup = 0;
        opts.decoder_only = true;
        let (_, after, _, _) = train_vae(&set, config, &opts, &dir.join("b"), Some(&init), &pb)?;
        assert_only_the_decoder_moved(&init, &after)?;
        let _ = std::fs::remove_dir_all(&dir);
        Ok(())
    }

    fn pair(trial: usize, frame: u32, x_c: usize, x_s: usize) -> crate::tensors::PairRef {
        crate::tensors::tests::test_pair(trial, 0, frame, x_c, x_s)
    }

    /// The change's scale is 1 / RMS of z_s − z_in, mixing first-contact
    /// and all pairs by the batch's first-pair share, and the goal is
    /// recovered from the scaled change.
    #[test]
    fn change_scale_is_the_inverse_rms_of_the_drawn_changes() -> Result<(), ModelError> {
        let dev = Device::Cpu;
        // Images 0..4 with two-value latents; image 3 is both goals.
        let latents = Tensor::new(&[[1f32, 1.0], [2.0, 0.0], [3.0, 3.0], [3.0, 1.0]], &dev)?
            .reshape((4, 2, 1, 1))?;
        let set = TensorSet {
            width: 1,
            height: 1,
            images: Vec::new(),
            is_depth: Vec::new(),
            // Trial 0: first contact image 0 (frame 1), then image 2; trial 1:
            // first contact image 1.
            pairs: vec![pair(0, 1, 0, 3), pair(0, 2, 2, 3), pair(1, 4, 1, 3)],
        };
        // Squared changes per value: pair 0 (2, 0) → 4, 0; pair 1 (0, −2)
        // → 0, 4; pair 2 (1, 1) → 1, 1. First-contact pairs 0 and 2: mean
        // 6/4; all: 10/6.
        let (first, all): (f64, f64) = (6.0 / 4.0, 10.0 / 6.0);
        for f in [0.0, 0.5, 1.0] {
            let want = 1.0 / (f * first + (1.0 - f) * all).sqrt();
            let got = change_scale(&set, &latents, f)?;
            assert!((got - want).abs() < 1e-12, "fraction {f}: {got} vs {want}");
        }
        let target = DiffusionTarget::Change { scale: 2.0 };
        let (z_s, z_in) = (latents.narrow(0, 3, 1)?, latents.narrow(0, 0, 1)?);
        let r = target.to_diffused(&z_s, &z_in)?;
        assert_eq!(r.flatten_all()?.to_vec1::<f32>()?, vec![4.0, 0.0]);
        let back = target.to_goal(&r, &z_in)?;
        assert_eq!(back.flatten_all()?.to_vec1::<f32>()?, vec![3.0, 1.0]);
        // No change anywhere is refused, not a division by zero.
        let flat = Tensor::ones((4, 2, 1, 1), DType::F32, &dev)?;
        assert!(matches!(
            change_scale(&set, &flat, 0.5),
            Err(ModelError::Input(_))
        ));
        Ok(())
    }
}

//! E_p training: regression of the physical targets, then S_scale.

use std::time::Instant;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{VarBuilder, VarMap};
use indicatif::ProgressBar;
use phytac_image::RgbImage;
use phytac_models::control::{ControlConfig, ControlEncoder, ControlModel};
use phytac_models::phy_ldm::ModelError;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{latent_scale, TrackSet};
use crate::optim::{learning_rate, AdamW};
use phytac_models::pixels::rgb_batch_to_tensor;

/// Settings of E_p training.
#[derive(Debug, Clone, Copy)]
pub struct ControlTrainOptions {
    /// Optimiser steps.
    pub steps: usize,
    /// Frames per step.
    pub batch: usize,
    /// Peak learning rate.
    pub lr: f64,
    /// Seed of the initialisation and the batches.
    pub seed: u64,
    /// Share of the training frames shown through the goal model's VAE
    /// (D(E(x)), when those images are given), with the same targets.
    pub decoded_fraction: f64,
}

impl Default for ControlTrainOptions {
    fn default() -> Self {
        Self {
            steps: 3000,
            batch: 64,
            lr: 2e-3,
            seed: 7,
            decoded_fraction: 0.5,
        }
    }
}

/// Trains E_p on the labelled frames of `set` (MSE on the standardised
/// targets), then sets S_scale from the in-contact training latents.
///
/// `decoded`, when given, holds every frame of `set` through the goal
/// model's VAE (`decoded[i]` of `set.images[i]`); a share
/// `opts.decoded_fraction` of each batch is drawn from it with the frame's
/// own targets. Goals always reach the servo as VAE decodes while live
/// frames never do: this teaches E_p to read both as the state they show,
/// rather than the decoder's blur as a lighter touch.
///
/// A trained E_p with what its training leaves.
pub struct TrainedControl {
    /// The model, S_scale set (A0, B0 still the identity and zero).
    pub model: ControlModel,
    /// Its variables, for saving.
    pub varmap: VarMap,
    /// Loss per step.
    pub losses: Vec<f64>,
    /// The training record (frames, settings, seconds, final loss).
    pub record: serde_json::Value,
}

/// Returns the model, its variables, the loss per step and the record.
pub fn train_control(
    set: &TrackSet,
    decoded: Option<&[RgbImage]>,
    opts: &ControlTrainOptions,
    progress: &ProgressBar,
) -> Result<TrainedControl, ModelError> {
    let device = Device::Cpu;
    if let Some(d) = decoded {
        if d.len() != set.images.len() {
            return Err(ModelError::Input(format!(
                "{} decoded frames for {} frames",
                d.len(),
                set.images.len()
            )));
        }
    }
    let labelled = set.labelled();
    if labelled.is_empty() {
        return Err(ModelError::Input(
            "no frame with simulator truth to train the control encoder on".into(),
        ));
    }
    let mut config = ControlConfig::new(set.width, set.height);
    let n = labelled.len() as f64;
    for k in 0..3 {
        let mean = labelled.iter().map(|(_, t)| t[k]).sum::<f64>() / n;
        let var = labelled
            .iter()
            .map(|(_, t)| (t[k] - mean).powi(2))
            .sum::<f64>()
            / n;
        config.target_mean[k] = mean;
        config.target_std[k] = var.sqrt().max(1e-6);
    }
    let varmap = VarMap::new();
    // Candle's CPU initialisation draws from its own unseeded RNG; the
    // batches are a function of (seed, step).
    let encoder = ControlEncoder::new(
        VarBuilder::from_varmap(&varmap, DType::F32, &device),
        &config,
    )?;
    let mut adam = AdamW::new(&varmap, 1e-4)?;
    progress.set_length(opts.steps as u64);
    let mut losses = Vec::with_capacity(opts.steps);
    let t0 = Instant::now();
    for step in 0..opts.steps {
        let mut rng = ChaCha8Rng::seed_from_u64(opts.seed ^ (step as u64) << 8);
        let pick: Vec<&(usize, [f64; 3])> = (0..opts.batch)
            .map(|_| &labelled[rng.random_range(0..labelled.len())])
            .collect();
        let imgs: Vec<&[u8]> = pick
            .iter()
            .map(|(i, _)| match decoded {
                Some(d) if rng.random::<f64>() < opts.decoded_fraction => d[*i].data.as_slice(),
                _ => set.images[*i].data.as_slice(),
            })
            .collect();
        let x = rgb_batch_to_tensor(&imgs, set.width, set.height, &device)?;
        let y: Vec<f32> = pick
            .iter()
            .flat_map(|(_, t)| {
                (0..3).map(|k| ((t[k] - config.target_mean[k]) / config.target_std[k]) as f32)
            })
            .collect();
        let y = Tensor::from_vec(y, (opts.batch, 3), &device)?;
        let loss = (encoder.forward(&x)? - y)?.sqr()?.mean_all()?;
        adam.backward_step(
            &loss,
            learning_rate(step, opts.steps, opts.steps / 20, opts.lr, 0.02),
        )?;
        let l = f64::from(loss.to_scalar::<f32>()?);
        losses.push(l);
        progress.set_message(format!("MSE {l:.4}"));
        progress.inc(1);
    }
    let mut model = ControlModel::from_parts(config, encoder, &device)?;
    let record = serde_json::json!({
        "frames": labelled.len(),
        "steps": opts.steps,
        "batch": opts.batch,
        "lr": opts.lr,
        "seed": opts.seed,
        "decoded_fraction": decoded.map_or(0.0, |_| opts.decoded_fraction),
        "seconds": t0.elapsed().as_secs_f64(),
        "final_mse_standardised": mean_tail(&losses, 100),
    });
    let scale = latent_scale(&model, set)?;
    model.config.s_scale = scale;
    Ok(TrainedControl {
        model,
        varmap,
        losses,
        record,
    })
}

fn mean_tail(v: &[f64], k: usize) -> f64 {
    let k = k.min(v.len()).max(1);
    v[v.len().saturating_sub(k)..].iter().sum::<f64>() / k as f64
}

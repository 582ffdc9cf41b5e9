//! Whole-network timings of the shipped Phy-LDM architecture (default
//! configs: VAE 3×56×32 → 8×14×8, U-Net 32/64 channels), old (candle's
//! conv2d) and new (the GEMM convolution) side by side in one process, and
//! goal prediction end to end at 10, 20 and 50 DDIM steps, batch 1 and 8.
//! Prints medians in ms; training rows also in samples/s.
//!
//! Run: `cargo bench -p phytac-models --bench networks` (add `-- quick` for
//! fewer repetitions).

use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use phytac_image::RgbImage;
use phytac_models::conv::use_candle_reference;
use phytac_models::phy_ldm::{GoalInput, ModelConfig, PhyLdm, FORMAT_VERSION};
use phytac_models::unet::{Condition, UNet, UNetConfig};
use phytac_models::vae::{Vae, VaeConfig};

fn median_ms(
    mut f: impl FnMut() -> candle_core::Result<()>,
    reps: usize,
) -> candle_core::Result<f64> {
    f()?;
    let mut t = Vec::with_capacity(reps);
    for _ in 0..reps {
        let s = Instant::now();
        f()?;
        t.push(s.elapsed().as_secs_f64() * 1e3);
    }
    t.sort_by(f64::total_cmp);
    Ok(t[t.len() / 2])
}

fn main() -> candle_core::Result<()> {
    phytac_models::compute::init_process().map_err(candle_core::Error::wrap)?;
    phytac_models::compute::run(run)
}

/// The benchmark, on a worker of the compute pool (as the library runs).
fn run() -> candle_core::Result<()> {
    let quick = std::env::args().any(|a| a == "quick");
    let reps = if quick { 3 } else { 9 };
    let dev = Device::Cpu;
    let (w, h) = (32usize, 56usize);
    let vae_map = VarMap::new();
    let vae = Vae::new(
        VarBuilder::from_varmap(&vae_map, DType::F32, &dev),
        VaeConfig::default(),
    )?;
    let textures: Vec<String> = ["PLA", "Peel", "Steel"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    let zc = VaeConfig::default().latent_channels;
    let mut unet_cfg = UNetConfig {
        latent_channels: zc,
        ..UNetConfig::with_textures(&textures)
    };
    // Architecture probes: PHYTAC_UNET_CHANNELS=32,64.
    if let Ok(ch) = std::env::var("PHYTAC_UNET_CHANNELS") {
        unet_cfg.channels = ch.split(',').filter_map(|c| c.parse().ok()).collect();
    }
    // Depth probes: PHYTAC_UNET_EXTRA_BLOCKS=1 is the shipped U-Net's.
    if let Some(n) = std::env::var("PHYTAC_UNET_EXTRA_BLOCKS")
        .ok()
        .and_then(|n| n.parse().ok())
    {
        unet_cfg.extra_blocks = n;
    }
    // `-- goal`: skip the candle-conv comparison (only the training steps
    // in lanes, the U-Net steps and goal prediction).
    let goal_only = std::env::args().any(|a| a == "goal");
    let unet_map = VarMap::new();
    let unet = UNet::new(
        VarBuilder::from_varmap(&unet_map, DType::F32, &dev),
        unet_cfg.clone(),
    )?;
    let count = |m: &VarMap| -> usize {
        m.all_vars()
            .iter()
            .map(|v| v.as_tensor().elem_count())
            .sum()
    };
    println!(
        "VAE {} parameters, U-Net {} parameters, {} threads",
        count(&vae_map),
        count(&unet_map),
        candle_core::utils::get_num_threads()
    );
    let cond = |b: usize| -> candle_core::Result<Condition> {
        Ok(Condition {
            mass_g: Tensor::from_vec(vec![50f32; b], b, &dev)?,
            texture: Tensor::from_vec(vec![1u32; b], b, &dev)?,
            command: None,
            lever_arm: None,
        })
    };
    println!(
        "{:<34} {:>10} {:>10} {:>7}",
        "network", "old ms", "new ms", "old/new"
    );
    let mut rows: Vec<(String, f64, f64, Option<usize>)> = Vec::new();
    for old in [true, false].into_iter().filter(|_| !goal_only) {
        use_candle_reference(old);
        let mut results = Vec::new();
        // VAE train step, batch 16 (forward + backward, L1 + KL).
        let x16 = Tensor::randn(0f32, 0.5, (16, 3, h, w), &dev)?;
        let eps16 = Tensor::randn(0f32, 1.0, (16, zc, h / 4, w / 4), &dev)?;
        results.push((
            "VAE train step b16".to_string(),
            median_ms(
                || {
                    let o = vae.forward_train(&x16, &eps16)?;
                    let l = ((o.reconstruction - &x16)?.abs()?.mean_all()? + o.kl)?;
                    l.backward().map(drop)
                },
                reps,
            )?,
            Some(16),
        ));
        let x1 = Tensor::randn(0f32, 0.5, (1, 3, h, w), &dev)?;
        let z1 = Tensor::randn(0f32, 1.0, (1, zc, h / 4, w / 4), &dev)?;
        results.push((
            "VAE encode b1".into(),
            median_ms(|| vae.encode(&x1.detach()).map(drop), reps * 3)?,
            None,
        ));
        results.push((
            "VAE decode b1".into(),
            median_ms(|| vae.decode(&z1.detach()).map(drop), reps * 3)?,
            None,
        ));
        for b in [1usize, 8, 16] {
            let z = Tensor::randn(0f32, 1.0, (b, zc, h / 4, w / 4), &dev)?;
            let t = Tensor::from_vec(vec![500f32; b], b, &dev)?;
            let c = cond(b)?;
            results.push((
                format!("U-Net forward b{b}"),
                median_ms(
                    || {
                        let ctx = unet.embedder.forward(&c)?;
                        unet.forward(&z, &t, &z, &z, &ctx).map(drop)
                    },
                    reps * 2,
                )?,
                None,
            ));
        }
        for b in [16usize, 32] {
            let z = Tensor::randn(0f32, 1.0, (b, zc, h / 4, w / 4), &dev)?;
            let t = Tensor::from_vec(vec![500f32; b], b, &dev)?;
            let c = cond(b)?;
            results.push((
                format!("U-Net train step b{b}"),
                median_ms(
                    || {
                        let ctx = unet.embedder.forward(&c)?;
                        let p = unet.forward(&z, &t, &z, &z, &ctx)?;
                        (p - &z)?.sqr()?.mean_all()?.backward().map(drop)
                    },
                    reps,
                )?,
                Some(b),
            ));
        }
        for (i, (name, ms, b)) in results.into_iter().enumerate() {
            if old {
                rows.push((name, ms, 0.0, b));
            } else {
                rows[i].2 = ms;
            }
        }
    }
    for (name, old, new, b) in &rows {
        let rate = b.map_or(String::new(), |b| {
            format!(
                "   {:.0} → {:.0} samples/s",
                b as f64 * 1e3 / old,
                b as f64 * 1e3 / new
            )
        });
        println!(
            "{name:<34} {old:>10.2} {new:>10.2} {:>7.2}{rate}",
            old / new
        );
    }
    // Goal prediction end to end (encode x_c and P_t, DDIM, decode), new path.
    use_candle_reference(false);
    let tensors = |m: &VarMap| {
        m.data()
            .lock()
            .map(|d| {
                d.iter()
                    .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
                    .collect::<std::collections::HashMap<_, _>>()
            })
            .map_err(|_| candle_core::Error::Msg("lock".into()))
    };
    let config = ModelConfig {
        format_version: FORMAT_VERSION,
        image_width: w,
        image_height: h,
        vae: VaeConfig::default(),
        unet: unet_cfg.clone(),
        latent_scale: 1.0,
        timesteps: 1000,
        prediction: Default::default(),
        // As shipped: two decodes per goal.
        decode: phytac_models::phy_ldm::GoalDecode::Residual,
        target: phytac_models::phy_ldm::DiffusionTarget::Change { scale: 1.0 },
    };
    let model = PhyLdm::from_parts(
        config.clone(),
        Vae::new(
            VarBuilder::from_tensors(tensors(&vae_map)?, DType::F32, &dev),
            VaeConfig::default(),
        )?,
        UNet::new(
            VarBuilder::from_tensors(tensors(&unet_map)?, DType::F32, &dev),
            unet_cfg,
        )?,
        &dev,
    );
    let img = RgbImage {
        width: w as u32,
        height: h as u32,
        data: vec![109; w * h * 3],
    };
    // A U-Net training step (forward, backward, no optimiser; the U-Net
    // of variables, so every weight gets its gradient): the whole
    // batch with every op split over the threads, against the batch's
    // rows split over the lanes.
    // A batch of random latents at t = 500.
    let latents_at = |b: usize| -> candle_core::Result<(Tensor, Tensor)> {
        Ok((
            Tensor::randn(0f32, 1.0, (b, zc, h / 4, w / 4), &dev)?,
            Tensor::from_vec(vec![500f32; b], b, &dev)?,
        ))
    };
    let header = |what: &str, a: &str, b: &str| {
        println!("\n{what:<34} {a:>10} {b:>10} {:>7}", "ratio");
    };
    header("U-Net train step", "whole ms", "lanes ms");
    for b in [16usize, 32] {
        let (z, t) = latents_at(b)?;
        let c = cond(b)?;
        let whole = median_ms(
            || {
                let ctx = unet.embedder.forward(&c)?;
                let p = unet.forward(&z, &t, &z, &z, &ctx)?;
                (p - &z)?.sqr()?.mean_all()?.backward().map(drop)
            },
            reps,
        )?;
        let rows = [z.clone(), t.clone(), z.clone(), z.clone(), z.clone()];
        let lanes = median_ms(
            || {
                phytac_train::train::latent_loss_in_lanes(&unet, &rows, &c)
                    .map(drop)
                    .map_err(|e| candle_core::Error::Msg(e.to_string()))
            },
            reps,
        )?;
        println!(
            "{:<34} {whole:>10.1} {lanes:>10.1} {:>7.2}   {:.0} → {:.0} samples/s",
            format!("batch {b}"),
            whole / lanes,
            b as f64 * 1e3 / whole,
            b as f64 * 1e3 / lanes
        );
    }
    // One DDIM step of a batch: the plain forward against the prepared
    // one, whose conditions' share was computed once per batch.
    header("U-Net step", "plain ms", "prep. ms");
    for b in [1usize, 16] {
        let (z, t) = latents_at(b)?;
        let ctx = model.unet.embedder.forward(&cond(b)?)?;
        let plain = median_ms(
            || model.unet.forward(&z, &t, &z, &z, &ctx).map(drop),
            reps * 4,
        )?;
        let prepared = model.unet.prepare(&z, &z, &ctx)?;
        let fast = median_ms(
            || model.unet.forward_prepared(&z, &t, &prepared).map(drop),
            reps * 4,
        )?;
        println!(
            "{:<34} {plain:>10.2} {fast:>10.2} {:>7.2}",
            format!("batch {b}"),
            plain / fast
        );
    }
    let goal_input = |seed: u64, samples: usize| GoalInput {
        first_contact: img.clone(),
        contact_depth: img.clone(),
        mass_g: 30.0,
        texture: "PLA".into(),
        command_mm: None,
        lever_arm_mm: None,
        seed,
        samples,
    };
    println!(
        "\n{:<34} {:>10} {:>10} {:>12}",
        "goal prediction", "batch 1", "batch 8", "b8 per goal"
    );
    for steps in [10usize, 20, 50] {
        let mut ms = Vec::new();
        for b in [1usize, 8] {
            let inputs: Vec<GoalInput> = (0..b).map(|i| goal_input(i as u64, 1)).collect();
            ms.push(median_ms(
                || {
                    model
                        .predict(&inputs, steps)
                        .map(drop)
                        .map_err(|e| candle_core::Error::Msg(e.to_string()))
                },
                reps,
            )?);
        }
        println!(
            "{:<34} {:>10.1} {:>10.1} {:>12.1}   (batch-8 throughput {:.2}× one-by-one)",
            format!("{steps} DDIM steps"),
            ms[0],
            ms[1],
            ms[1] / 8.0,
            8.0 * ms[0] / ms[1]
        );
    }
    // The server's default request: the mean of 16 draws at 2 steps.
    let default_request = [goal_input(0, 16)];
    let ms = median_ms(
        || {
            model
                .predict(&default_request, 2)
                .map(drop)
                .map_err(|e| candle_core::Error::Msg(e.to_string()))
        },
        reps,
    )?;
    println!("{:<34} {ms:>10.1}", "16 draws at 2 steps (default)");
    Ok(())
}

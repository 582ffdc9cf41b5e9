//! Where one goal's time goes on this machine, with the shipped weights
//! (or those of the folder given): the VAE's encode and decode, the
//! refiner, one U-Net step per row at batch 1 / 2 / 4 / 8 on one lane,
//! and whole predictions of one goal (2 and 20 DDIM steps) and of 8 at
//! once. Medians in ms.
//!
//! `cargo run --release -p phytac-models --example goal_cost [-- WEIGHTS]`
use std::time::Instant;

use candle_core::{Device, Tensor};
use phytac_models::phy_ldm::{GoalInput, PhyLdm};
use phytac_models::unet::Condition;

fn median_ms(mut f: impl FnMut() -> anyhow::Result<()>, reps: usize) -> anyhow::Result<f64> {
    f()?;
    let mut ts = Vec::with_capacity(reps);
    for _ in 0..reps {
        let s = Instant::now();
        f()?;
        ts.push(s.elapsed().as_secs_f64() * 1e3);
    }
    ts.sort_by(f64::total_cmp);
    Ok(ts[ts.len() / 2])
}

fn main() -> anyhow::Result<()> {
    phytac_models::compute::init_process()?;
    let dir = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "models/weights".into());
    let model = PhyLdm::load(std::path::Path::new(&dir), &Device::Cpu)?;
    let dev = Device::Cpu;
    let (w, h) = (model.config.image_width, model.config.image_height);
    let pixels = (0..w * h * 3).map(|i| (i * 7 % 251) as u8).collect();
    let img = phytac_image::RgbImage::new(w as u32, h as u32, pixels)?;
    let [c, lh, lw] = model.config.latent_shape();
    println!(
        "{} compute threads, {} lanes",
        phytac_models::compute::configured_threads(),
        phytac_models::compute::lane_count()
    );
    phytac_models::compute::run_serial(|| -> anyhow::Result<()> {
        let z = Tensor::randn(0f32, 1.0, (2, c, lh, lw), &dev)?;
        let x = Tensor::randn(0f32, 0.3, (1, 3, h, w), &dev)?;
        let encode = median_ms(|| Ok(model.encode_scaled(&[&img, &img]).map(drop)?), 30)?;
        let decode = median_ms(|| Ok(model.vae.decode(&z).map(drop)?), 30)?;
        let refine = median_ms(|| Ok(model.vae.refine(&x, &x).map(drop)?), 30)?;
        println!(
            "one thread: encode 2 images {encode:.2} ms, decode 2 latents {decode:.2} ms, \
             refine one goal {refine:.2} ms"
        );
        for b in [1usize, 2, 4, 8] {
            let z = Tensor::randn(0f32, 1.0, (b, c, lh, lw), &dev)?;
            let t = Tensor::from_vec(vec![500f32; b], b, &dev)?;
            let ctx = model.unet.embedder.forward(&Condition {
                mass_g: Tensor::from_vec(vec![50f32; b], b, &dev)?,
                texture: Tensor::from_vec(vec![1u32; b], b, &dev)?,
                command: None,
                lever_arm: None,
            })?;
            let prepared = model.unet.prepare(&z, &z, &ctx)?;
            let ms = median_ms(
                || Ok(model.unet.forward_prepared(&z, &t, &prepared).map(drop)?),
                200 / b,
            )?;
            println!(
                "U-Net step at batch {b}, one lane: {ms:.2} ms, {:.2} ms a row",
                ms / b as f64
            );
        }
        Ok(())
    })?;
    let input = GoalInput {
        first_contact: img.clone(),
        contact_depth: img.clone(),
        mass_g: 50.0,
        texture: "PLA".into(),
        command_mm: None,
        lever_arm_mm: None,
        seed: 1,
        samples: 1,
    };
    let one = |steps: usize| {
        median_ms(
            || {
                Ok(model
                    .predict(std::slice::from_ref(&input), steps)
                    .map(drop)?)
            },
            9,
        )
    };
    let (two, twenty) = (one(2)?, one(20)?);
    println!("predict one goal of one draw: 2 steps {two:.1} ms, 20 steps {twenty:.1} ms");
    let eight: Vec<GoalInput> = (0..8)
        .map(|seed| GoalInput {
            seed,
            ..input.clone()
        })
        .collect();
    let batch = median_ms(|| Ok(model.predict(&eight, 20).map(drop)?), 5)?;
    println!(
        "predict 8 goals at 20 steps in one batch: {batch:.1} ms, ×{:.2} the throughput of 8 one by one",
        8.0 * twenty / batch
    );
    Ok(())
}

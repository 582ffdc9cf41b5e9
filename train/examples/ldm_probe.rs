//! Per-timestep quality of a trained Phy-LDM on test pairs: ε-MSE and the
//! one-step ẑ0 error, the numbers that decide whether DDIM can work.
//!
//! `cargo run --release -p phytac-models --example ldm_probe -- WEIGHTS DATA`
use candle_core::{Device, Tensor};
use phytac_dataset::Dataset;
use phytac_models::phy_ldm::{GoalInput, PhyLdm};
use phytac_train::tensors::TensorSet;

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    let model = PhyLdm::load(std::path::Path::new(&a[1]), &Device::Cpu)?;
    let ds = Dataset::open(std::path::Path::new(&a[2]))?;
    let (_, test) = ds.split_by_grasp(0.2, 1);
    let set = TensorSet::load(
        &ds,
        &test[..8],
        model.config.image_width,
        model.config.image_height,
    )?;
    let picks: Vec<usize> = (0..set.pairs.len())
        .step_by(set.pairs.len() / 32)
        .take(32)
        .collect();
    let img = |i: usize| {
        phytac_image::RgbImage::new(set.width as u32, set.height as u32, set.images[i].clone())
    };
    let mut xs = Vec::new();
    let mut xc = Vec::new();
    let mut dp = Vec::new();
    let mut inputs = Vec::new();
    for &p in &picks {
        let pr = &set.pairs[p];
        xs.push(img(pr.x_s)?);
        xc.push(img(pr.x_c)?);
        dp.push(img(pr.depth)?);
        inputs.push(GoalInput {
            first_contact: img(pr.x_c)?,
            contact_depth: img(pr.depth)?,
            mass_g: pr.mass_g,
            texture: pr.texture.clone(),
            command_mm: pr.command_mm,
            lever_arm_mm: pr.lever_arm_mm,
            seed: 0,
            samples: 1,
        });
    }
    let z_s = model.encode_scaled(&xs.iter().collect::<Vec<_>>())?;
    let z_in = model.encode_scaled(&xc.iter().collect::<Vec<_>>())?;
    // What the diffusion samples: z_s, or the scaled change from z_in.
    let z0 = model.config.target.to_diffused(&z_s, &z_in)?;
    let z_cdp = model.encode_scaled(&dp.iter().collect::<Vec<_>>())?;
    let b = picks.len();
    let std =
        |t: &Tensor| -> anyhow::Result<f32> { Ok(t.sqr()?.mean_all()?.to_scalar::<f32>()?.sqrt()) };
    println!("z0 rms {:.3}", std(&z0)?);
    let cond = phytac_models::unet::Condition {
        mass_g: Tensor::from_vec(
            inputs.iter().map(|g| g.mass_g).collect::<Vec<_>>(),
            b,
            &Device::Cpu,
        )?,
        texture: Tensor::from_vec(
            inputs
                .iter()
                .map(|g| model.config.unet.texture_index(&g.texture))
                .collect::<Vec<_>>(),
            b,
            &Device::Cpu,
        )?,
        command: None,
        lever_arm: Some(phytac_models::unet::Condition::optional(
            &inputs.iter().map(|g| g.lever_arm_mm).collect::<Vec<_>>(),
            &Device::Cpu,
        )?),
    };
    let ctx = model.unet.embedder.forward(&cond)?;
    let eps = Tensor::randn(0f32, 1.0, z0.dims(), &Device::Cpu)?;
    for t in [10usize, 50, 200, 500, 800, 900, 950, 979] {
        let zt = model.schedule.add_noise(&z0, &eps, &vec![t; b])?;
        let tt = Tensor::from_vec(vec![t as f32; b], b, &Device::Cpu)?;
        let out = model.unet.forward(&zt, &tt, &z_in, &z_cdp, &ctx)?;
        let e_hat = match model.config.prediction {
            phytac_models::ddim::Prediction::Epsilon => out,
            phytac_models::ddim::Prediction::V => {
                model.schedule.eps_from_velocity(&zt, &out, &vec![t; b])?
            }
        };
        let ab = model.schedule.alpha_bars[t];
        let z0_hat = ((&zt - (&e_hat * (1.0 - ab).sqrt())?)? / ab.sqrt())?;
        println!(
            "t {t:>4} ᾱ {ab:.2e}: ε rmse {:.3}, ẑ0 rmse {:.3}",
            std(&(&e_hat - &eps)?)?,
            std(&(&z0_hat - &z0)?)?
        );
    }
    Ok(())
}

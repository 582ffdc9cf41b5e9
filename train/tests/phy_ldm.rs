//! Phy-LDM networks, DDIM, metrics and weight files, checked against
//! closed forms and independently computed references.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use phytac_image::RgbImage;
use phytac_models::ddim::{cosine_alpha_bar, Schedule};
use phytac_models::phy_ldm::{
    save_weights, DiffusionTarget, GoalDecode, GoalInput, ModelConfig, ModelError, PhyLdm,
    CONFIG_FILE, FORMAT_VERSION, UNET_FILE, VAE_FILE,
};
use phytac_models::refiner::RefinerConfig;
use phytac_models::unet::{Condition, UNet, UNetConfig, GLOBAL_CONDITION_WEIGHT, LEVER_ARM_VARS};
use phytac_models::vae::{Vae, VaeConfig};
use phytac_train::metrics::{image_metrics, PlanarImage};
use phytac_train::train::{pixel_goal_mse, PixelDecoder};

/// The images of `tests/reference/ssim_reference.py`.
fn reference_images(h: usize, w: usize) -> (PlanarImage, PlanarImage) {
    let mut a = vec![0f32; 3 * h * w];
    let mut b = vec![0f32; 3 * h * w];
    for c in 0..3 {
        for y in 0..h {
            for x in 0..w {
                let (xf, yf, cf) = (x as f64, y as f64, c as f64);
                let av = 0.5 + 0.4 * (0.3 * xf + 0.2 * yf + cf).sin();
                let m = ((x * 7 + y * 3 + c) % 5) as f64 - 2.0;
                let bv = (av + 0.1 * (0.7 * xf - 0.5 * yf + 2.0 * cf).cos() + 0.05 * m / 2.0)
                    .clamp(0.0, 1.0);
                a[c * h * w + y * w + x] = av as f32;
                b[c * h * w + y * w + x] = bv as f32;
            }
        }
    }
    let img = |data| PlanarImage {
        channels: 3,
        height: h,
        width: w,
        data,
    };
    (img(a), img(b))
}

#[test]
fn ssim_and_psnr_match_scikit_image() {
    // Values printed by `python3 models/tests/reference/ssim_reference.py`
    // (scikit-image 0.26.0).
    for (h, w, ssim, psnr) in [
        (56, 32, 0.8478779197, 22.1210531972),
        (23, 17, 0.8442550302, 22.1015229981),
    ] {
        let (a, b) = reference_images(h, w);
        let m = image_metrics(&b, &a);
        assert!(
            (m.ssim - ssim).abs() < 1e-4,
            "{h}x{w}: SSIM {} vs {ssim}",
            m.ssim
        );
        assert!(
            (m.psnr - psnr).abs() < 1e-4,
            "{h}x{w}: PSNR {} vs {psnr}",
            m.psnr
        );
    }
}

#[test]
fn mae_and_rmse_of_a_constant_offset() {
    let (a, _) = reference_images(10, 10);
    let mut b = a.clone();
    b.data.iter_mut().for_each(|v| *v += 0.02);
    let m = image_metrics(&b, &a);
    assert!((m.mae - 0.02).abs() < 1e-6);
    assert!((m.rmse - 0.02).abs() < 1e-6);
    assert!((m.psnr - (-10.0 * 0.0004f64.log10())).abs() < 1e-3);
}

#[test]
fn cosine_schedule_matches_its_closed_form() {
    let s = Schedule::cosine(1000);
    assert_eq!(s.len(), 1000);
    let mut prev = 1.0;
    for t in 0..1000 {
        let closed = cosine_alpha_bar(t as f64 + 1.0, 1000);
        if s.betas[t] < 0.999 {
            assert!(
                (s.alpha_bars[t] - closed).abs() < 1e-9 * closed.max(1e-3),
                "t={t}: {} vs {closed}",
                s.alpha_bars[t]
            );
        }
        assert!(s.alpha_bars[t] < prev, "ᾱ must fall strictly");
        prev = s.alpha_bars[t];
    }
    // ᾱ at the first step is close to 1, at the last close to 0.
    assert!(s.alpha_bars[0] > 0.9999);
    assert!(s.alpha_bars[999] < 1e-4);
}

#[test]
fn ddim_with_an_oracle_predictor_returns_z0() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    let s = Schedule::cosine(1000);
    let z0 = Tensor::from_vec(
        (0..64)
            .map(|i| ((i as f64) * 0.37).sin())
            .collect::<Vec<_>>(),
        (2, 2, 4, 4),
        &dev,
    )?;
    let eps0 = Tensor::from_vec(
        (0..64)
            .map(|i| ((i as f64) * 1.13).cos())
            .collect::<Vec<_>>(),
        (2, 2, 4, 4),
        &dev,
    )?;
    for steps in [1, 7, 20, 1000] {
        let t_max = *s.ddim_timesteps(steps).first().unwrap_or(&999);
        let z_start = s.add_noise(&z0, &eps0, &[t_max, t_max])?;
        // The exact noise of the current iterate: ε = (z_t − √ᾱ_t z0)/√(1−ᾱ_t).
        let out = s.sample(&z_start, steps, |z, t| {
            let ti = t.to_vec1::<f32>()?[0] as usize;
            let ab = s.alpha_bars[ti];
            (z - (&z0 * ab.sqrt())?)? / (1.0 - ab).sqrt()
        })?;
        let err = (out - &z0)?.abs()?.max_all()?.to_scalar::<f64>()?;
        assert!(err < 1e-9, "{steps} steps: |z − z0| = {err}");
    }
    // Timesteps descend from the start step and are distinct; the start has
    // ᾱ ≥ 1e-3 and the next noisier step does not.
    let ts = s.ddim_timesteps(20);
    let start = s.start_timestep();
    assert_eq!(ts[0], start);
    assert!(s.alpha_bars[start] >= 1e-3 && s.alpha_bars[start + 1] < 1e-3);
    assert!(ts.windows(2).all(|w| w[0] > w[1]));
    assert_eq!(s.ddim_timesteps(5000).len(), start + 1);
    Ok(())
}

fn small_vae_config() -> VaeConfig {
    VaeConfig {
        in_channels: 3,
        latent_channels: 4,
        channels: vec![8, 16, 16],
        // One extra decoder block per level, so the deeper decoder is
        // under every test.
        decoder_extra_blocks: 1,
        // And a goal refiner.
        refiner: Some(RefinerConfig {
            channels: 8,
            blocks: 1,
        }),
    }
}

fn small_unet_config() -> UNetConfig {
    let mut c = UNetConfig::with_textures(&["PLA".into(), "Peel".into()]);
    c.latent_channels = 4;
    c.channels = vec![16, 32];
    c.context_dim = 16;
    c.heads = 2;
    c.time_dim = 16;
    // One extra block per level, so the deeper path is under every test.
    c.extra_blocks = 1;
    c
}

fn assert_all_grads(varmap: &VarMap, grads: &candle_core::backprop::GradStore, what: &str) {
    let data = varmap.data().lock().expect("varmap lock");
    let mut missing = Vec::new();
    for (name, var) in data.iter() {
        let v: &Var = var;
        match grads.get(v) {
            Some(g) => {
                let s = g
                    .abs()
                    .and_then(|a| a.sum_all())
                    .and_then(|s| s.to_scalar::<f32>());
                if !matches!(s, Ok(x) if x > 0.0) {
                    missing.push(format!("{name} (zero)"));
                }
            }
            None => missing.push(format!("{name} (none)")),
        }
    }
    assert!(
        missing.is_empty(),
        "{what}: variables without gradient: {missing:?}"
    );
    assert!(data.len() > 20, "{what}: only {} variables", data.len());
}

#[test]
fn every_vae_variable_gets_a_gradient() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let vae = Vae::new(
        VarBuilder::from_varmap(&varmap, DType::F32, &dev),
        small_vae_config(),
    )?;
    let x = Tensor::randn(0f32, 0.5, (2, 3, 16, 8), &dev)?;
    let eps = Tensor::randn(0f32, 1.0, (2, 4, 4, 2), &dev)?;
    let out = vae.forward_train(&x, &eps)?;
    // The refiner corrects a decoded goal given a first contact; any image
    // of the shape serves as one here.
    let first_contact = Tensor::randn(0f32, 0.5, (2, 3, 16, 8), &dev)?;
    let refined = vae.refine(&first_contact, &out.reconstruction)?;
    let loss = ((refined - &x)?.abs()?.mean_all()? + (out.kl * 0.1)?)?;
    assert_all_grads(&varmap, &loss.backward()?, "VAE");
    Ok(())
}

#[test]
fn every_unet_variable_gets_a_gradient() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let unet = UNet::new(
        VarBuilder::from_varmap(&varmap, DType::F32, &dev),
        small_unet_config(),
    )?;
    let b = 4;
    let z = |s: f32| Tensor::randn(0f32, s, (b, 4, 8, 14), &dev);
    let (z_t, z_in, z_cdp) = (z(1.0)?, z(1.0)?, z(1.0)?);
    // Every texture index (including <unk>) and both command states occur.
    let cond = Condition {
        mass_g: Tensor::new(&[16.7f32, 120.0, 300.0, 5.0], &dev)?,
        texture: Tensor::new(&[0u32, 1, 2, 1], &dev)?,
        command: Some((
            Tensor::new(&[80.0f32, 60.0, 70.0, 75.0], &dev)?,
            Tensor::new(&[1.0f32, 0.0, 1.0, 0.0], &dev)?,
        )),
        lever_arm: Some(Condition::optional(
            &[Some(0.0), None, Some(4.5), Some(12.0)],
            &dev,
        )?),
    };
    // The global path starts at zero (so it can be added to trained
    // weights); the lever arm reaches the output only through it, so it
    // trains once the projection has moved off zero, as after one step.
    for (name, var) in varmap.data().lock().expect("varmap lock").iter() {
        if name == GLOBAL_CONDITION_WEIGHT {
            var.set(&Tensor::randn(0f32, 0.05, var.shape(), &dev)?)?;
        }
    }
    let ctx = unet.embedder.forward(&cond)?;
    let t = Tensor::new(&[10f32, 500.0, 999.0, 0.0], &dev)?;
    let pred = unet.forward(&z_t, &t, &z_in, &z_cdp, &ctx)?;
    assert_eq!(pred.dims(), &[b, 4, 8, 14]);
    let loss = (pred - &z_t)?.sqr()?.mean_all()?;
    assert_all_grads(&varmap, &loss.backward()?, "U-Net");
    Ok(())
}

/// The global condition path starts at zero, so adding it to trained
/// weights (fine-tuning with `--add-global-condition`) starts from the very
/// same function; once trained it must change the output.
#[test]
fn a_fresh_global_condition_path_leaves_the_unet_unchanged() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let with = UNet::new(
        VarBuilder::from_varmap(&varmap, DType::F32, &dev),
        small_unet_config(),
    )?;
    assert!(with.config.global_condition);
    let tensors: std::collections::HashMap<String, Tensor> = varmap
        .data()
        .lock()
        .expect("varmap lock")
        .iter()
        .filter(|(k, _)| !k.starts_with("cond_proj.") && !k.starts_with(LEVER_ARM_VARS))
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    let without_cfg = UNetConfig {
        global_condition: false,
        lever_arm_scale_mm: None,
        ..small_unet_config()
    };
    let without = UNet::new(
        VarBuilder::from_tensors(tensors, DType::F32, &dev),
        without_cfg,
    )?;
    let b = 2;
    let z = |s: f32| Tensor::randn(0f32, s, (b, 4, 8, 14), &dev);
    let (z_t, z_in, z_cdp) = (z(1.0)?, z(1.0)?, z(1.0)?);
    let cond = Condition {
        mass_g: Tensor::new(&[16.7f32, 300.0], &dev)?,
        texture: Tensor::new(&[1u32, 2], &dev)?,
        command: None,
        lever_arm: None,
    };
    let t = Tensor::new(&[10f32, 700.0], &dev)?;
    let ctx = with.embedder.forward(&cond)?;
    let a = with.forward(&z_t, &t, &z_in, &z_cdp, &ctx)?;
    let b_out = without.forward(&z_t, &t, &z_in, &z_cdp, &ctx)?;
    let diff = (&a - &b_out)?.abs()?.max_all()?.to_scalar::<f32>()?;
    assert_eq!(
        diff, 0.0,
        "zero-initialised path changed the output by {diff}"
    );
    // A non-zero projection reaches every residual block.
    for (name, var) in varmap.data().lock().expect("varmap lock").iter() {
        if name.starts_with("cond_proj.") {
            var.set(&Tensor::ones(var.shape(), DType::F32, &dev)?.affine(0.05, 0.0)?)?;
        }
    }
    let moved = (with.forward(&z_t, &t, &z_in, &z_cdp, &ctx)? - &b_out)?
        .abs()?
        .max_all()?
        .to_scalar::<f32>()?;
    assert!(moved > 1e-3, "the path has no effect ({moved})");
    Ok(())
}

/// An empty per-process temporary folder for one test.
fn fresh_dir(tag: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("phytac-ldm-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn tiny_model_dir(dir: &std::path::Path) -> ModelConfig {
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let _vae = Vae::new(
        VarBuilder::from_varmap(&vm, DType::F32, &dev),
        small_vae_config(),
    )
    .expect("vae");
    let um = VarMap::new();
    let _unet = UNet::new(
        VarBuilder::from_varmap(&um, DType::F32, &dev),
        small_unet_config(),
    )
    .expect("unet");
    let tensors = |m: &VarMap| -> HashMap<String, Tensor> {
        m.data()
            .lock()
            .expect("lock")
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect()
    };
    let config = ModelConfig {
        format_version: FORMAT_VERSION,
        image_width: 16,
        image_height: 32,
        vae: small_vae_config(),
        unet: small_unet_config(),
        latent_scale: 1.0,
        timesteps: 100,
        prediction: Default::default(),
        decode: Default::default(),
        target: Default::default(),
    };
    save_weights(dir, &config, &tensors(&vm), &tensors(&um)).expect("save");
    config
}

fn grey(w: u32, h: u32, v: u8) -> RgbImage {
    RgbImage {
        width: w,
        height: h,
        data: vec![v; (w * h * 3) as usize],
    }
}

/// The largest |a − b| over two latents, and the largest |a|.
fn gap(a: &[f32], b: &[f32]) -> (f32, f32) {
    let diff = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    (diff, a.iter().map(|v| v.abs()).fold(0f32, f32::max))
}

#[test]
fn weights_round_trip_and_batching_does_not_change_a_goal() {
    let dir = fresh_dir("rt");
    let config = tiny_model_dir(&dir);
    let model = PhyLdm::load(&dir, &Device::Cpu).expect("load");
    assert_eq!(model.config, config);
    assert_eq!(model.files.len(), 3);
    assert!(model
        .files
        .iter()
        .all(|f| f.sha256.len() == 64 && f.bytes > 0));
    let input = |seed, v| GoalInput {
        first_contact: grey(16, 32, v),
        contact_depth: grey(16, 32, 0),
        mass_g: 20.0,
        texture: "PLA".into(),
        command_mm: None,
        lever_arm_mm: None,
        seed,
        samples: 1,
    };
    let alone = model.predict(&[input(3, 100)], 5).expect("predict");
    let batch = model
        .predict(&[input(9, 140), input(3, 100), input(5, 90)], 5)
        .expect("predict batch");
    assert_eq!(alone[0].latent.len(), 4 * 8 * 4);
    // Equal up to f32 summation order (GEMM blocking depends on the batch),
    // which the first DDIM step amplifies by 1/√ᾱ_T.
    let (diff, scale) = gap(&alone[0].latent, &batch[1].latent);
    assert!(
        diff < 1e-3 * scale,
        "batched goal differs by {diff} (scale {scale})"
    );
    assert_ne!(
        batch[0].latent, batch[1].latent,
        "different inputs, same goal"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// A goal averaged over k draws spreads over seeds as a mean of k
/// independent samples does: its variance is about 1/k of one draw's (the
/// draws differ and are all averaged, not one draw repeated or one left
/// out). A multi-draw input in a batch leaves its neighbours' goals alone.
#[test]
fn averaging_draws_divides_the_spread_of_goals_by_their_number() {
    let dir = fresh_dir("draws");
    tiny_model_dir(&dir);
    let model = PhyLdm::load(&dir, &Device::Cpu).expect("load");
    let input = |seed, samples| GoalInput {
        first_contact: grey(16, 32, 120),
        contact_depth: grey(16, 32, 0),
        mass_g: 20.0,
        texture: "PLA".into(),
        command_mm: None,
        lever_arm_mm: None,
        seed,
        samples,
    };
    let seeds = 48u64;
    // Mean over elements of the variance over seeds.
    let spread = |samples: usize| -> f64 {
        let inputs: Vec<GoalInput> = (0..seeds).map(|s| input(1000 + s, samples)).collect();
        let goals = model.predict(&inputs, 5).expect("predict");
        let n = goals[0].latent.len();
        let mut total = 0.0;
        for k in 0..n {
            let v: Vec<f64> = goals.iter().map(|g| f64::from(g.latent[k])).collect();
            let mean = v.iter().sum::<f64>() / v.len() as f64;
            total += v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (v.len() - 1) as f64;
        }
        total / n as f64
    };
    let one = spread(1);
    let four = spread(4);
    assert!(one > 0.0, "the draws do not depend on the seed");
    // 48 seeds: the ratio of two variance estimates over many elements
    // lands within a few tenths of 0.25.
    let ratio = four / one;
    assert!(
        (0.15..0.4).contains(&ratio),
        "variance of 4-draw goals / 1-draw goals = {ratio:.3} (0.25 expected)"
    );

    let alone = model.predict(&[input(7, 1)], 5).expect("predict");
    let beside = model
        .predict(&[input(3, 3), input(7, 1), input(5, 2)], 5)
        .expect("predict batch");
    let (diff, scale) = gap(&alone[0].latent, &beside[1].latent);
    assert!(
        diff < 1e-3 * scale,
        "a neighbour's draws changed a goal by {diff} (scale {scale})"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// A 16 × 32 test card: ramps in two channels, a checkerboard in the third.
fn test_card() -> RgbImage {
    let (w, h) = (16u32, 32u32);
    let data = (0..h)
        .flat_map(|y| {
            (0..w).flat_map(move |x| {
                [
                    (x * 255 / (w - 1)) as u8,
                    (y * 255 / (h - 1)) as u8,
                    if (x / 2 + y / 2) % 2 == 0 { 40 } else { 210 },
                ]
            })
        })
        .collect();
    RgbImage::new(w, h, data).expect("card")
}

fn max_abs_diff(a: &RgbImage, b: &RgbImage) -> u8 {
    a.data
        .iter()
        .zip(&b.data)
        .map(|(p, q)| p.abs_diff(*q))
        .max()
        .unwrap_or(0)
}

#[test]
fn residual_decoding_returns_x_c_when_nothing_changes() {
    let dir = fresh_dir("res");
    tiny_model_dir(&dir);
    let mut model = PhyLdm::load(&dir, &Device::Cpu).expect("load");
    let card = test_card();
    // An untrained refiner moves even an unchanged goal off x_c; it is
    // applied after the residual decoding, so without it...
    model.config.decode = GoalDecode::Residual;
    let refined = model.round_trip(&[&card], &[&card]).expect("refined");
    assert!(max_abs_diff(&refined[0], &card) > 1);
    model.vae.refiner = None;
    // ...the untrained VAE's own round trip is far from the card...
    model.config.decode = GoalDecode::Direct;
    let direct = model.round_trip(&[&card], &[&card]).expect("direct");
    assert!(max_abs_diff(&direct[0], &card) > 50);
    // ...but x_c + D(E(x_s)) − D(E(x_c)) with x_s = x_c is x_c itself: the
    // decoder's error cancels (to the last 8-bit step).
    model.config.decode = GoalDecode::Residual;
    let residual = model.round_trip(&[&card], &[&card]).expect("residual");
    assert!(max_abs_diff(&residual[0], &card) <= 1);
    // And a change the decoder does see moves the goal away from x_c.
    let other = grey(16, 32, 128);
    let moved = model.round_trip(&[&other], &[&card]).expect("moved");
    assert!(max_abs_diff(&moved[0], &card) > 10);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A config newer than this build is refused by name (an older reader
/// would misread a field it does not know); a version-1 config, written
/// before `target`, still loads and samples the goal latent.
#[test]
fn config_versions_outside_the_readable_range_are_refused() {
    let dir = fresh_dir("ver");
    tiny_model_dir(&dir);
    let path = dir.join(CONFIG_FILE);
    let rewrite = |f: &dyn Fn(&mut serde_json::Map<String, serde_json::Value>)| {
        let bytes = std::fs::read(&path).expect("read");
        let mut v: serde_json::Value = serde_json::from_slice(&bytes).expect("json");
        f(v.as_object_mut().expect("object"));
        std::fs::write(&path, serde_json::to_vec(&v).expect("json")).expect("write");
    };
    rewrite(&|o| {
        o.insert("format_version".into(), (FORMAT_VERSION + 1).into());
    });
    match PhyLdm::load(&dir, &Device::Cpu) {
        Err(ModelError::Mismatch { path, message }) => {
            assert!(path.ends_with(CONFIG_FILE));
            assert!(message.contains("format version"), "{message}");
        }
        other => panic!("expected Mismatch, got {other:?}"),
    }
    rewrite(&|o| {
        o.insert("format_version".into(), 1.into());
        o.remove("target");
    });
    let model = PhyLdm::load(&dir, &Device::Cpu).expect("a version-1 config loads");
    assert_eq!(model.config.target, DiffusionTarget::Goal);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_weight_files_are_named() {
    let dir = fresh_dir("bad");
    tiny_model_dir(&dir);
    // Corrupt: not a safetensors file.
    std::fs::write(dir.join(VAE_FILE), b"not a tensor file").expect("write");
    match PhyLdm::load(&dir, &Device::Cpu) {
        Err(ModelError::Corrupt { path, .. }) => assert!(path.ends_with(VAE_FILE)),
        other => panic!("expected Corrupt, got {other:?}"),
    }
    // Mismatched: a valid file with the wrong tensors.
    let mut wrong = HashMap::new();
    wrong.insert(
        "x".to_string(),
        Tensor::zeros(3, DType::F32, &Device::Cpu).expect("zeros"),
    );
    candle_core::safetensors::save(&wrong, dir.join(UNET_FILE)).expect("save");
    tiny_model_dir(&dir);
    candle_core::safetensors::save(&wrong, dir.join(UNET_FILE)).expect("save");
    match PhyLdm::load(&dir, &Device::Cpu) {
        Err(ModelError::Mismatch { path, .. }) => assert!(path.ends_with(UNET_FILE)),
        other => panic!("expected Mismatch, got {other:?}"),
    }
    // Mismatched: weights of a deeper U-Net (one more block per level)
    // under a config of the shallower one; built from the tensors they
    // share, it would be a network nobody trained.
    let config = tiny_model_dir(&dir);
    let shallow = ModelConfig {
        unet: UNetConfig {
            extra_blocks: config.unet.extra_blocks - 1,
            ..config.unet.clone()
        },
        ..config
    };
    std::fs::write(
        dir.join(CONFIG_FILE),
        serde_json::to_vec(&shallow).expect("json"),
    )
    .expect("write");
    match PhyLdm::load(&dir, &Device::Cpu) {
        Err(ModelError::Mismatch { path, message }) => {
            assert!(path.ends_with(UNET_FILE), "{path:?}");
            assert!(message.contains("deep."), "{message}");
        }
        other => panic!("expected Mismatch, got {other:?}"),
    }
    // Missing.
    std::fs::remove_file(dir.join(UNET_FILE)).expect("rm");
    match PhyLdm::load(&dir, &Device::Cpu) {
        Err(ModelError::Missing { path, .. }) => assert!(path.ends_with(UNET_FILE)),
        other => panic!("expected Missing, got {other:?}"),
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn resize_averages_areas_and_keeps_constants() {
    // 4×2 → 2×1: each output pixel is the mean of a 2×2 block.
    let data: Vec<u8> = [10u8, 20, 30, 40, 50, 60, 70, 80]
        .iter()
        .flat_map(|&v| [v, v, v])
        .collect();
    let img = RgbImage::new(4, 2, data).expect("image");
    let small = img.resize(2, 1).expect("resize");
    assert_eq!(small.data, vec![35, 35, 35, 55, 55, 55]);
    // Non-integer factors keep a constant image constant, up and down.
    let c = grey(100, 175, 109);
    assert!(c
        .resize(32, 56)
        .expect("down")
        .data
        .iter()
        .all(|&v| v == 109));
    assert!(c
        .resize(400, 700)
        .expect("up")
        .data
        .iter()
        .all(|&v| v == 109));
    // Area averaging preserves the mean of a ramp within rounding.
    let ramp: Vec<u8> = (0..100 * 175)
        .flat_map(|i| [((i % 100) * 2) as u8; 3])
        .collect();
    let r = RgbImage::new(100, 175, ramp).expect("ramp");
    let mean = |d: &[u8]| d.iter().map(|&v| f64::from(v)).sum::<f64>() / d.len() as f64;
    let s = r.resize(32, 56).expect("resize");
    assert!((mean(&s.data) - mean(&r.data)).abs() < 0.6);
}

/// A config whose input scales would divide by zero, or a lever arm without
/// the global path it enters by, is refused at construction, naming why.
#[test]
fn unusable_condition_configs_are_refused() {
    let dev = Device::Cpu;
    let build = |c: UNetConfig| {
        let varmap = VarMap::new();
        UNet::new(VarBuilder::from_varmap(&varmap, DType::F32, &dev), c).map(|_| ())
    };
    let bad = [
        (
            UNetConfig {
                lever_arm_scale_mm: Some(0.0),
                ..small_unet_config()
            },
            "lever_arm_scale_mm",
        ),
        (
            UNetConfig {
                command_scale_mm: f64::NAN,
                ..small_unet_config()
            },
            "command_scale_mm",
        ),
        (
            UNetConfig {
                global_condition: false,
                ..small_unet_config()
            },
            "global condition",
        ),
    ];
    for (config, what) in bad {
        match build(config) {
            Err(e) => assert!(e.to_string().contains(what), "{what}: {e}"),
            Ok(()) => panic!("{what}: accepted"),
        }
    }
    assert!(build(small_unet_config()).is_ok());
}

/// The U-Net's pixel loss of a perfect prediction (ẑ0 the true diffused
/// sample) is the squared error of the VAE's own round trip of the goal
/// through the residual decoding, as `round_trip` computes it for the
/// test metrics; and it passes a gradient back to ẑ0. On the shipped
/// weights: an untrained decoder's change overshoots the 8-bit range,
/// which the round trip's image clips and the loss does not.
#[test]
fn the_pixel_loss_of_a_perfect_prediction_is_the_round_trip_error() -> Result<(), ModelError> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/weights");
    let model = PhyLdm::load(&dir, &Device::Cpu)?;
    let (w, h) = (model.config.image_width, model.config.image_height);
    // A shaded gel at first contact, and the same with an imprint.
    let x_c = RgbImage::new(
        w as u32,
        h as u32,
        (0..w * h)
            .flat_map(|i| {
                let (x, y) = (i % w, i / w);
                [(100 + x) as u8, (110 + y / 2) as u8, 120]
            })
            .collect(),
    )
    .map_err(|e| ModelError::Input(e.to_string()))?;
    let mut x_s = x_c.clone();
    for (i, v) in x_s.data.iter_mut().enumerate() {
        let (x, y) = ((i / 3) % w, (i / 3) / w);
        let r2 = (x as f64 - 16.0).powi(2) + (y as f64 - 28.0).powi(2);
        *v = (f64::from(*v) + 60.0 * (-r2 / 40.0).exp()) as u8;
    }
    let expected: f64 = {
        let goal = model.round_trip(&[&x_s], &[&x_c])?;
        let n = goal[0].data.len() as f64;
        goal[0]
            .data
            .iter()
            .zip(&x_s.data)
            .map(|(&a, &b)| ((f64::from(a) - f64::from(b)) / 255.0).powi(2))
            .sum::<f64>()
            / n
    };
    let z_in = model.encode_scaled(&[&x_c])?;
    let z0 = model
        .config
        .target
        .to_diffused(&model.encode_scaled(&[&x_s])?, &z_in)?;
    let z0 = Var::from_tensor(&z0)?;
    let images = |img: &RgbImage| {
        phytac_models::pixels::rgb_batch_to_tensor(&[img.data.as_slice()], w, h, &Device::Cpu)
    };
    let decoder = PixelDecoder {
        vae: &model.vae,
        latent_scale: model.config.latent_scale,
    };
    let mse = pixel_goal_mse(
        decoder,
        &model.config.target,
        z0.as_tensor(),
        &z_in,
        &images(&x_c)?,
        &images(&x_s)?,
    )?;
    let got = f64::from(mse.to_scalar::<f32>()?);
    assert!(expected > 1e-6, "the round trip is exact ({expected})");
    // 8-bit rounding of the round trip moves each pixel by ≤ 1/510.
    assert!(
        (got - expected).abs() < 0.01 * expected + 2e-6,
        "pixel loss {got:.6e}, round-trip squared error {expected:.6e}"
    );
    let grads = mse.backward()?;
    let g = grads
        .get(z0.as_tensor())
        .ok_or_else(|| ModelError::Input("no gradient reaches ẑ0".into()))?;
    assert!(g.abs()?.sum_all()?.to_scalar::<f32>()? > 0.0);
    Ok(())
}

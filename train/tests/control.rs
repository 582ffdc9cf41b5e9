//! The control encoder E_p: least-squares identification recovers a known
//! linear plant; the shipped encoder's D falls toward the best frame on the
//! real sample's trajectories (skipped, saying so, when the sample is
//! absent); weight-file errors name the file; every variable trains.

use std::path::Path;

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{VarBuilder, VarMap};
use phytac_dataset::{sample_dir, Dataset};
use phytac_image::RgbImage;
use phytac_models::control::{
    ControlConfig, ControlEncoder, ControlModel, CONTROL_CONFIG_FILE, CONTROL_WEIGHTS_FILE,
};
use phytac_models::phy_ldm::ModelError;
use phytac_train::control::{encode_all, identify, monotonicity, Track, TrackSet};

fn weights_dir() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/weights")
}

fn untrained(width: usize, height: usize, s_scale: Vec<f64>) -> ControlModel {
    let mut cfg = ControlConfig::new(width, height);
    cfg.s_scale = s_scale;
    let vm = VarMap::new();
    let enc = ControlEncoder::new(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu), &cfg)
        .expect("encoder");
    ControlModel::from_parts(cfg, enc, &Device::Cpu).expect("model")
}

/// Tracks of a known plant e' = A e + B Δu with S = (2, 1, 0.5), each
/// toward its own goal; the fit sees z and the commands only.
fn known_plant_tracks(
    a: &nalgebra::DMatrix<f64>,
    b: &nalgebra::DMatrix<f64>,
) -> (ControlModel, TrackSet, Vec<Vec<f64>>) {
    let s = vec![2.0, 1.0, 0.5];
    let model = untrained(8, 8, s.clone());
    let mut z_all: Vec<Vec<f64>> = Vec::new();
    let mut tracks = Vec::new();
    let mut state = 12345u64;
    let mut uniform = || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    };
    for k in 0..20 {
        let goal = [0.3 * k as f64, -1.0, 2.0];
        let mut e = nalgebra::DVector::from_vec(vec![uniform(), uniform(), uniform()]);
        let n = 40;
        let mut cmd = 50.0;
        let (mut images, mut commands) = (Vec::new(), Vec::new());
        let best = z_all.len();
        z_all.push(goal.to_vec());
        let first = z_all.len();
        for _ in 0..n {
            let z: Vec<f64> = (0..3).map(|i| goal[i] + s[i] * e[i]).collect();
            images.push(z_all.len());
            z_all.push(z);
            commands.push(cmd);
            let du = uniform() * 0.4;
            cmd += du;
            e = a * &e + b * du;
        }
        // Frame 1 is the goal itself (the best frame); 2..=n+1 the run.
        let mut frames = vec![1u32];
        frames.extend(2..=(n as u32 + 1));
        let mut idx = vec![best];
        idx.extend(first..first + n);
        let mut cmds = vec![commands[0]];
        cmds.extend(commands.iter().copied());
        tracks.push(Track {
            trial: k,
            id: format!("synthetic/{k}"),
            category: "Tool".into(),
            frames,
            images: idx,
            command_mm: cmds,
            feedback_mm: vec![0.0; n + 1],
            targets: None,
            force_n: None,
            start: 2,
            best: 1,
            end: n as u32 + 1,
        });
    }
    let set = TrackSet {
        width: 8,
        height: 8,
        images: Vec::new(),
        tracks,
    };
    (model, set, z_all)
}

#[test]
fn identification_recovers_a_known_plant() {
    let a =
        nalgebra::DMatrix::from_row_slice(3, 3, &[0.9, 0.05, 0.0, 0.0, 0.8, 0.1, 0.02, 0.0, 0.95]);
    let b = nalgebra::DMatrix::from_column_slice(3, 1, &[-0.5, 0.3, -0.2]);
    let (model, set, z_all) = known_plant_tracks(&a, &b);
    let id = identify(&model, &set, &z_all).expect("fit");
    assert!((&id.free_a - &a).abs().max() < 1e-6, "A = {}", id.free_a);
    assert!((&id.free_b - &b).abs().max() < 1e-6, "B = {}", id.free_b);
    assert!(id.free_residual_rms < 1e-6);
    // The goal-invariant model the servo uses cannot explain this plant.
    assert_eq!(id.a, nalgebra::DMatrix::identity(3, 3));
    assert!(id.residual_rms > 1e-3);
}

#[test]
fn a_goal_invariant_plant_is_identified_exactly_by_both_fits() {
    let a = nalgebra::DMatrix::identity(3, 3);
    let b = nalgebra::DMatrix::from_column_slice(3, 1, &[-0.6, -0.5, -0.3]);
    let (model, set, z_all) = known_plant_tracks(&a, &b);
    let id = identify(&model, &set, &z_all).expect("fit");
    assert_eq!(id.a, a);
    assert!((&id.b - &b).abs().max() < 1e-6, "B = {}", id.b);
    assert!(id.residual_rms < 1e-6);
    assert!(
        (&id.free_a - &a).abs().max() < 1e-6,
        "free A = {}",
        id.free_a
    );
    assert!(id.free_residual_rms < 1e-6);
}

#[test]
fn the_fast_inference_path_equals_the_candle_network() {
    // Random weights (untrained) and the shipped ones, on frames with an
    // imprint of growing size and on noise.
    let shipped = ControlModel::load(&weights_dir(), &Device::Cpu).expect("shipped weights");
    let random = untrained(32, 56, vec![1.0; 3]);
    let mut state = 7u64;
    let mut frames = Vec::new();
    for k in 0..6u32 {
        let mut data = vec![0u8; 32 * 56 * 3];
        for (i, px) in data.chunks_exact_mut(3).enumerate() {
            let (x, y) = ((i % 32) as f64 - 16.0, (i / 32) as f64 - 28.0);
            let inside = x * x + y * y < f64::from(k * k * 4);
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1);
            let noise = (state >> 60) as u8;
            px.copy_from_slice(&if inside {
                [180 + noise, 90, 60 + noise]
            } else {
                [108 + noise, 110, 111]
            });
        }
        frames.push(RgbImage {
            width: 32,
            height: 56,
            data,
        });
    }
    let refs: Vec<&RgbImage> = frames.iter().collect();
    for model in [&shipped, &random] {
        let fast = model.encode(&refs).expect("fast");
        let reference = model.encode_reference(&refs).expect("candle");
        for (a, b) in fast.iter().zip(&reference) {
            for (x, y) in a.iter().zip(b) {
                assert!((x - y).abs() <= 1e-4 * (1.0 + y.abs()), "{a:?} vs {b:?}");
            }
        }
    }
}

#[test]
fn every_variable_of_the_encoder_gets_a_gradient() {
    let cfg = ControlConfig::new(32, 56);
    let vm = VarMap::new();
    let enc = ControlEncoder::new(VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu), &cfg)
        .expect("encoder");
    let x = Tensor::randn(0f32, 1.0, (2, 3, 56, 32), &Device::Cpu).expect("x");
    let loss = enc
        .forward(&x)
        .and_then(|z| z.sqr()?.sum_all())
        .expect("loss");
    let grads = loss.backward().expect("backward");
    let data = vm.data().lock().expect("vars");
    assert!(data.len() >= 8);
    for (name, var) in data.iter() {
        let g = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("{name}: no gradient"));
        let norm = g
            .sqr()
            .and_then(|s| s.sum_all()?.to_scalar::<f32>())
            .expect("norm");
        assert!(norm > 0.0, "{name}: zero gradient");
    }
}

#[test]
fn weight_file_errors_name_the_file() {
    let dir = std::env::temp_dir().join(format!("phytac-control-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let load = || ControlModel::load(&dir, &Device::Cpu);
    assert!(
        matches!(load(), Err(ModelError::Missing { path, .. }) if path.ends_with(CONTROL_CONFIG_FILE))
    );
    std::fs::write(dir.join(CONTROL_CONFIG_FILE), b"{ not json").expect("write");
    assert!(
        matches!(load(), Err(ModelError::Corrupt { path, .. }) if path.ends_with(CONTROL_CONFIG_FILE))
    );
    let cfg = ControlConfig::new(32, 56);
    std::fs::write(
        dir.join(CONTROL_CONFIG_FILE),
        serde_json::to_vec(&cfg).expect("json"),
    )
    .expect("write");
    assert!(
        matches!(load(), Err(ModelError::Missing { path, .. }) if path.ends_with(CONTROL_WEIGHTS_FILE))
    );
    // Weights of another resolution do not fit this config's head.
    let other = ControlConfig::new(64, 112);
    let vm = VarMap::new();
    ControlEncoder::new(
        VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu),
        &other,
    )
    .expect("encoder");
    vm.save(dir.join(CONTROL_WEIGHTS_FILE)).expect("save");
    assert!(
        matches!(load(), Err(ModelError::Mismatch { path, .. }) if path.ends_with(CONTROL_WEIGHTS_FILE))
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn shipped_encoder_error_falls_toward_the_best_frame_on_real_trajectories() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let Some(dir) = sample_dir(&root) else {
        eprintln!("SKIPPED: real sample not found (set PHYTAC_SAMPLE_DIR)");
        return;
    };
    let model = ControlModel::load(&weights_dir(), &Device::Cpu).expect("shipped control weights");
    let ds = Dataset::open(&dir).expect("real sample");
    let all: Vec<usize> = (0..ds.trials.len()).collect();
    let (w, h) = (model.config.image_width, model.config.image_height);
    let set = TrackSet::load(&ds, &all, w, h).expect("frames");
    assert_eq!(set.tracks.len(), 4, "two trials × two fingers");
    let z = encode_all(&model, &set).expect("encode");
    for t in monotonicity(&model, &set, &z) {
        let rho = t.spearman_frames.unwrap_or(f64::NAN);
        // The target: Spearman(|frame − best|, D) ≥ 0.9 on every
        // real trajectory (the encoder never saw real data).
        assert!(rho >= 0.9, "{}: Spearman {rho:.3}", t.id);
        // D is smallest at the best frame itself (exactly 0 there).
        let at_best = t
            .frames
            .iter()
            .position(|&f| {
                f == set
                    .tracks
                    .iter()
                    .find(|x| x.id == t.id)
                    .map_or(0, |x| x.best)
            })
            .map(|i| t.d[i]);
        assert_eq!(at_best, Some(0.0), "{}", t.id);
    }
    // Images of the wrong size are refused, not resized silently.
    let small = RgbImage {
        width: 4,
        height: 4,
        data: vec![0; 48],
    };
    assert!(matches!(model.encode(&[&small]), Err(ModelError::Input(_))));
}

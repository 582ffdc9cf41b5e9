//! Fine-tuning the VAE's decoder on the goals the U-Net predicts.
//!
//! A goal image is `x_c + D(ẑ_s) − D(z_in)` (the residual decoding), where
//! ẑ_s is the mean of the U-Net's draws. The VAE's decoder was trained on
//! true latents E(x); the U-Net's mean lands near them but off by a
//! systematic error the decoder never saw. Training the decoder on the
//! predicted latents of pairs the U-Net has not trained on (a fresh
//! simulator data set), against the true goal image, teaches it the
//! mapping from what the U-Net says to what the goal looks like — at no
//! cost to inference, and with the U-Net, the encoder and so every latent
//! (the servo's included) unchanged. A share of each batch
//! ([`TrainOptions::truth_fraction`]) decodes the true goal's latent
//! instead, so the decoder stays a decoder of true latents too.

use std::path::Path;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use indicatif::ProgressBar;
use rand::Rng;

use crate::metrics::ssim_tensor;
use crate::optim::{learning_rate, AdamW, Ema};
use crate::tensors::TensorSet;
use crate::train::{
    append_log, load_init, loss_in_lanes, report, start_new_blocks_at_identity, step_rng,
    Checkpoint, TrainOptions, TrainReport,
};
use phytac_models::phy_ldm::ModelError;
use phytac_models::vae::{Vae, VaeConfig, DECODER_DEPTH_VARS, REFINER_VARS};

mod cache;

pub use cache::{
    cached_goals, pick_pairs, predict_goals, GoalsKey, PredictedGoals, GOALS_FILE, GOALS_KEY_FILE,
};

/// Refuses goal-decoder options no run can use: a truth fraction outside
/// [0, 1], an SSIM weight that is negative or not finite. Callers that
/// load data first may call it before, to fail fast.
pub fn check_options(opts: &TrainOptions) -> Result<(), ModelError> {
    if !(0.0..=1.0).contains(&opts.truth_fraction) {
        return Err(ModelError::Input(format!(
            "truth fraction {} is not in [0, 1]",
            opts.truth_fraction
        )));
    }
    if !(opts.ssim_weight.is_finite() && opts.ssim_weight >= 0.0) {
        return Err(ModelError::Input(format!(
            "SSIM weight {} is not a finite weight ≥ 0",
            opts.ssim_weight
        )));
    }
    Ok(())
}

/// Trains the decoder of the VAE in `init` (a `vae.safetensors`) on
/// `goals`. `config` may ask more [`VaeConfig::decoder_extra_blocks`] than
/// `init` holds; the new blocks then start as the identity, so step 0
/// decodes as `init` did; so does a [`VaeConfig::refiner`] that `init`
/// lacks. Each step draws `opts.batch` goals, decodes the predicted latent
/// (or, with probability `opts.truth_fraction`, the true one) and the
/// first contact's, and takes the L1 error, in [0, 1] pixel units, of
/// `x_c + D(z) − D(z_in)`, refined, against x_s. The encoder gets no
/// gradient and stays as it was; with `opts.freeze_decoder` the decoder
/// does not either, and only the refiner trains. The batch's rows are split over the compute lanes
/// ([`phytac_models::compute::run_in_lanes`]). Checkpoints go to
/// `ckpt_dir/goal_decoder`; an existing checkpoint there is resumed.
/// Cost per step: a decoder pass forward (and back, unless frozen) at
/// batch 2·`batch`, and the refiner's forward and back at `batch`.
pub fn train_goal_decoder(
    set: &TensorSet,
    goals: &PredictedGoals,
    config: VaeConfig,
    init: &Path,
    opts: &TrainOptions,
    ckpt_dir: &Path,
    progress: &ProgressBar,
) -> Result<(Vae, VarMap, Ema, TrainReport), ModelError> {
    check_options(opts)?;
    if opts.freeze_decoder && config.refiner.is_none() {
        return Err(ModelError::Input(
            "the decoder is frozen and the VAE has no refiner: nothing would train".into(),
        ));
    }
    let device = Device::Cpu;
    let n = goals.pairs.len();
    if n == 0 {
        return Err(ModelError::Input(
            "no pairs to train the goal decoder on".into(),
        ));
    }
    let mut varmap = VarMap::new();
    let vae = Vae::new(
        VarBuilder::from_varmap(&varmap, DType::F32, &device),
        config,
    )?;
    // A deeper decoder than `init`'s starts its new blocks as the
    // identity, and so does a refiner `init` lacks.
    let fresh = load_init(
        &mut varmap,
        Some(init),
        &[DECODER_DEPTH_VARS, REFINER_VARS],
        &[],
    )?;
    start_new_blocks_at_identity(&varmap, &fresh, DECODER_DEPTH_VARS)?;
    start_new_blocks_at_identity(&varmap, &fresh, REFINER_VARS)?;
    let mut adam = AdamW::new(&varmap, 0.0)?;
    let mut ema = Ema::new(&varmap, opts.ema_decay)?;
    let ckpt = Checkpoint {
        dir: ckpt_dir.join("goal_decoder"),
    };
    ckpt.create()?;
    let start = ckpt.restore(&mut varmap, &mut ema, &mut adam)?;
    // Row i < n is pair i's predicted latent, row n + i its true one.
    let latents = Tensor::cat(&[&goals.predicted, &goals.truth], 0)?;
    progress.set_length(opts.steps as u64);
    progress.set_position(start as u64);
    let t0 = Instant::now();
    let mut losses = Vec::new();
    for step in start..opts.steps {
        let mut rng = step_rng(opts.seed, step);
        let rows: Vec<usize> = (0..opts.batch).map(|_| rng.random_range(0..n)).collect();
        let mut truth_rows = 0usize;
        let pick: Vec<u32> = rows
            .iter()
            .map(|&r| {
                if rng.random::<f64>() < opts.truth_fraction {
                    truth_rows += 1;
                    (n + r) as u32
                } else {
                    r as u32
                }
            })
            .collect();
        let pick = Tensor::from_vec(pick, opts.batch, &device)?;
        let row_idx = Tensor::from_vec(
            rows.iter().map(|&r| r as u32).collect::<Vec<_>>(),
            opts.batch,
            &device,
        )?;
        let images = |f: &dyn Fn(usize) -> usize| -> Result<Tensor, ModelError> {
            let idx: Vec<usize> = rows.iter().map(|&r| f(goals.pairs[r])).collect();
            Ok(set.batch(&idx, &device)?)
        };
        let batch = [
            latents.index_select(&pick, 0)?,
            goals.first_contact.index_select(&row_idx, 0)?,
            images(&|p| set.pairs[p].x_c)?,
            images(&|p| set.pairs[p].x_s)?,
        ];
        let (lv, grads) = goal_loss_in_lanes(&vae, &batch, opts.ssim_weight, opts.freeze_decoder)?;
        let lr = learning_rate(step, opts.steps, opts.warmup, opts.lr, 0.05);
        adam.step_weighted(&grads, lr)?;
        ema.update(step)?;
        losses.push(lv.loss);
        append_log(
            &ckpt.log(),
            "step,loss,l1,ssim,truth_rows,lr",
            &format!("{step},{},{},{},{truth_rows},{lr}", lv.loss, lv.l1, lv.ssim),
        )?;
        progress.set_message(format!("L1 {:.4} SSIM {:.4}", lv.l1, lv.ssim));
        progress.inc(1);
        ckpt.save_if_due(step + 1, opts, &varmap, &ema, &adam)?;
    }
    let report = report(&losses, opts, t0);
    Ok((vae, varmap, ema, report))
}

/// The goal decoder's loss on a batch `[z, z_in, x_c, x_s]` (latents
/// unscaled, images in [−1, 1]): the L1 error, in [0, 1] pixel units, of
/// the residual decoding `x_c + D(z) − D(z_in)`, refined when the VAE has
/// a refiner, against x_s, plus `ssim_weight · (1 − SSIM)` of the same
/// images; rows split over the compute lanes. With `freeze_decoder` the
/// decoder's output is detached, so only the refiner gets gradients.
/// Returns the batch's mean loss, L1 and SSIM, and each lane's gradients
/// weighted by its share of the rows.
fn goal_loss_in_lanes(
    vae: &Vae,
    batch: &[Tensor; 4],
    ssim_weight: f64,
    freeze_decoder: bool,
) -> Result<(GoalLoss, Vec<(f64, candle_core::backprop::GradStore)>), ModelError> {
    let rows = batch[0].dim(0)?;
    let parts = std::sync::Mutex::new(Vec::new());
    let (loss, grads) = loss_in_lanes(rows, |start, len| {
        let [z, z_in, x_c, x_s] = batch.each_ref().map(|x| x.narrow(0, start, len));
        let x_c = x_c?;
        let mut decoded = vae.decode(&Tensor::cat(&[z?, z_in?], 0)?)?;
        if freeze_decoder {
            decoded = decoded.detach();
        }
        let goal = ((&x_c + decoded.narrow(0, 0, len)?)? - decoded.narrow(0, len, len)?)?;
        let goal = vae.refine(&x_c, &goal)?;
        // [−1, 1] → [0, 1] halves every difference.
        let (goal, x_s) = (((goal + 1.0)? * 0.5)?, ((x_s? + 1.0)? * 0.5)?);
        let l1 = (&goal - &x_s)?.abs()?.mean_all()?;
        let share = len as f64 / rows.max(1) as f64;
        let mut loss = l1.clone();
        let mut ssim_value = f64::NAN;
        if ssim_weight > 0.0 {
            let ssim = ssim_tensor(&goal, &x_s)?;
            ssim_value = f64::from(ssim.to_scalar::<f32>()?);
            loss = (loss + ((1.0 - ssim)? * ssim_weight)?)?;
        }
        let l1_value = f64::from(l1.to_scalar::<f32>()?);
        // A poisoned lock only means another lane panicked; its rows are
        // still this lane's to record.
        parts
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .push((share, l1_value, ssim_value));
        Ok(loss)
    })?;
    let parts = parts
        .into_inner()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let mean = |f: &dyn Fn(&(f64, f64, f64)) -> f64| parts.iter().map(|p| p.0 * f(p)).sum::<f64>();
    Ok((
        GoalLoss {
            loss: f64::from(loss),
            l1: mean(&|p| p.1),
            ssim: mean(&|p| p.2),
        },
        grads,
    ))
}

/// One goal-decoder step's loss and its parts.
#[derive(Debug, Clone, Copy)]
struct GoalLoss {
    /// What the step minimised.
    loss: f64,
    /// L1, [0, 1] pixel units.
    l1: f64,
    /// SSIM (NaN when not part of the loss).
    ssim: f64,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensors::tests::test_pair;

    /// 8×8 frames with distinct patterns, and `trajectories` trajectories
    /// of `frames` pairs each, pair (t, k) pairing frame k of trajectory t
    /// with its last (the goal).
    fn tiny_set(trajectories: usize, frames: u32) -> TensorSet {
        sized_set(trajectories, frames, 8)
    }

    /// [`tiny_set`] with `side × side` frames.
    fn sized_set(trajectories: usize, frames: u32, side: usize) -> TensorSet {
        let n_images = 4;
        TensorSet {
            width: side,
            height: side,
            images: (0..n_images as u8)
                .map(|k| {
                    (0..side * side * 3)
                        .map(|i| (i as u8).wrapping_mul(37).wrapping_add(40 * k))
                        .collect()
                })
                .collect(),
            is_depth: vec![false; n_images],
            pairs: (0..trajectories)
                .flat_map(|t| (1..=frames).map(move |f| test_pair(t, 0, f, f as usize % 3, 3)))
                .collect(),
        }
    }

    fn tiny_vae() -> VaeConfig {
        VaeConfig {
            in_channels: 3,
            latent_channels: 4,
            channels: vec![8, 8, 8],
            decoder_extra_blocks: 0,
            refiner: None,
        }
    }

    fn randn(shape: &[usize], seed: u64) -> Result<Tensor, ModelError> {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let n = shape.iter().product();
        Ok(Tensor::from_vec(
            phytac_models::phy_ldm::normal_vec(&mut rng, n),
            shape,
            &Device::Cpu,
        )?)
    }

    /// Three trajectories of ten pairs: three first-contact pairs, 27
    /// others. A quarter of 12 is 3 first contacts; asking for more than
    /// there are takes them all; asking for every pair takes every pair
    /// whatever the share.
    #[test]
    fn picked_pairs_hold_the_asked_share_of_first_contacts() {
        let set = tiny_set(3, 10);
        let first: std::collections::HashSet<usize> =
            set.first_contact_pairs().into_iter().collect();
        assert_eq!(first.len(), 3);
        let count_first = |v: &[usize]| v.iter().filter(|p| first.contains(p)).count();
        let v = pick_pairs(&set, 12, 0.25, 1);
        assert_eq!(v.len(), 12);
        assert!(v.windows(2).all(|w| w[0] < w[1]), "sorted, distinct: {v:?}");
        assert_eq!(count_first(&v), 3);
        assert_eq!(count_first(&pick_pairs(&set, 12, 1.0, 1)), 3);
        assert_eq!(count_first(&pick_pairs(&set, 12, 0.0, 1)), 0);
        assert_eq!(pick_pairs(&set, 100, 0.0, 1), (0..30).collect::<Vec<_>>());
        assert_ne!(pick_pairs(&set, 12, 0.25, 1), pick_pairs(&set, 12, 0.25, 2));
    }

    /// Decoding a latent equal to the first contact's, the residual
    /// decoding returns x_c exactly, whatever the decoder: the loss is then
    /// the byte L1 of x_c to x_s plus the weighted `1 − SSIM` of the two
    /// images by the metric's own [`crate::metrics::ssim`], split over
    /// lanes or not.
    #[test]
    fn no_change_costs_the_distance_of_first_contact_to_the_goal() -> Result<(), ModelError> {
        use crate::metrics::{ssim, PlanarImage};
        let set = sized_set(1, 5, 16);
        let vae = Vae::new(
            VarBuilder::from_varmap(&VarMap::new(), DType::F32, &Device::Cpu),
            tiny_vae(),
        )?;
        let z_in = randn(&[5, 4, 4, 4], 3)?;
        let (x_c, x_s): (Vec<usize>, Vec<usize>) = set.pairs.iter().map(|p| (p.x_c, p.x_s)).unzip();
        let batch = [
            z_in.clone(),
            z_in,
            set.batch(&x_c, &Device::Cpu)?,
            set.batch(&x_s, &Device::Cpu)?,
        ];
        let mut l1_sum = 0.0;
        let mut ssim_sum = 0.0;
        for (&c, &s) in x_c.iter().zip(&x_s) {
            for (a, b) in set.images[c].iter().zip(&set.images[s]) {
                l1_sum += f64::from(a.abs_diff(*b)) / 255.0;
            }
            let planar = |i: usize| PlanarImage::from_rgb8(16, 16, &set.images[i]);
            ssim_sum += ssim(&planar(c), &planar(s));
        }
        let l1 = l1_sum / (5 * 16 * 16 * 3) as f64;
        let mean_ssim = ssim_sum / 5.0;
        assert!(mean_ssim < 0.99, "the pairs must differ: SSIM {mean_ssim}");
        for weight in [0.0, 0.5] {
            let (loss, grads) = goal_loss_in_lanes(&vae, &batch, weight, false)?;
            let expected = l1 + weight * (1.0 - mean_ssim);
            assert!(
                (loss.loss - expected).abs() < 1e-5 && (loss.l1 - l1).abs() < 1e-5,
                "weight {weight}: {loss:?} against L1 {l1}, loss {expected}"
            );
            if weight > 0.0 {
                assert!(
                    (loss.ssim - mean_ssim).abs() < 1e-5,
                    "{loss:?} vs {mean_ssim}"
                );
            }
            let shares: f64 = grads.iter().map(|(w, _)| w).sum();
            assert!((shares - 1.0).abs() < 1e-12);
        }
        Ok(())
    }

    /// Two trajectories of four pairs of 16×16 frames, a tiny VAE saved
    /// as `dir/init.safetensors` (every variable redrawn at random when
    /// `all_random`, so none is zero as in a trained one), and random
    /// latents for every pair.
    fn decoder_fixture(
        dir: &Path,
        all_random: bool,
    ) -> Result<(TensorSet, Vae, std::path::PathBuf, PredictedGoals), ModelError> {
        let set = sized_set(2, 4, 16);
        let n = set.pairs.len();
        let init_map = VarMap::new();
        let vae = Vae::new(
            VarBuilder::from_varmap(&init_map, DType::F32, &Device::Cpu),
            tiny_vae(),
        )?;
        if all_random {
            for var in init_map.all_vars() {
                var.set(&Tensor::randn(0f32, 0.2, var.shape(), &Device::Cpu)?)?;
            }
        }
        std::fs::create_dir_all(dir).map_err(|source| ModelError::Missing {
            path: dir.to_path_buf(),
            source,
        })?;
        let init = dir.join("init.safetensors");
        init_map.save(&init)?;
        let goals = PredictedGoals {
            pairs: (0..n).collect(),
            predicted: randn(&[n, 4, 4, 4], 5)?,
            truth: randn(&[n, 4, 4, 4], 6)?,
            first_contact: randn(&[n, 4, 4, 4], 7)?,
        };
        Ok((set, vae, init, goals))
    }

    /// Options for the tiny runs: `steps` steps over the whole set (`batch`
    /// pairs) at learning rate 1e-2, no warm-up.
    fn tiny_run(steps: usize, batch: usize) -> TrainOptions {
        let mut opts = TrainOptions::vae();
        opts.steps = steps;
        opts.batch = batch;
        opts.lr = 1e-2;
        opts.warmup = 0;
        opts
    }

    /// Column `k` of a run's `goal_decoder/losses.csv` under `ckpt`.
    fn logged(ckpt: &Path, k: usize) -> Result<Vec<f64>, ModelError> {
        let path = ckpt.join("goal_decoder/losses.csv");
        let log = std::fs::read_to_string(&path)
            .map_err(|source| ModelError::Missing { path, source })?;
        Ok(log
            .lines()
            .skip(1)
            .filter_map(|l| l.split(',').nth(k)?.parse().ok())
            .collect())
    }

    fn mean(s: &[f64]) -> f64 {
        s.iter().sum::<f64>() / s.len() as f64
    }

    /// Training on L1 + SSIM moves every decoder variable, no encoder one,
    /// and lowers the loss and the L1 error of the goals it trains on.
    #[test]
    fn training_moves_the_decoder_alone_and_lowers_its_error() -> Result<(), ModelError> {
        let dir = std::env::temp_dir().join(format!("phytac-goaldec-{}", std::process::id()));
        let (set, _, init, goals) = decoder_fixture(&dir, false)?;
        let n = set.pairs.len();
        let mut opts = tiny_run(40, n);
        opts.ssim_weight = 0.5;
        opts.truth_fraction = 0.25;
        let pb = ProgressBar::hidden();
        let (_, after, _, report) =
            train_goal_decoder(&set, &goals, tiny_vae(), &init, &opts, &dir.join("ck"), &pb)?;
        crate::train::assert_only_the_decoder_moved(&init, &after)?;
        for (name, k) in [("loss", 1), ("L1", 2)] {
            let v = logged(&dir.join("ck"), k)?;
            assert_eq!(v.len(), 40);
            assert!(
                mean(&v[30..]) < 0.8 * mean(&v[..10]),
                "{name} {:.4} → {:.4}",
                mean(&v[..10]),
                mean(&v[30..])
            );
        }
        assert_eq!(report.steps_run, 40);
        let _ = std::fs::remove_dir_all(&dir);
        Ok(())
    }

    /// A trained decoder deepened by a block per level decodes exactly as
    /// it did before its first step (each new block's second convolution
    /// is zero, so the block adds nothing to its skip), while the new
    /// blocks' first convolutions keep a random start; a few steps then
    /// move every new block's ending variables off zero.
    #[test]
    fn deepening_the_decoder_keeps_its_function_and_trains_the_new_blocks() -> Result<(), ModelError>
    {
        let dir = std::env::temp_dir().join(format!("phytac-goaldeep-{}", std::process::id()));
        // A decoder whose every variable is non-zero, as a trained one's.
        let (set, shallow, init, goals) = decoder_fixture(&dir, true)?;
        let n = set.pairs.len();
        let deep = VaeConfig {
            decoder_extra_blocks: 1,
            ..tiny_vae()
        };
        let mut opts = tiny_run(0, n);
        let pb = ProgressBar::hidden();
        let (grown, grown_map, _, _) = train_goal_decoder(
            &set,
            &goals,
            deep.clone(),
            &init,
            &opts,
            &dir.join("a"),
            &pb,
        )?;
        let z = randn(&[3, 4, 4, 4], 9)?;
        let diff = (grown.decode(&z)? - shallow.decode(&z)?)?
            .abs()?
            .max_all()?
            .to_scalar::<f32>()?;
        assert_eq!(
            diff, 0.0,
            "the deepened decoder changed its output by {diff}"
        );
        let size = |map: &VarMap, name: &str| -> Result<f32, ModelError> {
            let data = map
                .data()
                .lock()
                .map_err(|_| ModelError::Input("variable map lock".into()))?;
            let Some(var) = data.get(name) else {
                return Err(ModelError::Input(format!("no variable {name}")));
            };
            Ok(var.as_tensor().abs()?.max_all()?.to_scalar::<f32>()?)
        };
        // Three levels, one new block each.
        let blocks: Vec<String> = (0..3)
            .map(|level| format!("{DECODER_DEPTH_VARS}{level}.0."))
            .collect();
        for b in &blocks {
            assert_eq!(size(&grown_map, &format!("{b}conv2.weight"))?, 0.0);
            assert!(size(&grown_map, &format!("{b}conv1.weight"))? > 0.0);
        }
        opts.steps = 5;
        let (_, trained, _, _) =
            train_goal_decoder(&set, &goals, deep, &init, &opts, &dir.join("b"), &pb)?;
        for b in &blocks {
            let moved = size(&trained, &format!("{b}conv2.weight"))?;
            assert!(moved > 0.0, "{b} did not train");
        }
        let _ = std::fs::remove_dir_all(&dir);
        Ok(())
    }

    /// A refiner added to a trained VAE starts as the identity (the goals
    /// decode exactly as before); trained with the decoder frozen, no
    /// decoder or encoder variable moves, every refiner variable is off
    /// zero (its output projection and its blocks' second convolutions
    /// started there), and the loss falls. Freezing the decoder of a VAE
    /// without a refiner is refused: nothing would train.
    #[test]
    fn an_added_refiner_starts_as_the_identity_and_trains_alone() -> Result<(), ModelError> {
        let dir = std::env::temp_dir().join(format!("phytac-goalref-{}", std::process::id()));
        let (set, plain, init, goals) = decoder_fixture(&dir, true)?;
        let n = set.pairs.len();
        let refined = VaeConfig {
            refiner: Some(phytac_models::refiner::RefinerConfig {
                channels: 8,
                blocks: 1,
            }),
            ..tiny_vae()
        };
        let mut opts = tiny_run(0, n);
        opts.freeze_decoder = true;
        let pb = ProgressBar::hidden();
        let (grown, _, _, _) = train_goal_decoder(
            &set,
            &goals,
            refined.clone(),
            &init,
            &opts,
            &dir.join("a"),
            &pb,
        )?;
        let x_c = set.batch(&[0, 1, 2], &Device::Cpu)?;
        let goal = plain.decode(&randn(&[3, 4, 4, 4], 9)?)?;
        let diff = (grown.refine(&x_c, &goal)? - &goal)?
            .abs()?
            .max_all()?
            .to_scalar::<f32>()?;
        assert_eq!(diff, 0.0, "the new refiner changed the goal by {diff}");

        opts.steps = 30;
        let (_, trained, _, _) =
            train_goal_decoder(&set, &goals, refined, &init, &opts, &dir.join("b"), &pb)?;
        let old = candle_core::safetensors::load(&init, &Device::Cpu)?;
        let data = trained
            .data()
            .lock()
            .map_err(|_| ModelError::Input("variable map lock".into()))?;
        let mut refiner_vars = 0;
        for (name, var) in data.iter() {
            match old.get(name) {
                Some(before) => {
                    let moved = (var.as_tensor() - before)?
                        .abs()?
                        .max_all()?
                        .to_scalar::<f32>()?;
                    assert_eq!(moved, 0.0, "{name} moved by {moved}");
                }
                None => {
                    assert!(name.starts_with(REFINER_VARS), "{name}");
                    let size = var.as_tensor().abs()?.max_all()?.to_scalar::<f32>()?;
                    assert!(size > 0.0, "{name} is zero after training");
                    refiner_vars += 1;
                }
            }
        }
        // conv_in, one block (two norms, two convolutions), norm_out and
        // proj_out: weight and bias each.
        assert_eq!(refiner_vars, 14);
        drop(data);
        let loss = logged(&dir.join("b"), 1)?;
        assert_eq!(loss.len(), 30);
        assert!(
            mean(&loss[25..]) < mean(&loss[..5]),
            "loss {:.4} → {:.4}",
            mean(&loss[..5]),
            mean(&loss[25..])
        );

        let refused =
            train_goal_decoder(&set, &goals, tiny_vae(), &init, &opts, &dir.join("c"), &pb);
        match refused {
            Err(ModelError::Input(m)) => assert!(m.contains("no refiner"), "{m}"),
            Err(e) => panic!("refused for another reason: {e}"),
            Ok(_) => panic!("a frozen decoder without a refiner trained"),
        }
        let _ = std::fs::remove_dir_all(&dir);
        Ok(())
    }

    /// The cache returns what was saved, selects rows by pair (none when
    /// one is missing) and joins new rows after the old.
    #[test]
    fn cached_goals_are_read_back_selected_and_joined() -> Result<(), ModelError> {
        let dir = std::env::temp_dir().join(format!("phytac-goalcache-{}", std::process::id()));
        std::fs::create_dir_all(&dir).map_err(|source| ModelError::Missing {
            path: dir.clone(),
            source,
        })?;
        let path = dir.join(GOALS_FILE);
        let goals = PredictedGoals {
            pairs: vec![2, 5, 9],
            predicted: randn(&[3, 4, 2, 2], 1)?,
            truth: randn(&[3, 4, 2, 2], 2)?,
            first_contact: randn(&[3, 4, 2, 2], 3)?,
        };
        goals.save(&path)?;
        let back = PredictedGoals::load(&path)?
            .ok_or_else(|| ModelError::Input("cache not read back".into()))?;
        assert_eq!(back.pairs, goals.pairs);
        let max_diff = |a: &Tensor, b: &Tensor| -> Result<f32, ModelError> {
            Ok((a - b)?.abs()?.max_all()?.to_scalar::<f32>()?)
        };
        assert_eq!(max_diff(&back.predicted, &goals.predicted)?, 0.0);
        let picked = back
            .select(&[9, 2])?
            .ok_or_else(|| ModelError::Input("rows 9, 2 not selected".into()))?;
        assert_eq!(picked.pairs, vec![9, 2]);
        assert_eq!(
            max_diff(
                &picked.truth.narrow(0, 0, 1)?,
                &goals.truth.narrow(0, 2, 1)?
            )?,
            0.0
        );
        assert!(back.select(&[2, 10])?.is_none());
        let more = PredictedGoals {
            pairs: vec![10],
            predicted: randn(&[1, 4, 2, 2], 4)?,
            truth: randn(&[1, 4, 2, 2], 5)?,
            first_contact: randn(&[1, 4, 2, 2], 6)?,
        };
        let joined = back.join(more.clone())?;
        assert_eq!(joined.pairs, vec![2, 5, 9, 10]);
        let ten = joined
            .select(&[10])?
            .ok_or_else(|| ModelError::Input("row 10 not selected".into()))?;
        assert_eq!(max_diff(&ten.first_contact, &more.first_contact)?, 0.0);
        assert!(PredictedGoals::load(&dir.join("absent"))?.is_none());
        let _ = std::fs::remove_dir_all(&dir);
        Ok(())
    }
}

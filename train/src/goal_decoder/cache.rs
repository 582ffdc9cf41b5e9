//! The goals a goal-decoder run trains on, predicted once and cached in the
//! checkpoint folder: the pairs picked, their predicted, true and
//! first-contact latents, and the key (data set, U-Net hash, sampler) that
//! says when a cache may be reused.

use std::path::Path;

use candle_core::{Device, Tensor};
use indicatif::ProgressBar;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::eval::goal_inputs;
use crate::tensors::TensorSet;
use phytac_models::phy_ldm::{ModelError, PhyLdm};

/// File in the checkpoint folder caching [`PredictedGoals`], so a resumed
/// or extended run predicts only the pairs it has not yet.
pub const GOALS_FILE: &str = "predicted_goals.safetensors";

/// Beside [`GOALS_FILE`]: what predicted them (the U-Net file's SHA-256
/// and the sampler); a cache made otherwise is not reused.
pub const GOALS_KEY_FILE: &str = "predicted_goals.json";

/// The latents a goal-decoder run trains on, one row per pair, all
/// unscaled (as the decoder takes them), `[N, C_z, h, w]` each.
#[derive(Debug, Clone)]
pub struct PredictedGoals {
    /// Indices into the set's pairs.
    pub pairs: Vec<usize>,
    /// The U-Net's goal latents (what [`PhyLdm::predict`] returns).
    pub predicted: Tensor,
    /// The true goals' latents, E(x_s).
    pub truth: Tensor,
    /// The first-contact frames' latents, E(x_c).
    pub first_contact: Tensor,
}

impl PredictedGoals {
    /// Writes the latents and the pair indices to `path` (safetensors).
    pub fn save(&self, path: &Path) -> Result<(), ModelError> {
        let n = self.pairs.len();
        let pairs: Vec<u32> = self.pairs.iter().map(|&p| p as u32).collect();
        let tensors = std::collections::HashMap::from([
            (
                "pairs".to_string(),
                Tensor::from_vec(pairs, n, &Device::Cpu)?,
            ),
            ("predicted".to_string(), self.predicted.clone()),
            ("truth".to_string(), self.truth.clone()),
            ("first_contact".to_string(), self.first_contact.clone()),
        ]);
        Ok(candle_core::safetensors::save(&tensors, path)?)
    }

    /// Reads what [`Self::save`] wrote; `None` when `path` is absent.
    pub fn load(path: &Path) -> Result<Option<Self>, ModelError> {
        if !path.exists() {
            return Ok(None);
        }
        let corrupt = |message: String| ModelError::Corrupt {
            path: path.to_path_buf(),
            message,
        };
        let mut t = candle_core::safetensors::load(path, &Device::Cpu)
            .map_err(|e| corrupt(e.to_string()))?;
        let mut take = |name: &str| {
            t.remove(name)
                .ok_or_else(|| corrupt(format!("no tensor {name:?}")))
        };
        let pairs: Vec<usize> = take("pairs")?
            .to_vec1::<u32>()?
            .into_iter()
            .map(|p| p as usize)
            .collect();
        let goals = Self {
            predicted: take("predicted")?,
            truth: take("truth")?,
            first_contact: take("first_contact")?,
            pairs,
        };
        let n = goals.pairs.len();
        for (name, x) in [
            ("predicted", &goals.predicted),
            ("truth", &goals.truth),
            ("first_contact", &goals.first_contact),
        ] {
            if x.dims().first() != Some(&n) || x.rank() != 4 {
                return Err(corrupt(format!(
                    "{name} is {:?}, {n} pairs need [{n}, C, h, w]",
                    x.dims()
                )));
            }
        }
        Ok(Some(goals))
    }

    /// The rows of `pairs`, in that order; `None` when one is not here.
    /// O(rows).
    pub fn select(&self, pairs: &[usize]) -> Result<Option<Self>, ModelError> {
        let row: std::collections::HashMap<usize, u32> = self
            .pairs
            .iter()
            .enumerate()
            .map(|(i, &p)| (p, i as u32))
            .collect();
        let Some(rows) = pairs
            .iter()
            .map(|p| row.get(p).copied())
            .collect::<Option<Vec<u32>>>()
        else {
            return Ok(None);
        };
        let idx = Tensor::from_vec(rows, pairs.len(), self.predicted.device())?;
        Ok(Some(Self {
            pairs: pairs.to_vec(),
            predicted: self.predicted.index_select(&idx, 0)?,
            truth: self.truth.index_select(&idx, 0)?,
            first_contact: self.first_contact.index_select(&idx, 0)?,
        }))
    }

    /// These rows followed by `other`'s (whose pairs must not be here).
    pub fn join(self, other: Self) -> Result<Self, ModelError> {
        if other.pairs.is_empty() {
            return Ok(self);
        }
        if self.pairs.is_empty() {
            return Ok(other);
        }
        let mut pairs = self.pairs;
        pairs.extend(other.pairs);
        Ok(Self {
            pairs,
            predicted: Tensor::cat(&[self.predicted, other.predicted], 0)?,
            truth: Tensor::cat(&[self.truth, other.truth], 0)?,
            first_contact: Tensor::cat(&[self.first_contact, other.first_contact], 0)?,
        })
    }
}

/// `n` distinct pairs of `set` drawn with `seed`, a `first_pair_fraction`
/// of them (as far as there are) first-contact pairs (the servo's query),
/// the rest from all others; sorted. O(pairs).
pub fn pick_pairs(set: &TensorSet, n: usize, first_pair_fraction: f64, seed: u64) -> Vec<usize> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut first = set.first_contact_pairs();
    let is_first: std::collections::HashSet<usize> = first.iter().copied().collect();
    let mut others: Vec<usize> = (0..set.pairs.len())
        .filter(|p| !is_first.contains(p))
        .collect();
    shuffle(&mut first, &mut rng);
    shuffle(&mut others, &mut rng);
    let n = n.min(set.pairs.len());
    let n_first = ((n as f64 * first_pair_fraction.clamp(0.0, 1.0)).round() as usize)
        .min(first.len())
        .max(n.saturating_sub(others.len()));
    let mut picked: Vec<usize> = first[..n_first]
        .iter()
        .chain(&others[..n - n_first])
        .copied()
        .collect();
    picked.sort_unstable();
    picked
}

fn shuffle(v: &mut [usize], rng: &mut ChaCha8Rng) {
    for i in (1..v.len()).rev() {
        v.swap(i, rng.random_range(0..=i));
    }
}

/// The U-Net's goal latents for `pairs` of `set`, as the server predicts
/// them (`steps` DDIM steps, the mean of `samples` draws, each pair
/// seeded by its index), beside the true goals' and first contacts'
/// latents. Cost: one [`PhyLdm::predict`] per pair, in batches of
/// `batch` U-Net rows (a goal's time at the defaults: docs/benchmarks.md).
pub fn predict_goals(
    model: &PhyLdm,
    set: &TensorSet,
    pairs: &[usize],
    steps: usize,
    samples: usize,
    batch: usize,
    progress: &ProgressBar,
) -> Result<PredictedGoals, ModelError> {
    let [c, h, w] = model.config.latent_shape();
    let scale = model.config.latent_scale;
    let image = |i: usize| phytac_image::RgbImage {
        width: set.width as u32,
        height: set.height as u32,
        data: set.images[i].clone(),
    };
    progress.set_length(pairs.len() as u64);
    let (mut predicted, mut truth, mut first) = (Vec::new(), Vec::new(), Vec::new());
    for chunk in pairs.chunks((batch / samples.max(1)).max(1)) {
        let inputs = goal_inputs(set, chunk, samples);
        for out in model.predict(&inputs, steps)? {
            predicted.extend(out.latent);
        }
        let goals: Vec<phytac_image::RgbImage> =
            chunk.iter().map(|&p| image(set.pairs[p].x_s)).collect();
        let both: Vec<&phytac_image::RgbImage> = goals
            .iter()
            .chain(inputs.iter().map(|g| &g.first_contact))
            .collect();
        let z = (phytac_models::compute::run(|| model.encode_scaled(&both))? / scale)?;
        let k = chunk.len();
        truth.extend(z.narrow(0, 0, k)?.flatten_all()?.to_vec1::<f32>()?);
        first.extend(z.narrow(0, k, k)?.flatten_all()?.to_vec1::<f32>()?);
        progress.inc(k as u64);
    }
    let shape = (pairs.len(), c, h, w);
    Ok(PredictedGoals {
        pairs: pairs.to_vec(),
        predicted: Tensor::from_vec(predicted, shape, &Device::Cpu)?,
        truth: Tensor::from_vec(truth, shape, &Device::Cpu)?,
        first_contact: Tensor::from_vec(first, shape, &Device::Cpu)?,
    })
}

/// What a cache of predicted goals was made by: the data set, the U-Net
/// file's SHA-256 and the sampler. A cache with another key is not reused.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct GoalsKey {
    /// The data set the pairs index.
    pub data: String,
    /// SHA-256 of the U-Net file that predicted them.
    pub unet_sha256: String,
    /// DDIM steps of each prediction.
    pub goal_steps: usize,
    /// Draws averaged into each prediction.
    pub goal_samples: usize,
}

/// The goals of `picked` (pairs of `set`), from the cache in `dir` where
/// it holds them under the same `key`, the rest predicted
/// ([`predict_goals`]) and added to the cache. Returns the goals, in
/// `picked`'s order, and how many were predicted now. Cost: one
/// prediction per pair not cached; reading and rewriting the cache.
pub fn cached_goals(
    model: &PhyLdm,
    set: &TensorSet,
    picked: &[usize],
    key: &GoalsKey,
    dir: &Path,
    progress: &ProgressBar,
) -> Result<(PredictedGoals, usize), ModelError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| ModelError::Missing { path, source }
    };
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let cache = dir.join(GOALS_FILE);
    let key_path = dir.join(GOALS_KEY_FILE);
    let same_key = std::fs::read(&key_path)
        .ok()
        .and_then(|b| serde_json::from_slice::<GoalsKey>(&b).ok())
        .is_some_and(|k| &k == key);
    let cached = if same_key {
        PredictedGoals::load(&cache)?
    } else {
        None
    };
    let have: std::collections::HashSet<usize> = cached
        .iter()
        .flat_map(|c| c.pairs.iter().copied())
        .collect();
    let missing: Vec<usize> = picked
        .iter()
        .copied()
        .filter(|p| !have.contains(p))
        .collect();
    let all = match (cached, missing.is_empty()) {
        (Some(c), true) => c,
        (cached, _) => {
            let new = predict_goals(
                model,
                set,
                &missing,
                key.goal_steps,
                key.goal_samples,
                32,
                progress,
            )?;
            let all = match cached {
                Some(c) => c.join(new)?,
                None => new,
            };
            all.save(&cache)?;
            let json = serde_json::to_vec_pretty(key).map_err(|e| ModelError::Corrupt {
                path: key_path.clone(),
                message: e.to_string(),
            })?;
            std::fs::write(&key_path, json).map_err(io(&key_path))?;
            all
        }
    };
    let goals = all
        .select(picked)?
        .ok_or_else(|| ModelError::Input("a picked pair has no prediction in the cache".into()))?;
    Ok((goals, missing.len()))
}

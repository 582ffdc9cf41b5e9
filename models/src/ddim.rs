//! The variance-preserving diffusion process (paper Eq. 4) and deterministic
//! DDIM sampling (Eq. 5), with per-sample timesteps.
//!
//! The schedule is the cosine schedule of Nichol & Dhariwal (2021):
//! `ᾱ(t) = f(t)/f(0)`, `f(t) = cos²(((t/T) + s)/(1 + s) · π/2)`, `s = 0.008`,
//! discretised through `β_t = 1 − ᾱ_t/ᾱ_{t−1}` clipped at 0.999. A
//! [`Schedule`] is plain data: share it between threads freely.

use candle_core::{DType, Device, Result, Tensor};
use serde::{Deserialize, Serialize};

/// What the denoising network predicts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Prediction {
    /// The noise ε (DDPM, Eq. 6 of the paper).
    #[default]
    Epsilon,
    /// The velocity v = √ᾱ·ε − √(1−ᾱ)·z0: the network's error reaches ẑ0
    /// unamplified at low signal-to-noise, where ε-prediction divides it
    /// by √ᾱ.
    V,
}

/// Offset `s` of the cosine schedule.
const COSINE_OFFSET: f64 = 0.008;
/// Largest β, as in improved DDPM: keeps `ᾱ` from collapsing at t = T.
const MAX_BETA: f64 = 0.999;

/// Smallest `ᾱ` sampling starts from (see [`Schedule::start_timestep`]).
pub const MIN_START_ALPHA_BAR: f64 = 1e-3;

/// The cosine schedule's closed form `ᾱ(t)`, for continuous `t ∈ [0, T]`.
pub fn cosine_alpha_bar(t: f64, steps: usize) -> f64 {
    let f = |t: f64| {
        let a = ((t / steps as f64) + COSINE_OFFSET) / (1.0 + COSINE_OFFSET)
            * std::f64::consts::FRAC_PI_2;
        a.cos().powi(2)
    };
    f(t) / f(0.0)
}

/// A discrete noise schedule of `T` training timesteps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Schedule {
    /// `β_t`, t = 0..T−1.
    pub betas: Vec<f64>,
    /// `ᾱ_t = Π_{i ≤ t} (1 − β_i)`.
    pub alpha_bars: Vec<f64>,
}

impl Schedule {
    /// The cosine schedule with `steps` timesteps: timestep `t` (0-based)
    /// has `ᾱ_t = ᾱ(t + 1)` of the closed form (until β clips). O(T).
    pub fn cosine(steps: usize) -> Self {
        let mut betas = Vec::with_capacity(steps);
        let mut alpha_bars = Vec::with_capacity(steps);
        let mut prod = 1.0;
        for t in 0..steps {
            let beta = (1.0
                - cosine_alpha_bar(t as f64 + 1.0, steps) / cosine_alpha_bar(t as f64, steps))
            .min(MAX_BETA);
            prod *= 1.0 - beta;
            betas.push(beta);
            alpha_bars.push(prod);
        }
        Self { betas, alpha_bars }
    }

    /// T.
    pub fn len(&self) -> usize {
        self.betas.len()
    }

    /// True for an empty schedule.
    pub fn is_empty(&self) -> bool {
        self.betas.is_empty()
    }

    /// `z_t = √ᾱ_t·z0 + √(1 − ᾱ_t)·ε` (Eq. 4) with one timestep per sample.
    /// `z0`, `eps`: `[B, …]`; `t.len() == B`, each `< T`.
    pub fn add_noise(&self, z0: &Tensor, eps: &Tensor, t: &[usize]) -> Result<Tensor> {
        let (a, s) = self.coefficients(t, z0.rank(), z0.dtype(), z0.device())?;
        z0.broadcast_mul(&a)? + eps.broadcast_mul(&s)?
    }

    /// The v-prediction target `v = √ᾱ_t·ε − √(1−ᾱ_t)·z0` (Salimans & Ho
    /// 2022), per-sample timesteps.
    pub fn velocity(&self, z0: &Tensor, eps: &Tensor, t: &[usize]) -> Result<Tensor> {
        let (a, s) = self.coefficients(t, z0.rank(), z0.dtype(), z0.device())?;
        eps.broadcast_mul(&a)? - z0.broadcast_mul(&s)?
    }

    /// ε implied by a predicted velocity at `z_t`:
    /// `ε = √ᾱ_t·v + √(1−ᾱ_t)·z_t`. Its implied ẑ0 is
    /// `√ᾱ_t·z_t − √(1−ᾱ_t)·v`, with no `1/√ᾱ_t` amplification of errors.
    pub fn eps_from_velocity(&self, z_t: &Tensor, v: &Tensor, t: &[usize]) -> Result<Tensor> {
        let (a, s) = self.coefficients(t, z_t.rank(), z_t.dtype(), z_t.device())?;
        v.broadcast_mul(&a)? + z_t.broadcast_mul(&s)?
    }

    /// ẑ0 implied by a predicted velocity at `z_t`: `√ᾱ_t·z_t − √(1−ᾱ_t)·v`.
    pub fn z0_from_velocity(&self, z_t: &Tensor, v: &Tensor, t: &[usize]) -> Result<Tensor> {
        let (a, s) = self.coefficients(t, z_t.rank(), z_t.dtype(), z_t.device())?;
        z_t.broadcast_mul(&a)? - v.broadcast_mul(&s)?
    }

    /// ẑ0 implied by a predicted ε at `z_t`: `(z_t − √(1−ᾱ_t)·ε)/√ᾱ_t`.
    pub fn z0_from_eps(&self, z_t: &Tensor, eps: &Tensor, t: &[usize]) -> Result<Tensor> {
        let (a, s) = self.coefficients(t, z_t.rank(), z_t.dtype(), z_t.device())?;
        z_t.sub(&eps.broadcast_mul(&s)?)?.broadcast_div(&a)
    }

    /// `(√ᾱ_t, √(1 − ᾱ_t))` per sample, shaped `[B, 1, …]` to broadcast.
    fn coefficients(
        &self,
        t: &[usize],
        rank: usize,
        dtype: DType,
        device: &Device,
    ) -> Result<(Tensor, Tensor)> {
        let mut a = Vec::with_capacity(t.len());
        let mut s = Vec::with_capacity(t.len());
        for &ti in t {
            let Some(&ab) = self.alpha_bars.get(ti) else {
                candle_core::bail!("timestep {ti} outside the schedule of {}", self.len());
            };
            a.push(ab.sqrt());
            s.push((1.0 - ab).sqrt());
        }
        let mut shape = vec![t.len()];
        shape.resize(rank.max(1), 1);
        Ok((
            Tensor::from_vec(a, shape.as_slice(), device)?.to_dtype(dtype)?,
            Tensor::from_vec(s, shape.as_slice(), device)?.to_dtype(dtype)?,
        ))
    }

    /// The timestep sampling starts from: the noisiest one whose
    /// `ᾱ_t ≥` [`MIN_START_ALPHA_BAR`]. ε-prediction recovers
    /// `ẑ0 = (z_t − √(1−ᾱ_t)·ε̂)/√ᾱ_t`, so an ε error is amplified by
    /// `1/√ᾱ_t`: at the cosine schedule's last step (ᾱ ≈ 2e-9) that is
    /// ×20,000 and the sample is noise; from here it is at most ×32. The
    /// pure-noise start stands in for z_t there (its signal part,
    /// `√ᾱ_t ≤ 0.032`, is negligible), as Stable Diffusion starts at
    /// ᾱ ≈ 0.005.
    pub fn start_timestep(&self) -> usize {
        self.alpha_bars
            .iter()
            .rposition(|&a| a >= MIN_START_ALPHA_BAR)
            .unwrap_or(0)
    }

    /// The `steps` DDIM timesteps, descending, evenly spaced ("trailing")
    /// over `[0, t_start]`: `t_k = ⌊(k + 1)·(t_start + 1)/steps⌋ − 1` for
    /// k = steps−1 … 0, so the first is [`Schedule::start_timestep`] and
    /// the last the least noisy. `steps` is clamped to `1..=t_start + 1`.
    pub fn ddim_timesteps(&self, steps: usize) -> Vec<usize> {
        let span = self.start_timestep() + 1;
        let steps = steps.clamp(1, span.max(1));
        (0..steps)
            .rev()
            .map(|k| ((k + 1) * span / steps).saturating_sub(1))
            .collect()
    }

    /// Deterministic DDIM (η = 0, Eq. 5) from `z_t_max` (`[B, …]`) in
    /// `steps` steps. `eps_model(z_t, t)` predicts ε for the batch, with `t`
    /// one timestep per sample (`[B]` f32). Each step:
    /// `ẑ0 = (z_t − √(1−ᾱ_t)·ε)/√ᾱ_t`, `z_prev = √ᾱ_prev·ẑ0 + √(1−ᾱ_prev)·ε`,
    /// with `ᾱ_prev = 1` after the last step, so the result is ẑ0.
    /// Cost: `steps` calls of the model.
    pub fn sample<F>(&self, z_start: &Tensor, steps: usize, mut eps_model: F) -> Result<Tensor>
    where
        F: FnMut(&Tensor, &Tensor) -> Result<Tensor>,
    {
        let b = z_start.dim(0)?;
        let rank = z_start.rank();
        let device = z_start.device().clone();
        let dtype = z_start.dtype();
        let ts = self.ddim_timesteps(steps);
        let mut z = z_start.clone();
        for (k, &t) in ts.iter().enumerate() {
            let t_tensor = Tensor::from_vec(vec![t as f32; b], b, &device)?;
            let eps = eps_model(&z, &t_tensor)?;
            let (a_t, s_t) = self.coefficients(&vec![t; b], rank, dtype, &device)?;
            let z0 = z.sub(&eps.broadcast_mul(&s_t)?)?.broadcast_div(&a_t)?;
            z = match ts.get(k + 1) {
                Some(&t_prev) => {
                    let (a_p, s_p) = self.coefficients(&vec![t_prev; b], rank, dtype, &device)?;
                    (z0.broadcast_mul(&a_p)? + eps.broadcast_mul(&s_p)?)?
                }
                None => z0,
            };
        }
        Ok(z)
    }
}

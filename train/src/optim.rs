//! AdamW with saveable moments, an exponential moving average of weights,
//! and the learning-rate schedule: what a resumable training run needs
//! (candle-nn's AdamW keeps its moments private, so a resumed run would
//! restart them at zero).

use std::collections::HashMap;
use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{Result, Tensor, Var};
use candle_nn::VarMap;

/// AdamW (Loshchilov & Hutter) over named variables.
#[derive(Debug)]
pub struct AdamW {
    vars: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    step: usize,
    /// β1, β2, ε, decoupled weight decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator guard.
    pub eps: f64,
    /// Decoupled weight decay per unit learning rate.
    pub weight_decay: f64,
}

impl AdamW {
    /// Optimises every variable of `varmap` (sorted by name, so moment files
    /// line up across runs).
    pub fn new(varmap: &VarMap, weight_decay: f64) -> Result<Self> {
        let mut vars: Vec<(String, Var)> = varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("variable map lock poisoned".into()))?
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let m = vars
            .iter()
            .map(|(_, v)| v.as_tensor().zeros_like())
            .collect::<Result<Vec<_>>>()?;
        let v = m.clone();
        Ok(Self {
            vars,
            m,
            v,
            step: 0,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay,
        })
    }

    /// Steps taken.
    pub fn steps(&self) -> usize {
        self.step
    }

    /// One update at learning rate `lr` from the gradients of `loss`.
    /// Variables without a gradient are left untouched.
    pub fn backward_step(&mut self, loss: &Tensor, lr: f64) -> Result<()> {
        self.step_weighted(&[(1.0, loss.backward()?)], lr)
    }

    /// One update at learning rate `lr` from the weighted sum of several
    /// gradient stores (`Σ w_i·g_i`: the losses of a batch's parts, each a
    /// mean over its rows, weighted by their shares of the rows, give the
    /// whole batch's gradient). Variables no store has a gradient for are
    /// left untouched. Cost: one pass over the variables per store.
    pub fn step_weighted(&mut self, grads: &[(f64, GradStore)], lr: f64) -> Result<()> {
        self.step += 1;
        let t = self.step as i32;
        let bc1 = 1.0 - self.beta1.powi(t);
        let bc2 = 1.0 - self.beta2.powi(t);
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let mut sum: Option<Tensor> = None;
            for (w, store) in grads {
                if let Some(g) = store.get(var) {
                    let g = if *w == 1.0 { g.clone() } else { (g * *w)? };
                    sum = Some(match sum {
                        Some(s) => (s + g)?,
                        None => g,
                    });
                }
            }
            let Some(g) = sum.as_ref() else { continue };
            let m = ((&self.m[i] * self.beta1)? + (g * (1.0 - self.beta1))?)?;
            let v = ((&self.v[i] * self.beta2)? + (g.sqr()? * (1.0 - self.beta2))?)?;
            let update = ((&m / bc1)? / ((&v / bc2)?.sqrt()? + self.eps)?)?;
            let w = var.as_tensor();
            let decayed = (w * (1.0 - lr * self.weight_decay))?;
            var.set(&(decayed - (update * lr)?)?)?;
            self.m[i] = m;
            self.v[i] = v;
        }
        Ok(())
    }

    /// Saves the moments and step count as safetensors.
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut map: HashMap<String, Tensor> = HashMap::new();
        for (i, (name, _)) in self.vars.iter().enumerate() {
            map.insert(format!("m.{name}"), self.m[i].clone());
            map.insert(format!("v.{name}"), self.v[i].clone());
        }
        map.insert(
            "step".into(),
            Tensor::new(&[self.step as f32], &candle_core::Device::Cpu)?,
        );
        candle_core::safetensors::save(&map, path)
    }

    /// Restores what [`AdamW::save`] wrote for the same variables.
    pub fn load(&mut self, path: &Path) -> Result<()> {
        let map = candle_core::safetensors::load(path, &candle_core::Device::Cpu)?;
        for (i, (name, _)) in self.vars.iter().enumerate() {
            let get = |k: String| {
                map.get(&k)
                    .cloned()
                    .ok_or_else(|| candle_core::Error::Msg(format!("{}: no {k}", path.display())))
            };
            self.m[i] = get(format!("m.{name}"))?;
            self.v[i] = get(format!("v.{name}"))?;
        }
        if let Some(s) = map.get("step") {
            self.step = s.to_vec1::<f32>()?.first().copied().unwrap_or(0.0) as usize;
        }
        Ok(())
    }
}

/// An exponential moving average of every variable of a map, the weights
/// that are shipped (smoother than the last iterate).
#[derive(Debug)]
pub struct Ema {
    decay: f64,
    shadow: Vec<(String, Var, Tensor)>,
}

impl Ema {
    /// Starts at the current weights.
    pub fn new(varmap: &VarMap, decay: f64) -> Result<Self> {
        let data = varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::Msg("variable map lock poisoned".into()))?;
        let mut shadow: Vec<(String, Var, Tensor)> = data
            .iter()
            .map(|(k, v)| Ok((k.clone(), v.clone(), v.as_tensor().detach().copy()?)))
            .collect::<Result<_>>()?;
        shadow.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(Self { decay, shadow })
    }

    /// `ema ← d·ema + (1 − d)·w`, with `d = min(decay, (1 + n)/(10 + n))`
    /// at step n so early averages are not dominated by the initialisation.
    pub fn update(&mut self, step: usize) -> Result<()> {
        let n = step as f64;
        let d = self.decay.min((1.0 + n) / (10.0 + n));
        for (_, var, ema) in self.shadow.iter_mut() {
            *ema = ((&*ema * d)? + (var.as_tensor().detach() * (1.0 - d))?)?;
        }
        Ok(())
    }

    /// The averaged weights by name.
    pub fn tensors(&self) -> HashMap<String, Tensor> {
        self.shadow
            .iter()
            .map(|(k, _, t)| (k.clone(), t.clone()))
            .collect()
    }

    /// Replaces the averages (on resume).
    pub fn load(&mut self, path: &Path) -> Result<()> {
        let map = candle_core::safetensors::load(path, &candle_core::Device::Cpu)?;
        for (name, _, ema) in self.shadow.iter_mut() {
            if let Some(t) = map.get(name) {
                *ema = t.clone();
            }
        }
        Ok(())
    }
}

/// Linear warm-up over `warmup` steps, then cosine decay from `peak` to
/// `floor·peak` at `total`.
pub fn learning_rate(step: usize, total: usize, warmup: usize, peak: f64, floor: f64) -> f64 {
    if step < warmup {
        return peak * (step + 1) as f64 / warmup as f64;
    }
    let span = total.saturating_sub(warmup).max(1) as f64;
    let p = ((step - warmup) as f64 / span).min(1.0);
    let cos = 0.5 * (1.0 + (std::f64::consts::PI * p).cos());
    peak * (floor + (1.0 - floor) * cos)
}

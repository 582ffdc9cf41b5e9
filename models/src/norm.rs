//! Group normalisation with an optional SiLU, and layer normalisation, each
//! fused into one pass forward and one pass backward (candle custom ops),
//! f32 and f64 on the CPU.
//!
//! candle-nn's `GroupNorm` is eight primitive ops (mean, subtract, square,
//! mean, add, sqrt, divide, affine), each a full pass over the activation
//! and each recorded for the backward, plus two more for SiLU; here the
//! forward is two passes per group (statistics, then normalise + affine +
//! activation) and the backward two more, parallel over (sample, group).
//! Statistics accumulate in f64.

use candle_core::{CpuStorage, CustomOp3, Layout, Module, Result, Shape, Tensor};
use candle_nn::{Init, VarBuilder};
use rayon::prelude::*;

use crate::fastmath::{vectorized, FastFloat};
use crate::storage::contiguous;

/// Group norm over `[B, C, …]` with per-channel scale and shift, then SiLU
/// when `silu` is set.
#[derive(Debug, Clone)]
pub struct GroupNormAct {
    weight: Tensor,
    bias: Tensor,
    groups: usize,
    eps: f64,
    silu: bool,
}

impl GroupNormAct {
    /// Scale (init 1) and shift (init 0) under `vb`, as candle-nn's
    /// `GroupNorm` names them (`weight`, `bias`), so weight files are
    /// interchangeable.
    pub fn new(
        vb: VarBuilder,
        channels: usize,
        groups: usize,
        eps: f64,
        silu: bool,
    ) -> Result<Self> {
        if groups == 0 || !channels.is_multiple_of(groups) {
            candle_core::bail!("{channels} channels do not split into {groups} groups");
        }
        Ok(Self {
            weight: vb.get_with_hints(channels, "weight", Init::Const(1.0))?,
            bias: vb.get_with_hints(channels, "bias", Init::Const(0.0))?,
            groups,
            eps,
            silu,
        })
    }

    /// The same normalisation without the activation.
    pub fn without_activation(&self) -> Self {
        Self {
            silu: false,
            ..self.clone()
        }
    }
}

impl Module for GroupNormAct {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        group_norm_act(
            x,
            &self.weight,
            &self.bias,
            self.groups,
            self.eps,
            self.silu,
        )
    }
}

/// `act(γ_c · (x − μ_g)/√(σ²_g + ε) + β_c)` over `[B, C, …]`.
pub fn group_norm_act(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    groups: usize,
    eps: f64,
    silu: bool,
) -> Result<Tensor> {
    let x = x.contiguous()?;
    x.apply_op3(
        &gamma.contiguous()?,
        &beta.contiguous()?,
        GroupNormOp { groups, eps, silu },
    )
}

#[derive(Debug, Clone, Copy)]
struct GroupNormOp {
    groups: usize,
    eps: f64,
    silu: bool,
}

/// σ(a), through the branch-free f32 exponential when the tensor is f32
/// (libm's f64 `exp` was most of the forward's time) and libm for f64.
#[inline(always)]
fn sigmoid<T: candle_core::WithDType>(a: f64) -> f64 {
    if T::DTYPE == candle_core::DType::F32 {
        f64::from(crate::fastmath::sigmoid_approx(a as f32))
    } else {
        1.0 / (1.0 + (-a).exp())
    }
}

/// Groups per parallel job for groups of `group_len` elements, so a job
/// has at least 16k elements: the U-Net's groups at batch 1 are a few
/// hundred, where splitting costs more than it saves.
fn groups_per_job(group_len: usize) -> usize {
    (16 * 1024usize).div_ceil(group_len.max(1))
}

/// (batch, channels, elements per channel) of a contiguous `[B, C, …]`.
fn geometry(dims: &[usize], groups: usize) -> Result<(usize, usize, usize)> {
    if dims.len() < 3 {
        candle_core::bail!("group norm needs [B, C, …], got {dims:?}");
    }
    let (b, c) = (dims[0], dims[1]);
    if !c.is_multiple_of(groups) {
        candle_core::bail!("{c} channels do not split into {groups} groups");
    }
    Ok((b, c, dims[2..].iter().product()))
}

/// Mean and 1/σ of one group's values, accumulated in f64 over
/// [`STAT_LANES`] independent lanes (one chained accumulator kept the
/// loop scalar).
#[inline(always)]
fn stats<T: candle_core::WithDType>(v: &[T], eps: f64) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let mut s = [0f64; STAT_LANES];
    let mut ss = [0f64; STAT_LANES];
    let mut chunks = v.chunks_exact(STAT_LANES);
    for c in &mut chunks {
        for ((a, q), &x) in s.iter_mut().zip(ss.iter_mut()).zip(c) {
            let x = x.to_f64();
            *a += x;
            *q += x * x;
        }
    }
    let (mut s, mut ss) = (s.iter().sum::<f64>(), ss.iter().sum::<f64>());
    for &x in chunks.remainder() {
        let x = x.to_f64();
        s += x;
        ss += x * x;
    }
    let mean = s / n;
    let var = (ss / n - mean * mean).max(0.0);
    (mean, 1.0 / (var + eps).sqrt())
}

/// Lanes of [`stats`].
const STAT_LANES: usize = 8;

fn forward_typed<T: FastFloat>(
    x: &[T],
    gamma: &[T],
    beta: &[T],
    dims: (usize, usize, usize),
    op: GroupNormOp,
) -> Vec<T> {
    let (_, c, hw) = dims;
    let cpg = c / op.groups;
    let group_len = cpg * hw;
    let mut out = vec![T::zero(); x.len()];
    out.par_chunks_mut(group_len)
        .zip(x.par_chunks(group_len))
        .with_min_len(groups_per_job(group_len))
        .enumerate()
        .for_each(|(bg, (o, xs))| {
            vectorized(
                #[inline(always)]
                || group_norm_group(o, xs, bg % op.groups, (gamma, beta), hw, op),
            )
        });
    out
}

/// One (sample, group) of the forward: `o` and `xs` hold its channels.
#[inline(always)]
fn group_norm_group<T: FastFloat>(
    o: &mut [T],
    xs: &[T],
    g: usize,
    (gamma, beta): (&[T], &[T]),
    hw: usize,
    op: GroupNormOp,
) {
    let cpg = xs.len() / hw.max(1);
    let (mean, inv) = stats(xs, op.eps);
    for (ci, (o, xs)) in o.chunks_exact_mut(hw).zip(xs.chunks_exact(hw)).enumerate() {
        let ch = g * cpg + ci;
        let scale = gamma[ch].to_f64() * inv;
        let shift = beta[ch].to_f64() - mean * scale;
        // Per element in T (f32: the fast exp), so the loop vectorises; the
        // statistics above stay f64.
        let (scale, shift) = (T::from_const(scale), T::from_const(shift));
        if op.silu {
            for (y, &v) in o.iter_mut().zip(xs) {
                let a = v * scale + shift;
                *y = a / (T::one() + (T::zero() - a).exp_k());
            }
        } else {
            for (y, &v) in o.iter_mut().zip(xs) {
                *y = v * scale + shift;
            }
        }
    }
}

/// Gradients (dx, dγ, dβ).
fn backward_typed<T: candle_core::WithDType>(
    x: &[T],
    gamma: &[T],
    beta: &[T],
    dy: &[T],
    dims: (usize, usize, usize),
    op: GroupNormOp,
) -> (Vec<T>, Vec<T>, Vec<T>) {
    let (_, c, hw) = dims;
    let cpg = c / op.groups;
    let group_len = cpg * hw;
    let n = group_len as f64;
    let mut dx = vec![T::from_f64(0.0); x.len()];
    // Per (sample, group): the channels' partial dγ, dβ.
    let partials: Vec<(usize, Vec<f64>, Vec<f64>)> = dx
        .par_chunks_mut(group_len)
        .zip(x.par_chunks(group_len))
        .zip(dy.par_chunks(group_len))
        .with_min_len(groups_per_job(group_len))
        .enumerate()
        .map(|(bg, ((dxs, xs), dys))| {
            let g = bg % op.groups;
            let (mean, inv) = stats(xs, op.eps);
            let mut dgamma = vec![0.0; cpg];
            let mut dbeta = vec![0.0; cpg];
            let mut sum_dxhat = 0.0;
            let mut sum_dxhat_xhat = 0.0;
            // da = dy·act'(a); dx̂ = da·γ. Stored in dxs for the second pass.
            let mut dxhat = vec![0.0f64; group_len];
            for ci in 0..cpg {
                let ch = g * cpg + ci;
                let ga = gamma[ch].to_f64();
                let be = beta[ch].to_f64();
                for k in ci * hw..(ci + 1) * hw {
                    let xhat = (xs[k].to_f64() - mean) * inv;
                    let a = ga * xhat + be;
                    let d = dys[k].to_f64();
                    let da = if op.silu {
                        let s = sigmoid::<T>(a);
                        d * s * (1.0 + a * (1.0 - s))
                    } else {
                        d
                    };
                    dgamma[ci] += da * xhat;
                    dbeta[ci] += da;
                    let dh = da * ga;
                    dxhat[k] = dh;
                    sum_dxhat += dh;
                    sum_dxhat_xhat += dh * xhat;
                }
            }
            let (m1, m2) = (sum_dxhat / n, sum_dxhat_xhat / n);
            for k in 0..group_len {
                let xhat = (xs[k].to_f64() - mean) * inv;
                let v = inv * (dxhat[k] - m1 - xhat * m2);
                dxs[k] = T::from_f64(v);
            }
            (g, dgamma, dbeta)
        })
        .collect();
    let mut dgamma = vec![0.0f64; c];
    let mut dbeta = vec![0.0f64; c];
    for (g, dga, dbe) in partials {
        for ci in 0..cpg {
            dgamma[g * cpg + ci] += dga[ci];
            dbeta[g * cpg + ci] += dbe[ci];
        }
    }
    let cast = |v: Vec<f64>| v.into_iter().map(|x| T::from_f64(x)).collect();
    (dx, cast(dgamma), cast(dbeta))
}

impl CustomOp3 for GroupNormOp {
    fn name(&self) -> &'static str {
        "phytac-group-norm-act"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let dims = geometry(l1.dims(), self.groups)?;
        if l2.dims() != [dims.1] || l3.dims() != [dims.1] {
            candle_core::bail!(
                "group norm: scale {:?} and shift {:?} must be [{}]",
                l2.dims(),
                l3.dims(),
                dims.1
            );
        }
        let out = match s1 {
            CpuStorage::F32(_) => CpuStorage::F32(forward_typed::<f32>(
                contiguous(s1, l1, "group norm", "input")?,
                contiguous(s2, l2, "group norm", "scale")?,
                contiguous(s3, l3, "group norm", "shift")?,
                dims,
                *self,
            )),
            CpuStorage::F64(_) => CpuStorage::F64(forward_typed::<f64>(
                contiguous(s1, l1, "group norm", "input")?,
                contiguous(s2, l2, "group norm", "scale")?,
                contiguous(s3, l3, "group norm", "shift")?,
                dims,
                *self,
            )),
            _ => candle_core::bail!("group norm: only f32 and f64 are supported"),
        };
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        beta: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dims = geometry(x.dims(), self.groups)?;
        let grad = grad.contiguous()?;
        macro_rules! run {
            ($t:ty) => {{
                let xs = x.flatten_all()?.to_vec1::<$t>()?;
                let ga = gamma.to_vec1::<$t>()?;
                let be = beta.to_vec1::<$t>()?;
                let dy = grad.flatten_all()?.to_vec1::<$t>()?;
                let (dx, dg, db) = backward_typed::<$t>(&xs, &ga, &be, &dy, dims, *self);
                (
                    Tensor::from_vec(dx, x.shape(), x.device())?,
                    Tensor::from_vec(dg, gamma.shape(), x.device())?,
                    Tensor::from_vec(db, beta.shape(), x.device())?,
                )
            }};
        }
        let (dx, dg, db) = match x.dtype() {
            candle_core::DType::F32 => run!(f32),
            candle_core::DType::F64 => run!(f64),
            d => candle_core::bail!("group norm: unsupported dtype {d:?}"),
        };
        Ok((Some(dx), Some(dg), Some(db)))
    }
}

/// Layer norm over the last dimension, `γ_i · (x_i − μ)/√(σ² + ε) + β_i` per
/// row, as `candle_nn::ops::layer_norm_slow` computes it, in one pass forward
/// and one backward (that function is eight recorded ops, and more in its
/// backward). Statistics accumulate in f64. Cost: O(elements), rows split
/// over the compute threads when there are more than 32k elements.
pub fn layer_norm(x: &Tensor, gamma: &Tensor, beta: &Tensor, eps: f64) -> Result<Tensor> {
    x.contiguous()?.apply_op3(
        &gamma.contiguous()?,
        &beta.contiguous()?,
        LayerNormOp { eps },
    )
}

#[derive(Debug, Clone, Copy)]
struct LayerNormOp {
    eps: f64,
}

/// Elements per parallel job of the layer norm.
const LAYER_NORM_JOB: usize = 16 * 1024;

/// Rows per parallel job for rows of `len` (1 row when rows are long).
fn layer_norm_rows_per_job(len: usize) -> usize {
    LAYER_NORM_JOB.div_ceil(len.max(1))
}

fn layer_norm_fwd<T: FastFloat>(x: &[T], gamma: &[T], beta: &[T], eps: f64) -> Vec<T> {
    let len = gamma.len();
    let mut y = vec![T::zero(); x.len()];
    let rows_per_job = layer_norm_rows_per_job(len);
    let job = |(i, out): (usize, &mut [T])| {
        let xs = &x[i * rows_per_job * len..][..out.len()];
        vectorized(
            #[inline(always)]
            || {
                for (o, r) in out.chunks_exact_mut(len).zip(xs.chunks_exact(len)) {
                    // Statistics in f64, the per-element affine in T.
                    let (mean, inv) = stats(r, eps);
                    let (mean, inv) = (T::from_const(mean), T::from_const(inv));
                    for ((o, &v), (&g, &b)) in o.iter_mut().zip(r).zip(gamma.iter().zip(beta)) {
                        *o = (v - mean) * inv * g + b;
                    }
                }
            },
        )
    };
    if x.len() < 2 * LAYER_NORM_JOB {
        y.chunks_mut(rows_per_job * len).enumerate().for_each(job);
    } else {
        y.par_chunks_mut(rows_per_job * len)
            .enumerate()
            .for_each(job);
    }
    y
}

/// Gradients (dx, dγ, dβ): with x̂ the normalised row and g = dy·γ,
/// dx = (g − mean(g) − x̂·mean(g·x̂))/σ, dγ = Σ_rows dy·x̂, dβ = Σ_rows dy.
fn layer_norm_bwd<T: candle_core::WithDType>(
    x: &[T],
    gamma: &[T],
    dy: &[T],
    eps: f64,
) -> (Vec<T>, Vec<T>, Vec<T>) {
    let len = gamma.len();
    let n = len as f64;
    let mut dx = vec![T::from_f64(0.0); x.len()];
    let rows_per_job = layer_norm_rows_per_job(len);
    let job = |(i, out): (usize, &mut [T])| -> (Vec<f64>, Vec<f64>) {
        let start = i * rows_per_job * len;
        let (xs, gs) = (&x[start..][..out.len()], &dy[start..][..out.len()]);
        let mut dgamma = vec![0.0; len];
        let mut dbeta = vec![0.0; len];
        for ((o, r), d) in out
            .chunks_exact_mut(len)
            .zip(xs.chunks_exact(len))
            .zip(gs.chunks_exact(len))
        {
            let (mean, inv) = stats(r, eps);
            let (mut sum_g, mut sum_gx) = (0.0, 0.0);
            for j in 0..len {
                let xhat = (r[j].to_f64() - mean) * inv;
                let dyj = d[j].to_f64();
                dgamma[j] += dyj * xhat;
                dbeta[j] += dyj;
                let g = dyj * gamma[j].to_f64();
                sum_g += g;
                sum_gx += g * xhat;
            }
            let (m1, m2) = (sum_g / n, sum_gx / n);
            for j in 0..len {
                let xhat = (r[j].to_f64() - mean) * inv;
                let g = d[j].to_f64() * gamma[j].to_f64();
                o[j] = T::from_f64(inv * (g - m1 - xhat * m2));
            }
        }
        (dgamma, dbeta)
    };
    let partials: Vec<(Vec<f64>, Vec<f64>)> = if x.len() < 2 * LAYER_NORM_JOB {
        dx.chunks_mut(rows_per_job * len)
            .enumerate()
            .map(job)
            .collect()
    } else {
        dx.par_chunks_mut(rows_per_job * len)
            .enumerate()
            .map(job)
            .collect()
    };
    let mut dgamma = vec![0.0f64; len];
    let mut dbeta = vec![0.0f64; len];
    for (dg, db) in partials {
        for j in 0..len {
            dgamma[j] += dg[j];
            dbeta[j] += db[j];
        }
    }
    let cast = |v: Vec<f64>| v.into_iter().map(|x| T::from_f64(x)).collect();
    (dx, cast(dgamma), cast(dbeta))
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "phytac-layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let Some(&len) = l1.dims().last() else {
            candle_core::bail!("layer norm: the input has no dimensions");
        };
        if len == 0 || l2.dims() != [len] || l3.dims() != [len] {
            candle_core::bail!(
                "layer norm: scale {:?} and shift {:?} must be [{len}], non-empty",
                l2.dims(),
                l3.dims()
            );
        }
        let out = match s1 {
            CpuStorage::F32(_) => CpuStorage::F32(layer_norm_fwd::<f32>(
                contiguous(s1, l1, "layer norm", "input")?,
                contiguous(s2, l2, "layer norm", "scale")?,
                contiguous(s3, l3, "layer norm", "shift")?,
                self.eps,
            )),
            CpuStorage::F64(_) => CpuStorage::F64(layer_norm_fwd::<f64>(
                contiguous(s1, l1, "layer norm", "input")?,
                contiguous(s2, l2, "layer norm", "scale")?,
                contiguous(s3, l3, "layer norm", "shift")?,
                self.eps,
            )),
            _ => candle_core::bail!("layer norm: only f32 and f64 are supported"),
        };
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        beta: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        macro_rules! run {
            ($t:ty) => {{
                let xs = x.flatten_all()?.to_vec1::<$t>()?;
                let ga = gamma.to_vec1::<$t>()?;
                let dy = grad.flatten_all()?.to_vec1::<$t>()?;
                let (dx, dg, db) = layer_norm_bwd::<$t>(&xs, &ga, &dy, self.eps);
                (
                    Tensor::from_vec(dx, x.shape(), x.device())?,
                    Tensor::from_vec(dg, gamma.shape(), x.device())?,
                    Tensor::from_vec(db, beta.shape(), x.device())?,
                )
            }};
        }
        let (dx, dg, db) = match x.dtype() {
            candle_core::DType::F32 => run!(f32),
            candle_core::DType::F64 => run!(f64),
            d => candle_core::bail!("layer norm: unsupported dtype {d:?}"),
        };
        Ok((Some(dx), Some(dg), Some(db)))
    }
}

//! GELU and softmax as single fused ops (candle custom ops with their own
//! backward), f32 and f64 on the CPU.
//!
//! candle's `gelu` calls libm's scalar `tanhf` per element and its backward
//! is a dozen recorded ops; `candle_nn::ops::softmax` is five ops forward
//! (max, subtract, exp, sum, divide) and more backward. In the U-Net at batch
//! 1 they were 14 % and 8 % of a forward pass. Here each is one pass forward
//! and one backward, with the branch-free exponential of
//! [`crate::fastmath`] in f32 (f64 keeps libm, for gradient checks).
//!
//! Cost: O(elements), split over the compute threads above 32k elements.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use crate::fastmath::{max_lanes, sum_lanes, vectorized, FastFloat};
use crate::storage::contiguous;

/// Elements per parallel job: below two of these the op runs on one
/// thread, as splitting costs more than it saves.
const CHUNK: usize = 16 * 1024;

/// √(2/π), the tanh-GELU's input scale.
const GELU_SCALE: f64 = 0.797_884_560_802_865_4;
/// The cubic coefficient of the tanh-GELU.
const GELU_CUBIC: f64 = 0.044_715;

/// Applies `f` to `out` chunk by chunk, with the chunk's offset, in
/// parallel when there is enough work.
fn for_chunks<T: Send>(out: &mut [T], f: impl Fn(usize, &mut [T]) + Sync) {
    if out.len() < 2 * CHUNK {
        vectorized(
            #[inline(always)]
            || f(0, out),
        );
    } else {
        out.par_chunks_mut(CHUNK).enumerate().for_each(|(i, o)| {
            vectorized(
                #[inline(always)]
                || f(i * CHUNK, o),
            )
        });
    }
}

/// The forward of a gradient op: `(saved, dy) → dx` by the kernel of the
/// storages' type, for two same-shaped contiguous f32 or f64 storages.
fn grad_fwd(
    op: &str,
    (s1, l1): (&CpuStorage, &Layout),
    (s2, l2): (&CpuStorage, &Layout),
    f32_kernel: impl Fn(&[f32], &[f32]) -> Vec<f32>,
    f64_kernel: impl Fn(&[f64], &[f64]) -> Vec<f64>,
) -> Result<(CpuStorage, Shape)> {
    if l1.dims() != l2.dims() {
        candle_core::bail!("{op}: {:?} against {:?}", l1.dims(), l2.dims());
    }
    let out = match (s1, s2) {
        (CpuStorage::F32(_), CpuStorage::F32(_)) => CpuStorage::F32(f32_kernel(
            contiguous(s1, l1, op, "first input")?,
            contiguous(s2, l2, op, "gradient")?,
        )),
        (CpuStorage::F64(_), CpuStorage::F64(_)) => CpuStorage::F64(f64_kernel(
            contiguous(s1, l1, op, "first input")?,
            contiguous(s2, l2, op, "gradient")?,
        )),
        _ => candle_core::bail!("{op}: f32 or f64, both alike"),
    };
    Ok((out, l1.shape().clone()))
}

/// The tanh-GELU, `0.5·x·(1 + tanh(√(2/π)·(x + 0.044715·x³)))`: the same
/// function as candle's `Tensor::gelu`, within 1e-6 in f32.
pub fn gelu(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Gelu)
}

#[derive(Debug, Clone, Copy)]
struct Gelu;

fn gelu_fwd<T: FastFloat>(x: &[T]) -> Vec<T> {
    let (c, k, half, one) = (
        T::from_const(GELU_SCALE),
        T::from_const(GELU_CUBIC),
        T::from_const(0.5),
        T::from_const(1.0),
    );
    let mut y = vec![T::zero(); x.len()];
    for_chunks(
        &mut y,
        #[inline(always)]
        |off, out| {
            for (o, &v) in out.iter_mut().zip(&x[off..]) {
                let t = (c * v * (one + k * v * v)).tanh_k();
                *o = half * v * (one + t);
            }
        },
    );
    y
}

/// dL/dx = dy·(0.5·(1 + t) + 0.5·x·(1 − t²)·√(2/π)·(1 + 3·0.044715·x²)).
fn gelu_bwd<T: FastFloat>(x: &[T], dy: &[T]) -> Vec<T> {
    let (c, k, half, one, three) = (
        T::from_const(GELU_SCALE),
        T::from_const(GELU_CUBIC),
        T::from_const(0.5),
        T::from_const(1.0),
        T::from_const(3.0),
    );
    let mut dx = vec![T::zero(); x.len()];
    for_chunks(
        &mut dx,
        #[inline(always)]
        |off, out| {
            for ((o, &v), &g) in out.iter_mut().zip(&x[off..]).zip(&dy[off..]) {
                let v2 = v * v;
                let t = (c * v * (one + k * v2)).tanh_k();
                let du = c * (one + three * k * v2);
                *o = g * (half * (one + t) + half * v * (one - t * t) * du);
            }
        },
    );
    dx
}

impl CustomOp1 for Gelu {
    fn name(&self) -> &'static str {
        "phytac-gelu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let out = match s {
            CpuStorage::F32(_) => {
                CpuStorage::F32(gelu_fwd::<f32>(contiguous(s, l, "gelu", "input")?))
            }
            CpuStorage::F64(_) => {
                CpuStorage::F64(gelu_fwd::<f64>(contiguous(s, l, "gelu", "input")?))
            }
            _ => candle_core::bail!("gelu: only f32 and f64 are supported"),
        };
        Ok((out, l.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let grad = grad.contiguous()?;
        Ok(Some(arg.contiguous()?.apply_op2_no_bwd(&grad, &GeluGrad)?))
    }
}

/// (x, dy) → dx of [`Gelu`]; no backward of its own.
#[derive(Debug, Clone, Copy)]
struct GeluGrad;

impl CustomOp2 for GeluGrad {
    fn name(&self) -> &'static str {
        "phytac-gelu-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        grad_fwd(
            "gelu grad",
            (s1, l1),
            (s2, l2),
            gelu_bwd::<f32>,
            gelu_bwd::<f64>,
        )
    }
}

/// Softmax over the last dimension, `e^{x_i − max}/Σ_j e^{x_j − max}`:
/// the function of `candle_nn::ops::softmax(x, D::Minus1)`.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Softmax)
}

#[derive(Debug, Clone, Copy)]
struct Softmax;

/// Rows per parallel job for rows of `len`, so each job has about
/// [`CHUNK`] elements.
fn rows_per_job(len: usize) -> usize {
    CHUNK.div_ceil(len.max(1))
}

/// Applies `f` to every row of `out` (rows of `len`) with the row's index,
/// in parallel when there is enough work.
fn for_rows<T: Send>(out: &mut [T], len: usize, f: impl Fn(usize, &mut [T]) + Sync) {
    if len == 0 {
        return;
    }
    if out.len() < 2 * CHUNK {
        vectorized(
            #[inline(always)]
            || out.chunks_mut(len).enumerate().for_each(|(i, r)| f(i, r)),
        );
    } else {
        let per_job = rows_per_job(len);
        out.par_chunks_mut(per_job * len)
            .enumerate()
            .for_each(|(j, rows)| {
                vectorized(
                    #[inline(always)]
                    || {
                        rows.chunks_mut(len)
                            .enumerate()
                            .for_each(|(i, r)| f(j * per_job + i, r))
                    },
                )
            });
    }
}

fn softmax_fwd<T: FastFloat>(x: &[T], len: usize) -> Vec<T> {
    let mut y = vec![T::zero(); x.len()];
    for_rows(
        &mut y,
        len,
        #[inline(always)]
        |i, row| {
            let xs = &x[i * len..][..len];
            let max = max_lanes(xs);
            // Separate passes, so the exponentials vectorise.
            for (o, &v) in row.iter_mut().zip(xs) {
                *o = (v - max).exp_k();
            }
            let inv = T::one() / sum_lanes(row, None);
            for o in row.iter_mut() {
                *o *= inv;
            }
        },
    );
    y
}

/// dx_i = y_i·(dy_i − Σ_j dy_j·y_j), row by row.
fn softmax_bwd<T: FastFloat>(y: &[T], dy: &[T], len: usize) -> Vec<T> {
    let mut dx = vec![T::zero(); y.len()];
    for_rows(
        &mut dx,
        len,
        #[inline(always)]
        |i, row| {
            let (ys, gs) = (&y[i * len..][..len], &dy[i * len..][..len]);
            let dot = sum_lanes(ys, Some(gs));
            for ((o, &a), &g) in row.iter_mut().zip(ys).zip(gs) {
                *o = a * (g - dot);
            }
        },
    );
    dx
}

fn last_dim(l: &Layout, op: &str) -> Result<usize> {
    match l.dims().last() {
        Some(&n) => Ok(n),
        None => candle_core::bail!("{op}: needs at least one dimension"),
    }
}

impl CustomOp1 for Softmax {
    fn name(&self) -> &'static str {
        "phytac-softmax"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let len = last_dim(l, "softmax")?;
        let out = match s {
            CpuStorage::F32(_) => CpuStorage::F32(softmax_fwd::<f32>(
                contiguous(s, l, "softmax", "input")?,
                len,
            )),
            CpuStorage::F64(_) => CpuStorage::F64(softmax_fwd::<f64>(
                contiguous(s, l, "softmax", "input")?,
                len,
            )),
            _ => candle_core::bail!("softmax: only f32 and f64 are supported"),
        };
        Ok((out, l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let grad = grad.contiguous()?;
        Ok(Some(
            res.contiguous()?.apply_op2_no_bwd(&grad, &SoftmaxGrad)?,
        ))
    }
}

/// (y, dy) → dx of [`Softmax`]; no backward of its own.
#[derive(Debug, Clone, Copy)]
struct SoftmaxGrad;

impl CustomOp2 for SoftmaxGrad {
    fn name(&self) -> &'static str {
        "phytac-softmax-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let len = last_dim(l1, "softmax grad")?;
        grad_fwd(
            "softmax grad",
            (s1, l1),
            (s2, l2),
            |y, dy| softmax_bwd::<f32>(y, dy, len),
            |y, dy| softmax_bwd::<f64>(y, dy, len),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var, D};

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
        (a - b)
            .and_then(|d| d.abs())
            .and_then(|d| d.flatten_all())
            .and_then(|d| d.max(0))
            .and_then(|d| d.to_dtype(DType::F64))
            .and_then(|d| d.to_scalar::<f64>())
            .unwrap_or(f64::INFINITY)
    }

    /// max |a − b| / (|b| + 1e-7) over the elements.
    fn max_rel_diff(a: &Tensor, b: &Tensor) -> f64 {
        let rel = || -> Result<f64> {
            let r = ((a - b)?.abs()? / (b.abs()? + 1e-7)?)?;
            r.flatten_all()?
                .max(0)?
                .to_dtype(DType::F64)?
                .to_scalar::<f64>()
        };
        rel().unwrap_or(f64::INFINITY)
    }

    /// A `shape` tensor of N(0, σ²) f32 values from a fixed seed.
    fn seeded_normal(shape: (usize, usize), sigma: f32, seed: u64) -> Result<Tensor> {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let v = crate::phy_ldm::normal_vec(&mut rng, shape.0 * shape.1);
        Tensor::from_vec(v, shape, &Device::Cpu)? * f64::from(sigma)
    }

    /// The value and input gradient of `sum(f(x)·w)` for fixed random `w`.
    fn value_and_grad(
        x: &Var,
        w: &Tensor,
        f: impl Fn(&Tensor) -> Result<Tensor>,
    ) -> Result<(Tensor, Tensor)> {
        let y = f(x.as_tensor())?;
        let loss = (&y * w)?.sum_all()?;
        let grads = loss.backward()?;
        let Some(g) = grads.get(x.as_tensor()) else {
            candle_core::bail!("no gradient reached x");
        };
        Ok((y, g.clone()))
    }

    #[test]
    fn gelu_and_softmax_match_candle_forward_and_backward_in_f32() -> Result<()> {
        // Odd sizes, a row length that is not a power of two, and enough
        // elements to take the parallel path.
        for shape in [(3usize, 7usize), (40, 1001)] {
            let x = Var::from_tensor(&(seeded_normal(shape, 3.0, 1)?))?;
            let w = seeded_normal(shape, 1.0, 2)?;
            let (y_new, g_new) = value_and_grad(&x, &w, gelu)?;
            let (y_ref, g_ref) = value_and_grad(&x, &w, |t| t.gelu())?;
            assert!(
                max_abs_diff(&y_new, &y_ref) < 2e-6,
                "gelu forward {shape:?}"
            );
            // candle's backward rounds its constants to 6 digits.
            assert!(
                max_abs_diff(&g_new, &g_ref) < 1e-4,
                "gelu backward {shape:?}"
            );
            let (y_new, g_new) = value_and_grad(&x, &w, softmax_last_dim)?;
            let (y_ref, g_ref) = value_and_grad(&x, &w, |t| candle_nn::ops::softmax(t, D::Minus1))?;
            // Per element 1e-5 relative: f32 exp and a 1001-term f32 sum.
            let rel = max_rel_diff(&y_new, &y_ref);
            assert!(rel < 1e-5, "softmax forward {shape:?}: {rel:e}");
            assert!(
                max_abs_diff(&g_new, &g_ref) < 1e-5,
                "softmax backward {shape:?}"
            );
        }
        Ok(())
    }

    /// Central differences of `sum(f(x)·w)` against the analytic gradient,
    /// in f64.
    fn finite_difference_check(f: impl Fn(&Tensor) -> Result<Tensor>) -> Result<()> {
        let dev = Device::Cpu;
        let x0 = Tensor::randn(0f64, 2.0, (4, 9), &dev)?;
        let w = Tensor::randn(0f64, 1.0, (4, 9), &dev)?;
        let x = Var::from_tensor(&x0)?;
        let (_, g) = value_and_grad(&x, &w, &f)?;
        let g = g.flatten_all()?.to_vec1::<f64>()?;
        let base = x0.flatten_all()?.to_vec1::<f64>()?;
        let h = 1e-6;
        for i in [0usize, 5, 17, 35] {
            let at = |d: f64| -> Result<f64> {
                let mut v = base.clone();
                v[i] += d;
                let xt = Tensor::from_vec(v, (4, 9), &dev)?;
                (f(&xt)? * &w)?.sum_all()?.to_scalar::<f64>()
            };
            let numeric = (at(h)? - at(-h)?) / (2.0 * h);
            assert!(
                (numeric - g[i]).abs() < 1e-6 * (1.0 + numeric.abs()),
                "element {i}: numeric {numeric}, analytic {}",
                g[i]
            );
        }
        Ok(())
    }

    #[test]
    fn gelu_gradient_passes_a_finite_difference_check() -> Result<()> {
        finite_difference_check(gelu)
    }

    #[test]
    fn softmax_gradient_passes_a_finite_difference_check() -> Result<()> {
        finite_difference_check(softmax_last_dim)
    }

    #[test]
    fn softmax_rows_sum_to_one_even_for_large_inputs() -> Result<()> {
        let x = Tensor::new(&[[1000f32, 1000.0, -1000.0], [0.0, 0.0, 0.0]], &Device::Cpu)?;
        let y = softmax_last_dim(&x)?.to_vec2::<f32>()?;
        assert!((y[0][0] - 0.5).abs() < 1e-6 && (y[0][1] - 0.5).abs() < 1e-6);
        assert!(y[0][2] < 1e-30);
        assert!(y[1].iter().all(|&v| (v - 1.0 / 3.0).abs() < 1e-6));
        Ok(())
    }
}

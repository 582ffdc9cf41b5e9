//! 2-D convolution at GEMM speed on the CPU, forward and backward.
//!
//! candle's CPU conv2d runs a direct loop (about 31 GFLOP/s on the 2-core
//! machine where its matmul reaches 110–186), and its input gradient goes
//! through an even slower `conv_transpose2d`. Here every pass is GEMMs on
//! the same `gemm` crate candle's matmul uses, sample by sample and block
//! by block of output positions, so each block's columns stay in cache:
//!
//! - forward: `Y_b = W · cols_b`, written straight into `[B, C_out, H_o,
//!   W_o]` through the GEMM's strides, with position-major columns
//!   `[k_h·k_w·C_in, positions]` built from a zero-padded planar copy of
//!   the sample (each row of taps a few contiguous runs). Positions are
//!   the GEMM's long, contiguous dimension, which its packing copies with
//!   vector moves; patch-major columns cost it a scalar transpose (the
//!   forward measured 1.2–1.4× slower that way at 32 channels);
//! - the backward passes use patch-major columns `[positions,
//!   k_h·k_w·C_in]` from a zero-padded channels-last copy (a patch's
//!   values from one input row are one contiguous run): there the
//!   contraction is over positions, and the patch dimension is the one
//!   their GEMMs want contiguous;
//! - weight gradient: `dW_hwc = Σ_b dY_b · cols_b`, one partial sum per
//!   thread;
//! - input gradient: `dcols_b = dY_bᵀ · W_hwc`, scatter-added back by the
//!   same contiguous runs.
//!
//! A 1×1, stride-1, unpadded convolution skips the columns: they are the
//! input itself. Samples run in parallel (rayon) when the batch has enough
//! of them to go round the threads, otherwise the GEMMs parallelise
//! themselves. The bias is its own fused op ([`add_channel_bias`]).
//!
//! Cost: the GEMMs' `2·C_out·C_in·k_h·k_w·B·H_o·W_o` flops per pass, plus
//! per block one pass over its columns (`BLOCK·C_in·k_h·k_w` floats of
//! per-thread scratch) and per sample a padded copy of its input.

use candle_core::{CpuStorage, CustomOp2, Layout, Module, Result, Shape, Tensor};
use candle_nn::{Init, VarBuilder};
use rayon::prelude::*;

/// Stride and zero padding of a square-kernel convolution (dilation 1,
/// one group).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvConfig {
    /// Stride along both axes.
    pub stride: usize,
    /// Zero padding on every side.
    pub padding: usize,
}

impl Default for ConvConfig {
    fn default() -> Self {
        Self {
            stride: 1,
            padding: 0,
        }
    }
}

/// The geometry of one convolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Geometry {
    batch: usize,
    c_in: usize,
    h: usize,
    w: usize,
    c_out: usize,
    kh: usize,
    kw: usize,
    stride: usize,
    pad: usize,
    ho: usize,
    wo: usize,
}

impl Geometry {
    fn new(x: &[usize], w: &[usize], cfg: ConvConfig) -> Result<Self> {
        let (&[batch, c_in, h, wd], &[c_out, c_in_k, kh, kw]) = (x, w) else {
            candle_core::bail!("conv2d: expected 4-D input and kernel, got {x:?} and {w:?}")
        };
        if c_in != c_in_k {
            candle_core::bail!("conv2d: input has {c_in} channels, kernel expects {c_in_k}");
        }
        if cfg.stride == 0 {
            candle_core::bail!("conv2d: stride must be ≥ 1");
        }
        if h + 2 * cfg.padding < kh || wd + 2 * cfg.padding < kw {
            candle_core::bail!("conv2d: kernel {kh}×{kw} larger than the padded input {h}×{wd}");
        }
        Ok(Self {
            batch,
            c_in,
            h,
            w: wd,
            c_out,
            kh,
            kw,
            stride: cfg.stride,
            pad: cfg.padding,
            ho: (h + 2 * cfg.padding - kh) / cfg.stride + 1,
            wo: (wd + 2 * cfg.padding - kw) / cfg.stride + 1,
        })
    }

    /// Rows of the column matrix: C_in·k_h·k_w.
    fn k(&self) -> usize {
        self.c_in * self.kh * self.kw
    }

    /// Output positions per sample.
    fn n(&self) -> usize {
        self.ho * self.wo
    }

    /// Whether the columns are the input itself.
    fn pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.stride == 1 && self.pad == 0
    }

    /// Multiply-adds ×2 of the forward pass.
    fn flops(&self) -> f64 {
        2.0 * (self.c_out * self.k() * self.batch * self.n()) as f64
    }
}

/// The element types the kernels run on.
trait Float:
    Copy + Send + Sync + 'static + num_traits::Zero + num_traits::One + std::ops::AddAssign
{
    /// Runs `f` on this thread's scratch buffer of at least `len` elements
    /// (contents unspecified). The buffer is kept between calls: a fresh
    /// multi-megabyte column matrix per call costs its page faults, which
    /// measured more than the GEMM itself at the U-Net's shapes.
    fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [Self]) -> R) -> R;
}

macro_rules! float_with_scratch {
    ($t:ty) => {
        impl Float for $t {
            fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [Self]) -> R) -> R {
                thread_local! {
                    static SCRATCH: std::cell::RefCell<Vec<$t>> = const { std::cell::RefCell::new(Vec::new()) };
                }
                SCRATCH.with(|cell| {
                    // Taken out while in use, so a nested call would get a
                    // buffer of its own rather than a borrow panic.
                    let mut buf = cell.take();
                    if buf.len() < len {
                        buf.resize(len, 0.0);
                    }
                    let out = f(&mut buf[..len]);
                    cell.replace(buf);
                    out
                })
            }
        }
    };
}
float_with_scratch!(f32);
float_with_scratch!(f64);

/// The GEMM's parallelism on the compute threads.
fn gemm_parallelism() -> gemm::Parallelism {
    match crate::compute::threads() {
        1 => gemm::Parallelism::None,
        t => gemm::Parallelism::Rayon(t),
    }
}

/// One past the largest index a `rows × cols` matrix with these
/// (non-negative) strides addresses.
fn extent(rows: usize, cols: usize, (rs, cs): (isize, isize)) -> usize {
    if rows == 0 || cols == 0 {
        return 0;
    }
    (rows - 1) * rs.unsigned_abs() + (cols - 1) * cs.unsigned_abs() + 1
}

/// `dst = lhs · rhs`, or `dst += lhs · rhs` when `accumulate`, for an
/// `m × k` lhs and `k × n` rhs with non-negative (row, column) strides.
///
/// Safe to call with any arguments: it panics, before touching memory,
/// when a stride is negative or a buffer is too short for the extents and
/// strides it is given (three multiplications per call, nothing next to
/// the GEMM). `&mut` and `&` already rule out aliasing between `dst` and
/// the operands.
#[allow(clippy::too_many_arguments)]
fn gemm_acc<T: Float>(
    parallelism: gemm::Parallelism,
    accumulate: bool,
    (m, n, k): (usize, usize, usize),
    dst: &mut [T],
    (dst_rs, dst_cs): (isize, isize),
    lhs: &[T],
    (lhs_rs, lhs_cs): (isize, isize),
    rhs: &[T],
    (rhs_rs, rhs_cs): (isize, isize),
) {
    assert!(
        [dst_rs, dst_cs, lhs_rs, lhs_cs, rhs_rs, rhs_cs]
            .iter()
            .all(|&s| s >= 0),
        "gemm_acc: negative stride"
    );
    assert!(
        extent(m, n, (dst_rs, dst_cs)) <= dst.len(),
        "gemm_acc: dst too short"
    );
    assert!(
        extent(m, k, (lhs_rs, lhs_cs)) <= lhs.len(),
        "gemm_acc: lhs too short"
    );
    assert!(
        extent(k, n, (rhs_rs, rhs_cs)) <= rhs.len(),
        "gemm_acc: rhs too short"
    );
    // SAFETY: the asserts above guarantee that every element the (m, n, k)
    // extents and non-negative strides address lies inside `dst`, `lhs` and
    // `rhs`; the borrows guarantee that `dst` aliases neither operand.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            dst_cs,
            dst_rs,
            accumulate,
            lhs.as_ptr(),
            lhs_cs,
            lhs_rs,
            rhs.as_ptr(),
            rhs_cs,
            rhs_rs,
            if accumulate { T::one() } else { T::zero() },
            T::one(),
            false,
            false,
            false,
            parallelism,
        )
    }
}

/// One sample's input, zero-padded and channels-last: `[H + 2p, W + 2p,
/// C_in]`, so that the k_w·C_in values a patch takes from one input row are
/// contiguous.
fn padded_nhwc<T: Float>(x: &[T], g: &Geometry, b: usize) -> Vec<T> {
    let (wp, c) = (g.w + 2 * g.pad, g.c_in);
    let mut out = vec![T::zero(); (g.h + 2 * g.pad) * wp * c];
    let hw = g.h * g.w;
    let sample = &x[b * c * hw..][..c * hw];
    // Written in order, read from C_in planes at once: writing at stride
    // C_in instead (one cache line per value) took 16 % of the forward
    // when the forward used this copy too.
    for y in 0..g.h {
        let row = &mut out[((y + g.pad) * wp + g.pad) * c..][..g.w * c];
        for (xx, px) in row.chunks_exact_mut(c).enumerate() {
            for (ci, v) in px.iter_mut().enumerate() {
                *v = sample[ci * hw + y * g.w + xx];
            }
        }
    }
    out
}

/// Patch-major columns for output positions `first..first + count` of one
/// sample, from its [`padded_nhwc`] copy: `count` rows of K values in
/// (k_y, k_x, c) order, each row k_h contiguous runs of k_w·C_in: the
/// layout of the backward passes, whose GEMMs want the patch dimension
/// contiguous.
fn im2col_rows<T: Float>(xp: &[T], g: &Geometry, first: usize, cols: &mut [T]) {
    let (wp, run) = (g.w + 2 * g.pad, g.kw * g.c_in);
    for (r, patch) in cols.chunks_exact_mut(g.k()).enumerate() {
        let (oy, ox) = ((first + r) / g.wo, (first + r) % g.wo);
        for (ky, dst) in patch.chunks_exact_mut(run).enumerate() {
            let start = ((oy * g.stride + ky) * wp + ox * g.stride) * g.c_in;
            dst.copy_from_slice(&xp[start..][..run]);
        }
    }
}

/// The kernel `[C_out, C_in, k_h, k_w]` in the columns' (k_y, k_x, c)
/// order: `[C_out, k_h·k_w·C_in]`.
fn kernel_hwc<T: Float>(w: &[T], g: &Geometry) -> Vec<T> {
    let (k, taps) = (g.k(), g.kh * g.kw);
    let mut out = vec![T::zero(); g.c_out * k];
    for (co, dst) in out.chunks_exact_mut(k).enumerate() {
        for c in 0..g.c_in {
            for t in 0..taps {
                dst[t * g.c_in + c] = w[(co * g.c_in + c) * taps + t];
            }
        }
    }
    out
}

/// Output positions per block of columns (about; the forward takes whole
/// output rows): the block's columns (`BLOCK · K` floats, 590 kB at K =
/// 288) stay in the core's L2 cache between im2col writing them and the
/// GEMM reading them, so the 9× expanded matrix never travels to memory.
const BLOCK: usize = 512;

/// Calls `f(first, rows, cols)` for each block of up to [`BLOCK`] output
/// positions of one sample, `cols` being the block's patch-major columns
/// built from the sample's [`padded_nhwc`] copy `xp` (in this thread's
/// scratch buffer).
fn for_each_block<T: Float>(xp: &[T], g: &Geometry, mut f: impl FnMut(usize, usize, &[T])) {
    let (k, n) = (g.k(), g.n());
    for first in (0..n).step_by(BLOCK) {
        let rows = BLOCK.min(n - first);
        T::with_scratch(rows * k, |cols: &mut [T]| {
            im2col_rows(xp, g, first, cols);
            f(first, rows, cols);
        });
    }
}

/// One sample's input, zero-padded, channels first: `[C_in, H + 2p, W +
/// 2p]`, one contiguous copy per input row.
fn padded_planar<T: Float>(x: &[T], g: &Geometry, b: usize) -> Vec<T> {
    let (hp, wp) = (g.h + 2 * g.pad, g.w + 2 * g.pad);
    let mut out = vec![T::zero(); g.c_in * hp * wp];
    let sample = &x[b * g.c_in * g.h * g.w..][..g.c_in * g.h * g.w];
    for (plane, dst) in sample
        .chunks_exact(g.h * g.w)
        .zip(out.chunks_exact_mut(hp * wp))
    {
        for (y, row) in plane.chunks_exact(g.w).enumerate() {
            dst[(y + g.pad) * wp + g.pad..][..g.w].copy_from_slice(row);
        }
    }
    out
}

/// Position-major columns for output rows `oy..oy + rows` of one sample,
/// from its [`padded_planar`] copy: `[K, rows·W_o]`, row (c, k_y, k_x)
/// holding that tap's input value for every output position of the
/// block: `rows` runs of W_o values, contiguous at stride 1 and every
/// s-th input value at stride s. This is the layout the forward GEMM
/// reads without repacking: its long dimension (positions) is contiguous,
/// and gemm packs a strided left operand one scalar at a time — 30 % of a
/// 32 → 32 forward, against the GEMM's own 47 %, when the columns were
/// patch-major. (Splitting each padded row into its stride phases, so
/// that stride 2 copies contiguous runs too, measured no faster.)
fn im2col_planar<T: Float>(xpp: &[T], g: &Geometry, oy: usize, rows: usize, cols: &mut [T]) {
    let (hp, wp) = (g.h + 2 * g.pad, g.w + 2 * g.pad);
    let m = rows * g.wo;
    let mut tap_rows = cols.chunks_exact_mut(m);
    for plane in xpp.chunks_exact(hp * wp) {
        for ky in 0..g.kh {
            for kx in 0..g.kw {
                let Some(dst) = tap_rows.next() else { return };
                for (r, d) in dst.chunks_exact_mut(g.wo).enumerate() {
                    let src = &plane[((oy + r) * g.stride + ky) * wp + kx..];
                    if g.stride == 1 {
                        copy_run(d, &src[..g.wo]);
                    } else {
                        for (o, &v) in d.iter_mut().zip(src.iter().step_by(g.stride)) {
                            *o = v;
                        }
                    }
                }
            }
        }
    }
}

/// `dst.copy_from_slice(src)` for the short runs of the columns (W_o
/// values), inlined: the columns are thousands of such runs per sample,
/// and a libc `memmove` call per run cost 20 % of a 32 → 32 forward.
#[inline(always)]
fn copy_run<T: Copy>(dst: &mut [T], src: &[T]) {
    let mut d = dst.chunks_exact_mut(8);
    let mut s = src.chunks_exact(8);
    for (a, b) in (&mut d).zip(&mut s) {
        a.copy_from_slice(b);
    }
    for (a, &b) in d.into_remainder().iter_mut().zip(s.remainder()) {
        *a = b;
    }
}

/// Output rows per forward block: about [`BLOCK`] positions, so the
/// block's columns stay in L2 between being written and read.
fn forward_rows_per_block(g: &Geometry) -> usize {
    (BLOCK / g.wo.max(1)).max(1)
}

fn forward_typed<T: Float>(x: &[T], w: &[T], g: &Geometry) -> Vec<T> {
    let (k, n) = (g.k(), g.n());
    if g.pointwise() {
        // The columns are the input itself: per sample Y_b = W · X_b,
        // straight into [B, C_out, N] (measured 1.6 ms against 2.9 ms through
        // the patch-major path for 96→32 at batch 16 on 16 × 28).
        let sample_out = g.c_out * n;
        let mut y = vec![T::zero(); g.batch * sample_out];
        let one_sample = |b: usize, y_b: &mut [T], parallelism: gemm::Parallelism| {
            gemm_acc(
                parallelism,
                false,
                (g.c_out, n, k),
                y_b,
                (n as isize, 1),
                w,
                (k as isize, 1),
                &x[b * k * n..][..k * n],
                (n as isize, 1),
            );
        };
        for_each_sample(&mut y, sample_out, g.batch, one_sample);
        return y;
    }
    // Each sample's output [C_out, N] is written in place, block by block
    // of output rows, the GEMM's destination read column-major (position
    // fastest); the kernel is read in place as Wᵀ [K, C_out] (strides
    // (1, K)). gemm packs that operand either way; a transposed copy made
    // at every call was scattered stores of every weight, 20 % of a batch-1
    // U-Net forward (U-Net forward 7.7 → 5.1 ms at batch 1 and 59 → 48 ms
    // at batch 16 without it, `networks` bench).
    let sample_out = g.c_out * n;
    let mut y = vec![T::zero(); g.batch * sample_out];

    let rows_per_block = forward_rows_per_block(g);
    let one_sample = |b: usize, y_b: &mut [T], parallelism: gemm::Parallelism| {
        let xpp = padded_planar(x, g, b);
        for oy in (0..g.ho).step_by(rows_per_block) {
            let rows = rows_per_block.min(g.ho - oy);
            let m = rows * g.wo;
            T::with_scratch(m * k, |cols: &mut [T]| {
                im2col_planar(&xpp, g, oy, rows, cols);
                gemm_acc(
                    parallelism,
                    false,
                    (m, g.c_out, k),
                    &mut y_b[oy * g.wo..],
                    (1, n as isize),
                    cols,
                    (1, m as isize),
                    w,
                    (1, k as isize),
                );
            });
        }
    };
    for_each_sample(&mut y, sample_out, g.batch, one_sample);
    y
}

/// Calls `one_sample(b, y_b, parallelism)` for each sample's output
/// `y_b` (`sample_out` values): samples in parallel with single-threaded
/// GEMMs when there are at least as many as compute threads — gemm's own
/// threads lose to one thread on these small products (448 × 576 × 64:
/// 146 against 89 GFLOP/s) — else one by one with threaded GEMMs.
fn for_each_sample<T: Float>(
    y: &mut [T],
    sample_out: usize,
    batch: usize,
    one_sample: impl Fn(usize, &mut [T], gemm::Parallelism) + Sync,
) {
    if batch >= crate::compute::threads() {
        y.par_chunks_mut(sample_out)
            .enumerate()
            .for_each(|(b, y_b)| one_sample(b, y_b, gemm::Parallelism::None));
    } else {
        let parallelism = gemm_parallelism();
        for (b, y_b) in y.chunks_mut(sample_out).enumerate() {
            one_sample(b, y_b, parallelism);
        }
    }
}

/// Samples per parallel job of the backward passes: the batch split into
/// one run per compute thread (all of it on one job below two samples a
/// thread, where the GEMMs parallelise themselves instead).
fn sample_jobs(batch: usize) -> (usize, gemm::Parallelism) {
    let threads = crate::compute::threads();
    if batch >= 2 * threads {
        (batch.div_ceil(threads), gemm::Parallelism::None)
    } else {
        (batch.max(1), gemm_parallelism())
    }
}

/// dW, sample by sample from the same patch-major columns as the forward:
/// `dW_hwc [C_out, K] = Σ_b dY_b [C_out, N] · cols_b [N, K]`, one partial
/// sum per job, then the kernel's (c, k_y, k_x) order restored. Each
/// block's columns stay in cache, and dY is read in place (a batched
/// `[K, B·N]` column matrix was 33 MB at the VAE's 32 → 32 shape).
fn weight_grad_typed<T: Float>(dy: &[T], x: &[T], g: &Geometry) -> Vec<T> {
    let (k, n) = (g.k(), g.n());
    let (per_job, parallelism) = sample_jobs(g.batch);
    let job = |samples: std::ops::Range<usize>| -> Vec<T> {
        let mut dw = vec![T::zero(); g.c_out * k];
        for b in samples {
            let dy_b = &dy[b * g.c_out * n..][..g.c_out * n];
            if g.pointwise() {
                // dW [C_out, C_in] += dY_b · X_bᵀ, X_b read by strides.
                let x_b = &x[b * k * n..][..k * n];
                gemm_acc(
                    parallelism,
                    true,
                    (g.c_out, k, n),
                    &mut dw,
                    (k as isize, 1),
                    dy_b,
                    (n as isize, 1),
                    x_b,
                    (1, n as isize),
                );
                continue;
            }
            let xp = padded_nhwc(x, g, b);
            for_each_block(&xp, g, |first, rows, cols| {
                gemm_acc(
                    parallelism,
                    true,
                    (g.c_out, k, rows),
                    &mut dw,
                    (k as isize, 1),
                    &dy_b[first..],
                    (n as isize, 1),
                    cols,
                    (k as isize, 1),
                );
            });
        }
        dw
    };
    let starts: Vec<usize> = (0..g.batch).step_by(per_job).collect();
    let partials: Vec<Vec<T>> = if starts.len() > 1 {
        starts
            .par_iter()
            .map(|&s| job(s..(s + per_job).min(g.batch)))
            .collect()
    } else {
        vec![job(0..g.batch)]
    };
    let mut sum = vec![T::zero(); g.c_out * k];
    for p in partials {
        for (a, v) in sum.iter_mut().zip(p) {
            *a += v;
        }
    }
    if g.pointwise() {
        return sum;
    }
    // (k_y, k_x, c) → (c, k_y, k_x).
    let taps = g.kh * g.kw;
    let mut dw = vec![T::zero(); g.c_out * k];
    for (co, src) in sum.chunks_exact(k).enumerate() {
        for c in 0..g.c_in {
            for t in 0..taps {
                dw[(co * g.c_in + c) * taps + t] = src[t * g.c_in + c];
            }
        }
    }
    dw
}

/// dX, sample by sample: `dcols [N, K] = dY_bᵀ · W_hwc`, block by block,
/// scatter-added into a padded channels-last gradient (k_h contiguous runs
/// per patch, the transpose of the forward's gather), then moved back to
/// `[C_in, H, W]`.
fn input_grad_typed<T: Float>(dy: &[T], w: &[T], g: &Geometry) -> Vec<T> {
    let (k, n) = (g.k(), g.n());
    let plane = g.c_in * g.h * g.w;
    let mut dx = vec![T::zero(); g.batch * plane];
    let (per_job, parallelism) = sample_jobs(g.batch);
    let w_hwc = if g.pointwise() {
        Vec::new()
    } else {
        kernel_hwc(w, g)
    };
    let one_sample = |b: usize, dx_b: &mut [T]| {
        let dy_b = &dy[b * g.c_out * n..][..g.c_out * n];
        if g.pointwise() {
            // dX_b [C_in, N] = Wᵀ · dY_b, W read by strides.
            gemm_acc(
                parallelism,
                false,
                (k, n, g.c_out),
                dx_b,
                (n as isize, 1),
                w,
                (1, k as isize),
                dy_b,
                (n as isize, 1),
            );
            return;
        }
        let (wp, run) = (g.w + 2 * g.pad, g.kw * g.c_in);
        let mut dxp = vec![T::zero(); (g.h + 2 * g.pad) * wp * g.c_in];
        for first in (0..n).step_by(BLOCK) {
            let rows = BLOCK.min(n - first);
            T::with_scratch(rows * k, |dcols: &mut [T]| {
                gemm_acc(
                    parallelism,
                    false,
                    (rows, k, g.c_out),
                    dcols,
                    (k as isize, 1),
                    &dy_b[first..],
                    (1, n as isize),
                    &w_hwc,
                    (k as isize, 1),
                );
                for (r, patch) in dcols.chunks_exact(k).enumerate() {
                    let (oy, ox) = ((first + r) / g.wo, (first + r) % g.wo);
                    for (ky, src) in patch.chunks_exact(run).enumerate() {
                        let start = ((oy * g.stride + ky) * wp + ox * g.stride) * g.c_in;
                        for (d, &v) in dxp[start..][..run].iter_mut().zip(src) {
                            *d += v;
                        }
                    }
                }
            });
        }
        for (c, out) in dx_b.chunks_exact_mut(g.h * g.w).enumerate() {
            for (y, row) in out.chunks_exact_mut(g.w).enumerate() {
                let base = ((y + g.pad) * wp + g.pad) * g.c_in + c;
                for (xx, o) in row.iter_mut().enumerate() {
                    *o = dxp[base + xx * g.c_in];
                }
            }
        }
    };
    if per_job < g.batch {
        dx.par_chunks_mut(plane)
            .enumerate()
            .for_each(|(b, dx_b)| one_sample(b, dx_b));
    } else {
        for (b, dx_b) in dx.chunks_mut(plane).enumerate() {
            one_sample(b, dx_b);
        }
    }
    dx
}

/// Runs a kernel on two CPU storages of one float type (f32 or f64),
/// each required contiguous.
macro_rules! run_typed {
    ($kernel:ident, $s1:expr, $l1:expr, $what1:expr, $s2:expr, $l2:expr, $what2:expr, $g:expr) => {
        match ($s1, $s2) {
            (CpuStorage::F32(a), CpuStorage::F32(b)) => CpuStorage::F32($kernel(
                contiguous(a, $l1, $what1)?,
                contiguous(b, $l2, $what2)?,
                $g,
            )),
            (CpuStorage::F64(a), CpuStorage::F64(b)) => CpuStorage::F64($kernel(
                contiguous(a, $l1, $what1)?,
                contiguous(b, $l2, $what2)?,
                $g,
            )),
            _ => candle_core::bail!(
                "conv2d: {} and {} must both be f32 or both f64",
                $what1,
                $what2
            ),
        }
    };
}

fn contiguous<'a, T>(s: &'a [T], l: &Layout, what: &str) -> Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&s[a..b]),
        None => candle_core::bail!("conv2d: {what} must be contiguous"),
    }
}

/// Forward op: (input, kernel) → output.
#[derive(Debug, Clone, Copy)]
struct ConvForward(ConvConfig);

impl CustomOp2 for ConvForward {
    fn name(&self) -> &'static str {
        "phytac-conv2d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = Geometry::new(l1.dims(), l2.dims(), self.0)?;
        let shape = Shape::from((g.batch, g.c_out, g.ho, g.wo));
        let out = run_typed!(forward_typed, s1, l1, "input", s2, l2, "kernel", &g);
        Ok((out, shape))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let dx = grad.apply_op2_no_bwd(w, &ConvInputGrad(self.0, x.dims4()?))?;
        let dw = grad.apply_op2_no_bwd(x, &ConvWeightGrad(self.0, w.dims4()?))?;
        Ok((Some(dx), Some(dw)))
    }
}

/// (dY, kernel) → dX.
#[derive(Debug, Clone, Copy)]
struct ConvInputGrad(ConvConfig, (usize, usize, usize, usize));

impl CustomOp2 for ConvInputGrad {
    fn name(&self) -> &'static str {
        "phytac-conv2d-input-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (b, c, h, w) = self.1;
        let g = Geometry::new(&[b, c, h, w], l2.dims(), self.0)?;
        let out = run_typed!(input_grad_typed, s1, l1, "gradient", s2, l2, "kernel", &g);
        Ok((out, Shape::from(self.1)))
    }
}

/// (dY, input) → dW.
#[derive(Debug, Clone, Copy)]
struct ConvWeightGrad(ConvConfig, (usize, usize, usize, usize));

impl CustomOp2 for ConvWeightGrad {
    fn name(&self) -> &'static str {
        "phytac-conv2d-weight-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (co, ci, kh, kw) = self.1;
        let g = Geometry::new(l2.dims(), &[co, ci, kh, kw], self.0)?;
        let out = run_typed!(weight_grad_typed, s1, l1, "gradient", s2, l2, "input", &g);
        Ok((out, Shape::from(self.1)))
    }
}

/// `conv2d(x, w)` with GEMM forward and backward. `x`: `[B, C_in, H, W]`,
/// `w`: `[C_out, C_in, k, k]`, f32 or f64, on the CPU.
pub fn conv2d(x: &Tensor, w: &Tensor, cfg: ConvConfig) -> Result<Tensor> {
    let x = x.contiguous()?;
    let w = w.contiguous()?;
    x.apply_op2(&w, ConvForward(cfg))
}

/// `y + b` with the bias broadcast over the positions of each channel:
/// `y` `[B, C, …]`, `b` `[C]` (a convolution's bias, or a linear layer's
/// on `[rows, C]`) or `[B, C]` (a per-sample embedding). One contiguous pass forward; backward, dy passes
/// to `y` untouched and `b` gets its sums over positions (and samples), one
/// pass. candle's `broadcast_add` reaches the same result through a strided
/// reduction in its backward, 6 % of a U-Net training step.
pub fn add_channel_bias(y: &Tensor, b: &Tensor) -> Result<Tensor> {
    y.contiguous()?.apply_op2(&b.contiguous()?, ChannelBias)
}

#[derive(Debug, Clone, Copy)]
struct ChannelBias;

/// (samples, channels, positions per channel, whether the bias is per
/// sample) of `y` and `b` for [`add_channel_bias`].
fn bias_geometry(y: &[usize], b: &[usize]) -> Result<(usize, usize, usize, bool)> {
    if y.len() < 2 {
        candle_core::bail!("channel bias: input {y:?} has no channel axis");
    }
    let (batch, c) = (y[0], y[1]);
    let n = y[2..].iter().product();
    match b {
        [bc] if *bc == c => Ok((batch, c, n, false)),
        [bb, bc] if *bb == batch && *bc == c => Ok((batch, c, n, true)),
        _ => candle_core::bail!("channel bias: {b:?} is neither [{c}] nor [{batch}, {c}]"),
    }
}

fn channel_bias_typed<T: Float>(y: &[T], b: &[T], geo: (usize, usize, usize, bool)) -> Vec<T> {
    let (_, c, n, per_sample) = geo;
    let mut out = y.to_vec();
    if n == 1 && !per_sample {
        // [rows, C] with the bias on the last axis (a linear layer's).
        for row in out.chunks_exact_mut(c) {
            for (o, &v) in row.iter_mut().zip(b) {
                *o += v;
            }
        }
        return out;
    }
    for (row, plane) in out.chunks_mut(n.max(1)).enumerate() {
        let v = if per_sample { b[row] } else { b[row % c] };
        for o in plane.iter_mut() {
            *o += v;
        }
    }
    out
}

fn channel_sum_typed<T: Float>(dy: &[T], geo: (usize, usize, usize, bool)) -> Vec<T> {
    let (batch, c, n, per_sample) = geo;
    let mut db = vec![T::zero(); if per_sample { batch * c } else { c }];
    if n == 1 && !per_sample {
        for row in dy.chunks_exact(c) {
            for (d, &v) in db.iter_mut().zip(row) {
                *d += v;
            }
        }
        return db;
    }
    for (row, plane) in dy.chunks(n.max(1)).enumerate() {
        let mut s = T::zero();
        for &v in plane {
            s += v;
        }
        db[if per_sample { row } else { row % c }] += s;
    }
    db
}

impl CustomOp2 for ChannelBias {
    fn name(&self) -> &'static str {
        "phytac-channel-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let geo = bias_geometry(l1.dims(), l2.dims())?;
        let out = run_typed!(channel_bias_typed, s1, l1, "input", s2, l2, "bias", geo);
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        y: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let geo = bias_geometry(y.dims(), b.dims())?;
        let db = grad.contiguous()?.apply_op1_no_bwd(&ChannelSum(geo))?;
        Ok((Some(grad.clone()), Some(db.reshape(b.shape())?)))
    }
}

/// dY → the bias gradient of [`ChannelBias`].
#[derive(Debug, Clone, Copy)]
struct ChannelSum((usize, usize, usize, bool));

impl candle_core::CustomOp1 for ChannelSum {
    fn name(&self) -> &'static str {
        "phytac-channel-sum"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (batch, c, _, per_sample) = self.0;
        let out = match s {
            CpuStorage::F32(v) => {
                CpuStorage::F32(channel_sum_typed(contiguous(v, l, "gradient")?, self.0))
            }
            CpuStorage::F64(v) => {
                CpuStorage::F64(channel_sum_typed(contiguous(v, l, "gradient")?, self.0))
            }
            _ => candle_core::bail!("channel bias: only f32 and f64 are supported"),
        };
        let shape = if per_sample {
            Shape::from((batch, c))
        } else {
            Shape::from(c)
        };
        Ok((out, shape))
    }
}

/// Forward flops (2 per multiply-add) of `conv2d` on these shapes.
pub fn conv2d_flops(x_dims: &[usize], w_dims: &[usize], cfg: ConvConfig) -> Result<f64> {
    Ok(Geometry::new(x_dims, w_dims, cfg)?.flops())
}

/// A convolution layer on [`conv2d`]: the one convolution every phytac
/// network uses. Weights `weight` `[C_out, C_in, k, k]` and `bias` `[C_out]`,
/// initialised as candle-nn's Conv2d (Kaiming-uniform weights, uniform bias
/// in ±1/√fan_in).
#[derive(Debug, Clone)]
pub struct Conv2d {
    weight: Tensor,
    bias: Option<Tensor>,
    cfg: ConvConfig,
}

impl Conv2d {
    /// Creates the layer's variables under `vb`.
    pub fn new(
        vb: VarBuilder,
        c_in: usize,
        c_out: usize,
        kernel: usize,
        cfg: ConvConfig,
        bias: bool,
    ) -> Result<Self> {
        let fan_in = (c_in * kernel * kernel) as f64;
        let weight = vb.get_with_hints(
            (c_out, c_in, kernel, kernel),
            "weight",
            candle_nn::init::DEFAULT_KAIMING_UNIFORM,
        )?;
        let bias = if bias {
            let bound = 1.0 / fan_in.sqrt();
            Some(vb.get_with_hints(
                c_out,
                "bias",
                Init::Uniform {
                    lo: -bound,
                    up: bound,
                },
            )?)
        } else {
            None
        };
        Ok(Self { weight, bias, cfg })
    }

    /// The kernel tensor.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The bias, when the layer has one.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }
}

/// When set, [`Conv2d`] runs candle's own conv2d instead of the GEMM path:
/// for side-by-side benchmarks of whole networks only.
static REFERENCE_BACKEND: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Switches every [`Conv2d`] in the process to candle's conv2d (`true`) or
/// back to the GEMM path (`false`). For benchmarks; not thread-scoped.
pub fn use_candle_reference(on: bool) {
    REFERENCE_BACKEND.store(on, std::sync::atomic::Ordering::Relaxed);
}

impl Module for Conv2d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = if REFERENCE_BACKEND.load(std::sync::atomic::Ordering::Relaxed) {
            x.conv2d(&self.weight, self.cfg.padding, self.cfg.stride, 1, 1)?
        } else {
            conv2d(x, &self.weight, self.cfg)?
        };
        match &self.bias {
            Some(b) => add_channel_bias(&y, b),
            None => Ok(y),
        }
    }
}

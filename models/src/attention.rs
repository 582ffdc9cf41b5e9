//! Multi-head scaled dot-product attention as one fused op (a candle
//! custom op with its own backward), f32 and f64 on the CPU.
//!
//! The U-Net attends over 112 positions with 8-wide heads. Composed from
//! candle ops, that is a head split (a copy each for q, k and v), 64 tiny
//! batched matmuls, a softmax, another 64 matmuls and a merge, each
//! recorded for a backward of twice as many ops: 3 ms forward and 11–18 ms
//! forward + backward at batch 16, for 26 MFLOP. Here each (sample, head)
//! is one job that reads its columns of `[B, N, C]`; the forward keeps the
//! scores of one tile of queries (M × 128 at most), the backward
//! recomputes the probabilities row by row instead of storing them (as
//! FlashAttention does), so memory is O(N·C + M·128), not O(N·M), per head.
//!
//! Cost: 4·N·M·d flops per head forward, about 2.5× that backward, split
//! over the compute threads by (sample, head).

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use crate::fastmath::{max_lanes, sum_lanes, vectorized, FastFloat};
use crate::storage::contiguous;

/// `softmax(q·kᵀ/√d)·v` per head, with the heads as `heads` equal slices
/// of the channels: `q` `[B, N, C]`, `k` and `v` `[B, M, C]`, out
/// `[B, N, C]`, d = C / heads. The same function as splitting the heads,
/// two batched matmuls and a softmax over the last axis.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, heads: usize) -> Result<Tensor> {
    q.contiguous()?
        .apply_op3(&k.contiguous()?, &v.contiguous()?, Attention { heads })
}

#[derive(Debug, Clone, Copy)]
struct Attention {
    heads: usize,
}

/// Sizes of one call.
#[derive(Debug, Clone, Copy)]
struct Dims {
    batch: usize,
    /// Query positions.
    n: usize,
    /// Key positions.
    m: usize,
    /// Channels.
    c: usize,
    heads: usize,
}

impl Dims {
    fn new(q: &[usize], k: &[usize], v: &[usize], heads: usize) -> Result<Self> {
        let (&[batch, n, c], &[kb, m, kc]) = (q, k) else {
            candle_core::bail!("attention: q {q:?} and k {k:?} must be [B, N, C]");
        };
        if kb != batch || kc != c || v != k {
            candle_core::bail!("attention: q {q:?}, k {k:?}, v {v:?} disagree");
        }
        if heads == 0 || !c.is_multiple_of(heads) || m == 0 {
            candle_core::bail!("attention: {c} channels, {heads} heads, {m} keys");
        }
        Ok(Self {
            batch,
            n,
            m,
            c,
            heads,
        })
    }

    fn d(&self) -> usize {
        self.c / self.heads
    }
}

/// The softmax-normalised scores of query row `qi` (d values) against the
/// keys `kt` `[d, M]`, into `p`.
#[inline(always)]
fn probabilities<T: FastFloat>(qi: &[T], kt: &[T], scale: T, p: &mut [T]) {
    let m = p.len();
    p.fill(T::zero());
    for (dd, &qv) in qi.iter().enumerate() {
        let a = qv * scale;
        for (s, &kv) in p.iter_mut().zip(&kt[dd * m..][..m]) {
            *s += a * kv;
        }
    }
    let max = max_lanes(p);
    for s in p.iter_mut() {
        *s = (*s - max).exp_k();
    }
    let inv = T::one() / sum_lanes(p, None);
    for s in p.iter_mut() {
        *s *= inv;
    }
}

/// Runs `job(b, h, kt, vt)` for every (sample, head), with that head's
/// keys and values as [`gather_padded`] lays them out (`[rows, cols]`,
/// `[d, M]` unpadded), in parallel when there is more than one, and
/// returns the results in (b, h) order.
fn per_head<T: FastFloat, R: Send>(
    dims: &Dims,
    (k, v): (&[T], &[T]),
    (rows, cols): (usize, usize),
    job: impl Fn(usize, usize, &[T], &[T]) -> R + Sync,
) -> Vec<R> {
    let jobs = dims.batch * dims.heads;
    let run = |i: usize| {
        vectorized(
            #[inline(always)]
            || {
                let (b, h) = (i / dims.heads, i % dims.heads);
                let kt = gather_padded(k, (b, h, dims.m), (rows, cols), dims);
                let vt = gather_padded(v, (b, h, dims.m), (rows, cols), dims);
                job(b, h, &kt, &vt)
            },
        )
    };
    if jobs > 1 {
        (0..jobs).into_par_iter().map(run).collect()
    } else {
        (0..jobs).map(run).collect()
    }
}

/// Queries per tile of the forward's score buffer: `M × QUERY_TILE`
/// scores per (sample, head) at a time, so memory stays O(M) per job
/// whatever the number of queries. A multiple of [`QUERY_BLOCK`].
const QUERY_TILE: usize = 128;

/// Queries per register block of the forward: two 8-lane vectors on AVX2,
/// one 16-lane vector on AVX-512.
const QUERY_BLOCK: usize = 16;

/// Keys (in the scores) or channels (in the output) per register block:
/// with [`QUERY_BLOCK`], a 4 × 16 block of accumulators, 8 AVX2
/// registers, that each step updates from one load of 16 values and 4
/// broadcasts.
const ROW_BLOCK: usize = 4;

/// One head's slice of a `[B, L, C]` tensor, transposed to `[rows, cols]`
/// (`rows ≥ d`, `cols ≥ len`; zero beyond `[d, len]`), so the loops over
/// positions run on contiguous memory: the forward pads its operands to
/// whole register blocks so that its loops need no remainders.
#[inline(always)]
fn gather_padded<T: FastFloat>(
    x: &[T],
    (b, h, len): (usize, usize, usize),
    (rows, cols): (usize, usize),
    dims: &Dims,
) -> Vec<T> {
    let d = dims.d();
    let mut out = vec![T::zero(); rows * cols];
    for j in 0..len {
        let row = &x[(b * len + j) * dims.c + h * d..][..d];
        for (dd, &v) in row.iter().enumerate() {
            out[dd * cols + j] = v;
        }
    }
    out
}

/// `acc[r][i] += a[r][t]·x[t][i]` over `steps` t, a [`ROW_BLOCK`] ×
/// [`QUERY_BLOCK`] block the compiler keeps in vector registers: `a(t)`
/// gives the block's four row coefficients of step t, `x(t)` its 16
/// query values. Cost: 64 multiply-adds per step.
#[inline(always)]
fn register_block<'a, T: FastFloat + 'a>(
    steps: usize,
    a: impl Fn(usize) -> [T; ROW_BLOCK],
    x: impl Fn(usize) -> &'a [T],
) -> [[T; QUERY_BLOCK]; ROW_BLOCK] {
    // Four named rows and a fixed-length inner loop: the shape the
    // compiler turns into vector multiply-adds on registers (an array of
    // rows indexed in a loop stayed in memory, one scalar at a time).
    let (mut r0, mut r1, mut r2, mut r3) = (
        [T::zero(); QUERY_BLOCK],
        [T::zero(); QUERY_BLOCK],
        [T::zero(); QUERY_BLOCK],
        [T::zero(); QUERY_BLOCK],
    );
    for t in 0..steps {
        let [c0, c1, c2, c3] = a(t);
        let x = &x(t)[..QUERY_BLOCK];
        for i in 0..QUERY_BLOCK {
            r0[i] += c0 * x[i];
            r1[i] += c1 * x[i];
            r2[i] += c2 * x[i];
            r3[i] += c3 * x[i];
        }
    }
    [r0, r1, r2, r3]
}

/// The forward, query-major: Q, K and V of a head are laid out `[d, L]`
/// (padded to whole blocks), and the two products run as register blocks
/// of 4 rows × 16 queries — scores `S[j, i] = Σ_dd k_j,dd·q_i,dd` four
/// keys at a time, the softmax across the key rows, `O[dd, i] = Σ_j
/// v_j,dd·p_j,i` four channels at a time — so the lanes fill whether
/// there are 112 keys or the 3 condition tokens. The previous form, one
/// pass over a whole score row per multiply-add of four, loaded and
/// stored its accumulators at every step: on the U-Net's self-attention
/// (112 positions, 8-wide heads, batch 4, AVX2) 6.4 GFLOP/s against 7.4
/// now, where the softmax's exponentials take about a third of the time
/// (`--example attention_cost`). Cost: 4·N·M·d flops and N·M
/// exponentials per head.
fn forward_typed<T: FastFloat>(q: &[T], k: &[T], v: &[T], dims: &Dims) -> Vec<T> {
    let (n, m, d, c) = (dims.n, dims.m, dims.d(), dims.c);
    let scale = T::from_const(1.0 / (d as f64).sqrt());
    let round_up = |x: usize, to: usize| x.div_ceil(to) * to;
    let (mp, dp, np) = (
        round_up(m, ROW_BLOCK),
        round_up(d, ROW_BLOCK),
        round_up(n.max(1), QUERY_BLOCK),
    );
    let heads = per_head(
        dims,
        (k, v),
        (dp, mp),
        #[inline(always)]
        |b, h, kt, vt| {
            let qt = gather_padded(q, (b, h, n), (d, np), dims);
            let mut o = vec![T::zero(); d * np];
            let tile = QUERY_TILE.min(np);
            let mut scores = vec![T::zero(); m * tile];
            let mut max = vec![T::zero(); tile];
            let mut inv_sum = vec![T::zero(); tile];
            for i0 in (0..np).step_by(tile) {
                let len = tile.min(np - i0);
                let s = &mut scores[..m * len];
                for j0 in (0..m).step_by(ROW_BLOCK) {
                    for ib in (0..len).step_by(QUERY_BLOCK) {
                        let acc = register_block(
                            d,
                            |dd| std::array::from_fn(|r| kt[dd * mp + j0 + r] * scale),
                            |dd| &qt[dd * np + i0 + ib..],
                        );
                        for (r, row) in acc.iter().enumerate().take(m - j0) {
                            s[(j0 + r) * len + ib..][..QUERY_BLOCK].copy_from_slice(row);
                        }
                    }
                }
                let (max, inv_sum) = (&mut max[..len], &mut inv_sum[..len]);
                max.copy_from_slice(&s[..len]);
                for row in s.chunks_exact(len).skip(1) {
                    for (a, &x) in max.iter_mut().zip(row) {
                        *a = a.max_k(x);
                    }
                }
                inv_sum.fill(T::zero());
                for row in s.chunks_exact_mut(len) {
                    for ((x, &a), sum) in row.iter_mut().zip(&*max).zip(inv_sum.iter_mut()) {
                        *x = (*x - a).exp_k();
                        *sum += *x;
                    }
                }
                for sum in inv_sum.iter_mut() {
                    *sum = T::one() / *sum;
                }
                let s = &*s;
                for d0 in (0..d).step_by(ROW_BLOCK) {
                    for ib in (0..len).step_by(QUERY_BLOCK) {
                        let acc = register_block(
                            m,
                            |j| std::array::from_fn(|r| vt[(d0 + r) * mp + j]),
                            |j| &s[j * len + ib..],
                        );
                        let inv = &inv_sum[ib..][..QUERY_BLOCK];
                        for (r, row) in acc.iter().enumerate().take(d - d0) {
                            let dst = &mut o[(d0 + r) * np + i0 + ib..][..QUERY_BLOCK];
                            for ((y, &x), &w) in dst.iter_mut().zip(row).zip(inv) {
                                *y = x * w;
                            }
                        }
                    }
                }
            }
            o
        },
    );
    let mut out = vec![T::zero(); dims.batch * n * c];
    for (i, o) in heads.iter().enumerate() {
        let (b, h) = (i / dims.heads, i % dims.heads);
        for (dd, column) in o.chunks_exact(np).enumerate() {
            for (r, &x) in column[..n].iter().enumerate() {
                out[(b * n + r) * c + h * d + dd] = x;
            }
        }
    }
    out
}

/// (dq, dk, dv) from the inputs and the output gradient `dy` `[B, N, C]`:
/// with P the probabilities, dV = Pᵀ·dY, dP = dY·Vᵀ,
/// dS = P ⊙ (dP − rowsum(dP ⊙ P)), dQ = dS·K/√d, dK = dSᵀ·Q/√d.
fn backward_typed<T: FastFloat>(
    q: &[T],
    k: &[T],
    v: &[T],
    dy: &[T],
    dims: &Dims,
) -> (Vec<T>, Vec<T>, Vec<T>) {
    let (n, m, d, c) = (dims.n, dims.m, dims.d(), dims.c);
    let scale = T::from_const(1.0 / (d as f64).sqrt());
    let heads = per_head(
        dims,
        (k, v),
        (d, m),
        #[inline(always)]
        |b, h, kt, vt| {
            let mut p = vec![T::zero(); m];
            let mut ds = vec![T::zero(); m];
            let mut dq = vec![T::zero(); n * d];
            let mut dkt = vec![T::zero(); d * m];
            let mut dvt = vec![T::zero(); d * m];
            for i in 0..n {
                let qi = &q[(b * n + i) * c + h * d..][..d];
                let gi = &dy[(b * n + i) * c + h * d..][..d];
                probabilities(qi, kt, scale, &mut p);
                // dP_j = Σ_dd dY_dd·V_j,dd, then dS.
                ds.fill(T::zero());
                for (dd, &g) in gi.iter().enumerate() {
                    for (s, &vv) in ds.iter_mut().zip(&vt[dd * m..][..m]) {
                        *s += g * vv;
                    }
                }
                let dot = sum_lanes(&p, Some(&ds));
                for (s, &pj) in ds.iter_mut().zip(&p) {
                    *s = pj * (*s - dot);
                }
                for dd in 0..d {
                    dq[i * d + dd] = scale * sum_lanes(&ds, Some(&kt[dd * m..][..m]));
                    let (a, g) = (scale * qi[dd], gi[dd]);
                    for ((dk, dv), (&s, &pj)) in dkt[dd * m..][..m]
                        .iter_mut()
                        .zip(&mut dvt[dd * m..][..m])
                        .zip(ds.iter().zip(&p))
                    {
                        *dk += a * s;
                        *dv += g * pj;
                    }
                }
            }
            (dq, dkt, dvt)
        },
    );
    let mut dq = vec![T::zero(); q.len()];
    let mut dk = vec![T::zero(); k.len()];
    let mut dv = vec![T::zero(); v.len()];
    for (i, (hq, hk, hv)) in heads.iter().enumerate() {
        let (b, h) = (i / dims.heads, i % dims.heads);
        for r in 0..n {
            dq[(b * n + r) * c + h * d..][..d].copy_from_slice(&hq[r * d..][..d]);
        }
        for j in 0..m {
            for dd in 0..d {
                dk[(b * m + j) * c + h * d + dd] = hk[dd * m + j];
                dv[(b * m + j) * c + h * d + dd] = hv[dd * m + j];
            }
        }
    }
    (dq, dk, dv)
}

impl CustomOp3 for Attention {
    fn name(&self) -> &'static str {
        "phytac-attention"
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
        let dims = Dims::new(l1.dims(), l2.dims(), l3.dims(), self.heads)?;
        macro_rules! run {
            ($t:ty, $variant:ident) => {
                CpuStorage::$variant(forward_typed::<$t>(
                    contiguous(s1, l1, "attention", "q")?,
                    contiguous(s2, l2, "attention", "k")?,
                    contiguous(s3, l3, "attention", "v")?,
                    &dims,
                ))
            };
        }
        let out = match (s1, s2, s3) {
            (CpuStorage::F32(_), CpuStorage::F32(_), CpuStorage::F32(_)) => run!(f32, F32),
            (CpuStorage::F64(_), CpuStorage::F64(_), CpuStorage::F64(_)) => run!(f64, F64),
            _ => candle_core::bail!("attention: q, k and v must be all f32 or all f64"),
        };
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dims = Dims::new(q.dims(), k.dims(), v.dims(), self.heads)?;
        macro_rules! run {
            ($t:ty) => {{
                let flat = |t: &Tensor| t.flatten_all()?.to_vec1::<$t>();
                let (dq, dk, dv) =
                    backward_typed::<$t>(&flat(q)?, &flat(k)?, &flat(v)?, &flat(grad)?, &dims);
                (
                    Tensor::from_vec(dq, q.shape(), q.device())?,
                    Tensor::from_vec(dk, k.shape(), k.device())?,
                    Tensor::from_vec(dv, v.shape(), v.device())?,
                )
            }};
        }
        let (dq, dk, dv) = match q.dtype() {
            candle_core::DType::F32 => run!(f32),
            candle_core::DType::F64 => run!(f64),
            d => candle_core::bail!("attention: unsupported dtype {d:?}"),
        };
        Ok((Some(dq), Some(dk), Some(dv)))
    }
}

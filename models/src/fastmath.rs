//! Branch-free f32 math that vectorises where libm's scalar calls do not
//! (the activations, normalisations and attention of every network call
//! these once per element), and the lane-split reductions the fused kernels
//! share.

/// e^x for f32 within 5e-7 relative on [-87, 88] (a test holds it to libm),
/// clamped outside that range (so never 0 or ∞): x = n·ln2 + r with
/// |r| ≤ ln2/2, e^r by a degree-6 polynomial, 2^n through the exponent
/// bits. Branch-free, so a loop over it vectorises.
#[inline(always)]
pub fn exp_approx(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    // Round to nearest by the 1.5·2²³ shift (exact for |n| < 2²²): `round`
    // is a libm call on baseline x86-64, and `n as i32` a saturating
    // conversion with per-lane branches; both would stop loops vectorising.
    // The shifted float holds n in its low mantissa bits, so 2ⁿ comes from
    // integer ops alone.
    const SHIFT: f32 = 12_582_912.0;
    let shifted = x * std::f32::consts::LOG2_E + SHIFT;
    let n = shifted - SHIFT;
    // ln 2 in two parts (Cody–Waite), so r keeps its precision.
    let r = x - n * 0.693_145_75 - n * 1.428_606_8e-6;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.666_666_7e-1
                    + r * (4.166_666_8e-2 + r * (8.333_334e-3 + r * 1.388_889e-3)))));
    // n ∈ [−126, 127] after the clamp, so 127 + n is a normal exponent.
    let n_bits = shifted.to_bits().wrapping_sub(SHIFT.to_bits());
    let scale = f32::from_bits(n_bits.wrapping_add(127) << 23);
    p * scale
}

/// tanh for f32 through [`exp_approx`]: 1 − 2/(e^{2x} + 1), within 1e-6
/// absolute (a test holds it to libm); exactly ±1 far out.
#[inline(always)]
pub fn tanh_approx(x: f32) -> f32 {
    1.0 - 2.0 / (exp_approx(2.0 * x) + 1.0)
}

/// The logistic σ(x) = 1/(1 + e^{−x}) through [`exp_approx`].
#[inline(always)]
pub fn sigmoid_approx(x: f32) -> f32 {
    1.0 / (1.0 + exp_approx(-x))
}

/// Runs `f` compiled for the widest vector unit this CPU has — AVX-512,
/// else AVX2 + FMA, else the SSE2 baseline — picked at run time (pulp's
/// dispatch), so the binary stays portable. The loops of `f` must inline
/// into it (mark the closure `#[inline(always)]`) to be compiled for that
/// level. The group-norm SiLU loop ran 4 floats a step on the baseline.
/// Cost: one cached feature check.
#[inline(always)]
pub(crate) fn vectorized<R>(f: impl FnOnce() -> R) -> R {
    pulp::Arch::new().dispatch(f)
}

/// The element types the kernels run on: f32 through the fast math, f64
/// through libm.
pub(crate) trait FastFloat: candle_core::WithDType + Send + Sync {
    /// e^x.
    fn exp_k(self) -> Self;
    /// tanh x.
    fn tanh_k(self) -> Self;
    /// A constant of the type.
    fn from_const(v: f64) -> Self;
    /// The larger of two (the other, when one is NaN). Vectorised as a max
    /// instruction; `if x > a { a = x }` became a masked store, microcoded
    /// and slow on AMD cores.
    fn max_k(self, other: Self) -> Self;
}

impl FastFloat for f32 {
    #[inline(always)]
    fn exp_k(self) -> Self {
        exp_approx(self)
    }
    #[inline(always)]
    fn tanh_k(self) -> Self {
        tanh_approx(self)
    }
    #[inline(always)]
    fn from_const(v: f64) -> Self {
        v as f32
    }
    #[inline(always)]
    fn max_k(self, other: Self) -> Self {
        self.max(other)
    }
}

impl FastFloat for f64 {
    #[inline(always)]
    fn exp_k(self) -> Self {
        self.exp()
    }
    #[inline(always)]
    fn tanh_k(self) -> Self {
        self.tanh()
    }
    #[inline(always)]
    fn from_const(v: f64) -> Self {
        v
    }
    #[inline(always)]
    fn max_k(self, other: Self) -> Self {
        self.max(other)
    }
}

/// Lanes of the reductions below: independent partial sums and maxima the
/// compiler keeps in one vector register, where a single accumulator would
/// chain every add on the one before.
const LANES: usize = 8;

/// max of a non-empty slice, in [`LANES`] independent lanes.
#[inline(always)]
pub(crate) fn max_lanes<T: FastFloat>(xs: &[T]) -> T {
    let mut acc = [xs[0]; LANES];
    let mut chunks = xs.chunks_exact(LANES);
    for c in &mut chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a = if v > *a { v } else { *a };
        }
    }
    let mut m = acc[0];
    for &v in acc[1..].iter().chain(chunks.remainder()) {
        m = if v > m { v } else { m };
    }
    m
}

/// Σ a_i·b_i (Σ a_i when `b` is `None`), in [`LANES`] independent lanes.
#[inline(always)]
pub(crate) fn sum_lanes<T: FastFloat>(a: &[T], b: Option<&[T]>) -> T {
    let mut acc = [T::zero(); LANES];
    let mut tail = T::zero();
    match b {
        None => {
            let mut chunks = a.chunks_exact(LANES);
            for c in &mut chunks {
                for (s, &v) in acc.iter_mut().zip(c) {
                    *s += v;
                }
            }
            for &v in chunks.remainder() {
                tail += v;
            }
        }
        Some(b) => {
            let (mut ca, mut cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
            for (x, y) in (&mut ca).zip(&mut cb) {
                for ((s, &u), &v) in acc.iter_mut().zip(x).zip(y) {
                    *s += u * v;
                }
            }
            for (&u, &v) in ca.remainder().iter().zip(cb.remainder()) {
                tail += u * v;
            }
        }
    }
    acc.iter().fold(tail, |s, &v| s + v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_approx_matches_libm_to_float_precision() {
        let mut worst = 0f64;
        let mut x = -87.0f32;
        while x < 88.0 {
            let exact = f64::from(x).exp();
            let rel = ((f64::from(exp_approx(x)) - exact) / exact).abs();
            worst = worst.max(rel);
            x += 0.0137;
        }
        // f32 carries 6e-8 relative; a few ulp of rounding are expected.
        assert!(worst < 5e-7, "worst relative error {worst:e}");
        assert_eq!(exp_approx(0.0), 1.0);
        assert!(exp_approx(-1000.0) > 0.0 && exp_approx(-1000.0) < 1e-37);
        assert!(exp_approx(1000.0).is_finite());
    }

    #[test]
    fn tanh_and_sigmoid_match_libm() {
        let mut worst = (0f64, 0f64);
        let mut x = -30.0f32;
        while x < 30.0 {
            let t = (f64::from(tanh_approx(x)) - f64::from(x).tanh()).abs();
            let s = (f64::from(sigmoid_approx(x)) - 1.0 / (1.0 + (-f64::from(x)).exp())).abs();
            worst = (worst.0.max(t), worst.1.max(s));
            x += 0.0071;
        }
        assert!(worst.0 < 1e-6, "tanh worst absolute error {:e}", worst.0);
        assert!(worst.1 < 1e-6, "sigmoid worst absolute error {:e}", worst.1);
        assert_eq!(tanh_approx(100.0), 1.0);
        assert_eq!(tanh_approx(-100.0), -1.0);
    }
}

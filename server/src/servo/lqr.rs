//! The discrete algebraic Riccati equation and the LQR gain.
//!
//! `P = AᵀPA − AᵀPB(R + BᵀPB)⁻¹BᵀPA + Q`, solved by the structure-preserving
//! doubling algorithm (Chu, Fan & Lin 2005), which converges quadratically
//! for stabilisable (A, B) and detectable (A, Q^½): a few dozen iterations of
//! n×n solves at most. The answer is checked, not trusted: the equation's
//! residual and the closed loop's spectral radius are verified, and an
//! unstabilisable pair is reported as an error, never looped on.

use nalgebra::DMatrix;

/// Why no stabilising gain was found.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RiccatiError {
    /// Shapes do not fit: A n×n, B n×m, Q n×n, R m×m.
    #[error("shape mismatch: {0}")]
    Shape(String),
    /// R is not positive definite (no Cholesky factor).
    #[error("R is not positive definite")]
    RNotPositiveDefinite,
    /// The iteration diverged or did not converge: (A, B) is not
    /// stabilisable (or (A, Q) not detectable).
    #[error("no stabilising solution: {0}")]
    NoSolution(String),
}

/// A solved LQR problem.
#[derive(Debug, Clone)]
pub struct Lqr {
    /// The stabilising solution P.
    pub p: DMatrix<f64>,
    /// The gain K of `u = −K·x`.
    pub k: DMatrix<f64>,
    /// Doubling iterations used.
    pub iterations: usize,
    /// Frobenius norm of the DARE residual at P, relative to ‖P‖.
    pub residual: f64,
    /// Spectral radius of A − BK (< 1).
    pub closed_loop_radius: f64,
}

/// Largest doubling iterations; quadratic convergence needs far fewer.
const MAX_ITERATIONS: usize = 100;

/// The DARE residual `AᵀPA − AᵀPB(R + BᵀPB)⁻¹BᵀPA + Q − P`.
pub fn dare_residual(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
    p: &DMatrix<f64>,
) -> Option<DMatrix<f64>> {
    let s = r + b.transpose() * p * b;
    let s_inv = s.try_inverse()?;
    let atpb = a.transpose() * p * b;
    Some(a.transpose() * p * a - &atpb * s_inv * atpb.transpose() + q - p)
}

/// Spectral radius by the eigenvalues of the (real) matrix.
fn spectral_radius(m: &DMatrix<f64>) -> f64 {
    m.complex_eigenvalues()
        .iter()
        .map(|z| z.norm())
        .fold(0.0, f64::max)
}

/// Solves the DARE and returns P and K. Cost: O(n³) per iteration, at most
/// [`MAX_ITERATIONS`] (typically 5–15) iterations, plus one eigenvalue
/// check.
pub fn solve_dare(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    q: &DMatrix<f64>,
    r: &DMatrix<f64>,
) -> Result<Lqr, RiccatiError> {
    let n = a.nrows();
    let m = b.ncols();
    if a.ncols() != n || b.nrows() != n || q.shape() != (n, n) || r.shape() != (m, m) {
        return Err(RiccatiError::Shape(format!(
            "A {:?}, B {:?}, Q {:?}, R {:?}",
            a.shape(),
            b.shape(),
            q.shape(),
            r.shape()
        )));
    }
    let r_inv = r
        .clone()
        .cholesky()
        .ok_or(RiccatiError::RNotPositiveDefinite)?
        .inverse();
    let eye = DMatrix::<f64>::identity(n, n);
    let mut ak = a.clone();
    let mut gk = b * &r_inv * b.transpose();
    let mut hk = q.clone();
    let mut iterations = 0;
    loop {
        iterations += 1;
        if iterations > MAX_ITERATIONS {
            return Err(RiccatiError::NoSolution(format!(
                "no convergence in {MAX_ITERATIONS} doubling iterations"
            )));
        }
        let w = (&eye + &gk * &hk).lu();
        let (Some(w_a), Some(w_g)) = (w.solve(&ak), w.solve(&gk)) else {
            return Err(RiccatiError::NoSolution("I + G·H became singular".into()));
        };
        let a_next = &ak * &w_a;
        let g_next = &gk + &ak * &w_g * ak.transpose();
        let h_next = &hk + ak.transpose() * &hk * &w_a;
        let delta = (&h_next - &hk).norm();
        let scale = h_next.norm();
        if !scale.is_finite() || scale > 1e15 {
            return Err(RiccatiError::NoSolution(
                "the iteration diverges: (A, B) is not stabilisable".into(),
            ));
        }
        ak = a_next;
        gk = g_next;
        hk = h_next;
        if delta <= 1e-13 * scale.max(1.0) {
            break;
        }
    }
    let p = (&hk + hk.transpose()) * 0.5;
    let s = r + b.transpose() * &p * b;
    let Some(s_inv) = s.try_inverse() else {
        return Err(RiccatiError::NoSolution("R + BᵀPB is singular".into()));
    };
    let k = s_inv * b.transpose() * &p * a;
    let residual = dare_residual(a, b, q, r, &p)
        .map(|res| res.norm() / p.norm().max(1e-300))
        .unwrap_or(f64::INFINITY);
    let closed_loop_radius = spectral_radius(&(a - b * &k));
    let stabilises = closed_loop_radius < 1.0 && residual < 1e-6;
    if !stabilises {
        return Err(RiccatiError::NoSolution(format!(
            "the solution does not stabilise (closed-loop spectral radius {closed_loop_radius:.4}, \
             relative residual {residual:.2e})"
        )));
    }
    Ok(Lqr {
        p,
        k,
        iterations,
        residual,
        closed_loop_radius,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn m(rows: usize, cols: usize, v: &[f64]) -> DMatrix<f64> {
        DMatrix::from_row_slice(rows, cols, v)
    }

    #[test]
    fn scalar_matches_the_closed_form() {
        for (a, b, q, r) in [
            (1.2, 0.5, 1.0, 0.1),
            (0.9, 1.0, 2.0, 3.0),
            (1.0, -0.3, 0.5, 0.01),
        ] {
            let sol = solve_dare(
                &m(1, 1, &[a]),
                &m(1, 1, &[b]),
                &m(1, 1, &[q]),
                &m(1, 1, &[r]),
            )
            .expect("stabilisable scalar");
            // b²p² + (r − a²r − q b²)p − q r = 0, positive root.
            let c1 = r - a * a * r - q * b * b;
            let p = (-c1 + (c1 * c1 + 4.0 * b * b * q * r).sqrt()) / (2.0 * b * b);
            assert!(
                (sol.p[(0, 0)] - p).abs() < 1e-9 * p,
                "{} vs {p}",
                sol.p[(0, 0)]
            );
            let k = a * b * p / (r + b * b * p);
            assert!((sol.k[(0, 0)] - k).abs() < 1e-9 * k.abs());
        }
    }

    #[test]
    fn two_by_two_satisfies_the_equation() {
        let a = m(2, 2, &[1.0, 0.1, 0.0, 1.05]);
        let b = m(2, 1, &[0.0, 0.1]);
        let q = m(2, 2, &[1.0, 0.0, 0.0, 0.5]);
        let r = m(1, 1, &[0.2]);
        let sol = solve_dare(&a, &b, &q, &r).expect("controllable pair");
        let res = dare_residual(&a, &b, &q, &r, &sol.p).expect("residual");
        assert!(res.norm() < 1e-9, "residual {}", res.norm());
        assert!(sol.closed_loop_radius < 1.0);
        // P is symmetric positive definite.
        assert!((&sol.p - sol.p.transpose()).norm() < 1e-12);
        assert!(sol.p.clone().cholesky().is_some());
    }

    #[test]
    fn an_unstabilisable_pair_is_reported() {
        // The unstable mode (2.0) is not reachable from u.
        let a = m(2, 2, &[2.0, 0.0, 0.0, 0.5]);
        let b = m(2, 1, &[0.0, 1.0]);
        let q = DMatrix::identity(2, 2);
        let r = m(1, 1, &[1.0]);
        assert!(matches!(
            solve_dare(&a, &b, &q, &r),
            Err(RiccatiError::NoSolution(_))
        ));
    }

    #[test]
    fn bad_shapes_and_r_are_reported() {
        let a = DMatrix::identity(2, 2);
        assert!(matches!(
            solve_dare(&a, &m(3, 1, &[1.0, 0.0, 0.0]), &a, &m(1, 1, &[1.0])),
            Err(RiccatiError::Shape(_))
        ));
        assert_eq!(
            solve_dare(&a, &m(2, 1, &[1.0, 0.0]), &a, &m(1, 1, &[-1.0])).map(|_| ()),
            Err(RiccatiError::RNotPositiveDefinite)
        );
    }
}

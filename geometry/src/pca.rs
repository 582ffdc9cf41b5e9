//! Principal-component analysis of small point neighbourhoods: the normal,
//! the plane-fit residual and the surface variation λ_min / Σλ (Pauly et al.,
//! "Efficient simplification of point-sampled surfaces", 2002).

use nalgebra::{Matrix3, Point3, Vector3};

/// The principal frame of a neighbourhood.
#[derive(Debug, Clone, Copy)]
pub struct LocalFrame {
    /// Centroid of the neighbourhood.
    pub centroid: Point3<f64>,
    /// Unit eigenvector of the smallest eigenvalue (sign arbitrary).
    pub normal: Vector3<f64>,
    /// Smallest eigenvalue of the population covariance: the mean squared
    /// distance of the points to their best-fit plane, mm².
    pub lambda_min: f64,
    /// λ_min / (λ0 + λ1 + λ2) ∈ [0, 1/3]: 0 on a plane, 1/3 for isotropic
    /// scatter.
    pub surface_variation: f64,
}

/// PCA of the points `points[i]` for every `(_, i)` in `neighbours`.
/// O(len) plus one 3×3 eigen-decomposition.
pub fn local_frame(points: &[Point3<f64>], neighbours: &[(f64, u32)]) -> LocalFrame {
    frame_of(neighbours.iter().map(|&(_, i)| points[i as usize]))
}

/// PCA of an arbitrary point iterator. A degenerate set (fewer than three
/// points) gets the z axis as normal and zero variation.
pub fn frame_of(points: impl Iterator<Item = Point3<f64>> + Clone) -> LocalFrame {
    let mut n = 0usize;
    let mut sum = Vector3::zeros();
    for p in points.clone() {
        sum += p.coords;
        n += 1;
    }
    if n == 0 {
        return LocalFrame {
            centroid: Point3::origin(),
            normal: Vector3::z(),
            lambda_min: 0.0,
            surface_variation: 0.0,
        };
    }
    let mean = sum / n as f64;
    let mut cov = Matrix3::zeros();
    for p in points {
        let d = p.coords - mean;
        cov += d * d.transpose();
    }
    cov /= n as f64;
    let (lambda_min, total, normal) = smallest_eigenpair(&cov);
    let lambda_min = lambda_min.max(0.0);
    let normal = if n < 3 { Vector3::z() } else { normal };
    LocalFrame {
        centroid: Point3::from(mean),
        normal,
        lambda_min,
        surface_variation: if total > 0.0 { lambda_min / total } else { 0.0 },
    }
}

/// The smallest eigenvalue of a symmetric 3×3 matrix, the trace, and a unit
/// eigenvector of the smallest eigenvalue.
///
/// Closed form (Smith, "Eigenvalues of a symmetric 3×3 matrix", CACM 1961):
/// the eigenvalues are the roots of the characteristic cubic in its
/// trigonometric form; the eigenvector is the largest cross product of two
/// rows of A − λI, which spans its null space. About 20× cheaper than an
/// iterative decomposition, which matters at one call per patch point.
pub fn smallest_eigenpair(a: &Matrix3<f64>) -> (f64, f64, Vector3<f64>) {
    let trace = a.trace();
    let p1 = a[(0, 1)].powi(2) + a[(0, 2)].powi(2) + a[(1, 2)].powi(2);
    let lambda = if p1 <= f64::EPSILON * f64::EPSILON * trace.abs().max(1e-300).powi(2) {
        a[(0, 0)].min(a[(1, 1)]).min(a[(2, 2)])
    } else {
        let q = trace / 3.0;
        let p2 =
            (a[(0, 0)] - q).powi(2) + (a[(1, 1)] - q).powi(2) + (a[(2, 2)] - q).powi(2) + 2.0 * p1;
        let p = (p2 / 6.0).sqrt();
        let b = (a - Matrix3::identity() * q) / p;
        let r = (b.determinant() / 2.0).clamp(-1.0, 1.0);
        let phi = r.acos() / 3.0;
        q + 2.0 * p * (phi + 2.0 * std::f64::consts::PI / 3.0).cos()
    };
    let m = a - Matrix3::identity() * lambda;
    let (r0, r1, r2) = (
        m.row(0).transpose(),
        m.row(1).transpose(),
        m.row(2).transpose(),
    );
    let candidates = [r0.cross(&r1), r0.cross(&r2), r1.cross(&r2)];
    let best = candidates
        .iter()
        .max_by(|x, y| x.norm_squared().total_cmp(&y.norm_squared()))
        .copied()
        .unwrap_or_else(Vector3::z);
    let len = best.norm();
    let normal = if len > 0.0 && len.is_finite() {
        best / len
    } else {
        // λ_min has multiplicity ≥ 2 (a line or an isotropic blob): every
        // vector of its eigenspace is a normal; take the axis with the least
        // spread.
        let i = (0..3)
            .min_by(|&i, &j| a[(i, i)].total_cmp(&a[(j, j)]))
            .unwrap_or(2);
        Vector3::ith(i, 1.0)
    };
    (lambda, trace, normal)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plane_has_zero_residual_and_its_normal() {
        let n = Vector3::new(1.0, 2.0, 2.0) / 3.0;
        let u = n.cross(&Vector3::x()).normalize();
        let v = n.cross(&u);
        let pts: Vec<Point3<f64>> = (0..100)
            .map(|i| {
                let (a, b) = ((i % 10) as f64, (i / 10) as f64);
                Point3::from(u * a + v * b + n * 5.0)
            })
            .collect();
        let f = frame_of(pts.iter().copied());
        assert!(f.lambda_min < 1e-20);
        assert!((f.normal.dot(&n).abs() - 1.0).abs() < 1e-12);
        assert!(f.surface_variation < 1e-12);
    }

    #[test]
    fn closed_form_matches_nalgebra_on_random_covariances() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for _ in 0..1000 {
            let m = Matrix3::from_fn(|_, _| rng.random::<f64>() - 0.5);
            let scale = 10f64.powf(rng.random::<f64>() * 4.0 - 2.0);
            let a = m * m.transpose() * scale;
            let eig = nalgebra::SymmetricEigen::new(a);
            let want = eig.eigenvalues.min();
            let (got, trace, v) = smallest_eigenpair(&a);
            assert!((got - want).abs() <= 1e-9 * a.norm(), "{got} vs {want}");
            assert!((trace - eig.eigenvalues.sum()).abs() <= 1e-9 * a.norm());
            // A v = λ v.
            assert!(
                (a * v - v * got).norm() <= 1e-6 * a.norm(),
                "residual {}",
                (a * v - v * got).norm()
            );
        }
    }

    #[test]
    fn cube_corner_scatter_is_isotropic() {
        // The 8 corners of a cube: covariance is a multiple of the identity.
        let pts: Vec<Point3<f64>> = (0..8)
            .map(|i| Point3::new((i & 1) as f64, ((i >> 1) & 1) as f64, ((i >> 2) & 1) as f64))
            .collect();
        let f = frame_of(pts.iter().copied());
        assert!((f.surface_variation - 1.0 / 3.0).abs() < 1e-12);
        assert!((f.lambda_min - 0.25).abs() < 1e-12);
    }
}

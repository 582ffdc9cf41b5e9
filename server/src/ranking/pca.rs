//! Principal-component analysis of small point neighbourhoods: the normal,
//! the plane-fit residual and the surface variation λ_min / Σλ (Pauly et al.,
//! "Efficient simplification of point-sampled surfaces", 2002).

use nalgebra::{Matrix3, Point3, SymmetricEigen, Vector3};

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
    let eig = SymmetricEigen::new(cov);
    let (mut imin, mut total) = (0, 0.0);
    for i in 0..3 {
        total += eig.eigenvalues[i].max(0.0);
        if eig.eigenvalues[i] < eig.eigenvalues[imin] {
            imin = i;
        }
    }
    let lambda_min = eig.eigenvalues[imin].max(0.0);
    let normal = if n < 3 {
        Vector3::z()
    } else {
        eig.eigenvectors.column(imin).into_owned()
    };
    LocalFrame {
        centroid: Point3::from(mean),
        normal,
        lambda_min,
        surface_variation: if total > 0.0 { lambda_min / total } else { 0.0 },
    }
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

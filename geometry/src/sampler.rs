//! Antipodal grasp sampling from the object's own surface: the planner
//! stand-in for a controller that has no grasp network (Dex-Net's antipodal
//! sampler, Mahler et al. 2017).
//!
//! Pick a surface point, draw a closing direction inside its friction cone
//! around the inward normal, and take the two outermost surface points along
//! that line as the jaws' contacts (a parallel jaw closes until it meets the
//! extremes of the object along its axis). The pair is force-closed for a
//! friction coefficient μ when both contact normals lie within atan μ of the
//! line; the least such μ, `μ_req = tan θ_max`, measures how much friction
//! the grasp relies on, and the score is `S = 1 − μ_req / μ` (graspnetAPI
//! scores by the same least force-closing friction, on a discrete grid).

use nalgebra::{Point3, Unit, Vector3};
use rand::{Rng, SeedableRng};

use super::{grasp::Grasp, kdtree::KdTree, RankError};

/// Parameters of the sampler.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SamplerParams {
    /// Candidates wanted.
    pub num_candidates: usize,
    /// Friction coefficient μ of the cones.
    pub friction: f64,
    /// Largest finger opening, mm.
    pub max_width: f64,
    /// RNG seed.
    pub seed: u64,
}

impl Default for SamplerParams {
    /// 16 candidates, μ = 0.5 (rubber-like gel on plastics and produce),
    /// 85 mm opening (a Robotiq 2F-85 class gripper), seed 0.
    fn default() -> Self {
        Self {
            num_candidates: 16,
            friction: 0.5,
            max_width: 85.0,
            seed: 0,
        }
    }
}

impl SamplerParams {
    /// Checks ranges: 1..=256 candidates, μ in (0, 2], width in (0, 1000] mm.
    pub fn new(
        num_candidates: usize,
        friction: f64,
        max_width: f64,
        seed: u64,
    ) -> Result<Self, RankError> {
        if !(1..=256).contains(&num_candidates) {
            return Err(RankError::invalid(
                "num_candidates",
                format!("must lie in 1..=256, got {num_candidates}"),
            ));
        }
        if !(friction.is_finite() && friction > 0.0 && friction <= 2.0) {
            return Err(RankError::invalid(
                "friction",
                format!("must lie in (0, 2], got {friction}"),
            ));
        }
        if !(max_width.is_finite() && max_width > 0.0 && max_width <= 1000.0) {
            return Err(RankError::invalid(
                "max_width_mm",
                format!("must lie in (0, 1000] mm, got {max_width}"),
            ));
        }
        Ok(Self {
            num_candidates,
            friction,
            max_width,
            seed,
        })
    }
}

/// Clearance added on each side of the contacts to the opening, mm: the pads
/// start just outside the object.
const CLEARANCE: f64 = 2.0;

/// Samples force-closed antipodal candidates, best score first. Deterministic
/// for a seed. May return fewer than asked (none for a cloud with no
/// antipodal pair that fits the gripper). Cost: O(attempts · n) with at most
/// 40 attempts per wanted candidate; about 10 ms for 16 candidates on a
/// 20,000-point cloud.
pub fn sample_antipodal(
    points: &[Point3<f64>],
    normals: &[Vector3<f64>],
    params: &SamplerParams,
) -> Vec<Grasp> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(params.seed);
    if points.len() < 2 {
        return Vec::new();
    }
    let tube = 1.5 * typical_spacing(points, &mut rng);
    let cone = params.friction.atan();
    let mut out: Vec<Grasp> = Vec::new();
    let attempts = 40 * params.num_candidates;
    for _ in 0..attempts {
        if out.len() >= params.num_candidates {
            break;
        }
        let i = rng.random_range(0..points.len());
        let d = direction_in_cone(&-normals[i], cone, &mut rng).into_inner();
        let origin = points[i];
        let (mut lo, mut hi) = ((f64::INFINITY, 0usize), (f64::NEG_INFINITY, 0usize));
        for (j, q) in points.iter().enumerate() {
            let v = q - origin;
            let t = v.dot(&d);
            if (v - d * t).norm_squared() <= tube * tube {
                if t < lo.0 {
                    lo = (t, j);
                }
                if t > hi.0 {
                    hi = (t, j);
                }
            }
        }
        let span = hi.0 - lo.0;
        if span < 2.0 * tube || span + 2.0 * CLEARANCE > params.max_width {
            continue;
        }
        // Unoriented normals are allowed: only the angle to the line counts.
        let cos_min = normals[lo.1].dot(&d).abs().min(normals[hi.1].dot(&d).abs());
        let mu_required = cos_min.max(1e-12).acos().tan();
        if mu_required > params.friction {
            continue;
        }
        let center = origin + d * (0.5 * (lo.0 + hi.0));
        let approach = perpendicular(&d, rng.random::<f64>() * std::f64::consts::TAU);
        let duplicate = out.iter().any(|g| {
            (g.center - center).norm() < 3.0 && g.closing.dot(&d).abs() > 10f64.to_radians().cos()
        });
        if duplicate {
            continue;
        }
        let score = 1.0 - mu_required / params.friction;
        if let Ok(g) = Grasp::new(
            center,
            d,
            approach,
            span + 2.0 * CLEARANCE,
            score.clamp(0.0, 1.0),
        ) {
            out.push(g);
        }
    }
    out.sort_by(|a, b| b.score.total_cmp(&a.score));
    out
}

/// Median nearest-neighbour distance over up to 64 random points.
fn typical_spacing(points: &[Point3<f64>], rng: &mut impl Rng) -> f64 {
    let tree = KdTree::build(points);
    let mut scratch = Vec::new();
    let mut d: Vec<f64> = (0..64.min(points.len()))
        .filter_map(|_| {
            let p = &points[rng.random_range(0..points.len())];
            tree.knn_into(p, 2, &mut scratch);
            scratch.get(1).map(|x| x.0.sqrt())
        })
        .collect();
    d.sort_by(f64::total_cmp);
    d.get(d.len() / 2).copied().unwrap_or(1.0).max(1e-6)
}

/// A unit direction within `half_angle` of `axis`, uniform over the cone's
/// solid angle.
fn direction_in_cone(
    axis: &Vector3<f64>,
    half_angle: f64,
    rng: &mut impl Rng,
) -> Unit<Vector3<f64>> {
    let cos_max = half_angle.cos();
    let cos_t = 1.0 - rng.random::<f64>() * (1.0 - cos_max);
    let sin_t = (1.0 - cos_t * cos_t).max(0.0).sqrt();
    let side = perpendicular(axis, rng.random::<f64>() * std::f64::consts::TAU);
    Unit::new_normalize(axis.normalize() * cos_t + side * sin_t)
}

/// A unit vector perpendicular to `axis`, at angle `phi` around it.
fn perpendicular(axis: &Vector3<f64>, phi: f64) -> Vector3<f64> {
    let a = axis.normalize();
    let helper = if a.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let u = a.cross(&helper).normalize();
    let v = a.cross(&u);
    u * phi.cos() + v * phi.sin()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Points on a sphere of radius r (Fibonacci lattice), with normals.
    fn sphere(n: usize, r: f64) -> (Vec<Point3<f64>>, Vec<Vector3<f64>>) {
        let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
        (0..n)
            .map(|i| {
                let y = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
                let rad = (1.0 - y * y).sqrt();
                let th = golden * i as f64;
                let nrm = Vector3::new(rad * th.cos(), y, rad * th.sin());
                (Point3::from(nrm * r), nrm)
            })
            .unzip()
    }

    #[test]
    fn sphere_grasps_pass_through_the_centre_and_fit_the_diameter() {
        let (p, n) = sphere(5000, 30.0);
        let grasps = sample_antipodal(&p, &n, &SamplerParams::default());
        assert!(grasps.len() >= 8, "only {} grasps", grasps.len());
        for g in &grasps {
            // A force-closed parallel grasp on a sphere is along a diameter:
            // the line passes near the centre and the opening is 2r + clearance.
            let off =
                (g.center.coords - g.closing.into_inner() * g.center.coords.dot(&g.closing)).norm();
            assert!(off < 30.0 * 0.5f64.atan().sin() + 1.0, "offset {off}");
            assert!(g.width <= 60.0 + 2.0 * CLEARANCE + 1.0, "width {}", g.width);
            assert!((0.0..=1.0).contains(&g.score));
        }
        for w in grasps.windows(2) {
            assert!(w[0].score >= w[1].score);
        }
    }

    #[test]
    fn object_wider_than_the_gripper_gives_no_grasp() {
        let (p, n) = sphere(2000, 60.0);
        assert!(sample_antipodal(&p, &n, &SamplerParams::default()).is_empty());
    }

    #[test]
    fn sampling_is_deterministic_for_a_seed() {
        let (p, n) = sphere(2000, 20.0);
        let a = sample_antipodal(&p, &n, &SamplerParams::default());
        let b = sample_antipodal(&p, &n, &SamplerParams::default());
        assert_eq!(a, b);
    }
}

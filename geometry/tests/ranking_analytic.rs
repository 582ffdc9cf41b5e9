//! The ranking's metrics on analytic geometry, against values derived by
//! hand (the derivations are in the comments).

use nalgebra::{Point3, Vector3};
use phytac_geometry::{
    combine,
    grasp::{Grasp, Pad},
    patch::{grasp_patches, FingerPatch, PatchParams},
    rank,
    surface::SurfaceCloud,
    RankParams, Terms, Weights,
};

/// The grasp used by the single-patch tests: centre at the origin, closing
/// along +x, approach along +z, 40 mm open. The left pad sits at x = −20
/// facing +x; its pad frame has x_pad = world y, y_pad = world z.
fn probe_grasp() -> Grasp {
    Grasp::new(Point3::origin(), Vector3::x(), Vector3::z(), 40.0, 0.5).expect("valid grasp")
}

/// A surface sheet x = f(u, v) sampled on a grid over world y = u ∈ [−12, 12],
/// z = v ∈ [−20, 20] (wider than the 20 × 35 pad), offset by half a step so
/// the 20 mm pad window holds whole periods of any relief of period 5 mm.
fn sheet(step: f64, f: impl Fn(f64, f64) -> (f64, f64, f64)) -> Vec<Point3<f64>> {
    let nu = (24.0 / step) as i64;
    let nv = (40.0 / step) as i64;
    let mut pts = Vec::new();
    for i in 0..nu {
        for j in 0..nv {
            let u = -12.0 + step * (i as f64 + 0.5);
            let v = -20.0 + step * (j as f64 + 0.5);
            let (x, y, z) = f(u, v);
            pts.push(Point3::new(x, y, z));
        }
    }
    pts
}

fn left_patch(points: Vec<Point3<f64>>, normals: Option<Vec<Vector3<f64>>>) -> FingerPatch {
    let cloud = SurfaceCloud::new(points, normals).expect("valid cloud");
    let [left, _] = grasp_patches(
        cloud.points(),
        cloud.normals(),
        &probe_grasp(),
        &Pad::default(),
        &PatchParams::default(),
    );
    assert!(left.in_contact(), "left pad must touch the sheet");
    left
}

#[test]
fn flat_patch_aligned_with_closing_axis_is_smooth_and_consistent() {
    // The plane x = −5 faces the left pad squarely: every point lies on the
    // fitted plane (S_rough = 0) and every normal is ±x (C_N = 1), with or
    // without given normals.
    let pts = sheet(0.5, |u, v| (-5.0, u, v));
    let estimated = left_patch(pts.clone(), None);
    let given = left_patch(pts.clone(), Some(vec![-Vector3::x(); pts.len()]));
    for p in [&estimated, &given] {
        assert!(p.terms.s_rough < 1e-9, "S_rough = {}", p.terms.s_rough);
        assert!((p.terms.c_n - 1.0).abs() < 1e-9, "C_N = {}", p.terms.c_n);
        assert!(p.terms.u_c < 1e-9, "U_C = {}", p.terms.u_c);
    }
    // The whole 20 × 35 pad window is inside the sheet: 40 × 70 grid points.
    assert_eq!(given.terms.num_points, 40 * 70);
    // The depth image sees one plane touching everywhere: gap 0 on every pixel.
    assert!(given.depth.gap.iter().all(|&g| g.abs() < 1e-6));
}

#[test]
fn tilting_the_patch_lowers_c_n_by_cos_theta() {
    // Plane through (−5, 0, 0) rotated by θ about world y: points
    // (−5 + v·sinθ, u, v·cosθ), outward normal (−cosθ, 0, sinθ), so
    // |n · x| = cosθ at every point while the residual stays 0.
    for deg in [5.0f64, 15.0, 30.0, 45.0] {
        let th = deg.to_radians();
        let pts = sheet(0.4, |u, v| (-5.0 + v * th.sin(), u, v * th.cos()));
        let n = Vector3::new(-th.cos(), 0.0, th.sin());
        for normals in [None, Some(vec![n; pts.len()])] {
            let p = left_patch(pts.clone(), normals);
            assert!(
                (p.terms.c_n - th.cos()).abs() < 1e-9,
                "θ = {deg}°: C_N = {}",
                p.terms.c_n
            );
            assert!(
                p.terms.s_rough < 1e-9,
                "θ = {deg}°: S_rough = {}",
                p.terms.s_rough
            );
        }
    }
}

#[test]
fn depth_image_of_a_tilted_plane_rises_linearly_along_the_pad() {
    // Plane rotated 10° about world y (the pad's x axis): along the pad's y
    // (world z) the gap grows by tan 10° per mm from the lowest (most
    // negative-z, i.e. bottom) edge of the patch; rows are 0.25 mm apart.
    let th = 10f64.to_radians();
    let pts = sheet(0.25, |u, v| (-5.0 + v * th.tan(), u, v));
    let p = left_patch(pts, None);
    let d = &p.depth;
    let col = (d.width / 2) as usize;
    let rows: Vec<(usize, f32)> = (0..d.height as usize)
        .map(|r| (r, d.gap[r * d.width as usize + col]))
        .filter(|&(_, g)| g >= 0.0)
        .collect();
    assert!(rows.len() > 20, "patch should cover many rows");
    // Between neighbouring rows in the interior, the gap changes by
    // pixel_height · tanθ (rows go from the fingertip, +z, towards −z).
    let step = d.pixel_height * th.tan();
    for w in rows[2..rows.len() - 2].windows(2) {
        let diff = f64::from(w[0].1 - w[1].1);
        assert!(
            (diff - step).abs() < 0.1 * step,
            "row {}: Δgap {diff} vs {step}",
            w[0].0
        );
    }
}

#[test]
fn sinusoidal_relief_raises_s_rough_by_its_rms() {
    // x = −5 + A·cos(2πu/λ): over whole periods the relief is orthogonal to
    // the constant and to u and v, so the best plane is x = −5 and the RMS
    // residual is the relief's RMS, A/√2. A = 0.4 mm keeps the 0.8 mm
    // peak-to-peak inside the 3 mm depth band.
    let (a, lambda) = (0.4, 5.0);
    let k = 2.0 * std::f64::consts::PI / lambda;
    let flat = left_patch(sheet(0.125, |u, v| (-5.0, u, v)), None);
    let rough = left_patch(sheet(0.125, |u, v| (-5.0 + a * (k * u).cos(), u, v)), None);
    let rise = rough.terms.s_rough - flat.terms.s_rough;
    let want = a / 2f64.sqrt();
    assert!(
        (rise - want).abs() < 1e-3 * want,
        "S_rough rose by {rise}, want {want}"
    );
    // The relief also scatters the normals: C_N drops below 1.
    assert!(rough.terms.c_n < 0.99);
}

#[test]
fn a_patch_across_an_edge_scores_worse_in_u_c_than_a_tilted_face() {
    // A wedge x = −5 + |v|·tan30°: two planes meeting in an edge that points
    // at the pad. Each face alone has zero surface variation (a plane), so a
    // single 30° face scores U_C = 0; neighbourhoods straddling the edge do
    // not, so the wedge must score strictly more.
    let t = 30f64.to_radians().tan();
    let wedge = left_patch(sheet(0.25, |u, v| (-5.0 + v.abs() * t, u, v)), None);
    let face = left_patch(sheet(0.25, |u, v| (-5.0 + v * t, u, v)), None);
    assert!(
        face.terms.u_c < 1e-9,
        "a plane has no curvature: {}",
        face.terms.u_c
    );
    // Only neighbourhoods within about one k-radius (≈ 0.6 mm at this
    // spacing) of the edge bend, so the RMS over the patch is small but far
    // from zero.
    assert!(wedge.terms.u_c > 1e-3, "edge U_C = {}", wedge.terms.u_c);
}

/// Points on a sphere (Fibonacci lattice) of radius r centred at c, spacing
/// about `step` mm.
fn sphere(c: Point3<f64>, r: f64, step: f64) -> Vec<Point3<f64>> {
    let n = (4.0 * std::f64::consts::PI * r * r / (step * step)) as usize;
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..n)
        .map(|i| {
            let y = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
            let rad = (1.0 - y * y).sqrt();
            let th = golden * i as f64;
            c + Vector3::new(rad * th.cos(), y, rad * th.sin()) * r
        })
        .collect()
}

#[test]
fn higher_curvature_scores_worse_in_u_c() {
    // Same point spacing, k-neighbourhoods of the same size: the surface
    // variation of a sphere grows like (neighbourhood radius / R)², so the
    // 8 mm sphere must score higher than the 40 mm one. Each sphere is placed
    // so its nearest point is 5 mm in front of the left pad.
    let small = left_patch(sphere(Point3::new(-15.0 + 8.0, 0.0, 0.0), 8.0, 0.4), None);
    let large = left_patch(sphere(Point3::new(-15.0 + 40.0, 0.0, 0.0), 40.0, 0.4), None);
    assert!(
        small.terms.u_c > 2.0 * large.terms.u_c,
        "U_C(R=8) = {}, U_C(R=40) = {}",
        small.terms.u_c,
        large.terms.u_c
    );
}

#[test]
fn w_p_matches_a_hand_computed_table() {
    // Raw terms and planner scores of three candidates:
    //   #  S_rough  C_N   U_C   S
    //   0  0.10     0.90  0.02  0.9
    //   1  0.30     0.99  0.01  0.8
    //   2  0.20     0.60  0.05  0.7
    // Min-max: S_rough → 0, 1, 0.5; C_N → 0.3/0.39 = 0.769231, 1, 0;
    // U_C → 0.25, 0, 1.
    // F = 0.2·S + 0.6·(1 − C) + 0.2·U:
    //   F0 = 0.6·0.230769 + 0.05 = 0.188462; F1 = 0.2; F2 = 0.1 + 0.6 + 0.2 = 0.9
    // W_p = 0.5·(1 − S) + 0.5·F:
    //   W0 = 0.05 + 0.094231 = 0.144231; W1 = 0.1 + 0.1 = 0.2; W2 = 0.15 + 0.45 = 0.6
    let raw = [
        Terms {
            s_rough: 0.10,
            c_n: 0.90,
            u_c: 0.02,
        },
        Terms {
            s_rough: 0.30,
            c_n: 0.99,
            u_c: 0.01,
        },
        Terms {
            s_rough: 0.20,
            c_n: 0.60,
            u_c: 0.05,
        },
    ];
    let got = combine(&raw, &[0.9, 0.8, 0.7], &Weights::default());
    let want_norm = [(0.0, 0.769_231, 0.25), (1.0, 1.0, 0.0), (0.5, 0.0, 1.0)];
    let want_f = [0.188_462, 0.2, 0.9];
    let want_w = [0.144_231, 0.2, 0.6];
    for i in 0..3 {
        let n = got[i].normalized;
        assert!((n.s_rough - want_norm[i].0).abs() < 1e-6);
        assert!((n.c_n - want_norm[i].1).abs() < 1e-6);
        assert!((n.u_c - want_norm[i].2).abs() < 1e-6);
        assert!((got[i].f - want_f[i]).abs() < 1e-6, "F{i} = {}", got[i].f);
        assert!(
            (got[i].w_p - want_w[i]).abs() < 1e-6,
            "W{i} = {}",
            got[i].w_p
        );
    }
}

#[test]
fn equal_terms_do_not_discriminate() {
    let t = Terms {
        s_rough: 0.2,
        c_n: 0.8,
        u_c: 0.1,
    };
    let got = combine(&[t, t], &[0.4, 0.6], &Weights::default());
    // Every term normalises to its best value, F = 0, W_p = δ·(1 − S).
    assert_eq!(got[0].f, 0.0);
    assert!((got[0].w_p - 0.3).abs() < 1e-12 && (got[1].w_p - 0.2).abs() < 1e-12);
}

/// The surface of an axis-aligned box of half-sizes (hx, hy, hz), with
/// outward normals, sampled every `step` mm.
fn box_cloud(hx: f64, hy: f64, hz: f64, step: f64) -> (Vec<Point3<f64>>, Vec<Vector3<f64>>) {
    let mut pts = Vec::new();
    let mut nrm = Vec::new();
    let h = [hx, hy, hz];
    for axis in 0..3 {
        let (a, b) = ((axis + 1) % 3, (axis + 2) % 3);
        let na = (2.0 * h[a] / step).round() as i64;
        let nb = (2.0 * h[b] / step).round() as i64;
        for sign in [-1.0, 1.0] {
            for i in 0..=na {
                for j in 0..=nb {
                    let mut p = [0.0; 3];
                    p[axis] = sign * h[axis];
                    p[a] = -h[a] + step * i as f64;
                    p[b] = -h[b] + step * j as f64;
                    pts.push(Point3::new(p[0], p[1], p[2]));
                    let mut n = Vector3::zeros();
                    n[axis] = sign;
                    nrm.push(n);
                }
            }
        }
    }
    (pts, nrm)
}

#[test]
fn delta_one_is_planner_order_and_delta_zero_is_geometry_order() {
    // A 40 × 30 × 60 mm box. Candidate 0 squeezes two flat faces squarely
    // (the geometrically best grasp) but has the lowest planner score;
    // candidate 1 closes diagonally onto two vertical edges; candidate 2 is
    // rotated 20° and meets a face obliquely near an edge.
    let (pts, nrm) = box_cloud(20.0, 15.0, 30.0, 0.5);
    let cloud = SurfaceCloud::new(pts, Some(nrm)).expect("valid cloud");
    let r = 20f64.to_radians();
    let candidates = [
        Grasp::new(Point3::origin(), Vector3::x(), Vector3::z(), 50.0, 0.3),
        Grasp::new(
            Point3::origin(),
            Vector3::new(1.0, 1.0, 0.0),
            Vector3::z(),
            54.0,
            0.9,
        ),
        Grasp::new(
            Point3::origin(),
            Vector3::new(r.cos(), r.sin(), 0.0),
            Vector3::z(),
            52.0,
            0.6,
        ),
    ]
    .map(|g| g.expect("valid grasp"));
    let ranked_with = |delta: f64| {
        let params = RankParams {
            weights: Weights {
                delta,
                ..Weights::default()
            },
            ..RankParams::default()
        };
        rank(&cloud, &candidates, &params).expect("ranks")
    };
    let planner = ranked_with(1.0);
    assert!(planner.iter().all(|c| c.in_contact));
    let order: Vec<usize> = planner.iter().map(|c| c.index).collect();
    assert_eq!(
        order,
        vec![1, 2, 0],
        "δ = 1 must follow the planner's scores"
    );

    let geometry = ranked_with(0.0);
    let order: Vec<usize> = geometry.iter().map(|c| c.index).collect();
    assert_eq!(order[0], 0, "δ = 0: the square face grasp must win");
    // The square grasp's raw terms are those of a plane seen head-on.
    let best = &geometry[0];
    assert!(best.raw.s_rough < 1e-9 && (best.raw.c_n - 1.0).abs() < 1e-9 && best.raw.u_c < 1e-9);
    // And the order is the order of F (each W_p is F when δ = 0).
    for w in geometry.windows(2) {
        assert!(w[0].f <= w[1].f);
        assert!((w[0].w_p - w[0].f).abs() < 1e-12);
    }
}

#[test]
fn a_candidate_that_misses_the_object_is_ranked_last() {
    let (pts, nrm) = box_cloud(20.0, 15.0, 30.0, 1.0);
    let cloud = SurfaceCloud::new(pts, Some(nrm)).expect("valid cloud");
    let candidates = [
        Grasp::new(
            Point3::new(0.0, 0.0, 200.0),
            Vector3::x(),
            Vector3::z(),
            50.0,
            0.99,
        ),
        Grasp::new(Point3::origin(), Vector3::x(), Vector3::z(), 50.0, 0.1),
    ]
    .map(|g| g.expect("valid grasp"));
    let ranked = rank(&cloud, &candidates, &RankParams::default()).expect("ranks");
    assert_eq!(ranked[0].index, 1);
    assert!(!ranked[1].in_contact);
}

#[test]
fn the_lever_arm_is_the_centroids_horizontal_offset_across_the_closing_axis() {
    // A 40 × 30 × 60 mm box centred at the origin: its surface sample's
    // centroid is the origin (each face has its mirror image). Gravity
    // along −z pulls the centroid about the line through the grasp centre
    // along the closing axis with the arm of its offset along the
    // horizontal direction perpendicular to that axis: for closing along
    // x, a centre offset by (dx, dy, dz) has the arm |dy| (dx lies on the
    // axis, dz along gravity); rotated by θ about z, the arm is
    // |−dx·sin θ + dy·cos θ|. Gravity's torque about a unit axis â is
    // M·g·r·(ẑ × â), so an axis tilted by φ out of the horizontal, â =
    // (cos φ, 0, sin φ), has ẑ × â = (0, cos φ, 0) and the arm |dy|·cos φ.
    let (pts, nrm) = box_cloud(20.0, 15.0, 30.0, 1.0);
    let cloud = SurfaceCloud::new(pts, Some(nrm)).expect("valid cloud");
    let theta = 30f64.to_radians();
    let phi = 50f64.to_radians();
    let (dx, dy, dz) = (2.0, -4.0, 7.0);
    let candidates = [
        Grasp::new(
            Point3::new(dx, dy, dz),
            Vector3::x(),
            Vector3::z(),
            50.0,
            0.9,
        ),
        Grasp::new(
            Point3::new(dx, dy, dz),
            Vector3::new(theta.cos(), theta.sin(), 0.0),
            Vector3::z(),
            50.0,
            0.8,
        ),
        // A vertical closing axis: gravity has no torque about it.
        Grasp::new(
            Point3::new(dx, dy, 0.0),
            Vector3::z(),
            Vector3::x(),
            70.0,
            0.7,
        ),
        Grasp::new(
            Point3::new(dx, dy, dz),
            Vector3::new(phi.cos(), 0.0, phi.sin()),
            Vector3::new(-phi.sin(), 0.0, phi.cos()),
            60.0,
            0.6,
        ),
    ]
    .map(|g| g.expect("valid grasp"));
    let expected = [
        dy.abs(),
        (-dx * theta.sin() + dy * theta.cos()).abs(),
        0.0,
        dy.abs() * phi.cos(),
    ];
    let ranked = rank(&cloud, &candidates, &RankParams::default()).expect("ranks");
    assert_eq!(ranked.len(), 4);
    for r in &ranked {
        let want = expected[r.index];
        assert!(
            (r.lever_arm_mm - want).abs() < 1e-9,
            "candidate {}: lever arm {} mm, expected {want} mm",
            r.index,
            r.lever_arm_mm
        );
    }
}

#[test]
fn a_candidate_off_the_object_along_its_closing_axis_touches_nothing() {
    // The 40 × 30 × 60 box spans x ∈ [−20, 20]. A 50 mm grasp closing
    // along x and centred at x = 200 has its pads at x = 175 and 225: the
    // box lies behind both, and the pads close to x = 200 without touching
    // it, however wide its faces are in the pad window. Centred at x = 40,
    // the pads sit at 15 (inside the box) and 65: the right pad reaches the
    // face at x = 20, but the left pad's reachable span [15, 65] holds only
    // that same face, which faces away from it (+x, its closing
    // direction): one finger alone is not a grasp. Centred, both faces are
    // reached.
    let (pts, nrm) = box_cloud(20.0, 15.0, 30.0, 1.0);
    let cloud = SurfaceCloud::new(pts, Some(nrm)).expect("valid cloud");
    let at = |x: f64| {
        Grasp::new(
            Point3::new(x, 0.0, 0.0),
            Vector3::x(),
            Vector3::z(),
            50.0,
            0.5,
        )
        .expect("valid grasp")
    };
    for (x, touches) in [(0.0, true), (200.0, false), (-200.0, false), (40.0, false)] {
        let [left, right] = grasp_patches(
            cloud.points(),
            cloud.normals(),
            &at(x),
            &Pad::default(),
            &PatchParams::default(),
        );
        assert_eq!(
            left.in_contact() && right.in_contact(),
            touches,
            "centre at x = {x}: {} and {} points",
            left.terms.num_points,
            right.terms.num_points
        );
        assert_eq!(left.in_contact(), touches, "left pad, centre at x = {x}");
        assert_eq!(
            right.in_contact(),
            touches || x == 40.0,
            "right pad, x = {x}"
        );
        if x.abs() == 200.0 {
            assert!(left
                .depth
                .gap
                .iter()
                .chain(&right.depth.gap)
                .all(|&g| g < 0.0));
            assert_eq!(left.terms.num_points + right.terms.num_points, 0);
        }
    }
    let ranked = rank(&cloud, &[at(200.0), at(0.0)], &RankParams::default()).expect("ranks");
    assert_eq!(ranked[0].index, 1, "the centred grasp ranks first");
    assert!(
        !ranked[1].in_contact,
        "the grasp 200 mm off is not in contact"
    );
}

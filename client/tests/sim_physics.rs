//! The simulator's physics and rendering against analytic answers.

use nalgebra::{Point3, Vector3};
use phytac_client::sim::{
    contact::GraspContact,
    grasp_physics::{slip_force, verdict, Load, G},
    objects::{Category, Geometry, ObjectSpec, Relief, Shape},
    sensor::{render, SensorNoise, SensorParams},
    trial::Scene,
};

fn object(name: &str, shape: Shape, relief: Relief, stiffness: f64) -> ObjectSpec {
    ObjectSpec {
        name: name.into(),
        category: Category::Tool,
        mass_g: 100.0,
        material: "test".into(),
        friction: 0.5,
        stiffness,
        damage_force: 5.0,
        center_of_mass: Point3::origin(),
        geometry: Geometry::Procedural { shape, relief },
    }
}

fn sphere(r: f64) -> Shape {
    Shape {
        axes: [r, r, r],
        e1: 1.0,
        e2: 1.0,
        taper: 0.0,
    }
}

/// A vertical cylinder of radius r, flat ends at ±hz.
fn cylinder(r: f64, hz: f64) -> Shape {
    Shape {
        axes: [r, r, hz],
        e1: 0.1,
        e2: 1.0,
        taper: 0.0,
    }
}

const RIGID: f64 = 1e6;

fn contact_of(
    spec: ObjectSpec,
    sensor: &SensorParams,
    center: Point3<f64>,
) -> (Scene, GraspContact) {
    let scene = Scene::new(spec).expect("scene");
    let grasp = scene
        .open_grasp(center, Vector3::x(), -Vector3::z())
        .expect("grasp");
    let contact = scene.contact(&grasp, sensor);
    (scene, contact)
}

#[test]
fn contact_radius_on_a_sphere_grows_as_sqrt_2_r_delta() {
    // A rigid sphere of radius R pressed δ into a flat pad: the contact is
    // the cap whose chord radius is √(2Rδ − δ²) ≈ √(2Rδ).
    let r = 20.0;
    let sensor = SensorParams::native();
    let (_, c) = contact_of(
        object("Sphere", sphere(r), Relief::Smooth, RIGID),
        &sensor,
        Point3::origin(),
    );
    for delta in [0.2, 0.5, 1.0, 2.0] {
        let a = (c.left.contact_area(delta) / std::f64::consts::PI).sqrt();
        let want = (2.0 * r * delta - delta * delta).sqrt();
        assert!(
            (a - want).abs() < 0.02 * want + 0.05,
            "δ = {delta}: a = {a:.3}, want {want:.3}"
        );
    }
}

#[test]
fn force_rises_monotonically_with_closure() {
    let sensor = SensorParams::default();
    let (_, c) = contact_of(
        object("Sphere", sphere(25.0), Relief::Smooth, 0.3),
        &sensor,
        Point3::origin(),
    );
    let mut last = 0.0;
    for i in 1..=60 {
        let f = c.balance(0.05 * f64::from(i)).force;
        assert!(f > last, "closure {}: {f} ≤ {last}", 0.05 * f64::from(i));
        last = f;
    }
}

#[test]
fn slip_force_through_the_centre_of_mass_is_the_coulomb_limit() {
    // Lever arm 0: only 2μF ≥ M(g + a) binds, so F_slip = M(g + a)/(2μ).
    let sensor = SensorParams::default();
    let (scene, c) = contact_of(
        object("Cylinder", cylinder(15.0, 40.0), Relief::Smooth, RIGID),
        &sensor,
        Point3::origin(),
    );
    for (mu, accel) in [(0.5, 0.0), (0.3, 2.0), (0.9, 1.0)] {
        let grasp = scene
            .open_grasp(Point3::origin(), Vector3::x(), -Vector3::z())
            .expect("grasp");
        let load = scene.load(&grasp, mu);
        assert!(load.lever_arm.abs() < 1e-9);
        let (_, f) = slip_force(&c, &load, accel, 15.0).expect("a stable grasp exists");
        let want = 0.1 * (G + accel) / (2.0 * mu);
        assert!(
            (f - want).abs() < 0.02 * want,
            "μ = {mu}, a = {accel}: F_slip {f} vs {want}"
        );
    }
}

#[test]
fn an_off_centre_grasp_needs_more_force_as_the_torsional_limit_says() {
    // The same cylinder gripped 12 mm to the side of its centre of mass:
    // gravity's torque M·g·r must be carried by the patches' friction moment,
    // which at the centred slip force is too small.
    let sensor = SensorParams::default();
    let spec = object("Cylinder", cylinder(15.0, 40.0), Relief::Smooth, 0.5);
    let (scene, centred) = contact_of(spec.clone(), &sensor, Point3::origin());
    // The same grasp through the axis; only the centre of mass moves.
    let mut off_spec = spec;
    off_spec.center_of_mass = Point3::new(0.0, 12.0, 0.0);
    let (off_scene, off_contact) = contact_of(off_spec, &sensor, Point3::origin());
    let g = scene
        .open_grasp(Point3::origin(), Vector3::x(), -Vector3::z())
        .expect("grasp");
    let centred_load = scene.load(&g, 0.5);
    let off_load = off_scene.load(&g, 0.5);
    assert!((off_load.lever_arm - 12.0).abs() < 1e-9);
    let (_, f_centred) = slip_force(&centred, &centred_load, 0.0, 15.0).expect("stable");
    let (_, f_off) = slip_force(&off_contact, &off_load, 0.0, 15.0).expect("stable");
    assert!(
        f_off > 1.2 * f_centred,
        "off-centre {f_off} vs centred {f_centred}"
    );
    // At the off-centre slip force both conditions hold, and it is the
    // rotational one that binds just below it.
    let c_off = off_contact.closure_for_force(f_off);
    let v = verdict(&off_contact, &off_load, c_off * 1.001, 0.0);
    assert!(v.stable());
    let below = verdict(&off_contact, &off_load, c_off * 0.97, 0.0);
    assert!(below.translational && !below.rotational);
}

#[test]
fn a_soft_object_at_equal_force_shows_a_wider_imprint() {
    let sensor = SensorParams::default();
    let (_, rigid) = contact_of(
        object("Hard", sphere(20.0), Relief::Smooth, RIGID),
        &sensor,
        Point3::origin(),
    );
    let (_, soft) = contact_of(
        object("Soft", sphere(20.0), Relief::Smooth, 0.02),
        &sensor,
        Point3::origin(),
    );
    for force in [0.2, 0.5, 1.0] {
        let a_rigid = rigid.left.contact_area(rigid.left.advance_for_force(force));
        let a_soft = soft.left.contact_area(soft.left.advance_for_force(force));
        assert!(
            a_soft > 1.3 * a_rigid,
            "F = {force}: soft {a_soft} vs rigid {a_rigid}"
        );
    }
}

#[test]
fn force_above_the_damage_threshold_is_flagged() {
    let sensor = SensorParams::default();
    let (scene, c) = contact_of(
        object("Sphere", sphere(20.0), Relief::Smooth, 0.5),
        &sensor,
        Point3::origin(),
    );
    let g = scene
        .open_grasp(Point3::origin(), Vector3::x(), -Vector3::z())
        .expect("grasp");
    let load: Load = scene.load(&g, 0.5);
    let below = c.closure_for_force(0.9 * load.damage_force);
    let above = c.closure_for_force(1.1 * load.damage_force);
    assert!(!verdict(&c, &load, below, 0.0).damaged);
    assert!(verdict(&c, &load, above, 0.0).damaged);
}

fn no_contact_reference(sensor: &SensorParams, seed: u64) -> Vec<u8> {
    let zero = vec![0.0; (sensor.width * sensor.height) as usize];
    render(sensor, &zero, &mut SensorNoise::new(sensor, seed)).data
}

#[test]
fn no_contact_renders_flat_within_the_noise() {
    let sensor = SensorParams::default();
    let img = no_contact_reference(&sensor, 3);
    let bound = 4.0 * sensor.residual_sigma + 5.0 * sensor.noise_sigma + 1.0;
    for (i, &v) in img.iter().enumerate() {
        let dev = (f64::from(v) - sensor.background[i % 3]).abs();
        assert!(dev <= bound, "pixel {i}: {v} deviates {dev} > {bound}");
    }
    // With the residual and the noise off, the image is the grey offset.
    let quiet = SensorParams {
        residual_sigma: 0.0,
        noise_sigma: 0.0,
        ..sensor
    };
    let img = no_contact_reference(&quiet, 3);
    assert!(img
        .iter()
        .enumerate()
        .all(|(i, &v)| f64::from(v) == quiet.background[i % 3].round()));
}

/// Pixels whose colour differs from the no-contact frame by more than 8
/// levels in some channel.
fn imprint_pixels(img: &[u8], reference: &[u8]) -> usize {
    img.chunks(3)
        .zip(reference.chunks(3))
        .filter(|(a, b)| {
            a.iter()
                .zip(b.iter())
                .any(|(x, y)| (i32::from(*x) - i32::from(*y)).abs() > 8)
        })
        .count()
}

#[test]
fn imprint_area_grows_with_force() {
    let sensor = SensorParams::default();
    let (_, c) = contact_of(
        object("Sphere", sphere(20.0), Relief::Smooth, 0.5),
        &sensor,
        Point3::origin(),
    );
    let reference = no_contact_reference(&sensor, 9);
    let mut last = 0;
    for force in [0.1, 0.3, 0.6, 1.0, 2.0] {
        let delta = c.left.advance_for_force(force);
        let img = render(
            &sensor,
            &c.left.gel_indentation(delta),
            &mut SensorNoise::new(&sensor, 9),
        );
        let n = imprint_pixels(&img.data, &reference);
        assert!(
            n > last,
            "F = {force}: {n} imprint pixels, not more than {last}"
        );
        last = n;
    }
}

/// Power of a Hann-windowed sequence at frequency `f` cycles per sample.
fn power_at(x: &[f64], f: f64) -> f64 {
    let n = x.len() as f64;
    let mean = x.iter().sum::<f64>() / n;
    let (mut re, mut im) = (0.0, 0.0);
    for (i, v) in x.iter().enumerate() {
        let w = 0.5 - 0.5 * (std::f64::consts::TAU * i as f64 / (n - 1.0)).cos();
        let ph = std::f64::consts::TAU * f * i as f64;
        re += w * (v - mean) * ph.cos();
        im += w * (v - mean) * ph.sin();
    }
    re * re + im * im
}

#[test]
fn knurling_shows_its_spatial_frequency_and_a_smooth_surface_does_not() {
    // A vertical cylinder under a top-down grasp: the pad's rows run along
    // the cylinder's axis, so a column through the contact crosses the knurl
    // with its period along the axis, the pitch P (both helices repeat every
    // P along z).
    let sensor = SensorParams::native();
    let pitch = 1.5;
    let knurl = Relief::Knurl { pitch, depth: 0.3 };
    let profile = |relief: Relief| -> Vec<f64> {
        let (_, c) = contact_of(
            object("Knob", cylinder(12.0, 30.0), relief, RIGID),
            &sensor,
            Point3::origin(),
        );
        let delta = c.left.advance_for_force(2.0);
        let quiet = SensorParams {
            noise_sigma: 0.0,
            residual_sigma: 0.0,
            ..sensor
        };
        let img = render(
            &quiet,
            &c.left.gel_indentation(delta),
            &mut SensorNoise::new(&quiet, 1),
        );
        let col = (sensor.width / 2) as usize;
        (0..sensor.height as usize)
            .map(|row| {
                let px = &img.data[(row * sensor.width as usize + col) * 3..][..3];
                px.iter().map(|&v| f64::from(v)).sum::<f64>()
            })
            .collect()
    };
    let f0 = sensor.pixel_height() / pitch; // cycles per row
    let band = |x: &[f64]| {
        (-2..=2)
            .map(|k| power_at(x, f0 + f64::from(k) * 0.2 / x.len() as f64))
            .fold(0.0, f64::max)
    };
    let knurled = profile(knurl);
    let smooth = profile(Relief::Smooth);
    let (pk, ps) = (band(&knurled), band(&smooth));
    assert!(pk > 100.0 * ps.max(1e-9), "knurl power {pk} vs smooth {ps}");
    // And the knurl's peak stands above the rest of its own spectrum.
    let others: Vec<f64> = (5..80)
        .map(|k| power_at(&knurled, k as f64 / knurled.len() as f64))
        .collect();
    let mut sorted = others.clone();
    sorted.sort_by(f64::total_cmp);
    assert!(
        pk > 10.0 * sorted[sorted.len() / 2],
        "peak {pk} vs median {}",
        sorted[sorted.len() / 2]
    );
}

// ---------------------------------------------------------------- the lift

mod lift {
    use super::*;
    use phytac_client::sim::lift::{
        render_lift, ImprintPose, LiftGeometry, LiftParams, LiftState, Traction, SHEAR_RATIO,
    };

    /// A rigid sphere of radius 20 mm between the pads, closed 1 mm (each
    /// pad 0.5 mm), native resolution, μ = 0.5.
    fn sphere_grasp() -> (Scene, GraspContact, SensorParams) {
        let sensor = SensorParams::native();
        let (scene, contact) = contact_of(
            object("Sphere", sphere(20.0), Relief::Smooth, RIGID),
            &sensor,
            Point3::origin(),
        );
        (scene, contact, sensor)
    }

    fn load(mass_kg: f64, friction: f64, lever_arm: f64) -> Load {
        Load {
            mass_kg,
            friction,
            lever_arm,
            damage_force: f64::INFINITY,
        }
    }

    /// No slip geometry: gravity along +y of the left pad (the approach
    /// axis −z is the pad's +y), no lever arm.
    fn straight_down() -> LiftGeometry {
        LiftGeometry {
            down: (0.0, 1.0),
            twist_sign: 0.0,
        }
    }

    #[test]
    fn no_load_no_shear() {
        let (_, contact, _) = sphere_grasp();
        let b = contact.balance(1.0);
        let t = Traction::new(&contact, &b);
        assert_eq!(t.shift_for(0.0, 0.5), Some(0.0));
        assert_eq!(t.force_at_shift(0.0, 0.5), 0.0);
        let mut state = LiftState::new(LiftParams::default(), straight_down());
        let (frame, poses) = state.step(&contact, &b, &load(0.0, 0.5, 0.0), 2.0, 0.025);
        assert_eq!(frame.shift_mm, 0.0);
        assert!(!frame.slipping && !frame.dropped);
        assert_eq!(poses, vec![ImprintPose::default()]);
    }

    /// The tangential force of a Winkler sphere patch under a rigid shift u,
    /// in closed form (docs/simulator.md): with s = k_t·u/(μ·k) ≤ δ,
    /// Q = π·R·μ·k·(2·s·δ − s²) per pad; μ·P = π·R·μ·k·δ² at s = δ.
    fn winkler_sphere_q(r: f64, delta: f64, k: f64, mu: f64, u: f64) -> f64 {
        let s = (SHEAR_RATIO * k * u / (mu * k)).min(delta);
        std::f64::consts::PI * r * mu * k * (2.0 * s * delta - s * s)
    }

    #[test]
    fn a_sphere_patch_shears_as_the_winkler_partial_slip_closed_form() {
        let (_, contact, sensor) = sphere_grasp();
        let (r, mu, k) = (20.0, 0.5, sensor.gel_stiffness());
        let b = contact.balance(1.0);
        let delta = b.delta_left;
        assert!((delta - 0.5).abs() < 1e-6, "symmetric split: {delta}");
        let t = Traction::new(&contact, &b);
        // Initial tangential stiffness k_t·A, A = 2πRδ per pad.
        let u0 = 1e-4;
        let stiffness = t.force_at_shift(u0, mu) / u0;
        let want = 2.0 * SHEAR_RATIO * k * 2.0 * std::f64::consts::PI * r * delta;
        assert!(
            (stiffness / want - 1.0).abs() < 0.03,
            "stiffness {stiffness:.4} N/mm, closed form {want:.4}"
        );
        // Compliance through partial slip up to the full-slip shift.
        let full = mu * delta / SHEAR_RATIO;
        for frac in [0.1, 0.3, 0.5, 0.7, 0.9] {
            let u = frac * full;
            let q = t.force_at_shift(u, mu);
            let want = 2.0 * winkler_sphere_q(r, delta, k, mu, u);
            assert!(
                (q / want - 1.0).abs() < 0.03,
                "u = {u:.3} mm: Q = {q:.4} N, closed form {want:.4}"
            );
        }
        // And the stick zone shrinks from the edge as the load rises.
        let sticks: Vec<f64> = [0.2, 0.5, 0.8]
            .iter()
            .map(|f| t.stick_fraction(f * full, mu))
            .collect();
        assert!(sticks[0] > sticks[1] && sticks[1] > sticks[2], "{sticks:?}");
        // Closed form: the stick radius c² = 2R(δ − s), area fraction 1 − s/δ.
        assert!((sticks[1] - 0.5).abs() < 0.03, "{sticks:?}");
    }

    /// The load M·(g + a) that puts a grasp at `ratio` of its friction limit.
    fn accel_for(limit: f64, mass_kg: f64, ratio: f64) -> f64 {
        ratio * limit / mass_kg - G
    }

    #[test]
    fn gross_slip_starts_at_the_coulomb_limit() {
        let (_, contact, _) = sphere_grasp();
        let b = contact.balance(1.0);
        let mu = 0.5;
        // μ·P of both pads against 2·μ·F_n.
        let limit = Traction::new(&contact, &b).force_limit(mu);
        assert!((limit / (2.0 * mu * b.force) - 1.0).abs() < 1e-9);
        let mass = 0.1 * limit / G; // weight alone a tenth of the limit
        for (ratio, slips) in [(0.98, false), (1.02, true)] {
            let mut state = LiftState::new(LiftParams::default(), straight_down());
            let accel = accel_for(limit, mass, ratio);
            let l = load(mass, mu, 0.0);
            let frames: Vec<_> = (0..8)
                .map(|_| state.step(&contact, &b, &l, accel, 0.025).0)
                .collect();
            assert_eq!(
                frames.iter().any(|f| f.slipping),
                slips,
                "load at {ratio} of μP: {frames:?}"
            );
            if slips {
                // The slide accelerates against kinetic friction (0.8 μ) and
                // ends in a drop.
                assert!(frames.last().is_some_and(|f| f.dropped), "{frames:?}");
            } else {
                assert_eq!(state.max_slide_mm(), 0.0);
                assert!(state.stable());
            }
        }
    }

    #[test]
    fn torque_past_the_torsion_limit_turns_the_object() {
        let (_, contact, _) = sphere_grasp();
        let b = contact.balance(1.0);
        let mu = 0.5;
        let t = Traction::new(&contact, &b);
        let arm = 10.0;
        // Light enough that friction carries the weight easily; the moment
        // W·arm against the torsion limit.
        let moment_limit = t.moment_limit(mu);
        let geometry = LiftGeometry {
            down: (0.0, 1.0),
            twist_sign: 1.0,
        };
        for (ratio, turns) in [(0.97, false), (1.03, true)] {
            let mass = ratio * moment_limit / arm / G;
            assert!(mass * G < 0.5 * t.force_limit(mu), "translation holds");
            let mut state = LiftState::new(LiftParams::default(), geometry);
            let frames: Vec<_> = (0..6)
                .map(|_| state.step(&contact, &b, &load(mass, mu, arm), 0.0, 0.025).0)
                .collect();
            assert_eq!(frames.iter().any(|f| f.turning), turns, "{frames:?}");
            assert!(frames.iter().all(|f| !f.slipping));
            if turns {
                assert!(state.max_twist_deg() > 2.0 && !state.stable());
            } else {
                assert_eq!(state.max_twist_deg(), 0.0);
            }
        }
    }

    /// The intensity-weighted centroid of the imprint, pixels (col, row).
    fn centroid(img: &[u8], background: &[f64; 3], width: usize) -> (f64, f64) {
        let (mut w, mut x, mut y) = (0.0, 0.0, 0.0);
        for (i, px) in img.chunks(3).enumerate() {
            let m: f64 = px
                .iter()
                .zip(background)
                .map(|(&v, b)| (f64::from(v) - b).abs())
                .sum();
            w += m;
            x += m * (i % width) as f64;
            y += m * (i / width) as f64;
        }
        (x / w, y / w)
    }

    #[test]
    fn a_lift_frame_shows_the_imprint_moved_by_the_gel_shear() {
        let (_, contact, sensor) = sphere_grasp();
        let sensor = SensorParams {
            noise_sigma: 0.0,
            residual_sigma: 0.0,
            ..sensor
        };
        let b = contact.balance(1.0);
        let mu = 0.5;
        let limit = Traction::new(&contact, &b).force_limit(mu);
        let mass = 0.5 * limit / G;
        let mut state = LiftState::new(LiftParams::default(), straight_down());
        let (frame, poses) = state.step(&contact, &b, &load(mass, mu, 0.0), 0.0, 0.025);
        assert!(!frame.slipping && frame.shift_mm > 0.0);
        let indentation = contact.left.gel_indentation(b.delta_left);
        let mut noise = SensorNoise::new(&sensor, 1);
        let hold = render(&sensor, &indentation, &mut noise);
        let cop = frame.cop_mm;
        let lifted = render_lift(&sensor, &indentation, cop, &poses, false, &mut noise);
        let w = sensor.width as usize;
        let (c0, r0) = centroid(&hold.data, &sensor.background, w);
        let (c1, r1) = centroid(&lifted.data, &sensor.background, w);
        // Gravity along the pad's +y, which runs up the image (rows count
        // down): the imprint moves up by shift / pixel height.
        let want_rows = -frame.shift_mm / sensor.pixel_height();
        assert!(want_rows.abs() > 2.0, "a visible shift: {want_rows:.2} px");
        assert!(
            (r1 - r0 - want_rows).abs() < 0.05 * want_rows.abs() + 0.1,
            "rows moved {:.2}, predicted {want_rows:.2}",
            r1 - r0
        );
        assert!((c1 - c0).abs() < 0.1, "no sideways motion: {:.3}", c1 - c0);
    }
}

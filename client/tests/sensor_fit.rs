//! The sensor fit: it recovers what frames were rendered with, and the
//! shipped calibration reproduces the real sample's imprint statistics.

use phytac_client::calibrate::{
    fit::{parameters, FitProblem},
    fit_pad,
    metrics::{imprint_stats, real_change},
    model_changes,
    screw::{self, PadPose, ThreadGeometry},
    shipped::SensorCalibration,
    GelFit, Optics, RealPad,
};
use phytac_client::sim::sensor::{render, OpticalResponse, SensorNoise, SensorParams, Shading};

const TRUE_OPTICS: [[f64; 4]; 3] = [
    [-30.0, -60.0, -50.0, 2.0],
    [-35.0, -35.0, -60.0, 5.0],
    [40.0, 10.0, 35.0, -9.0],
];

fn truth() -> (ThreadGeometry, GelFit, PadPose) {
    (
        ThreadGeometry {
            pitch_mm: 6.0,
            crest_fraction: 0.25,
            radius_mm: 10.0,
            depth_mm: 0.8,
        },
        GelFit {
            spread_scale: 1.3,
            closure_gain: 0.9,
        },
        PadPose {
            angle_deg: 40.0,
            offset_mm: -4.0,
            phase: 0.3,
            shank_mm: 8.0,
            tilt: 0.01,
            skew_deg: 10.0,
            contact_width_mm: 29.9,
        },
    )
}

/// Frames rendered along a closing log with the true parameters, with the
/// sensor's own residual and noise (σ 0.5 levels), as a real pad would
/// be read.
fn synthetic_pad(sensor: &SensorParams) -> RealPad {
    let (thread, gel, pose) = truth();
    let sensor = SensorParams {
        shading: Shading::Response(OpticalResponse {
            coefficients: TRUE_OPTICS,
        }),
        noise_sigma: 0.5,
        ..gel.apply(sensor)
    };
    let gap = screw::gap(&thread, &pose, &sensor);
    let mut noise = SensorNoise::new(&sensor, 7);
    let mut frame = |width: f64| {
        let delta = phytac_client::calibrate::advance(&gel, &pose, width);
        render(&sensor, &screw::indentation(&gap, delta), &mut noise)
    };
    let reference = frame(30.0);
    let frames = [29.8, 29.5, 29.2, 28.9, 28.6, 28.3]
        .iter()
        .enumerate()
        .map(|(i, &w)| (i as u32 + 2, w, frame(w)))
        .collect();
    RealPad::from_frames("synthetic", "L", reference, 30.0, frames, [2, 7, 7])
}

fn small_sensor() -> SensorParams {
    SensorParams {
        width: 50,
        height: 88,
        ..SensorParams::default()
    }
}

#[test]
fn least_squares_recovers_the_optics_at_the_true_geometry() {
    let sensor = small_sensor();
    let pad = synthetic_pad(&sensor);
    let (thread, gel, pose) = truth();
    let fit = fit_pad(&pad, &thread, &pose, &gel, &sensor, &Optics::Solve);
    let Shading::Response(r) = fit.shading else {
        panic!("the solve returns a response")
    };
    // The slope terms carry the image; each channel's within 3 % of the
    // truth (8-bit rounding and 0.5-level noise are what is left).
    for (got, want) in r.coefficients.iter().zip(TRUE_OPTICS) {
        let err: f64 = (0..2)
            .map(|k| (got[k] - want[k]).powi(2))
            .sum::<f64>()
            .sqrt();
        let norm: f64 = (0..2).map(|k| want[k].powi(2)).sum::<f64>().sqrt();
        assert!(err / norm < 0.03, "{got:?} against {want:?}");
    }
    // The residual is the noise and the rounding: σ² = 2·0.5² + 2/12.
    let floor = (2.0 * 0.25f64 + 2.0 / 12.0).sqrt();
    assert!(fit.rms() < 1.2 * floor, "rms {} against {floor}", fit.rms());
}

#[test]
fn the_fit_recovers_geometry_gel_and_pose_from_a_perturbed_start() {
    let sensor = small_sensor();
    let pads = [synthetic_pad(&sensor)];
    let (thread, gel, pose) = truth();
    let start_thread = ThreadGeometry {
        pitch_mm: thread.pitch_mm * 1.08,
        crest_fraction: thread.crest_fraction + 0.05,
        radius_mm: thread.radius_mm * 1.1,
        depth_mm: thread.depth_mm * 0.85,
    };
    let start_gel = GelFit {
        spread_scale: gel.spread_scale * 0.85,
        closure_gain: gel.closure_gain * 1.1,
    };
    let start_pose = PadPose {
        angle_deg: pose.angle_deg + 4.0,
        offset_mm: pose.offset_mm + 0.5,
        phase: pose.phase + 0.08,
        shank_mm: pose.shank_mm + 1.5,
        skew_deg: pose.skew_deg - 4.0,
        contact_width_mm: pose.contact_width_mm + 0.1,
        ..pose
    };
    let problem = FitProblem {
        pads: &pads,
        sensor,
        evaluations: 4000,
    };
    let r = problem.run(&parameters(
        &start_thread,
        &start_gel,
        &[(start_pose, 30.0)],
    ));
    let got = r.poses[0].1;
    // What the frames fix: the thread's pitch and crest, the pose, and
    // the imprint itself (the error falls to the noise floor of the
    // first test, 0.84 levels).
    assert!(
        (r.thread.pitch_mm / thread.pitch_mm - 1.0).abs() < 0.02,
        "{r:?}"
    );
    assert!(
        (r.thread.crest_fraction - thread.crest_fraction).abs() < 0.03,
        "{r:?}"
    );
    assert!((got.angle_deg - pose.angle_deg).abs() < 1.0, "{r:?}");
    assert!((got.offset_mm - pose.offset_mm).abs() < 0.2, "{r:?}");
    assert!((got.phase - pose.phase).abs() < 0.03, "{r:?}");
    assert!((got.skew_deg - pose.skew_deg).abs() < 1.5, "{r:?}");
    assert!(r.cost < 1.2 * 0.84, "rms {} levels", r.cost);
    // What they fix only together: a deeper advance with a smaller
    // radius and a dimmer response renders the same imprint (the frames
    // carry slope times optical gain, and area through R·δ). The advance
    // at the last frame stays within 25 %, which is why the data set
    // randomises the gel and the optics over the real fit's spread.
    let advance = |g: &GelFit, p: &PadPose| g.closure_gain * (p.contact_width_mm - 28.3) / 2.0;
    assert!(
        (advance(&r.gel, &got) / advance(&gel, &pose) - 1.0).abs() < 0.25,
        "{r:?}"
    );
}

#[test]
fn the_shipped_calibration_reproduces_the_real_imprint() {
    let cal = SensorCalibration::shipped().expect("the shipped calibration parses");
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let Some(sample) = phytac_dataset::sample_dir(&root) else {
        eprintln!("SKIPPED: the real sample is absent (set PHYTAC_SAMPLE_DIR)");
        return;
    };
    let sensor = SensorParams {
        width: cal.resolution[0],
        height: cal.resolution[1],
        ..SensorParams::default()
    };
    let pads = phytac_client::calibrate::load_trial(&sample, &cal.fitted_on, &sensor, 1000)
        .expect("the fitted trial loads");
    for pad in &pads {
        let p = cal.pad(&pad.side).expect("both pads are calibrated");
        let shading = Shading::Response(p.response);
        let model = model_changes(pad, &cal.thread, &p.pose, &cal.gel, &sensor, &shading);
        let best = pad
            .frames
            .iter()
            .position(|&n| n == pad.start_best_end[1])
            .expect("the best frame is used");
        let (real_area, real_strength) = imprint_stats(&real_change(pad, best));
        let (sim_area, sim_strength) = imprint_stats(&model[best]);
        // Tolerances: the imprint's area within 30 % and its strength
        // within 35 % of the real best frame's. The strength is the looser:
        // least squares under what misalignment remains shrinks the peaks,
        // so the fitted imprint is weaker at its strongest than the real
        // (docs/sensor_fit.md has both, frame by frame).
        assert!(
            (sim_area as f64 / real_area as f64 - 1.0).abs() < 0.3,
            "{}: area {sim_area} against {real_area}",
            pad.side
        );
        assert!(
            (sim_strength / real_strength - 1.0).abs() < 0.35,
            "{}: strength {sim_strength} against {real_strength}",
            pad.side
        );
        // And over the used frames the calibration's error is well below
        // the change it models (a model of no change scores the latter).
        let fit = fit_pad(
            pad,
            &cal.thread,
            &p.pose,
            &cal.gel,
            &sensor,
            &Optics::Given(shading),
        );
        assert!(
            fit.rms() < 0.8 * pad.change_rms(),
            "{}: rms {} against the change's {}",
            pad.side,
            fit.rms(),
            pad.change_rms()
        );
    }
}

#[test]
fn randomised_sensors_stay_within_the_fit_spread_and_repeat_per_seed() {
    use rand::SeedableRng;
    let cal = SensorCalibration::shipped().expect("the shipped calibration parses");
    let base = SensorParams::default();
    let fixed = cal.sensor("L", &base);
    let norm = |s: &SensorParams| match s.shading {
        Shading::Response(r) => r
            .coefficients
            .iter()
            .flatten()
            .map(|v| v * v)
            .sum::<f64>()
            .sqrt(),
        Shading::Lambert => panic!("the calibrated sensor has a fitted response"),
    };
    let (sd_gain, sd_spread) = (cal.spread.optics_gain, cal.spread.spread_scale);
    let mut gains = Vec::new();
    for seed in 0..200u64 {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let s = cal.randomised("L", &base, &mut rng);
        let gain = norm(&s) / norm(&fixed);
        assert!(
            gain <= 1.0 + 2.0 * sd_gain + 1e-9 && gain >= (1.0 - 2.0 * sd_gain).max(0.1) - 1e-9
        );
        let spread = s.spread_sigmas[0] / SensorParams::default().spread_sigmas[0];
        assert!((spread - cal.gel.spread_scale).abs() <= 2.0 * sd_spread + 1e-9);
        gains.push(gain);
        let mut again = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        assert_eq!(s, cal.randomised("L", &base, &mut again));
    }
    // The draws have the fit's spread: their sd within 25 % of it (a
    // unit-variance law clamped at ±2 sd has sd 0.97; 200 draws estimate
    // it to about 5 %).
    let mean = gains.iter().sum::<f64>() / gains.len() as f64;
    let sd =
        (gains.iter().map(|g| (g - mean).powi(2)).sum::<f64>() / (gains.len() - 1) as f64).sqrt();
    assert!(
        (sd / (0.97 * sd_gain) - 1.0).abs() < 0.25,
        "sd {sd} against {sd_gain}"
    );
    // The two fingers are two sensors.
    assert_ne!(
        cal.sensor("L", &base).shading,
        cal.sensor("R", &base).shading
    );
}

//! `phytac-client fit-sensor`: the fit on one real trial, its spread over
//! restarts, the validation on a trial it never saw against the original
//! sensor, and the figure.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::{
    figure,
    fit::{register_pad, FitProblem, FitResult},
    load_trial,
    metrics::{imprint_mask, imprint_stats, masked_ssim, real_change},
    model_changes,
    screw::{PadPose, ThreadGeometry},
    shipped::{CalibrationSpread, PadCalibration, SensorCalibration},
    CalibrationError, GelFit, RealPad,
};
use crate::sim::sensor::{SensorParams, Shading};

/// What to fit and check.
#[derive(Debug, Clone)]
pub struct FitConfig {
    /// The real sample's folder.
    pub sample: PathBuf,
    /// The trial fitted (`Category/Object/trial`).
    pub fit_trial: String,
    /// The trial held out for validation.
    pub validate_trial: String,
    /// Every n-th frame of a trial is used.
    pub stride: u32,
    /// Random starts of the fit.
    pub restarts: usize,
    /// Cost evaluations per start.
    pub evaluations: usize,
    /// Pose-only registration starts per pad and sensor on the held-out
    /// trial.
    pub register_starts: usize,
    /// Seed of the starts.
    pub seed: u64,
    /// Worker threads.
    pub threads: usize,
    /// Resolution of the fit (W, H).
    pub resolution: (u32, u32),
}

impl Default for FitConfig {
    fn default() -> Self {
        Self {
            sample: PathBuf::from(phytac_dataset::SAMPLE_DEFAULT),
            fit_trial: "Tool/Screw1/1".into(),
            validate_trial: "Tool/Screw1/2".into(),
            stride: 12,
            restarts: 8,
            evaluations: 3000,
            register_starts: 8,
            seed: 1,
            threads: 2,
            resolution: (100, 175),
        }
    }
}

/// One pad of one trial under one sensor.
#[derive(Debug, Clone, Serialize)]
pub struct PadScore {
    /// Trial id.
    pub trial: String,
    /// "L" or "R".
    pub side: String,
    /// "calibrated" or "original".
    pub sensor: String,
    /// RMS error of the change from the first frame, levels (the fit's
    /// measure).
    pub rms_levels: f64,
    /// The closure gain κ used (registered per trial off the fitted one).
    pub closure_gain: f64,
    /// Mean SSIM of the imprint region over the used frames.
    pub imprint_ssim: f64,
    /// The gel's advance at the trial's end (slip) and best frame, mm,
    /// under the registered pose and κ.
    pub advance_end_best_mm: [f64; 2],
    /// Per checked point (start, best, end): frame, real imprint area
    /// (px) and strength (levels), simulated area and strength.
    pub points: Vec<(u32, usize, f64, usize, f64)>,
}

/// Everything the command measured.
#[derive(Debug, Clone, Serialize)]
pub struct FitReport {
    /// The calibration (what ships).
    pub calibration: SensorCalibration,
    /// Every restart's cost, best first.
    pub restart_costs: Vec<f64>,
    /// The zero model's RMS per pad of the fitted trial (the change
    /// itself): what an error is measured against.
    pub zero_rms: Vec<(String, f64)>,
    /// Scores on both trials, calibrated and original sensor.
    pub scores: Vec<PadScore>,
    /// Seconds the fit took.
    pub fit_seconds: f64,
    /// The gel's stiffness and the real labels' force, per calibrated
    /// pad and trial.
    pub stiffness: Vec<StiffnessReading>,
}

/// What one real pad's end and best frames say about the gel and the
/// labels ([`super::stiffness`]).
#[derive(Debug, Clone, Serialize)]
pub struct StiffnessReading {
    /// Trial id.
    pub trial: String,
    /// Pad.
    pub side: String,
    /// Gel advance at the end (slip) frame, mm.
    pub advance_at_slip_mm: f64,
    /// Gel modulus at which the simulated Screw1 reaches that advance at
    /// F_slip, MPa.
    pub implied_modulus_mpa: f64,
    /// Gel advance at the best frame, mm.
    pub advance_at_best_mm: f64,
    /// The best frame's grip force through the calibrated gel, in F_slip.
    pub best_force_ratio: f64,
}

/// Background, residual and noise of the real frames, over the pixels no
/// used frame's imprint reaches.
fn background_stats(pads: &[RealPad], width: usize) -> ([f64; 3], f64, f64) {
    let (mut sum, mut n) = ([0.0f64; 3], 0usize);
    let (mut var, mut noise, mut nn) = (0.0, 0.0, 0usize);
    for pad in pads {
        let mut quiet = vec![true; pad.reference.data.len() / 3];
        for c in &pad.change {
            for (q, m) in quiet.iter_mut().zip(imprint_mask(c, width)) {
                *q &= !m;
            }
        }
        let px: Vec<[f64; 3]> = pad
            .reference
            .data
            .chunks_exact(3)
            .map(|p| [0, 1, 2].map(|c| f64::from(p[c])))
            .collect();
        let mean: [f64; 3] = [0, 1, 2].map(|c| {
            let (s, k) = px
                .iter()
                .zip(&quiet)
                .filter(|(_, &q)| q)
                .fold((0.0, 0usize), |(s, k), (p, _)| (s + p[c], k + 1));
            s / k.max(1) as f64
        });
        for (p, &q) in px.iter().zip(&quiet) {
            if q {
                for c in 0..3 {
                    sum[c] += p[c];
                    var += (p[c] - mean[c]).powi(2);
                }
                n += 1;
            }
        }
        for w in pad.change.windows(2) {
            for ((a, b), &q) in w[0].iter().zip(&w[1]).zip(&quiet) {
                if q {
                    for c in 0..3 {
                        noise += f64::from(a[c] - b[c]).powi(2) / 2.0;
                        nn += 1;
                    }
                }
            }
        }
    }
    let n3 = (3 * n).max(1) as f64;
    let noise_sigma = (noise / nn.max(1) as f64).sqrt();
    let total = (var / n3).sqrt();
    (
        sum.map(|s| s / n.max(1) as f64),
        (total * total - noise_sigma * noise_sigma).max(0.0).sqrt(),
        noise_sigma,
    )
}

fn mean_sd(values: &[f64]) -> (f64, f64) {
    let n = values.len().max(1) as f64;
    let m = values.iter().sum::<f64>() / n;
    let v = values.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    (m, v.sqrt())
}

fn optics_norm(s: &Shading) -> f64 {
    match s {
        Shading::Response(r) => r
            .coefficients
            .iter()
            .flat_map(|c| c[..2].iter())
            .map(|v| v * v)
            .sum::<f64>()
            .sqrt(),
        Shading::Lambert => 0.0,
    }
}

fn spread(converged: &[&FitResult]) -> CalibrationSpread {
    let sd = |f: &dyn Fn(&FitResult) -> f64| {
        mean_sd(&converged.iter().map(|r| f(r)).collect::<Vec<_>>()).1
    };
    let gain_sd = (0..converged.first().map_or(0, |r| r.optics.len()))
        .map(|k| {
            let (m, s) = mean_sd(
                &converged
                    .iter()
                    .map(|r| optics_norm(&r.optics[k].1))
                    .collect::<Vec<_>>(),
            );
            s / m.max(1e-9)
        })
        .fold(0.0, f64::max);
    CalibrationSpread {
        restarts: converged.len(),
        pitch_mm: sd(&|r| r.thread.pitch_mm),
        crest_fraction: sd(&|r| r.thread.crest_fraction),
        radius_mm: sd(&|r| r.thread.radius_mm),
        depth_mm: sd(&|r| r.thread.depth_mm),
        spread_scale: sd(&|r| r.gel.spread_scale),
        closure_gain: sd(&|r| r.gel.closure_gain),
        optics_gain: gain_sd,
    }
}

/// Scores one pad under a sensor and pose; returns the score and the
/// model's changes (for the figure).
#[allow(clippy::too_many_arguments)]
fn score(
    pad: &RealPad,
    thread: &ThreadGeometry,
    pose: &PadPose,
    gel: &GelFit,
    sensor: &SensorParams,
    shading: &Shading,
    label: &str,
) -> (PadScore, Vec<Vec<[f64; 3]>>) {
    let model = model_changes(pad, thread, pose, gel, sensor, shading);
    let fit = pad.error_of(&model, *shading);
    let w = sensor.width as usize;
    let ssims: Vec<f64> = (0..pad.frames.len())
        .filter_map(|k| {
            let real = real_change(pad, k);
            masked_ssim(&real, &model[k], &imprint_mask(&pad.change[k], w), w)
        })
        .collect();
    let points = checked_points(pad)
        .into_iter()
        .map(|k| {
            let (ra, rs) = imprint_stats(&real_change(pad, k));
            let (ma, ms) = imprint_stats(&model[k]);
            (pad.frames[k], ra, rs, ma, ms)
        })
        .collect();
    (
        PadScore {
            trial: pad.trial.clone(),
            side: pad.side.clone(),
            sensor: label.into(),
            rms_levels: fit.rms(),
            closure_gain: gel.closure_gain,
            advance_end_best_mm: [2, 1].map(|i| {
                let n = pad.start_best_end[i];
                pad.frames
                    .iter()
                    .position(|&f| f == n)
                    .map_or(f64::NAN, |k| super::advance(gel, pose, pad.widths_mm[k]))
            }),
            imprint_ssim: mean_sd(&ssims).0,
            points,
        },
        model,
    )
}

/// Indices of the used frames nearest a quarter of the way to the best
/// frame, the best frame, and three quarters of the way from it to the end.
fn checked_points(pad: &RealPad) -> Vec<usize> {
    let [start, best, end] = pad.start_best_end.map(f64::from);
    [
        start + 0.25 * (best - start),
        best,
        best + 0.75 * (end - best),
    ]
    .iter()
    .map(|&target| {
        pad.frames
            .iter()
            .enumerate()
            .min_by(|a, b| {
                (f64::from(*a.1) - target)
                    .abs()
                    .total_cmp(&(f64::from(*b.1) - target).abs())
            })
            .map_or(0, |(i, _)| i)
    })
    .collect()
}

/// Runs the fit and the validation. `progress(done, total)` after each
/// restart and registration.
pub fn run(
    config: &FitConfig,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<(FitReport, figure::Figure), CalibrationError> {
    let sensor = SensorParams {
        width: config.resolution.0,
        height: config.resolution.1,
        ..SensorParams::default()
    };
    let fit_pads = load_trial(&config.sample, &config.fit_trial, &sensor, config.stride)?;
    let val_pads = load_trial(
        &config.sample,
        &config.validate_trial,
        &sensor,
        config.stride,
    )?;
    let total = config.restarts + 2 * val_pads.len() + fit_pads.len();
    let done = std::sync::atomic::AtomicUsize::new(0);
    let tick = || {
        let d = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
        progress(d, total);
    };
    let t0 = std::time::Instant::now();
    let problem = FitProblem {
        pads: &fit_pads,
        sensor,
        evaluations: config.evaluations,
    };
    let results = problem.restarts(config.restarts, config.seed, config.threads, &tick);
    let fit_seconds = t0.elapsed().as_secs_f64();
    let best = results
        .first()
        .ok_or_else(|| CalibrationError::Data("no restarts ran".into()))?;
    let converged: Vec<&FitResult> = results
        .iter()
        .filter(|r| r.cost <= 1.10 * best.cost)
        .collect();
    let (background, residual_sigma, noise_sigma) =
        background_stats(&fit_pads, sensor.width as usize);
    let calibration = SensorCalibration {
        fitted_on: config.fit_trial.clone(),
        resolution: [sensor.width, sensor.height],
        thread: best.thread,
        gel: best.gel,
        gel_modulus_mpa: None,
        pads: best
            .optics
            .iter()
            .zip(&best.poses)
            .zip(&best.rms)
            .filter_map(|(((side, shading), (_, pose)), (_, rms))| match shading {
                Shading::Response(r) => Some(PadCalibration {
                    side: side.clone(),
                    response: *r,
                    pose: *pose,
                    rms_levels: *rms,
                }),
                Shading::Lambert => None,
            })
            .collect(),
        background,
        residual_sigma,
        noise_sigma,
        spread: spread(&converged),
    };

    // The original sensor: Lambert optics, the library's thread, the
    // default gel, registered by pose like the calibrated one.
    let original = (
        ThreadGeometry::library(),
        GelFit::library(),
        Shading::Lambert,
    );
    let mut scores = Vec::new();
    let mut figure_rows: Vec<Vec<phytac_image::RgbImage>> = Vec::new();
    let mut figure_frames = Vec::new();
    for (pads, fitted) in [(&fit_pads, true), (&val_pads, false)] {
        let mut columns: Vec<Vec<Vec<phytac_image::RgbImage>>> = Vec::new();
        for (k, pad) in pads.iter().enumerate() {
            let cal = calibration
                .pad(&pad.side)
                .ok_or_else(|| CalibrationError::Data(format!("no calibrated pad {}", pad.side)))?;
            let cal_shading = Shading::Response(cal.response);
            let (cal_pose, cal_gel) = if fitted {
                (cal.pose, calibration.gel)
            } else {
                let (pose, gel, _) = register_pad(
                    pad,
                    &calibration.thread,
                    &calibration.gel,
                    &sensor,
                    &cal_shading,
                    config.register_starts,
                    config.evaluations,
                    config.seed + 100 + k as u64,
                    config.threads,
                );
                tick();
                (pose, gel)
            };
            let (orig_pose, orig_gel, _) = register_pad(
                pad,
                &original.0,
                &original.1,
                &sensor,
                &original.2,
                config.register_starts,
                config.evaluations,
                config.seed + 200 + k as u64,
                config.threads,
            );
            tick();
            let (cal_score, cal_model) = score(
                pad,
                &calibration.thread,
                &cal_pose,
                &cal_gel,
                &sensor,
                &cal_shading,
                "calibrated",
            );
            let (orig_score, orig_model) = score(
                pad,
                &original.0,
                &orig_pose,
                &orig_gel,
                &sensor,
                &original.2,
                "original",
            );
            scores.push(cal_score);
            scores.push(orig_score);
            // The floor: a model of no change at all.
            let none = vec![vec![[0.0; 3]; pad.change[0].len()]; pad.frames.len()];
            let w = sensor.width as usize;
            let none_ssim: Vec<f64> = (0..pad.frames.len())
                .filter_map(|k| {
                    masked_ssim(
                        &real_change(pad, k),
                        &none[k],
                        &imprint_mask(&pad.change[k], w),
                        w,
                    )
                })
                .collect();
            scores.push(PadScore {
                trial: pad.trial.clone(),
                side: pad.side.clone(),
                sensor: "no change".into(),
                rms_levels: pad.change_rms(),
                closure_gain: f64::NAN,
                advance_end_best_mm: [f64::NAN; 2],
                imprint_ssim: mean_sd(&none_ssim).0,
                points: Vec::new(),
            });
            if !fitted {
                let mut col = Vec::new();
                for k in checked_points(pad) {
                    figure_frames.push((pad.side.clone(), pad.frames[k]));
                    col.push(vec![
                        figure::with_change(&pad.reference, &real_change(pad, k)),
                        figure::with_change(&pad.reference, &cal_model[k]),
                        figure::with_change(&pad.reference, &orig_model[k]),
                    ]);
                }
                columns.push(col);
            }
        }
        // One row per checked point: each pad's real, calibrated, original.
        for point in 0..columns.first().map_or(0, Vec::len) {
            figure_rows.push(
                columns
                    .iter()
                    .flat_map(|c| c[point].iter().cloned())
                    .collect(),
            );
        }
    }
    // The stiffness from each calibrated pad's slip frame; the best
    // frames' force through the resulting gel.
    let mut stiffness = Vec::new();
    for sc in scores.iter().filter(|s| s.sensor == "calibrated") {
        let [at_slip, at_best] = sc.advance_end_best_mm;
        if !(at_slip.is_finite() && at_best.is_finite() && at_slip > 0.0) {
            continue;
        }
        let modulus =
            super::stiffness::implied_modulus(at_slip, calibration.thread.pitch_mm, &sensor)?;
        stiffness.push(StiffnessReading {
            trial: sc.trial.clone(),
            side: sc.side.clone(),
            advance_at_slip_mm: at_slip,
            implied_modulus_mpa: modulus,
            advance_at_best_mm: at_best,
            best_force_ratio: f64::NAN,
        });
    }
    let fitted: Vec<f64> = stiffness
        .iter()
        .filter(|s| s.trial == config.fit_trial)
        .map(|s| s.implied_modulus_mpa)
        .collect();
    // Ship a modulus only where the fitted trial's pads agree on it within
    // a factor of 1.5: the advance at the slip frame is a small difference
    // of widths, and where the pads disagree it fixes nothing.
    let mut calibration = calibration;
    let (lo, hi) = fitted.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), &v| {
        (lo.min(v), hi.max(v))
    });
    if !fitted.is_empty() && hi <= 1.5 * lo {
        calibration.gel_modulus_mpa = Some(mean_sd(&fitted).0);
    }
    let modulus = calibration
        .gel_modulus_mpa
        .unwrap_or(SensorParams::default().gel_modulus);
    let (contact, f_slip) =
        super::stiffness::screw_contact(modulus, calibration.thread.pitch_mm, &sensor)?;
    for s in &mut stiffness {
        s.best_force_ratio =
            super::stiffness::force_at_advance(&contact, s.advance_at_best_mm) / f_slip;
    }
    let report = FitReport {
        stiffness,
        calibration,
        restart_costs: results.iter().map(|r| r.cost).collect(),
        zero_rms: fit_pads
            .iter()
            .map(|p| (p.side.clone(), p.change_rms()))
            .collect(),
        scores,
        fit_seconds,
    };
    Ok((
        report,
        figure::Figure {
            rows: figure_rows,
            frames: figure_frames,
        },
    ))
}

impl FitReport {
    /// The report as Markdown.
    pub fn markdown(&self, config: &FitConfig) -> String {
        let c = &self.calibration;
        let s = &c.spread;
        let mut m = String::new();
        let _ = writeln!(
            m,
            "# Sensor fit\n\nFitted on `{}` (both pads, every {}th frame from start to end, the best and the end frame, at {} × {}); validated on `{}`, never fitted. {} starts of {} evaluations, seed {}, {:.0} s. Written by\n\n    cargo run --release -p phytac-client -- fit-sensor --restarts {} --evaluations {} --stride {} --out docs --calibration-out client/src/calibrate/sensor_calibration.json\n",
            config.fit_trial, config.stride, c.resolution[0], c.resolution[1], config.validate_trial,
            config.restarts, config.evaluations, config.seed, self.fit_seconds,
            config.restarts, config.evaluations, config.stride
        );
        let _ = writeln!(
            m,
            "## Fitted values (± one sd over the {} restarts within 10 % of the best cost)\n",
            s.restarts
        );
        let _ = writeln!(
            m,
            "| value | fitted | ± | original sensor |\n|---|---|---|---|"
        );
        let lib = ThreadGeometry::library();
        for (name, v, sd, orig) in [
            (
                "thread pitch, mm",
                c.thread.pitch_mm,
                s.pitch_mm,
                lib.pitch_mm,
            ),
            (
                "crest, share of pitch",
                c.thread.crest_fraction,
                s.crest_fraction,
                lib.crest_fraction,
            ),
            (
                "crest radius, mm",
                c.thread.radius_mm,
                s.radius_mm,
                lib.radius_mm,
            ),
            (
                "thread depth, mm",
                c.thread.depth_mm,
                s.depth_mm,
                lib.depth_mm,
            ),
            (
                "gel spread (× 0.8/0.4/0.2 mm)",
                c.gel.spread_scale,
                s.spread_scale,
                1.0,
            ),
            ("closure gain κ", c.gel.closure_gain, s.closure_gain, 1.0),
            ("optics gain (relative)", 1.0, s.optics_gain, f64::NAN),
        ] {
            let _ = writeln!(m, "| {name} | {v:.3} | {sd:.3} | {orig:.2} |");
        }
        let _ = writeln!(
            m,
            "| background (R, G, B) | {:.1}, {:.1}, {:.1} | | 108, 110, 111 |\n| residual σ, levels | {:.2} | | 4.0 |\n| noise σ, levels | {:.2} | | 0.6 |\n",
            c.background[0], c.background[1], c.background[2], c.residual_sigma, c.noise_sigma
        );
        let _ = writeln!(m, "Optics per pad, levels per unit slope / slope² / mm (`ΔI = a·g_x + b·g_y + q·|g|² + k·h`):\n\n| pad | channel | a | b | q | k |\n|---|---|---|---|---|---|");
        for p in &c.pads {
            for (ch, co) in ["R", "G", "B"].iter().zip(&p.response.coefficients) {
                let _ = writeln!(
                    m,
                    "| {} | {ch} | {:.1} | {:.1} | {:.1} | {:.1} |",
                    p.side, co[0], co[1], co[2], co[3]
                );
            }
        }
        let _ = writeln!(m, "\nRestart costs (RMS levels, both pads): {}; the change itself (a model that predicts none): {}.\n",
            self.restart_costs.iter().map(|c| format!("{c:.2}")).collect::<Vec<_>>().join(", "),
            self.zero_rms.iter().map(|(s, r)| format!("{s} {r:.2}")).collect::<Vec<_>>().join(", "));
        let _ = writeln!(m, "## The gel's stiffness and the labels' force\n\nThe end frame of a real trial is where the screw slips as the gripper opens: grip force F_slip. The modulus is the one at which the simulated Screw1 (μ {:.2}, {:.1} g, the fitted pitch) reaches the real gel's advance there at F_slip; the best frame's advance then reads as a force through that gel.\n\n| trial | pad | advance at slip, mm | implied modulus, MPa | advance at best, mm | best frame's force |\n|---|---|---|---|---|---|", 0.5, 16.7);
        for st in &self.stiffness {
            let _ = writeln!(
                m,
                "| {} | {} | {:.3} | {:.3} | {:.3} | {:.1}·F_slip |",
                st.trial,
                st.side,
                st.advance_at_slip_mm,
                st.implied_modulus_mpa,
                st.advance_at_best_mm,
                st.best_force_ratio
            );
        }
        let _ = writeln!(m, "\nShipped modulus: {} (the original sensor's is 0.15 MPa; a fitted one ships only when the fitted trial's pads agree within a factor of 1.5).\n", c.gel_modulus_mpa.map_or("none, the pads disagree: the sensor keeps its default".to_string(), |v| format!("{v:.3} MPa, the mean over the fitted trial's pads")));
        let _ = writeln!(m, "## Against the real frames\n\nRMS: the change from the trial's first frame, levels (lower is better). SSIM: the imprint region's (pixels changed by more than 10 levels, grown by one), mean over the used frames. The original sensor (Lambert, the library's thread, the default gel) is registered by pose the same way as the calibrated one on both trials.\n\n| trial | pad | sensor | κ | RMS | imprint SSIM | area real / sim, px (¼, best, ¾) | strength real / sim (¼, best, ¾) |\n|---|---|---|---|---|---|---|---|");
        for sc in &self.scores {
            let areas = sc
                .points
                .iter()
                .map(|p| format!("{}/{}", p.1, p.3))
                .collect::<Vec<_>>()
                .join(", ");
            let strengths = sc
                .points
                .iter()
                .map(|p| format!("{:.0}/{:.0}", p.2, p.4))
                .collect::<Vec<_>>()
                .join(", ");
            let _ = writeln!(
                m,
                "| {} | {} | {} | {:.2} | {:.2} | {:.3} | {areas} | {strengths} |",
                sc.trial, sc.side, sc.sensor, sc.closure_gain, sc.rms_levels, sc.imprint_ssim
            );
        }
        m
    }
}

/// Writes `sensor_fit.md`, `sensor_fit.json` (the report) and
/// `sensor_fit.png` (the figure) under `out`; returns the paths.
pub fn write(
    out: &Path,
    config: &FitConfig,
    report: &FitReport,
    fig: &figure::Figure,
) -> Result<Vec<PathBuf>, CalibrationError> {
    let io = |p: &Path, e: std::io::Error| CalibrationError::Data(format!("{}: {e}", p.display()));
    std::fs::create_dir_all(out).map_err(|e| io(out, e))?;
    let md = out.join("sensor_fit.md");
    let mut text = report.markdown(config);
    let _ = writeln!(
        text,
        "\n![held-out trial: real (left of each triple), calibrated, original sensor; rows ¼ of the way to the best frame, the best, ¾ of the way to the end](sensor_fit.png)\n\nFrames in the figure: {}.",
        fig.frames.iter().map(|(s, n)| format!("{s} {n}")).collect::<Vec<_>>().join(", ")
    );
    std::fs::write(&md, text).map_err(|e| io(&md, e))?;
    let json = out.join("sensor_fit.json");
    let body =
        serde_json::to_string_pretty(report).map_err(|e| CalibrationError::File(e.to_string()))?;
    std::fs::write(&json, body).map_err(|e| io(&json, e))?;
    let png = out.join("sensor_fit.png");
    let img = figure::grid(&fig.rows, 2, 6)
        .and_then(|g| g.to_png())
        .map_err(|e| CalibrationError::File(e.to_string()))?;
    std::fs::write(&png, img).map_err(|e| io(&png, e))?;
    Ok(vec![md, json, png])
}

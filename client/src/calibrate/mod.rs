//! Calibrating the simulated sensor to a real one: the gel's spread, the
//! optics, and the real Screw1's thread, fitted to real frames along their
//! own gripper log (`phytac-client fit-sensor`; docs/simulator.md, "The
//! calibrated sensor").
//!
//! The model of a real frame: the screw's gap field on the pad
//! ([`screw::gap`]) pressed by `δ = κ·max(0, w_c − fb)/2` past first
//! contact (`fb` the logged gripper width, `w_c` the width at first contact,
//! κ the share of the closure that reaches the gel), the gel's relaxation
//! ([`gel_features`]), and the optics ([`Shading`]). It is compared with
//! the real frame's change from the trial's first frame, so the sensor's
//! own background and residual cancel. The optics enter linearly
//! ([`OpticalResponse`]) and are solved by least squares for every trial
//! of the nonlinear parameters (variable projection); those are searched
//! by Nelder–Mead from random starts ([`optim`]).

pub mod figure;
pub mod fit;
pub mod metrics;
pub mod optim;
pub mod report;
pub mod screw;
pub mod shipped;
pub mod stiffness;

use std::path::Path;

use nalgebra::{Matrix4, Vector4};
use phytac_dataset::Dataset;
use phytac_image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::sim::sensor::{gel_features, shade, OpticalResponse, SensorParams, Shading};
use screw::{PadPose, ThreadGeometry};

/// Errors of the sensor fit.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    /// The real data could not be read.
    #[error("real sample: {0}")]
    Data(String),
    /// A frame could not be decoded.
    #[error("{path}: {reason}")]
    Frame {
        /// The file.
        path: String,
        /// What went wrong.
        reason: String,
    },
    /// The shipped calibration file is malformed.
    #[error("calibration file: {0}")]
    File(String),
}

/// The gel's parameters the images can identify.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GelFit {
    /// Multiplier on the default relaxation lengths (0.8, 0.4, 0.2 mm).
    pub spread_scale: f64,
    /// κ: the share of the logged closure (per pad, half the change of
    /// gripper width) that indents the gel. Below 1 where the fingers,
    /// the gripper's transmission or the object take part of it.
    pub closure_gain: f64,
}

impl GelFit {
    /// The simulator's gel before the fit: default spread, all of the
    /// closure into the gel.
    pub fn library() -> Self {
        Self {
            spread_scale: 1.0,
            closure_gain: 1.0,
        }
    }

    /// `sensor` with this gel's relaxation lengths.
    pub fn apply(&self, sensor: &SensorParams) -> SensorParams {
        let base = SensorParams::default().spread_sigmas;
        SensorParams {
            spread_sigmas: base.map(|s| s * self.spread_scale),
            ..*sensor
        }
    }
}

/// One real pad's frames, ready for the fit: each frame's change from the
/// trial's first frame, at the fit's resolution.
#[derive(Debug, Clone)]
pub struct RealPad {
    /// `Category/Object/trial`.
    pub trial: String,
    /// "L" or "R".
    pub side: String,
    /// Frame numbers used.
    pub frames: Vec<u32>,
    /// Gripper width at each used frame, mm.
    pub widths_mm: Vec<f64>,
    /// Gripper width at the reference (first) frame, mm.
    pub reference_width_mm: f64,
    /// Per used frame, per pixel: the change in levels (R, G, B) from the
    /// reference frame.
    pub change: Vec<Vec<[f32; 3]>>,
    /// Per used frame, per pixel: whether any channel is clipped (0 or
    /// 255) in the frame or its reference; those pixels carry no slope.
    pub clipped: Vec<Vec<bool>>,
    /// The reference frame, as 8-bit RGB at the fit's resolution.
    pub reference: RgbImage,
    /// The trial's start, best and end frame.
    pub start_best_end: [u32; 3],
}

impl RealPad {
    /// How well `model` (a change per used frame and pixel, levels, as
    /// [`model_changes`] gives) fits this pad's frames under `shading`.
    pub fn error_of(&self, model: &[Vec<[f64; 3]>], shading: Shading) -> PadFit {
        let mut sse = 0.0;
        let mut samples = 0usize;
        for ((m, y), clipped) in model.iter().zip(&self.change).zip(&self.clipped) {
            for ((m, y), &clip) in m.iter().zip(y).zip(clipped) {
                if clip {
                    continue;
                }
                for c in 0..3 {
                    let e = m[c] - f64::from(y[c]);
                    sse += e * e;
                }
                samples += 3;
            }
        }
        PadFit {
            sse,
            samples,
            shading,
        }
    }

    /// RMS of the change itself over the unclipped pixels, levels: the
    /// error of a model that predicts no change.
    pub fn change_rms(&self) -> f64 {
        let (mut s, mut n) = (0.0, 0usize);
        for (c, clip) in self.change.iter().zip(&self.clipped) {
            for (p, &k) in c.iter().zip(clip) {
                if !k {
                    s += p.iter().map(|v| f64::from(*v).powi(2)).sum::<f64>();
                    n += 3;
                }
            }
        }
        (s / n.max(1) as f64).sqrt()
    }

    /// A pad from decoded frames: `reference` (the trial's first frame, at
    /// gripper width `reference_width_mm`) and `(frame number, gripper
    /// width, image)` per used frame, all at one resolution.
    pub fn from_frames(
        trial: &str,
        side: &str,
        reference: RgbImage,
        reference_width_mm: f64,
        frames: Vec<(u32, f64, RgbImage)>,
        start_best_end: [u32; 3],
    ) -> Self {
        let mut pad = RealPad {
            trial: trial.to_string(),
            side: side.to_string(),
            frames: Vec::new(),
            widths_mm: Vec::new(),
            reference_width_mm,
            change: Vec::new(),
            clipped: Vec::new(),
            reference,
            start_best_end,
        };
        for (n, width, img) in frames {
            let mut change = Vec::with_capacity(img.data.len() / 3);
            let mut clipped = Vec::with_capacity(img.data.len() / 3);
            for (p, r) in img
                .data
                .chunks_exact(3)
                .zip(pad.reference.data.chunks_exact(3))
            {
                change.push([0, 1, 2].map(|c| f32::from(p[c]) - f32::from(r[c])));
                clipped.push(p.iter().chain(r).any(|&v| v == 0 || v == 255));
            }
            pad.frames.push(n);
            pad.widths_mm.push(width);
            pad.change.push(change);
            pad.clipped.push(clipped);
        }
        pad
    }
}

fn decode(path: &Path, sensor: &SensorParams) -> Result<RgbImage, CalibrationError> {
    let err = |reason: String| CalibrationError::Frame {
        path: path.display().to_string(),
        reason,
    };
    let bytes = std::fs::read(path).map_err(|e| err(e.to_string()))?;
    let img = RgbImage::from_png(&bytes, 1 << 24).map_err(|e| err(e.to_string()))?;
    img.resize(sensor.width, sensor.height)
        .map_err(|e| err(e.to_string()))
}

/// Reads both pads of one real trial (`Category/Object/trial`) at the
/// sensor's resolution: every `stride`-th frame from the pad's start to
/// its end, the best frame and the end frame. Costs one PNG decode and resize a frame.
pub fn load_trial(
    sample: &Path,
    trial_id: &str,
    sensor: &SensorParams,
    stride: u32,
) -> Result<Vec<RealPad>, CalibrationError> {
    let data = Dataset::open(sample).map_err(|e| CalibrationError::Data(e.to_string()))?;
    let trial = data
        .trials
        .iter()
        .find(|t| t.id() == trial_id)
        .ok_or_else(|| {
            CalibrationError::Data(format!("no trial {trial_id} in {}", sample.display()))
        })?;
    let width_at = |n: u32| {
        (n as usize)
            .checked_sub(1)
            .and_then(|i| trial.log.get(i))
            .map(|r| r.feedback_mm)
            .ok_or_else(|| CalibrationError::Data(format!("{trial_id}: no log row for frame {n}")))
    };
    let mut pads = Vec::new();
    for finger in &trial.fingers {
        let first = *finger.frames.first().ok_or_else(|| {
            CalibrationError::Data(format!("{trial_id}/{}: no frames", finger.side))
        })?;
        let reference = decode(&finger.frame_path(first), sensor)?;
        let mut frames: Vec<u32> = finger
            .frames
            .iter()
            .copied()
            .filter(|&n| {
                n >= finger.start && n <= finger.end && (n - finger.start) % stride.max(1) == 0
            })
            .collect();
        for n in [finger.best, finger.end] {
            if !frames.contains(&n) && finger.frames.contains(&n) {
                frames.push(n);
            }
        }
        frames.sort_unstable();
        let mut images = Vec::with_capacity(frames.len());
        for n in frames {
            images.push((n, width_at(n)?, decode(&finger.frame_path(n), sensor)?));
        }
        let pad = RealPad::from_frames(
            trial_id,
            &finger.side,
            reference,
            width_at(first)?,
            images,
            [finger.start, finger.best, finger.end],
        );
        pads.push(pad);
    }
    Ok(pads)
}

/// The optics in a fit: solved for, or given.
#[derive(Debug, Clone, Copy)]
pub enum Optics {
    /// Least squares for the [`OpticalResponse`] that fits best.
    Solve,
    /// A fixed model (a fitted response, or the original Lambert sensor).
    Given(Shading),
}

/// How well one pad's model fits its frames.
#[derive(Debug, Clone)]
pub struct PadFit {
    /// Sum of squared level errors over the unclipped pixels and channels.
    pub sse: f64,
    /// Pixel-channel samples summed.
    pub samples: usize,
    /// The optics used (the solved one under [`Optics::Solve`]).
    pub shading: Shading,
}

impl PadFit {
    /// RMS error in 8-bit levels.
    pub fn rms(&self) -> f64 {
        (self.sse / self.samples.max(1) as f64).sqrt()
    }
}

/// The gel's advance past first contact at gripper width `width`, mm.
pub fn advance(gel: &GelFit, pose: &PadPose, width: f64) -> f64 {
    gel.closure_gain * (pose.contact_width_mm - width).max(0.0) / 2.0
}

/// Each used frame's model features less the reference's: what the optics
/// turn into the change from the first frame.
fn feature_changes(
    pad: &RealPad,
    thread: &ThreadGeometry,
    pose: &PadPose,
    gel: &GelFit,
    sensor: &SensorParams,
) -> Vec<Vec<[f64; 4]>> {
    let sensor = gel.apply(sensor);
    let gap = screw::gap(thread, pose, &sensor);
    let feats = |width: f64| -> Vec<[f64; 4]> {
        let ind = screw::indentation(&gap, advance(gel, pose, width));
        gel_features(&sensor, &ind)
            .iter()
            .map(|f| f.as_array())
            .collect()
    };
    let reference = feats(pad.reference_width_mm);
    pad.widths_mm
        .iter()
        .map(|&w| {
            feats(w)
                .iter()
                .zip(&reference)
                .map(|(a, b)| [0, 1, 2, 3].map(|k| a[k] - b[k]))
                .collect()
        })
        .collect()
}

/// The model's change from the first frame for each used frame of `pad`,
/// in levels, under a given shading.
pub fn model_changes(
    pad: &RealPad,
    thread: &ThreadGeometry,
    pose: &PadPose,
    gel: &GelFit,
    sensor: &SensorParams,
    shading: &Shading,
) -> Vec<Vec<[f64; 3]>> {
    let sensor = SensorParams {
        shading: *shading,
        ..gel.apply(sensor)
    };
    let gap = screw::gap(thread, pose, &sensor);
    let shaded = |width: f64| {
        let ind = screw::indentation(&gap, advance(gel, pose, width));
        shade(&sensor, &gel_features(&sensor, &ind))
    };
    let reference = shaded(pad.reference_width_mm);
    pad.widths_mm
        .iter()
        .map(|&w| {
            shaded(w)
                .iter()
                .zip(&reference)
                .map(|(a, b)| [0, 1, 2].map(|c| a[c] - b[c]))
                .collect()
        })
        .collect()
}

/// Fits one pad: its error under `optics`, and the optics solved for.
/// Costs one gap field and `frames + 1` gel relaxations, a few ms at
/// 100 × 175.
pub fn fit_pad(
    pad: &RealPad,
    thread: &ThreadGeometry,
    pose: &PadPose,
    gel: &GelFit,
    sensor: &SensorParams,
    optics: &Optics,
) -> PadFit {
    match optics {
        Optics::Given(shading) => {
            let model = model_changes(pad, thread, pose, gel, sensor, shading);
            pad.error_of(&model, *shading)
        }
        Optics::Solve => {
            let feats = feature_changes(pad, thread, pose, gel, sensor);
            let mut a = Matrix4::<f64>::zeros();
            let mut b = [Vector4::<f64>::zeros(); 3];
            let mut yy = 0.0;
            let mut samples = 0usize;
            for ((f, y), clipped) in feats.iter().zip(&pad.change).zip(&pad.clipped) {
                for ((f, y), &clip) in f.iter().zip(y).zip(clipped) {
                    if clip {
                        continue;
                    }
                    let v = Vector4::from(*f);
                    a += v * v.transpose();
                    for c in 0..3 {
                        let yc = f64::from(y[c]);
                        b[c] += v * yc;
                        yy += yc * yc;
                    }
                    samples += 3;
                }
            }
            // A small ridge keeps the solve defined when a feature is
            // absent (no contact yet); 1e-6 of the trace is far below
            // anything the data determine.
            let ridge = 1e-6 * a.trace().max(1e-12);
            let a_reg = a + Matrix4::identity() * ridge;
            let mut coefficients = [[0.0; 4]; 3];
            let mut sse = yy;
            if let Some(chol) = a_reg.cholesky() {
                for c in 0..3 {
                    let x = chol.solve(&b[c]);
                    sse -= 2.0 * x.dot(&b[c]) - (x.transpose() * a * x)[0];
                    coefficients[c] = [x[0], x[1], x[2], x[3]];
                }
            }
            PadFit {
                sse: sse.max(0.0),
                samples,
                shading: Shading::Response(OpticalResponse { coefficients }),
            }
        }
    }
}

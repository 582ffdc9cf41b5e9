//! The real sample's screw as its pads see it: a threaded cylinder lying on
//! the pad, in pad coordinates, so that its imprint can be rendered along a
//! real gripper log and compared with the real frames.

use serde::{Deserialize, Serialize};

use crate::sim::sensor::SensorParams;

/// The thread, the same on both pads.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ThreadGeometry {
    /// Thread pitch along the axis, mm.
    pub pitch_mm: f64,
    /// Flat crest as a share of the pitch (the root is 20 % of it, the
    /// flanks the rest).
    pub crest_fraction: f64,
    /// Outer (crest) radius, mm.
    pub radius_mm: f64,
    /// Thread depth, crest to root, mm.
    pub depth_mm: f64,
}

impl ThreadGeometry {
    /// The simulator's library Screw1 before the fit: pitch 4 mm, depth
    /// 1.2 mm, radius 9 mm, 30 % flat crests.
    pub fn library() -> Self {
        Self {
            pitch_mm: 4.0,
            crest_fraction: 0.3,
            radius_mm: 9.0,
            depth_mm: 1.2,
        }
    }
}

/// Where the screw lies on one pad in one trial.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PadPose {
    /// Direction of the axis in the pad plane, degrees from pad +x
    /// towards +y.
    pub angle_deg: f64,
    /// Signed distance of the axis from the pad centre, mm.
    pub offset_mm: f64,
    /// Phase of the thread along the axis, in pitches.
    pub phase: f64,
    /// Position along the axis past which the screw is a plain shank at
    /// the crest radius, mm from the pad centre.
    pub shank_mm: f64,
    /// Slope of the axis out of the pad plane, mm per mm along it (the
    /// screw is not quite parallel to the pad).
    pub tilt: f64,
    /// Angle of the crests away from perpendicular to the axis, degrees:
    /// the helix's lead as the pad sees it.
    pub skew_deg: f64,
    /// Gripper width (`fb_mm`) at first contact on this pad, mm.
    pub contact_width_mm: f64,
}

/// The thread's radial profile over one period: 0 on the flat crest,
/// 1 on the flat root (20 % of the period), straight flanks between.
fn profile(phase: f64, crest: f64) -> f64 {
    let t = phase - phase.floor();
    let q = 2.0 * t.min(1.0 - t);
    let flank = (0.8 - crest).max(1e-3);
    ((q - crest) / flank).clamp(0.0, 1.0)
}

/// The screw's distance from the pad plane per pixel, mm, shifted so that
/// its nearest point is at 0 (first contact); +∞ where the pad sees no
/// surface.
pub fn gap(thread: &ThreadGeometry, pose: &PadPose, sensor: &SensorParams) -> Vec<f64> {
    let (sin, cos) = pose.angle_deg.to_radians().sin_cos();
    let skew = pose.skew_deg.to_radians().tan();
    let r_out = thread.radius_mm;
    let mut out = Vec::with_capacity(sensor.width as usize * sensor.height as usize);
    for row in 0..sensor.height {
        for col in 0..sensor.width {
            let (x, y) = sensor.pixel_center(col, row);
            let along = x * cos + y * sin;
            let across = -x * sin + y * cos - pose.offset_mm;
            let rho = if along > pose.shank_mm {
                r_out
            } else {
                let phase = (along + across * skew) / thread.pitch_mm - pose.phase;
                r_out - thread.depth_mm * profile(phase, thread.crest_fraction)
            };
            let d = if across.abs() < rho {
                r_out - (rho * rho - across * across).sqrt() + pose.tilt * along
            } else {
                f64::INFINITY
            };
            out.push(d);
        }
    }
    let nearest = out.iter().copied().fold(f64::INFINITY, f64::min);
    if nearest.is_finite() {
        for d in &mut out {
            *d -= nearest;
        }
    }
    out
}

/// The gel's indentation at advance δ (mm past first contact) over a gap
/// field: `max(0, δ − gap)` (a rigid screw: the gel takes all of it).
pub fn indentation(gap: &[f64], delta: f64) -> Vec<f64> {
    gap.iter().map(|&g| (delta - g).max(0.0)).collect()
}

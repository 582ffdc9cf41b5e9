//! `truth.json`: the simulator's ground truth beside each simulated trial.
//!
//! One type for the writer (the simulator) and every reader (E_p training,
//! identification, the friction-blind bound), so the schema is stated once.
//! Fields added after the first data sets were written carry
//! `#[serde(default)]`, so older data sets still read.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::DatasetError;

/// File name of the truth beside a trial's `gripper_log.csv`.
pub const TRUTH_FILE: &str = "truth.json";

/// A grasp pose in the object's frame.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TruthGrasp {
    /// Grasp centre, mm.
    pub center_mm: [f64; 3],
    /// Unit closing axis (left finger to right finger).
    pub closing_axis: [f64; 3],
    /// Unit approach axis.
    pub approach_axis: [f64; 3],
    /// Opening of the fingers at the planned pose, mm.
    pub opening_mm: f64,
}

/// The trial's outcome (SuG, StG, FOSG).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct TruthOutcome {
    /// Lifted without falling (SuG).
    pub success: bool,
    /// Lifted with no slip and no rotation (StG).
    pub stable: bool,
    /// Stable, undamaged and at most 1.3·F_slip (FOSG).
    pub force_optimal: bool,
}

/// Per-frame truth; every vector has one entry per frame of the gripper log.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TruthFrames {
    /// Normal force on the pads, N.
    pub force_n: Vec<f64>,
    /// Total closure of both pads past first contact, mm.
    #[serde(default)]
    pub closure_mm: Vec<f64>,
    /// Advance of the left pad past its first contact, mm.
    #[serde(default)]
    pub advance_left_mm: Vec<f64>,
    /// Advance of the right pad past its first contact, mm.
    #[serde(default)]
    pub advance_right_mm: Vec<f64>,
    /// Contact area under the left pad, mm².
    pub contact_area_left_mm2: Vec<f64>,
    /// Contact area under the right pad, mm².
    pub contact_area_right_mm2: Vec<f64>,
    /// Deepest gel indentation under the left pad, mm.
    pub peak_gel_indentation_left_mm: Vec<f64>,
    /// Deepest gel indentation under the right pad, mm.
    pub peak_gel_indentation_right_mm: Vec<f64>,
    /// Lift acceleration applied at the frame, m/s².
    #[serde(default)]
    pub accel_m_s2: Vec<f64>,
    /// Phase name: approach, close, settle, lift, release.
    #[serde(default)]
    pub phase: Vec<String>,
    /// The translational condition 2·μ·F_n ≥ M·(g + a) held.
    #[serde(default)]
    pub translational_ok: Vec<bool>,
    /// The soft-finger torsion condition held.
    #[serde(default)]
    pub rotational_ok: Vec<bool>,
    /// The force exceeded the object's damage force.
    #[serde(default)]
    pub damaged: Vec<bool>,
}

/// The simulator's ground truth of one trial.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Truth {
    /// Object name, e.g. `Screw1`.
    pub object: String,
    /// Category folder, e.g. `Tool`.
    pub category: String,
    /// Mass, g.
    pub mass_g: f64,
    /// Material label, as `texture.txt`.
    pub material: String,
    /// The trial's friction coefficient μ (hidden from the controller).
    pub friction: f64,
    /// Winkler stiffness of the object's surface, N/mm³.
    pub object_stiffness_n_per_mm3: f64,
    /// Normal force past which the object is damaged, N.
    pub damage_force_n: f64,
    /// True centre of mass in the object frame, mm.
    pub center_of_mass_mm: [f64; 3],
    /// The planner's lever arm of gravity about the closing axis, mm (what
    /// `lever_arm.txt` holds).
    #[serde(default)]
    pub lever_arm_mm: f64,
    /// The pose the planner chose.
    pub grasp_planned: TruthGrasp,
    /// The pose the gripper reached (perception and placement noise).
    pub grasp_actual: TruthGrasp,
    /// Lift acceleration, m/s²; 0 where the truth predates it.
    #[serde(default)]
    pub lift_accel_m_s2: f64,
    /// F_slip under the lift, N.
    pub slip_force_n: f64,
    /// F_slip with the object at rest, N; 0 where the truth predates it.
    #[serde(default)]
    pub slip_force_rest_n: f64,
    /// Force of the trial's squeeze, N.
    pub squeeze_force_n: f64,
    /// First frame in contact (as `F.txt`).
    pub start: u32,
    /// Last frame in contact.
    pub end: u32,
    /// The goal frame x_s, at 1.1·F_slip.
    pub best: u32,
    /// The trial's outcome.
    pub outcome: TruthOutcome,
    /// Per-frame truth.
    pub frames: TruthFrames,
}

impl Truth {
    /// Reads `path` (a trial's `truth.json`).
    pub fn read(path: &Path) -> Result<Self, DatasetError> {
        let bytes = std::fs::read(path).map_err(crate::io(path))?;
        serde_json::from_slice(&bytes).map_err(|e| crate::format_err(path, e.to_string()))
    }

    /// The truth as the file holds it (compact JSON).
    pub fn to_json(&self) -> Vec<u8> {
        // Serialising plain numbers, strings and vectors cannot fail.
        serde_json::to_vec(self).unwrap_or_default()
    }

    /// F_slip under lift acceleration `accel`, m/s², interpolated linearly
    /// in the load M·(g + a) between the trial's rest and lift values:
    /// exact where the translational condition binds (2·μ·F_n ≥ M·(g + a));
    /// where the rotational one does, F_slip grows a little less than
    /// linearly with the load. Without a rest value, the lift's own F_slip.
    pub fn slip_force_at(&self, accel: f64) -> f64 {
        if self.lift_accel_m_s2 <= 0.0 {
            return self.slip_force_n;
        }
        self.slip_force_rest_n
            + (self.slip_force_n - self.slip_force_rest_n) * accel / self.lift_accel_m_s2
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn truth(friction: f64, rest: f64, slip: f64, accel: f64) -> Truth {
        Truth {
            friction,
            slip_force_n: slip,
            slip_force_rest_n: rest,
            lift_accel_m_s2: accel,
            ..Default::default()
        }
    }

    #[test]
    fn the_slip_force_scales_with_the_load_under_another_lift() {
        // Translational: F_slip = M·(g + a)/(2μ). M = 0.1 kg, μ = 0.5.
        let f = |a: f64| 0.1 * (9.81 + a) / (2.0 * 0.5);
        let t = truth(0.5, f(0.0), f(2.5), 2.5);
        for a in [0.0, 1.0, 2.0, 3.0] {
            assert!((t.slip_force_at(a) - f(a)).abs() < 1e-12, "a = {a}");
        }
        // No lift recorded: the trial's own F_slip.
        assert_eq!(truth(0.5, 0.8, 1.0, 0.0).slip_force_at(2.0), 1.0);
    }

    #[test]
    fn a_truth_reads_back_as_written_and_older_files_read_with_defaults() {
        let mut t = truth(0.6, 1.0, 1.2, 2.0);
        t.frames.force_n = vec![0.0, 0.5, 1.3];
        t.frames.phase = vec!["close".into(), "close".into(), "lift".into()];
        let back: Truth = serde_json::from_slice(&t.to_json()).unwrap();
        assert_eq!(back, t);
        // A truth written before the lift's fields: they take zero, and
        // F_slip falls back to the lift's own.
        let mut old = serde_json::to_value(&t).unwrap();
        for k in ["lift_accel_m_s2", "slip_force_rest_n", "lever_arm_mm"] {
            old.as_object_mut().unwrap().remove(k);
        }
        let back: Truth = serde_json::from_value(old).unwrap();
        assert_eq!(back.lift_accel_m_s2, 0.0);
        assert_eq!(back.slip_force_at(5.0), 1.2);
    }
}

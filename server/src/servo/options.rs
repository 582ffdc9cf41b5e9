//! What a session's servo may do: the hold band, the safety bounds, and
//! the lift's policy and tightening bounds.

use super::slip::{LiftPolicy, SlipConfig};

/// Safety bounds and hold logic of one session.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SessionOptions {
    /// δ_in: hold threshold on D = ‖e‖₂.
    pub hold_threshold: f64,
    /// τ: frames D must stay in the band before HOLD.
    pub hold_window: u32,
    /// Largest |Δu| per frame, mm.
    pub max_step_mm: f64,
    /// Largest closure past first contact, mm.
    pub max_closure_mm: f64,
    /// Closing stops at this multiple of the goal's estimated force.
    pub max_force_ratio: f64,
    /// What the servo does through the lift.
    pub lift_policy: LiftPolicy,
    /// A lift's tightening stops at this multiple of the goal's estimated
    /// force.
    pub max_lift_force_ratio: f64,
    /// The slip detector and the tightening law.
    pub slip: SlipConfig,
}

impl Default for SessionOptions {
    fn default() -> Self {
        Self {
            hold_threshold: 0.15,
            hold_window: 5,
            max_step_mm: 0.2,
            max_closure_mm: 6.0,
            max_force_ratio: 1.25,
            lift_policy: LiftPolicy::default(),
            max_lift_force_ratio: 2.0,
            slip: SlipConfig::default(),
        }
    }
}

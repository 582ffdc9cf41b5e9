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
    /// Absolute force limit, N (E_p's estimate), where the robot knows
    /// one: closing, the anticipatory raise and the tightenings stop at
    /// it. `None`: only the ratios bound the force.
    #[serde(default)]
    pub max_force_n: Option<f64>,
}

impl SessionOptions {
    /// The closing servo's force limit for a goal of `goal_force` N: the
    /// ratio's, or the absolute limit where that is lower.
    pub fn closing_force_limit_n(&self, goal_force: f64) -> f64 {
        self.capped(self.max_force_ratio * goal_force)
    }

    /// The lift's force limit for a goal of `goal_force` N.
    pub fn lift_force_limit_n(&self, goal_force: f64) -> f64 {
        self.capped(self.max_lift_force_ratio * goal_force)
    }

    fn capped(&self, limit: f64) -> f64 {
        self.max_force_n.map_or(limit, |m| limit.min(m))
    }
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
            max_force_n: None,
        }
    }
}

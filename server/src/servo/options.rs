//! What a session's servo may do: the hold band and the safety bounds.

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
}

impl Default for SessionOptions {
    fn default() -> Self {
        Self {
            hold_threshold: 0.15,
            hold_window: 5,
            max_step_mm: 0.2,
            max_closure_mm: 6.0,
            max_force_ratio: 1.25,
        }
    }
}

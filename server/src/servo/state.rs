//! One session's servo state between frames: the goal latent z_g, the
//! controller, and the frame order. Plain Rust, no I/O: the service encodes
//! each frame with E_p and hands its latent here.

use nalgebra::DVector;
use phytac_models::control::ControlModel;

use super::controller::{Command, Controller, ControllerConfig, ControllerError};
use super::rls::RlsConfig;
use super::SessionOptions;

/// Why a frame was refused. A refused frame changes no state.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FrameError {
    /// Step indices must strictly increase within a session.
    #[error("frame.step: {step} does not follow the last step {last} (must strictly increase)")]
    OutOfOrder {
        /// The frame's step.
        step: u64,
        /// The last step served.
        last: u64,
    },
    /// The feedback is NaN or infinite.
    #[error("frame.feedback_mm: {0} is not finite")]
    Feedback(f64),
    /// The latent has the wrong size (a bug, not a caller error).
    #[error("latent of size {got}, the control encoder gives {want}")]
    Latent {
        /// Got.
        got: usize,
        /// Expected.
        want: usize,
    },
}

/// The servo state of one session (a few hundred bytes at m = 3); each
/// frame costs one RLS update and one Riccati solve of size m.
/// Serializable whole, for a session's resume token.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ServoState {
    goal: Vec<f64>,
    controller: Controller,
    last_step: Option<u64>,
}

/// One frame's answer with what the service reports beside it.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameAnswer {
    /// The controller's command.
    pub command: Command,
    /// The frame's normal force as E_p estimates it, N.
    pub force_n: f64,
    /// e = diag(1/S_scale)(z − z_g), whose norm is `command.error`.
    pub error_vector: Vec<f64>,
}

impl ServoState {
    /// Starts servoing toward `goal_latent` = E_p(x̂_s) with the offline
    /// model (A0, B0) of `model` and the session's options.
    pub fn new(
        model: &ControlModel,
        goal_latent: Vec<f64>,
        options: &SessionOptions,
    ) -> Result<Self, ControllerError> {
        let config = ControllerConfig {
            hold_threshold: options.hold_threshold,
            hold_window: options.hold_window,
            max_step_mm: options.max_step_mm,
            max_closure_mm: options.max_closure_mm,
            force_limit_n: options.max_force_ratio * model.force_n(&goal_latent),
            ..ControllerConfig::default()
        };
        let controller = Controller::new(
            &model.config.a0(),
            &model.config.b0(),
            config,
            RlsConfig::default(),
        )?;
        Ok(Self {
            goal: goal_latent,
            controller,
            last_step: None,
        })
    }

    /// A state from its parts (a resumed or test session).
    pub fn from_parts(goal: Vec<f64>, controller: Controller, last_step: Option<u64>) -> Self {
        Self {
            goal,
            controller,
            last_step,
        }
    }

    /// The goal latent z_g.
    pub fn goal(&self) -> &[f64] {
        &self.goal
    }

    /// The last step index served.
    pub fn last_step(&self) -> Option<u64> {
        self.last_step
    }

    /// The controller (mode, frames, contact opening).
    pub fn controller(&self) -> &Controller {
        &self.controller
    }

    /// Serves one frame whose latent is `z` = E_p(x_c).
    pub fn frame(
        &mut self,
        model: &ControlModel,
        z: &[f64],
        feedback_mm: f64,
        step: u64,
    ) -> Result<FrameAnswer, FrameError> {
        if let Some(last) = self.last_step {
            if step <= last {
                return Err(FrameError::OutOfOrder { step, last });
            }
        }
        if !feedback_mm.is_finite() {
            return Err(FrameError::Feedback(feedback_mm));
        }
        let m = model.config.latent_dim;
        if z.len() != m || self.goal.len() != m {
            return Err(FrameError::Latent {
                got: z.len(),
                want: m,
            });
        }
        self.last_step = Some(step);
        let e: DVector<f64> = model.error(z, &self.goal);
        let force_n = model.force_n(z);
        let command = self.controller.step(&e, feedback_mm, force_n);
        Ok(FrameAnswer {
            command,
            force_n,
            error_vector: e.as_slice().to_vec(),
        })
    }
}

//! One session's servo state between frames: the goal latent z_g, the
//! controller, and the frame order. Plain Rust, no I/O: the service encodes
//! each frame with E_p and hands its latent here.

use nalgebra::DVector;
use phytac_image::RgbImage;
use phytac_models::control::ControlModel;

use super::controller::{Command, Controller, ControllerConfig, ControllerError, Mode};
use super::rls::RlsConfig;
use super::slip::{LiftPolicy, LiftWatch, SlipConfig, SlipReading, SlipVerdict};
use super::SessionOptions;

/// Where the grasp is, as the robot reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Default)]
pub enum GraspPhase {
    /// Closing toward the goal, or holding before the lift.
    #[default]
    Closing,
    /// Held, about to lift: the arm is still, the object on its support.
    Preload,
    /// The arm is lifting the object.
    Lifting,
}

impl GraspPhase {
    /// The wire's name of the phase.
    pub fn name(self) -> &'static str {
        match self {
            Self::Closing => "CLOSING",
            Self::Preload => "PRELOAD",
            Self::Lifting => "LIFTING",
        }
    }
}

/// Largest |arm acceleration| a frame may report, m/s².
pub const MAX_ACCEL_MPS2: f64 = 100.0;

/// One frame as the service hands it over: its E_p latent, the frame at
/// the encoder's resolution, and what the robot reports with it.
#[derive(Debug, Clone, Copy)]
pub struct FrameInput<'a> {
    /// z = E_p(x).
    pub latent: &'a [f64],
    /// The frame, at the control encoder's resolution.
    pub image: &'a RgbImage,
    /// Opening feedback, mm.
    pub feedback_mm: f64,
    /// Step index.
    pub step: u64,
    /// The grasp's phase.
    pub phase: GraspPhase,
    /// The arm's vertical acceleration, m/s² (read while lifting).
    pub accel_mps2: f64,
    /// The gripper's commanded opening, mm, when the robot sends it.
    pub command_mm: Option<f64>,
}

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
    /// The acceleration is NaN, infinite or out of range.
    #[error("frame.accel_mps2: {0} (must be finite and within ±100 m/s²)")]
    Accel(f64),
    /// The commanded opening is NaN or infinite.
    #[error("frame.command_mm: {0} is not finite")]
    Command(f64),
    /// A preload or lift frame before the servo ever reached HOLD.
    #[error("frame.phase: {} before the servo reached HOLD (preload and lift once it answers HOLD)", .0.name())]
    BeforeHold(GraspPhase),
    /// The phase went back (CLOSING after PRELOAD or LIFTING, PRELOAD
    /// after LIFTING).
    #[error("frame.phase: {} after {} (a session's phases do not go back; open a new session to grasp again)", .phase.name(), .after.name())]
    PhaseBack {
        /// The frame's phase.
        phase: GraspPhase,
        /// The phase the session has reached.
        after: GraspPhase,
    },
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
    lift: LiftWatch,
    lift_policy: LiftPolicy,
    slip: SlipConfig,
    lift_force_limit_n: f64,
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
    /// The slip detector's reading, on lift frames of a slip-aware session.
    pub slip: Option<SlipReading>,
}

/// Least share of the force a raise or a tightening adds: below it the
/// grip is at its force limit.
const MIN_ADDED_SHARE: f64 = 0.01;

impl ServoState {
    /// Starts servoing toward `goal_latent` = E_p(x̂_s) with the offline
    /// model (A0, B0) of `model` and the session's options.
    pub fn new(
        model: &ControlModel,
        goal_latent: Vec<f64>,
        options: &SessionOptions,
    ) -> Result<Self, ControllerError> {
        let goal_force = model.force_n(&goal_latent);
        let config = ControllerConfig {
            hold_threshold: options.hold_threshold,
            hold_window: options.hold_window,
            max_step_mm: options.max_step_mm,
            max_closure_mm: options.max_closure_mm,
            force_limit_n: options.closing_force_limit_n(goal_force),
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
            lift: LiftWatch::default(),
            lift_policy: options.lift_policy,
            slip: options.slip,
            lift_force_limit_n: options.lift_force_limit_n(goal_force),
        })
    }

    /// A state from its parts (a test session), with the default lift.
    pub fn from_parts(goal: Vec<f64>, controller: Controller, last_step: Option<u64>) -> Self {
        Self {
            goal,
            controller,
            last_step,
            lift: LiftWatch::default(),
            lift_policy: LiftPolicy::default(),
            slip: SlipConfig::default(),
            lift_force_limit_n: f64::INFINITY,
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

    /// The latest phase a frame of this session reported.
    pub fn reached_phase(&self) -> GraspPhase {
        if self.lift.lifting() {
            GraspPhase::Lifting
        } else if self.lift.preloaded() {
            GraspPhase::Preload
        } else {
            GraspPhase::Closing
        }
    }

    /// Serves one frame. A refused frame changes no state.
    pub fn frame(
        &mut self,
        model: &ControlModel,
        input: FrameInput<'_>,
    ) -> Result<FrameAnswer, FrameError> {
        let FrameInput {
            latent: z,
            feedback_mm,
            step,
            ..
        } = input;
        if let Some(last) = self.last_step {
            if step <= last {
                return Err(FrameError::OutOfOrder { step, last });
            }
        }
        if !feedback_mm.is_finite() {
            return Err(FrameError::Feedback(feedback_mm));
        }
        if !(input.accel_mps2.is_finite() && input.accel_mps2.abs() <= MAX_ACCEL_MPS2) {
            return Err(FrameError::Accel(input.accel_mps2));
        }
        if let Some(c) = input.command_mm.filter(|c| !c.is_finite()) {
            return Err(FrameError::Command(c));
        }
        let reached = self.reached_phase();
        if input.phase < reached {
            return Err(FrameError::PhaseBack {
                phase: input.phase,
                after: reached,
            });
        }
        if input.phase > GraspPhase::Closing && !self.controller.has_held() {
            return Err(FrameError::BeforeHold(input.phase));
        }
        let m = model.config.latent_dim;
        if z.len() != m || self.goal.len() != m {
            return Err(FrameError::Latent {
                got: z.len(),
                want: m,
            });
        }
        self.last_step = Some(step);
        if let Some(c) = input.command_mm {
            self.lift.commanded(c);
        }
        let e: DVector<f64> = model.error(z, &self.goal);
        let force_n = model.force_n(z);
        let (command, slip) = match input.phase {
            GraspPhase::Closing => {
                if let Some(c) = input.command_mm {
                    self.controller.commanded(c);
                }
                let command = self.controller.step(&e, feedback_mm, force_n);
                let in_contact = self.controller.contact_opening_mm().is_some();
                self.lift
                    .closing_frame(input.image, feedback_mm, force_n, in_contact);
                (command, None)
            }
            GraspPhase::Preload => (self.preload_frame(&input, e.norm(), force_n), None),
            GraspPhase::Lifting => self.lift_frame(&input, e.norm(), force_n),
        };
        self.lift.answered(feedback_mm, command.delta_u_mm);
        Ok(FrameAnswer {
            command,
            force_n,
            error_vector: e.as_slice().to_vec(),
            slip,
        })
    }

    /// A preload frame: the first one of a slip-aware session raises the
    /// grip by the lift margin, the rest keep the opening while the
    /// fingers follow; each is the lift's reference should it begin next.
    fn preload_frame(&mut self, input: &FrameInput<'_>, error: f64, force_n: f64) -> Command {
        let limit = self.lift_force_limit_n;
        let margin = self.slip.lift_margin;
        let raise = if self.lift_policy == LiftPolicy::SlipAware
            && margin > 0.0
            && !self.lift.preloaded()
        {
            self.anticipatory_raise(force_n, input.feedback_mm, "before")
        } else {
            None
        };
        self.lift
            .preload_frame(input.image, input.feedback_mm, force_n);
        let command =
            self.controller
                .lift_step(input.feedback_mm, force_n, error, raise, None, limit);
        if matches!(command.mode, Mode::Tighten(_)) {
            self.lift.anticipated(&self.slip, command.delta_u_mm);
        }
        command
    }

    /// A lift frame: keep the opening, or tighten on slip (slip-aware).
    fn lift_frame(
        &mut self,
        input: &FrameInput<'_>,
        error: f64,
        force_n: f64,
    ) -> (Command, Option<SlipReading>) {
        let limit = self.lift_force_limit_n;
        if self.lift_policy == LiftPolicy::Blind {
            // The lift still begins, so that the phase cannot go back.
            self.lift.begin_blind();
            let command =
                self.controller
                    .lift_step(input.feedback_mm, force_n, error, None, None, limit);
            return (command, None);
        }
        let first = !self.lift.lifting() && !self.lift.preloaded();
        let (reading, verdict) = self
            .lift
            .lift_frame(input.image, input.accel_mps2, &self.slip);
        if verdict == SlipVerdict::Holds {
            if let Some((step, share)) = self.lift.relax_step_mm(input.accel_mps2, &self.slip) {
                let reason = format!(
                    "grip-load coupling: {:.0} % of the anticipatory raise returned as the arm's acceleration ended with no slip",
                    100.0 * share
                );
                let command =
                    self.controller
                        .lift_relax(input.feedback_mm, force_n, error, step, reason);
                if matches!(command.mode, Mode::Relax(_)) {
                    self.lift.relaxed(&self.slip);
                }
                return (command, Some(reading));
            }
        }
        let margin = self.slip.lift_margin;
        let (tighten, lost, anticipated) = match verdict {
            SlipVerdict::Holds if first && margin > 0.0 => (
                self.anticipatory_raise(force_n, input.feedback_mm, "for"),
                None,
                true,
            ),
            SlipVerdict::Holds => (None, None, false),
            SlipVerdict::Tighten(why) => {
                match self.limited_step(force_n, input.feedback_mm, self.slip.tighten_ratio) {
                    Some((step, _)) => (Some((step, why)), None, false),
                    None => {
                        let lost = format!(
                            "{why}; cannot tighten: estimated force {force_n:.2} N at the lift's limit {limit:.2} N"
                        );
                        (None, Some(lost), false)
                    }
                }
            }
            SlipVerdict::Lost(why) => (None, Some(why), false),
        };
        let command =
            self.controller
                .lift_step(input.feedback_mm, force_n, error, tighten, lost, limit);
        if matches!(command.mode, Mode::Tighten(_)) {
            if anticipated {
                self.lift.anticipated(&self.slip, command.delta_u_mm);
            } else {
                self.lift.tightened(&self.slip);
            }
        }
        (command, Some(reading))
    }

    /// The lift margin's raise of the grip before any slip: its closing
    /// step and its reason ("… raised `lift_margin` `when` the lift"), cut
    /// so as not to pass the lift's force limit; `None` when the grip is
    /// at the limit already.
    fn anticipatory_raise(
        &self,
        force_n: f64,
        feedback_mm: f64,
        when: &str,
    ) -> Option<(f64, String)> {
        let requested = self.slip.lift_margin;
        let (step, share) = self.limited_step(force_n, feedback_mm, requested)?;
        let cut = if share < requested {
            format!(
                " (cut from {:.0} % at the force limit {:.2} N)",
                100.0 * requested,
                self.lift_force_limit_n
            )
        } else {
            String::new()
        };
        Some((
            step,
            format!(
                "anticipatory: grip raised {:.0} % {when} the lift{cut}",
                100.0 * share
            ),
        ))
    }

    /// The closing step, mm, that adds the share `requested` (> 0) of the
    /// estimated force `force_n` ([`LiftWatch::tighten_step_mm`]), cut so
    /// as not to pass the lift's force limit, and the share it adds; `None`
    /// with the grip at the limit. A cut step is the requested one scaled
    /// by the cut's share, also where that step is clamped, or blind for
    /// want of a force-per-closure slope.
    fn limited_step(&self, force_n: f64, feedback_mm: f64, requested: f64) -> Option<(f64, f64)> {
        let share = if force_n > 0.0 && self.lift_force_limit_n.is_finite() {
            requested
                .min(self.lift_force_limit_n / force_n - 1.0)
                .max(0.0)
        } else {
            requested
        };
        if share < MIN_ADDED_SHARE {
            return None;
        }
        let full = self.lift.tighten_step_mm(
            force_n,
            feedback_mm,
            requested,
            self.controller.config().max_step_mm,
        );
        let step = if share < requested {
            full * share / requested
        } else {
            full
        };
        Some((step, share))
    }
}

//! One session's servo law (docs/method.md): identification refined online, the
//! LQR gain from the Riccati equation, the step and closure bounds, and the
//! SERVO → HOLD → SERVO hysteresis, frame by frame.
//!
//! A gripper's fingers trail its command (a position servo has a lag, and
//! in contact its own compliance), so the plant has a state beside the
//! error: the fingers' motion per frame `v`. The servo models it as
//! `v_{c+1} = α·v_c + β·Δu_c` (a first-order lag; β < 1 − α where the
//! contact resists), identified online like B, and regulates `[e; v]`:
//! it stops commanding before the error is zero when the fingers still on
//! their way will zero it, and judges HOLD by the error they will settle
//! at, not the one they pass through.
//!
//! Sign convention: `Δu` is an *opening* increment in mm, so closing the
//! gripper is negative; closure past first contact is `u_contact − u_f`.

use nalgebra::{DMatrix, DVector};

use super::lqr::solve_dare;
use super::rls::{FirstOrderRls, Rls, RlsConfig};

/// What the servo tells the gripper to do.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum Mode {
    /// Moving toward the goal.
    Servo,
    /// Goal reached: keep the opening.
    Hold,
    /// A safety bound tripped: open the gripper.
    Abort(String),
    /// Lifting, slip seen: close by a bounded step, for this reason.
    Tighten(String),
    /// Lifting, the arm's acceleration over with no slip seen: open by
    /// (a share of) the anticipatory raise's step, for this reason.
    Relax(String),
}

/// Bounds and hold logic.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ControllerConfig {
    /// δ_in: D at or below it counts toward HOLD.
    pub hold_threshold: f64,
    /// τ: frames in a row within δ_in before HOLD.
    pub hold_window: u32,
    /// HOLD returns to SERVO when D exceeds `release_factor · δ_in`.
    pub release_factor: f64,
    /// Largest |Δu| per frame, mm.
    pub max_step_mm: f64,
    /// Largest closure past first contact, mm.
    pub max_closure_mm: f64,
    /// Largest closure from the stream's first frame while no contact is
    /// seen, mm: an empty grasp aborts instead of closing forever.
    pub max_approach_mm: f64,
    /// Estimated normal force above which the pad is in contact, N.
    pub contact_force_n: f64,
    /// ABORT after this many frames in a row below half of
    /// `contact_force_n` once contact was made.
    pub contact_loss_frames: u32,
    /// ABORT when D exceeds this multiple of the first frame's D after
    /// `divergence_frames` frames.
    pub divergence_factor: f64,
    /// Frames before the divergence check applies.
    pub divergence_frames: u64,
    /// A servo in contact whose fingers move less than this a frame, its
    /// step under half of `max_step_mm` (with the lag model; else whose
    /// |Δu| stays below it), mm, for
    /// `settle_frames` frames in a row has settled where the goal's
    /// nearest reachable imprint is: HOLD there, as it would in the band.
    pub settle_step_mm: f64,
    /// Frames of that stillness before HOLD (0: never; only the band).
    pub settle_frames: u32,
    /// Estimated normal force at or above which the servo no longer
    /// closes, N (infinite: no limit). Sessions set it from the goal.
    pub force_limit_n: f64,
    /// State weight Q = q·I and input weight R = r·I of J.
    pub q: f64,
    /// Input weight.
    pub r: f64,
    /// The fingers' lag before any frame has measured it, frames: the
    /// time constant of their first-order response to a command (2.4:
    /// 60 ms at 40 Hz, a small electric gripper). 0: the fingers are taken
    /// to follow each command within its frame (no lag model; B is then
    /// identified against the command, not the measured motion).
    pub finger_lag_frames: f64,
    /// γ of the discounted cost `J = Σ γᶜ (eᵀQe + ΔuᵀRΔu)`, in (0, 1].
    /// One actuator cannot zero an m-dimensional error: with `A = I` the
    /// components no closure changes are uncontrollable at eigenvalue one,
    /// and the undiscounted Riccati equation has no stabilising solution.
    /// Discounted, the gain acts on the controllable part only and the
    /// servo settles where `e` is orthogonal to B, the reachable latent
    /// nearest the goal (to first order).
    pub discount: f64,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        Self {
            hold_threshold: 0.15,
            hold_window: 5,
            release_factor: 2.0,
            max_step_mm: 0.2,
            max_closure_mm: 6.0,
            max_approach_mm: 15.0,
            contact_force_n: 0.05,
            contact_loss_frames: 3,
            divergence_factor: 3.0,
            divergence_frames: 20,
            settle_step_mm: 0.02,
            settle_frames: 10,
            force_limit_n: f64::INFINITY,
            q: 1.0,
            r: 0.1,
            finger_lag_frames: 2.4,
            discount: 0.96,
        }
    }
}

/// One frame's answer.
#[derive(Debug, Clone, PartialEq)]
pub struct Command {
    /// Opening increment, mm (negative closes).
    pub delta_u_mm: f64,
    /// D = ‖e‖₂.
    pub error: f64,
    /// The mode after this frame.
    pub mode: Mode,
}

/// A session's controller state. O(n³) per frame for the Riccati solve
/// (n = latent size; docs/benchmarks.md has its time). Serializable whole, for a
/// session's resume token.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Controller {
    config: ControllerConfig,
    rls: Rls,
    k: DMatrix<f64>,
    prev: Option<(DVector<f64>, f64)>,
    /// The fingers' response `v_{c+1} = α·v_c + β·Δu_c`, refined online;
    /// `None` without the lag model.
    fingers: Option<FirstOrderRls>,
    /// The last closing frame's opening, mm.
    last_feedback_mm: Option<f64>,
    /// The fingers' motion at the last closing frame, mm (opening).
    velocity_mm: f64,
    /// The robot's commanded opening at this frame and at the last one,
    /// mm, where its frames report it ([`Self::commanded`]).
    command_mm: (Option<f64>, Option<f64>),
    start_opening_mm: Option<f64>,
    contact_opening_mm: Option<f64>,
    frames_without_contact: u32,
    first_error: Option<f64>,
    in_band: u32,
    /// Frames in a row the servo has barely moved, in contact.
    still: u32,
    /// D at a HOLD reached by settling (0 for one reached in the band):
    /// HOLD releases once D rises δ_in above it.
    hold_level: f64,
    mode: Mode,
    held: bool,
    frames: u64,
    /// Frames on which the Riccati solve failed and the last gain was kept.
    pub gain_fallbacks: u64,
}

/// Why a controller cannot start.
#[derive(Debug, thiserror::Error)]
pub enum ControllerError {
    /// The offline model has no stabilising LQR gain.
    #[error("the offline model (A0, B0) has no stabilising gain: {0}")]
    Offline(#[from] super::lqr::RiccatiError),
}

impl Controller {
    /// Starts from the offline model; its gain must exist.
    pub fn new(
        a0: &DMatrix<f64>,
        b0: &DMatrix<f64>,
        config: ControllerConfig,
        rls: RlsConfig,
    ) -> Result<Self, ControllerError> {
        let fingers = finger_prior(&config);
        let k = discounted_gain(a0, b0, fingers.as_ref().map(finger_response), &config)?;
        Ok(Self {
            config,
            rls: Rls::new(a0, b0, rls),
            k,
            prev: None,
            fingers,
            last_feedback_mm: None,
            velocity_mm: 0.0,
            command_mm: (None, None),
            start_opening_mm: None,
            contact_opening_mm: None,
            frames_without_contact: 0,
            first_error: None,
            in_band: 0,
            still: 0,
            hold_level: 0.0,
            mode: Mode::Servo,
            held: false,
            frames: 0,
            gain_fallbacks: 0,
        })
    }

    /// The current mode.
    pub fn mode(&self) -> &Mode {
        &self.mode
    }

    /// Frames seen.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// The gripper opening at the first frame in contact, once seen.
    pub fn contact_opening_mm(&self) -> Option<f64> {
        self.contact_opening_mm
    }

    /// The bounds this controller runs with.
    pub fn config(&self) -> &ControllerConfig {
        &self.config
    }

    /// Whether the servo has reached HOLD at least once.
    pub fn has_held(&self) -> bool {
        self.held
    }

    /// One lift frame. The LQR no longer acts: the opening is kept
    /// (HOLD) unless `tighten` asks to close by that many mm, for its
    /// reason, within the closure bound past first contact and below
    /// `force_limit_n` (at either bound a slip is ABORT: the grasp cannot
    /// be tightened further); `lost` is ABORT with its reason. Contact lost
    /// is ABORT, as while closing. Once ABORT, every later frame answers
    /// ABORT with Δu = 0.
    pub fn lift_step(
        &mut self,
        feedback_mm: f64,
        force_n: f64,
        error: f64,
        tighten: Option<(f64, String)>,
        lost: Option<String>,
        force_limit_n: f64,
    ) -> Command {
        if let Some(ended) = self.lift_frame_ends(feedback_mm, force_n, error) {
            return ended;
        }
        if let Some(reason) = lost {
            self.mode = Mode::Abort(reason);
            return self.answer(0.0, error);
        }
        let Some((step_mm, reason)) = tighten else {
            self.mode = Mode::Hold;
            return self.answer(0.0, error);
        };
        let mut du = -step_mm.abs();
        if let Some(contact) = self.contact_opening_mm {
            let allowed = feedback_mm - (contact - self.config.max_closure_mm);
            du = du.max(-allowed.max(0.0));
        }
        if force_n >= force_limit_n || du > -1e-6 {
            self.mode = Mode::Abort(format!(
                "{reason}; cannot tighten: {}",
                if force_n >= force_limit_n {
                    format!(
                        "estimated force {force_n:.2} N at the lift's limit {force_limit_n:.2} N"
                    )
                } else {
                    format!(
                        "closure bound of {:.2} mm reached",
                        self.config.max_closure_mm
                    )
                }
            ));
            return self.answer(0.0, error);
        }
        self.mode = Mode::Tighten(reason);
        self.answer(du, error)
    }

    /// A lift frame that returns the anticipatory raise: opens by
    /// `step_mm` (> 0), for `reason`, unless the contact has a fault
    /// ([`Self::lift_step`]'s checks: then ABORT). An ABORT stays ABORT.
    /// O(1).
    pub fn lift_relax(
        &mut self,
        feedback_mm: f64,
        force_n: f64,
        error: f64,
        step_mm: f64,
        reason: String,
    ) -> Command {
        if let Some(ended) = self.lift_frame_ends(feedback_mm, force_n, error) {
            return ended;
        }
        self.mode = Mode::Relax(reason);
        self.answer(step_mm.abs(), error)
    }

    /// Counts a lift frame; its ABORT answer when the session is ABORT
    /// already or the contact has a fault (lost, or past its bounds),
    /// else `None`. O(1).
    fn lift_frame_ends(&mut self, feedback_mm: f64, force_n: f64, error: f64) -> Option<Command> {
        self.frames += 1;
        self.prev = None;
        self.last_feedback_mm = None;
        self.command_mm = (None, None);
        if let Mode::Abort(_) = self.mode {
            return Some(self.answer(0.0, error));
        }
        let start = self.start_opening_mm.unwrap_or(feedback_mm);
        let fault = self.contact_fault(start, feedback_mm, force_n)?;
        self.mode = Mode::Abort(format!("during the lift: {fault}"));
        Some(self.answer(0.0, error))
    }

    /// Records the robot's own commanded opening for the next frame
    /// [`Self::step`] serves, mm (`TactileFrame.command_mm`). The fingers'
    /// response is then identified against the commands the robot sent,
    /// which may differ from the answers (a gripper that rate-limits or
    /// clips them); without it, against the answers. O(1).
    pub fn commanded(&mut self, command_mm: f64) {
        self.command_mm.0 = Some(command_mm);
    }

    /// One frame: the normalised latent error `e`, the gripper's opening
    /// feedback and the normal force the frame shows. Once ABORT, every
    /// later frame answers ABORT with Δu = 0.
    pub fn step(&mut self, e: &DVector<f64>, feedback_mm: f64, force_n: f64) -> Command {
        self.frames += 1;
        let d = e.norm();
        if let Mode::Abort(_) = self.mode {
            return self.answer(0.0, d);
        }
        if !d.is_finite() || !feedback_mm.is_finite() || !force_n.is_finite() {
            self.mode = Mode::Abort("non-finite error, feedback or force".into());
            return self.answer(0.0, d);
        }
        let start = *self.start_opening_mm.get_or_insert(feedback_mm);
        if self.contact_opening_mm.is_none() && force_n > self.config.contact_force_n {
            self.contact_opening_mm = Some(feedback_mm);
        }
        if let Some(reason) = self.contact_fault(start, feedback_mm, force_n) {
            self.mode = Mode::Abort(reason);
            return self.answer(0.0, d);
        }
        // Until contact the closure bound has no reference; the approach
        // bound above keeps the closing finite.
        let contact = self.contact_opening_mm;
        let first = *self.first_error.get_or_insert(d);
        let velocity = self.last_feedback_mm.map_or(0.0, |f| feedback_mm - f);
        self.last_feedback_mm = Some(feedback_mm);
        let (command_now, command_before) = self.command_mm;
        self.command_mm = (None, command_now);
        if let Some((e_prev, answered)) = self.prev.take() {
            // The command step the fingers answered to: the robot's own
            // where its frames report it, else the servo's answer.
            let du_prev = match (command_now, command_before) {
                (Some(now), Some(before)) => now - before,
                _ => answered,
            };
            let one = |x: f64| DVector::from_element(1, x);
            // With the lag modelled, B is the error's change per mm the
            // fingers moved, which the feedback measures, and the fingers'
            // response is identified from the same frames.
            let moved = if self.fingers.is_some() {
                velocity
            } else {
                du_prev
            };
            self.rls.update(&e_prev, &one(moved), e);
            // A command or a motion below the fingers' resolution tells
            // nothing of their response, and a β learnt from noise would
            // scale the gain by its inverse.
            let excited = du_prev.abs().max(self.velocity_mm.abs()) >= FINGER_EXCITATION_MM;
            if let Some(fingers) = self.fingers.as_mut().filter(|_| excited) {
                fingers.update(self.velocity_mm, du_prev, velocity);
            }
            self.refresh_gain();
        }
        self.velocity_mm = velocity;
        // The error once the fingers have ended the motion they are in,
        // should no further command come: what HOLD is judged by.
        let settled = self.settled_error(e, velocity);
        let d_settled = settled.norm();
        if self.frames > self.config.divergence_frames
            && d > self.config.divergence_factor * first.max(self.config.hold_threshold)
        {
            self.mode = Mode::Abort(format!(
                "error diverges: D = {d:.3} after {} frames, {:.1}× the first frame's {first:.3}",
                self.frames,
                d / first.max(1e-12)
            ));
            return self.answer(0.0, d);
        }
        // Hold logic with hysteresis.
        if d_settled <= self.config.hold_threshold {
            self.in_band += 1;
        } else {
            self.in_band = 0;
        }
        let release = (self.config.release_factor * self.config.hold_threshold)
            .max(self.hold_level + self.config.hold_threshold);
        match self.mode {
            Mode::Servo if self.in_band >= self.config.hold_window => {
                self.mode = Mode::Hold;
                self.held = true;
                self.hold_level = 0.0;
            }
            Mode::Hold if d > release => {
                self.mode = Mode::Servo;
                self.hold_level = 0.0;
                self.still = 0;
            }
            _ => {}
        }
        let mut du = if self.mode == Mode::Hold {
            0.0
        } else {
            -(&self.k * self.plant_state(e, velocity))[(0, 0)]
        };
        du = du.clamp(-self.config.max_step_mm, self.config.max_step_mm);
        // A goal this contact cannot reproduce must not be chased by
        // squeezing ever harder.
        if force_n >= self.config.force_limit_n {
            du = du.max(0.0);
        }
        // Closure past first contact after this step must stay in bounds.
        if let Some(contact) = contact {
            let closure_after = contact - (feedback_mm + du);
            if closure_after > self.config.max_closure_mm {
                let allowed = feedback_mm - (contact - self.config.max_closure_mm);
                if allowed <= 0.0 && du < 0.0 && self.mode != Mode::Hold {
                    self.mode = Mode::Abort(format!(
                        "closure bound reached: {:.2} mm past first contact (limit {:.2} mm) with D = {d:.3}",
                        contact - feedback_mm,
                        self.config.max_closure_mm
                    ));
                    return self.answer(0.0, d);
                }
                du = du.max(-allowed.max(0.0));
            }
        }
        // Settled: the fingers are still and the servo is not pressing on
        // (with the lag modelled, the gain answers the frames' noise with
        // steps the fingers filter out; fingers held by a stiff contact
        // barely move while the command still closes hard), or, without
        // the lag model, the commands are still.
        let settled = match self.fingers {
            Some(_) => {
                velocity.abs() < self.config.settle_step_mm
                    && du.abs() < 0.5 * self.config.max_step_mm
            }
            None => du.abs() < self.config.settle_step_mm,
        };
        if self.mode == Mode::Servo && contact.is_some() && settled {
            self.still += 1;
        } else {
            self.still = 0;
        }
        if self.config.settle_frames > 0 && self.still >= self.config.settle_frames {
            // Settled short of the band: the nearest imprint this contact
            // reaches. Holding there is what the servo would do anyway,
            // and it lets the lift begin.
            self.mode = Mode::Hold;
            self.held = true;
            self.hold_level = d;
            self.still = 0;
            du = 0.0;
        }
        self.prev = Some((e.clone(), du));
        self.answer(du, d)
    }

    /// The contact safety rules: no contact after the approach bound, or
    /// contact lost for several frames after it was made.
    fn contact_fault(&mut self, start: f64, feedback_mm: f64, force_n: f64) -> Option<String> {
        match self.contact_opening_mm {
            None if start - feedback_mm > self.config.max_approach_mm => Some(format!(
                "no contact after closing {:.2} mm (limit {:.2} mm)",
                start - feedback_mm,
                self.config.max_approach_mm
            )),
            None => None,
            Some(_) => {
                if force_n < 0.5 * self.config.contact_force_n {
                    self.frames_without_contact += 1;
                } else {
                    self.frames_without_contact = 0;
                }
                (self.frames_without_contact >= self.config.contact_loss_frames).then(|| {
                    format!(
                        "contact lost: estimated force {force_n:.3} N for {} frames",
                        self.frames_without_contact
                    )
                })
            }
        }
    }

    /// The fingers' (α, β) as the gain uses them, when modelled.
    pub fn finger_response(&self) -> Option<(f64, f64)> {
        self.fingers.as_ref().map(finger_response)
    }

    /// The state the gain acts on: `e`, and with the lag model the
    /// fingers' motion `v` after it.
    fn plant_state(&self, e: &DVector<f64>, velocity: f64) -> DVector<f64> {
        match self.fingers {
            Some(_) => {
                let mut x = DVector::zeros(e.len() + 1);
                x.rows_mut(0, e.len()).copy_from(e);
                x[e.len()] = velocity;
                x
            }
            None => e.clone(),
        }
    }

    /// `e` plus what the fingers' motion `v` still carries with no further
    /// command: `Σ_{k≥1} αᵏ·v = α·v/(1 − α)` more mm through B. O(n).
    fn settled_error(&self, e: &DVector<f64>, velocity: f64) -> DVector<f64> {
        match self.finger_response() {
            Some((alpha, _)) => e + self.rls.b().column(0) * (alpha * velocity / (1.0 - alpha)),
            None => e.clone(),
        }
    }

    fn refresh_gain(&mut self) {
        let fingers = self.finger_response();
        match discounted_gain(&self.rls.a(), &self.rls.b(), fingers, &self.config) {
            Ok(k) => self.k = k,
            Err(_) => self.gain_fallbacks += 1,
        }
    }

    fn answer(&self, delta_u_mm: f64, error: f64) -> Command {
        Command {
            delta_u_mm,
            error,
            mode: self.mode.clone(),
        }
    }
}

/// Least command step or finger motion in a frame that identifies the
/// fingers' response, mm.
const FINGER_EXCITATION_MM: f64 = 0.02;

/// Largest α the gain takes: a lag of about 20 frames.
const MAX_FINGER_ALPHA: f64 = 0.95;

/// Least β the gain takes: a finger that barely answers its command.
const MIN_FINGER_BETA: f64 = 0.02;

/// The fingers' response before any frame: `α = e^(−1/lag)`, and free
/// fingers that end where commanded (`β = 1 − α`). Refined with a
/// forgetting of 0.9, so that contact's stiffening shows within a few
/// frames. `None` without the lag model.
fn finger_prior(config: &ControllerConfig) -> Option<FirstOrderRls> {
    let lag = config.finger_lag_frames;
    if !(lag.is_finite() && lag > 0.0) {
        return None;
    }
    let alpha = (-1.0 / lag).exp().min(MAX_FINGER_ALPHA);
    Some(FirstOrderRls::new(alpha, 1.0 - alpha, 0.9))
}

/// (α, β) of an identified finger model, within the bounds the gain
/// takes.
fn finger_response(fingers: &FirstOrderRls) -> (f64, f64) {
    let (alpha, beta) = (fingers.alpha(), fingers.beta());
    let alpha = if alpha.is_finite() {
        alpha.clamp(0.0, MAX_FINGER_ALPHA)
    } else {
        0.0
    };
    let beta = if beta.is_finite() {
        beta.clamp(MIN_FINGER_BETA, 2.0)
    } else {
        1.0
    };
    (alpha, beta)
}

/// K of the discounted LQR: the Riccati equation of (√γ·A, √γ·B), whose
/// undiscounted cost equals the discounted one of (A, B). With the
/// fingers' response (α, β) the state is `[e; v]`: `e_{c+1} = A·e_c +
/// B·v_{c+1}`, `v_{c+1} = α·v_c + β·Δu_c`, the cost on `e` alone. O((n+1)³)
/// per Riccati iteration.
fn discounted_gain(
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    fingers: Option<(f64, f64)>,
    config: &ControllerConfig,
) -> Result<DMatrix<f64>, super::lqr::RiccatiError> {
    let n = a.nrows();
    let (a, b, q) = match fingers.filter(|_| b.ncols() == 1) {
        None => (a.clone(), b.clone(), DMatrix::identity(n, n) * config.q),
        Some((alpha, beta)) => {
            let mut aa = DMatrix::zeros(n + 1, n + 1);
            aa.view_mut((0, 0), (n, n)).copy_from(a);
            aa.view_mut((0, n), (n, 1)).copy_from(&(b * alpha));
            aa[(n, n)] = alpha;
            let mut bb = DMatrix::zeros(n + 1, 1);
            bb.view_mut((0, 0), (n, 1)).copy_from(&(b * beta));
            bb[(n, 0)] = beta;
            let mut q = DMatrix::zeros(n + 1, n + 1);
            q.view_mut((0, 0), (n, n)).fill_with_identity();
            (aa, bb, q * config.q)
        }
    };
    let r = DMatrix::identity(b.ncols(), b.ncols()) * config.r;
    let g = config.discount.clamp(1e-6, 1.0).sqrt();
    Ok(solve_dare(&(&a * g), &(&b * g), &q, &r)?.k)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A plant whose error responds to the opening: e_{c+1} = A e + B Δu.
    fn plant() -> (DMatrix<f64>, DMatrix<f64>) {
        (
            DMatrix::from_row_slice(2, 2, &[1.0, 0.0, 0.0, 0.95]),
            DMatrix::from_row_slice(2, 1, &[0.8, 0.3]),
        )
    }

    fn run(
        ctrl: &mut Controller,
        mut e: DVector<f64>,
        a: &DMatrix<f64>,
        b: &DMatrix<f64>,
        frames: usize,
    ) -> Vec<Command> {
        let mut u = 80.0;
        let mut out = Vec::new();
        for _ in 0..frames {
            let cmd = ctrl.step(&e, u, 1.0);
            u += cmd.delta_u_mm;
            e = a * &e + b * DVector::from_element(1, cmd.delta_u_mm);
            out.push(cmd);
        }
        out
    }

    #[test]
    fn drives_the_error_into_the_band_and_holds() {
        let (a, b) = plant();
        // Fingers that follow each command within its frame, and a servo
        // that takes them so: D itself is what HOLD is judged by.
        let no_lag = ControllerConfig {
            finger_lag_frames: 0.0,
            ..ControllerConfig::default()
        };
        // The default servo expects a lag these fingers do not have: it
        // learns that from the frames and holds in the band all the same.
        for config in [no_lag, ControllerConfig::default()] {
            let mut ctrl = Controller::new(&a, &b, config, RlsConfig::default()).expect("gain");
            let cmds = run(&mut ctrl, DVector::from_vec(vec![1.2, 0.6]), &a, &b, 80);
            let hold = cmds
                .iter()
                .position(|c| c.mode == Mode::Hold)
                .expect("reaches HOLD");
            if config.finger_lag_frames == 0.0 {
                // HOLD only after τ frames inside the band.
                assert!(cmds[hold + 1 - 5..=hold].iter().all(|c| c.error <= 0.15));
            }
            assert!(cmds[hold..]
                .iter()
                .all(|c| c.delta_u_mm == 0.0 && c.mode == Mode::Hold && c.error <= 0.15));
            assert!(cmds.iter().all(|c| c.delta_u_mm.abs() <= 0.2 + 1e-12));
        }
    }

    #[test]
    fn an_unreachable_goal_settles_at_the_nearest_reachable_error() {
        // A goal-invariant plant with one actuator and three latents: the
        // goal lies off the line the gripper can move e along, so the best
        // any servo can do is e's projection orthogonal to B.
        let a = DMatrix::identity(3, 3);
        let b = DMatrix::from_row_slice(3, 1, &[-0.6, -0.5, -0.3]);
        let e0 = DVector::from_vec(vec![-1.0, -0.4, 0.5]);
        let bv = b.column(0).into_owned();
        let nearest = &e0 - &bv * (bv.dot(&e0) / bv.norm_squared());
        // Without the settling rule it never holds: D stays above δ_in.
        let band_only = ControllerConfig {
            settle_frames: 0,
            ..ControllerConfig::default()
        };
        let mut ctrl = Controller::new(&a, &b, band_only, RlsConfig::default())
            .expect("the discounted gain exists");
        let cmds = run(&mut ctrl, e0.clone(), &a, &b, 200);
        let mut e = e0.clone();
        for c in &cmds {
            e += &b * DVector::from_element(1, c.delta_u_mm);
        }
        assert!(
            (&e - &nearest).norm() < 1e-3,
            "e = {e}, nearest = {nearest}"
        );
        let last = cmds.last().expect("commands");
        assert!((last.error - nearest.norm()).abs() < 1e-3);
        assert_eq!(last.mode, Mode::Servo, "D = {} > δ_in: no HOLD", last.error);

        // With it (the default), the servo holds once it has settled there:
        // D within a few hundredths of the nearest reachable error, and
        // still for good.
        let mut ctrl = Controller::new(&a, &b, ControllerConfig::default(), RlsConfig::default())
            .expect("the discounted gain exists");
        let cmds = run(&mut ctrl, e0, &a, &b, 200);
        let hold = cmds
            .iter()
            .position(|c| c.mode == Mode::Hold)
            .expect("settles into HOLD");
        assert!(
            (cmds[hold].error - nearest.norm()).abs() < 0.05,
            "HOLD at D = {}, nearest {}",
            cmds[hold].error,
            nearest.norm()
        );
        assert!(cmds[hold - 9..hold]
            .iter()
            .all(|c| c.delta_u_mm.abs() < 0.02));
        assert!(cmds[hold..]
            .iter()
            .all(|c| c.mode == Mode::Hold && c.delta_u_mm == 0.0));
        assert!(ctrl.has_held());

        // Undiscounted, the same plant has no stabilising gain, and says so.
        let undiscounted = ControllerConfig {
            discount: 1.0,
            ..ControllerConfig::default()
        };
        assert!(matches!(
            Controller::new(&a, &b, undiscounted, RlsConfig::default()),
            Err(ControllerError::Offline(_))
        ));
    }

    /// A goal-invariant plant behind fingers with a first-order lag:
    /// `v_{c+1} = α·v_c + β·Δu_c`, the opening moves by v, and
    /// `e_{c+1} = e_c + B·v_{c+1}`. Runs `frames` frames and then lets the
    /// fingers come to rest; returns the commands and the error at rest.
    fn run_lagged(
        ctrl: &mut Controller,
        e0: DVector<f64>,
        b: &DMatrix<f64>,
        (alpha, beta): (f64, f64),
        frames: usize,
    ) -> (Vec<Command>, DVector<f64>) {
        let (mut e, mut u, mut v) = (e0, 80.0, 0.0);
        let mut out = Vec::new();
        for _ in 0..frames {
            let cmd = ctrl.step(&e, u, 1.0);
            v = alpha * v + beta * cmd.delta_u_mm;
            u += v;
            e += b * DVector::from_element(1, v);
            out.push(cmd);
        }
        // What the fingers still travel once commands stop: α·v/(1 − α).
        e += b * DVector::from_element(1, alpha * v / (1.0 - alpha));
        (out, e)
    }

    #[test]
    fn a_lagging_gripper_holds_at_the_error_it_settles_at() {
        // The simulated gripper's lag: a 60 ms time constant at 40 Hz.
        let lag = ((-0.025f64 / 0.06).exp(), 1.0 - (-0.025f64 / 0.06).exp());
        let a = DMatrix::identity(3, 3);
        let b = DMatrix::from_row_slice(3, 1, &[-0.6, -0.5, -0.3]);
        // A reachable goal 1.5 mm of closing away.
        let e0: DVector<f64> = b.column(0) * 1.5;
        let cfg = ControllerConfig {
            settle_frames: 0,
            ..ControllerConfig::default()
        };
        let mut ctrl = Controller::new(&a, &b, cfg, RlsConfig::default()).expect("gain");
        let (cmds, at_rest) = run_lagged(&mut ctrl, e0.clone(), &b, lag, 80);
        let hold = cmds
            .iter()
            .position(|c| c.mode == Mode::Hold)
            .expect("reaches HOLD");
        assert!(cmds[hold..].iter().all(|c| c.mode == Mode::Hold));
        // HOLD is judged by the error the fingers settle at: at rest it is
        // inside the band, with the lag's own parameters identified.
        assert!(
            at_rest.norm() <= 0.15,
            "at rest D = {:.3} after HOLD at frame {hold}",
            at_rest.norm()
        );
        let (alpha, beta) = ctrl.finger_response().expect("modelled");
        assert!(
            (alpha - lag.0).abs() < 0.05 && (beta - lag.1).abs() < 0.05,
            "identified (α, β) = ({alpha:.3}, {beta:.3}), plant ({:.3}, {:.3})",
            lag.0,
            lag.1
        );

        // Without the lag model the same servo, on the same plant, overshoots
        // the goal: the closure it passes through is past the goal's.
        let unaware = ControllerConfig {
            finger_lag_frames: 0.0,
            ..cfg
        };
        let closure = |cmds: &[Command]| {
            // The most the fingers closed, mm, replaying the lag.
            let (mut u, mut v, mut most) = (0.0f64, 0.0, 0.0f64);
            for c in cmds {
                v = lag.0 * v + lag.1 * c.delta_u_mm;
                u += v;
                most = most.max(-u);
            }
            most
        };
        let mut plain = Controller::new(&a, &b, unaware, RlsConfig::default()).expect("gain");
        let (plain_cmds, _) = run_lagged(&mut plain, e0, &b, lag, 80);
        assert!(plain.finger_response().is_none());
        let (aware, naive) = (closure(&cmds), closure(&plain_cmds));
        assert!(
            aware < naive && aware < 1.5 + 0.15,
            "most closing: lag-aware {aware:.3} mm, lag-unaware {naive:.3} mm, goal 1.5 mm"
        );
    }

    #[test]
    fn fingers_held_by_a_stiff_contact_are_not_taken_for_settled() {
        // Fingers that take up a tenth of each command (a contact ten
        // times the gripper's stiffness): they creep while the servo
        // closes at its largest step, and the goal is far.
        let stiff = ((-1.0f64 / 2.4).exp(), 0.1 * (1.0 - (-1.0f64 / 2.4).exp()));
        let a = DMatrix::identity(3, 3);
        let b = DMatrix::from_row_slice(3, 1, &[-0.6, -0.5, -0.3]);
        let e0: DVector<f64> = b.column(0) * 3.0;
        let mut ctrl = Controller::new(&a, &b, ControllerConfig::default(), RlsConfig::default())
            .expect("gain");
        let (cmds, _) = run_lagged(&mut ctrl, e0, &b, stiff, 60);
        for (i, c) in cmds.iter().enumerate() {
            assert!(
                c.mode != Mode::Hold || c.error <= 0.5,
                "HOLD at frame {i} with D = {:.3}",
                c.error
            );
        }
    }

    #[test]
    fn the_closure_bound_aborts() {
        let (a, b) = plant();
        let cfg = ControllerConfig {
            max_closure_mm: 0.5,
            ..ControllerConfig::default()
        };
        let mut ctrl = Controller::new(&a, &b, cfg, RlsConfig::default()).expect("gain");
        let cmds = run(&mut ctrl, DVector::from_vec(vec![4.0, 2.0]), &a, &b, 40);
        let last = cmds.last().expect("commands");
        assert!(
            matches!(&last.mode, Mode::Abort(r) if r.contains("closure")),
            "{last:?}"
        );
        // Never commanded past the bound: the sum of closing steps ≤ 0.5 mm.
        let closed: f64 = -cmds.iter().map(|c| c.delta_u_mm).sum::<f64>();
        assert!(closed <= 0.5 + 1e-9, "closed {closed} mm");
    }

    #[test]
    fn the_force_limit_stops_closing_but_not_opening() {
        let (a, b) = plant();
        let cfg = ControllerConfig {
            force_limit_n: 2.0,
            ..ControllerConfig::default()
        };
        let mut ctrl = Controller::new(&a, &b, cfg, RlsConfig::default()).expect("gain");
        let e = DVector::from_vec(vec![1.0, 0.5]);
        let below = ctrl.step(&e, 50.0, 1.0);
        assert!(below.delta_u_mm < 0.0, "closes below the limit: {below:?}");
        let at = ctrl.step(&e, 50.0, 2.0);
        assert_eq!(at.delta_u_mm, 0.0, "{at:?}");
        assert_eq!(at.mode, Mode::Servo);
        let opening = ctrl.step(&(-&e), 50.0, 3.0);
        assert!(opening.delta_u_mm > 0.0, "may still open: {opening:?}");
    }

    #[test]
    fn contact_loss_and_an_empty_grasp_abort() {
        let (a, b) = plant();
        let mut ctrl = Controller::new(&a, &b, ControllerConfig::default(), RlsConfig::default())
            .expect("gain");
        let e = DVector::from_vec(vec![1.0, 0.5]);
        assert_eq!(ctrl.step(&e, 50.0, 1.0).mode, Mode::Servo);
        assert_eq!(ctrl.contact_opening_mm(), Some(50.0));
        // Two frames without force are tolerated, the third aborts.
        assert_eq!(ctrl.step(&e, 50.0, 0.0).mode, Mode::Servo);
        assert_eq!(ctrl.step(&e, 50.0, 0.0).mode, Mode::Servo);
        assert!(
            matches!(ctrl.step(&e, 50.0, 0.0).mode, Mode::Abort(r) if r.contains("contact lost"))
        );

        // No contact at all: closing stops at the approach bound.
        let mut ctrl = Controller::new(&a, &b, ControllerConfig::default(), RlsConfig::default())
            .expect("gain");
        let mut u = 80.0;
        let mut last = Mode::Servo;
        for _ in 0..400 {
            let cmd = ctrl.step(&e, u, 0.0);
            u += cmd.delta_u_mm;
            last = cmd.mode;
            if last != Mode::Servo {
                break;
            }
        }
        assert!(
            matches!(&last, Mode::Abort(r) if r.contains("no contact")),
            "{last:?}"
        );
        assert!(80.0 - u <= 15.0 + 0.2 + 1e-9, "closed {} mm", 80.0 - u);
        assert_eq!(ctrl.contact_opening_mm(), None);
    }

    #[test]
    fn a_diverging_error_aborts() {
        let (a, b) = plant();
        let mut ctrl = Controller::new(&a, &b, ControllerConfig::default(), RlsConfig::default())
            .expect("gain");
        // The real plant runs away whatever the command.
        let runaway = DMatrix::from_row_slice(2, 2, &[1.1, 0.0, 0.0, 1.1]);
        let zero_b = DMatrix::zeros(2, 1);
        let cmds = run(
            &mut ctrl,
            DVector::from_vec(vec![0.5, 0.5]),
            &runaway,
            &zero_b,
            60,
        );
        assert!(cmds
            .iter()
            .any(|c| matches!(&c.mode, Mode::Abort(r) if r.contains("diverges"))));
    }
}

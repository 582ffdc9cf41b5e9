//! ServoStep's stream: attach a session (or open one from the start's goal
//! image), then for each frame decode the image, encode it with E_p and step
//! the session's controller, all on the frame pool ([`super::frames`]);
//! detach on any end so the session survives a dropped stream.
//!
//! A bad message ends the stream with its status (gRPC has no per-message
//! errors); the session keeps the state of the last good frame, so the
//! client reconnects with the same id and continues.

use std::sync::Arc;

use phytac_models::control::ControlModel;
use phytac_proto::v1::{self as pb, servo_request::Msg};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Status, Streaming};

use super::controller::Mode;
use super::frames::{FramePool, Overloaded};
use super::resume::{self, Payload, ResumeError, ResumeKey};
use super::sessions::{Goal, SessionError, SessionStore};
use super::state::{FrameError, FrameInput, GraspPhase, ServoState};
use super::SessionOptions;
use crate::calls::CallSession;
use crate::images::ImageLimits;
use crate::metrics::{Metrics, Work};

/// What a stream needs: the control encoder and the session table.
#[derive(Clone)]
pub struct ServoContext {
    /// E_p, S_scale, A0, B0.
    pub control: Arc<ControlModel>,
    /// The sessions.
    pub sessions: Arc<SessionStore>,
    /// Frame latencies and busy time.
    pub metrics: Arc<Metrics>,
    /// The key resume tokens are signed with; `None`: no tokens.
    pub resume_key: Option<ResumeKey>,
    /// The control weights' identity, bound into tokens.
    pub weights_id: Arc<str>,
    /// Image caps and the decode budget.
    pub images: ImageLimits,
    /// The threads frames are computed on, and their admission.
    pub frames: FramePool,
    /// A frame's budget when it does not carry one.
    pub frame_budget: std::time::Duration,
}

/// Answers of one stream.
pub type CommandStream = ReceiverStream<Result<pb::ServoCommand, Status>>;

/// Keeps a session attached to this stream; detaches it, with the latest
/// servo state, however the stream ends (end of input, client gone, error,
/// server shutdown, task cancelled).
struct Attached {
    sessions: Arc<SessionStore>,
    id: String,
    servo: Option<ServoState>,
    /// The session's options and frames served, for its resume tokens.
    options: SessionOptions,
    frames: u64,
}

impl Drop for Attached {
    fn drop(&mut self) {
        self.sessions.detach(&self.id, self.servo.take());
        tracing::debug!(session = %self.id, "stream detached");
    }
}

impl From<FrameError> for Status {
    fn from(e: FrameError) -> Self {
        match e {
            FrameError::Latent { .. } => Status::internal(e.to_string()),
            _ => Status::invalid_argument(e.to_string()),
        }
    }
}

/// The status that answers a message the server could not read: the
/// codec's OUT_OF_RANGE for a message over `--max-message-bytes` becomes
/// RESOURCE_EXHAUSTED (as the proto promises, and as gRPC's status guide
/// names it), a message that is not valid protobuf INVALID_ARGUMENT;
/// anything else (the client reset the stream) is passed on.
pub fn inbound_error(status: Status) -> Status {
    match status.code() {
        tonic::Code::OutOfRange if status.message().contains("message length too large") => {
            Status::resource_exhausted(format!(
                "message over the server's size limit (--max-message-bytes): {}",
                status.message()
            ))
        }
        tonic::Code::Internal if status.message().starts_with("failed to decode") => {
            Status::invalid_argument(format!("not a valid ServoRequest: {}", status.message()))
        }
        _ => status,
    }
}

/// Longest a taking-over stream waits for the attached one to hand its
/// state back (it finishes the frame it is serving first).
pub const HANDOVER_WAIT: std::time::Duration = std::time::Duration::from_secs(2);

/// The status of a resume token the server does not accept.
fn resume_status(e: ResumeError) -> Status {
    match e {
        ResumeError::Expired(_) => Status::not_found(e.to_string()),
        ResumeError::OtherWeights(_) | ResumeError::OtherVersion(_) => {
            Status::failed_precondition(e.to_string())
        }
        _ => Status::invalid_argument(e.to_string()),
    }
}

/// Budgets above this, ms (a day), are taken as this.
pub const MAX_BUDGET_MS: f64 = 86_400_000.0;

/// Longest a stream's start waits for a frame thread.
pub const START_BUDGET: std::time::Duration = std::time::Duration::from_secs(1);

/// Runs a stream's start-up work (its goal image, its goal's latent) on the
/// frame threads, so that a burst of new streams adds no thread; refused
/// with RESOURCE_EXHAUSTED when no thread frees within [`START_BUDGET`].
async fn on_frame_thread<R: Send + 'static>(
    ctx: &ServoContext,
    job: impl FnOnce() -> Result<R, Status> + Send + 'static,
) -> Result<R, Status> {
    let busy = |over: Overloaded| {
        Status::resource_exhausted(format!("opening the stream: {over}; retry with backoff"))
    };
    let admitted = ctx.frames.admit(START_BUDGET).map_err(busy)?;
    admitted
        .run(move |started| match started {
            Ok(()) => job(),
            Err(over) => Err(busy(over)),
        })
        .await
        .ok_or_else(|| Status::unavailable("the server is stopping (frame pool gone)"))?
}

/// Reads the stream's ServoStart, attaches or opens its session, and spawns
/// the task that answers its frames.
/// `call` learns the session's id once it is attached, for the call log.
pub async fn start(
    ctx: ServoContext,
    mut inbound: Streaming<pb::ServoRequest>,
    call: CallSession,
) -> Result<CommandStream, Status> {
    let first = inbound
        .message()
        .await
        .map_err(inbound_error)?
        .ok_or_else(|| Status::invalid_argument("the stream ended before its ServoStart"))?;
    let start = match first.msg {
        Some(Msg::Start(s)) => s,
        Some(Msg::Frame(_)) => {
            return Err(Status::invalid_argument(
                "the first message must be a ServoStart, not a frame",
            ))
        }
        None => return Err(Status::invalid_argument("msg: required (start or frame)")),
    };
    let (w, h) = (
        ctx.control.config.image_width as u32,
        ctx.control.config.image_height as u32,
    );
    let (id, session) = if start.session_id.is_empty() {
        let options = super::wire::session_options(start.options.as_ref(), "start.options")?;
        let goal = start.goal;
        let images = ctx.images.clone();
        let image = on_frame_thread(&ctx, move || {
            images.decode(goal.as_ref(), "start.goal", w, h)
        })
        .await?;
        ctx.sessions.open_attached(Goal { image }, options)?
    } else {
        if start.goal.is_some() {
            return Err(Status::invalid_argument(
                "start.goal: must be empty with start.session_id (the session has its goal)",
            ));
        }
        if start.options.is_some() {
            return Err(Status::invalid_argument(
                "start.options: must be empty with start.session_id (set them in PredictTactileGoal's session_options)",
            ));
        }
        let id = start.session_id;
        let payload = match (&ctx.resume_key, start.resume_token.is_empty()) {
            (Some(key), false) => Some(
                resume::verify(
                    key,
                    &start.resume_token,
                    &id,
                    &ctx.weights_id,
                    ctx.sessions.ttl(),
                )
                .map_err(resume_status)?,
            ),
            _ => None,
        };
        let attach = || match &payload {
            Some(p) => ctx
                .sessions
                .attach_resumed(&id, p.options, p.frames, p.servo.clone()),
            None => ctx.sessions.attach(&id),
        };
        let session = match attach() {
            Err(SessionError::Busy(_)) if start.take_over => {
                ctx.sessions.request_handover(&id)?;
                let deadline = tokio::time::Instant::now() + HANDOVER_WAIT;
                loop {
                    tokio::time::sleep(std::time::Duration::from_millis(2)).await;
                    match attach() {
                        Err(SessionError::Busy(_)) if tokio::time::Instant::now() < deadline => {}
                        Err(SessionError::Busy(_)) => {
                            return Err(Status::failed_precondition(format!(
                                "session {id:?}: its stream did not hand over within {} ms",
                                HANDOVER_WAIT.as_millis()
                            )))
                        }
                        other => break other?,
                    }
                }
            }
            other => other?,
        };
        (id, session)
    };
    call.set(&id);
    let mut attached = Attached {
        sessions: ctx.sessions.clone(),
        id: id.clone(),
        servo: None,
        options: session.options,
        frames: session.frames,
    };
    let servo = match session.servo {
        Some(s) => s,
        None => {
            let control = ctx.control.clone();
            let goal = session
                .goal
                .ok_or_else(|| Status::internal("session without goal or servo state"))?
                .image;
            let options = session.options;
            on_frame_thread(&ctx, move || -> Result<ServoState, Status> {
                let goal = goal
                    .resize(w, h)
                    .map_err(|e| Status::internal(format!("goal image: {e}")))?;
                let z = control
                    .encode(&[&goal])
                    .map_err(|e| Status::internal(format!("encoding the goal: {e}")))?;
                let z = z.into_iter().next().unwrap_or_default();
                ServoState::new(&control, z, &options)
                    .map_err(|e| Status::failed_precondition(e.to_string()))
            })
            .await?
        }
    };
    attached.servo = Some(servo);
    tracing::debug!(session = %id, "servo stream attached");
    let (tx, rx) = mpsc::channel(8);
    let handover = session.handover.unwrap_or_default();
    tokio::spawn(run(ctx, inbound, attached, tx, handover));
    Ok(ReceiverStream::new(rx))
}

async fn run(
    ctx: ServoContext,
    mut inbound: Streaming<pb::ServoRequest>,
    mut attached: Attached,
    tx: mpsc::Sender<Result<pb::ServoCommand, Status>>,
    handover: Arc<tokio::sync::Notify>,
) {
    loop {
        let next = tokio::select! {
            next = inbound.message() => next,
            () = handover.notified() => {
                let _ = tx
                    .send(Err(Status::aborted(
                        "session taken over by a newer ServoStep stream (take_over)",
                    )))
                    .await;
                break;
            }
        };
        let msg = match next {
            Ok(Some(m)) => m,
            Ok(None) => break,
            Err(status) => {
                // An over-size or undecodable frame is answered, as every
                // frame is; a stream the client reset has no one to answer.
                let _ = tx.send(Err(inbound_error(status))).await;
                break;
            }
        };
        let t0 = std::time::Instant::now();
        let answer = serve_frame(&ctx, &mut attached, msg).await;
        ctx.metrics.record_servo_frame(t0.elapsed());
        let last = answer.is_err();
        if tx.send(answer).await.is_err() || last {
            break;
        }
    }
}

/// The answer to a frame the pool refused: nothing computed, the state as
/// it was; the session is still touched (it is alive).
fn skipped(
    ctx: &ServoContext,
    attached: &Attached,
    step: u64,
    over: Overloaded,
) -> pb::ServoCommand {
    ctx.metrics.record_servo_skipped();
    let _ = ctx.sessions.touch_frame(&attached.id);
    pb::ServoCommand {
        step,
        delta_u_mm: 0.0,
        mode: pb::ServoMode::Skipped as i32,
        reason: format!("RESOURCE_EXHAUSTED: {over}"),
        session_id: attached.id.clone(),
        ..Default::default()
    }
}

async fn serve_frame(
    ctx: &ServoContext,
    attached: &mut Attached,
    msg: pb::ServoRequest,
) -> Result<pb::ServoCommand, Status> {
    let frame = match msg.msg {
        Some(Msg::Frame(f)) => f,
        Some(Msg::Start(_)) => {
            return Err(Status::invalid_argument(
                "a stream has one ServoStart, its first message",
            ))
        }
        None => return Err(Status::invalid_argument("msg: required (start or frame)")),
    };
    let budget = match frame.budget_ms {
        None => ctx.frame_budget,
        Some(ms) if ms.is_finite() && ms >= 0.0 => {
            if ms == 0.0 {
                ctx.frame_budget
            } else {
                // Beyond a day is as good as unbounded (and stays within
                // what a Duration holds).
                std::time::Duration::from_secs_f64(ms.min(MAX_BUDGET_MS) / 1e3)
            }
        }
        Some(ms) => {
            return Err(Status::invalid_argument(format!(
            "frame.budget_ms: {ms} (must be finite and ≥ 0; 0 or unset means the server's {} ms)",
            ctx.frame_budget.as_secs_f64() * 1e3
        )))
        }
    };
    let state = attached
        .servo
        .take()
        .ok_or_else(|| Status::internal("servo state missing"))?;
    // Refuse what the state refuses before paying for the image.
    if let Some(last) = state.last_step().filter(|&l| frame.step <= l) {
        attached.servo = Some(state);
        return Err(FrameError::OutOfOrder {
            step: frame.step,
            last,
        }
        .into());
    }
    let control = ctx.control.clone();
    let images = ctx.images.clone();
    let (w, h) = (
        control.config.image_width as u32,
        control.config.image_height as u32,
    );
    let phase = match pb::GraspPhase::try_from(frame.phase) {
        Ok(pb::GraspPhase::Unspecified | pb::GraspPhase::Closing) => GraspPhase::Closing,
        Ok(pb::GraspPhase::Preload) => GraspPhase::Preload,
        Ok(pb::GraspPhase::Lifting) => GraspPhase::Lifting,
        Err(_) => {
            attached.servo = Some(state);
            return Err(Status::invalid_argument(format!(
                "frame.phase: unknown value {} (CLOSING 1, LIFTING 2, PRELOAD 3)",
                frame.phase
            )));
        }
    };
    let (step, feedback_mm, accel_mps2, command_mm, image) = (
        frame.step,
        frame.feedback_mm,
        frame.accel_mps2,
        frame.command_mm,
        frame.image,
    );
    let admitted = match ctx.frames.admit(budget) {
        Ok(a) => a,
        Err(over) => {
            attached.servo = Some(state);
            return Ok(skipped(ctx, attached, step, over));
        }
    };
    let t0 = std::time::Instant::now();
    let ran = admitted
        .run(move |started| {
            let mut state = state;
            if let Err(over) = started {
                return (state, Err(over));
            }
            let image = match images.decode(image.as_ref(), "frame.image", w, h) {
                // The decode budget is full: over capacity, like a full
                // queue, so the frame is skipped, not the stream ended.
                Err(e) if e.code() == tonic::Code::ResourceExhausted => {
                    return (state, Err(Overloaded::DecodeBudget));
                }
                other => other,
            };
            let answer = (|| {
                let image = image?;
                let z = control
                    .encode(&[&image])
                    .map_err(|e| Status::internal(format!("encoding the frame: {e}")))?;
                let z = z.into_iter().next().unwrap_or_default();
                let input = FrameInput {
                    latent: &z,
                    image: &image,
                    feedback_mm,
                    step,
                    phase,
                    accel_mps2,
                    command_mm,
                };
                Ok::<_, Status>(state.frame(&control, input)?)
            })();
            (state, Ok(answer))
        })
        .await;
    let Some((state, computed)) = ran else {
        return Err(Status::internal(
            "computing the frame failed (a server fault, logged); open a new session",
        ));
    };
    let answer = match computed {
        Ok(answer) => answer,
        Err(over) => {
            attached.servo = Some(state);
            return Ok(skipped(ctx, attached, step, over));
        }
    };
    ctx.metrics.record_busy(Work::Servo, t0.elapsed());
    attached.servo = Some(state);
    let answer = answer?;
    ctx.sessions.touch_frame(&attached.id)?;
    attached.frames += 1;
    let resume_token = match (&ctx.resume_key, &attached.servo) {
        (Some(key), Some(servo)) => resume::issue(
            key,
            Payload {
                session_id: attached.id.clone(),
                weights: ctx.weights_id.to_string(),
                issued_ms: 0,
                options: attached.options,
                frames: attached.frames,
                servo: servo.clone(),
            },
        ),
        _ => Vec::new(),
    };
    let (mode, reason) = match &answer.command.mode {
        Mode::Servo => (pb::ServoMode::Servo, String::new()),
        Mode::Hold => (pb::ServoMode::Hold, String::new()),
        Mode::Abort(r) => (pb::ServoMode::Abort, r.clone()),
        Mode::Tighten(r) => (pb::ServoMode::Tighten, r.clone()),
        Mode::Relax(r) => (pb::ServoMode::Relax, r.clone()),
    };
    let tightenings = answer.slip.map(|r| r.tightenings);
    let slip = answer.slip.map(|r| pb::SlipEstimate {
        shift_x_mm: r.shift_mm.0,
        // Image y runs down; the pad's y, toward the fingertip, up.
        shift_y_mm: -r.shift_mm.1,
        twist_deg: -r.twist_rad.to_degrees(),
        unexplained_mm: r.unexplained_mm,
        compliance_ratio: r.compliance_ratio,
        tightenings: tightenings.unwrap_or(0),
    });
    Ok(pb::ServoCommand {
        step,
        delta_u_mm: answer.command.delta_u_mm,
        error: answer.command.error,
        mode: mode as i32,
        reason,
        session_id: attached.id.clone(),
        estimated_force_n: answer.force_n,
        error_vector: answer.error_vector,
        resume_token,
        slip,
    })
}

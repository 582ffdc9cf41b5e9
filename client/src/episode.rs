//! One Phy-Tac grasp, closed loop, on the simulated gripper against a
//! phytac server: the planner proposes top-down candidates from a noisy
//! view, **RankGrasps** re-ranks them, the gripper closes to first contact,
//! **PredictTactileGoal** predicts the force-optimal imprint and opens a
//! session, **ServoStep** drives the gripper at 40 Hz frame by frame until
//! HOLD, the fingers settle, and the object is lifted frame by frame on the
//! same stream: the server watches the lift's frames for slip and answers
//! tightenings (or, with the blind lift, holds the opening).
//!
//! The simulator is the judge: the true slip force under the lift, the
//! final normal force and the lift's slide, rotation and drop come from its
//! physics ([`crate::sim::lift`]), never from anything the server says.

use std::sync::Arc;

use anyhow::{bail, Context};
use phytac_image::RgbImage;
use phytac_models::phy_ldm::PhyLdm;
use phytac_proto::v1::{self as pb, phytac_client::PhytacClient};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;

use crate::sim::{
    contact::GraspContact,
    grasp_physics::{self, Load, Outcome},
    lift::{lift_profile, render_lift, LiftFrame, LiftGeometry, LiftParams, LiftState},
    sensor::{render, SensorNoise, SensorParams},
    trial::{draw_trial, Gripper, GripperParams, Scene, TrialPlan},
};

/// The lift's trajectory: the arm's acceleration ramps to the trial's
/// peak, holds, ramps back and coasts ([`lift_profile`]), in frames.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LiftPlan {
    /// Frames of each ramp (up and down).
    pub ramp: u32,
    /// Frames at the peak.
    pub hold: u32,
    /// Frames at constant speed after.
    pub coast: u32,
}

impl Default for LiftPlan {
    fn default() -> Self {
        // 0.6 s in all: 100 ms up, 100 ms at the peak, 100 ms down,
        // 300 ms at speed: several of the gripper's time constants after
        // the acceleration ends, so that a grip relaxed then shows in the
        // judged lift whether it still holds (docs/simulator.md).
        Self {
            ramp: 4,
            hold: 4,
            coast: 12,
        }
    }
}

/// Where the servo's goal image comes from.
#[derive(Debug, Clone)]
pub enum GoalSource {
    /// PredictTactileGoal (the method).
    Predicted,
    /// The simulator's own frame at 1.1·F_slip (an oracle: separates the
    /// servo's quality from the goal model's).
    Oracle,
    /// That frame put through this goal model's VAE and goal decoding
    /// (`x_c + D(E(x_s)) − D(E(x_c))`, [`PhyLdm::round_trip`]), run in the
    /// client: the goal a perfect diffusion model would predict, so what
    /// the VAE alone leaves the servo.
    OracleThroughVae(Arc<PhyLdm>),
}

/// Settings of one grasp.
#[derive(Debug, Clone)]
pub struct EpisodeConfig {
    /// The tactile sensor (resolution included).
    pub sensor: SensorParams,
    /// The gripper.
    pub gripper: GripperParams,
    /// Planner candidates drawn and re-ranked.
    pub candidates: usize,
    /// Closing speed before contact, mm per frame.
    pub approach_step_mm: f64,
    /// The gripper's contact detection: first contact is the first frame
    /// whose normal force exceeds this, N (current-based detection of a
    /// small electric gripper resolves a few tens of mN).
    pub contact_force_n: f64,
    /// Most servo frames before giving up (80 = 2 s at 40 Hz).
    pub max_servo_frames: u32,
    /// Frames streamed after HOLD while the fingers settle, before lifting.
    pub settle_frames: u32,
    /// PRELOAD frames streamed after those, the arm still, while the
    /// fingers follow the server's anticipatory raise (6 = 150 ms, 2.5 of
    /// the gripper's time constants: 92 % of the raise in place); 0 lifts
    /// straight from HOLD, and the raise comes at the lift's first frame,
    /// with the load already on the pads.
    pub preload_frames: u32,
    /// The lift's trajectory.
    pub lift: LiftPlan,
    /// What the server does through the lift.
    pub lift_policy: pb::LiftPolicy,
    /// The simulator's slip and drop judgement.
    pub lift_physics: LiftParams,
    /// ServoOptions.lift_margin asked of the server (`None`: its default).
    pub lift_margin: Option<f64>,
    /// ServoOptions.lift_margin_kept asked of the server (`None`: its
    /// default).
    pub lift_margin_kept: Option<f64>,
    /// ServoOptions.tighten_ratio asked of the server (`None`: its
    /// default).
    pub tighten_ratio: Option<f64>,
    /// Tell the server a force limit (ServoOptions.max_force_n) of this
    /// share of the object's damage force, as a robot that knows its
    /// objects' crush forces would (`None`: no limit sent).
    pub known_damage_share: Option<f64>,
    /// W_p's δ asked of RankGrasps (the paper's other weights kept);
    /// `None`: the server's default. δ = 1 ranks by the planner's S alone.
    pub rank_delta: Option<f64>,
    /// DDIM steps of the goal; `None` leaves them to the server's default.
    pub ddim_steps: Option<u32>,
    /// Draws averaged into the predicted goal; `None` leaves it to the
    /// server's default.
    pub goal_samples: Option<u32>,
    /// The goal's origin.
    pub goal: GoalSource,
    /// Predict the goal a second time, from the servo's own frame, once D
    /// first falls to this (predicted goals only; `None`: never). See
    /// [`run_episode`].
    pub refresh_goal_below: Option<f64>,
    /// Perception noise of the point cloud the planner sees, mm (σ).
    pub cloud_noise_mm: f64,
    /// Give PredictTactileGoal RankGrasps' lever arm of the cloud's
    /// centroid (off: the model's "unknown", as for the real sample).
    pub pass_lever_arm: bool,
    /// Keep every servo frame's image in the result.
    pub record_frames: bool,
}

impl Default for EpisodeConfig {
    fn default() -> Self {
        Self {
            sensor: SensorParams::default(),
            gripper: GripperParams::default(),
            candidates: 4,
            approach_step_mm: 0.25,
            contact_force_n: 0.02,
            max_servo_frames: 80,
            settle_frames: 8,
            preload_frames: 6,
            lift: LiftPlan::default(),
            lift_policy: pb::LiftPolicy::SlipAware,
            lift_physics: LiftParams::default(),
            lift_margin: None,
            lift_margin_kept: None,
            tighten_ratio: None,
            known_damage_share: None,
            rank_delta: None,
            ddim_steps: None,
            goal_samples: None,
            goal: GoalSource::Predicted,
            refresh_goal_below: None,
            cloud_noise_mm: 0.2,
            pass_lever_arm: true,
            record_frames: false,
        }
    }
}

impl EpisodeConfig {
    /// The servo session's options for a grasp of `scene`: the server's
    /// defaults but for the lift policy, what this configuration asks of
    /// the lift, and the force limit the robot knows.
    pub fn servo_options(&self, scene: &Scene) -> pb::ServoOptions {
        pb::ServoOptions {
            lift_policy: self.lift_policy as i32,
            lift_margin: self.lift_margin,
            lift_margin_kept: self.lift_margin_kept,
            tighten_ratio: self.tighten_ratio,
            max_force_n: self
                .known_damage_share
                .map(|share| share * scene.spec.damage_force),
            pad: Some(pb::PadGeometry {
                width_mm: self.sensor.pad_width,
                height_mm: self.sensor.pad_height,
            }),
            ..Default::default()
        }
    }
}

/// The server's answer to a lift frame.
#[derive(Debug, Clone, PartialEq)]
pub struct LiftAnswer {
    /// Mode answered.
    pub mode: pb::ServoMode,
    /// Δu answered, mm.
    pub delta_u_mm: f64,
    /// Why, for TIGHTEN and ABORT.
    pub reason: String,
    /// The slip detector's reading.
    pub slip: Option<pb::SlipEstimate>,
}

/// One servo frame as the client saw it.
#[derive(Debug, Clone, PartialEq)]
pub struct ServoFrame {
    /// Step index sent.
    pub step: u64,
    /// D answered.
    pub error: f64,
    /// Δu answered, mm.
    pub delta_u_mm: f64,
    /// Mode answered.
    pub mode: pb::ServoMode,
    /// True normal force at the frame, N.
    pub force_n: f64,
    /// The server's estimate of it, N.
    pub estimated_force_n: f64,
    /// The error vector e answered (D is its norm).
    pub error_vector: Vec<f64>,
    /// Gripper feedback, mm.
    pub feedback_mm: f64,
}

/// What one grasp did.
#[derive(Debug, Clone)]
pub struct EpisodeResult {
    /// Object name.
    pub object: String,
    /// Category folder.
    pub category: String,
    /// The candidate RankGrasps put first (index among the planner's).
    pub chosen: usize,
    /// Its lever arm as RankGrasps estimates it, mm.
    pub lever_arm_mm: f64,
    /// True slip force under the lift, N.
    pub slip_force_n: f64,
    /// Normal force after the servo and settling, before the lift, N.
    pub hold_force_n: f64,
    /// Normal force at the end of the lift (after any tightening), N.
    pub final_force_n: f64,
    /// The server's answers to the PRELOAD frames before the lift.
    pub preload: Vec<LiftAnswer>,
    /// Every lift frame as the simulator judged it, with the server's
    /// answer to it (none when the lift ran without the server).
    pub lift: Vec<(LiftFrame, Option<LiftAnswer>)>,
    /// Tightenings the server answered, in the preload (its anticipatory
    /// raise) and in the lift.
    pub tightenings: u32,
    /// The lift frame (from 1; 0 for the preload) of the first
    /// tightening, and its reason.
    pub first_tightening: Option<(u32, String)>,
    /// With tightenings: whether the same lift without them would have
    /// held (a false tightening).
    pub would_have_held: Option<bool>,
    /// The force reached the object's damage force.
    pub damaged: bool,
    /// Servo frames until the first HOLD.
    pub frames_to_hold: Option<u32>,
    /// The mode the servo ended in, and its reason when ABORT.
    pub end_mode: pb::ServoMode,
    /// ABORT's reason.
    pub reason: String,
    /// Every servo frame.
    pub frames: Vec<ServoFrame>,
    /// The lift's outcome (docs/simulator.md).
    pub outcome: Outcome,
    /// Frames before contact.
    pub approach_frames: u32,
    /// The first-contact frame, the goal, and the final frame (for
    /// pictures).
    pub images: [RgbImage; 3],
    /// Every servo frame's image, when recorded.
    pub frame_images: Vec<RgbImage>,
    /// Goal-prediction latency, ms.
    pub goal_ms: f64,
    /// The servo frame whose image the refreshed goal was predicted from,
    /// and that prediction's latency in ms.
    pub refreshed: Option<(u64, f64)>,
}

impl EpisodeResult {
    /// F_final / F_slip.
    pub fn force_ratio(&self) -> f64 {
        self.final_force_n / self.slip_force_n
    }

    /// Final force within [1.0, 1.3]·F_slip.
    pub fn force_in_band(&self) -> bool {
        (1.0..=1.3).contains(&self.force_ratio())
    }
}

fn status(rpc: &str) -> impl FnOnce(tonic::Status) -> anyhow::Error + '_ {
    move |s| anyhow::anyhow!("{rpc} failed: {}: {}", s.code(), s.message())
}

/// The object's surface as a noisy point cloud (normals left for the
/// server to estimate), as a depth camera would give it.
fn noisy_cloud(scene: &Scene, sigma: f64, rng: &mut ChaCha8Rng) -> pb::PointCloud {
    let mut positions = Vec::with_capacity(scene.cloud.points().len() * 3);
    for p in scene.cloud.points().iter().step_by(4) {
        for c in [p.x, p.y, p.z] {
            let n: f64 = (0..3).map(|_| rng.random::<f64>() - 0.5).sum::<f64>() * 2.0 * sigma;
            positions.push((c + n) as f32);
        }
    }
    pb::PointCloud {
        positions,
        normals: Vec::new(),
    }
}

fn raw(img: &RgbImage) -> Option<pb::Image> {
    Some(pb::Image {
        data: Some(pb::image::Data::Raw(pb::RawImage {
            width: img.width,
            height: img.height,
            channels: 3,
            data: img.data.clone(),
        })),
    })
}

/// The simulated rig of one grasp: contact model, gripper, sensor noise.
struct Rig<'a> {
    contact: GraspContact,
    gripper: Gripper,
    noise: SensorNoise,
    sensor: &'a SensorParams,
}

impl<'a> Rig<'a> {
    /// The rig of one trial, the gripper open 1.5 mm wider than the
    /// object, and the trial's true slip closure and force under the
    /// lift's peak (`None` when no closure holds).
    fn for_trial(
        scene: &Scene,
        cfg: &'a EpisodeConfig,
        plan: &TrialPlan,
        seed: u64,
    ) -> (Self, Option<(f64, f64)>) {
        let contact = scene.contact(&plan.actual, &cfg.sensor);
        let load = scene.load(&plan.actual, plan.friction);
        let slip = grasp_physics::slip_force(&contact, &load, plan.lift_accel, 15.0);
        let rig = Rig {
            gripper: Gripper::new(cfg.gripper, contact.object_width + 1.5),
            contact,
            noise: SensorNoise::new(&cfg.sensor, seed),
            sensor: &cfg.sensor,
        };
        (rig, slip)
    }

    /// Advances one tick; returns the left pad's frame and the true force.
    fn tick(&mut self) -> (RgbImage, f64) {
        let balance = self.gripper.step(&self.contact);
        let img = render(
            self.sensor,
            &self.contact.left.gel_indentation(balance.delta_left),
            &mut self.noise,
        );
        (img, balance.force)
    }

    fn closure(&self) -> f64 {
        (self.contact.object_width - self.gripper.feedback).max(0.0)
    }

    /// Closes by `cfg.approach_step_mm` a frame until the force passes
    /// `cfg.contact_force_n`, then holds the command at the contact
    /// opening; returns the first-contact frame and the frames it took.
    fn approach(&mut self, cfg: &EpisodeConfig, scene: &Scene) -> anyhow::Result<(RgbImage, u32)> {
        let mut frames = 0;
        let first_contact = loop {
            self.gripper.command -= cfg.approach_step_mm;
            let (img, force) = self.tick();
            frames += 1;
            if force > cfg.contact_force_n {
                break img;
            }
            if frames > 400 {
                bail!("{}: no contact after 400 approach frames", scene.spec.name);
            }
        };
        self.gripper.command = self.gripper.feedback;
        Ok((first_contact, frames))
    }

    /// The preload and the lift, frame by frame. With `stream`, first
    /// `preload_frames` PRELOAD frames with the arm still (the server
    /// raises the grip for the lift), then the lift: the arm follows
    /// `accel`, the simulator judges slip and drop, each frame is rendered
    /// and, with `stream`, sent as a LIFTING frame whose answer moves the
    /// gripper (a tightening) or ends the grasp (ABORT: the robot lets go).
    async fn lift(
        &mut self,
        load: &Load,
        accel: &[f64],
        preload_frames: u32,
        mut physics: LiftState,
        mut stream: Option<(&mut ServoStream, &mut u64)>,
    ) -> anyhow::Result<LiftRun> {
        let mut run = LiftRun {
            preload: Vec::new(),
            frames: Vec::new(),
            tightenings: 0,
            first_tightening: None,
            max_force_n: 0.0,
            aborted: false,
            state: physics,
            last_image: None,
        };
        if let Some((stream, step)) = stream.as_mut() {
            for _ in 0..preload_frames {
                let (image, force) = self.tick();
                run.max_force_n = run.max_force_n.max(force);
                let answer = self
                    .exchange(stream, step, &image, pb::GraspPhase::Preload, 0.0)
                    .await?;
                self.apply(&answer, &mut run, 0);
                run.preload.push(answer);
                run.last_image = Some(image);
                if run.aborted {
                    return Ok(run);
                }
            }
        }
        for (k, &a) in accel.iter().enumerate() {
            let balance = self.gripper.step(&self.contact);
            let (frame, poses) =
                physics.step(&self.contact, &balance, load, a, self.gripper.params.tick_s);
            run.max_force_n = run.max_force_n.max(balance.force);
            let image = render_lift(
                self.sensor,
                &self.contact.left.gel_indentation(balance.delta_left),
                frame.cop_mm,
                &poses,
                frame.dropped,
                &mut self.noise,
            );
            let mut mode = None;
            if let Some((stream, step)) = stream.as_mut() {
                let answer = self
                    .exchange(stream, step, &image, pb::GraspPhase::Lifting, a)
                    .await?;
                self.apply(&answer, &mut run, k as u32 + 1);
                mode = Some(answer);
            }
            run.frames.push((frame, mode));
            run.last_image = Some(image);
            if frame.dropped || run.aborted {
                break;
            }
        }
        run.state = physics;
        Ok(run)
    }

    /// Sends `image` as the next frame (`step` advanced) in `phase` at arm
    /// acceleration `accel`, with the gripper's feedback and command, and
    /// reads the server's answer.
    async fn exchange(
        &self,
        stream: &mut ServoStream,
        step: &mut u64,
        image: &RgbImage,
        phase: pb::GraspPhase,
        accel: f64,
    ) -> anyhow::Result<LiftAnswer> {
        *step += 1;
        let cmd = stream
            .frame(pb::TactileFrame {
                step: *step,
                image: raw(image),
                feedback_mm: self.gripper.feedback,
                phase: phase as i32,
                accel_mps2: accel,
                budget_ms: Some(SIMULATED_FRAME_BUDGET_MS),
                command_mm: Some(self.gripper.command),
            })
            .await?;
        Ok(LiftAnswer {
            mode: pb::ServoMode::try_from(cmd.mode).unwrap_or(pb::ServoMode::Unspecified),
            delta_u_mm: cmd.delta_u_mm,
            reason: cmd.reason,
            slip: cmd.slip,
        })
    }

    /// Applies a preload or lift answer as the robot would: a TIGHTEN (or
    /// any Δu) moves the command, ABORT lets go. `frame` is the lift frame
    /// from 1, 0 for the preload.
    fn apply(&mut self, answer: &LiftAnswer, run: &mut LiftRun, frame: u32) {
        match answer.mode {
            pb::ServoMode::Tighten => {
                run.tightenings += 1;
                run.first_tightening
                    .get_or_insert((frame, answer.reason.clone()));
                self.gripper.command += answer.delta_u_mm;
            }
            pb::ServoMode::Abort => run.aborted = true,
            _ => self.gripper.command += answer.delta_u_mm,
        }
    }
}

/// What a lift left.
struct LiftRun {
    preload: Vec<LiftAnswer>,
    frames: Vec<(LiftFrame, Option<LiftAnswer>)>,
    tightenings: u32,
    first_tightening: Option<(u32, String)>,
    max_force_n: f64,
    /// The server answered ABORT: the robot opened the gripper.
    aborted: bool,
    state: LiftState,
    last_image: Option<RgbImage>,
}

/// The same lift with the gripper left alone: would it have held? Physics
/// only (no frames rendered or sent).
fn lift_untouched(
    contact: &GraspContact,
    mut gripper: Gripper,
    load: &Load,
    accel: &[f64],
    mut physics: LiftState,
) -> bool {
    for &a in accel {
        let balance = gripper.step(contact);
        let (frame, _) = physics.step(contact, &balance, load, a, gripper.params.tick_s);
        if frame.dropped {
            break;
        }
    }
    physics.stable()
}

/// Runs one grasp of `scene`. `rng` draws the planner's candidates, the
/// friction of the day and the lift; `seed` the sensor noise and the goal's
/// DDIM noise. Fails on a transport error or a server refusal; a grasp that
/// fails physically is a result, not an error.
///
/// With [`EpisodeConfig::refresh_goal_below`], the first SERVO frame whose D
/// is at most that value ends the stream and its session, the goal is
/// predicted again from that frame (same conditions and seed, the current
/// command) while the gripper holds still, and a new stream drives the new
/// session. The wait, rounded up to whole 40 Hz frames, is skipped in the
/// step indices and counts against `max_servo_frames`.
pub async fn run_episode(
    client: &mut PhytacClient<Channel>,
    scene: &Scene,
    cfg: &EpisodeConfig,
    rng: &mut ChaCha8Rng,
    seed: u64,
) -> anyhow::Result<EpisodeResult> {
    let ranked = rank(client, scene, cfg, rng).await?;
    let plan = ranked.plan;
    let (mut rig, slip) = Rig::for_trial(scene, cfg, &plan, seed);
    let slip_force_n = slip.map_or(f64::INFINITY, |(_, f)| f);

    let (first_contact, approach_frames) = rig.approach(cfg, scene)?;
    let query = GoalQuery {
        depth: &ranked.depth,
        lever_arm_mm: cfg.pass_lever_arm.then_some(ranked.lever_arm_mm),
        scene,
        cfg,
        seed,
    };
    let t_goal = std::time::Instant::now();
    let (start, goal_image) = goal(client, &query, &rig, &first_contact, slip).await?;
    let goal_ms = t_goal.elapsed().as_secs_f64() * 1e3;
    let (servo, stream) = servo(client, &mut rig, start, &query).await?;

    // A session that reached HOLD lifts with the server watching; one that
    // ran out of frames lifts anyway (what a robot does at its timeout),
    // without it; ABORT lifts nothing.
    let mut stream = stream;
    let mut last_step = servo.last_step;
    let lifts = servo.end_mode != pb::ServoMode::Abort;
    let watched = match stream.as_mut() {
        Some(s) if servo.frames_to_hold.is_some() => Some((s, &mut last_step)),
        _ => None,
    };
    let judged = lift_and_judge(&mut rig, scene, cfg, &plan, slip_force_n, lifts, watched).await?;
    if let Some(s) = stream {
        s.close(client).await?;
    }
    let (end_mode, reason) = if judged.aborted {
        (pb::ServoMode::Abort, "aborted in the lift".to_string())
    } else {
        (servo.end_mode, servo.reason)
    };
    Ok(EpisodeResult {
        object: scene.spec.name.clone(),
        category: scene.spec.category.folder().to_string(),
        chosen: ranked.chosen,
        lever_arm_mm: ranked.lever_arm_mm,
        slip_force_n,
        hold_force_n: judged.hold_force_n,
        final_force_n: judged.final_force_n,
        preload: judged.preload,
        lift: judged.frames,
        tightenings: judged.tightenings,
        first_tightening: judged.first_tightening,
        would_have_held: judged.would_have_held,
        damaged: judged.damaged,
        frames_to_hold: servo.frames_to_hold,
        end_mode,
        reason,
        frames: servo.frames,
        outcome: judged.outcome,
        approach_frames,
        images: [
            first_contact,
            servo.refreshed_goal.unwrap_or(goal_image),
            judged.last_image.unwrap_or(servo.frame),
        ],
        frame_images: servo.frame_images,
        goal_ms,
        refreshed: servo.refreshed,
    })
}

/// What the lift and the simulator's judgement of it leave.
struct Judged {
    hold_force_n: f64,
    final_force_n: f64,
    preload: Vec<LiftAnswer>,
    frames: Vec<(LiftFrame, Option<LiftAnswer>)>,
    tightenings: u32,
    first_tightening: Option<(u32, String)>,
    would_have_held: Option<bool>,
    damaged: bool,
    outcome: Outcome,
    last_image: Option<RgbImage>,
    /// The server answered ABORT in the preload or the lift.
    aborted: bool,
}

/// Lifts the grasp in hand along the trial's lift (when `lifts`; an
/// aborted grasp lifts nothing), with the server watching on `watched`,
/// and judges it: SuG (not dropped, not let go), StG (no slide or turn past
/// the simulator's limits), FOSG (stable, undamaged, final force at most
/// 1.3·F_slip), and for a tightened lift whether it would have held
/// untouched.
async fn lift_and_judge(
    rig: &mut Rig<'_>,
    scene: &Scene,
    cfg: &EpisodeConfig,
    plan: &TrialPlan,
    slip_force_n: f64,
    lifts: bool,
    watched: Option<(&mut ServoStream, &mut u64)>,
) -> anyhow::Result<Judged> {
    let load = scene.load(&plan.actual, plan.friction);
    let hold_force_n = rig.contact.balance(rig.closure()).force;
    let accel = lift_profile(
        plan.lift_accel,
        cfg.lift.ramp,
        cfg.lift.hold,
        cfg.lift.coast,
    );
    let physics = LiftState::new(
        cfg.lift_physics,
        LiftGeometry::new(&plan.actual, &scene.spec.center_of_mass),
    );
    let gripper_at_lift = rig.gripper;
    let lift = if lifts {
        Some(
            rig.lift(&load, &accel, cfg.preload_frames, physics, watched)
                .await?,
        )
    } else {
        None
    };
    let final_force_n = rig.contact.balance(rig.closure()).force;
    let Some(l) = lift else {
        return Ok(Judged {
            hold_force_n,
            final_force_n,
            preload: Vec::new(),
            frames: Vec::new(),
            tightenings: 0,
            first_tightening: None,
            would_have_held: None,
            damaged: false,
            outcome: Outcome {
                success: false,
                stable: false,
                force_optimal: false,
            },
            last_image: None,
            aborted: false,
        });
    };
    let success = !l.aborted && !l.state.dropped();
    let stable = success && l.state.stable();
    let damaged = l.max_force_n.max(hold_force_n) >= scene.spec.damage_force;
    let would_have_held = (l.tightenings > 0)
        .then(|| lift_untouched(&rig.contact, gripper_at_lift, &load, &accel, physics));
    Ok(Judged {
        hold_force_n,
        final_force_n,
        preload: l.preload,
        frames: l.frames,
        tightenings: l.tightenings,
        first_tightening: l.first_tightening,
        would_have_held,
        damaged,
        outcome: Outcome {
            success,
            stable,
            force_optimal: stable && !damaged && final_force_n <= 1.3 * slip_force_n,
        },
        last_image: l.last_image,
        aborted: l.aborted,
    })
}

/// The grasp experiment's baselines: the planner's top candidate by its
/// score S, closed without tactile feedback, lifted without a server.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Baseline {
    /// Close to first contact, then a fixed squeeze of this many mm (the
    /// paper's GraspNet row).
    PlannerOnly {
        /// The squeeze past first contact, mm.
        squeeze_mm: f64,
    },
    /// Close to one constant grip force, N (a force-controlled gripper).
    FixedForce {
        /// The force, N.
        force_n: f64,
    },
}

/// Frames a baseline's gripper settles after its last command, before the
/// lift: five of its 60 ms time constants.
const BASELINE_SETTLE_FRAMES: u32 = 12;

/// The budget a simulated episode gives each frame, ms: the simulator
/// waits for every answer (its clock stands still meanwhile), so a frame
/// that waits for a busy server is late in wall time only, and is never
/// to be skipped; an episode's outcome must not depend on the machine's
/// load.
pub const SIMULATED_FRAME_BUDGET_MS: f64 = 600_000.0;

/// One grasp of `scene` by a baseline, on the same trial `run_episode`
/// draws from the same `rng` (candidates, friction, lift) and `seed`
/// (sensor noise). No server is called.
pub async fn run_baseline(
    scene: &Scene,
    cfg: &EpisodeConfig,
    rng: &mut ChaCha8Rng,
    seed: u64,
    baseline: Baseline,
) -> anyhow::Result<EpisodeResult> {
    let plans = draw_candidates(scene, cfg, rng)?;
    let (chosen, plan) = plans
        .iter()
        .copied()
        .enumerate()
        .max_by(|a, b| a.1.planned.score.total_cmp(&b.1.planned.score))
        .context("the planner found no grasp")?;
    let (mut rig, slip) = Rig::for_trial(scene, cfg, &plan, seed);
    let slip_force_n = slip.map_or(f64::INFINITY, |(_, f)| f);
    let (first_contact, approach_frames) = rig.approach(cfg, scene)?;
    match baseline {
        Baseline::PlannerOnly { squeeze_mm } => rig.gripper.command -= squeeze_mm,
        Baseline::FixedForce { force_n } => {
            // The command whose servo force balances `force_n` at the
            // closure that gives it.
            let f = force_n.min(rig.gripper.params.force_limit);
            let closure = rig.contact.closure_for_force(f);
            rig.gripper.command =
                rig.contact.object_width - closure - f / rig.gripper.params.servo_stiffness;
        }
    }
    for _ in 0..BASELINE_SETTLE_FRAMES {
        rig.gripper.step(&rig.contact);
    }
    let judged = lift_and_judge(&mut rig, scene, cfg, &plan, slip_force_n, true, None).await?;
    let last = judged
        .last_image
        .clone()
        .unwrap_or_else(|| first_contact.clone());
    Ok(EpisodeResult {
        object: scene.spec.name.clone(),
        category: scene.spec.category.folder().to_string(),
        chosen,
        lever_arm_mm: scene.load(&plan.actual, plan.friction).lever_arm,
        slip_force_n,
        hold_force_n: judged.hold_force_n,
        final_force_n: judged.final_force_n,
        preload: Vec::new(),
        lift: judged.frames,
        tightenings: 0,
        first_tightening: None,
        would_have_held: None,
        damaged: judged.damaged,
        frames_to_hold: None,
        end_mode: pb::ServoMode::Unspecified,
        reason: String::new(),
        frames: Vec::new(),
        outcome: judged.outcome,
        approach_frames,
        images: [first_contact.clone(), first_contact, last],
        frame_images: Vec::new(),
        goal_ms: 0.0,
        refreshed: None,
    })
}

/// The pose RankGrasps chose among the planner's candidates, with what the
/// goal request needs of it.
struct Ranked {
    /// The chosen candidate's plan (the pose planned and the pose reached).
    plan: TrialPlan,
    /// Its index among the candidates sent.
    chosen: usize,
    /// The left finger's contact-depth map, as RankGrasps returned it.
    depth: pb::ContactDepthImage,
    /// Its lever arm about the closing axis, mm.
    lever_arm_mm: f64,
}

/// The planner's `cfg.candidates` top-down candidates of one trial. The
/// trial's friction and lift are one draw (the first candidate's), shared
/// by every candidate: what differs between them is the pose alone.
pub fn draw_candidates(
    scene: &Scene,
    cfg: &EpisodeConfig,
    rng: &mut ChaCha8Rng,
) -> anyhow::Result<Vec<TrialPlan>> {
    let mut plans: Vec<TrialPlan> = Vec::new();
    for _ in 0..cfg.candidates.max(1) * 8 {
        if plans.len() == cfg.candidates.max(1) {
            break;
        }
        if let Some(p) = draw_trial(scene, rng) {
            plans.push(p);
        }
    }
    let Some(first) = plans.first().copied() else {
        bail!("{}: the planner found no grasp", scene.spec.name);
    };
    for p in &mut plans {
        p.friction = first.friction;
        p.lift_accel = first.lift_accel;
    }
    Ok(plans)
}

/// The planner's candidates from a noisy view, re-ranked by RankGrasps.
async fn rank(
    client: &mut PhytacClient<Channel>,
    scene: &Scene,
    cfg: &EpisodeConfig,
    rng: &mut ChaCha8Rng,
) -> anyhow::Result<Ranked> {
    let plans = draw_candidates(scene, cfg, rng)?;
    let weights = cfg.rank_delta.map(|delta| pb::RankingWeights {
        delta: Some(delta),
        ..Default::default()
    });
    let ranked = client
        .rank_grasps(pb::RankGraspsRequest {
            object: Some(pb::ObjectGeometry {
                shape: Some(pb::object_geometry::Shape::Cloud(noisy_cloud(
                    scene,
                    cfg.cloud_noise_mm,
                    rng,
                ))),
            }),
            candidates: plans
                .iter()
                .map(|p| phytac_geometry::wire::grasp_to_pb(&p.planned))
                .collect(),
            pad: Some(pb::PadGeometry {
                width_mm: cfg.sensor.pad_width,
                height_mm: cfg.sensor.pad_height,
            }),
            weights,
            patch: Some(pb::PatchOptions {
                depth_band_mm: phytac_geometry::DEFAULT_DEPTH_BAND_MM,
                image_width: cfg.sensor.width,
                image_height: cfg.sensor.height,
                ..Default::default()
            }),
            ..Default::default()
        })
        .await
        .map_err(status("RankGrasps"))?
        .into_inner();
    let best = ranked
        .ranked
        .first()
        .context("RankGrasps returned no candidate")?;
    let chosen = best.candidate_index as usize;
    let plan = plans
        .get(chosen)
        .copied()
        .context("RankGrasps returned an unknown candidate index")?;
    let depth = best
        .left
        .as_ref()
        .and_then(|l| l.depth.clone())
        .context("RankGrasps returned no contact depth for the left finger")?;
    Ok(Ranked {
        plan,
        chosen,
        depth,
        lever_arm_mm: best.lever_arm_mm,
    })
}

/// The goal the servo closes toward and the stream's start: predicted by
/// PredictTactileGoal, or the simulator's own frame at 1.1·F_slip (through
/// the VAE when asked). `slip` is the true slip closure and force.
async fn goal(
    client: &mut PhytacClient<Channel>,
    query: &GoalQuery<'_>,
    rig: &Rig<'_>,
    first_contact: &RgbImage,
    slip: Option<(f64, f64)>,
) -> anyhow::Result<(pb::ServoStart, RgbImage)> {
    let cfg = query.cfg;
    let scene = query.scene;
    if let GoalSource::Predicted = &cfg.goal {
        return query
            .predict(client, first_contact, rig.gripper.command)
            .await;
    }
    let Some((_, f)) = slip else {
        bail!(
            "{}: no stable closure exists for the oracle goal",
            scene.spec.name
        );
    };
    let c = rig.contact.closure_for_force(1.1 * f);
    let b = rig.contact.balance(c);
    // The same sensor as the trial's frames: its background residual is a
    // property of the sensor, not of a frame.
    let mut noise = SensorNoise::new(&cfg.sensor, query.seed);
    let img = render(
        &cfg.sensor,
        &rig.contact.left.gel_indentation(b.delta_left),
        &mut noise,
    );
    let img = match &cfg.goal {
        GoalSource::OracleThroughVae(model) => {
            // At the model's resolution, area-averaged as the server
            // resizes what it is sent.
            let (w, h) = (model.config.image_width, model.config.image_height);
            let target = img.resize(w as u32, h as u32)?;
            let first = first_contact.resize(w as u32, h as u32)?;
            let model = Arc::clone(model);
            let mut goals =
                tokio::task::spawn_blocking(move || model.round_trip(&[&target], &[&first]))
                    .await
                    .context("the VAE round trip panicked")??;
            goals
                .pop()
                .context("the VAE round trip returned no image")?
        }
        _ => img,
    };
    Ok((
        pb::ServoStart {
            goal: raw(&img),
            options: Some(cfg.servo_options(scene)),
            ..Default::default()
        },
        img,
    ))
}

/// What the servo phase leaves.
struct ServoRun {
    frames: Vec<ServoFrame>,
    frames_to_hold: Option<u32>,
    end_mode: pb::ServoMode,
    reason: String,
    /// The step of a goal refresh and how long its prediction took, ms.
    refreshed: Option<(u64, f64)>,
    /// The refreshed goal's image, when one was predicted.
    refreshed_goal: Option<RgbImage>,
    frame_images: Vec<RgbImage>,
    /// The frame in hand: the one being answered, and after the stream
    /// closed the last one taken.
    frame: RgbImage,
    /// The last step index sent.
    last_step: u64,
}

/// ServoStep, lock-step: each frame's answer moves the gripper before the
/// next frame is taken (the real loop at 40 Hz does the same within a
/// tick), until HOLD has settled, ABORT, or the frame budget is spent.
/// Returns the stream still open, for the lift (none after ABORT).
async fn servo(
    client: &mut PhytacClient<Channel>,
    rig: &mut Rig<'_>,
    start: pb::ServoStart,
    query: &GoalQuery<'_>,
) -> anyhow::Result<(ServoRun, Option<ServoStream>)> {
    let cfg = query.cfg;
    let mut stream = ServoStream::open(client, start).await?;
    let (frame, mut force) = rig.tick();
    let mut run = ServoRun {
        frames: Vec::new(),
        frames_to_hold: None,
        end_mode: pb::ServoMode::Servo,
        reason: String::new(),
        refreshed: None,
        refreshed_goal: None,
        frame_images: Vec::new(),
        frame,
        last_step: 0,
    };
    let mut settled = 0;
    let mut step = 0u64;
    while step < u64::from(cfg.max_servo_frames + cfg.settle_frames) {
        step += 1;
        let feedback_mm = rig.gripper.feedback;
        if cfg.record_frames {
            run.frame_images.push(run.frame.clone());
        }
        let cmd = stream
            .frame(pb::TactileFrame {
                step,
                image: raw(&run.frame),
                feedback_mm,
                phase: pb::GraspPhase::Closing as i32,
                budget_ms: Some(SIMULATED_FRAME_BUDGET_MS),
                command_mm: Some(rig.gripper.command),
                ..Default::default()
            })
            .await?;
        let mode = pb::ServoMode::try_from(cmd.mode).unwrap_or(pb::ServoMode::Unspecified);
        run.frames.push(ServoFrame {
            step,
            error: cmd.error,
            delta_u_mm: cmd.delta_u_mm,
            mode,
            force_n: force,
            estimated_force_n: cmd.estimated_force_n,
            error_vector: cmd.error_vector,
            feedback_mm,
        });
        run.end_mode = mode;
        if mode == pb::ServoMode::Abort {
            run.reason = cmd.reason;
            rig.gripper.command = rig.gripper.feedback + 2.0;
            break;
        }
        if mode == pb::ServoMode::Hold {
            run.frames_to_hold.get_or_insert(step as u32);
        }
        let refresh = cfg
            .refresh_goal_below
            .filter(|&d| matches!(cfg.goal, GoalSource::Predicted) && cmd.error <= d);
        if refresh.is_some() && run.refreshed.is_none() && mode == pb::ServoMode::Servo {
            // The contact the servo has made shows what first contact could
            // not: the object's curvature and give under this pad. The
            // gripper holds still while the goal is predicted again from
            // this frame, and that wait counts against the frame budget.
            stream.close(client).await?;
            let t = std::time::Instant::now();
            let (start, image) = query
                .predict(client, &run.frame, rig.gripper.command)
                .await?;
            let ms = t.elapsed().as_secs_f64() * 1e3;
            run.refreshed = Some((step, ms));
            run.refreshed_goal = Some(image);
            for _ in 0..(ms / 25.0).ceil() as u64 {
                step += 1;
                rig.tick();
            }
            stream = ServoStream::open(client, start).await?;
        } else {
            if run.frames_to_hold.is_some() {
                settled += 1;
                if settled > cfg.settle_frames {
                    break;
                }
            } else if step >= u64::from(cfg.max_servo_frames) {
                break;
            }
            rig.gripper.command += cmd.delta_u_mm;
        }
        (run.frame, force) = rig.tick();
    }
    run.last_step = step;
    if run.end_mode == pb::ServoMode::Abort {
        stream.close(client).await?;
        return Ok((run, None));
    }
    Ok((run, Some(stream)))
}

/// What PredictTactileGoal is asked about one grasp, whatever the frame.
struct GoalQuery<'a> {
    depth: &'a pb::ContactDepthImage,
    lever_arm_mm: Option<f64>,
    scene: &'a Scene,
    cfg: &'a EpisodeConfig,
    seed: u64,
}

impl GoalQuery<'_> {
    /// Predicts the goal from `frame` at gripper command `command_mm` and
    /// opens its session; returns the stream's start and the goal image.
    async fn predict(
        &self,
        client: &mut PhytacClient<Channel>,
        frame: &RgbImage,
        command_mm: f64,
    ) -> anyhow::Result<(pb::ServoStart, RgbImage)> {
        let resp = client
            .predict_tactile_goal(pb::PredictTactileGoalRequest {
                first_contact: raw(frame),
                contact_depth_map: Some(self.depth.clone()),
                mass_g: self.scene.spec.mass_g,
                texture: self.scene.spec.material.clone(),
                command_mm: Some(command_mm),
                lever_arm_mm: self.lever_arm_mm,
                ddim_steps: self.cfg.ddim_steps,
                samples: self.cfg.goal_samples,
                seed: self.seed,
                open_session: true,
                session_options: Some(self.cfg.servo_options(self.scene)),
                ..Default::default()
            })
            .await
            .map_err(status("PredictTactileGoal"))?
            .into_inner();
        let g = resp.goal.context("no goal image")?;
        Ok((
            pb::ServoStart {
                session_id: resp.session_id,
                ..Default::default()
            },
            RgbImage::new(g.width, g.height, g.data)?,
        ))
    }
}

/// One ServoStep stream and the session it drives.
struct ServoStream {
    tx: mpsc::Sender<pb::ServoRequest>,
    answers: tonic::Streaming<pb::ServoCommand>,
    session_id: String,
}

impl ServoStream {
    /// Opens the stream with `start`.
    async fn open(
        client: &mut PhytacClient<Channel>,
        start: pb::ServoStart,
    ) -> anyhow::Result<Self> {
        let (tx, rx) = mpsc::channel(4);
        tx.send(pb::ServoRequest {
            msg: Some(pb::servo_request::Msg::Start(start.clone())),
        })
        .await
        .context("starting the servo stream")?;
        let answers = client
            .servo_step(ReceiverStream::new(rx))
            .await
            .map_err(status("ServoStep"))?
            .into_inner();
        Ok(Self {
            tx,
            answers,
            session_id: start.session_id,
        })
    }

    /// Sends one frame and waits for its answer.
    async fn frame(&mut self, frame: pb::TactileFrame) -> anyhow::Result<pb::ServoCommand> {
        self.tx
            .send(pb::ServoRequest {
                msg: Some(pb::servo_request::Msg::Frame(frame)),
            })
            .await
            .context("sending a frame")?;
        let cmd = self
            .answers
            .message()
            .await
            .map_err(status("ServoStep"))?
            .context("the server ended the servo stream")?;
        self.session_id.clone_from(&cmd.session_id);
        Ok(cmd)
    }

    /// Ends the stream, then closes its session.
    async fn close(self, client: &mut PhytacClient<Channel>) -> anyhow::Result<()> {
        drop(self.tx);
        if !self.session_id.is_empty() {
            client
                .close_session(pb::CloseSessionRequest {
                    session_id: self.session_id,
                })
                .await
                .map_err(status("CloseSession"))?;
        }
        Ok(())
    }
}

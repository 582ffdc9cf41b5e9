//! One Phy-Tac grasp, closed loop, on the simulated gripper against a
//! phytac server: the planner proposes top-down candidates from a noisy
//! view, **RankGrasps** re-ranks them, the gripper closes to first contact,
//! **PredictTactileGoal** predicts the force-optimal imprint and opens a
//! session, **ServoStep** drives the gripper at 40 Hz frame by frame until
//! HOLD, the fingers settle, and the object is lifted.
//!
//! The simulator is the judge: the true slip force under the lift, the
//! final normal force and the lift's verdicts come from its physics, never
//! from anything the server says.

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
    grasp_physics::{self, Load, Outcome, Verdict},
    sensor::{render, SensorNoise, SensorParams},
    trial::{draw_trial, Gripper, GripperParams, Scene, TrialPlan},
};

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
    /// Lift frames (half accelerating, half at constant speed).
    pub lift_frames: u32,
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
            lift_frames: 8,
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
    pub final_force_n: f64,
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

impl Rig<'_> {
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

    /// Lifts at the final command, `lift_accel` for the first half of
    /// `cfg.lift_frames` and at rest after; the simulator's verdict per
    /// frame.
    fn lift(&mut self, cfg: &EpisodeConfig, load: &Load, lift_accel: f64) -> Vec<Verdict> {
        (0..cfg.lift_frames)
            .map(|i| {
                let accel = if i < cfg.lift_frames / 2 {
                    lift_accel
                } else {
                    0.0
                };
                let b = self.gripper.step(&self.contact);
                grasp_physics::verdict(&self.contact, load, b.closure, accel)
            })
            .collect()
    }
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
    let contact = scene.contact(&plan.actual, &cfg.sensor);
    let load = scene.load(&plan.actual, plan.friction);
    let slip = grasp_physics::slip_force(&contact, &load, plan.lift_accel, 15.0);
    let slip_force_n = slip.map_or(f64::INFINITY, |(_, f)| f);
    let mut rig = Rig {
        gripper: Gripper::new(cfg.gripper, contact.object_width + 1.5),
        contact,
        noise: SensorNoise::new(&cfg.sensor, seed),
        sensor: &cfg.sensor,
    };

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
    let servo = servo(client, &mut rig, start, &query).await?;

    let final_force_n = rig.contact.balance(rig.closure()).force;
    let lift = rig.lift(cfg, &load, plan.lift_accel);
    let outcome = if servo.end_mode == pb::ServoMode::Abort {
        Outcome {
            success: false,
            stable: false,
            force_optimal: false,
        }
    } else {
        Outcome::classify(&lift, final_force_n, slip_force_n)
    };
    Ok(EpisodeResult {
        object: scene.spec.name.clone(),
        category: scene.spec.category.folder().to_string(),
        chosen: ranked.chosen,
        lever_arm_mm: ranked.lever_arm_mm,
        slip_force_n,
        final_force_n,
        frames_to_hold: servo.frames_to_hold,
        end_mode: servo.end_mode,
        reason: servo.reason,
        frames: servo.frames,
        outcome,
        approach_frames,
        images: [
            first_contact,
            servo.refreshed_goal.unwrap_or(goal_image),
            servo.frame,
        ],
        frame_images: servo.frame_images,
        goal_ms,
        refreshed: servo.refreshed,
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

/// The planner's candidates from a noisy view, re-ranked by RankGrasps.
async fn rank(
    client: &mut PhytacClient<Channel>,
    scene: &Scene,
    cfg: &EpisodeConfig,
    rng: &mut ChaCha8Rng,
) -> anyhow::Result<Ranked> {
    let mut plans: Vec<TrialPlan> = Vec::new();
    for _ in 0..cfg.candidates.max(1) * 8 {
        if plans.len() == cfg.candidates.max(1) {
            break;
        }
        if let Some(p) = draw_trial(scene, rng) {
            plans.push(p);
        }
    }
    if plans.is_empty() {
        bail!("{}: the planner found no grasp", scene.spec.name);
    }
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
}

/// ServoStep, lock-step: each frame's answer moves the gripper before the
/// next frame is taken (the real loop at 40 Hz does the same within a
/// tick), until HOLD has settled, ABORT, or the frame budget is spent.
async fn servo(
    client: &mut PhytacClient<Channel>,
    rig: &mut Rig<'_>,
    start: pb::ServoStart,
    query: &GoalQuery<'_>,
) -> anyhow::Result<ServoRun> {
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
    stream.close(client).await?;
    Ok(run)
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

//! A simulated grasp trial: the scene (object and its mesh), the gripper,
//! and the data-collection protocol of the paper — close past the stable
//! force, lift, then open until the object slips.

use nalgebra::{Point3, Vector3};
use parry3d_f64::shape::TriMesh;
use rand::Rng;

use phytac_geometry::{
    grasp::{Finger, Grasp},
    surface::SurfaceCloud,
};

use super::{
    contact::{Balance, GraspContact, PadContact},
    grasp_physics::{self, Load, Outcome, Verdict},
    objects::{ObjectError, ObjectSpec},
    sensor::{HeightField, SensorParams},
};

/// Errors setting up a scene.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The object could not be built.
    #[error(transparent)]
    Object(#[from] ObjectError),
    /// The mesh is not usable for ray casting.
    #[error("{object}: invalid mesh: {reason}")]
    Mesh {
        /// Object name.
        object: String,
        /// Why.
        reason: String,
    },
}

/// An object ready to be grasped: its mesh as a parry BVH and a surface
/// sample for contact-depth images.
pub struct Scene {
    /// The object.
    pub spec: ObjectSpec,
    /// Its mesh for ray casting.
    pub trimesh: TriMesh,
    /// 20,000 surface samples with normals (as the server samples a mesh).
    pub cloud: SurfaceCloud,
    /// Mesh vertices, for extents.
    vertices: Vec<Point3<f64>>,
}

impl Scene {
    /// Builds the mesh, its BVH and its surface sample. Tens to hundreds of
    /// ms for the procedural objects.
    pub fn new(spec: ObjectSpec) -> Result<Self, SimError> {
        let mesh = spec.mesh()?;
        let cloud =
            SurfaceCloud::sample_mesh(&mesh.vertices, &mesh.triangles, 20_000, 0).map_err(|e| {
                SimError::Mesh {
                    object: spec.name.clone(),
                    reason: e.to_string(),
                }
            })?;
        let vertices = mesh.vertices.clone();
        let trimesh = TriMesh::new(mesh.vertices, mesh.triangles).map_err(|e| SimError::Mesh {
            object: spec.name.clone(),
            reason: format!("{e:?}"),
        })?;
        Ok(Self {
            spec,
            trimesh,
            cloud,
            vertices,
        })
    }

    /// Half the object's extent along a direction through a point, mm.
    pub fn half_extent(&self, center: &Point3<f64>, axis: &Vector3<f64>) -> f64 {
        self.vertices
            .iter()
            .map(|v| (v - center).dot(axis).abs())
            .fold(0.0, f64::max)
    }

    /// The grasp opened just wide enough to clear the object by 2 mm a side.
    pub fn open_grasp(
        &self,
        center: Point3<f64>,
        closing: Vector3<f64>,
        approach: Vector3<f64>,
    ) -> Option<Grasp> {
        let width = 2.0 * self.half_extent(&center, &closing.normalize()) + 4.0;
        Grasp::new(center, closing, approach, width, 1.0).ok()
    }

    /// Both pads' contact models for a grasp (one height field per pad, by
    /// ray casting).
    pub fn contact(&self, grasp: &Grasp, sensor: &SensorParams) -> GraspContact {
        let [left, right] = [Finger::Left, Finger::Right].map(|f| {
            let field =
                HeightField::cast(&self.trimesh, &grasp.finger_frame(f), sensor, grasp.width);
            PadContact::new(&field, sensor, self.spec.stiffness)
        });
        GraspContact::new(left, right, grasp.width)
    }

    /// The load of this object for a grasp and a trial's friction.
    pub fn load(&self, grasp: &Grasp, friction: f64) -> Load {
        Load {
            mass_kg: self.spec.mass_g / 1000.0,
            friction,
            lever_arm: grasp.gravity_lever_arm(&self.spec.center_of_mass),
            damage_force: self.spec.damage_force,
        }
    }
}

/// The parallel gripper: a position servo whose fingers follow the command
/// through a first-order lag and push with a spring-like servo force,
/// clipped at a force limit (so, under contact, the feedback opening stays
/// wider than the command, as the real log shows).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GripperParams {
    /// Control tick, s: 40 Hz, the sensor's frame rate.
    pub tick_s: f64,
    /// Lag time constant of the finger position, s. 60 ms, a small
    /// electric gripper's closed-loop bandwidth of about 2.7 Hz.
    pub lag_s: f64,
    /// Servo stiffness: force per mm the command leads the fingers, N/mm.
    /// 2 N/mm makes the real log's command lead of up to 6.6 mm a 13 N
    /// squeeze, the force range of such grippers.
    pub servo_stiffness: f64,
    /// Largest grip force, N (per pad).
    pub force_limit: f64,
    /// Largest opening, mm: wider objects cannot be grasped.
    pub max_opening: f64,
}

impl Default for GripperParams {
    fn default() -> Self {
        Self {
            tick_s: 0.025,
            lag_s: 0.06,
            servo_stiffness: 2.0,
            force_limit: 40.0,
            max_opening: 110.0,
        }
    }
}

/// Gripper state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gripper {
    /// Parameters.
    pub params: GripperParams,
    /// Commanded opening, mm.
    pub command: f64,
    /// Measured opening, mm.
    pub feedback: f64,
}

impl Gripper {
    /// A gripper at rest at `opening`.
    pub fn new(params: GripperParams, opening: f64) -> Self {
        Self {
            params,
            command: opening,
            feedback: opening,
        }
    }

    /// The opening where servo force and contact force balance for the
    /// current command (bisection: contact force grows and servo force falls
    /// as the opening shrinks).
    pub fn equilibrium(&self, contact: &GraspContact) -> f64 {
        let w = contact.object_width;
        if self.command >= w || !contact.touches() {
            return self.command;
        }
        let servo = |u: f64| {
            (self.params.servo_stiffness * (u - self.command)).min(self.params.force_limit)
        };
        let (mut lo, mut hi) = (self.command, w);
        for _ in 0..50 {
            let mid = 0.5 * (lo + hi);
            if contact.balance(w - mid).force > servo(mid) {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        0.5 * (lo + hi)
    }

    /// Advances one tick and returns the contact state at the new opening.
    pub fn step(&mut self, contact: &GraspContact) -> Balance {
        let target = self.equilibrium(contact);
        let alpha = 1.0 - (-self.params.tick_s / self.params.lag_s).exp();
        self.feedback += alpha * (target - self.feedback);
        contact.balance(contact.object_width - self.feedback)
    }
}

/// How one trial is drawn: where the planner grasps, where the gripper
/// really ends up, the friction of the day, the lift.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrialPlan {
    /// The pose the planner saw (perception noise included).
    pub planned: Grasp,
    /// The pose executed.
    pub actual: Grasp,
    /// This trial's friction coefficient (hidden from any controller).
    pub friction: f64,
    /// Lift acceleration, m/s².
    pub lift_accel: f64,
}

/// Draws a top-down trial (approach −z, closing axis horizontal at a random
/// yaw), offset sideways from the centre of mass by up to a quarter of the
/// object's half-width so gravity's torque varies, with perception noise of
/// 1 mm and 2° between planned and executed pose, μ drawn log-normally
/// (σ = 10 %) around the object's value, and a lift of 1–3 m/s².
pub fn draw_trial(scene: &Scene, rng: &mut impl Rng) -> Option<TrialPlan> {
    let yaw = rng.random::<f64>() * std::f64::consts::PI;
    let closing = Vector3::new(yaw.cos(), yaw.sin(), 0.0);
    let side = Vector3::new(-yaw.sin(), yaw.cos(), 0.0);
    let com = scene.spec.center_of_mass;
    let half_side = scene.half_extent(&com, &side);
    let offset = (rng.random::<f64>() * 2.0 - 1.0) * 0.25 * half_side;
    let center = com + side * offset;
    let actual = scene.open_grasp(center, closing, -Vector3::z())?;
    let noise = |rng: &mut dyn rand::RngCore, s: f64| -> f64 {
        // Sum of three uniforms: a bell-shaped error of standard deviation s.
        let u: f64 = (0..3).map(|_| rng.random::<f64>() - 0.5).sum();
        u * 2.0 * s
    };
    let dyaw = noise(rng, 2f64.to_radians());
    let planned_closing = Vector3::new((yaw + dyaw).cos(), (yaw + dyaw).sin(), 0.0);
    let planned_center = center + Vector3::new(noise(rng, 1.0), noise(rng, 1.0), noise(rng, 1.0));
    let planned = Grasp::new(
        planned_center,
        planned_closing,
        -Vector3::z(),
        actual.width,
        planner_score(scene, &planned_center, &planned_closing),
    )
    .ok()?;
    let friction = scene.spec.friction * (0.1 * noise(rng, 1.0)).exp();
    Some(TrialPlan {
        planned,
        actual,
        friction,
        lift_accel: 1.0 + 2.0 * rng.random::<f64>(),
    })
}

/// The planner's score S of a top-down pose it planned, in [0, 1]: a
/// stand-in for a learned grasp quality (the paper's GraspNet), which
/// rates grasps through the middle of what it sees above those near an
/// edge. Here: 1 through the centroid of the object's surface sample,
/// falling linearly to 0.5 at a quarter of the object's half-width off it,
/// across the closing axis. Deterministic in the planned pose, so it
/// draws nothing from the trial's random stream. O(vertices).
pub fn planner_score(scene: &Scene, center: &Point3<f64>, closing: &Vector3<f64>) -> f64 {
    let centroid = scene.cloud.centroid();
    let side = Vector3::z().cross(closing);
    let side = if side.norm() > 1e-9 {
        side.normalize()
    } else {
        return 1.0;
    };
    let half = scene.half_extent(&centroid, &side).max(1e-6);
    let offset = (center - centroid).dot(&side).abs();
    (1.0 - 0.5 * offset / (0.25 * half)).clamp(0.0, 1.0)
}

/// Protocol phases.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// Open, moving in.
    Approach,
    /// Closing past the stable force.
    Close,
    /// Holding while the fingers settle.
    Settle,
    /// Lifting.
    Lift,
    /// Opening slowly until the object slips.
    Release,
}

impl Phase {
    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            Phase::Approach => "approach",
            Phase::Close => "close",
            Phase::Settle => "settle",
            Phase::Lift => "lift",
            Phase::Release => "release",
        }
    }
}

/// One frame of a trial.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameRecord {
    /// Frame number, from 1.
    pub index: u32,
    /// Time, ms.
    pub t_ms: f64,
    /// Commanded opening, mm.
    pub command: f64,
    /// Measured opening, mm.
    pub feedback: f64,
    /// Phase.
    pub phase: Phase,
    /// Balanced contact state.
    pub balance: Balance,
    /// Lift acceleration at this frame, m/s².
    pub accel: f64,
    /// Stability verdict at this frame.
    pub verdict: Verdict,
}

/// A finished trial.
#[derive(Debug, Clone)]
pub struct TrialResult {
    /// The plan.
    pub plan: TrialPlan,
    /// Every frame.
    pub frames: Vec<FrameRecord>,
    /// True slip force under the lift, N per pad (bisection).
    pub slip_force: f64,
    /// True slip force at rest, N per pad.
    pub slip_force_rest: f64,
    /// The squeeze the protocol aimed for, N.
    pub squeeze_force: f64,
    /// First frame in contact (1-based).
    pub start: u32,
    /// Frame at which the object slipped (1-based).
    pub end: u32,
    /// Frame closest to 1.1·F_slip during the release (1-based).
    pub best: u32,
    /// Outcome of the lift at the squeeze force.
    pub outcome: Outcome,
    /// Lever arm of the centre of mass, mm.
    pub lever_arm: f64,
}

/// Frames of each scripted phase (the release runs until slip).
const APPROACH_FRAMES: u32 = 3;
const CLOSE_FRAMES: u32 = 14;
const SETTLE_FRAMES: u32 = 8;
const LIFT_FRAMES: u32 = 8;
/// Frames the release is paced to take from the squeeze to the slip.
const RELEASE_FRAMES: f64 = 22.0;
/// Largest closure searched for a stable grasp, mm.
const MAX_CLOSURE: f64 = 15.0;

/// Runs the data-collection protocol on a scene: close to twice the slip
/// force (capped below damage and the force limit), settle, lift, then open
/// at a pace that reaches the slip in about 22 frames, until the object
/// slips. `None` when no undamaging squeeze can hold the object.
pub fn run_protocol(
    scene: &Scene,
    contact: &GraspContact,
    plan: &TrialPlan,
    gripper: GripperParams,
) -> Option<TrialResult> {
    if !contact.touches() || contact.object_width + 1.5 > gripper.max_opening {
        return None;
    }
    let load = scene.load(&plan.actual, plan.friction);
    let (_, f_slip) = grasp_physics::slip_force(contact, &load, plan.lift_accel, MAX_CLOSURE)?;
    let (c_rest, f_rest) = grasp_physics::slip_force(contact, &load, 0.0, MAX_CLOSURE)?;
    let squeeze = (2.0 * f_slip)
        .min(0.8 * scene.spec.damage_force)
        .min(0.9 * gripper.force_limit);
    if squeeze < 1.2 * f_slip {
        return None;
    }
    let w = contact.object_width;
    let k = gripper.servo_stiffness;
    let c_sq = contact.closure_for_force(squeeze);
    let cmd_squeeze = (w - c_sq) - squeeze / k;
    let cmd_open = w + 1.5;
    let cmd_slip = (w - c_rest) - f_rest / k;
    let release_rate = ((cmd_slip - cmd_squeeze) / RELEASE_FRAMES).max(0.005);

    let mut g = Gripper::new(gripper, cmd_open);
    let mut frames = Vec::new();
    let push =
        |g: &mut Gripper, phase: Phase, accel: f64, frames: &mut Vec<FrameRecord>| -> Verdict {
            let balance = g.step(contact);
            let verdict = grasp_physics::verdict(contact, &load, balance.closure, accel);
            let index = frames.len() as u32 + 1;
            frames.push(FrameRecord {
                index,
                t_ms: f64::from(index - 1) * gripper.tick_s * 1000.0,
                command: g.command,
                feedback: g.feedback,
                phase,
                balance,
                accel,
                verdict,
            });
            verdict
        };
    for _ in 0..APPROACH_FRAMES {
        push(&mut g, Phase::Approach, 0.0, &mut frames);
    }
    for i in 1..=CLOSE_FRAMES {
        g.command = cmd_open + (cmd_squeeze - cmd_open) * f64::from(i) / f64::from(CLOSE_FRAMES);
        push(&mut g, Phase::Close, 0.0, &mut frames);
    }
    for _ in 0..SETTLE_FRAMES {
        push(&mut g, Phase::Settle, 0.0, &mut frames);
    }
    let mut lift = Vec::new();
    for i in 0..LIFT_FRAMES {
        let accel = if i < LIFT_FRAMES / 2 {
            plan.lift_accel
        } else {
            0.0
        };
        lift.push(push(&mut g, Phase::Lift, accel, &mut frames));
    }
    let held_force = frames.last().map_or(0.0, |f| f.balance.force);
    let outcome = Outcome::classify(&lift, held_force, f_slip);
    if !outcome.success {
        return None;
    }
    let mut end = None;
    for _ in 0..(3.0 * RELEASE_FRAMES) as u32 {
        g.command += release_rate;
        let v = push(&mut g, Phase::Release, 0.0, &mut frames);
        if !v.stable() {
            end = Some(frames.len() as u32);
            break;
        }
    }
    let end = end?;
    let start = frames.iter().find(|f| f.balance.force > 0.0)?.index;
    let target = 1.1 * f_slip;
    let best = frames
        .iter()
        .filter(|f| f.phase == Phase::Release && f.index < end)
        .min_by(|a, b| {
            (a.balance.force - target)
                .abs()
                .total_cmp(&(b.balance.force - target).abs())
        })?
        .index;
    Some(TrialResult {
        plan: *plan,
        frames,
        slip_force: f_slip,
        slip_force_rest: f_rest,
        squeeze_force: squeeze,
        start,
        end,
        best,
        outcome,
        lever_arm: load.lever_arm,
    })
}

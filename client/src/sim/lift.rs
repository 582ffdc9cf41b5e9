//! The lift, frame by frame: the tangential load of the object's weight and
//! inertia on the pads, the gel's shear, partial and gross slip, torsional
//! slip, the drop, and the imprint's motion in the rendered frames
//! (docs/simulator.md, "The lift").
//!
//! Contact model, tangential, in the same Winkler picture as the normal
//! one ([`super::contact`]):
//! - **Tangential springs.** A thin incompressible layer (ν = ½, so the
//!   shear modulus is G = E/3) bonded to a rigid backing shears as local
//!   springs of modulus G/t, a third of the normal modulus E/t. The object's
//!   own compliance is in series at the same ratio, so the contact's
//!   tangential modulus is `k_t = k_eff / 3`, and the gel takes the share
//!   `k_eff / k_gel` of a shear as it does of an indentation.
//! - **Partial slip (Cattaneo–Mindlin, for this patch).** The object moves
//!   rigidly by `u` against the pads. Where the pad sticks the traction is
//!   `k_t·u`; it cannot exceed `μ·p`, so the points of low pressure, the
//!   patch's edge, slip first, and the slip zone grows inward as the load
//!   rises: `Q(u) = Σ min(k_t·u, μ·p)·ΔA`. Gross slip begins when the whole
//!   patch slips, at `Q = μ·P` exactly. For a sphere of radius R pressed δ
//!   this gives the closed form `Q/(μP) = 1 − (1 − s/δ)²` with
//!   `s = k_t·u/(μ·k)` (Mindlin's half-space has the exponent 3/2 instead;
//!   a thin bonded layer is not a half-space), and the tangential stiffness
//!   at zero load `k_t·A`. The torsional analogue twists the patch by θ
//!   about its centre of pressure: `T(θ) = Σ min(k_t·θ·ρ, μ·p)·ρ·ΔA`,
//!   limit `μ·∫p·ρ dA`.
//! - **Both pads move together.** The object is one rigid body, so both
//!   patches see the same `u` and θ; their tractions add.
//! - **Gross slip.** Past the static limit the object slides down relative
//!   to the pads against kinetic friction `μ_k = 0.8·μ` (an elastomer on a
//!   dry surface; the drop from static to kinetic friction is what makes a
//!   slip run away instead of creeping), and turns about the closing axis as
//!   a pendulum of its lever arm. It sticks again when its relative speed
//!   returns to zero. The contact's normal state is assumed unchanged by
//!   the slide (the surface under the pad is locally uniform over a few mm).
//! - **The drop.** Once the object has slid [`LiftParams::drop_slide_mm`]
//!   (5 mm) relative to the pads it counts as dropped: by then it slides at
//!   tens of mm/s, and no gripper with a 60 ms lag catches it within the
//!   patch.
//!
//! What reaches a controller: the rendered frames only. The imprint
//! translates by the gel's share of the shear plus any gross slide, rotates
//! likewise, and smears over a frame in which it slides.

use nalgebra::{Point3, Vector3};
use phytac_geometry::grasp::{Finger, Grasp};
use phytac_image::RgbImage;

use super::contact::{Balance, GraspContact, PadContact, PatchPoint};
use super::grasp_physics::{Load, G};
use super::sensor::{render, SensorNoise, SensorParams};

/// Tangential over normal Winkler modulus of the contact: G/E = 1/3 for an
/// incompressible gel.
pub const SHEAR_RATIO: f64 = 1.0 / 3.0;

/// How the lift's gross slip and its verdicts are judged.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LiftParams {
    /// Kinetic over static friction, μ_k/μ.
    pub kinetic_ratio: f64,
    /// Slide relative to the pads at which the object is dropped, mm.
    pub drop_slide_mm: f64,
    /// Gross slide beyond which the grasp is not stable, mm (a slip a
    /// person would notice in the lifted pose).
    pub stable_slide_mm: f64,
    /// Gross rotation beyond which the grasp is not stable, degrees.
    pub stable_twist_deg: f64,
    /// Integration sub-steps per frame.
    pub substeps: u32,
    /// Frame period, s (the sensor's 40 Hz).
    pub frame_s: f64,
    /// Positions averaged into a frame's image while the object slides
    /// (the motion blur of one exposure).
    pub smear_samples: u32,
}

impl Default for LiftParams {
    fn default() -> Self {
        Self {
            kinetic_ratio: 0.8,
            drop_slide_mm: 5.0,
            stable_slide_mm: 0.5,
            stable_twist_deg: 2.0,
            substeps: 20,
            frame_s: 0.025,
            smear_samples: 4,
        }
    }
}

/// The lift's acceleration profile, jerk-limited as an arm's trajectory
/// is: ramp to `peak` over `ramp` frames, hold it `hold` frames, ramp down
/// over `ramp`, then `coast` frames at constant speed. m/s² per frame.
pub fn lift_profile(peak: f64, ramp: u32, hold: u32, coast: u32) -> Vec<f64> {
    let r = f64::from(ramp.max(1));
    let up = (1..=ramp).map(|k| peak * f64::from(k) / r);
    let top = (0..hold).map(|_| peak);
    let down = (0..ramp).rev().map(|k| peak * f64::from(k) / r);
    let coast = (0..coast).map(|_| 0.0);
    up.chain(top).chain(down).chain(coast).collect()
}

/// The tangential contact of both patches at one balanced state.
#[derive(Debug, Clone)]
pub struct Traction {
    patches: [Vec<PatchPoint>; 2],
    cop: [(f64, f64); 2],
    k_t: [f64; 2],
    area: [f64; 2],
}

impl Traction {
    /// Both patches at `balance`. O(pixels).
    pub fn new(contact: &GraspContact, balance: &Balance) -> Self {
        let pad = |c: &PadContact, delta: f64| {
            let points = c.patch(delta);
            let p: f64 = points.iter().map(|q| q.pressure).sum();
            let cop = if p > 0.0 {
                (
                    points.iter().map(|q| q.pressure * q.x).sum::<f64>() / p,
                    points.iter().map(|q| q.pressure * q.y).sum::<f64>() / p,
                )
            } else {
                (0.0, 0.0)
            };
            let k_t = SHEAR_RATIO * c.stiffness();
            (points, cop, k_t, c.pixel_area())
        };
        let (pl, cl, kl, al) = pad(&contact.left, balance.delta_left);
        let (pr, cr, kr, ar) = pad(&contact.right, balance.delta_right);
        Self {
            patches: [pl, pr],
            cop: [cl, cr],
            k_t: [kl, kr],
            area: [al, ar],
        }
    }

    /// Tangential force both patches carry at a rigid shift `u` mm, N.
    pub fn force_at_shift(&self, u: f64, mu: f64) -> f64 {
        self.sum(|i, q| (self.k_t[i] * u).min(mu * q.pressure))
    }

    /// Friction limit μ·P of both patches, N.
    pub fn force_limit(&self, mu: f64) -> f64 {
        self.sum(|_, q| mu * q.pressure)
    }

    /// Moment both patches carry at a rigid twist `theta` rad about their
    /// centres of pressure, N·mm.
    pub fn moment_at_twist(&self, theta: f64, mu: f64) -> f64 {
        self.sum(|i, q| {
            let rho = self.rho(i, q);
            (self.k_t[i] * theta * rho).min(mu * q.pressure) * rho
        })
    }

    /// Torsional friction limit μ·∫p·ρ dA of both patches, N·mm.
    pub fn moment_limit(&self, mu: f64) -> f64 {
        self.sum(|i, q| mu * q.pressure * self.rho(i, q))
    }

    /// The share of the contact area that sticks at shift `u`.
    pub fn stick_fraction(&self, u: f64, mu: f64) -> f64 {
        let n: usize = self.patches.iter().map(Vec::len).sum();
        if n == 0 {
            return 0.0;
        }
        let stick: usize = (0..2)
            .map(|i| {
                self.patches[i]
                    .iter()
                    .filter(|q| self.k_t[i] * u < mu * q.pressure)
                    .count()
            })
            .sum();
        stick as f64 / n as f64
    }

    /// The shift carrying `load` N (bisection), or `None` past the limit.
    pub fn shift_for(&self, load: f64, mu: f64) -> Option<f64> {
        invert(load, self.force_limit(mu), |u| self.force_at_shift(u, mu))
    }

    /// The twist carrying `moment` N·mm (bisection), or `None` past the
    /// limit.
    pub fn twist_for(&self, moment: f64, mu: f64) -> Option<f64> {
        invert(moment, self.moment_limit(mu), |t| {
            self.moment_at_twist(t, mu)
        })
    }

    /// The shift at which the whole patch slips, mm: `max μ·p / k_t`.
    pub fn full_slip_shift(&self, mu: f64) -> f64 {
        (0..2)
            .flat_map(|i| {
                self.patches[i]
                    .iter()
                    .map(move |q| mu * q.pressure / self.k_t[i].max(1e-300))
            })
            .fold(0.0, f64::max)
    }

    /// The left patch's centre of pressure, pad mm.
    pub fn left_cop(&self) -> (f64, f64) {
        self.cop[0]
    }

    fn rho(&self, i: usize, q: &PatchPoint) -> f64 {
        let (cx, cy) = self.cop[i];
        ((q.x - cx).powi(2) + (q.y - cy).powi(2)).sqrt()
    }

    fn sum(&self, f: impl Fn(usize, &PatchPoint) -> f64) -> f64 {
        (0..2)
            .map(|i| self.patches[i].iter().map(|q| f(i, q)).sum::<f64>() * self.area[i])
            .sum()
    }
}

/// The argument at which the increasing `f` reaches `target` (bisection),
/// `None` at or past `limit`, f's supremum.
fn invert(target: f64, limit: f64, f: impl Fn(f64) -> f64) -> Option<f64> {
    if target <= 0.0 {
        return Some(0.0);
    }
    if target >= limit {
        return None;
    }
    let mut hi = 1e-3;
    while f(hi) < target && hi < 1e6 {
        hi *= 2.0;
    }
    let mut lo = 0.0;
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if f(mid) < target {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Some(0.5 * (lo + hi))
}

/// How gravity loads one grasp: the weight's direction across the left pad
/// and the sign of its torque about that pad's normal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LiftGeometry {
    /// Unit direction of gravity in the left pad's plane, pad (x, y).
    pub down: (f64, f64),
    /// +1 when gravity turns the object counter-clockwise about the left
    /// pad's z axis, −1 clockwise, 0 without a lever arm.
    pub twist_sign: f64,
}

impl LiftGeometry {
    /// For `grasp` on an object whose centre of mass is `com`, gravity −z.
    pub fn new(grasp: &Grasp, com: &Point3<f64>) -> Self {
        let frame = grasp.finger_frame(Finger::Left);
        let g = frame.dir_to_pad(&-Vector3::z());
        let n = (g.x * g.x + g.y * g.y).sqrt();
        let down = if n > 1e-9 {
            (g.x / n, g.y / n)
        } else {
            (0.0, 0.0)
        };
        let torque = (com - grasp.center).cross(&-Vector3::z());
        let t = torque.dot(&frame.z);
        let twist_sign = if t.abs() < 1e-9 { 0.0 } else { t.signum() };
        Self { down, twist_sign }
    }
}

/// One lift frame as the simulator judged it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LiftFrame {
    /// Arm acceleration, m/s².
    pub accel: f64,
    /// Tangential load M·(g + a), N (both pads).
    pub load_n: f64,
    /// Normal force per pad, N.
    pub force_n: f64,
    /// Elastic shift of the object against the pads, mm.
    pub shift_mm: f64,
    /// Gross slide so far, mm.
    pub slide_mm: f64,
    /// Gross rotation so far, degrees.
    pub twist_deg: f64,
    /// Share of the contact area that sticks.
    pub stick_fraction: f64,
    /// The object slid in this frame.
    pub slipping: bool,
    /// The object turned in this frame.
    pub turning: bool,
    /// The object has been dropped.
    pub dropped: bool,
    /// The left patch's centre of pressure, pad mm: what the imprint turns
    /// about.
    pub cop_mm: (f64, f64),
}

/// The lift's mechanical state between frames.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LiftState {
    params: LiftParams,
    geometry: LiftGeometry,
    /// Gross slide, mm, and its speed, mm/s.
    slide: f64,
    slide_speed: f64,
    /// Gross rotation, rad, and its rate, rad/s.
    twist: f64,
    twist_rate: f64,
    max_slide: f64,
    max_twist: f64,
    dropped: bool,
}

/// Where the imprint sits relative to its position at rest: a translation
/// in the pad plane and a rotation about the centre of pressure.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ImprintPose {
    /// Translation, pad mm.
    pub dx: f64,
    /// Translation, pad mm.
    pub dy: f64,
    /// Rotation, rad, counter-clockwise about the pad's z axis.
    pub theta: f64,
}

impl LiftState {
    /// Before the lift: no load, nothing slid.
    pub fn new(params: LiftParams, geometry: LiftGeometry) -> Self {
        Self {
            params,
            geometry,
            slide: 0.0,
            slide_speed: 0.0,
            twist: 0.0,
            twist_rate: 0.0,
            max_slide: 0.0,
            max_twist: 0.0,
            dropped: false,
        }
    }

    /// The object has been dropped.
    pub fn dropped(&self) -> bool {
        self.dropped
    }

    /// Largest gross slide, mm.
    pub fn max_slide_mm(&self) -> f64 {
        self.max_slide
    }

    /// Largest gross rotation, degrees.
    pub fn max_twist_deg(&self) -> f64 {
        self.max_twist.to_degrees()
    }

    /// Whether the lift so far kept the grasp stable (no drop, gross slide
    /// and rotation within [`LiftParams`]).
    pub fn stable(&self) -> bool {
        !self.dropped
            && self.max_slide <= self.params.stable_slide_mm
            && self.max_twist.to_degrees() <= self.params.stable_twist_deg
    }

    /// Advances one frame of `dt` s at arm acceleration `accel` with the
    /// grasp in `balance`; returns the frame's verdict and the imprint's
    /// poses over the exposure (`smear_samples` of them, the last the
    /// frame's end). O(patch pixels · (substeps + bisection)).
    pub fn step(
        &mut self,
        contact: &GraspContact,
        balance: &Balance,
        load: &Load,
        accel: f64,
        dt: f64,
    ) -> (LiftFrame, Vec<ImprintPose>) {
        let weight = load.mass_kg * (G + accel);
        let traction = Traction::new(contact, balance);
        let mu = load.friction;
        let mu_k = mu * self.params.kinetic_ratio;
        let static_limit = traction.force_limit(mu);
        let kinetic_limit = traction.force_limit(mu_k);
        let moment_limit = traction.moment_limit(mu);
        let kinetic_moment = traction.moment_limit(mu_k);
        let h = dt / f64::from(self.params.substeps.max(1));
        let start = (self.slide, self.twist);
        let (mut slipping, mut turning) = (false, false);
        for _ in 0..self.params.substeps.max(1) {
            if self.dropped {
                break;
            }
            // Translation: m/s² → mm/s.
            let sliding = self.slide_speed > 0.0 || weight > static_limit;
            if sliding && load.mass_kg > 0.0 {
                let a_rel = (G + accel) - kinetic_limit / load.mass_kg;
                self.slide_speed = (self.slide_speed + 1000.0 * a_rel * h).max(0.0);
                self.slide += self.slide_speed * h;
                slipping |= self.slide_speed > 0.0;
            }
            // Rotation about the closing axis, a pendulum of the lever arm
            // whose torque falls as it swings down.
            let arm = load.lever_arm * self.twist.cos().max(0.0);
            let moment = weight * arm;
            let turning_now = self.twist_rate > 0.0 || moment > moment_limit;
            if turning_now && load.lever_arm > 0.0 && load.mass_kg > 0.0 {
                // N·mm over kg·mm² → 1e3 rad/s².
                let alpha =
                    1e3 * (moment - kinetic_moment) / (load.mass_kg * load.lever_arm.powi(2));
                self.twist_rate = (self.twist_rate + alpha * h).max(0.0);
                self.twist += self.twist_rate * h;
                turning |= self.twist_rate > 0.0;
            }
            if self.slide >= self.params.drop_slide_mm {
                self.dropped = true;
            }
        }
        self.max_slide = self.max_slide.max(self.slide);
        self.max_twist = self.max_twist.max(self.twist);
        let share = contact.left.gel_share();
        let shift = if self.dropped {
            0.0
        } else if slipping {
            traction.full_slip_shift(mu_k)
        } else {
            traction
                .shift_for(weight, mu)
                .unwrap_or_else(|| traction.full_slip_shift(mu))
        };
        let elastic_twist = if self.dropped || load.lever_arm <= 0.0 {
            0.0
        } else {
            let moment = weight * load.lever_arm * self.twist.cos().max(0.0);
            traction
                .twist_for(moment, mu)
                .unwrap_or_else(|| saturated_twist(&traction, mu))
        };
        let pose_at = |slide: f64, twist: f64| {
            let (gx, gy) = self.geometry.down;
            let d = share * shift + slide;
            ImprintPose {
                dx: gx * d,
                dy: gy * d,
                theta: self.geometry.twist_sign * (share * elastic_twist + twist),
            }
        };
        let end = pose_at(self.slide, self.twist);
        let samples = self.params.smear_samples.max(1);
        let poses = if slipping || turning {
            (1..=samples)
                .map(|k| {
                    let t = f64::from(k) / f64::from(samples);
                    pose_at(
                        start.0 + t * (self.slide - start.0),
                        start.1 + t * (self.twist - start.1),
                    )
                })
                .collect()
        } else {
            vec![end]
        };
        let frame = LiftFrame {
            accel,
            load_n: weight,
            force_n: balance.force,
            shift_mm: shift,
            slide_mm: self.slide,
            twist_deg: self.twist.to_degrees(),
            stick_fraction: if slipping {
                0.0
            } else {
                traction.stick_fraction(shift, mu)
            },
            slipping,
            turning,
            dropped: self.dropped,
            cop_mm: traction.left_cop(),
        };
        (frame, poses)
    }
}

/// The elastic twist of a patch slipping in torsion. The points nearest
/// the centre of pressure never saturate (their traction `k_t·θ·ρ` vanishes
/// with ρ), so the moment only approaches its limit: the twist at 99.9 % of
/// it stands for the saturated patch.
fn saturated_twist(traction: &Traction, mu: f64) -> f64 {
    let limit = traction.moment_limit(mu);
    traction.twist_for(0.999 * limit, mu).unwrap_or(0.0)
}

/// The left pad's frame while lifting: its gel indentation at rest moved
/// to each of `poses` (about the patch's centre of pressure `cop`) and
/// averaged (the smear of an exposure during a slide), then rendered. An
/// empty pad (dropped object) renders the flat gel.
pub fn render_lift(
    sensor: &SensorParams,
    indentation: &[f64],
    cop: (f64, f64),
    poses: &[ImprintPose],
    dropped: bool,
    noise: &mut SensorNoise,
) -> RgbImage {
    if dropped {
        return render(sensor, &vec![0.0; indentation.len()], noise);
    }
    let mut acc = vec![0.0; indentation.len()];
    for pose in poses {
        for (a, v) in acc.iter_mut().zip(warp(sensor, indentation, cop, pose)) {
            *a += v;
        }
    }
    let n = poses.len().max(1) as f64;
    acc.iter_mut().for_each(|a| *a /= n);
    render(sensor, &acc, noise)
}

/// `field` moved by `pose` about `cop` (pad mm): each output pixel samples
/// the field where the inverse motion takes it, bilinearly. O(pixels).
pub fn warp(sensor: &SensorParams, field: &[f64], cop: (f64, f64), pose: &ImprintPose) -> Vec<f64> {
    let (w, h) = (sensor.width as usize, sensor.height as usize);
    let (px, py) = (sensor.pixel_width(), sensor.pixel_height());
    let (s, c) = (-pose.theta).sin_cos();
    let at = |col: isize, row: isize| -> f64 {
        if col < 0 || row < 0 || col >= w as isize || row >= h as isize {
            0.0
        } else {
            field[row as usize * w + col as usize]
        }
    };
    let mut out = Vec::with_capacity(w * h);
    for row in 0..h {
        for col in 0..w {
            let (x, y) = sensor.pixel_center(col as u32, row as u32);
            let (rx, ry) = (x - pose.dx - cop.0, y - pose.dy - cop.1);
            let (sx, sy) = (cop.0 + c * rx - s * ry, cop.1 + s * rx + c * ry);
            // Pad mm back to fractional pixel indices.
            let fc = (sx + 0.5 * sensor.pad_width) / px - 0.5;
            let fr = (0.5 * sensor.pad_height - sy) / py - 0.5;
            let (c0, r0) = (fc.floor(), fr.floor());
            let (tx, ty) = (fc - c0, fr - r0);
            let (c0, r0) = (c0 as isize, r0 as isize);
            let top = at(c0, r0) * (1.0 - tx) + at(c0 + 1, r0) * tx;
            let bottom = at(c0, r0 + 1) * (1.0 - tx) + at(c0 + 1, r0 + 1) * tx;
            out.push(top * (1.0 - ty) + bottom * ty);
        }
    }
    out
}

/// A lift at a fixed closure (no gripper in the loop), frame by frame: the
/// verdict and the left pad's rendered frame of each (the bare gel once the
/// object has dropped), after the frame at rest before it. For detector studies: what a controller that never
/// tightens would see. O(frames · pixels).
pub fn lift_at_closure(
    contact: &GraspContact,
    closure: f64,
    load: &Load,
    accel: &[f64],
    physics: LiftState,
    sensor: &SensorParams,
    noise: &mut SensorNoise,
) -> (RgbImage, Vec<(LiftFrame, RgbImage)>) {
    let dt = physics.params.frame_s;
    let balance = contact.balance(closure);
    let indentation = contact.left.gel_indentation(balance.delta_left);
    let rest = render(sensor, &indentation, noise);
    let mut physics = physics;
    let mut frames = Vec::with_capacity(accel.len());
    for &a in accel {
        let (frame, poses) = physics.step(contact, &balance, load, a, dt);
        let image = render_lift(
            sensor,
            &indentation,
            frame.cop_mm,
            &poses,
            frame.dropped,
            noise,
        );
        frames.push((frame, image));
    }
    (rest, frames)
}

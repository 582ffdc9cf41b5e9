//! Incipient-slip detection through the lift (docs/method.md, "The lift"):
//! the imprint's motion against the last frame before the lift, by image
//! registration, judged against the load the robot says it applies.
//!
//! Why these signals. While the whole patch sticks, the imprint moves
//! elastically with the load: its shift is proportional to `g + a`, at the
//! contact's tangential compliance. As the load nears the friction limit,
//! the patch's edge slips first, so the secant compliance (shift per unit
//! load) rises above what it was at the start of the lift; at gross slip
//! the shift grows with no rise in load at all. The detector therefore
//! reports, per frame, the compliance ratio and the shift's growth beyond
//! the elastic prediction, and the same for the rotation.
//!
//! Registration: a Gauss–Newton fit (inverse compositional, Baker &
//! Matthews 2004) of a translation and a rotation about the imprint's
//! centre, on the three colour channels at the control encoder's
//! resolution, in pad millimetres, over the pixels whose gradient shows
//! the imprint. O(imprint pixels · iterations) per frame; its share of a
//! ServoStep frame is in docs/benchmarks.md.

use std::collections::VecDeque;

use nalgebra::{Matrix3, Vector3};
use phytac_image::RgbImage;

/// Standard gravity, m/s².
pub const G: f64 = 9.81;

/// What the servo does while the robot lifts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum LiftPolicy {
    /// Detect slip and tighten.
    #[default]
    SlipAware,
    /// Keep the opening whatever the frames show (the paper's lift).
    Blind,
}

/// The detector's thresholds and the tightening law's bounds.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SlipConfig {
    /// Shift growth in one frame beyond the elastic prediction that counts
    /// as slip, mm. Several times the registration's noise on the
    /// simulator's frames at 32 × 56 (docs/method.md).
    pub drift_mm: f64,
    /// Rotation growth in one frame beyond the elastic prediction that
    /// counts as slip, degrees. Well above the rotation a round imprint's
    /// fit shows where there is none.
    pub twist_deg: f64,
    /// Secant compliance over the lift's first that counts as incipient
    /// slip. A Winkler sphere's patch's compliance is 1.38× its elastic
    /// value at 80 % of the friction limit, 2× at the limit: a grasp held
    /// with a 10 % margin stays below 1.35 through its lift.
    pub compliance_ratio: f64,
    /// Shift below which the compliance ratio is not read (noise), mm.
    pub min_shift_mm: f64,
    /// Frames after a tightening while the gripper follows it (its lag):
    /// not judged; the reference is taken again after them.
    pub refractory_frames: u32,
    /// Unexplained shift since the last tightening at which the object is
    /// sliding out: ABORT, mm (before any tightening: tighten).
    pub abort_slide_mm: f64,
    /// Force added per tightening, as a fraction of the estimated force.
    pub tighten_ratio: f64,
    /// Tightenings per lift.
    pub max_tightenings: u32,
    /// Force added before any slip, at the first PRELOAD frame (else at
    /// the lift's first frame), as a fraction of the estimated force (0:
    /// none): the anticipatory rise of grip force ahead of the coming
    /// load. 0.25 by default, held through the lift's acceleration and
    /// returned after it ([`Self::lift_margin_kept`]): the shipped goal
    /// model's grasps spread both ways around F_slip at HOLD, and the
    /// raise covers the low ones while the load peaks without leaving the
    /// high ones over-squeezed once it has passed (docs/grasp_experiment.md
    /// has the measured trade).
    pub lift_margin: f64,
    /// Share of the anticipatory raise kept once the arm's acceleration is
    /// over with no slip seen (1: never relaxed). 0 by default: the grip
    /// follows the load back down to the goal's force, which the goal
    /// sized for the lift's peak load.
    #[serde(default)]
    pub lift_margin_kept: f64,
    /// Pad width and height, mm: the frame's scale.
    pub pad_mm: (f64, f64),
}

impl Default for SlipConfig {
    fn default() -> Self {
        Self {
            drift_mm: 0.15,
            twist_deg: 4.0,
            compliance_ratio: 1.35,
            min_shift_mm: 0.1,
            refractory_frames: 2,
            abort_slide_mm: 3.0,
            tighten_ratio: 0.15,
            max_tightenings: 4,
            lift_margin: 0.25,
            lift_margin_kept: 0.0,
            pad_mm: (20.0, 35.0),
        }
    }
}

/// The imprint's motion at one lift frame against the reference.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SlipReading {
    /// Translation, mm, image axes (x right, y down).
    pub shift_mm: (f64, f64),
    /// Rotation, rad, in image axes (clockwise as the image shows it).
    pub twist_rad: f64,
    /// Shift growth this frame beyond the elastic prediction, mm.
    pub unexplained_mm: f64,
    /// Rotation growth this frame beyond the elastic prediction, rad.
    pub unexplained_twist_rad: f64,
    /// Secant compliance over the lift's first (1 until it can be read).
    pub compliance_ratio: f64,
    /// Tightenings so far in this lift.
    pub tightenings: u32,
}

/// What the detector makes of a lift frame.
#[derive(Debug, Clone, PartialEq)]
pub enum SlipVerdict {
    /// Holding.
    Holds,
    /// Slip seen: tighten, for this reason.
    Tighten(String),
    /// A slip tightening has not stopped: ABORT, for this reason.
    Lost(String),
}

/// The reference frame prepared for registration: its channels, their
/// gradients, the fit's steepest-descent images and Hessian.
#[derive(Debug, Clone)]
pub struct Reference {
    width: usize,
    height: usize,
    /// mm per pixel, x and y.
    scale: (f64, f64),
    channels: Vec<[f32; 3]>,
    /// The pixels the fit reads (those whose gradient shows the imprint)
    /// and their steepest-descent rows, one per channel.
    active: Vec<(usize, [[f64; 3]; 3])>,
    hessian_inv: Matrix3<f64>,
    center: (f64, f64),
    /// Grey level per channel, and the imprint's summed departure from it.
    grey: [f32; 3],
    energy: f64,
}

impl Reference {
    /// Prepares `image` as the reference; `None` when it shows no imprint
    /// to register against (a flat frame). O(pixels).
    pub fn new(image: &RgbImage, pad_mm: (f64, f64)) -> Option<Self> {
        let (w, h) = (image.width as usize, image.height as usize);
        if w < 3 || h < 3 || image.data.len() != w * h * 3 {
            return None;
        }
        let scale = (pad_mm.0 / w as f64, pad_mm.1 / h as f64);
        let channels: Vec<[f32; 3]> = image
            .data
            .chunks_exact(3)
            .map(|p| [f32::from(p[0]), f32::from(p[1]), f32::from(p[2])])
            .collect();
        // The imprint's centre: the centroid of the departure from each
        // channel's median (the difference image's grey level).
        let median = |c: usize| {
            let mut v: Vec<f32> = channels.iter().map(|p| p[c]).collect();
            v.sort_by(f32::total_cmp);
            v[v.len() / 2]
        };
        let med = [median(0), median(1), median(2)];
        let (mut sw, mut sx, mut sy) = (0.0, 0.0, 0.0);
        for (i, p) in channels.iter().enumerate() {
            let m: f64 = (0..3).map(|c| f64::from((p[c] - med[c]).abs())).sum();
            // Only the imprint: the background's slow residual would pull
            // the centre toward the frame's middle.
            let m = if m > IMPRINT_LEVELS { m } else { 0.0 };
            let (x, y) = pixel_mm(i % w, i / w, scale);
            sw += m;
            sx += m * x;
            sy += m * y;
        }
        if sw <= 0.0 {
            return None;
        }
        let center = (sx / sw, sy / sw);
        let energy = sw;
        let at = |col: usize, row: usize, c: usize| f64::from(channels[row * w + col][c]);
        let mut active = Vec::new();
        let mut hessian = Matrix3::zeros();
        for row in 0..h {
            for col in 0..w {
                let (xl, xr) = (col.saturating_sub(1), (col + 1).min(w - 1));
                let (yu, yd) = (row.saturating_sub(1), (row + 1).min(h - 1));
                let (x, y) = pixel_mm(col, row, scale);
                let mut sd = [[0.0; 3]; 3];
                let mut steep = 0.0;
                for (c, s) in sd.iter_mut().enumerate() {
                    let dx = at(xr, row, c) - at(xl, row, c);
                    let dy = at(col, yd, c) - at(col, yu, c);
                    steep += dx.abs() + dy.abs();
                    let gx = dx / ((xr - xl) as f64 * scale.0);
                    let gy = dy / ((yd - yu) as f64 * scale.1);
                    *s = [gx, gy, -gx * (y - center.1) + gy * (x - center.0)];
                }
                // The flat background carries no information on the
                // motion, only noise: the fit skips it.
                if steep >= ACTIVE_LEVELS {
                    for s in &sd {
                        let v = Vector3::from(*s);
                        hessian += v * v.transpose();
                    }
                    active.push((row * w + col, sd));
                }
            }
        }
        // A flat frame has no gradient to register against.
        let trace = hessian.trace();
        if !(trace.is_finite() && trace > 1e-6) {
            return None;
        }
        let hessian_inv = hessian.try_inverse()?;
        Some(Self {
            width: w,
            height: h,
            scale,
            channels,
            active,
            hessian_inv,
            center,
            grey: med,
            energy,
        })
    }

    /// The share of the reference's imprint `image` still shows (its
    /// summed departure from the reference's grey level): near 0 once the
    /// object has left the pad. O(pixels).
    pub fn imprint_share(&self, image: &RgbImage) -> f64 {
        let now: f64 = image
            .data
            .chunks_exact(3)
            .map(|p| {
                let m: f64 = (0..3)
                    .map(|c| (f64::from(p[c]) - f64::from(self.grey[c])).abs())
                    .sum();
                if m > IMPRINT_LEVELS {
                    m
                } else {
                    0.0
                }
            })
            .sum();
        now / self.energy.max(1e-9)
    }

    /// The translation (mm, image axes) and rotation (rad, image axes)
    /// that carry the reference onto `image`, and the fit's residual (sum
    /// of squared differences): Gauss–Newton from `guess` (the last
    /// frame's motion). When that fit's residual is more than twice the
    /// last frame's (`last_residual`; always on a first frame), the imprint
    /// may have moved farther than Gauss–Newton sees (a slip): the fit is
    /// also started from the best whole-pixel translation within
    /// ±[`SEARCH_PX`] of the guess, which wins only by a clear margin
    /// ([`SEARCH_WIN`]). O(imprint pixels · 24), O(imprint pixels · 105) with the search.
    /// `None` for a frame of another size, or a fit that does not converge.
    pub fn register(
        &self,
        image: &RgbImage,
        guess: Motion,
        last_residual: Option<f64>,
    ) -> Option<(Motion, f64)> {
        let (w, h) = (self.width, self.height);
        if image.width as usize != w || image.height as usize != h || image.data.len() != w * h * 3
        {
            return None;
        }
        let from_guess = self.refine(
            image,
            Vector3::new(guess.shift_mm.0, guess.shift_mm.1, guess.twist_rad),
        );
        let steady = match (from_guess, last_residual) {
            (Some((_, r)), Some(r0)) => r <= 2.0 * r0 + 1.0,
            _ => false,
        };
        let (p, residual) = if steady {
            from_guess?
        } else {
            let (gc, gr) = (
                (guess.shift_mm.0 / self.scale.0).round() as i64,
                (guess.shift_mm.1 / self.scale.1).round() as i64,
            );
            let (best, at_guess) = self.search(image, gc, gr);
            let moved = best.0 < SEARCH_WIN * at_guess && (best.1, best.2) != (gc, gr);
            let from_search = moved
                .then(|| {
                    self.refine(
                        image,
                        Vector3::new(
                            best.1 as f64 * self.scale.0,
                            best.2 as f64 * self.scale.1,
                            guess.twist_rad,
                        ),
                    )
                })
                .flatten();
            match (from_guess, from_search) {
                (Some(a), Some(b)) => {
                    if b.1 < SEARCH_WIN * a.1 {
                        b
                    } else {
                        a
                    }
                }
                (a, b) => a.or(b)?,
            }
        };
        // W(x; p) carries a reference point to where the frame shows it:
        // p is the imprint's motion.
        Some((
            Motion {
                shift_mm: (p[0], p[1]),
                twist_rad: p[2],
            },
            residual,
        ))
    }

    /// The whole-pixel translation within ±[`SEARCH_PX`] of (gc, gr) that
    /// matches best, rotation ignored: (its SSD, column, row), and the SSD
    /// at (gc, gr). Every reference pixel is compared with the frame's
    /// pixel the shift takes it to, clamped at the frame's edge, so each
    /// shift scores the same pixels and none wins by pushing the imprint
    /// out of the frame. O(imprint pixels · 81).
    fn search(&self, image: &RgbImage, gc: i64, gr: i64) -> ((f64, i64, i64), f64) {
        let (w, h) = (self.width, self.height);
        let mut best = (f64::INFINITY, gc, gr);
        let mut at_guess = f64::INFINITY;
        for dr in -SEARCH_PX..=SEARCH_PX {
            for dc in -SEARCH_PX..=SEARCH_PX {
                let (sc, sr) = (gc + dc, gr + dr);
                let mut sum = 0.0;
                for (i, _) in &self.active {
                    let (row, col) = ((i / w) as i64, (i % w) as i64);
                    let r2 = (row + sr).clamp(0, h as i64 - 1) as usize;
                    let c2 = (col + sc).clamp(0, w as i64 - 1) as usize;
                    let a = &self.channels[*i];
                    let b = &image.data[(r2 * w + c2) * 3..][..3];
                    for c in 0..3 {
                        let d = f64::from(b[c]) - f64::from(a[c]);
                        sum += d * d;
                    }
                }
                if dc == 0 && dr == 0 {
                    at_guess = sum;
                }
                if sum < best.0 {
                    best = (sum, sc, sr);
                }
            }
        }
        (best, at_guess)
    }

    /// Gauss–Newton from `p`: at most [`MAX_ITERATIONS`] of O(imprint
    /// pixels). The
    /// motion and its residual (sum of squared differences).
    fn refine(&self, image: &RgbImage, mut p: Vector3<f64>) -> Option<(Vector3<f64>, f64)> {
        let (w, h) = (self.width, self.height);
        // The frame bilinearly at (x, y) mm, all three channels.
        let sample = |x: f64, y: f64| -> [f64; 3] {
            let fc = (x / self.scale.0 - 0.5).clamp(0.0, (w - 1) as f64);
            let fr = (y / self.scale.1 - 0.5).clamp(0.0, (h - 1) as f64);
            let (c0, r0) = (fc.floor() as usize, fr.floor() as usize);
            let (c1, r1) = ((c0 + 1).min(w - 1), (r0 + 1).min(h - 1));
            let (tx, ty) = (fc - c0 as f64, fr - r0 as f64);
            let weights = [
                (r0 * w + c0, (1.0 - tx) * (1.0 - ty)),
                (r0 * w + c1, tx * (1.0 - ty)),
                (r1 * w + c0, (1.0 - tx) * ty),
                (r1 * w + c1, tx * ty),
            ];
            let mut v = [0.0; 3];
            for (k, wgt) in weights {
                for (c, out) in v.iter_mut().enumerate() {
                    *out += wgt * f64::from(image.data[k * 3 + c]);
                }
            }
            v
        };
        let mut residual = f64::INFINITY;
        for _ in 0..MAX_ITERATIONS {
            let (s, co) = p[2].sin_cos();
            let mut b = Vector3::zeros();
            let mut ssd = 0.0;
            for (i, sd) in &self.active {
                let (x, y) = pixel_mm(i % w, i / w, self.scale);
                let (rx, ry) = (x - self.center.0, y - self.center.1);
                let wx = self.center.0 + co * rx - s * ry + p[0];
                let wy = self.center.1 + s * rx + co * ry + p[1];
                let v = sample(wx, wy);
                for c in 0..3 {
                    let err = v[c] - f64::from(self.channels[*i][c]);
                    b += Vector3::from(sd[c]) * err;
                    ssd += err * err;
                }
            }
            residual = ssd;
            let dp = self.hessian_inv * b;
            p -= dp;
            if !p.iter().all(|v| v.is_finite()) {
                return None;
            }
            if dp[0].abs() < 1e-4 && dp[1].abs() < 1e-4 && dp[2].abs() < 1e-5 {
                break;
            }
        }
        Some((p, residual))
    }
}

/// Whole pixels searched each way around the last frame's motion.
pub const SEARCH_PX: i64 = 4;

/// Summed gradient (three channels, both axes, 8-bit levels across two
/// pixels) from which a pixel takes part in the fit: well above the
/// sensor noise's (0.6 levels a pixel) and the background residual's.
const ACTIVE_LEVELS: f64 = 6.0;

/// Gauss–Newton iterations at most per start.
const MAX_ITERATIONS: usize = 12;

/// Summed departure from the grey level (three channels, 8-bit levels)
/// above which a pixel belongs to the imprint.
const IMPRINT_LEVELS: f64 = 12.0;

/// A whole-pixel match elsewhere replaces the last frame's motion as the
/// fit's start only when its mean squared difference is below this share
/// of the start's: a threaded or knurled imprint matches itself one period
/// away nearly as well.
const SEARCH_WIN: f64 = 0.5;

/// The imprint's rigid motion against a reference.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Motion {
    /// Translation, mm, image axes (x right, y down).
    pub shift_mm: (f64, f64),
    /// Rotation, rad, image axes.
    pub twist_rad: f64,
}

fn pixel_mm(col: usize, row: usize, scale: (f64, f64)) -> (f64, f64) {
    ((col as f64 + 0.5) * scale.0, (row as f64 + 0.5) * scale.1)
}

/// One quantity the watch follows through the lift (the shift along the
/// load, or the twist with the load's sense): its value against the lift's
/// start, its elastic compliance, the last frame's value and load.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
struct Track {
    /// Value the current reference carries (after a re-reference).
    offset: f64,
    /// Value per unit load (per m/s²) of the lift's first clear frame.
    compliance: Option<f64>,
    /// Last frame's value and load.
    prev: Option<(f64, f64)>,
}

impl Track {
    /// Takes this frame's `value` (against the lift's start) at `load`;
    /// returns its growth beyond what the load explains. While the load
    /// rises the value may grow at the compliance; while it falls it may
    /// not grow at all (an unloading patch sticks again).
    fn update(&mut self, value: f64, load: f64, clear: f64) -> f64 {
        if self.compliance.is_none() && value >= clear {
            self.compliance = Some(value / load);
        }
        let unexplained = match self.prev {
            Some((v0, l0)) => {
                let c = self
                    .compliance
                    .unwrap_or(if l0 > 0.0 { v0 / l0 } else { 0.0 });
                (value - v0) - c * (load - l0).max(0.0)
            }
            None => 0.0,
        };
        self.prev = Some((value, load));
        unexplained
    }

    /// The value the load explains now, from the last frame: what a new
    /// reference carries.
    fn carried(&self, load: f64) -> f64 {
        match self.prev {
            Some((v0, l0)) => {
                let c = self
                    .compliance
                    .unwrap_or(if l0 > 0.0 { v0 / l0 } else { 0.0 });
                v0 + c * (load - l0).max(0.0)
            }
            None => 0.0,
        }
    }

    /// Re-references at `load`, carrying what the load explains.
    fn rebase(&mut self, load: f64) {
        self.offset = self.carried(load);
        self.prev = Some((self.offset, load));
    }
}

/// One session's lift watch: the reference, the elastic baseline, the
/// tightenings, and the closing frames' force-per-closure slope that sizes
/// a tightening.
///
/// The shift is read along the load's direction in the image (the first
/// clear shift's) and the twist in the load's sense, so that an imprint
/// growing as the grip tightens is not mistaken for motion. After a
/// tightening the reference is taken again once the gripper has settled,
/// carrying the shift and twist the load explains. The reference image is
/// not serialized (a resume token carries no image): a lift resumed on
/// another replica takes its first frame as the reference.
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct LiftWatch {
    #[serde(skip)]
    last_closing: Option<RgbImage>,
    #[serde(skip)]
    reference: Option<Reference>,
    #[serde(skip)]
    guess: Motion,
    #[serde(skip)]
    last_residual: Option<f64>,
    lifting: bool,
    /// Unit direction of the load in the image (image axes).
    direction: Option<(f64, f64)>,
    /// Sense of the twist the load gives (±1).
    twist_sense: Option<f64>,
    shift: Track,
    twist: Track,
    tightenings: u32,
    /// Frames left before the reference is taken again after a tightening.
    settling: u32,
    /// Shift beyond the load's elastic prediction summed since the lift's
    /// start or the last tightening, mm.
    unexplained_total: f64,
    /// (opening mm, force N) of the last closing frames in contact.
    closing: VecDeque<(f64, f64)>,
    /// The gripper's command, mm: the robot's own when its frame says it,
    /// else the first frame's feedback (the gripper at rest as the stream
    /// starts) plus every Δu answered since.
    #[serde(default)]
    commanded_mm: Option<f64>,
    /// The largest load of this lift so far, m/s² (g + a).
    #[serde(default)]
    peak_load: f64,
    /// A PRELOAD frame was served: the lift's margin is raised before it.
    #[serde(default)]
    preloaded: bool,
    /// The anticipatory raise's closing step, mm (0: none answered).
    #[serde(default)]
    raised_mm: f64,
    /// The raise has been returned (SERVO_MODE_RELAX answered).
    #[serde(default)]
    relaxed: bool,
}

impl PartialEq for LiftWatch {
    fn eq(&self, other: &Self) -> bool {
        // What a resume token carries.
        self.lifting == other.lifting
            && self.direction == other.direction
            && self.twist_sense == other.twist_sense
            && self.shift == other.shift
            && self.twist == other.twist
            && self.tightenings == other.tightenings
            && self.settling == other.settling
            && self.unexplained_total == other.unexplained_total
            && self.closing == other.closing
            && self.commanded_mm == other.commanded_mm
            && self.peak_load == other.peak_load
            && self.preloaded == other.preloaded
            && self.raised_mm == other.raised_mm
            && self.relaxed == other.relaxed
    }
}

/// Share of the reference's imprint below which the object has left the
/// pad.
const VANISHED_SHARE: f64 = 0.25;

/// Twist that counts as clear (its sense is read from it), rad.
const CLEAR_TWIST_RAD: f64 = 0.5 * std::f64::consts::PI / 180.0;

/// The most lead a gripper's compliance is taken to hold, mm: past it the
/// command the session integrated no longer describes the robot's.
const MAX_LEAD_MM: f64 = 10.0;

/// Arm acceleration at or below which the lift's acceleration is over,
/// m/s² (a robot at constant speed reports 0).
const COASTING_MPS2: f64 = 0.05;

/// Least peak acceleration of a lift whose end releases the raise, m/s²:
/// a lift that reports no acceleration keeps it.
const ACCELERATED_MPS2: f64 = 0.2;

/// Closing frames kept for the force-per-closure slope.
const SLOPE_FRAMES: usize = 8;

/// Least opening change between two closing frames kept for the slope, mm.
const SLOPE_SPACING_MM: f64 = 0.01;

impl LiftWatch {
    /// Whether the lift has begun.
    pub fn lifting(&self) -> bool {
        self.lifting
    }

    /// Records a closing frame: its image (the reference should the lift
    /// begin next) and, in contact, its opening and estimated force when
    /// the opening moved since the last one kept.
    pub fn closing_frame(
        &mut self,
        image: &RgbImage,
        feedback_mm: f64,
        force_n: f64,
        in_contact: bool,
    ) {
        self.last_closing = Some(image.clone());
        // A frame that barely moved tells nothing of the slope: the points
        // kept are at least SLOPE_SPACING_MM apart, so that a gripper
        // settled at HOLD still has the last closing it did on record.
        let moved = self
            .closing
            .back()
            .is_none_or(|&(last, _)| (last - feedback_mm).abs() >= SLOPE_SPACING_MM);
        if in_contact && moved {
            if self.closing.len() == SLOPE_FRAMES {
                self.closing.pop_front();
            }
            self.closing.push_back((feedback_mm, force_n));
        }
    }

    /// Whether a preload frame was served.
    pub fn preloaded(&self) -> bool {
        self.preloaded
    }

    /// Records a preload frame (held, about to lift): it is the lift's
    /// reference should the lift begin next and, in contact, a point of
    /// the force-per-closure slope; the frames while the fingers follow
    /// the preload's raise count down its settling, so that a lift begun
    /// after they settled is judged from its first frame.
    pub fn preload_frame(&mut self, image: &RgbImage, feedback_mm: f64, force_n: f64) {
        self.closing_frame(image, feedback_mm, force_n, true);
        self.preloaded = true;
        self.settling = self.settling.saturating_sub(1);
    }

    /// Records the Δu answered to a frame (closing or lift) whose opening
    /// was `feedback_mm`: the robot adds it to its command.
    pub fn answered(&mut self, feedback_mm: f64, delta_u_mm: f64) {
        let command = self.commanded_mm.get_or_insert(feedback_mm);
        *command += delta_u_mm;
    }

    /// Takes the robot's own commanded opening, mm, for this frame.
    pub fn commanded(&mut self, command_mm: f64) {
        self.commanded_mm = Some(command_mm);
    }

    /// How far the fingers at `feedback_mm` trail the command, mm: the
    /// squeeze a series-elastic gripper holds in its own compliance
    /// (servo force = stiffness × lead), within [0, 10] mm. 0 before any
    /// frame was answered.
    pub fn lead_mm(&self, feedback_mm: f64) -> f64 {
        self.commanded_mm
            .map_or(0.0, |c| (feedback_mm - c).clamp(0.0, MAX_LEAD_MM))
    }

    /// Force gained per mm of closing over the last closing frames, N/mm
    /// (least squares), when they moved enough to tell.
    pub fn force_slope(&self) -> Option<f64> {
        let n = self.closing.len() as f64;
        if n < 3.0 {
            return None;
        }
        let mx = self.closing.iter().map(|p| -p.0).sum::<f64>() / n;
        let my = self.closing.iter().map(|p| p.1).sum::<f64>() / n;
        let sxx: f64 = self.closing.iter().map(|p| (-p.0 - mx).powi(2)).sum();
        let sxy: f64 = self.closing.iter().map(|p| (-p.0 - mx) * (p.1 - my)).sum();
        (sxx > 1e-4).then(|| sxy / sxx).filter(|s| *s > 1e-3)
    }

    /// The command step, mm, that adds `ratio` of the force `force_n` to
    /// the grip of fingers at `feedback_mm`. A gripper is a position servo
    /// with its own compliance in series with the contact's, so a command
    /// moves the fingers only part of the way: the contact gains force at
    /// the closing frames' force-per-closure slope per mm the fingers
    /// travel, and the gripper's servo holds its force in the lead the
    /// fingers trail the command by. Adding `ratio` of the force then takes
    /// `ratio · (F / slope + lead)` of command, whatever the scale of the
    /// force estimate (slope and force scale alike). Within
    /// [0.02, 4·max_step_mm]; `max_step_mm` plus `ratio` of the lead when
    /// the slope could not be read. O(closing frames kept).
    pub fn tighten_step_mm(
        &self,
        force_n: f64,
        feedback_mm: f64,
        ratio: f64,
        max_step_mm: f64,
    ) -> f64 {
        let lead = ratio * self.lead_mm(feedback_mm);
        match self.force_slope() {
            Some(slope) => (ratio * force_n.max(0.0) / slope + lead).clamp(0.02, 4.0 * max_step_mm),
            None => max_step_mm + lead,
        }
    }

    /// Marks the lift begun without watching it (the blind policy).
    pub fn begin_blind(&mut self) {
        self.lifting = true;
        self.last_closing = None;
    }

    /// Tightenings in this lift.
    pub fn tightenings(&self) -> u32 {
        self.tightenings
    }

    /// Records that the lift's anticipatory tightening was answered, a
    /// closing step of `step_mm`: the gripper follows it as it would a
    /// tightening, which it does not count.
    pub fn anticipated(&mut self, config: &SlipConfig, step_mm: f64) {
        self.settling = config.refractory_frames + 1;
        self.raised_mm += step_mm.abs();
    }

    /// The opening step that returns the anticipatory raise at a lift
    /// frame of arm acceleration `accel` (after [`Self::lift_frame`] judged
    /// it holding), mm, when it is due: the arm's acceleration is over
    /// after a peak, no slip was tightened, the fingers have settled, and
    /// the raise was not returned yet. Grip force then follows the load
    /// back down, as a person's does (grip and load force rise and fall
    /// together), but never below the force that keeps the friction's
    /// utilisation at what it was at the lift's peak, where it held: the
    /// raised grip `(1 + m)·F` scaled by the load's fall `(g + a)/(g +
    /// a_peak)`. So a fast lift returns all of the raise, a slow one part
    /// of it; `lift_margin_kept` keeps a share of what would be returned.
    /// The step is that share of the raise's own step (force per mm taken
    /// as constant over it, as the raise did). Returns the step, mm, and
    /// the share of the raise it returns; `None` otherwise. O(1).
    pub fn relax_step_mm(&self, accel: f64, config: &SlipConfig) -> Option<(f64, f64)> {
        let due = self.lifting
            && !self.relaxed
            && self.tightenings == 0
            && self.settling == 0
            && self.peak_load >= G + ACCELERATED_MPS2
            && accel <= COASTING_MPS2;
        let m = config.lift_margin;
        if !due || m <= 0.0 {
            return None;
        }
        let fall = 1.0 - (G + accel).max(0.0) / self.peak_load;
        let share = (1.0 - config.lift_margin_kept) * ((1.0 + m) * fall / m).clamp(0.0, 1.0);
        let step = share * self.raised_mm;
        (step > 0.0).then_some((step, share))
    }

    /// Records that the raise was returned: the frames while the fingers
    /// follow are not judged, and the reference is taken again after them.
    pub fn relaxed(&mut self, config: &SlipConfig) {
        self.relaxed = true;
        self.settling = config.refractory_frames + 1;
    }

    /// Records that a tightening was answered: the frames while the
    /// gripper follows it are not judged, and the reference is taken
    /// again after them.
    pub fn tightened(&mut self, config: &SlipConfig) {
        self.tightenings += 1;
        // `refractory_frames` frames skipped, the next one the new
        // reference.
        self.settling = config.refractory_frames + 1;
        // What the slide does from here tells whether the tightening
        // stopped it.
        self.unexplained_total = 0.0;
    }

    /// One lift frame at arm acceleration `accel` m/s²: the reading and
    /// the verdict. The first lift frame's reference is the last closing
    /// frame (or, resumed, this one). O(pixels · (search + iterations)).
    pub fn lift_frame(
        &mut self,
        image: &RgbImage,
        accel: f64,
        config: &SlipConfig,
    ) -> (SlipReading, SlipVerdict) {
        let load = (G + accel).max(1e-3);
        // Unloading, a Mindlin patch sticks again and its shift falls more
        // slowly than the load (hysteresis): the secant compliance rises
        // with no slip at all, so it is read on the loading branch only.
        let loading = load >= self.peak_load;
        self.peak_load = self.peak_load.max(load);
        if !self.lifting {
            self.lifting = true;
            self.reference = self
                .last_closing
                .take()
                .and_then(|r| Reference::new(&r, config.pad_mm));
            // Before the lift the pads carry no load and the imprint sits
            // where the reference shows it.
            self.shift.prev = Some((0.0, 0.0));
            self.twist.prev = Some((0.0, 0.0));
        }
        let plain = |s: &Self| SlipReading {
            compliance_ratio: 1.0,
            tightenings: s.tightenings,
            ..SlipReading::default()
        };
        let rebase = self.reference.is_none() || self.settling == 1;
        self.settling = self.settling.saturating_sub(1);
        if rebase {
            // Resumed mid-lift, no imprint before the lift, or the gripper
            // has followed a tightening and the imprint has its new shape:
            // this frame is the reference, carrying what the load explains.
            self.reference = Reference::new(image, config.pad_mm);
            self.guess = Motion::default();
            self.last_residual = None;
            self.shift.rebase(load);
            self.twist.rebase(load);
            return (plain(self), SlipVerdict::Holds);
        }
        if self.settling > 0 {
            return (plain(self), SlipVerdict::Holds);
        }
        if let Some(share) = self
            .reference
            .as_ref()
            .map(|r| r.imprint_share(image))
            .filter(|&s| s < VANISHED_SHARE)
        {
            return (
                plain(self),
                SlipVerdict::Lost(format!(
                    "the imprint is gone ({:.0} % of the lift's start): the object has left the pad",
                    100.0 * share
                )),
            );
        }
        let Some(motion) = self
            .reference
            .as_ref()
            .and_then(|r| r.register(image, self.guess, self.last_residual))
        else {
            return (plain(self), SlipVerdict::Holds);
        };
        let (motion, residual) = motion;
        self.guess = motion;
        self.last_residual = Some(residual);
        let (dx, dy) = motion.shift_mm;
        let magnitude = dx.hypot(dy);
        if self.direction.is_none() && magnitude >= config.min_shift_mm {
            self.direction = Some((dx / magnitude, dy / magnitude));
        }
        if self.twist_sense.is_none() && motion.twist_rad.abs() >= CLEAR_TWIST_RAD {
            self.twist_sense = Some(motion.twist_rad.signum());
        }
        let along = self.shift.offset
            + self
                .direction
                .map_or(magnitude, |(ux, uy)| dx * ux + dy * uy);
        let twist = self.twist.offset
            + self
                .twist_sense
                .map_or(motion.twist_rad.abs(), |s| s * motion.twist_rad);
        let unexplained = self.shift.update(along, load, config.min_shift_mm);
        let unexplained_twist = self.twist.update(twist, load, CLEAR_TWIST_RAD);
        let ratio = match self.shift.compliance {
            Some(c) if self.tightenings == 0 && loading && along >= config.min_shift_mm => {
                along / load / c
            }
            _ => 1.0,
        };
        self.unexplained_total += unexplained.max(0.0);
        let reading = SlipReading {
            shift_mm: (dx, dy),
            twist_rad: motion.twist_rad,
            unexplained_mm: unexplained,
            unexplained_twist_rad: unexplained_twist,
            compliance_ratio: ratio,
            tightenings: self.tightenings,
        };
        // A slide is ABORT only once a tightening has failed to stop it:
        // before any, a large apparent slide (a turning imprint the
        // translation fit reads as one) is answered as a slip.
        let slid = self.unexplained_total > config.abort_slide_mm;
        if slid && self.tightenings > 0 {
            let why = format!(
                "gross slip: the imprint slid {:.1} mm beyond the load's elastic shift since tightening {}",
                self.unexplained_total, self.tightenings
            );
            return (reading, SlipVerdict::Lost(why));
        }
        let seen = if slid {
            Some(format!(
                "gross slip: the imprint slid {:.1} mm beyond the load's elastic shift",
                self.unexplained_total
            ))
        } else if unexplained > config.drift_mm {
            Some(format!(
                "slip: the imprint moved {unexplained:.2} mm more than the load explains"
            ))
        } else if unexplained_twist.to_degrees() > config.twist_deg {
            Some(format!(
                "torsional slip: the imprint turned {:.1}° more than the load explains",
                unexplained_twist.to_degrees()
            ))
        } else if ratio > config.compliance_ratio {
            Some(format!(
                "incipient slip: compliance {ratio:.2}× the lift's first frame"
            ))
        } else {
            None
        };
        let verdict = match seen {
            Some(why) if self.tightenings >= config.max_tightenings => {
                SlipVerdict::Lost(format!("{why}, after {} tightenings", self.tightenings))
            }
            Some(why) => SlipVerdict::Tighten(why),
            None => SlipVerdict::Holds,
        };
        (reading, verdict)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A smooth blob at (cx, cy) px rotated by `theta`, elongated so that
    /// rotation shows, on a grey background.
    fn blob(w: u32, h: u32, cx: f64, cy: f64, theta: f64) -> RgbImage {
        let mut data = Vec::with_capacity((w * h * 3) as usize);
        let (s, c) = theta.sin_cos();
        for row in 0..h {
            for col in 0..w {
                let (x, y) = (f64::from(col) + 0.5 - cx, f64::from(row) + 0.5 - cy);
                let (u, v) = (c * x + s * y, -s * x + c * y);
                let g = (-(u * u) / 18.0 - (v * v) / 4.0).exp();
                for k in 0..3 {
                    let gain = [90.0, -60.0, 40.0][k];
                    data.push(
                        (110.0 + gain * g * (1.0 + 0.3 * u / 4.0))
                            .round()
                            .clamp(0.0, 255.0) as u8,
                    );
                }
            }
        }
        RgbImage::new(w, h, data).expect("image")
    }

    #[test]
    fn registration_recovers_a_known_shift_and_turn() {
        let pad = (20.0, 35.0);
        let reference = Reference::new(&blob(32, 56, 16.0, 28.0, 0.0), pad).expect("imprint");
        let scale = 20.0 / 32.0;
        for (dx, dy, theta) in [
            (0.0, 0.0, 0.0),
            (1.3, -0.7, 0.0),
            (0.0, 2.2, 0.05),
            (-0.6, 0.4, -0.08),
        ] {
            let moved = blob(32, 56, 16.0 + dx, 28.0 + dy, theta);
            let (m, _) = reference
                .register(&moved, Motion::default(), None)
                .expect("converges");
            let ((sx, sy), t) = (m.shift_mm, m.twist_rad);
            assert!(
                (sx - dx * scale).abs() < 0.05 && (sy - dy * scale).abs() < 0.05,
                "shift ({sx:.3}, {sy:.3}) mm, moved ({:.3}, {:.3})",
                dx * scale,
                dy * scale
            );
            assert!((t - theta).abs() < 0.01, "turn {t:.4}, moved {theta}");
        }
    }

    #[test]
    fn a_flat_frame_is_no_reference() {
        let flat = RgbImage::new(32, 56, vec![110; 32 * 56 * 3]).expect("image");
        assert!(Reference::new(&flat, (20.0, 35.0)).is_none());
    }

    /// The watch over a lift whose imprint follows `shifts` (px along y)
    /// at loads `accels`.
    fn watch_over(shifts: &[f64], accels: &[f64]) -> Vec<(SlipReading, SlipVerdict)> {
        let config = SlipConfig::default();
        let mut watch = LiftWatch::default();
        watch.closing_frame(&blob(32, 56, 16.0, 28.0, 0.0), 50.0, 1.0, true);
        shifts
            .iter()
            .zip(accels)
            .map(|(&s, &a)| {
                let out = watch.lift_frame(&blob(32, 56, 16.0, 28.0 - s, 0.0), a, &config);
                if matches!(out.1, SlipVerdict::Tighten(_)) {
                    watch.tightened(&config);
                }
                out
            })
            .collect()
    }

    #[test]
    fn an_elastic_lift_holds_and_a_slide_is_seen() {
        // Elastic: the shift follows the load (0.1 px per m/s² of g + a).
        let accels = [0.5, 1.0, 1.5, 2.0, 2.0, 1.0, 0.0, 0.0];
        let elastic: Vec<f64> = accels.iter().map(|a| 0.1 * (G + a)).collect();
        let held = watch_over(&elastic, &accels);
        assert!(
            held.iter().all(|(_, v)| *v == SlipVerdict::Holds),
            "{held:?}"
        );
        // The same lift, sliding from the fourth frame on.
        let mut sliding = elastic.clone();
        for (k, s) in sliding.iter_mut().enumerate().skip(3) {
            *s += 0.4 * (k - 2) as f64;
        }
        let seen = watch_over(&sliding, &accels);
        let first = seen
            .iter()
            .position(|(_, v)| matches!(v, SlipVerdict::Tighten(_)))
            .expect("the slide is seen");
        assert_eq!(first, 3, "{seen:?}");
    }

    #[test]
    fn a_large_slide_is_tightened_before_it_is_given_up() {
        // One frame's jump of 6 px (3.75 mm, past abort_slide_mm) after
        // two elastic frames, then either stuck again or sliding on at
        // 3 px a frame.
        let config = SlipConfig::default();
        let mm_per_px = 20.0 / 32.0;
        assert!(6.0 * mm_per_px > config.abort_slide_mm);
        let accels = [2.0; 24];
        let elastic = |k: usize| 0.1 * (G + accels[k]);
        let stuck: Vec<f64> = (0..24)
            .map(|k| elastic(k) + if k >= 2 { 6.0 } else { 0.0 })
            .collect();
        let seen = watch_over(&stuck, &accels);
        assert!(
            matches!(&seen[2].1, SlipVerdict::Tighten(why) if why.contains("slip")),
            "the jump is a slip to tighten: {:?}",
            seen[2]
        );
        assert!(
            seen.iter().skip(3).all(|(_, v)| *v == SlipVerdict::Holds),
            "stopped by the tightening: {seen:?}"
        );
        let sliding: Vec<f64> = (0..24)
            .map(|k| {
                elastic(k)
                    + if k >= 2 {
                        6.0 + 3.0 * (k - 2) as f64
                    } else {
                        0.0
                    }
            })
            .collect();
        let seen = watch_over(&sliding, &accels);
        let lost = seen
            .iter()
            .position(|(_, v)| matches!(v, SlipVerdict::Lost(_)))
            .expect("a slide that goes on is given up");
        let tightened = seen[..lost]
            .iter()
            .filter(|(_, v)| matches!(v, SlipVerdict::Tighten(_)))
            .count();
        assert!(matches!(seen[2].1, SlipVerdict::Tighten(_)), "{seen:?}");
        // Given up only after more tightenings did not stop it (or the
        // imprint left the frame).
        assert!(tightened >= 2, "{seen:?}");
    }

    /// The raise's return over a lift of `accels` whose imprint follows the
    /// load elastically, after an anticipatory raise of 0.3 mm at the
    /// preload, with a slip tightening answered at frame `slip_at`: the
    /// frames at which a return was due and its steps.
    fn relaxing_over(accels: &[f64], slip_at: Option<usize>, kept: f64) -> Vec<(usize, f64)> {
        let config = SlipConfig {
            lift_margin: 0.25,
            lift_margin_kept: kept,
            ..SlipConfig::default()
        };
        let mut watch = LiftWatch::default();
        let rest = blob(32, 56, 16.0, 28.0, 0.0);
        watch.preload_frame(&rest, 50.0, 1.0);
        watch.anticipated(&config, -0.3);
        for _ in 0..config.refractory_frames + 1 {
            watch.preload_frame(&rest, 49.7, 1.1);
        }
        let mut due = Vec::new();
        for (k, &a) in accels.iter().enumerate() {
            let image = blob(32, 56, 16.0, 28.0 - 0.1 * (G + a), 0.0);
            let (_, verdict) = watch.lift_frame(&image, a, &config);
            if slip_at == Some(k) {
                watch.tightened(&config);
                continue;
            }
            if verdict == SlipVerdict::Holds {
                if let Some((step, _)) = watch.relax_step_mm(a, &config) {
                    due.push((k, step));
                    watch.relaxed(&config);
                }
            }
        }
        due
    }

    #[test]
    fn the_raise_is_returned_once_when_the_acceleration_is_over() {
        // Peak 2.5 m/s²: the load falls to g / (g + 2.5) = 0.797 of its
        // peak, more than the raise of 25 % (1 / 1.25 = 0.8): all of it
        // is returned, once, at the first frame of constant speed.
        let lift = [
            0.5, 1.0, 2.0, 2.5, 2.5, 1.5, 1.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0,
        ];
        let due = relaxing_over(&lift, None, 0.0);
        assert_eq!(due.len(), 1, "{due:?}");
        assert_eq!(due[0].0, 8, "{due:?}");
        assert!((due[0].1 - 0.3).abs() < 1e-12, "{due:?}");
        // A share kept: the rest returned.
        let due = relaxing_over(&lift, None, 0.25);
        assert!((due[0].1 - 0.225).abs() < 1e-12, "{due:?}");
        // Peak 1 m/s²: the load falls by 1 / 10.81; the grip may fall as
        // much, 1.25 · (1 / 10.81) = 11.6 % of F, which is 46 % of the
        // 25 % raise: the utilisation stays what it was at the peak.
        let slow = [0.5, 1.0, 1.0, 0.5, 0.0, 0.0, 0.0];
        let due = relaxing_over(&slow, None, 0.0);
        let share = 1.25 * (1.0 / (G + 1.0)) / 0.25;
        assert!((due[0].1 - share * 0.3).abs() < 1e-9, "{due:?}, {share}");
        // All kept: nothing returned.
        assert!(relaxing_over(&lift, None, 1.0).is_empty());
        // A slip was tightened: the grip keeps what it has.
        assert!(relaxing_over(&lift, Some(4), 0.0).is_empty());
        // A lift that reports no acceleration keeps the raise.
        assert!(relaxing_over(&[0.0; 12], None, 0.0).is_empty());
    }

    /// Cattaneo–Mindlin for a Winkler sphere (docs/method.md): the
    /// rigid shift over its value at the friction limit, at utilisation
    /// η = Q/(μP) on the loading branch: 1 − √(1 − η).
    fn winkler_shift(eta: f64) -> f64 {
        1.0 - (1.0 - eta).sqrt()
    }

    #[test]
    fn unloading_after_a_lift_that_holds_is_not_slip() {
        // A lift to 95 % of the friction limit and back: on the way up the
        // patch's edge slips partly; on the way down it sticks again, and
        // the shift follows Cattaneo's superposition, u = u_peak −
        // 2·u((η_peak − η)/2). The secant compliance then rises with no
        // slip at all.
        let accels = [2.0, 4.0, 6.0, 8.0, 8.0, 8.0, 6.0, 4.0, 2.0, 0.0, 0.0];
        let peak_load = G + 8.0;
        let eta_peak = 0.95;
        let px_per_unit = 2.0;
        let mut peak_shift: f64 = 0.0;
        let shifts: Vec<f64> = accels
            .iter()
            .enumerate()
            .map(|(k, a)| {
                let eta = eta_peak * (G + a) / peak_load;
                let u = if k < 6 {
                    winkler_shift(eta)
                } else {
                    peak_shift - 2.0 * winkler_shift((eta_peak - eta) / 2.0)
                };
                peak_shift = peak_shift.max(u);
                px_per_unit * u
            })
            .collect();
        // The case is one the unloading branch would flag if read: its
        // secant compliance at the end is past the threshold.
        let secant = |k: usize| shifts[k] / (G + accels[k]);
        let config = SlipConfig::default();
        assert!(secant(10) / secant(0) > config.compliance_ratio);
        let seen = watch_over(&shifts, &accels);
        assert!(
            seen.iter().all(|(_, v)| *v == SlipVerdict::Holds),
            "{seen:?}"
        );
    }

    /// A series-elastic gripper on a Winkler sphere: the contact's force
    /// F = c·δ² over the closure δ, the servo's k_s·(feedback − command).
    /// The fingers' opening where the two balance (bisection).
    fn balance(command: f64, width: f64, c: f64, k_s: f64) -> (f64, f64) {
        let contact = |fb: f64| c * (width - fb).max(0.0).powi(2);
        if command >= width {
            return (command, 0.0);
        }
        let (mut lo, mut hi) = (command, width);
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            if contact(mid) > k_s * (mid - command) {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let fb = 0.5 * (lo + hi);
        (fb, contact(fb))
    }

    #[test]
    fn a_tightening_adds_its_share_of_force_through_a_compliant_gripper() {
        let (width, c, k_s) = (50.0, 2.0, 2.0);
        let image = blob(32, 56, 16.0, 28.0, 0.0);
        for ratio in [0.1, 0.15] {
            let mut watch = LiftWatch::default();
            let mut command = width + 1.0;
            // Close 0.05 mm of command a frame, then hold ten frames still,
            // as the servo does at HOLD.
            for k in 0..70 {
                let (fb, force) = balance(command, width, c, k_s);
                watch.closing_frame(&image, fb, force, force > 0.02);
                let du = if k < 60 { -0.05 } else { 0.0 };
                watch.answered(fb, du);
                command += du;
            }
            let (fb, force) = balance(command, width, c, k_s);
            // The gripper holds its force in its own compliance: the lead
            // is F / k_s.
            assert!((watch.lead_mm(fb) - force / k_s).abs() < 1e-6);
            let step = watch.tighten_step_mm(force, fb, ratio, 0.2);
            let (_, tightened) = balance(command - step, width, c, k_s);
            let gained = tightened / force - 1.0;
            // The slope is a least-squares secant over the last closing
            // frames, so on a stiffening contact it is that of the
            // window's middle: the step errs long by about half the
            // window's travel over the closure (here 0.09 of 1.2 mm).
            assert!(
                (gained - ratio).abs() < 0.1 * ratio,
                "asked {ratio}, gained {gained:.4} (step {step:.3} mm at {force:.2} N)"
            );
            // The fingers' travel alone (no lead) would have added much
            // less: the reason the lead is counted.
            let slope = watch.force_slope().expect("the slope is on record");
            let (_, naive) = balance(command - ratio * force / slope, width, c, k_s);
            assert!(naive / force - 1.0 < 0.7 * ratio);
        }
    }
}

//! The search: the sensor fit's parameter vector, its bounds, random
//! starts, and the registration of a held-out trial's pose.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::{
    fit_pad,
    optim::nelder_mead,
    screw::{PadPose, ThreadGeometry},
    GelFit, Optics, RealPad,
};
use crate::sim::sensor::{SensorParams, Shading};

/// Pose parameters per pad, in vector order, with their bounds and first
/// steps: angle (deg), offset (mm), phase (pitches), shank (mm), tilt,
/// skew (deg), width at first contact (mm, relative to the first frame's).
const POSE_BOUNDS: [(f64, f64, f64); 7] = [
    (-360.0, 360.0, 8.0),
    (-15.0, 15.0, 1.5),
    (-2.0, 2.0, 0.2),
    (-30.0, 30.0, 4.0),
    (-0.08, 0.08, 0.01),
    (-35.0, 35.0, 6.0),
    (-1.0, 1.5, 0.2),
];

/// Shared parameters, in vector order: pitch, crest fraction, radius,
/// depth, spread scale, closure gain.
const SHARED_BOUNDS: [(f64, f64, f64); 6] = [
    (2.0, 12.0, 1.0),
    (0.05, 0.7, 0.08),
    (3.0, 20.0, 2.0),
    (0.2, 4.0, 0.3),
    (0.4, 4.0, 0.3),
    (0.2, 1.5, 0.15),
];

/// The fitted sensor and screw of one fit run.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FitResult {
    /// The screw's thread.
    pub thread: ThreadGeometry,
    /// The gel.
    pub gel: GelFit,
    /// Per pad ("L", "R"): the optics.
    pub optics: Vec<(String, Shading)>,
    /// Per pad: the pose on the fitted trial.
    pub poses: Vec<(String, PadPose)>,
    /// Per pad: RMS error, levels.
    pub rms: Vec<(String, f64)>,
    /// The fit's cost: the RMS error over both pads, levels.
    pub cost: f64,
    /// Cost evaluations spent.
    pub evaluations: usize,
}

/// The fit's parameter vector for a thread, gel and one pose per pad
/// (each with its pad's reference width): a start for [`FitProblem::run`].
pub fn parameters(thread: &ThreadGeometry, gel: &GelFit, poses: &[(PadPose, f64)]) -> Vec<f64> {
    let mut x = vec![
        thread.pitch_mm,
        thread.crest_fraction,
        thread.radius_mm,
        thread.depth_mm,
        gel.spread_scale,
        gel.closure_gain,
    ];
    for (p, reference_width) in poses {
        x.extend([
            p.angle_deg,
            p.offset_mm,
            p.phase,
            p.shank_mm,
            p.tilt,
            p.skew_deg,
            p.contact_width_mm - reference_width,
        ]);
    }
    x
}

fn pose_from(x: &[f64], reference_width: f64) -> PadPose {
    PadPose {
        angle_deg: x[0],
        offset_mm: x[1],
        phase: x[2],
        shank_mm: x[3],
        tilt: x[4],
        skew_deg: x[5],
        contact_width_mm: reference_width + x[6],
    }
}

fn shared_from(x: &[f64]) -> (ThreadGeometry, GelFit) {
    (
        ThreadGeometry {
            pitch_mm: x[0],
            crest_fraction: x[1],
            radius_mm: x[2],
            depth_mm: x[3],
        },
        GelFit {
            spread_scale: x[4],
            closure_gain: x[5],
        },
    )
}

/// The direction and offset of a pad's imprint at its strongest frame, as
/// a starting pose: the principal axis of the pixels that changed.
pub fn imprint_axis(pad: &RealPad, sensor: &SensorParams) -> (f64, f64) {
    let strongest = pad
        .change
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let e: f64 = c
                .iter()
                .map(|p| p.iter().map(|v| f64::from(v.abs())).sum::<f64>())
                .sum();
            (i, e)
        })
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .map_or(0, |(i, _)| i);
    let (mut sw, mut sx, mut sy, mut sxx, mut syy, mut sxy) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    let w = sensor.width as usize;
    for (i, p) in pad.change.get(strongest).into_iter().flatten().enumerate() {
        let m: f64 = p.iter().map(|v| f64::from(v.abs())).sum::<f64>() - 15.0;
        if m <= 0.0 {
            continue;
        }
        let (x, y) = sensor.pixel_center((i % w) as u32, (i / w) as u32);
        sw += m;
        sx += m * x;
        sy += m * y;
        sxx += m * x * x;
        syy += m * y * y;
        sxy += m * x * y;
    }
    if sw == 0.0 {
        return (0.0, 0.0);
    }
    let (mx, my) = (sx / sw, sy / sw);
    let (cxx, cyy, cxy) = (sxx / sw - mx * mx, syy / sw - my * my, sxy / sw - mx * my);
    let angle = 0.5 * (2.0 * cxy).atan2(cxx - cyy);
    let offset = -mx * angle.sin() + my * angle.cos();
    (angle.to_degrees(), offset)
}

/// Everything a fit run needs.
pub struct FitProblem<'a> {
    /// The real pads to fit (one trial's L and R).
    pub pads: &'a [RealPad],
    /// The sensor (resolution, pad size).
    pub sensor: SensorParams,
    /// Cost evaluations per start.
    pub evaluations: usize,
}

impl FitProblem<'_> {
    fn cost(&self, x: &[f64], keep: Option<&mut Vec<(f64, Shading)>>) -> f64 {
        let (thread, gel) = shared_from(&x[..6]);
        let mut sse = 0.0;
        let mut n = 0usize;
        let mut out = Vec::new();
        for (k, pad) in self.pads.iter().enumerate() {
            let pose = pose_from(&x[6 + 7 * k..13 + 7 * k], pad.reference_width_mm);
            let fit = fit_pad(pad, &thread, &pose, &gel, &self.sensor, &Optics::Solve);
            sse += fit.sse;
            n += fit.samples;
            out.push((fit.rms(), fit.shading));
        }
        if let Some(keep) = keep {
            *keep = out;
        }
        (sse / n.max(1) as f64).sqrt()
    }

    /// A random start: the imprint's axis either way round, ±10°, and the
    /// rest uniform over plausible ranges.
    pub fn random_start(&self, rng: &mut ChaCha8Rng) -> Vec<f64> {
        let mut x = vec![
            rng.random_range(3.0..9.0),
            rng.random_range(0.1..0.6),
            rng.random_range(5.0..14.0),
            rng.random_range(0.5..2.5),
            rng.random_range(0.7..2.5),
            rng.random_range(0.4..1.2),
        ];
        for pad in self.pads {
            x.extend(random_pose(rng, imprint_axis(pad, &self.sensor)));
        }
        x
    }

    fn bounds(&self) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let all: Vec<(f64, f64, f64)> = SHARED_BOUNDS
            .iter()
            .copied()
            .chain(self.pads.iter().flat_map(|_| POSE_BOUNDS))
            .collect();
        (
            all.iter().map(|b| b.0).collect(),
            all.iter().map(|b| b.1).collect(),
            all.iter().map(|b| b.2).collect(),
        )
    }

    /// One fit from `start`: Nelder–Mead twice (a restart from the first
    /// minimum with fresh steps escapes a collapsed simplex).
    pub fn run(&self, start: &[f64]) -> FitResult {
        let (lower, upper, step) = self.bounds();
        let mut cost = |x: &[f64]| self.cost(x, None);
        let first = nelder_mead(
            &mut cost,
            start,
            &step,
            &lower,
            &upper,
            self.evaluations / 2,
            1e-7,
        );
        let half: Vec<f64> = step.iter().map(|s| 0.5 * s).collect();
        let second = nelder_mead(
            &mut cost,
            &first.x,
            &half,
            &lower,
            &upper,
            self.evaluations / 2,
            1e-8,
        );
        let x = &second.x;
        let mut per_pad = Vec::new();
        let total = self.cost(x, Some(&mut per_pad));
        let (thread, gel) = shared_from(&x[..6]);
        FitResult {
            thread,
            gel,
            optics: self
                .pads
                .iter()
                .zip(&per_pad)
                .map(|(p, (_, s))| (p.side.clone(), *s))
                .collect(),
            poses: self
                .pads
                .iter()
                .enumerate()
                .map(|(k, p)| {
                    (
                        p.side.clone(),
                        pose_from(&x[6 + 7 * k..13 + 7 * k], p.reference_width_mm),
                    )
                })
                .collect(),
            rms: self
                .pads
                .iter()
                .zip(&per_pad)
                .map(|(p, (r, _))| (p.side.clone(), *r))
                .collect(),
            cost: total,
            evaluations: first.evaluations + second.evaluations,
        }
    }

    /// `restarts` fits from random starts drawn from `seed`, on up to
    /// `threads` threads; `progress` is called after each. Sorted best
    /// first.
    pub fn restarts(
        &self,
        restarts: usize,
        seed: u64,
        threads: usize,
        progress: &(dyn Fn() + Sync),
    ) -> Vec<FitResult> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let starts: Vec<Vec<f64>> = (0..restarts).map(|_| self.random_start(&mut rng)).collect();
        let mut all = parallel_map(&starts, threads, &|start: &Vec<f64>| {
            let r = self.run(start);
            progress();
            r
        });
        all.sort_by(|a, b| a.cost.total_cmp(&b.cost));
        all
    }
}

/// A random pose start about an imprint's axis `(angle, offset)`: either
/// way round, ±10° and ±1 mm, the rest uniform over plausible ranges.
fn random_pose(rng: &mut ChaCha8Rng, (angle, offset): (f64, f64)) -> [f64; 7] {
    let flip = if rng.random_bool(0.5) { 180.0 } else { 0.0 };
    let sign = if flip == 0.0 { 1.0 } else { -1.0 };
    [
        angle + flip + rng.random_range(-10.0..10.0),
        sign * offset + rng.random_range(-1.0..1.0),
        rng.random_range(0.0..1.0),
        rng.random_range(-20.0..20.0),
        rng.random_range(-0.02..0.02),
        rng.random_range(-25.0..25.0),
        rng.random_range(-0.2..0.4),
    ]
}

/// `f` over `items` on up to `threads` scoped threads, results in the
/// items' order.
fn parallel_map<T: Sync, R: Send>(
    items: &[T],
    threads: usize,
    f: &(dyn Fn(&T) -> R + Sync),
) -> Vec<R> {
    let next = std::sync::atomic::AtomicUsize::new(0);
    let done = std::sync::Mutex::new(Vec::with_capacity(items.len()));
    std::thread::scope(|s| {
        for _ in 0..threads.max(1) {
            s.spawn(|| loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                let Some(item) = items.get(i) else { break };
                let r = f(item);
                if let Ok(mut all) = done.lock() {
                    all.push((i, r));
                }
            });
        }
    });
    let mut all = done.into_inner().unwrap_or_default();
    all.sort_by_key(|(i, _)| *i);
    all.into_iter().map(|(_, r)| r).collect()
}

/// Registers one pad of a trial the sensor was not fitted on: searches the
/// pose only (the thread, gel and optics are given) from `starts` random
/// starts of `evaluations` each, spread over `threads` threads. Returns
/// the best pose and its RMS error.
#[allow(clippy::too_many_arguments)]
pub fn register_pad(
    pad: &RealPad,
    thread: &ThreadGeometry,
    gel: &GelFit,
    sensor: &SensorParams,
    shading: &Shading,
    starts: usize,
    evaluations: usize,
    seed: u64,
    threads: usize,
) -> (PadPose, GelFit, f64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (angle, offset) = imprint_axis(pad, sensor);
    // The pose, and the trial's closure gain: how much of the logged
    // closure reaches the gel depends on where the object sits on the
    // finger and how hard it is pressed, so a new trial gets its own.
    let bounds: Vec<(f64, f64, f64)> = POSE_BOUNDS
        .iter()
        .copied()
        .chain([(0.2, 3.0, 0.15)])
        .collect();
    let lower: Vec<f64> = bounds.iter().map(|b| b.0).collect();
    let upper: Vec<f64> = bounds.iter().map(|b| b.1).collect();
    let step: Vec<f64> = bounds.iter().map(|b| b.2).collect();
    let with_gain = |k: f64| GelFit {
        closure_gain: k,
        ..*gel
    };
    let optics = Optics::Given(*shading);
    let starts: Vec<Vec<f64>> = (0..starts.max(1))
        .map(|_| {
            let mut x = random_pose(&mut rng, (angle, offset)).to_vec();
            x.push(gel.closure_gain);
            x
        })
        .collect();
    let mut all = parallel_map(&starts, threads, &|start: &Vec<f64>| {
        let mut cost = |x: &[f64]| {
            let pose = pose_from(x, pad.reference_width_mm);
            fit_pad(pad, thread, &pose, &with_gain(x[7]), sensor, &optics).rms()
        };
        nelder_mead(&mut cost, start, &step, &lower, &upper, evaluations, 1e-8)
    });
    all.sort_by(|a, b| a.cost.total_cmp(&b.cost));
    match all.into_iter().next() {
        Some(m) => (
            pose_from(&m.x, pad.reference_width_mm),
            with_gain(m.x[7]),
            m.cost,
        ),
        None => (
            pose_from(&[0.0; 7], pad.reference_width_mm),
            *gel,
            f64::INFINITY,
        ),
    }
}

//! Evaluation of goal prediction (docs/evaluation.md): the model against two trivial
//! predictors on the same pairs — copying x_c, and the mean training x_s —
//! over whole images and over the imprint region, overall and per category,
//! with an image grid a person can look at.

use std::collections::BTreeMap;

use indicatif::ProgressBar;
use phytac_dataset::Truth;
use serde::{Deserialize, Serialize};

use crate::metrics::{image_metrics, masked_metrics, ImageMetrics, PlanarImage};
use crate::tensors::TensorSet;
use phytac_image::{viridis, RgbImage};
use phytac_models::control::ControlModel;
use phytac_models::phy_ldm::{GoalInput, ModelError, PhyLdm};

/// A pixel belongs to the imprint region when a channel differs from the
/// truth image's per-channel median (its background) by more than this, in
/// [0, 1] units: 8/255, about three times the sensor noise left at model
/// resolution.
pub const IMPRINT_THRESHOLD: f32 = 8.0 / 255.0;

/// Mean metrics of the three predictors over a set of pairs.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct MetricSet {
    /// Pairs averaged.
    pub count: usize,
    /// Phy-LDM, whole image.
    pub model: ImageMetrics,
    /// x̂_s = x_c, whole image.
    pub copy_first_contact: ImageMetrics,
    /// x̂_s = mean training x_s, whole image.
    pub mean_target: ImageMetrics,
    /// Phy-LDM over the imprint region.
    pub model_imprint: ImageMetrics,
    /// Copy of x_c over the imprint region.
    pub copy_first_contact_imprint: ImageMetrics,
    /// Mean x_s over the imprint region.
    pub mean_target_imprint: ImageMetrics,
    /// x_s through the VAE and the model's goal decoding
    /// ([`PhyLdm::round_trip`]): the ceiling of any prediction decoded by
    /// this VAE.
    pub vae_reconstruction: ImageMetrics,
    /// The VAE round trip over the imprint region (absent in older reports).
    #[serde(default)]
    pub vae_reconstruction_imprint: ImageMetrics,
}

/// The whole evaluation.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct EvalReport {
    /// All pairs.
    pub overall: MetricSet,
    /// Per object category.
    pub per_category: BTreeMap<String, MetricSet>,
    /// DDIM steps used.
    pub ddim_steps: usize,
    /// Draws averaged into each goal ([`GoalInput::samples`]).
    #[serde(default = "one")]
    pub samples: usize,
    /// Seconds spent predicting.
    pub seconds: f64,
}

fn one() -> usize {
    1
}

#[derive(Default)]
struct Accumulator {
    n: [usize; 8],
    sums: [[f64; 4]; 8],
}

impl Accumulator {
    fn add(&mut self, slot: usize, m: Option<ImageMetrics>) {
        if let Some(m) = m {
            self.n[slot] += 1;
            for (s, v) in self.sums[slot]
                .iter_mut()
                .zip([m.mae, m.rmse, m.psnr, m.ssim])
            {
                *s += v;
            }
        }
    }

    fn mean(&self, slot: usize) -> ImageMetrics {
        let n = self.n[slot].max(1) as f64;
        let s = self.sums[slot];
        ImageMetrics {
            mae: s[0] / n,
            rmse: s[1] / n,
            psnr: s[2] / n,
            ssim: s[3] / n,
        }
    }

    fn finish(&self) -> MetricSet {
        let mean = |slot: usize| self.mean(slot);
        MetricSet {
            count: self.n[0],
            model: mean(0),
            copy_first_contact: mean(1),
            mean_target: mean(2),
            model_imprint: mean(3),
            copy_first_contact_imprint: mean(4),
            mean_target_imprint: mean(5),
            vae_reconstruction: mean(6),
            vae_reconstruction_imprint: mean(7),
        }
    }
}

/// Per-channel median of a planar image.
fn channel_medians(img: &PlanarImage) -> Vec<f32> {
    let n = img.height * img.width;
    (0..img.channels)
        .map(|c| {
            let mut v = img.data[c * n..(c + 1) * n].to_vec();
            v.sort_by(f32::total_cmp);
            v[n / 2]
        })
        .collect()
}

/// Pixels where `truth` or `pred` leaves the truth's background.
pub fn imprint_mask(truth: &PlanarImage, pred: &PlanarImage) -> Vec<bool> {
    let bg = channel_medians(truth);
    let n = truth.height * truth.width;
    (0..n)
        .map(|i| {
            (0..truth.channels).any(|c| {
                (truth.data[c * n + i] - bg[c]).abs() > IMPRINT_THRESHOLD
                    || (pred.data[c * n + i] - bg[c]).abs() > IMPRINT_THRESHOLD
            })
        })
        .collect()
}

/// The mean x_s image of a training set (each distinct target once).
pub fn mean_target(train: &TensorSet) -> RgbImage {
    let mut targets: Vec<usize> = train.pairs.iter().map(|p| p.x_s).collect();
    targets.sort_unstable();
    targets.dedup();
    let len = train.width * train.height * 3;
    let mut acc = vec![0f64; len];
    for &t in &targets {
        for (a, &v) in acc.iter_mut().zip(&train.images[t]) {
            *a += f64::from(v);
        }
    }
    let n = targets.len().max(1) as f64;
    let data = acc.iter().map(|a| (a / n).round() as u8).collect();
    RgbImage {
        width: train.width as u32,
        height: train.height as u32,
        data,
    }
}

/// One row of the picture: a category and its (x_c, prediction, truth).
pub type GridRow = (String, [RgbImage; 3]);

/// How an evaluation runs.
#[derive(Debug, Clone, Copy)]
pub struct EvalOptions {
    /// DDIM steps.
    pub steps: usize,
    /// Draws averaged into each goal ([`GoalInput::samples`]).
    pub samples: usize,
    /// Goals predicted per batch.
    pub batch: usize,
    /// Every `stride`-th pair is evaluated.
    pub stride: usize,
    /// Rows of the picture per category.
    pub grid_rows: usize,
}

/// Image `i` of a set as an [`RgbImage`].
fn set_image(set: &TensorSet, i: usize) -> RgbImage {
    RgbImage {
        width: set.width as u32,
        height: set.height as u32,
        data: set.images[i].clone(),
    }
}

/// The goal queries of some pairs, seeded by pair index, each averaging
/// `samples` draws.
pub(crate) fn goal_inputs(set: &TensorSet, pairs: &[usize], samples: usize) -> Vec<GoalInput> {
    pairs
        .iter()
        .map(|&p| {
            let pr = &set.pairs[p];
            GoalInput {
                first_contact: set_image(set, pr.x_c),
                contact_depth: set_image(set, pr.depth),
                mass_g: pr.mass_g,
                texture: pr.texture.clone(),
                command_mm: pr.command_mm,
                lever_arm_mm: pr.lever_arm_mm,
                seed: p as u64,
                samples,
            }
        })
        .collect()
}

/// Evaluates `model` on the pairs of `test` picked by `opts.stride`.
/// Returns the report and, per category, up to `opts.grid_rows` rows for
/// the picture (the first picked frame of different trajectories).
pub fn evaluate(
    model: &PhyLdm,
    test: &TensorSet,
    mean_x_s: &RgbImage,
    opts: EvalOptions,
    progress: &ProgressBar,
) -> Result<(EvalReport, Vec<GridRow>), ModelError> {
    let EvalOptions {
        steps,
        samples,
        batch,
        stride,
        grid_rows,
    } = opts;
    let t0 = std::time::Instant::now();
    let picked: Vec<usize> = (0..test.pairs.len()).step_by(stride.max(1)).collect();
    progress.set_length(picked.len() as u64);
    let img = |i: usize| set_image(test, i);
    let mean_planar = PlanarImage::from_rgb8(test.width, test.height, &mean_x_s.data);
    let mut overall = Accumulator::default();
    let mut per_cat: BTreeMap<String, Accumulator> = BTreeMap::new();
    let mut grid: Vec<GridRow> = Vec::new();
    let mut grid_count: BTreeMap<String, usize> = BTreeMap::new();
    for chunk in picked.chunks((batch / samples.max(1)).max(1)) {
        let inputs = goal_inputs(test, chunk, samples);
        let outs = model.predict(&inputs, steps)?;
        let targets: Vec<RgbImage> = chunk.iter().map(|&p| img(test.pairs[p].x_s)).collect();
        let firsts: Vec<RgbImage> = chunk.iter().map(|&p| img(test.pairs[p].x_c)).collect();
        let recon = model.round_trip(
            &targets.iter().collect::<Vec<_>>(),
            &firsts.iter().collect::<Vec<_>>(),
        )?;
        for ((&p, out), rec) in chunk.iter().zip(outs).zip(recon) {
            let pr = &test.pairs[p];
            let truth = PlanarImage::from_rgb8(test.width, test.height, &test.images[pr.x_s]);
            let pred = PlanarImage::from_rgb8(test.width, test.height, &out.image.data);
            let copy = PlanarImage::from_rgb8(test.width, test.height, &test.images[pr.x_c]);
            let rec_planar = PlanarImage::from_rgb8(test.width, test.height, &rec.data);
            let acc = per_cat.entry(pr.category.clone()).or_default();
            for a in [&mut overall, acc] {
                a.add(0, Some(image_metrics(&pred, &truth)));
                a.add(1, Some(image_metrics(&copy, &truth)));
                a.add(2, Some(image_metrics(&mean_planar, &truth)));
                a.add(
                    3,
                    masked_metrics(&pred, &truth, &imprint_mask(&truth, &pred)),
                );
                a.add(
                    4,
                    masked_metrics(&copy, &truth, &imprint_mask(&truth, &copy)),
                );
                a.add(
                    5,
                    masked_metrics(&mean_planar, &truth, &imprint_mask(&truth, &mean_planar)),
                );
                a.add(6, Some(image_metrics(&rec_planar, &truth)));
                a.add(
                    7,
                    masked_metrics(&rec_planar, &truth, &imprint_mask(&truth, &rec_planar)),
                );
            }
            let shown = grid_count.entry(pr.category.clone()).or_default();
            // One row per trajectory: the first picked frame of each finger trial.
            let first_of_traj = p == 0
                || test.pairs[p - 1].trial != pr.trial
                || test.pairs[p - 1].finger != pr.finger;
            if *shown < grid_rows && first_of_traj {
                *shown += 1;
                grid.push((pr.category.clone(), [img(pr.x_c), out.image, img(pr.x_s)]));
            }
        }
        progress.inc(chunk.len() as u64);
    }
    let report = EvalReport {
        overall: overall.finish(),
        per_category: per_cat
            .iter()
            .map(|(k, a)| (k.clone(), a.finish()))
            .collect(),
        ddim_steps: steps,
        samples: samples.max(1),
        seconds: t0.elapsed().as_secs_f64(),
    };
    Ok((report, grid))
}

/// A PNG-ready grid: one row per (x_c, prediction, truth) triple, a fourth
/// column |prediction − truth| (mean over channels, viridis over [0, 0.25]),
/// each cell scaled `zoom`× (nearest) with a 2-pixel white gutter.
pub fn grid_image(rows: &[GridRow], zoom: u32) -> Option<RgbImage> {
    let first = rows.first()?;
    let (w, h) = (first.1[0].width * zoom, first.1[0].height * zoom);
    let gap = 2u32;
    let (gw, gh) = (4 * w + 5 * gap, rows.len() as u32 * (h + gap) + gap);
    let mut data = vec![255u8; (gw * gh * 3) as usize];
    let mut put = |cx: u32, cy: u32, img: &RgbImage| {
        for y in 0..h {
            for x in 0..w {
                let s = (((y / zoom) * img.width + x / zoom) * 3) as usize;
                let d = (((cy + y) * gw + cx + x) * 3) as usize;
                data[d..d + 3].copy_from_slice(&img.data[s..s + 3]);
            }
        }
    };
    for (r, (_, [xc, pred, truth])) in rows.iter().enumerate() {
        let cy = gap + r as u32 * (h + gap);
        let err: Vec<u8> = pred
            .data
            .chunks_exact(3)
            .zip(truth.data.chunks_exact(3))
            .flat_map(|(p, t)| {
                let e: f64 = (0..3)
                    .map(|c| (f64::from(p[c]) - f64::from(t[c])).abs() / 255.0)
                    .sum::<f64>()
                    / 3.0;
                viridis(e / 0.25)
            })
            .collect();
        let err = RgbImage {
            width: xc.width,
            height: xc.height,
            data: err,
        };
        for (col, im) in [xc, pred, truth, &err].into_iter().enumerate() {
            put(gap + col as u32 * (w + gap), cy, im);
        }
    }
    RgbImage::new(gw, gh, data).ok()
}

/// A markdown table of a report.
pub fn markdown(report: &EvalReport) -> String {
    let mut s = String::from(
        "| set | n | predictor | MAE | RMSE | PSNR dB | SSIM | imprint MAE | imprint RMSE | imprint PSNR | imprint SSIM |\n|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    let mut rows = vec![("all".to_string(), &report.overall)];
    rows.extend(report.per_category.iter().map(|(k, v)| (k.clone(), v)));
    for (name, m) in rows {
        for (pred, whole, imp) in [
            ("Phy-LDM", m.model, m.model_imprint),
            (
                "copy x_c",
                m.copy_first_contact,
                m.copy_first_contact_imprint,
            ),
            ("mean x_s", m.mean_target, m.mean_target_imprint),
            (
                "VAE round trip",
                m.vae_reconstruction,
                m.vae_reconstruction_imprint,
            ),
        ] {
            s += &format!(
                "| {name} | {} | {pred} | {:.4} | {:.4} | {:.2} | {:.4} | {:.4} | {:.4} | {:.2} | {:.4} |\n",
                m.count, whole.mae, whole.rmse, whole.psnr, whole.ssim, imp.mae, imp.rmse, imp.psnr, imp.ssim
            );
        }
    }
    s
}

/// How the goals read through the servo's encoder E_p, for the query the
/// servo makes: the first-contact frame of each test trajectory. The servo
/// stops where E_p(frame) meets E_p(goal), so a goal whose E_p force is
/// off by some factor ends the grasp off by about that factor.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct GoalReadout {
    /// Trajectories (one query each).
    pub count: usize,
    /// Median F̂(goal) / F̂(x_s), E_p's force estimates.
    pub median_force_ratio: f64,
    /// Share of goals with F̂(goal) / F̂(x_s) in [1.0, 1.3] / 1.1: the goals
    /// that, met exactly, end the grasp in the target band of 1.0–1.3·F_slip
    /// (x_s is the frame at 1.1·F_slip).
    pub in_band: f64,
    /// Median control error D between E_p(goal) and E_p(x_s).
    pub median_d: f64,
    /// The same three for the VAE round trip of x_s ([`PhyLdm::round_trip`]): the ceiling.
    pub vae_median_force_ratio: f64,
    /// In-band share of the VAE round trip.
    pub vae_in_band: f64,
    /// Median D of the VAE round trip.
    pub vae_median_d: f64,
}

/// Which frame of each test trajectory a readout query is made from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ReadoutQuery {
    /// The first frame in contact: the query the servo makes first.
    FirstContact,
    /// The closing frame whose E_p force is nearest this fraction of
    /// F̂(x_s): a goal asked again from contact the servo has made.
    ForceFraction(f64),
}

/// The pair of each test trajectory that `query` names.
fn query_pairs(
    test: &TensorSet,
    control: &ControlModel,
    query: ReadoutQuery,
) -> Result<Vec<usize>, ModelError> {
    let ReadoutQuery::ForceFraction(fraction) = query else {
        return Ok(test.first_contact_pairs());
    };
    let mut by_track: BTreeMap<(usize, usize), Vec<usize>> = BTreeMap::new();
    for (i, p) in test.pairs.iter().enumerate() {
        by_track.entry((p.trial, p.finger)).or_default().push(i);
    }
    let mut picked = Vec::with_capacity(by_track.len());
    for pairs in by_track.values() {
        let Some(&best) = pairs
            .iter()
            .find(|&&i| test.pairs[i].x_c == test.pairs[i].x_s)
        else {
            continue;
        };
        let closing: Vec<usize> = pairs
            .iter()
            .copied()
            .filter(|&i| test.pairs[i].frame < test.pairs[best].frame)
            .collect();
        let mut frames: Vec<RgbImage> = vec![set_image(test, test.pairs[best].x_s)];
        frames.extend(closing.iter().map(|&i| set_image(test, test.pairs[i].x_c)));
        let z = control.encode(&frames.iter().collect::<Vec<_>>())?;
        let target = fraction * control.force_n(&z[0]);
        let nearest = closing.iter().zip(&z[1..]).min_by(|a, b| {
            let d = |z: &[f64]| (control.force_n(z) - target).abs();
            d(a.1).total_cmp(&d(b.1))
        });
        if let Some((&i, _)) = nearest {
            picked.push(i);
        }
    }
    Ok(picked)
}

/// [`GoalReadout`] overall and per category, for the query of each test
/// trajectory that `query` names, predicting with `steps` DDIM steps,
/// `samples` draws per goal and seed = pair index. Cost: one goal per test
/// trajectory (about 0.1 s each on two cores at the defaults), four E_p
/// passes, and for [`ReadoutQuery::ForceFraction`] one E_p pass over every
/// closing frame.
pub fn goal_readout(
    model: &PhyLdm,
    control: &ControlModel,
    test: &TensorSet,
    query: ReadoutQuery,
    steps: usize,
    samples: usize,
    progress: &ProgressBar,
) -> Result<(GoalReadout, BTreeMap<String, GoalReadout>), ModelError> {
    let queries = query_pairs(test, control, query)?;
    progress.set_length(queries.len() as u64);
    let img = |i: usize| set_image(test, i);
    let mut rows: Vec<ReadoutRow> = Vec::new();
    for chunk in queries.chunks((16 / samples.max(1)).max(1)) {
        let inputs = goal_inputs(test, chunk, samples);
        let goals = model.predict(&inputs, steps)?;
        let truths: Vec<RgbImage> = chunk.iter().map(|&p| img(test.pairs[p].x_s)).collect();
        let queried: Vec<RgbImage> = chunk.iter().map(|&p| img(test.pairs[p].x_c)).collect();
        let recon = model.round_trip(
            &truths.iter().collect::<Vec<_>>(),
            &queried.iter().collect::<Vec<_>>(),
        )?;
        for (k, &p) in chunk.iter().enumerate() {
            let z = control.encode(&[&truths[k], &goals[k].image, &recon[k]])?;
            let f_true = control.force_n(&z[0]).max(1e-6);
            rows.push(ReadoutRow {
                category: test.pairs[p].category.clone(),
                goal: [
                    control.force_n(&z[1]) / f_true,
                    control.error(&z[1], &z[0]).norm(),
                ],
                vae: [
                    control.force_n(&z[2]) / f_true,
                    control.error(&z[2], &z[0]).norm(),
                ],
            });
        }
        progress.inc(chunk.len() as u64);
    }
    let all: Vec<&ReadoutRow> = rows.iter().collect();
    let mut per_cat = BTreeMap::new();
    let mut cats: Vec<&str> = rows.iter().map(|r| r.category.as_str()).collect();
    cats.sort_unstable();
    cats.dedup();
    for cat in cats {
        let sel: Vec<&ReadoutRow> = rows.iter().filter(|r| r.category == cat).collect();
        per_cat.insert(cat.to_string(), summarise(&sel));
    }
    Ok((summarise(&all), per_cat))
}

/// One readout query: `[F̂ ratio, D]` of the goal and of the VAE
/// round trip of x_s.
struct ReadoutRow {
    category: String,
    goal: [f64; 2],
    vae: [f64; 2],
}

fn summarise(sel: &[&ReadoutRow]) -> GoalReadout {
    let median = |v: Vec<f64>| {
        let mut v = v;
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
    };
    let (lo, hi) = (1.0 / 1.1, 1.3 / 1.1);
    let band = |v: Vec<f64>| {
        v.iter().filter(|r| (lo..=hi).contains(*r)).count() as f64 / v.len().max(1) as f64
    };
    let col = |f: fn(&ReadoutRow) -> f64| sel.iter().map(|r| f(r)).collect::<Vec<f64>>();
    GoalReadout {
        count: sel.len(),
        median_force_ratio: median(col(|r| r.goal[0])),
        in_band: band(col(|r| r.goal[0])),
        median_d: median(col(|r| r.goal[1])),
        vae_median_force_ratio: median(col(|r| r.vae[0])),
        vae_in_band: band(col(|r| r.vae[0])),
        vae_median_d: median(col(|r| r.vae[1])),
    }
}

/// A markdown table of [`goal_readout`]'s result.
pub fn readout_markdown(overall: &GoalReadout, per_cat: &BTreeMap<String, GoalReadout>) -> String {
    let mut s = String::from(
        "| set | n | median F̂(goal)/F̂(x_s) | in band | median D | VAE: median ratio | VAE: in band | VAE: median D |\n|---|---|---|---|---|---|---|---|\n",
    );
    let rows =
        std::iter::once(("all", overall)).chain(per_cat.iter().map(|(k, v)| (k.as_str(), v)));
    for (name, r) in rows {
        s += &format!(
            "| {name} | {} | {:.2} | {:.0} % | {:.2} | {:.2} | {:.0} % | {:.2} |\n",
            r.count,
            r.median_force_ratio,
            100.0 * r.in_band,
            r.median_d,
            r.vae_median_force_ratio,
            100.0 * r.vae_in_band,
            r.vae_median_d
        );
    }
    s
}

/// How close to the true goal a predictor can come that knows everything
/// about a grasp (the object, the pose, the whole closing trajectory) except
/// the trial's friction μ, which the simulator hides from every input: its goal is the trial's
/// own frame, in the goal frame's phase, whose force is nearest to
/// 1.1·F_slip for the object's nominal μ (F_slip ∝ 1/μ), against the true
/// goal at 1.1·F_slip for the trial's μ.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct FrictionBlindReport {
    /// Fingers' trajectories evaluated.
    pub tracks: usize,
    /// Mean metrics of that frame against the true goal (one value per
    /// trajectory; a trajectory's pairs all share its goal).
    pub oracle: ImageMetrics,
    /// The share of trajectories whose picked frame is the goal itself
    /// (PSNR capped at 100 dB there, so read RMSE rather than PSNR).
    pub exact_share: f64,
    /// Quartiles of the picked frame's force over the goal's.
    pub force_ratio_quartiles: [f64; 3],
    /// The share of trajectories whose nominal-μ goal force, 1.1·F_slip·μ /
    /// μ_nominal, lies in the stable band [1.0, 1.3]·F_slip: what a
    /// perfect but friction-blind goal leaves a perfect servo.
    pub force_band_share: f64,
    /// The same share for a goal blind to the lift's acceleration too (it
    /// assumes the data set's mean), as the goal model is: 1.1·F_slip at
    /// (μ_nominal, mean acceleration) against the trial's F_slip.
    #[serde(default)]
    pub lift_blind_band_share: f64,
    /// The same share for a goal that knows the object alone (nothing of
    /// the pose, friction or lift): 1.1 times the geometric mean of the
    /// object's trials' F_slip.
    #[serde(default)]
    pub object_only_band_share: f64,
    /// The goal's neighbouring frame against the goal: the frame spacing
    /// that limits how finely this bound can pick a force.
    pub neighbour: ImageMetrics,
}

/// The geometric mean of `value` over each object's simulated trials (μ is
/// drawn as μ_nominal·exp(0.1·N(0, 1)) per trial, so this is its nominal
/// value; for F_slip, the object's typical one).
fn geometric_mean_by_object(
    ds: &phytac_dataset::Dataset,
    truths: &[Option<Truth>],
    value: fn(&Truth) -> f64,
) -> BTreeMap<String, f64> {
    let mut logs: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    for (t, tr) in ds.trials.iter().zip(truths) {
        if let Some(v) = tr.as_ref().map(value).filter(|&v| v > 0.0) {
            logs.entry(t.object.clone()).or_default().push(v.ln());
        }
    }
    logs.into_iter()
        .map(|(k, v)| {
            let mean = v.iter().sum::<f64>() / v.len() as f64;
            (k, mean.exp())
        })
        .collect()
}

/// The frame of `forces` (one per frame, with its phase) nearest in force
/// to `target` among those in `phase`.
fn nearest_in_phase(forces: &[(f64, &str)], phase: &str, target: f64) -> Option<usize> {
    forces
        .iter()
        .enumerate()
        .filter(|(_, (_, p))| *p == phase)
        .min_by(|a, b| (a.1 .0 - target).abs().total_cmp(&(b.1 .0 - target).abs()))
        .map(|(i, _)| i)
}

/// The simulator's truth of a data set, read once, for
/// [`FrictionBlind::bound`].
pub struct FrictionBlind {
    truths: Vec<Option<Truth>>,
    /// Each object's nominal μ.
    nominal: BTreeMap<String, f64>,
    /// Each object's typical F_slip.
    typical_slip: BTreeMap<String, f64>,
    /// The mean lift acceleration over the simulated trials, m/s².
    mean_accel: f64,
}

impl FrictionBlind {
    /// Reads every trial's truth (none for real trials) and each object's
    /// nominal μ. Cost: one small JSON file per trial.
    pub fn load(ds: &phytac_dataset::Dataset) -> Result<Self, ModelError> {
        let truths: Vec<Option<Truth>> = ds
            .trials
            .iter()
            .map(|t| {
                t.truth
                    .as_deref()
                    .map(|p| Truth::read(p).map_err(|e| ModelError::Input(e.to_string())))
                    .transpose()
            })
            .collect::<Result<_, _>>()?;
        let nominal = geometric_mean_by_object(ds, &truths, |t| t.friction);
        let typical_slip = geometric_mean_by_object(ds, &truths, |t| t.slip_force_n);
        let accels: Vec<f64> = truths.iter().flatten().map(|t| t.lift_accel_m_s2).collect();
        let mean_accel = accels.iter().sum::<f64>() / accels.len().max(1) as f64;
        Ok(Self {
            truths,
            nominal,
            typical_slip,
            mean_accel,
        })
    }

    /// [`FrictionBlindReport`] over the simulated trials `trials` of `ds`
    /// (the data set this was loaded from) at `width × height`. Trials
    /// without simulator truth (real data) are skipped; none at all is an
    /// error. Cost: reading every frame of the trials once.
    pub fn bound(
        &self,
        ds: &phytac_dataset::Dataset,
        trials: &[usize],
        width: usize,
        height: usize,
    ) -> Result<FrictionBlindReport, ModelError> {
        let (truths, nominal) = (&self.truths, &self.nominal);
        let band =
            |goal_force: f64, slip: f64| usize::from((1.0..=1.3).contains(&(goal_force / slip)));
        let simulated: Vec<usize> = trials
            .iter()
            .copied()
            .filter(|&i| truths.get(i).is_some_and(Option::is_some))
            .collect();
        let set = crate::control::TrackSet::load(ds, &simulated, width, height)?;
        let planar = |i: usize| {
            let im = &set.images[i];
            PlanarImage::from_rgb8(im.width as usize, im.height as usize, &im.data)
        };
        let mut oracle = Accumulator::default();
        let mut ratios = Vec::new();
        let mut exact = 0usize;
        let mut in_band = [0usize; 3];
        for track in &set.tracks {
            let object = ds.trials.get(track.trial).map(|t| &t.object);
            let (Some(tr), Some(&mu_nominal), Some(&typical_slip)) = (
                truths.get(track.trial).and_then(Option::as_ref),
                object.and_then(|o| nominal.get(o)),
                object.and_then(|o| self.typical_slip.get(o)),
            ) else {
                continue;
            };
            let Some(goal) = track.position(track.best) else {
                continue;
            };
            let at = |n: u32| {
                let i = n as usize - 1;
                Some((*tr.frames.force_n.get(i)?, tr.frames.phase.get(i)?.as_str()))
            };
            let Some(frames) = track
                .frames
                .iter()
                .map(|&n| at(n))
                .collect::<Option<Vec<_>>>()
            else {
                continue;
            };
            // F_slip ∝ 1/μ: both stability conditions are linear in μ.
            let target = 1.1 * tr.slip_force_n * tr.friction / mu_nominal;
            let lift_blind = 1.1 * tr.slip_force_at(self.mean_accel) * tr.friction / mu_nominal;
            in_band[0] += band(target, tr.slip_force_n);
            in_band[1] += band(lift_blind, tr.slip_force_n);
            in_band[2] += band(1.1 * typical_slip, tr.slip_force_n);
            let Some(pick) = nearest_in_phase(&frames, frames[goal].1, target) else {
                continue;
            };
            exact += usize::from(pick == goal);
            ratios.push(frames[pick].0 / frames[goal].0.max(1e-9));
            let truth = planar(track.images[goal]);
            oracle.add(0, Some(image_metrics(&planar(track.images[pick]), &truth)));
            let neighbour = if goal + 1 < track.frames.len() {
                goal + 1
            } else {
                goal.saturating_sub(1)
            };
            oracle.add(
                1,
                Some(image_metrics(&planar(track.images[neighbour]), &truth)),
            );
        }
        if ratios.is_empty() {
            return Err(ModelError::Input(
                "no simulated trajectory with a goal frame to bound".into(),
            ));
        }
        ratios.sort_by(f64::total_cmp);
        let n = ratios.len();
        let q = |f: f64| ratios[((n - 1) as f64 * f).round() as usize];
        Ok(FrictionBlindReport {
            tracks: n,
            oracle: oracle.mean(0),
            exact_share: exact as f64 / n as f64,
            force_ratio_quartiles: [q(0.25), q(0.5), q(0.75)],
            force_band_share: in_band[0] as f64 / n as f64,
            lift_blind_band_share: in_band[1] as f64 / n as f64,
            object_only_band_share: in_band[2] as f64 / n as f64,
            neighbour: oracle.mean(1),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_nearest_frame_in_force_is_picked_within_the_goal_phase_only() {
        let frames = [
            (0.0, "close"),
            (1.0, "close"),
            (2.05, "close"),
            (3.0, "release"),
            (2.4, "release"),
            (1.6, "release"),
        ];
        // 2.05 N is nearest overall, but it closes; in the release 2.4 is.
        assert_eq!(nearest_in_phase(&frames, "release", 2.0), Some(4));
        assert_eq!(nearest_in_phase(&frames, "close", 2.0), Some(2));
        assert_eq!(nearest_in_phase(&frames, "lift", 2.0), None);
    }

    #[test]
    fn the_nominal_friction_is_the_geometric_mean_of_an_objects_trials() {
        let ds = phytac_dataset::Dataset {
            root: std::path::PathBuf::new(),
            trials: ["Apple", "Apple", "Pear"]
                .iter()
                .map(|o| phytac_dataset::Trial {
                    category: "Fruit".into(),
                    object: (*o).into(),
                    trial: "1".into(),
                    mass_g: 100.0,
                    texture: String::new(),
                    log: Vec::new(),
                    fingers: Vec::new(),
                    truth: None,
                    lever_arm_mm: None,
                })
                .collect(),
        };
        let truth = |mu: f64| Some(truth(mu, 1.0, 1.0, 0.0));
        let nominal =
            geometric_mean_by_object(&ds, &[truth(0.2), truth(0.8), truth(0.5)], |t| t.friction);
        assert!((nominal["Apple"] - 0.4).abs() < 1e-12, "√(0.2·0.8) = 0.4");
        assert!((nominal["Pear"] - 0.5).abs() < 1e-12);
    }

    fn truth(friction: f64, rest: f64, slip: f64, accel: f64) -> Truth {
        Truth {
            friction,
            slip_force_n: slip,
            slip_force_rest_n: rest,
            lift_accel_m_s2: accel,
            ..Default::default()
        }
    }
}

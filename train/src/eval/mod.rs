//! Evaluation of goal prediction (docs/evaluation.md).
//!
//! - this module, the report: the model against two trivial predictors on
//!   the same pairs (copying x_c, and the mean training x_s), over whole
//!   images and over the imprint region, overall and per category, with an
//!   image grid a person can look at;
//! - [`readout`]: how the predicted goals read through the servo's E_p;
//! - [`friction_blind`]: the bound a predictor blind only to the trial's
//!   friction reaches.

mod friction_blind;
mod readout;

pub use friction_blind::{FrictionBlind, FrictionBlindReport};
pub use readout::{goal_readout, readout_markdown, GoalReadout, ReadoutQuery};

use std::collections::BTreeMap;

use indicatif::ProgressBar;
use serde::{Deserialize, Serialize};

use crate::metrics::{image_metrics, masked_metrics, ImageMetrics, PlanarImage};
use crate::tensors::TensorSet;
use phytac_image::{viridis, RgbImage};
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

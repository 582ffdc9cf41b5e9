//! How predicted goals read through the servo's encoder E_p: the force the
//! servo will aim for, against the true goal's.

use std::collections::BTreeMap;

use indicatif::ProgressBar;
use serde::{Deserialize, Serialize};

use crate::tensors::TensorSet;
use phytac_image::RgbImage;
use phytac_models::control::ControlModel;
use phytac_models::phy_ldm::{ModelError, PhyLdm};

use super::{goal_inputs, set_image};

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
/// trajectory (a goal's time: docs/benchmarks.md), four E_p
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

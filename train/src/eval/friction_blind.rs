//! The friction-blind bound: how close to the true goal a predictor can
//! come that knows everything about a grasp but the trial's friction.

use std::collections::BTreeMap;

use phytac_dataset::Truth;
use serde::{Deserialize, Serialize};

use crate::metrics::{image_metrics, ImageMetrics, PlanarImage};
use phytac_models::phy_ldm::ModelError;

use super::Accumulator;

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

//! Recorded trajectories for E_p: every frame of some trials, both fingers,
//! with the simulator's per-frame physical targets where a trial has them.

use std::path::PathBuf;

use phytac_dataset::{Dataset, Truth};
use phytac_image::RgbImage;
use phytac_models::control::FORCE_OFFSET_N;
use phytac_models::phy_ldm::ModelError;
use rayon::prelude::*;

use crate::tensors::load_resized;

/// One finger's frames of one trial, in order.
#[derive(Debug, Clone)]
pub struct Track {
    /// Index of the trial in the data set.
    pub trial: usize,
    /// `Category/Object/trial/L|R`.
    pub id: String,
    /// Category.
    pub category: String,
    /// Frame numbers (1-based), ascending.
    pub frames: Vec<u32>,
    /// Indices into [`TrackSet::images`], one per frame.
    pub images: Vec<usize>,
    /// Gripper command per frame, mm.
    pub command_mm: Vec<f64>,
    /// Gripper feedback per frame, mm.
    pub feedback_mm: Vec<f64>,
    /// Physical targets per frame (simulated data only).
    pub targets: Option<Vec<[f64; 3]>>,
    /// Normal force per frame, N (simulated data only).
    pub force_n: Option<Vec<f64>>,
    /// First frame in contact.
    pub start: u32,
    /// The force-optimal frame.
    pub best: u32,
    /// The slip frame.
    pub end: u32,
}

impl Track {
    /// Position of frame number `n` in the track.
    pub fn position(&self, n: u32) -> Option<usize> {
        self.frames.iter().position(|&f| f == n)
    }
}

/// Every frame of some trials at the encoder's resolution.
#[derive(Debug, Clone)]
pub struct TrackSet {
    /// Width.
    pub width: usize,
    /// Height.
    pub height: usize,
    /// RGB8 images.
    pub images: Vec<RgbImage>,
    /// The tracks.
    pub tracks: Vec<Track>,
}

impl TrackSet {
    /// Reads every frame of `trials` (indices into `ds.trials`), both
    /// fingers, at `width × height`, in parallel, with the simulator's
    /// per-frame truth where the trial has it.
    pub fn load(
        ds: &Dataset,
        trials: &[usize],
        width: usize,
        height: usize,
    ) -> Result<Self, ModelError> {
        let force_offset = FORCE_OFFSET_N;
        let mut tracks = Vec::new();
        let mut paths: Vec<PathBuf> = Vec::new();
        for &ti in trials {
            let t = &ds.trials[ti];
            let truth = t
                .truth
                .as_deref()
                .map(Truth::read)
                .transpose()
                .map_err(|e| ModelError::Input(e.to_string()))?;
            for f in &t.fingers {
                let mut track = Track {
                    trial: ti,
                    id: format!("{}/{}", t.id(), f.side),
                    category: t.category.clone(),
                    frames: Vec::new(),
                    images: Vec::new(),
                    command_mm: Vec::new(),
                    feedback_mm: Vec::new(),
                    targets: truth.as_ref().map(|_| Vec::new()),
                    force_n: truth.as_ref().map(|_| Vec::new()),
                    start: f.start,
                    best: f.best,
                    end: f.end,
                };
                for &n in &f.frames {
                    let Some(row) = t.log.get((n as usize).wrapping_sub(1)) else {
                        continue;
                    };
                    if let Some(tr) = &truth {
                        let i = n as usize - 1;
                        let fr = &tr.frames;
                        let (area, peak) = if f.side == "R" {
                            (
                                &fr.contact_area_right_mm2,
                                &fr.peak_gel_indentation_right_mm,
                            )
                        } else {
                            (&fr.contact_area_left_mm2, &fr.peak_gel_indentation_left_mm)
                        };
                        let (Some(&force), Some(&area), Some(&peak)) =
                            (fr.force_n.get(i), area.get(i), peak.get(i))
                        else {
                            continue;
                        };
                        if let Some(v) = track.targets.as_mut() {
                            v.push([
                                (force.max(0.0) + force_offset).ln(),
                                area.max(0.0).sqrt(),
                                peak.max(0.0),
                            ]);
                        }
                        if let Some(v) = track.force_n.as_mut() {
                            v.push(force);
                        }
                    }
                    track.frames.push(n);
                    track.images.push(paths.len());
                    track.command_mm.push(row.command_mm);
                    track.feedback_mm.push(row.feedback_mm);
                    paths.push(f.frame_path(n));
                }
                if !track.frames.is_empty() {
                    tracks.push(track);
                }
            }
        }
        let images = paths
            .par_iter()
            .map(|p| {
                load_resized(p, width as u32, height as u32).map_err(|e| ModelError::Corrupt {
                    path: p.clone(),
                    message: e.to_string(),
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            width,
            height,
            images,
            tracks,
        })
    }

    /// `(image index, targets)` of every frame with targets.
    pub(crate) fn labelled(&self) -> Vec<(usize, [f64; 3])> {
        self.tracks
            .iter()
            .filter_map(|t| t.targets.as_ref().map(|v| (t, v)))
            .flat_map(|(t, v)| t.images.iter().copied().zip(v.iter().copied()))
            .collect()
    }
}

//! The Phy-Tac data set on disk: the real sample and the simulator's output
//! share one layout, and this crate reads both:
//!
//! ```text
//! <Category>/<Object>/mass.txt            grams
//! <Category>/<Object>/texture.txt         material label
//! <Category>/<Object>/<trial>/gripper_log.csv   timestamp_ms,cmd_mm,fb_mm (row i = frame i)
//! <Category>/<Object>/<trial>/{L,R}/difference/<n>.png
//! <Category>/<Object>/<trial>/{L,R}/contact_depth.png
//! <Category>/<Object>/<trial>/{L,R}/F.txt  start end best
//! <Category>/<Object>/<trial>/lever_arm.txt     mm (optional; the simulator writes it)
//! <Category>/<Object>/<trial>/truth.json        the simulator's ground truth ([`Truth`])
//! ```
//!
//! A training pair is (frame n of a trial's finger, its `best` frame), for
//! every n in [start, end], with the finger's contact depth, the object's
//! mass and texture and the command at frame n. Reading the index touches
//! only the small text files and directory listings; images are decoded when
//! a caller asks for them.

mod truth;

pub use truth::{Truth, TruthFrames, TruthGrasp, TruthOutcome, TRUTH_FILE};

use std::{
    collections::{BTreeMap, BTreeSet},
    path::{Path, PathBuf},
};

/// Optional per-trial file: the planner's estimate of the lever arm of
/// gravity's torque on the object's centre of mass about the closing axis,
/// mm (one number; RankGrasps' `lever_arm_mm`). The simulator writes it;
/// the real sample has none.
pub const LEVER_ARM_FILE: &str = "lever_arm.txt";

pub use phytac_geometry::MAX_LEVER_ARM_MM;

/// Environment variable naming the real sample's folder.
pub const SAMPLE_ENV: &str = "PHYTAC_SAMPLE_DIR";

/// The real sample's default location, relative to the repository root.
pub const SAMPLE_DEFAULT: &str = "../shared/data/phy-tac-sample";

/// Errors reading a data set.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A file or folder could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The path.
        path: String,
        /// The error.
        source: std::io::Error,
    },
    /// A file's contents are malformed.
    #[error("{path}: {reason}")]
    Format {
        /// The path.
        path: String,
        /// What is wrong.
        reason: String,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| DatasetError::Io {
        path: path.display().to_string(),
        source,
    }
}

fn format_err(path: &Path, reason: impl Into<String>) -> DatasetError {
    DatasetError::Format {
        path: path.display().to_string(),
        reason: reason.into(),
    }
}

/// One row of a gripper log.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LogRow {
    /// Time, ms.
    pub timestamp_ms: f64,
    /// Commanded opening, mm.
    pub command_mm: f64,
    /// Measured opening, mm.
    pub feedback_mm: f64,
}

/// One finger of one trial.
#[derive(Debug, Clone, PartialEq)]
pub struct FingerTrial {
    /// "L" or "R".
    pub side: String,
    /// Frame numbers present, ascending.
    pub frames: Vec<u32>,
    /// Folder of the difference images.
    pub difference_dir: PathBuf,
    /// The contact-depth image.
    pub contact_depth: PathBuf,
    /// First frame in contact.
    pub start: u32,
    /// Last frame (slip).
    pub end: u32,
    /// The force-optimal stable frame x_s.
    pub best: u32,
}

impl FingerTrial {
    /// Path of frame `n`'s difference image.
    pub fn frame_path(&self, n: u32) -> PathBuf {
        self.difference_dir.join(format!("{n}.png"))
    }
}

/// One grasp trial.
#[derive(Debug, Clone, PartialEq)]
pub struct Trial {
    /// Category folder name.
    pub category: String,
    /// Object folder name.
    pub object: String,
    /// Trial folder name.
    pub trial: String,
    /// Object mass, g.
    pub mass_g: f64,
    /// Material label.
    pub texture: String,
    /// Gripper log, row i = frame i + 1.
    pub log: Vec<LogRow>,
    /// The fingers found (L and/or R).
    pub fingers: Vec<FingerTrial>,
    /// The simulator's ground truth, when present.
    pub truth: Option<PathBuf>,
    /// The planner's lever arm of the centre of mass, mm
    /// ([`LEVER_ARM_FILE`]), when present.
    pub lever_arm_mm: Option<f64>,
}

impl Trial {
    /// A stable id, `Category/Object/trial`.
    pub fn id(&self) -> String {
        format!("{}/{}/{}", self.category, self.object, self.trial)
    }

    /// The object's id, `Category/Object`.
    pub fn object_id(&self) -> String {
        format!("{}/{}", self.category, self.object)
    }

    /// The command at frame `n` (frames count from 1; row n of the log).
    pub fn command_at(&self, n: u32) -> Option<f64> {
        self.log
            .get((n as usize).checked_sub(1)?)
            .map(|r| r.command_mm)
    }
}

/// A training pair.
#[derive(Debug, Clone, PartialEq)]
pub struct Pair {
    /// Index of the trial in [`Dataset::trials`].
    pub trial: usize,
    /// Index of the finger in the trial.
    pub finger: usize,
    /// Frame number of x_c.
    pub frame: u32,
    /// x_c's image.
    pub x_c: PathBuf,
    /// x_s's image (the best frame).
    pub x_s: PathBuf,
    /// The contact-depth image.
    pub contact_depth: PathBuf,
    /// Mass, g.
    pub mass_g: f64,
    /// Texture label.
    pub texture: String,
    /// Command at x_c, mm, when the log has the row.
    pub command_mm: Option<f64>,
    /// The trial's lever arm, mm, when the data set has it.
    pub lever_arm_mm: Option<f64>,
}

/// The index of a data set.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Dataset {
    /// Root folder.
    pub root: PathBuf,
    /// Every trial, sorted by id.
    pub trials: Vec<Trial>,
}

fn read_text(path: &Path) -> Result<String, DatasetError> {
    std::fs::read_to_string(path).map_err(io(path))
}

fn sorted_dirs(path: &Path) -> Result<Vec<PathBuf>, DatasetError> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(path)
        .map_err(io(path))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_dir())
        .collect();
    v.sort_by_key(|p| natural_key(p));
    Ok(v)
}

/// Sorts "2" before "10".
fn natural_key(p: &Path) -> (u64, String) {
    let name = p
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    (name.parse().unwrap_or(u64::MAX), name)
}

impl Dataset {
    /// Indexes every `<Category>/<Object>/<trial>` under `root` that has a
    /// gripper log. Malformed files are errors naming the file.
    pub fn open(root: &Path) -> Result<Self, DatasetError> {
        let mut trials = Vec::new();
        for cat in sorted_dirs(root)? {
            for obj in sorted_dirs(&cat)? {
                let mass_path = obj.join("mass.txt");
                if !mass_path.exists() {
                    continue;
                }
                let mass_text = read_text(&mass_path)?;
                let mass_g: f64 = mass_text
                    .trim()
                    .parse()
                    .ok()
                    .filter(|m: &f64| m.is_finite() && *m > 0.0)
                    .ok_or_else(|| {
                        format_err(
                            &mass_path,
                            format!("not a positive mass: {:?}", mass_text.trim()),
                        )
                    })?;
                let texture = read_text(&obj.join("texture.txt"))?.trim().to_string();
                for trial_dir in sorted_dirs(&obj)? {
                    let log_path = trial_dir.join("gripper_log.csv");
                    if !log_path.exists() {
                        continue;
                    }
                    let log = read_log(&log_path)?;
                    let mut fingers = Vec::new();
                    for side in ["L", "R"] {
                        let fdir = trial_dir.join(side);
                        if fdir.is_dir() {
                            fingers.push(read_finger(&fdir, side)?);
                        }
                    }
                    let truth = Some(trial_dir.join(TRUTH_FILE)).filter(|p| p.exists());
                    let lever_arm_mm = read_lever_arm(&trial_dir.join(LEVER_ARM_FILE))?;
                    let name = |p: &Path| {
                        p.file_name()
                            .map(|n| n.to_string_lossy().into_owned())
                            .unwrap_or_default()
                    };
                    trials.push(Trial {
                        category: name(&cat),
                        object: name(&obj),
                        trial: name(&trial_dir),
                        mass_g,
                        texture: texture.clone(),
                        log,
                        fingers,
                        truth,
                        lever_arm_mm,
                    });
                }
            }
        }
        Ok(Self {
            root: root.to_path_buf(),
            trials,
        })
    }

    /// Every (x_c, x_s) pair: for each trial and finger, each frame in
    /// [start, end] that exists, paired with the best frame.
    pub fn pairs(&self) -> Vec<Pair> {
        let mut out = Vec::new();
        for (ti, t) in self.trials.iter().enumerate() {
            for (fi, f) in t.fingers.iter().enumerate() {
                for &n in f.frames.iter().filter(|&&n| n >= f.start && n <= f.end) {
                    out.push(Pair {
                        trial: ti,
                        finger: fi,
                        frame: n,
                        x_c: f.frame_path(n),
                        x_s: f.frame_path(f.best),
                        contact_depth: f.contact_depth.clone(),
                        mass_g: t.mass_g,
                        texture: t.texture.clone(),
                        command_mm: t.command_at(n),
                        lever_arm_mm: t.lever_arm_mm,
                    });
                }
            }
        }
        out
    }

    /// The objects (`Category/Object`) that none of `trials` shows: after a
    /// split, the held-out objects, which another data set joined to the
    /// training set must not show either. O(trials).
    pub fn objects_outside(&self, trials: &[usize]) -> BTreeSet<String> {
        let seen: BTreeSet<String> = trials
            .iter()
            .filter_map(|&i| self.trials.get(i))
            .map(Trial::object_id)
            .collect();
        self.trials
            .iter()
            .map(Trial::object_id)
            .filter(|o| !seen.contains(o))
            .collect()
    }

    /// The paper's protocol: whole grasps (trials) go to train or test, a
    /// `test_fraction` of them (at least one when there are two or more),
    /// chosen by a seeded shuffle. Returns trial indices (train, test).
    pub fn split_by_grasp(&self, test_fraction: f64, seed: u64) -> (Vec<usize>, Vec<usize>) {
        let mut idx: Vec<usize> = (0..self.trials.len()).collect();
        shuffle(&mut idx, seed);
        let n_test = ((self.trials.len() as f64 * test_fraction).round() as usize)
            .max(usize::from(self.trials.len() >= 2))
            .min(self.trials.len());
        let mut test = idx[..n_test].to_vec();
        let mut train = idx[n_test..].to_vec();
        test.sort_unstable();
        train.sort_unstable();
        (train, test)
    }

    /// Holds out whole objects: in each category, `per_category` objects
    /// (by seeded shuffle) and all their trials go to test. Returns trial
    /// indices (train, test) and the held-out object ids.
    pub fn split_by_object(
        &self,
        per_category: usize,
        seed: u64,
    ) -> (Vec<usize>, Vec<usize>, Vec<String>) {
        let mut by_cat: BTreeMap<&str, Vec<&str>> = BTreeMap::new();
        for t in &self.trials {
            let objs = by_cat.entry(t.category.as_str()).or_default();
            if !objs.contains(&t.object.as_str()) {
                objs.push(t.object.as_str());
            }
        }
        let mut held = Vec::new();
        for (cat, mut objs) in by_cat {
            let mut order: Vec<usize> = (0..objs.len()).collect();
            shuffle(&mut order, seed ^ cat.len() as u64);
            let take = per_category.min(objs.len().saturating_sub(1));
            let chosen: Vec<String> = order[..take]
                .iter()
                .map(|&i| format!("{cat}/{}", objs[i]))
                .collect();
            objs.clear();
            held.extend(chosen);
        }
        let (mut train, mut test) = (Vec::new(), Vec::new());
        for (i, t) in self.trials.iter().enumerate() {
            if held.contains(&t.object_id()) {
                test.push(i);
            } else {
                train.push(i);
            }
        }
        (train, test, held)
    }
}

/// Fisher–Yates with a SplitMix64 stream: a stable shuffle for a seed,
/// independent of any RNG crate's version.
fn shuffle(v: &mut [usize], seed: u64) {
    let mut state = seed;
    for i in (1..v.len()).rev() {
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        v.swap(i, (z % (i as u64 + 1)) as usize);
    }
}

/// `None` when the file is absent; an error naming it when it is not one
/// number in [0, [`MAX_LEVER_ARM_MM`]].
fn read_lever_arm(path: &Path) -> Result<Option<f64>, DatasetError> {
    if !path.exists() {
        return Ok(None);
    }
    let text = read_text(path)?;
    text.trim()
        .parse()
        .ok()
        .filter(|r: &f64| r.is_finite() && (0.0..=MAX_LEVER_ARM_MM).contains(r))
        .map(Some)
        .ok_or_else(|| {
            format_err(
                path,
                format!(
                    "not a lever arm in [0, {MAX_LEVER_ARM_MM}] mm: {:?}",
                    text.trim()
                ),
            )
        })
}

fn read_log(path: &Path) -> Result<Vec<LogRow>, DatasetError> {
    let text = read_text(path)?;
    let mut rows = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if i == 0 && line.starts_with("timestamp") || line.is_empty() {
            continue;
        }
        let v: Vec<f64> = line
            .split(',')
            .filter_map(|x| x.trim().parse().ok())
            .collect();
        if v.len() != 3 {
            return Err(format_err(
                path,
                format!("line {}: expected timestamp_ms,cmd_mm,fb_mm", i + 1),
            ));
        }
        rows.push(LogRow {
            timestamp_ms: v[0],
            command_mm: v[1],
            feedback_mm: v[2],
        });
    }
    Ok(rows)
}

fn read_finger(dir: &Path, side: &str) -> Result<FingerTrial, DatasetError> {
    let f_path = dir.join("F.txt");
    let f_text = read_text(&f_path)?;
    let nums: Vec<u32> = f_text
        .split_whitespace()
        .filter_map(|x| x.parse().ok())
        .collect();
    let [start, end, best] = nums[..] else {
        return Err(format_err(
            &f_path,
            format!(
                "expected three frame numbers (start end best), got {:?}",
                f_text.trim()
            ),
        ));
    };
    if !(start <= best && best <= end) {
        return Err(format_err(
            &f_path,
            format!("best {best} outside [start {start}, end {end}]"),
        ));
    }
    let difference_dir = dir.join("difference");
    let mut frames: Vec<u32> = std::fs::read_dir(&difference_dir)
        .map_err(io(&difference_dir))?
        .filter_map(|e| e.ok())
        .filter_map(|e| e.path().file_stem()?.to_str()?.parse().ok())
        .collect();
    frames.sort_unstable();
    if frames.binary_search(&best).is_err() {
        return Err(format_err(
            &f_path,
            format!(
                "best frame {best} has no image in {}",
                difference_dir.display()
            ),
        ));
    }
    Ok(FingerTrial {
        side: side.to_string(),
        frames,
        difference_dir,
        contact_depth: dir.join("contact_depth.png"),
        start,
        end,
        best,
    })
}

/// The real sample's folder: `$PHYTAC_SAMPLE_DIR`, else the default relative
/// to `repo_root`; `None` when it does not exist.
pub fn sample_dir(repo_root: &Path) -> Option<PathBuf> {
    let p = std::env::var_os(SAMPLE_ENV)
        .map(PathBuf::from)
        .unwrap_or_else(|| repo_root.join(SAMPLE_DEFAULT));
    p.is_dir().then_some(p)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn trial(category: &str, object: &str, trial: &str) -> Trial {
        Trial {
            category: category.into(),
            object: object.into(),
            trial: trial.into(),
            mass_g: 1.0,
            texture: String::new(),
            log: Vec::new(),
            fingers: Vec::new(),
            truth: None,
            lever_arm_mm: None,
        }
    }

    #[test]
    fn held_out_objects_are_those_no_training_trial_shows() {
        let ds = Dataset {
            root: PathBuf::new(),
            trials: vec![
                trial("Fruit", "Lemon", "1"),
                trial("Fruit", "Apple", "1"),
                trial("Fruit", "Lemon", "2"),
                trial("Tool", "Lemon", "1"),
                trial("Fruit", "Apple", "2"),
            ],
        };
        let ids = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<BTreeSet<_>>();
        // A grasp of Fruit/Lemon held out while another trains: still seen.
        assert_eq!(ds.objects_outside(&[0, 1]), ids(&["Tool/Lemon"]));
        // The same object name in another category is another object.
        assert_eq!(ds.objects_outside(&[3, 4]), ids(&["Fruit/Lemon"]));
        assert_eq!(ds.objects_outside(&[]).len(), 3);
        // Out-of-range indices see nothing rather than panic.
        assert_eq!(
            ds.objects_outside(&[1, 9]),
            ids(&["Fruit/Lemon", "Tool/Lemon"])
        );
    }
}

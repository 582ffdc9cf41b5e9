//! The data-set generator: simulated trials written in the layout of the
//! real Phy-Tac sample (docs/simulator.md, "The data set"), both fingers, with the simulator's ground
//! truth beside each trial in `truth.json`.

use std::{
    collections::BTreeMap,
    fmt::Write as _,
    path::{Path, PathBuf},
    sync::{
        atomic::{AtomicUsize, Ordering},
        Mutex,
    },
    time::Instant,
};

use phytac_dataset::{Truth, TruthFrames, TruthGrasp, TruthOutcome, TRUTH_FILE};
use rand::SeedableRng;

use phytac_geometry::{
    grasp::{Grasp, Pad},
    patch::{grasp_patches, PatchParams},
};

use super::{
    objects::{Category, ObjectSpec},
    sensor::{render, SensorNoise, SensorParams},
    trial::{draw_trial, run_protocol, GripperParams, Scene, SimError, TrialResult},
};

/// What to generate.
#[derive(Debug, Clone)]
pub struct DatasetConfig {
    /// Output root.
    pub out: PathBuf,
    /// Master seed: equal seeds give byte-identical data sets.
    pub seed: u64,
    /// Sensor (resolution included).
    pub sensor: SensorParams,
    /// Which optics render the frames.
    pub sensor_model: SensorModel,
    /// Gripper.
    pub gripper: GripperParams,
    /// Stable grasps wanted in all (spread evenly over the objects).
    pub stable_grasps: usize,
    /// Worker threads.
    pub threads: usize,
}

/// Which sensor renders a data set's frames.
#[derive(Debug, Clone, Default)]
pub enum SensorModel {
    /// [`DatasetConfig::sensor`] as given, on both fingers: the original
    /// Lambert sensor by default (`--sensor original`).
    #[default]
    Fixed,
    /// The sensor fitted to the real sample, each finger with its own
    /// pad's optics (finger 0 the real "L", 1 the "R"), at the config's
    /// resolution. With `randomise`, each trial's gel spread and optics
    /// gains are drawn over the fit's spread (domain randomisation).
    Calibrated {
        /// The fit.
        calibration: Box<crate::calibrate::shipped::SensorCalibration>,
        /// Draw per trial.
        randomise: bool,
    },
}

/// The file in each finger's folder that records the sensor its frames
/// were rendered with: `{"model": <SensorModel::name>, "params":
/// <SensorParams>}`, the trial's own draw where the sensor is randomised.
pub const SENSOR_FILE: &str = "sensor.json";

impl SensorModel {
    /// The `--sensor` value that selects this model: `original`,
    /// `calibrated` (randomised per trial) or `calibrated-fixed`.
    pub fn name(&self) -> &'static str {
        match self {
            SensorModel::Fixed => "original",
            SensorModel::Calibrated {
                randomise: true, ..
            } => "calibrated",
            SensorModel::Calibrated {
                randomise: false, ..
            } => "calibrated-fixed",
        }
    }

    /// The sensor of `finger` (0 left, 1 right) for the trial seeded
    /// `seed`.
    pub fn for_finger(&self, base: &SensorParams, finger: usize, seed: u64) -> SensorParams {
        let side = if finger == 0 { "L" } else { "R" };
        match self {
            SensorModel::Fixed => *base,
            SensorModel::Calibrated {
                calibration,
                randomise: false,
            } => calibration.sensor(side, base),
            SensorModel::Calibrated {
                calibration,
                randomise: true,
            } => {
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(
                    seed ^ 0x5E45_0D0A_11CE_0000 ^ finger as u64,
                );
                calibration.randomised(side, base, &mut rng)
            }
        }
    }
}

/// Errors writing the data set.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A file could not be written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The error.
        source: std::io::Error,
    },
    /// A scene failed to build.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// An image failed to encode.
    #[error("encoding {path}: {reason}")]
    Encode {
        /// The file.
        path: String,
        /// Why.
        reason: String,
    },
}

/// What was generated.
#[derive(Debug, Clone, Default)]
pub struct DatasetSummary {
    /// Stable grasps (trials written) per category.
    pub trials: BTreeMap<Category, usize>,
    /// Objects per category.
    pub objects: BTreeMap<Category, usize>,
    /// Trials drawn that no undamaging squeeze could hold (not written).
    pub rejected: usize,
    /// Frames written (both fingers counted once per frame).
    pub frames: usize,
    /// (frame, best) pairs per finger in [start, end], both fingers.
    pub pairs: usize,
    /// Smallest and largest true slip force, N.
    pub slip_force: (f64, f64),
    /// Smallest and largest mass, g.
    pub mass: (f64, f64),
    /// Wall time, s.
    pub seconds: f64,
}

impl DatasetSummary {
    /// A printable summary.
    pub fn report(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(s, "{:<10} {:>8} {:>8}", "category", "objects", "grasps");
        for c in Category::ALL {
            let _ = writeln!(
                s,
                "{:<10} {:>8} {:>8}",
                c.folder(),
                self.objects.get(&c).copied().unwrap_or(0),
                self.trials.get(&c).copied().unwrap_or(0)
            );
        }
        let total: usize = self.trials.values().sum();
        let _ = writeln!(
            s,
            "{total} stable grasps ({} draws rejected: no undamaging squeeze holds them), {} frames per finger, {} (frame, best) pairs",
            self.rejected, self.frames, self.pairs
        );
        let _ = writeln!(
            s,
            "F_slip {:.3}–{:.2} N, mass {:.1}–{:.0} g, {:.1} s",
            self.slip_force.0, self.slip_force.1, self.mass.0, self.mass.1, self.seconds
        );
        s
    }
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| DatasetError::Io {
        path: path.display().to_string(),
        source,
    }
}

fn write(path: &Path, bytes: &[u8]) -> Result<(), DatasetError> {
    std::fs::write(path, bytes).map_err(io_err(path))
}

/// Generates the data set for `objects`, calling `progress` after every
/// trial with the number of trials done. Deterministic for a seed: each
/// trial's randomness derives from (seed, object, trial) only.
pub fn generate(
    config: &DatasetConfig,
    objects: &[ObjectSpec],
    progress: &(dyn Fn(usize) + Sync),
) -> Result<DatasetSummary, DatasetError> {
    let started = Instant::now();
    let per_object = config.stable_grasps.div_ceil(objects.len().max(1));
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let results: Mutex<Vec<(usize, Result<ObjectStats, DatasetError>)>> = Mutex::new(Vec::new());
    std::thread::scope(|scope| {
        for _ in 0..config.threads.max(1) {
            scope.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                let Some(spec) = objects.get(i) else { break };
                let r = generate_object(config, i, spec, per_object, &|| {
                    progress(done.fetch_add(1, Ordering::Relaxed) + 1);
                });
                if let Ok(mut v) = results.lock() {
                    v.push((i, r));
                }
            });
        }
    });
    let mut results = results
        .into_inner()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    results.sort_by_key(|(i, _)| *i);
    let mut summary = DatasetSummary {
        slip_force: (f64::INFINITY, 0.0),
        mass: (f64::INFINITY, 0.0),
        ..Default::default()
    };
    for (i, r) in results {
        let stats = r?;
        let spec = &objects[i];
        *summary.objects.entry(spec.category).or_default() += 1;
        *summary.trials.entry(spec.category).or_default() += stats.trials;
        summary.rejected += stats.rejected;
        summary.frames += stats.frames;
        summary.pairs += stats.pairs;
        summary.slip_force.0 = summary.slip_force.0.min(stats.slip_min);
        summary.slip_force.1 = summary.slip_force.1.max(stats.slip_max);
        summary.mass.0 = summary.mass.0.min(spec.mass_g);
        summary.mass.1 = summary.mass.1.max(spec.mass_g);
    }
    summary.seconds = started.elapsed().as_secs_f64();
    Ok(summary)
}

struct ObjectStats {
    trials: usize,
    rejected: usize,
    frames: usize,
    pairs: usize,
    slip_min: f64,
    slip_max: f64,
}

fn generate_object(
    config: &DatasetConfig,
    index: usize,
    spec: &ObjectSpec,
    trials: usize,
    tick: &dyn Fn(),
) -> Result<ObjectStats, DatasetError> {
    let scene = Scene::new(spec.clone())?;
    let dir = config.out.join(spec.category.folder()).join(&spec.name);
    std::fs::create_dir_all(&dir).map_err(io_err(&dir))?;
    write(&dir.join("mass.txt"), format!("{}", spec.mass_g).as_bytes())?;
    write(&dir.join("texture.txt"), spec.material.as_bytes())?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(
        config.seed ^ (index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
    );
    let mut stats = ObjectStats {
        trials: 0,
        rejected: 0,
        frames: 0,
        pairs: 0,
        slip_min: f64::INFINITY,
        slip_max: 0.0,
    };
    // Up to 4 draws per wanted grasp: a fragile or very off-centre draw may
    // have no undamaging squeeze that holds it.
    let mut draws = 0;
    while stats.trials < trials && draws < 4 * trials {
        draws += 1;
        let Some(plan) = draw_trial(&scene, &mut rng) else {
            stats.rejected += 1;
            continue;
        };
        let contact = scene.contact(&plan.actual, &config.sensor);
        let Some(result) = run_protocol(&scene, &contact, &plan, config.gripper) else {
            stats.rejected += 1;
            continue;
        };
        stats.trials += 1;
        let trial_dir = dir.join(stats.trials.to_string());
        write_trial(
            config,
            &scene,
            &contact,
            &result,
            &trial_dir,
            rng_seed(config.seed, index, stats.trials),
        )?;
        stats.frames += result.frames.len();
        stats.pairs += 2 * (result.end - result.start + 1) as usize;
        stats.slip_min = stats.slip_min.min(result.slip_force);
        stats.slip_max = stats.slip_max.max(result.slip_force);
        tick();
    }
    Ok(stats)
}

fn rng_seed(seed: u64, object: usize, trial: usize) -> u64 {
    seed.wrapping_mul(0x2545_F491_4F6C_DD1D) ^ ((object as u64) << 32) ^ trial as u64
}

fn write_trial(
    config: &DatasetConfig,
    scene: &Scene,
    contact: &super::contact::GraspContact,
    result: &TrialResult,
    dir: &Path,
    seed: u64,
) -> Result<(), DatasetError> {
    let sensor = &config.sensor;
    let mut log = String::from("timestamp_ms,cmd_mm,fb_mm\n");
    for f in &result.frames {
        let _ = writeln!(log, "{:.0},{:.4},{:.4}", f.t_ms, f.command, f.feedback);
    }
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    write(&dir.join("gripper_log.csv"), log.as_bytes())?;
    // What the planner knows of gravity's torque: the planned pose about
    // the surface sample's centroid, as RankGrasps computes it from a
    // cloud (not the true centre of mass in truth.json).
    let lever = result
        .plan
        .planned
        .gravity_lever_arm(&scene.cloud.centroid());
    write(
        &dir.join(phytac_dataset::LEVER_ARM_FILE),
        format!("{lever:.3}\n").as_bytes(),
    )?;

    // Contact-depth images from the planned pose, by the server's own patch
    // code on the object's surface sample: what RankGrasps would hand the
    // goal model at run time.
    let patch = PatchParams::new(3.0, sensor.width, sensor.height, 16).unwrap_or_default();
    let pad = Pad {
        width: sensor.pad_width,
        height: sensor.pad_height,
    };
    let depth = grasp_patches(
        scene.cloud.points(),
        scene.cloud.normals(),
        &result.plan.planned,
        &pad,
        &patch,
    );

    for (side, finger) in [("L", 0usize), ("R", 1usize)] {
        let fdir = dir.join(side);
        let diff = fdir.join("difference");
        std::fs::create_dir_all(&diff).map_err(io_err(&diff))?;
        let pad_contact = if finger == 0 {
            &contact.left
        } else {
            &contact.right
        };
        let finger_sensor = config.sensor_model.for_finger(sensor, finger, seed);
        let sensor = &finger_sensor;
        let mut noise = SensorNoise::new(sensor, seed ^ finger as u64);
        for f in &result.frames {
            let delta = if finger == 0 {
                f.balance.delta_left
            } else {
                f.balance.delta_right
            };
            let img = render(sensor, &pad_contact.gel_indentation(delta), &mut noise);
            let path = diff.join(format!("{}.png", f.index));
            let png = img.to_png().map_err(|e| DatasetError::Encode {
                path: path.display().to_string(),
                reason: e.to_string(),
            })?;
            write(&path, &png)?;
        }
        let cd = fdir.join("contact_depth.png");
        let png = depth[finger]
            .depth
            .to_rgb()
            .to_png()
            .map_err(|e| DatasetError::Encode {
                path: cd.display().to_string(),
                reason: e.to_string(),
            })?;
        write(&cd, &png)?;
        write(
            &fdir.join("F.txt"),
            format!("{}\n{}\n{}\n", result.start, result.end, result.best).as_bytes(),
        )?;
        let record = serde_json::json!({
            "model": config.sensor_model.name(),
            "params": sensor,
        });
        write(
            &fdir.join(SENSOR_FILE),
            serde_json::to_string_pretty(&record)
                .unwrap_or_default()
                .as_bytes(),
        )?;
    }
    write(
        &dir.join(TRUTH_FILE),
        &truth(scene, contact, result).to_json(),
    )
}

fn truth_grasp(g: &Grasp) -> TruthGrasp {
    TruthGrasp {
        center_mm: [g.center.x, g.center.y, g.center.z],
        closing_axis: [g.closing.x, g.closing.y, g.closing.z],
        approach_axis: [g.approach.x, g.approach.y, g.approach.z],
        opening_mm: g.width,
    }
}

fn truth(scene: &Scene, contact: &super::contact::GraspContact, r: &TrialResult) -> Truth {
    let s = &scene.spec;
    let per_pad = |f: &dyn Fn(&super::contact::PadContact, f64) -> f64, left: bool| {
        r.frames
            .iter()
            .map(|fr| {
                if left {
                    f(&contact.left, fr.balance.delta_left)
                } else {
                    f(&contact.right, fr.balance.delta_right)
                }
            })
            .collect::<Vec<_>>()
    };
    let area = |p: &super::contact::PadContact, d: f64| p.contact_area(d);
    let peak = |p: &super::contact::PadContact, d: f64| p.peak_gel_indentation(d);
    let per_frame =
        |f: &dyn Fn(&super::trial::FrameRecord) -> f64| r.frames.iter().map(f).collect();
    let per_frame_flag =
        |f: &dyn Fn(&super::trial::FrameRecord) -> bool| r.frames.iter().map(f).collect();
    Truth {
        object: s.name.clone(),
        category: s.category.folder().to_string(),
        mass_g: s.mass_g,
        material: s.material.clone(),
        friction: r.plan.friction,
        object_stiffness_n_per_mm3: s.stiffness,
        damage_force_n: s.damage_force,
        center_of_mass_mm: [s.center_of_mass.x, s.center_of_mass.y, s.center_of_mass.z],
        lever_arm_mm: r.lever_arm,
        grasp_planned: truth_grasp(&r.plan.planned),
        grasp_actual: truth_grasp(&r.plan.actual),
        lift_accel_m_s2: r.plan.lift_accel,
        slip_force_n: r.slip_force,
        slip_force_rest_n: r.slip_force_rest,
        squeeze_force_n: r.squeeze_force,
        start: r.start,
        end: r.end,
        best: r.best,
        outcome: TruthOutcome {
            success: r.outcome.success,
            stable: r.outcome.stable,
            force_optimal: r.outcome.force_optimal,
        },
        frames: TruthFrames {
            force_n: per_frame(&|f| f.balance.force),
            closure_mm: per_frame(&|f| f.balance.closure),
            advance_left_mm: per_frame(&|f| f.balance.delta_left),
            advance_right_mm: per_frame(&|f| f.balance.delta_right),
            contact_area_left_mm2: per_pad(&area, true),
            contact_area_right_mm2: per_pad(&area, false),
            peak_gel_indentation_left_mm: per_pad(&peak, true),
            peak_gel_indentation_right_mm: per_pad(&peak, false),
            accel_m_s2: per_frame(&|f| f.accel),
            phase: r
                .frames
                .iter()
                .map(|f| f.phase.name().to_string())
                .collect(),
            translational_ok: per_frame_flag(&|f| f.verdict.translational),
            rotational_ok: per_frame_flag(&|f| f.verdict.rotational),
            damaged: per_frame_flag(&|f| f.verdict.damaged),
        },
    }
}

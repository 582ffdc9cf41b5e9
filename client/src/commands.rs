//! The local (serverless) commands of `phytac-client`: data-set generation
//! and the simulated-versus-real comparison image.

use std::path::Path;

use anyhow::Context;
use indicatif::{ProgressBar, ProgressStyle};
use nalgebra::Vector3;

use crate::sim::{
    dataset::{generate, DatasetConfig},
    objects::{library, ObjectSpec},
    sensor::{render, SensorNoise, SensorParams},
    trial::{GripperParams, Scene},
};
use phytac_image::RgbImage;

/// Resolves `--objects`: library names, or object files.
pub fn resolve_objects(names: &[String]) -> anyhow::Result<Vec<ObjectSpec>> {
    let lib = library();
    if names.is_empty() {
        return Ok(lib);
    }
    names
        .iter()
        .map(|n| {
            if let Some(o) = lib.iter().find(|o| &o.name == n) {
                return Ok(o.clone());
            }
            let p = Path::new(n);
            if p.exists() {
                return ObjectSpec::from_file(p)
                    .with_context(|| format!("reading object file {n}"));
            }
            let known: Vec<&str> = lib.iter().map(|o| o.name.as_str()).collect();
            anyhow::bail!(
                "{n:?} is neither a library object ({}) nor a file",
                known.join(", ")
            )
        })
        .collect()
}

/// An object from a mesh file with mass and material from the command line;
/// rigid plastic-like defaults for the rest (μ 0.5, 5 N/mm³, no damage below
/// 1000 N), centre of mass at the vertex centroid.
pub fn external_object(
    path: &Path,
    scale: f64,
    mass_g: f64,
    material: &str,
) -> anyhow::Result<ObjectSpec> {
    anyhow::ensure!(
        mass_g.is_finite() && mass_g > 0.0,
        "--mass-g must be > 0, got {mass_g}"
    );
    let mesh = crate::mesh::Mesh::load(path, scale)?;
    let sum = mesh
        .vertices
        .iter()
        .fold(Vector3::zeros(), |a, p| a + p.coords);
    let name = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "External".into());
    Ok(ObjectSpec {
        name,
        category: crate::sim::objects::Category::Tool,
        mass_g,
        material: material.to_string(),
        friction: 0.5,
        stiffness: 5.0,
        damage_force: 1000.0,
        center_of_mass: nalgebra::Point3::from(sum / mesh.vertices.len().max(1) as f64),
        geometry: crate::sim::objects::Geometry::File {
            path: path.display().to_string(),
            scale,
        },
    })
}

/// What `phytac-client dataset` writes.
pub struct DatasetRequest<'a> {
    /// Output folder.
    pub out: &'a Path,
    /// Master seed.
    pub seed: u64,
    /// Frame size (W, H).
    pub resolution: (u32, u32),
    /// Library names or object files; empty: the library.
    pub objects: &'a [String],
    /// An external mesh object to add.
    pub external: Option<ObjectSpec>,
    /// Stable grasps in all.
    pub grasps: usize,
    /// Worker threads (default: all cores).
    pub threads: Option<usize>,
    /// The sensor's optics.
    pub sensor_model: crate::sim::dataset::SensorModel,
}

/// `phytac-client dataset`.
pub fn dataset(request: DatasetRequest<'_>) -> anyhow::Result<()> {
    let DatasetRequest {
        out,
        seed,
        resolution,
        objects,
        external,
        grasps,
        threads,
        sensor_model,
    } = request;
    let mut objects = if objects.is_empty() && external.is_some() {
        Vec::new()
    } else {
        resolve_objects(objects)?
    };
    objects.extend(external);
    if let crate::sim::dataset::SensorModel::Calibrated { calibration, .. } = &sensor_model {
        calibration.apply_to(&mut objects);
    }
    let sensor = SensorParams {
        width: resolution.0,
        height: resolution.1,
        ..SensorParams::default()
    };
    let threads = threads.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    });
    let per_object = grasps.div_ceil(objects.len().max(1));
    let total = per_object * objects.len();
    let bar = ProgressBar::new(total as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{elapsed_precise} [{bar:40}] {pos}/{len} grasps ({eta} left)",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let config = DatasetConfig {
        out: out.to_path_buf(),
        seed,
        sensor,
        sensor_model,
        gripper: GripperParams::default(),
        stable_grasps: grasps,
        threads,
    };
    let summary = generate(&config, &objects, &|done| bar.set_position(done as u64))?;
    bar.finish();
    print!("{}", summary.report());
    println!("written to {}", out.display());
    Ok(())
}

/// `phytac-client compare`: the simulated Screw1 at the native 400 × 700,
/// under the original sensor and under the calibrated one (with the fitted
/// thread pitch), beside the real sample's best frame of trial 1, as one
/// PNG. The simulated screw is pressed as deep as the fit puts the real
/// gel at that frame (the real best frame is far past 1.1·F_slip).
pub fn compare(out: &Path, sample: &Path) -> anyhow::Result<()> {
    let calibration = crate::calibrate::shipped::SensorCalibration::shipped()?;
    let data = phytac_dataset::Dataset::open(sample)?;
    let trial_1 = data
        .trials
        .iter()
        .find(|t| t.id() == "Tool/Screw1/1")
        .context("no Tool/Screw1/1 in the sample")?;
    let left = trial_1
        .fingers
        .iter()
        .find(|f| f.side == "L")
        .context("no left pad in Tool/Screw1/1")?;
    let width = trial_1
        .log
        .get((left.best as usize).saturating_sub(1))
        .context("no log row for the best frame")?
        .feedback_mm;
    let pose = calibration.pad("L").context("no calibrated left pad")?.pose;
    let advance = crate::calibrate::advance(&calibration.gel, &pose, width);
    let render_screw =
        |sensor: &SensorParams, calibrated: bool| -> anyhow::Result<(RgbImage, f64, f64)> {
            let mut objects = vec![library()
                .into_iter()
                .find(|o| o.name == "Screw1")
                .context("Screw1 missing from the library")?];
            if calibrated {
                calibration.apply_to(&mut objects);
            }
            let scene = Scene::new(objects.remove(0))?;
            let com = scene.spec.center_of_mass;
            // The real sample's screw lies diagonally across the pad: approach
            // at 45° to the screw's axis.
            let closing = Vector3::new(1.0, 0.0, 0.0);
            let approach = Vector3::new(0.0, 1.0, -1.0).normalize();
            let grasp = scene
                .open_grasp(com, closing, approach)
                .context("no grasp")?;
            let contact = scene.contact(&grasp, sensor);
            let load = scene.load(&grasp, scene.spec.friction);
            let (_, f_slip) = crate::sim::grasp_physics::slip_force(&contact, &load, 0.0, 15.0)
                .context("no stable grasp")?;
            let force = crate::calibrate::stiffness::force_at_advance(&contact, advance);
            let b = contact.balance(contact.closure_for_force(force));
            let mut noise = SensorNoise::new(sensor, 1);
            let img = render(
                sensor,
                &contact.left.gel_indentation(b.delta_left),
                &mut noise,
            );
            Ok((img, b.force, f_slip))
        };
    let original = SensorParams::native();
    let (sim, force, f_slip) = render_screw(&original, false)?;
    let (cal, _, _) = render_screw(&calibration.sensor("L", &original), true)?;

    let real_path = left.frame_path(left.best);
    let real = std::fs::read(&real_path)
        .with_context(|| format!("reading {}", real_path.display()))
        .and_then(|b| RgbImage::from_png(&b, 1 << 24).map_err(anyhow::Error::from))?
        .resize(sim.width, sim.height)?;
    let grid = crate::calibrate::figure::grid(&[vec![sim, cal, real]], 1, 20)?;
    std::fs::create_dir_all(out)?;
    let path = out.join("sim_vs_real_screw.png");
    std::fs::write(&path, grid.to_png()?)?;
    println!(
        "simulated Screw1 pressed {advance:.2} mm (F = {force:.3} N = {:.1}·F_slip, F_slip = {f_slip:.3} N), original sensor (left) and calibrated (middle), beside real frame {} (right): {}",
        force / f_slip,
        real_path.display(),
        path.display()
    );
    Ok(())
}

/// `phytac-client fit-sensor`: fits the sensor to a real trial, validates
/// on a held-out one, writes the report, the figure and (optionally) the
/// calibration file the simulator ships.
pub fn fit_sensor(
    config: &crate::calibrate::report::FitConfig,
    out: &Path,
    calibration_out: Option<&Path>,
) -> anyhow::Result<()> {
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let config = crate::calibrate::report::FitConfig {
        threads,
        ..config.clone()
    };
    let bar = ProgressBar::new(0);
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:40}] {pos}/{len} fits ({eta} left)")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let (report, figure) = crate::calibrate::report::run(&config, &|done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    })?;
    bar.finish();
    let paths = crate::calibrate::report::write(out, &config, &report, &figure)?;
    print!("{}", report.markdown(&config));
    for p in paths {
        println!("wrote {}", p.display());
    }
    if let Some(path) = calibration_out {
        let body = serde_json::to_string_pretty(&report.calibration)?;
        std::fs::write(path, body + "\n").with_context(|| format!("writing {}", path.display()))?;
        println!("wrote the calibration to {}", path.display());
    }
    Ok(())
}

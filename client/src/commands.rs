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

/// `phytac-client dataset`.
pub fn dataset(
    out: &Path,
    seed: u64,
    resolution: (u32, u32),
    objects: &[String],
    external: Option<ObjectSpec>,
    grasps: usize,
    threads: Option<usize>,
) -> anyhow::Result<()> {
    let mut objects = if objects.is_empty() && external.is_some() {
        Vec::new()
    } else {
        resolve_objects(objects)?
    };
    objects.extend(external);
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

/// `phytac-client compare`: a simulated Screw1 frame at 1.1·F_slip at the
/// native 400 × 700 beside the real sample's best frame, as one PNG.
pub fn compare(out: &Path, sample: &Path) -> anyhow::Result<()> {
    let spec = library()
        .into_iter()
        .find(|o| o.name == "Screw1")
        .context("Screw1 missing from the library")?;
    let scene = Scene::new(spec)?;
    let sensor = SensorParams::native();
    let com = scene.spec.center_of_mass;
    // The real sample's screw lies diagonally across the pad: approach at
    // 45° to the screw's axis.
    let closing = Vector3::new(1.0, 0.0, 0.0);
    let approach = Vector3::new(0.0, 1.0, -1.0).normalize();
    let grasp = scene
        .open_grasp(com, closing, approach)
        .context("no grasp")?;
    let contact = scene.contact(&grasp, &sensor);
    let load = scene.load(&grasp, scene.spec.friction);
    let (_, f_slip) = crate::sim::grasp_physics::slip_force(&contact, &load, 0.0, 15.0)
        .context("no stable grasp")?;
    let closure = contact.closure_for_force(1.1 * f_slip);
    let b = contact.balance(closure);
    let mut noise = SensorNoise::new(&sensor, 1);
    let sim = render(
        &sensor,
        &contact.left.gel_indentation(b.delta_left),
        &mut noise,
    );

    let trial = sample.join("Tool/Screw1/1");
    let best = std::fs::read_to_string(trial.join("L/F.txt"))
        .ok()
        .and_then(|t| t.split_whitespace().nth(2).map(str::to_string))
        .unwrap_or_else(|| "65".into());
    let real_path = trial.join(format!("L/difference/{best}.png"));
    let real = std::fs::read(&real_path)
        .with_context(|| format!("reading {}", real_path.display()))
        .and_then(|b| RgbImage::from_png(&b, 1 << 24).map_err(anyhow::Error::from))?;
    let gap = 20;
    let (w, h) = (sim.width + gap + real.width, sim.height.max(real.height));
    let mut data = vec![255u8; (w * h * 3) as usize];
    for (img, x0) in [(&sim, 0), (&real, sim.width + gap)] {
        for row in 0..img.height {
            let src =
                &img.data[(row * img.width * 3) as usize..((row + 1) * img.width * 3) as usize];
            let dst = ((row * w + x0) * 3) as usize;
            data[dst..dst + src.len()].copy_from_slice(src);
        }
    }
    std::fs::create_dir_all(out)?;
    let path = out.join("sim_vs_real_screw.png");
    std::fs::write(&path, RgbImage::new(w, h, data)?.to_png()?)?;
    println!(
        "simulated Screw1 (left, F = {:.3} N = 1.1·F_slip, F_slip = {:.3} N) beside real frame {} (right): {}",
        b.force,
        f_slip,
        real_path.display(),
        path.display()
    );
    Ok(())
}

//! The object library: 34 graspable objects in four categories, each a
//! procedural mesh with its surface micro-relief and the physical
//! properties the simulator needs.
//!
//! Shapes are superquadrics (Barr 1981) with an optional taper along their
//! axis, displaced along the normal by a relief function: peel dimples,
//! strawberry seeds, bread crumb, skin wrinkles, screw threads, knurling,
//! file grooves. Lengths are mm, masses g, forces N, stiffness N/mm³
//! (Winkler modulus: contact pressure per mm of local indentation).
//!
//! Property sources and reasoning: masses are typical retail weights of the
//! items (the PLA screw is the real sample's 16.7 g); μ are textbook dry
//! friction coefficients of the surface against silicone rubber (0.3–1.0:
//! waxy and metal surfaces low, fuzzy and crumby ones high); stiffness
//! separates rigid items (≥ 2 N/mm³, far stiffer than the gel, so the gel
//! takes the indentation) from produce and bakery (0.02–0.8 N/mm³, comparable
//! to the gel, sharing the closure); damage forces are the order of the
//! squeeze that bruises or crushes the item (bread a few N, ripe fruit
//! 10–40 N, rigid tools far above any gripper force).

use std::{fmt, path::Path};

use nalgebra::{Point3, Vector3};

use crate::mesh::{Mesh, MeshError};

mod library;

pub use library::library;

/// Object categories of the data set.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Category {
    /// Fruit.
    Fruit,
    /// Bakery and packaged food.
    Food,
    /// Vegetables.
    Vegetable,
    /// Tools and hardware.
    Tool,
}

impl Category {
    /// All categories in data-set order.
    pub const ALL: [Category; 4] = [
        Category::Fruit,
        Category::Food,
        Category::Vegetable,
        Category::Tool,
    ];

    /// The folder name of the data set ("Fruit", "Food", "Vegetable", "Tool").
    pub fn folder(self) -> &'static str {
        match self {
            Category::Fruit => "Fruit",
            Category::Food => "Food",
            Category::Vegetable => "Vegetable",
            Category::Tool => "Tool",
        }
    }
}

impl fmt::Display for Category {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.folder())
    }
}

/// Surface micro-relief, displacement along the outward normal (mm; negative
/// is into the object).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Relief {
    /// No relief beyond the mesh's own facets.
    Smooth,
    /// Round pits on a jittered lattice (citrus peel, strawberry seeds).
    Dimples {
        /// Lattice spacing, mm.
        spacing: f64,
        /// Pit radius, mm.
        radius: f64,
        /// Pit depth, mm.
        depth: f64,
    },
    /// Isotropic multi-octave noise (bread crumb, potato skin).
    Crumb {
        /// Largest feature size, mm.
        scale: f64,
        /// Peak amplitude, mm.
        amplitude: f64,
    },
    /// Wrinkles running around the axis (onion and dried skins).
    Wrinkles {
        /// Wrinkle spacing along the axis, mm.
        spacing: f64,
        /// Amplitude, mm.
        amplitude: f64,
    },
    /// A helical thread along the axis.
    Thread {
        /// Pitch, mm.
        pitch: f64,
        /// Depth, mm.
        depth: f64,
    },
    /// Diamond knurling: two crossed helices.
    Knurl {
        /// Pitch, mm.
        pitch: f64,
        /// Depth, mm.
        depth: f64,
    },
    /// Parallel grooves across the x axis (a file's teeth).
    Grooves {
        /// Pitch, mm.
        pitch: f64,
        /// Depth, mm.
        depth: f64,
    },
}

/// The base shape: a superquadric with semi-axes `(ax, ay, az)`, exponents
/// `e1` (along z: 1 round, → 0.1 flat-ended) and `e2` (around z: 1 round,
/// → 0.1 square), and a linear taper: the cross-section scales by
/// `1 + taper·z/az` (a pear or strawberry narrows towards one end).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shape {
    /// Semi-axes, mm.
    pub axes: [f64; 3],
    /// Exponent along z.
    pub e1: f64,
    /// Exponent around z.
    pub e2: f64,
    /// Taper coefficient in (−1, 1).
    pub taper: f64,
}

/// Where an object's geometry comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum Geometry {
    /// A procedural superquadric with relief.
    Procedural {
        /// Base shape.
        shape: Shape,
        /// Relief.
        relief: Relief,
    },
    /// A mesh file (OBJ, STL, PLY), scaled to mm.
    File {
        /// Path of the file.
        path: String,
        /// Multiplier to mm.
        scale: f64,
    },
}

/// One object and its physics.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectSpec {
    /// Folder name, e.g. "Screw1".
    pub name: String,
    /// Category.
    pub category: Category,
    /// Mass, g.
    pub mass_g: f64,
    /// Material label (texture.txt).
    pub material: String,
    /// Nominal friction coefficient against the gel; each trial draws its own
    /// around it.
    pub friction: f64,
    /// Contact stiffness of the object's surface, N/mm³.
    pub stiffness: f64,
    /// Normal force that damages the object, N.
    pub damage_force: f64,
    /// Centre of mass in the mesh frame, mm.
    pub center_of_mass: Point3<f64>,
    /// Geometry.
    pub geometry: Geometry,
}

/// Errors building an object.
#[derive(Debug, thiserror::Error)]
pub enum ObjectError {
    /// The mesh file failed to load.
    #[error(transparent)]
    Mesh(#[from] MeshError),
    /// The object description file is malformed.
    #[error("{path}: {reason}")]
    Spec {
        /// The file.
        path: String,
        /// What is wrong.
        reason: String,
    },
}

impl ObjectSpec {
    /// Builds the mesh. Procedural shapes are tessellated at about
    /// `spacing_mm` (finer where the relief has short features), capped at
    /// about 300,000 vertices. Cost: O(vertices), tens of ms.
    pub fn mesh(&self) -> Result<Mesh, ObjectError> {
        match &self.geometry {
            Geometry::File { path, scale } => Ok(Mesh::load(Path::new(path), *scale)?),
            Geometry::Procedural { shape, relief } => Ok(procedural_mesh(shape, relief)),
        }
    }

    /// Reads an external object from a `key = value` file:
    ///
    /// ```text
    /// mesh = parts/bracket.stl   # relative to the file
    /// scale = 1000               # file units to mm (default 1)
    /// name = Bracket
    /// category = Tool            # Fruit | Food | Vegetable | Tool
    /// mass_g = 85
    /// material = PLA
    /// friction = 0.5             # optional, default 0.5
    /// stiffness = 5              # N/mm³, optional, default 5 (rigid)
    /// damage_force = 200         # N, optional, default 1000
    /// com = 0 0 10               # mm, optional, default: the mesh's centroid
    /// ```
    pub fn from_file(path: &Path) -> Result<Self, ObjectError> {
        let name = path.display().to_string();
        let spec_err = |reason: String| ObjectError::Spec {
            path: name.clone(),
            reason,
        };
        let text = std::fs::read_to_string(path).map_err(|e| spec_err(e.to_string()))?;
        let mut kv = std::collections::HashMap::new();
        for (i, line) in text.lines().enumerate() {
            let line = line.split('#').next().unwrap_or("").trim();
            if line.is_empty() {
                continue;
            }
            let (k, v) = line
                .split_once('=')
                .ok_or_else(|| spec_err(format!("line {}: expected key = value", i + 1)))?;
            kv.insert(k.trim().to_string(), v.trim().to_string());
        }
        let get = |k: &str| kv.get(k).cloned();
        let num = |k: &str, default: Option<f64>| -> Result<f64, ObjectError> {
            match get(k) {
                Some(v) => v
                    .parse::<f64>()
                    .ok()
                    .filter(|x| x.is_finite())
                    .ok_or_else(|| spec_err(format!("{k}: not a finite number: {v:?}"))),
                None => default.ok_or_else(|| spec_err(format!("{k}: required"))),
            }
        };
        let mesh_rel = get("mesh").ok_or_else(|| spec_err("mesh: required".into()))?;
        let mesh_path = path.parent().unwrap_or(Path::new(".")).join(mesh_rel);
        let category = match get("category").as_deref().unwrap_or("Tool") {
            "Fruit" => Category::Fruit,
            "Food" => Category::Food,
            "Vegetable" => Category::Vegetable,
            "Tool" => Category::Tool,
            other => return Err(spec_err(format!("category: unknown {other:?}"))),
        };
        let mass_g = num("mass_g", None)?;
        if mass_g <= 0.0 {
            return Err(spec_err("mass_g: must be > 0".into()));
        }
        let scale = num("scale", Some(1.0))?;
        let geometry = Geometry::File {
            path: mesh_path.display().to_string(),
            scale,
        };
        let mut spec = ObjectSpec {
            name: get("name").unwrap_or_else(|| "External".into()),
            category,
            mass_g,
            material: get("material").unwrap_or_else(|| "<unk>".into()),
            friction: num("friction", Some(0.5))?,
            stiffness: num("stiffness", Some(5.0))?,
            damage_force: num("damage_force", Some(1000.0))?,
            center_of_mass: Point3::origin(),
            geometry,
        };
        spec.center_of_mass = match get("com") {
            Some(v) => {
                let c: Vec<f64> = v
                    .split_whitespace()
                    .filter_map(|x| x.parse().ok())
                    .collect();
                if c.len() != 3 {
                    return Err(spec_err(format!("com: expected three numbers, got {v:?}")));
                }
                Point3::new(c[0], c[1], c[2])
            }
            None => {
                let m = spec.mesh()?;
                let sum = m
                    .vertices
                    .iter()
                    .fold(Vector3::zeros(), |a, p| a + p.coords);
                Point3::from(sum / m.vertices.len().max(1) as f64)
            }
        };
        Ok(spec)
    }
}

/// Tessellates a superquadric with relief.
fn procedural_mesh(shape: &Shape, relief: &Relief) -> Mesh {
    let [ax, ay, az] = shape.axes;
    let feature = match *relief {
        Relief::Smooth => f64::INFINITY,
        Relief::Dimples { radius, .. } => radius,
        Relief::Crumb { scale, .. } => scale / 4.0,
        Relief::Wrinkles { spacing, .. } => spacing / 2.0,
        Relief::Thread { pitch, .. }
        | Relief::Knurl { pitch, .. }
        | Relief::Grooves { pitch, .. } => pitch / 2.0,
    };
    // Four samples across the relief's shortest feature, 0.8 mm at most.
    let mut spacing = (feature / 4.0).clamp(0.12, 0.8);
    // Perimeters of the cross-section and of the profile (a box's, the
    // larger; sufficient for choosing the tessellation).
    let girth = 4.0 * (ax + ay);
    let height = 2.0 * (2.0 * az + ax + ay);
    while (girth / spacing) * (height / spacing) > 300_000.0 {
        spacing *= 1.1;
    }
    let segments = ((girth / spacing).ceil() as u32).max(24);
    let rings = ((height / spacing).ceil() as u32).max(12);
    // Points of the superellipse |c|^(2/e) + |s|^(2/e) = 1 by polar angle:
    // continuous in the angle for any exponent, unlike Barr's
    // (cos^e, sin^e) form, whose samples jump across flat faces.
    let polar = |angle: f64, e: f64| {
        let (c, s) = (angle.cos(), angle.sin());
        let r = (c.abs().powf(2.0 / e) + s.abs().powf(2.0 / e)).powf(-e / 2.0);
        (r * c, r * s)
    };
    let e1 = |eta: f64| polar(eta, shape.e1);
    let e2 = |omega: f64| polar(omega, shape.e2);
    // Uniform in arc length, not in the angles: with small exponents the
    // angles crowd samples onto the corners and leave flat faces and side
    // walls with a handful of rings, too few to carry any relief.
    let etas = arc_length_samples(
        rings,
        -std::f64::consts::FRAC_PI_2,
        std::f64::consts::FRAC_PI_2,
        |eta| {
            let (c, s) = e1(eta);
            (0.5 * (ax + ay) * c * (1.0 + shape.taper * s), az * s)
        },
    );
    let omegas = arc_length_samples(segments, 0.0, std::f64::consts::TAU, |omega| {
        let (c, s) = e2(omega);
        (ax * c, ay * s)
    });
    let surface = |i: usize, j: usize| -> Point3<f64> {
        let (ce, se) = e1(etas[i]);
        let (co, so) = e2(omegas[j % segments as usize]);
        let taper = 1.0 + shape.taper * se;
        Point3::new(ax * ce * co * taper, ay * ce * so * taper, az * se)
    };
    let mut mesh = Mesh::default();
    // Poles as single vertices, rings in between.
    mesh.vertices.push(surface(0, 0));
    for i in 1..rings as usize {
        for j in 0..segments as usize {
            mesh.vertices.push(surface(i, j));
        }
    }
    mesh.vertices.push(surface(rings as usize, 0));
    let ring = |i: u32, j: u32| 1 + (i - 1) * segments + (j % segments);
    let top = mesh.vertices.len() as u32 - 1;
    for j in 0..segments {
        mesh.triangles.push([0, ring(1, j + 1), ring(1, j)]);
        mesh.triangles
            .push([top, ring(rings - 1, j), ring(rings - 1, j + 1)]);
    }
    for i in 1..rings - 1 {
        for j in 0..segments {
            let (a, b, c, d) = (
                ring(i, j),
                ring(i, j + 1),
                ring(i + 1, j + 1),
                ring(i + 1, j),
            );
            mesh.triangles.push([a, b, c]);
            mesh.triangles.push([a, c, d]);
        }
    }
    // The triangle fan at the poles was wound for outward normals with the
    // ring order above; verify with the sign of the enclosed volume and flip
    // every triangle if needed (cheaper than reasoning per shape).
    let volume: f64 = mesh
        .triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| mesh.vertices[i as usize].coords);
            a.dot(&b.cross(&c))
        })
        .sum();
    if volume < 0.0 {
        for t in &mut mesh.triangles {
            t.swap(1, 2);
        }
    }
    displace(&mut mesh, relief, shape);
    mesh
}

/// `n + 1` parameters from `a` to `b` spaced evenly along the arc length of
/// the planar curve `f` (inverse interpolation over 4096 fine steps).
fn arc_length_samples(n: u32, a: f64, b: f64, f: impl Fn(f64) -> (f64, f64)) -> Vec<f64> {
    const FINE: usize = 4096;
    let ts: Vec<f64> = (0..=FINE)
        .map(|k| a + (b - a) * k as f64 / FINE as f64)
        .collect();
    let mut cum = vec![0.0];
    for k in 1..=FINE {
        let (x0, y0) = f(ts[k - 1]);
        let (x1, y1) = f(ts[k]);
        cum.push(cum[k - 1] + ((x1 - x0).powi(2) + (y1 - y0).powi(2)).sqrt());
    }
    let total = cum[FINE];
    (0..=n)
        .map(|i| {
            let target = total * f64::from(i) / f64::from(n);
            let k = cum.partition_point(|&c| c < target).clamp(1, FINE);
            let span = cum[k] - cum[k - 1];
            let t = if span > 0.0 {
                (target - cum[k - 1]) / span
            } else {
                0.0
            };
            ts[k - 1] + t * (ts[k] - ts[k - 1])
        })
        .collect()
}

/// Moves every vertex along its vertex normal by the relief height.
fn displace(mesh: &mut Mesh, relief: &Relief, shape: &Shape) {
    if matches!(relief, Relief::Smooth) {
        return;
    }
    let mut normals = vec![Vector3::zeros(); mesh.vertices.len()];
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| mesh.vertices[i as usize]);
        let n = (b - a).cross(&(c - a));
        for &i in t {
            normals[i as usize] += n;
        }
    }
    for (p, n) in mesh.vertices.iter_mut().zip(normals) {
        let len = n.norm();
        if len > 0.0 {
            *p += n / len * relief_height(relief, p, shape);
        }
    }
}

/// Relief height at a surface point (mm, negative into the object).
pub fn relief_height(relief: &Relief, p: &Point3<f64>, shape: &Shape) -> f64 {
    let theta = p.y.atan2(p.x);
    let radius = 0.5 * (shape.axes[0] + shape.axes[1]);
    match *relief {
        Relief::Smooth => 0.0,
        Relief::Dimples {
            spacing,
            radius: r,
            depth,
        } => {
            let d = nearest_feature(p, spacing);
            if d < r {
                -depth * (1.0 - (d / r).powi(2))
            } else {
                0.0
            }
        }
        Relief::Crumb { scale, amplitude } => {
            let mut h = 0.0;
            let mut norm = 0.0;
            let mut s = scale;
            let mut a = 1.0;
            for octave in 0..3 {
                h += a * value_noise(&(p.coords / s), octave);
                norm += a;
                s *= 0.5;
                a *= 0.5;
            }
            amplitude * h / norm
        }
        Relief::Wrinkles { spacing, amplitude } => {
            let wobble = 0.3 * spacing * (3.0 * theta).sin();
            amplitude * ((p.z + wobble) / spacing * std::f64::consts::TAU).sin()
        }
        Relief::Thread { pitch, depth } => {
            -depth * trapezoid(p.z / pitch - theta / std::f64::consts::TAU)
        }
        Relief::Knurl { pitch, depth } => {
            let s = theta * radius;
            -depth * trapezoid((s + p.z) / pitch).max(trapezoid((s - p.z) / pitch))
        }
        Relief::Grooves { pitch, depth } => -depth * trapezoid(p.x / pitch),
    }
}

/// A machined profile over one period of `phase`: a flat crest (30 % of the
/// period, height 0), straight flanks, a flat root (20 %, depth 1). Flat
/// crests are what real threads, knurls and file teeth have, and they keep
/// the contact honest: a rounded crest sampled at mesh vertices would touch
/// at whichever vertex happens to sit highest.
fn trapezoid(phase: f64) -> f64 {
    let t = phase - phase.floor();
    let q = 2.0 * t.min(1.0 - t); // 0 at a crest centre, 1 mid-root
    ((q - 0.3) / 0.5).clamp(0.0, 1.0)
}

/// A 64-bit hash of integer lattice coordinates (SplitMix64 finaliser).
fn hash3(i: i64, j: i64, k: i64, salt: u64) -> u64 {
    let mut z = (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (j as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ (k as u64).wrapping_mul(0x1656_67B1_9E37_79F9)
        ^ salt;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn unit(h: u64) -> f64 {
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// Distance to the nearest point of a jittered lattice of the given spacing.
fn nearest_feature(p: &Point3<f64>, spacing: f64) -> f64 {
    let q = p.coords / spacing;
    let base = q.map(|c| c.floor() as i64);
    let mut best = f64::INFINITY;
    for di in -1..=1 {
        for dj in -1..=1 {
            for dk in -1..=1 {
                let (i, j, k) = (base.x + di, base.y + dj, base.z + dk);
                let h = hash3(i, j, k, 1);
                let f = Vector3::new(
                    i as f64 + unit(h),
                    j as f64 + unit(hash3(i, j, k, 2)),
                    k as f64 + unit(hash3(i, j, k, 3)),
                );
                best = best.min((f - q).norm());
            }
        }
    }
    best * spacing
}

/// Trilinear value noise in [−1, 1].
fn value_noise(q: &Vector3<f64>, salt: u64) -> f64 {
    let b = q.map(|c| c.floor());
    let f = q - b;
    let s = f.map(|t| t * t * (3.0 - 2.0 * t));
    let (i, j, k) = (b.x as i64, b.y as i64, b.z as i64);
    let v = |di: i64, dj: i64, dk: i64| 2.0 * unit(hash3(i + di, j + dj, k + dk, 17 + salt)) - 1.0;
    let lerp = |a: f64, b: f64, t: f64| a + (b - a) * t;
    let x00 = lerp(v(0, 0, 0), v(1, 0, 0), s.x);
    let x10 = lerp(v(0, 1, 0), v(1, 1, 0), s.x);
    let x01 = lerp(v(0, 0, 1), v(1, 0, 1), s.x);
    let x11 = lerp(v(0, 1, 1), v(1, 1, 1), s.x);
    lerp(lerp(x00, x10, s.y), lerp(x01, x11, s.y), s.z)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn library_has_34_objects_in_four_categories() {
        let lib = library();
        assert_eq!(lib.len(), 34);
        for c in Category::ALL {
            assert!(lib.iter().filter(|o| o.category == c).count() >= 8, "{c}");
        }
        assert!(lib.iter().any(|o| o.material == "PLA"));
        let names: std::collections::HashSet<_> = lib.iter().map(|o| &o.name).collect();
        assert_eq!(names.len(), 34, "names are unique");
    }

    #[test]
    fn procedural_meshes_are_closed_outward_and_sized() {
        for spec in library()
            .iter()
            .filter(|o| ["Apple", "Screw1", "CheeseBlock"].contains(&o.name.as_str()))
        {
            let m = spec.mesh().expect("mesh");
            let volume: f64 = m
                .triangles
                .iter()
                .map(|t| {
                    let [a, b, c] = t.map(|i| m.vertices[i as usize].coords);
                    a.dot(&b.cross(&c)) / 6.0
                })
                .sum();
            assert!(volume > 0.0, "{}: outward winding", spec.name);
            let (lo, hi) = m.bounds();
            if let Geometry::Procedural { shape, .. } = &spec.geometry {
                let ext = hi - lo;
                assert!(
                    (ext.z - 2.0 * shape.axes[2]).abs() < 0.05 * ext.z,
                    "{}: {ext:?}",
                    spec.name
                );
            }
        }
    }
}

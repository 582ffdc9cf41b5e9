//! Triangle meshes: built-in shapes and OBJ, STL and PLY files.

use std::path::Path;

use nalgebra::{Point3, Vector3};

/// Errors reading a mesh file.
#[derive(Debug, thiserror::Error)]
pub enum MeshError {
    /// The file could not be opened or read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file's contents are not a valid mesh of its format.
    #[error("{path}: {reason}")]
    Parse {
        /// The file.
        path: String,
        /// What is wrong.
        reason: String,
    },
    /// The extension is none of obj, stl, ply.
    #[error("{0}: unknown mesh format (expected .obj, .stl or .ply)")]
    Format(String),
}

/// An indexed triangle mesh in mm, counter-clockwise seen from outside.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    /// Vertex positions, mm.
    pub vertices: Vec<Point3<f64>>,
    /// Triangles as vertex indices.
    pub triangles: Vec<[u32; 3]>,
}

impl Mesh {
    /// Reads an OBJ (tobj), STL (stl_io) or PLY (ply-rs-bw) file, chosen by
    /// extension. Coordinates are taken as mm, multiplied by `scale`.
    pub fn load(path: &Path, scale: f64) -> Result<Self, MeshError> {
        let name = path.display().to_string();
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase)
            .unwrap_or_default();
        let parse = |reason: String| MeshError::Parse {
            path: name.clone(),
            reason,
        };
        let io = |source| MeshError::Io {
            path: name.clone(),
            source,
        };
        let mut mesh = match ext.as_str() {
            "obj" => {
                let opts = tobj::LoadOptions {
                    triangulate: true,
                    single_index: true,
                    ..Default::default()
                };
                let (models, _) = tobj::load_obj(path, &opts).map_err(|e| parse(e.to_string()))?;
                let mut mesh = Mesh::default();
                for m in models {
                    let base = mesh.vertices.len() as u32;
                    mesh.vertices.extend(
                        m.mesh.positions.chunks_exact(3).map(|c| {
                            Point3::new(f64::from(c[0]), f64::from(c[1]), f64::from(c[2]))
                        }),
                    );
                    mesh.triangles.extend(
                        m.mesh
                            .indices
                            .chunks_exact(3)
                            .map(|t| [base + t[0], base + t[1], base + t[2]]),
                    );
                }
                mesh
            }
            "stl" => {
                let mut f = std::fs::File::open(path).map_err(io)?;
                let stl = stl_io::read_stl(&mut f).map_err(|e| parse(e.to_string()))?;
                Mesh {
                    vertices: stl
                        .vertices
                        .iter()
                        .map(|v| Point3::new(f64::from(v[0]), f64::from(v[1]), f64::from(v[2])))
                        .collect(),
                    triangles: stl
                        .faces
                        .iter()
                        .map(|f| f.vertices.map(|i| i as u32))
                        .collect(),
                }
            }
            "ply" => read_ply(path).map_err(|e| match e {
                PlyFail::Io(source) => io(source),
                PlyFail::Parse(reason) => parse(reason),
            })?,
            _ => return Err(MeshError::Format(name)),
        };
        for v in &mut mesh.vertices {
            *v *= scale;
        }
        if mesh.vertices.is_empty() || mesh.triangles.is_empty() {
            return Err(parse("no triangles".into()));
        }
        if let Some(t) = mesh
            .triangles
            .iter()
            .find(|t| t.iter().any(|&i| i as usize >= mesh.vertices.len()))
        {
            return Err(parse(format!(
                "triangle {t:?} indexes past {} vertices",
                mesh.vertices.len()
            )));
        }
        Ok(mesh)
    }

    /// Vertices as packed f32 xyz, as the wire takes them.
    pub fn packed_vertices(&self) -> Vec<f32> {
        self.vertices
            .iter()
            .flat_map(|p| [p.x as f32, p.y as f32, p.z as f32])
            .collect()
    }

    /// Triangle indices, packed.
    pub fn packed_indices(&self) -> Vec<u32> {
        self.triangles.iter().flatten().copied().collect()
    }

    /// Axis-aligned bounds (min, max).
    pub fn bounds(&self) -> (Point3<f64>, Point3<f64>) {
        let mut lo = Point3::from(Vector3::repeat(f64::INFINITY));
        let mut hi = Point3::from(Vector3::repeat(f64::NEG_INFINITY));
        for v in &self.vertices {
            lo = lo.inf(v);
            hi = hi.sup(v);
        }
        (lo, hi)
    }

    /// A UV sphere of radius `r` with `rings × segments` quads.
    pub fn sphere(r: f64, rings: u32, segments: u32) -> Self {
        Self::revolve(rings, segments, |t| {
            let phi = std::f64::consts::PI * t;
            (r * phi.sin(), -r * phi.cos())
        })
    }

    /// An axis-aligned box of the given half sizes, centred at the origin.
    pub fn cuboid(hx: f64, hy: f64, hz: f64) -> Self {
        let v = |i: u32| {
            Point3::new(
                if i & 1 == 0 { -hx } else { hx },
                if i & 2 == 0 { -hy } else { hy },
                if i & 4 == 0 { -hz } else { hz },
            )
        };
        let quads = [
            [0, 2, 3, 1], // −z
            [4, 5, 7, 6], // +z
            [0, 1, 5, 4], // −y
            [2, 6, 7, 3], // +y
            [0, 4, 6, 2], // −x
            [1, 3, 7, 5], // +x
        ];
        Self {
            vertices: (0..8).map(v).collect(),
            triangles: quads
                .iter()
                .flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]])
                .collect(),
        }
    }

    /// A closed cylinder of radius `r` and length `2·hz` along z.
    pub fn cylinder(r: f64, hz: f64, segments: u32) -> Self {
        // Profile: bottom centre → bottom rim → top rim → top centre.
        Self::revolve(3, segments, |t| match (t * 3.0).round() as u32 {
            0 => (0.0, -hz),
            1 => (r, -hz),
            2 => (r, hz),
            _ => (0.0, hz),
        })
    }

    /// A surface of revolution about z: `profile(t)` gives (radius, z) for
    /// t ∈ [0, 1] from the bottom pole to the top pole (radius 0 at both).
    pub fn revolve(rings: u32, segments: u32, profile: impl Fn(f64) -> (f64, f64)) -> Self {
        let rings = rings.max(2);
        let segments = segments.max(3);
        let mut vertices = Vec::new();
        for i in 0..=rings {
            let (rad, z) = profile(f64::from(i) / f64::from(rings));
            for j in 0..segments {
                let th = std::f64::consts::TAU * f64::from(j) / f64::from(segments);
                vertices.push(Point3::new(rad * th.cos(), rad * th.sin(), z));
            }
        }
        let idx = |i: u32, j: u32| i * segments + (j % segments);
        let mut triangles = Vec::new();
        for i in 0..rings {
            for j in 0..segments {
                let (a, b, c, d) = (idx(i, j), idx(i, j + 1), idx(i + 1, j + 1), idx(i + 1, j));
                triangles.push([a, b, c]);
                triangles.push([a, c, d]);
            }
        }
        Self {
            vertices,
            triangles,
        }
    }
}

enum PlyFail {
    Io(std::io::Error),
    Parse(String),
}

fn read_ply(path: &Path) -> Result<Mesh, PlyFail> {
    use ply_rs_bw::{parser::Parser, ply::DefaultElement, ply::Property};
    let f = std::fs::File::open(path).map_err(PlyFail::Io)?;
    let mut reader = std::io::BufReader::new(f);
    let ply = Parser::<DefaultElement>::new()
        .read_ply(&mut reader)
        .map_err(|e| PlyFail::Parse(e.to_string()))?;
    let scalar = |p: Option<&Property>| -> Option<f64> {
        match p? {
            Property::Float(v) => Some(f64::from(*v)),
            Property::Double(v) => Some(*v),
            Property::Int(v) => Some(f64::from(*v)),
            Property::UInt(v) => Some(f64::from(*v)),
            Property::Short(v) => Some(f64::from(*v)),
            Property::UShort(v) => Some(f64::from(*v)),
            Property::Char(v) => Some(f64::from(*v)),
            Property::UChar(v) => Some(f64::from(*v)),
            _ => None,
        }
    };
    let mut mesh = Mesh::default();
    for (i, v) in ply.payload.get("vertex").into_iter().flatten().enumerate() {
        let xyz = ["x", "y", "z"].map(|k| scalar(v.get(k)));
        match xyz {
            [Some(x), Some(y), Some(z)] => mesh.vertices.push(Point3::new(x, y, z)),
            _ => return Err(PlyFail::Parse(format!("vertex {i} lacks numeric x, y, z"))),
        }
    }
    for (i, f) in ply.payload.get("face").into_iter().flatten().enumerate() {
        let signed = |v: Vec<i64>| -> Result<Vec<u32>, PlyFail> {
            v.into_iter()
                .map(|x| {
                    u32::try_from(x)
                        .map_err(|_| PlyFail::Parse(format!("face {i}: negative vertex index {x}")))
                })
                .collect()
        };
        let list: Vec<u32> = match f.get("vertex_indices").or_else(|| f.get("vertex_index")) {
            Some(Property::ListInt(v)) => signed(v.iter().map(|&x| i64::from(x)).collect())?,
            Some(Property::ListShort(v)) => signed(v.iter().map(|&x| i64::from(x)).collect())?,
            Some(Property::ListChar(v)) => signed(v.iter().map(|&x| i64::from(x)).collect())?,
            Some(Property::ListUInt(v)) => v.clone(),
            Some(Property::ListUChar(v)) => v.iter().map(|&x| u32::from(x)).collect(),
            Some(Property::ListUShort(v)) => v.iter().map(|&x| u32::from(x)).collect(),
            _ => return Err(PlyFail::Parse(format!("face {i} lacks vertex_indices"))),
        };
        // Fan-triangulate polygons.
        for k in 1..list.len().saturating_sub(1) {
            mesh.triangles.push([list[0], list[k], list[k + 1]]);
        }
    }
    Ok(mesh)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn volume(m: &Mesh) -> f64 {
        m.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| m.vertices[i as usize].coords);
                a.dot(&b.cross(&c)) / 6.0
            })
            .sum()
    }

    #[test]
    fn built_in_shapes_are_closed_and_outward() {
        // Signed volume is positive only for outward (CCW) winding.
        assert!((volume(&Mesh::cuboid(1.0, 2.0, 3.0)) - 48.0).abs() < 1e-9);
        let v = volume(&Mesh::sphere(10.0, 64, 128));
        assert!(
            (v / (4.0 / 3.0 * std::f64::consts::PI * 1000.0) - 1.0).abs() < 0.01,
            "{v}"
        );
        let v = volume(&Mesh::cylinder(5.0, 10.0, 256));
        assert!(
            (v / (std::f64::consts::PI * 25.0 * 20.0) - 1.0).abs() < 0.01,
            "{v}"
        );
    }

    #[test]
    fn files_round_trip_in_every_format() {
        let dir = std::env::temp_dir().join(format!("phytac-mesh-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let obj = dir.join("t.obj");
        std::fs::write(
            &obj,
            "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n",
        )
        .expect("write");
        let ply = dir.join("t.ply");
        std::fs::write(
            &ply,
            "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n\
             element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n",
        )
        .expect("write");
        let stl = dir.join("t.stl");
        let tri = |a: [f32; 3], b: [f32; 3], c: [f32; 3]| stl_io::Triangle {
            normal: stl_io::Normal::new([0.0, 0.0, 1.0]),
            vertices: [
                stl_io::Vertex::new(a),
                stl_io::Vertex::new(b),
                stl_io::Vertex::new(c),
            ],
        };
        let mut f = std::fs::File::create(&stl).expect("create");
        stl_io::write_stl(
            &mut f,
            [tri([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])].iter(),
        )
        .expect("write stl");
        drop(f);
        let m = Mesh::load(&obj, 10.0).expect("obj");
        assert_eq!((m.vertices.len(), m.triangles.len()), (4, 4));
        assert!((m.bounds().1.x - 10.0).abs() < 1e-9);
        let m = Mesh::load(&ply, 1.0).expect("ply");
        assert_eq!(m.triangles.len(), 2, "a quad fans into two triangles");
        let m = Mesh::load(&stl, 1.0).expect("stl");
        assert_eq!(m.triangles.len(), 1);
        assert!(matches!(
            Mesh::load(&dir.join("x.dae"), 1.0),
            Err(MeshError::Format(_))
        ));
        std::fs::write(dir.join("bad.ply"), "ply\nnonsense").expect("write");
        assert!(Mesh::load(&dir.join("bad.ply"), 1.0).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }
}

//! Built-in test objects for the command line, as meshes in mm.

use crate::mesh::Mesh;

/// The names [`built_in`] knows.
pub const NAMES: &[&str] = &["box", "sphere", "cylinder", "screw"];

/// A built-in object by name: `box` (40 × 30 × 60 mm), `sphere` (r 35 mm),
/// `cylinder` (r 20 mm, 80 mm long), `screw` (a 10 mm shank with 1.5 mm
/// pitch, 0.4 mm deep thread grooves, 60 mm long).
pub fn built_in(name: &str) -> Option<Mesh> {
    Some(match name {
        "box" => Mesh::cuboid(20.0, 15.0, 30.0),
        "sphere" => Mesh::sphere(35.0, 48, 96),
        "cylinder" => Mesh::cylinder(20.0, 40.0, 96),
        "screw" => screw(5.0, 30.0, 1.5, 0.4),
        _ => return None,
    })
}

/// A shank of radius `r` and half-length `hz` with circumferential grooves of
/// the given pitch and depth (a thread without helix), closed by flat caps.
pub fn screw(r: f64, hz: f64, pitch: f64, depth: f64) -> Mesh {
    let per_pitch = 8.0;
    let rings = ((2.0 * hz / pitch) * per_pitch).ceil() as u32 + 2;
    Mesh::revolve(rings, 64, move |t| {
        let n = f64::from(rings);
        let i = (t * n).round();
        if i == 0.0 {
            return (0.0, -hz);
        }
        if i == n {
            return (0.0, hz);
        }
        let z = -hz + 2.0 * hz * (i - 1.0) / (n - 2.0);
        let phase = (z + hz) / pitch * std::f64::consts::TAU;
        (r - 0.5 * depth * (1.0 - phase.cos()), z)
    })
}

//! The `rank` command: RankGrasps for a mesh, printed as a table.

use std::{fmt::Write as _, path::Path};

use phytac_proto::v1 as pb;

use crate::mesh::Mesh;

/// Builds a RankGrasps request for a mesh with server-side antipodal
/// sampling (no candidates) and the paper's default weights.
pub fn mesh_request(
    mesh: &Mesh,
    sampler: pb::SamplerOptions,
    top_n: Option<u32>,
) -> pb::RankGraspsRequest {
    pb::RankGraspsRequest {
        object: Some(pb::ObjectGeometry {
            shape: Some(pb::object_geometry::Shape::Mesh(pb::TriangleMesh {
                vertices: mesh.packed_vertices(),
                indices: mesh.packed_indices(),
            })),
        }),
        candidates: Vec::new(),
        pad: None,
        weights: None,
        top_n,
        patch: None,
        sampler: Some(sampler),
    }
}

/// The ranked table with every term, one row per candidate, best first.
pub fn format_table(resp: &pb::RankGraspsResponse) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{:>4} {:>5} {:>6} {:>7} {:>7} {:>9} {:>7} {:>8} {:>6} {:>6} {:>6} {:>6} {:>6} {:>8}  centre (mm) / closing axis",
        "rank", "cand", "S", "W_p", "F", "Srough mm", "C_N", "U_C", "Sr~", "CN~", "UC~", "ptsL", "ptsR", "lever mm"
    );
    for (i, r) in resp.ranked.iter().enumerate() {
        let c = r.candidate.unwrap_or_default();
        let v = |v: Option<pb::Vec3>| {
            let v = v.unwrap_or_default();
            format!("({:.1}, {:.1}, {:.1})", v.x, v.y, v.z)
        };
        let pts = |f: &Option<pb::FingerContact>| f.as_ref().map_or(0, |f| f.num_points);
        let _ = writeln!(
            out,
            "{:>4} {:>5} {:>6.3} {:>7} {:>7} {:>9.4} {:>7.4} {:>8.5} {:>6.3} {:>6.3} {:>6.3} {:>6} {:>6} {:>8.2}  {} / {}",
            i + 1,
            r.candidate_index,
            c.score,
            if r.in_contact { format!("{:.4}", r.w_p) } else { "-".into() },
            if r.in_contact { format!("{:.4}", r.f) } else { "-".into() },
            r.s_rough_mm,
            r.c_n,
            r.u_c,
            r.s_rough_norm,
            r.c_n_norm,
            r.u_c_norm,
            pts(&r.left),
            pts(&r.right),
            r.lever_arm_mm,
            v(c.center),
            v(c.closing_axis),
        );
    }
    let _ = writeln!(
        out,
        "{} candidates ranked on {} points ({}); least W_p first.",
        resp.ranked.len(),
        resp.num_points,
        if resp.sampled.is_empty() {
            "caller's candidates".to_string()
        } else {
            format!("{} sampled antipodally by the server", resp.sampled.len())
        }
    );
    out
}

/// Writes each ranked candidate's two contact-depth PNGs into `dir` as
/// `rank<k>_cand<i>_{L,R}.png`. Returns the paths written.
pub fn write_depth_images(
    resp: &pb::RankGraspsResponse,
    dir: &Path,
) -> std::io::Result<Vec<String>> {
    std::fs::create_dir_all(dir)?;
    let mut written = Vec::new();
    for (k, r) in resp.ranked.iter().enumerate() {
        for (side, f) in [("L", &r.left), ("R", &r.right)] {
            if let Some(d) = f.as_ref().and_then(|f| f.depth.as_ref()) {
                let p = dir.join(format!(
                    "rank{}_cand{}_{side}.png",
                    k + 1,
                    r.candidate_index
                ));
                std::fs::write(&p, &d.png)?;
                written.push(p.display().to_string());
            }
        }
    }
    Ok(written)
}

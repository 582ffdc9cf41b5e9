//! RankGrasps: the request in plain geometry types, the ranking, and the
//! answer on the wire. Every check that depends only on the wire shape
//! (packed array lengths, unset messages, defaults for zero values) lives
//! here; domain checks live in the geometry constructors this module calls.

use nalgebra::{Point3, Vector3};
use phytac_proto::v1 as pb;
use tonic::Status;

use phytac_geometry::wire::grasp_to_pb;
use phytac_geometry::{
    grasp::{Grasp, Pad},
    patch::{DepthMap, FingerPatch, PatchParams},
    sampler::SamplerParams,
    surface::SurfaceCloud,
    RankError, RankParams, RankedCandidate, Weights,
};

/// Points sampled from a mesh when the caller sends one: dense enough for a
/// 20 × 35 mm pad on a fist-sized object to hold a few hundred points.
pub const MESH_SAMPLES: usize = 20_000;

/// A RankGrasps request in plain types.
pub struct RankInput {
    /// The surface.
    pub cloud: SurfaceCloud,
    /// Caller's candidates; empty means sample.
    pub candidates: Vec<Grasp>,
    /// Ranking parameters.
    pub params: RankParams,
    /// Sampler parameters, used when `candidates` is empty.
    pub sampler: SamplerParams,
}

fn vec3(v: &Option<pb::Vec3>, field: &str) -> Result<Vector3<f64>, RankError> {
    v.as_ref()
        .map(|v| Vector3::new(v.x, v.y, v.z))
        .ok_or_else(|| RankError::invalid(field, "required"))
}

fn packed_points(values: &[f32], field: &str) -> Result<Vec<Point3<f64>>, RankError> {
    if !values.len().is_multiple_of(3) {
        return Err(RankError::invalid(
            field,
            format!(
                "{} values is not a multiple of 3 (packed xyz)",
                values.len()
            ),
        ));
    }
    Ok(values
        .chunks_exact(3)
        .map(|c| Point3::new(f64::from(c[0]), f64::from(c[1]), f64::from(c[2])))
        .collect())
}

/// Checks and converts a RankGrasps request.
pub fn rank_input(req: &pb::RankGraspsRequest) -> Result<RankInput, RankError> {
    let cloud = match req.object.as_ref().and_then(|o| o.shape.as_ref()) {
        None => return Err(RankError::invalid("object", "required (a cloud or a mesh)")),
        Some(pb::object_geometry::Shape::Cloud(c)) => {
            let points =
                packed_points(&c.positions, "positions").map_err(|e| e.within("object.cloud"))?;
            let normals = if c.normals.is_empty() {
                None
            } else {
                Some(
                    packed_points(&c.normals, "normals")
                        .map_err(|e| e.within("object.cloud"))?
                        .into_iter()
                        .map(|p| p.coords)
                        .collect(),
                )
            };
            SurfaceCloud::new(points, normals).map_err(|e| e.within("object.cloud"))?
        }
        Some(pb::object_geometry::Shape::Mesh(m)) => {
            let vertices =
                packed_points(&m.vertices, "vertices").map_err(|e| e.within("object.mesh"))?;
            if !m.indices.len().is_multiple_of(3) {
                return Err(RankError::invalid(
                    "object.mesh.indices",
                    format!("{} indices is not a multiple of 3", m.indices.len()),
                ));
            }
            let triangles: Vec<[u32; 3]> = m
                .indices
                .chunks_exact(3)
                .map(|c| [c[0], c[1], c[2]])
                .collect();
            SurfaceCloud::sample_mesh(&vertices, &triangles, MESH_SAMPLES, 0)
                .map_err(|e| e.within("object.mesh"))?
        }
    };
    let candidates = req
        .candidates
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let at = format!("candidates[{i}]");
            Grasp::new(
                Point3::from(vec3(&c.center, "center").map_err(|e| e.within(&at))?),
                vec3(&c.closing_axis, "closing_axis").map_err(|e| e.within(&at))?,
                vec3(&c.approach_axis, "approach_axis").map_err(|e| e.within(&at))?,
                c.width_mm,
                c.score,
            )
            .map_err(|e| e.within(&at))
        })
        .collect::<Result<Vec<_>, _>>()?;
    // The wire's convention: an unset or zero side takes its default.
    let pad = match &req.pad {
        None => Pad::default(),
        Some(p) => {
            let d = Pad::default();
            Pad::new(
                or_default(p.width_mm, d.width),
                or_default(p.height_mm, d.height),
            )
            .map_err(|e| e.within("pad"))?
        }
    };
    let weights = match &req.weights {
        None => Weights::default(),
        Some(w) => {
            let d = Weights::default();
            Weights::new(
                w.alpha.unwrap_or(d.alpha),
                w.beta.unwrap_or(d.beta),
                w.gamma.unwrap_or(d.gamma),
                w.delta.unwrap_or(d.delta),
            )
            .map_err(|e| e.within("weights"))?
        }
    };
    let patch = match &req.patch {
        None => PatchParams::default(),
        Some(p) => {
            let d = PatchParams::default();
            PatchParams::new(
                if p.depth_band_mm == 0.0 {
                    d.depth_band
                } else {
                    p.depth_band_mm
                },
                or_default(p.image_width, d.image_width),
                or_default(p.image_height, d.image_height),
                or_default(p.k_neighbors as usize, d.k_neighbors),
            )
            .map_err(|e| e.within("patch"))?
        }
    };
    let sampler = match &req.sampler {
        None => SamplerParams::default(),
        Some(s) => {
            let d = SamplerParams::default();
            SamplerParams::new(
                or_default(s.num_candidates as usize, d.num_candidates),
                if s.friction == 0.0 {
                    d.friction
                } else {
                    s.friction
                },
                if s.max_width_mm == 0.0 {
                    d.max_width
                } else {
                    s.max_width_mm
                },
                s.seed,
            )
            .map_err(|e| e.within("sampler"))?
        }
    };
    if let Some(n) = req.top_n {
        let available = if candidates.is_empty() {
            sampler.num_candidates
        } else {
            candidates.len()
        };
        if n == 0 || n as usize > available {
            return Err(RankError::invalid(
                "top_n",
                format!("must lie in 1..={available} (the candidates), got {n}"),
            ));
        }
    }
    Ok(RankInput {
        cloud,
        candidates,
        params: RankParams {
            pad,
            weights,
            top_n: req.top_n.map(|n| n as usize),
            patch,
        },
        sampler,
    })
}

fn or_default<T: PartialEq + Default>(v: T, d: T) -> T {
    if v == T::default() {
        d
    } else {
        v
    }
}

fn depth_to_pb(d: &DepthMap) -> pb::ContactDepthImage {
    pb::ContactDepthImage {
        width: d.width,
        height: d.height,
        pixel_width_mm: d.pixel_width,
        pixel_height_mm: d.pixel_height,
        gap_mm: d.gap.clone(),
        depth_band_mm: d.depth_band,
        // Encoding into an in-memory Vec cannot fail for a well-formed map;
        // an empty PNG would still leave `gap_mm` intact for the caller.
        png: d.to_rgb().to_png().unwrap_or_default(),
    }
}

fn finger_to_pb(f: &FingerPatch) -> pb::FingerContact {
    let c = f.terms.centroid;
    pb::FingerContact {
        num_points: f.terms.num_points as u32,
        s_rough_mm: f.terms.s_rough,
        c_n: f.terms.c_n,
        u_c: f.terms.u_c,
        centroid_pad: Some(pb::Vec3 {
            x: c.x,
            y: c.y,
            z: c.z,
        }),
        depth: Some(depth_to_pb(&f.depth)),
    }
}

/// A ranked candidate on the wire. Non-contacting candidates carry W_p = F = 0
/// and `in_contact = false` (the wire has no infinity convention).
pub fn ranked_to_pb(r: &RankedCandidate) -> pb::RankedGrasp {
    let finite = |x: f64| if x.is_finite() { x } else { 0.0 };
    pb::RankedGrasp {
        candidate_index: r.index as u32,
        candidate: Some(grasp_to_pb(&r.grasp)),
        w_p: finite(r.w_p),
        f: finite(r.f),
        s_rough_mm: r.raw.s_rough,
        c_n: r.raw.c_n,
        u_c: r.raw.u_c,
        s_rough_norm: r.normalized.s_rough,
        c_n_norm: r.normalized.c_n,
        u_c_norm: r.normalized.u_c,
        left: Some(finger_to_pb(&r.fingers[0])),
        right: Some(finger_to_pb(&r.fingers[1])),
        in_contact: r.in_contact,
        lever_arm_mm: finite(r.lever_arm_mm),
    }
}

/// A ranking input error is the caller's: INVALID_ARGUMENT naming the field.
pub fn invalid_argument(e: RankError) -> Status {
    Status::invalid_argument(e.to_string())
}

/// RankGrasps in plain Rust: validation, sampling when asked, ranking and
/// response building. CPU-bound; call it off the async runtime.
pub fn rank_grasps(req: &pb::RankGraspsRequest) -> Result<pb::RankGraspsResponse, Status> {
    let mut input = rank_input(req).map_err(invalid_argument)?;
    let mut normals_estimated = false;
    let mut sampled = Vec::new();
    let candidates = if input.candidates.is_empty() {
        normals_estimated = input.cloud.ensure_normals(input.params.patch.k_neighbors);
        let normals = input.cloud.normals().unwrap_or_default();
        sampled = phytac_geometry::sampler::sample_antipodal(
            input.cloud.points(),
            normals,
            &input.sampler,
        );
        if sampled.is_empty() {
            return Err(Status::failed_precondition(
                "object: no force-closed antipodal grasp fits the gripper \
                 (try a larger sampler.max_width_mm or sampler.friction)",
            ));
        }
        &sampled
    } else {
        normals_estimated = normals_estimated || input.cloud.normals().is_none();
        &input.candidates
    };
    let mut params = input.params;
    if params.top_n.is_some_and(|n| n > candidates.len()) {
        // The sampler found fewer than asked for: rank what exists.
        params.top_n = Some(candidates.len());
    }
    let ranked =
        phytac_geometry::rank(&input.cloud, candidates, &params).map_err(invalid_argument)?;
    Ok(pb::RankGraspsResponse {
        ranked: ranked.iter().map(ranked_to_pb).collect(),
        sampled: sampled.iter().map(grasp_to_pb).collect(),
        normals_estimated,
        num_points: input.cloud.len() as u32,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request(pad: Option<pb::PadGeometry>) -> pb::RankGraspsRequest {
        pb::RankGraspsRequest {
            object: Some(pb::ObjectGeometry {
                shape: Some(pb::object_geometry::Shape::Cloud(pb::PointCloud {
                    positions: vec![0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0],
                    ..Default::default()
                })),
            }),
            pad,
            ..Default::default()
        }
    }

    /// The proto documents 0 or unset as 20 × 35 mm, side by side; a bad
    /// side is named as itself, whatever the other holds.
    #[test]
    fn unset_or_zero_pad_sides_take_their_defaults_and_errors_name_the_side() {
        let pad = |width_mm, height_mm| {
            rank_input(&request(Some(pb::PadGeometry {
                width_mm,
                height_mm,
            })))
            .map(|i| (i.params.pad.width, i.params.pad.height))
        };
        assert_eq!(pad(0.0, 0.0), Ok((20.0, 35.0)));
        assert_eq!(pad(0.0, 30.0), Ok((20.0, 30.0)));
        assert_eq!(pad(25.0, 0.0), Ok((25.0, 35.0)));
        let unset = rank_input(&request(None)).map(|i| (i.params.pad.width, i.params.pad.height));
        assert_eq!(unset, Ok((20.0, 35.0)));
        let err = pad(0.0, f64::NAN).map_err(|e| e.to_string());
        assert!(
            err.as_ref().is_err_and(|e| e.starts_with("pad.height_mm")),
            "{err:?}"
        );
        let err = pad(-1.0, 35.0).map_err(|e| e.to_string());
        assert!(
            err.as_ref().is_err_and(|e| e.starts_with("pad.width_mm")),
            "{err:?}"
        );
    }
}

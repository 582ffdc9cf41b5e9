//! Translation between `phytac.v1` wire types and the plain Rust types of
//! the ranking. Every check that depends only on the wire shape (packed array
//! lengths, unset messages, defaults for zero values) lives here; domain
//! checks live in the constructors this module calls.

use nalgebra::{Point3, Vector3};
use phytac_models::dataset::MAX_LEVER_ARM_MM;
use phytac_models::phy_ldm::GoalInput;
use phytac_models::RgbImage;
use phytac_proto::v1 as pb;
use tonic::Status;

use crate::sessions::SessionOptions;

use crate::ranking::{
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
    let pad = match &req.pad {
        None => Pad::default(),
        Some(p) => Pad::new(p.width_mm, p.height_mm).map_err(|e| e.within("pad"))?,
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

/// A pose on the wire.
pub fn grasp_to_pb(g: &Grasp) -> pb::GraspCandidate {
    let v = |v: Vector3<f64>| pb::Vec3 {
        x: v.x,
        y: v.y,
        z: v.z,
    };
    pb::GraspCandidate {
        center: Some(v(g.center.coords)),
        closing_axis: Some(v(g.closing.into_inner())),
        approach_axis: Some(v(g.approach.into_inner())),
        width_mm: g.width,
        score: g.score,
    }
}

fn depth_to_pb(d: &DepthMap) -> pb::ContactDepthImage {
    pb::ContactDepthImage {
        width: d.width,
        height: d.height,
        pixel_width_mm: d.pixel_width,
        pixel_height_mm: d.pixel_height,
        gap_mm: d.gap.clone(),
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

// ---------------------------------------------------------------- goal

/// Largest image a caller may send, pixels (a 4K frame; the native sensor
/// is 400 × 700).
pub const MAX_IMAGE_PIXELS: u64 = 4096 * 4096;

/// Decodes a wire image (raw RGB8, PNG or JPEG) and resizes it to
/// `width × height`. Errors name `field`.
pub fn image_from_pb(
    img: Option<&pb::Image>,
    field: &str,
    width: u32,
    height: u32,
) -> Result<RgbImage, Status> {
    let bad = |msg: String| Status::invalid_argument(format!("{field}: {msg}"));
    let decoded = match img.and_then(|i| i.data.as_ref()) {
        None => return Err(bad("required".into())),
        Some(pb::image::Data::Raw(raw)) => {
            if raw.channels != 3 {
                return Err(bad(format!(
                    "raw.channels is {}; only 3 (RGB8) is accepted",
                    raw.channels
                )));
            }
            if raw.width == 0 || raw.height == 0 {
                return Err(bad(format!("raw image is {}×{}", raw.width, raw.height)));
            }
            let pixels = u64::from(raw.width) * u64::from(raw.height);
            if pixels > MAX_IMAGE_PIXELS {
                return Err(bad(format!(
                    "raw image of {}×{} exceeds {MAX_IMAGE_PIXELS} pixels",
                    raw.width, raw.height
                )));
            }
            if raw.data.len() as u64 != pixels * 3 {
                return Err(bad(format!(
                    "raw.data has {} bytes; {}×{} RGB8 needs {}",
                    raw.data.len(),
                    raw.width,
                    raw.height,
                    pixels * 3
                )));
            }
            RgbImage::new(raw.width, raw.height, raw.data.clone())
                .map_err(|e| bad(e.to_string()))?
        }
        Some(pb::image::Data::Encoded(bytes)) => {
            if bytes.is_empty() {
                return Err(bad("encoded image is empty".into()));
            }
            RgbImage::decode(bytes, MAX_IMAGE_PIXELS).map_err(|e| bad(e.to_string()))?
        }
    };
    decoded
        .resize(width, height)
        .map_err(|e| bad(e.to_string()))
}

/// The contact-depth condition of a goal request: `contact_depth`, or
/// `contact_depth_map` (its PNG, else its `gap_mm` rendered as the data set
/// encodes depth).
fn contact_depth(
    req: &pb::PredictTactileGoalRequest,
    width: u32,
    height: u32,
) -> Result<RgbImage, Status> {
    match (&req.contact_depth, &req.contact_depth_map) {
        (Some(_), Some(_)) => Err(Status::invalid_argument(
            "contact_depth and contact_depth_map are both set; send one",
        )),
        (Some(img), None) => image_from_pb(Some(img), "contact_depth", width, height),
        (None, Some(map)) if !map.png.is_empty() => {
            let img = pb::Image {
                data: Some(pb::image::Data::Encoded(map.png.clone())),
            };
            image_from_pb(Some(&img), "contact_depth_map.png", width, height)
        }
        (None, Some(map)) => {
            let n = u64::from(map.width) * u64::from(map.height);
            if n == 0 || n > MAX_IMAGE_PIXELS || map.gap_mm.len() as u64 != n {
                return Err(Status::invalid_argument(format!(
                    "contact_depth_map: {}×{} with {} gap_mm values",
                    map.width,
                    map.height,
                    map.gap_mm.len()
                )));
            }
            if map.gap_mm.iter().any(|g| !g.is_finite()) {
                return Err(Status::invalid_argument(
                    "contact_depth_map.gap_mm: non-finite value",
                ));
            }
            let band = or_default(req.depth_band_mm, 3.0);
            if !(band.is_finite() && band > 0.0) {
                return Err(Status::invalid_argument(format!(
                    "depth_band_mm: {band} (must be finite and > 0)"
                )));
            }
            let depth = DepthMap {
                width: map.width,
                height: map.height,
                pixel_width: map.pixel_width_mm,
                pixel_height: map.pixel_height_mm,
                depth_band: band,
                gap: map.gap_mm.clone(),
            };
            depth
                .to_rgb()
                .resize(width, height)
                .map_err(|e| Status::invalid_argument(format!("contact_depth_map: {e}")))
        }
        (None, None) => Err(Status::invalid_argument(
            "contact_depth: required (or contact_depth_map)",
        )),
    }
}

/// Session options from the wire, defaults for unset fields.
pub fn session_options(
    o: Option<&pb::ServoOptions>,
    field: &str,
) -> Result<SessionOptions, Status> {
    let d = SessionOptions::default();
    let Some(o) = o else { return Ok(d) };
    let positive = |v: Option<f64>, name: &str, default: f64| -> Result<f64, Status> {
        match v {
            None => Ok(default),
            Some(x) if x.is_finite() && x > 0.0 => Ok(x),
            Some(x) => Err(Status::invalid_argument(format!(
                "{field}.{name}: {x} (must be finite and > 0)"
            ))),
        }
    };
    let hold_window = match o.hold_window {
        None => d.hold_window,
        Some(w) if (1..=10_000).contains(&w) => w,
        Some(w) => {
            return Err(Status::invalid_argument(format!(
                "{field}.hold_window: {w} (must be 1..=10000 frames)"
            )))
        }
    };
    Ok(SessionOptions {
        hold_threshold: positive(o.hold_threshold, "hold_threshold", d.hold_threshold)?,
        hold_window,
        max_step_mm: positive(o.max_step_mm, "max_step_mm", d.max_step_mm)?,
        max_closure_mm: positive(o.max_closure_mm, "max_closure_mm", d.max_closure_mm)?,
        max_force_ratio: match o.max_force_ratio {
            None => d.max_force_ratio,
            Some(x) if x.is_finite() && x >= 1.0 => x,
            Some(x) => {
                return Err(Status::invalid_argument(format!(
                    "{field}.max_force_ratio: {x} (must be finite and >= 1)"
                )))
            }
        },
    })
}

/// A checked goal request.
pub struct GoalRequest {
    /// The model's input at model resolution.
    pub input: GoalInput,
    /// DDIM steps.
    pub steps: usize,
    /// Options of the session to open, if one was asked for.
    pub session: Option<SessionOptions>,
}

pub use phytac_models::phy_ldm::{DEFAULT_DDIM_STEPS, DEFAULT_GOAL_SAMPLES};

/// Default of the most draws a request may ask for (`--max-goal-samples`):
/// 16 draws at 20 steps take about 0.55 s on two cores (the median of
/// 100 `servo-eval` goals).
pub const MAX_GOAL_SAMPLES: u32 = 16;

/// What a PredictTactileGoal request may ask for, and its defaults.
#[derive(Debug, Clone, Copy)]
pub struct GoalLimits {
    /// Largest DDIM step count (1..=1000).
    pub max_steps: u32,
    /// DDIM steps of a goal when the request leaves them unset.
    pub default_steps: u32,
    /// Draws averaged into a goal when the request leaves it unset.
    pub default_samples: u32,
    /// Largest number of draws a request may ask for.
    pub max_samples: u32,
}

impl Default for GoalLimits {
    fn default() -> Self {
        Self {
            max_steps: 1000,
            default_steps: DEFAULT_DDIM_STEPS,
            default_samples: DEFAULT_GOAL_SAMPLES,
            max_samples: MAX_GOAL_SAMPLES,
        }
    }
}

/// Checks a PredictTactileGoal request against `limits` and decodes its
/// images to the model's `width × height`. CPU: one image decode and
/// resize each.
pub fn goal_request(
    req: &pb::PredictTactileGoalRequest,
    width: u32,
    height: u32,
    limits: GoalLimits,
) -> Result<GoalRequest, Status> {
    let max_steps = limits.max_steps;
    if !(req.mass_g.is_finite() && req.mass_g > 0.0 && req.mass_g <= 1.0e6) {
        return Err(Status::invalid_argument(format!(
            "mass_g: {} (must be finite, > 0 and at most 1e6 g)",
            req.mass_g
        )));
    }
    let steps = req.ddim_steps.unwrap_or(limits.default_steps);
    if steps == 0 || steps > max_steps {
        return Err(Status::invalid_argument(format!(
            "ddim_steps: {steps} (must be 1..={max_steps}; unset means {})",
            limits.default_steps
        )));
    }
    let samples = req.samples.unwrap_or(limits.default_samples);
    if samples == 0 || samples > limits.max_samples {
        return Err(Status::invalid_argument(format!(
            "samples: {samples} (must be 1..={}; unset means {})",
            limits.max_samples, limits.default_samples
        )));
    }
    if let Some(c) = req.command_mm {
        if !c.is_finite() {
            return Err(Status::invalid_argument(format!(
                "command_mm: {c} (must be finite)"
            )));
        }
    }
    if let Some(r) = req.lever_arm_mm {
        if !(r.is_finite() && (0.0..=MAX_LEVER_ARM_MM).contains(&r)) {
            return Err(Status::invalid_argument(format!(
                "lever_arm_mm: {r} (must be finite and in [0, {MAX_LEVER_ARM_MM}] mm)"
            )));
        }
    }
    if req.texture.len() > 256 {
        return Err(Status::invalid_argument(format!(
            "texture: {} bytes (at most 256)",
            req.texture.len()
        )));
    }
    let first_contact = image_from_pb(req.first_contact.as_ref(), "first_contact", width, height)?;
    let contact_depth = contact_depth(req, width, height)?;
    let session = if req.open_session {
        Some(session_options(
            req.session_options.as_ref(),
            "session_options",
        )?)
    } else {
        if req.session_options.is_some() {
            return Err(Status::invalid_argument(
                "session_options: set without open_session",
            ));
        }
        None
    };
    Ok(GoalRequest {
        input: GoalInput {
            first_contact,
            contact_depth,
            mass_g: req.mass_g as f32,
            texture: req.texture.trim().to_string(),
            command_mm: req.command_mm.map(|c| c as f32),
            lever_arm_mm: req.lever_arm_mm.map(|r| r as f32),
            seed: req.seed,
            samples: samples as usize,
        },
        steps: steps as usize,
        session,
    })
}

/// RGB8 image on the wire.
pub fn raw_image_to_pb(img: &RgbImage) -> pb::RawImage {
    pb::RawImage {
        width: img.width,
        height: img.height,
        channels: 3,
        data: img.data.clone(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use pb::image::Data;

    fn grey(width: u32, height: u32) -> Option<pb::Image> {
        Some(pb::Image {
            data: Some(Data::Raw(pb::RawImage {
                width,
                height,
                channels: 3,
                data: vec![100; (width * height * 3) as usize],
            })),
        })
    }

    fn request(ddim_steps: Option<u32>, samples: Option<u32>) -> pb::PredictTactileGoalRequest {
        pb::PredictTactileGoalRequest {
            first_contact: grey(40, 70),
            contact_depth: grey(40, 70),
            mass_g: 20.0,
            ddim_steps,
            samples,
            ..Default::default()
        }
    }

    /// A request that leaves steps and draws unset gets the operator's
    /// defaults, not the library's; one that sets them keeps its own, and
    /// the limits bound both.
    #[test]
    fn unset_steps_and_draws_take_the_configured_defaults() {
        let limits = GoalLimits {
            max_steps: 50,
            default_steps: 7,
            default_samples: 3,
            max_samples: 5,
        };
        let unset = goal_request(&request(None, None), 32, 56, limits).expect("valid");
        assert_eq!((unset.steps, unset.input.samples), (7, 3));
        let set = goal_request(&request(Some(20), Some(5)), 32, 56, limits).expect("valid");
        assert_eq!((set.steps, set.input.samples), (20, 5));
        for (steps, samples, field) in [
            (Some(51), None, "ddim_steps"),
            (Some(0), None, "ddim_steps"),
            (None, Some(6), "samples"),
        ] {
            let err = goal_request(&request(steps, samples), 32, 56, limits)
                .err()
                .expect("refused");
            assert_eq!(err.code(), tonic::Code::InvalidArgument);
            assert!(err.message().starts_with(field), "{}", err.message());
        }
    }
}

//! PredictTactileGoal: the request checked and decoded into the model's
//! inputs ([`goal_request`]), and the goal batcher that runs concurrent
//! requests as one U-Net batch ([`batcher`]).

pub mod batcher;

pub use batcher::{BatchConfig, GoalBatcher, GoalError};

use phytac_geometry::{patch::DepthMap, DEFAULT_DEPTH_BAND_MM};
use phytac_image::RgbImage;
use phytac_models::phy_ldm::{check_goal_scalars, GoalInput, ModelError};
use phytac_proto::v1 as pb;
use tonic::Status;

use crate::images::ImageLimits;
use crate::servo::{wire::session_options, SessionOptions};

/// The contact-depth condition of a goal request: `contact_depth`, or
/// `contact_depth_map` (its PNG, else its `gap_mm` rendered as the data set
/// encodes depth).
fn contact_depth(
    req: &pb::PredictTactileGoalRequest,
    width: u32,
    height: u32,
    images: &ImageLimits,
) -> Result<RgbImage, Status> {
    match (&req.contact_depth, &req.contact_depth_map) {
        (Some(_), Some(_)) => Err(Status::invalid_argument(
            "contact_depth and contact_depth_map are both set; send one",
        )),
        (Some(img), None) => images.decode(Some(img), "contact_depth", width, height),
        (None, Some(map)) if !map.png.is_empty() => {
            let img = pb::Image {
                data: Some(pb::image::Data::Encoded(map.png.clone())),
            };
            images.decode(Some(&img), "contact_depth_map.png", width, height)
        }
        (None, Some(map)) => {
            let n = u64::from(map.width) * u64::from(map.height);
            if n == 0 || n > images.max_pixels() || map.gap_mm.len() as u64 != n {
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
            let band = [map.depth_band_mm, req.depth_band_mm]
                .into_iter()
                .find(|&b| b != 0.0)
                .unwrap_or(DEFAULT_DEPTH_BAND_MM);
            if !(band.is_finite() && band > 0.0) {
                return Err(Status::invalid_argument(format!(
                    "depth_band_mm: {band} (must be finite and > 0; the map's own band wins over the request's)"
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

/// Longest texture label a request may carry, bytes.
pub const MAX_TEXTURE_BYTES: usize = 256;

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
/// each draw adds one U-Net row to every step, so this bounds what one
/// request costs (docs/benchmarks.md has the times).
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
    images: &ImageLimits,
) -> Result<GoalRequest, Status> {
    let max_steps = limits.max_steps;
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
    // In the model's own f32 arithmetic, before any image is decoded: a
    // value that passes as an f64 and breaks as an f32 must fail here, on
    // its own, not inside a batch with other callers' requests.
    let (mass_g, command_mm, lever_arm_mm) = (
        req.mass_g as f32,
        req.command_mm.map(|c| c as f32),
        req.lever_arm_mm.map(|r| r as f32),
    );
    check_goal_scalars(mass_g, command_mm, lever_arm_mm).map_err(|e| match e {
        ModelError::Input(message) => Status::invalid_argument(message),
        other => Status::invalid_argument(other.to_string()),
    })?;
    if req.texture.len() > MAX_TEXTURE_BYTES {
        return Err(Status::invalid_argument(format!(
            "texture: {} bytes (at most {MAX_TEXTURE_BYTES})",
            req.texture.len()
        )));
    }
    let first_contact =
        images.decode(req.first_contact.as_ref(), "first_contact", width, height)?;
    let contact_depth = contact_depth(req, width, height, images)?;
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
    let input = GoalInput {
        first_contact,
        contact_depth,
        mass_g,
        texture: req.texture.trim().to_string(),
        command_mm,
        lever_arm_mm,
        seed: req.seed,
        samples: samples as usize,
    };
    Ok(GoalRequest {
        input,
        steps: steps as usize,
        session,
    })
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

    /// A gap map renders over its own depth band; the request's band
    /// applies only to a map that carries none, and 3 mm to neither.
    #[test]
    fn a_depth_map_renders_over_its_own_band() {
        let render = |map_band: f64, request_band: f64| {
            let req = pb::PredictTactileGoalRequest {
                first_contact: grey(1, 1),
                contact_depth_map: Some(pb::ContactDepthImage {
                    width: 1,
                    height: 1,
                    pixel_width_mm: 0.25,
                    pixel_height_mm: 0.25,
                    gap_mm: vec![3.0],
                    depth_band_mm: map_band,
                    ..Default::default()
                }),
                depth_band_mm: request_band,
                mass_g: 20.0,
                ..Default::default()
            };
            let checked = goal_request(&req, 1, 1, GoalLimits::default(), &ImageLimits::default())
                .expect("valid");
            checked.input.contact_depth.data
        };
        // 3 mm of gap is the middle of a 6 mm band and the top of a 3 mm one.
        let middle = phytac_image::viridis(0.5).to_vec();
        let top = phytac_image::viridis(1.0).to_vec();
        assert_eq!(render(6.0, 3.0), middle, "the map's band wins");
        assert_eq!(
            render(0.0, 6.0),
            middle,
            "no band on the map: the request's"
        );
        assert_eq!(render(0.0, 0.0), top, "neither: 3 mm");
        assert_ne!(middle, top);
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
        let unset = goal_request(
            &request(None, None),
            32,
            56,
            limits,
            &ImageLimits::default(),
        )
        .expect("valid");
        assert_eq!((unset.steps, unset.input.samples), (7, 3));
        let set = goal_request(
            &request(Some(20), Some(5)),
            32,
            56,
            limits,
            &ImageLimits::default(),
        )
        .expect("valid");
        assert_eq!((set.steps, set.input.samples), (20, 5));
        for (steps, samples, field) in [
            (Some(51), None, "ddim_steps"),
            (Some(0), None, "ddim_steps"),
            (None, Some(6), "samples"),
        ] {
            let err = goal_request(
                &request(steps, samples),
                32,
                56,
                limits,
                &ImageLimits::default(),
            )
            .err()
            .expect("refused");
            assert_eq!(err.code(), tonic::Code::InvalidArgument);
            assert!(err.message().starts_with(field), "{}", err.message());
        }
    }
}

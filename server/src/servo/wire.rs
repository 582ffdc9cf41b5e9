//! Servo options on the wire: the safety bounds and hold logic a session
//! runs with, unset fields taking their defaults.

use phytac_proto::v1 as pb;
use tonic::Status;

use super::SessionOptions;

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

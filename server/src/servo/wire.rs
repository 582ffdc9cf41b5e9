//! Servo options on the wire: the safety bounds and hold logic a session
//! runs with, unset fields taking their defaults.

use phytac_proto::v1 as pb;
use tonic::Status;

use super::slip::{LiftPolicy, SlipConfig};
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
    let max_force_ratio = match o.max_force_ratio {
        None => d.max_force_ratio,
        Some(x) if x.is_finite() && x >= 1.0 => x,
        Some(x) => {
            return Err(Status::invalid_argument(format!(
                "{field}.max_force_ratio: {x} (must be finite and >= 1)"
            )))
        }
    };
    let lift_policy = match pb::LiftPolicy::try_from(o.lift_policy) {
        Ok(pb::LiftPolicy::Unspecified | pb::LiftPolicy::SlipAware) => LiftPolicy::SlipAware,
        Ok(pb::LiftPolicy::Blind) => LiftPolicy::Blind,
        Err(_) => {
            return Err(Status::invalid_argument(format!(
                "{field}.lift_policy: unknown value {} (SLIP_AWARE 1, BLIND 2)",
                o.lift_policy
            )))
        }
    };
    let max_lift_force_ratio = match o.max_lift_force_ratio {
        None => d.max_lift_force_ratio.max(max_force_ratio),
        Some(x) if x.is_finite() && x >= max_force_ratio => x,
        Some(x) => {
            return Err(Status::invalid_argument(format!(
                "{field}.max_lift_force_ratio: {x} (must be finite and >= max_force_ratio {max_force_ratio})"
            )))
        }
    };
    let slip_default = SlipConfig::default();
    let tighten_ratio = match o.tighten_ratio {
        None => slip_default.tighten_ratio,
        Some(x) if x.is_finite() && x > 0.0 && x <= 1.0 => x,
        Some(x) => {
            return Err(Status::invalid_argument(format!(
                "{field}.tighten_ratio: {x} (must be in (0, 1])"
            )))
        }
    };
    let share = |v: Option<f64>, name: &str, default: f64| match v {
        None => Ok(default),
        Some(x) if x.is_finite() && (0.0..=1.0).contains(&x) => Ok(x),
        Some(x) => Err(Status::invalid_argument(format!(
            "{field}.{name}: {x} (must be in [0, 1])"
        ))),
    };
    let lift_margin = share(o.lift_margin, "lift_margin", slip_default.lift_margin)?;
    let lift_margin_kept = share(
        o.lift_margin_kept,
        "lift_margin_kept",
        slip_default.lift_margin_kept,
    )?;
    let max_tightenings = match o.max_tightenings {
        None => slip_default.max_tightenings,
        Some(n) if n <= 20 => n,
        Some(n) => {
            return Err(Status::invalid_argument(format!(
                "{field}.max_tightenings: {n} (must be 0..=20)"
            )))
        }
    };
    let pad_mm = match &o.pad {
        None => slip_default.pad_mm,
        Some(p) => {
            let side = |v: f64, name: &str| {
                if v.is_finite() && v > 0.0 && v <= 500.0 {
                    Ok(v)
                } else {
                    Err(Status::invalid_argument(format!(
                        "{field}.pad.{name}: {v} (must be in (0, 500] mm)"
                    )))
                }
            };
            (
                side(p.width_mm, "width_mm")?,
                side(p.height_mm, "height_mm")?,
            )
        }
    };
    let max_force_n = match o.max_force_n {
        None => None,
        Some(x) if x.is_finite() && x > 0.0 => Some(x),
        Some(x) => {
            return Err(Status::invalid_argument(format!(
                "{field}.max_force_n: {x} (must be finite and > 0 N)"
            )))
        }
    };
    Ok(SessionOptions {
        hold_threshold: positive(o.hold_threshold, "hold_threshold", d.hold_threshold)?,
        hold_window,
        max_step_mm: positive(o.max_step_mm, "max_step_mm", d.max_step_mm)?,
        max_closure_mm: positive(o.max_closure_mm, "max_closure_mm", d.max_closure_mm)?,
        max_force_ratio,
        lift_policy,
        max_lift_force_ratio,
        slip: SlipConfig {
            tighten_ratio,
            max_tightenings,
            lift_margin,
            lift_margin_kept,
            pad_mm,
            ..slip_default
        },
        max_force_n,
    })
}

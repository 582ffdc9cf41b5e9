//! The gel's stiffness, and the force of the real labels, through the
//! simulated Screw1.
//!
//! Images and a position log alone cannot fix a stiffness: a rigid screw
//! indents the gel by the closure whatever the gel's modulus. One frame of
//! a real trial has a known force: its end, where the screw slips as the
//! gripper opens, is held at F_slip (at rest). The fit gives the real gel's
//! advance there; the modulus at which the simulated Screw1 reaches the
//! same advance at F_slip is the one the real trial implies. With it, the
//! advance of the real best frame reads as a force.

use nalgebra::Vector3;

use super::CalibrationError;
use crate::sim::{
    contact::GraspContact, grasp_physics::slip_force, objects::library, sensor::SensorParams,
    trial::Scene,
};

/// The simulated Screw1 held across its axis at 45° to the pad (as the
/// real sample's trial 1 lies), with gel modulus `modulus` (MPa) and
/// thread pitch `pitch_mm`: its contact and its slip force at rest, N.
/// Costs one scene build and contact (about 0.1 s).
pub fn screw_contact(
    modulus: f64,
    pitch_mm: f64,
    sensor: &SensorParams,
) -> Result<(GraspContact, f64), CalibrationError> {
    let mut spec = library()
        .into_iter()
        .find(|o| o.name == "Screw1")
        .ok_or_else(|| CalibrationError::Data("Screw1 missing from the library".into()))?;
    if let crate::sim::objects::Geometry::Procedural {
        relief: crate::sim::objects::Relief::Thread { pitch, .. },
        ..
    } = &mut spec.geometry
    {
        *pitch = pitch_mm;
    }
    let scene = Scene::new(spec).map_err(|e| CalibrationError::Data(e.to_string()))?;
    let sensor = SensorParams {
        gel_modulus: modulus,
        ..*sensor
    };
    let closing = Vector3::new(1.0, 0.0, 0.0);
    let approach = Vector3::new(0.0, 1.0, -1.0).normalize();
    let grasp = scene
        .open_grasp(scene.spec.center_of_mass, closing, approach)
        .ok_or_else(|| CalibrationError::Data("no grasp of Screw1".into()))?;
    let contact = scene.contact(&grasp, &sensor);
    let load = scene.load(&grasp, scene.spec.friction);
    let (_, f_slip) = slip_force(&contact, &load, 0.0, 15.0)
        .ok_or_else(|| CalibrationError::Data("no stable grasp of Screw1".into()))?;
    Ok((contact, f_slip))
}

/// The deepest gel indentation on the left pad at grip force `force`, mm.
pub fn advance_at_force(contact: &GraspContact, force: f64) -> f64 {
    let b = contact.balance(contact.closure_for_force(force));
    contact.left.peak_gel_indentation(b.delta_left)
}

/// The grip force at which the left pad's deepest indentation is
/// `advance_mm`, N: bisection over the closure (the indentation grows
/// with it).
pub fn force_at_advance(contact: &GraspContact, advance_mm: f64) -> f64 {
    let (mut lo, mut hi) = (0.0f64, 20.0f64);
    for _ in 0..50 {
        let mid = 0.5 * (lo + hi);
        let b = contact.balance(mid);
        if contact.left.peak_gel_indentation(b.delta_left) < advance_mm {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    contact.balance(0.5 * (lo + hi)).force
}

/// The gel modulus (MPa) at which the simulated Screw1's deepest
/// indentation at F_slip equals `advance_mm`: bisection in log-modulus
/// over [0.002, 2] MPa (the advance falls as the gel stiffens). About 24
/// contact builds.
pub fn implied_modulus(
    advance_mm: f64,
    pitch_mm: f64,
    sensor: &SensorParams,
) -> Result<f64, CalibrationError> {
    let (mut lo, mut hi) = (0.002f64.ln(), 2.0f64.ln());
    for _ in 0..24 {
        let mid = 0.5 * (lo + hi);
        let (contact, f_slip) = screw_contact(mid.exp(), pitch_mm, sensor)?;
        if advance_at_force(&contact, f_slip) > advance_mm {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Ok((0.5 * (lo + hi)).exp())
}

//! The calibrated sensor as the simulator uses it: the fit's values, the
//! shipped file, and the per-trial randomisation over the fit's spread.

use rand::Rng;
use serde::{Deserialize, Serialize};

use super::{
    screw::{PadPose, ThreadGeometry},
    CalibrationError, GelFit,
};
use crate::sim::sensor::{OpticalResponse, SensorParams, Shading};

/// The calibration the simulator ships (`--sensor calibrated`), written by
/// `phytac-client fit-sensor` from trial 1 of the real sample.
/// (Empty until the first fit is shipped.)
const SHIPPED: &str = include_str!("sensor_calibration.json");

/// One pad's fitted optics.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PadCalibration {
    /// "L" or "R" (the simulator's finger 0 and 1).
    pub side: String,
    /// The fitted response.
    pub response: OpticalResponse,
    /// Where the screw lay on this pad in the fitted trial.
    pub pose: PadPose,
    /// RMS error of the fit on this pad, levels.
    pub rms_levels: f64,
}

/// The spread of the fit over its converged restarts: one standard
/// deviation of each value.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Default)]
pub struct CalibrationSpread {
    /// Restarts within 10 % of the best cost (those the spread is over).
    pub restarts: usize,
    /// Thread pitch, mm.
    pub pitch_mm: f64,
    /// Crest share.
    pub crest_fraction: f64,
    /// Radius, mm.
    pub radius_mm: f64,
    /// Depth, mm.
    pub depth_mm: f64,
    /// Gel spread scale.
    pub spread_scale: f64,
    /// Closure gain κ.
    pub closure_gain: f64,
    /// The optics' overall gain, relative (sd of each pad's coefficient
    /// norm over its mean).
    pub optics_gain: f64,
}

/// A fitted sensor.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct SensorCalibration {
    /// What it was fitted to.
    pub fitted_on: String,
    /// The fit's resolution, W × H.
    pub resolution: [u32; 2],
    /// The screw's thread as measured.
    pub thread: ThreadGeometry,
    /// The gel.
    pub gel: GelFit,
    /// The gel's Young's modulus implied by the fitted trial's slip frame,
    /// MPa ([`super::stiffness`]); `None` keeps the sensor's default.
    #[serde(default)]
    pub gel_modulus_mpa: Option<f64>,
    /// Per pad.
    pub pads: Vec<PadCalibration>,
    /// The real frames' grey offset, levels (R, G, B).
    pub background: [f64; 3],
    /// The real background's spread less its noise, levels.
    pub residual_sigma: f64,
    /// The real frames' per-pixel noise, levels.
    pub noise_sigma: f64,
    /// The fit's spread over restarts.
    pub spread: CalibrationSpread,
}

impl SensorCalibration {
    /// The shipped calibration.
    pub fn shipped() -> Result<Self, CalibrationError> {
        serde_json::from_str(SHIPPED).map_err(|e| CalibrationError::File(e.to_string()))
    }

    /// The pad calibrated as `side`, else the first.
    pub fn pad(&self, side: &str) -> Option<&PadCalibration> {
        self.pads
            .iter()
            .find(|p| p.side == side)
            .or_else(|| self.pads.first())
    }

    /// `base` (resolution, pad size) with this calibration's gel, optics
    /// for `side`, background and noise.
    pub fn sensor(&self, side: &str, base: &SensorParams) -> SensorParams {
        let shading = self
            .pad(side)
            .map_or(base.shading, |p| Shading::Response(p.response));
        SensorParams {
            shading,
            gel_modulus: self.gel_modulus_mpa.unwrap_or(base.gel_modulus),
            background: self.background,
            residual_sigma: self.residual_sigma,
            noise_sigma: self.noise_sigma,
            ..self.gel.apply(base)
        }
    }

    /// [`SensorCalibration::sensor`] with its gel spread and the optics'
    /// overall gain drawn from the fit's spread (Gaussian, one sd, clamped
    /// to ±2 sd; one gain for all channels, since the spread is of the
    /// response's norm, not of its colours): domain randomisation, so that
    /// a model trained on it does not learn one gel.
    pub fn randomised(&self, side: &str, base: &SensorParams, rng: &mut impl Rng) -> SensorParams {
        let mut normal = || {
            // Irwin–Hall of four uniforms: unit variance, bounded.
            let s: f64 = (0..4).map(|_| rng.random::<f64>()).sum();
            ((s - 2.0) * 3f64.sqrt()).clamp(-2.0, 2.0)
        };
        let gel = GelFit {
            spread_scale: (self.gel.spread_scale + normal() * self.spread.spread_scale).max(0.2),
            ..self.gel
        };
        let mut sensor = SensorCalibration {
            gel,
            ..self.clone()
        }
        .sensor(side, base);
        let gain = (1.0 + normal() * self.spread.optics_gain).max(0.1);
        if let Shading::Response(r) = &mut sensor.shading {
            for v in r.coefficients.iter_mut().flatten() {
                *v *= gain;
            }
        }
        sensor
    }
}

impl SensorCalibration {
    /// Gives the library's Screw1 (the real sample's object) the thread
    /// pitch measured by the fit; nothing else changes. Only the pitch:
    /// the fit fixes it to a few percent, while the crest radius, depth
    /// and crest share trade off against the closure gain and the optics'
    /// gain (docs/simulator.md).
    pub fn apply_to(&self, objects: &mut [crate::sim::objects::ObjectSpec]) {
        use crate::sim::objects::{Geometry, Relief};
        for o in objects.iter_mut().filter(|o| o.name == "Screw1") {
            if let Geometry::Procedural {
                relief: Relief::Thread { pitch, .. },
                ..
            } = &mut o.geometry
            {
                *pitch = self.thread.pitch_mm;
            }
        }
    }
}

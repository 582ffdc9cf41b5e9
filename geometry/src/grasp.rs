//! Parallel-jaw grasp poses and the pad frame of each finger.

use nalgebra::{Point3, Unit, Vector3};

use super::RankError;

/// Largest |cos| between closing and approach axes still taken as orthogonal
/// (0.57°): planners emit rotation matrices in float32, whose columns are
/// orthogonal to about 1e-6; anything worse is a caller's bug.
pub const ORTHOGONALITY_TOLERANCE: f64 = 0.01;

/// A grasp pose (see `GraspCandidate` in the proto for the conventions).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Grasp {
    /// Grasp centre, mm.
    pub center: Point3<f64>,
    /// Unit closing axis, from the left finger to the right one.
    pub closing: Unit<Vector3<f64>>,
    /// Unit approach axis, exactly orthogonal to `closing`.
    pub approach: Unit<Vector3<f64>>,
    /// Finger opening, mm.
    pub width: f64,
    /// Planner score S ∈ [0, 1].
    pub score: f64,
}

impl Grasp {
    /// Checks a pose: finite centre, non-zero axes orthogonal within
    /// [`ORTHOGONALITY_TOLERANCE`], positive finite width, score in [0, 1].
    /// The approach axis is re-orthogonalised exactly against the closing
    /// axis (Gram-Schmidt).
    pub fn new(
        center: Point3<f64>,
        closing: Vector3<f64>,
        approach: Vector3<f64>,
        width: f64,
        score: f64,
    ) -> Result<Self, RankError> {
        if !center.coords.iter().all(|c| c.is_finite()) {
            return Err(RankError::invalid(
                "center",
                "coordinate is NaN or infinite",
            ));
        }
        let closing = unit_axis(closing, "closing_axis")?;
        let approach = unit_axis(approach, "approach_axis")?;
        let cos = closing.dot(&approach);
        if cos.abs() > ORTHOGONALITY_TOLERANCE {
            return Err(RankError::invalid(
                "approach_axis",
                format!(
                    "not orthogonal to closing_axis (cos = {cos:.4}, tolerance {ORTHOGONALITY_TOLERANCE})"
                ),
            ));
        }
        let approach = Unit::new_normalize(approach.into_inner() - closing.into_inner() * cos);
        if !(width.is_finite() && width > 0.0) {
            return Err(RankError::invalid(
                "width_mm",
                format!("must be > 0, got {width}"),
            ));
        }
        if !(score.is_finite() && (0.0..=1.0).contains(&score)) {
            return Err(RankError::invalid(
                "score",
                format!("must lie in [0, 1], got {score}"),
            ));
        }
        Ok(Self {
            center,
            closing,
            approach,
            width,
            score,
        })
    }

    /// The pad frame of one finger.
    pub fn finger_frame(&self, finger: Finger) -> FingerFrame {
        let a = self.closing.into_inner();
        let b = self.approach.into_inner();
        let (sign, offset) = match finger {
            Finger::Left => (1.0, -0.5 * self.width),
            Finger::Right => (-1.0, 0.5 * self.width),
        };
        let z = a * sign;
        FingerFrame {
            origin: self.center + a * offset,
            x: b.cross(&z),
            y: b,
            z,
        }
    }

    /// Lever arm, mm, of gravity's torque on `com` about the line through
    /// the grasp centre along the closing axis, gravity along −z of the
    /// frame the pose is given in: the torque the patches' friction moment
    /// must resist (the simulator's rotational condition, docs/simulator.md) is M·g times it, so
    /// the slip force grows with it. For a horizontal axis it is the
    /// horizontal offset of `com` across the axis; it shrinks with the
    /// axis' tilt as cos(tilt) and is 0 for a vertical one. O(1).
    pub fn gravity_lever_arm(&self, com: &Point3<f64>) -> f64 {
        gravity_lever_arm(com, &self.center, &self.closing)
    }
}

fn unit_axis(v: Vector3<f64>, field: &str) -> Result<Unit<Vector3<f64>>, RankError> {
    let len = v.norm();
    if !len.is_finite() {
        return Err(RankError::invalid(field, "component is NaN or infinite"));
    }
    if len < 1e-9 {
        return Err(RankError::invalid(field, "zero-length axis"));
    }
    Ok(Unit::new_unchecked(v / len))
}

/// One of the two fingers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Finger {
    /// At `center − width/2 · closing`, closing along +closing.
    Left,
    /// At `center + width/2 · closing`, closing along −closing.
    Right,
}

/// A finger's pad frame: origin at the pad centre at the open pose, z along
/// the finger's closing direction (into the object), y along the approach
/// axis (towards the fingertip), x = y × z.
#[derive(Debug, Clone, Copy)]
pub struct FingerFrame {
    /// Pad centre at the open pose.
    pub origin: Point3<f64>,
    /// Across the pad.
    pub x: Vector3<f64>,
    /// Along the pad, towards the fingertip.
    pub y: Vector3<f64>,
    /// Closing direction of this finger.
    pub z: Vector3<f64>,
}

impl FingerFrame {
    /// A point in pad coordinates. O(1).
    pub fn to_pad(&self, p: &Point3<f64>) -> Point3<f64> {
        let d = p - self.origin;
        Point3::new(d.dot(&self.x), d.dot(&self.y), d.dot(&self.z))
    }

    /// A direction in pad coordinates. O(1).
    pub fn dir_to_pad(&self, v: &Vector3<f64>) -> Vector3<f64> {
        Vector3::new(v.dot(&self.x), v.dot(&self.y), v.dot(&self.z))
    }
}

/// The sensing pad: a `width × height` mm window (paper Eq. 1).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pad {
    /// w, across the finger, mm.
    pub width: f64,
    /// h, along the finger, mm.
    pub height: f64,
}

impl Default for Pad {
    /// 20 × 35 mm: the 4:7 aspect of the sensor's 400 × 700 image at a
    /// 0.05 mm pixel, the size class of GelSight-type fingertips (TACTO's gel
    /// is 20 × 30 mm).
    fn default() -> Self {
        Self {
            width: 20.0,
            height: 35.0,
        }
    }
}

impl Pad {
    /// Checks both sides are finite and > 0 (and at most 500 mm).
    pub fn new(width: f64, height: f64) -> Result<Self, RankError> {
        for (v, name) in [(width, "width_mm"), (height, "height_mm")] {
            if !(v.is_finite() && v > 0.0 && v <= 500.0) {
                return Err(RankError::invalid(
                    name,
                    format!("must lie in (0, 500] mm, got {v}"),
                ));
            }
        }
        Ok(Self { width, height })
    }
}

/// The lever arm of [`Grasp::gravity_lever_arm`] for a centre and a closing
/// axis of any non-zero length: |(com − center)·(ẑ × â)| for the unit axis
/// â, since gravity's torque about the axis is (r × (−M·g·ẑ))·â =
/// M·g·r·(ẑ × â). 0 for a zero axis. O(1).
pub fn gravity_lever_arm(com: &Point3<f64>, center: &Point3<f64>, closing: &Vector3<f64>) -> f64 {
    let len = closing.norm();
    if len == 0.0 || !len.is_finite() {
        return 0.0;
    }
    (com - center).dot(&Vector3::z().cross(closing)).abs() / len
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finger_frames_are_right_handed_and_face_each_other() {
        let g = Grasp::new(
            Point3::new(1.0, 2.0, 3.0),
            Vector3::new(0.0, 2.0, 0.0),
            Vector3::new(0.0, 0.0, -1.0),
            40.0,
            0.5,
        )
        .expect("valid grasp");
        for f in [Finger::Left, Finger::Right] {
            let fr = g.finger_frame(f);
            assert!((fr.x.cross(&fr.y) - fr.z).norm() < 1e-12);
            // The grasp centre lies width/2 ahead of each pad.
            let c = fr.to_pad(&g.center);
            assert!((c - Point3::new(0.0, 0.0, 20.0)).norm() < 1e-12);
        }
        let l = g.finger_frame(Finger::Left);
        let r = g.finger_frame(Finger::Right);
        assert!((l.z + r.z).norm() < 1e-12);
    }

    #[test]
    fn bad_axes_are_rejected_by_name() {
        let c = Point3::origin();
        let err = Grasp::new(c, Vector3::zeros(), Vector3::z(), 1.0, 0.5).unwrap_err();
        assert!(err.to_string().contains("closing_axis"), "{err}");
        let err = Grasp::new(c, Vector3::x(), Vector3::new(1.0, 1.0, 0.0), 1.0, 0.5).unwrap_err();
        assert!(err.to_string().contains("approach_axis"), "{err}");
        let err = Grasp::new(c, Vector3::x(), Vector3::y(), 0.0, 0.5).unwrap_err();
        assert!(err.to_string().contains("width_mm"), "{err}");
        let err = Grasp::new(c, Vector3::x(), Vector3::y(), 1.0, f64::NAN).unwrap_err();
        assert!(err.to_string().contains("score"), "{err}");
    }
}

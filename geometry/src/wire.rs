//! Poses on the wire (`phytac.v1`), for the service's answers and for
//! clients that send a planner's or the simulator's candidates. Only with
//! the `wire` feature.

use nalgebra::Vector3;
use phytac_proto::v1 as pb;

use crate::grasp::Grasp;

/// A vector on the wire.
pub fn vec3_to_pb(v: Vector3<f64>) -> pb::Vec3 {
    pb::Vec3 {
        x: v.x,
        y: v.y,
        z: v.z,
    }
}

/// A pose on the wire, as RankGrasps takes and returns candidates.
pub fn grasp_to_pb(g: &Grasp) -> pb::GraspCandidate {
    pb::GraspCandidate {
        center: Some(vec3_to_pb(g.center.coords)),
        closing_axis: Some(vec3_to_pb(g.closing.into_inner())),
        approach_axis: Some(vec3_to_pb(g.approach.into_inner())),
        width_mm: g.width,
        score: g.score,
    }
}

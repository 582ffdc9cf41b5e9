//! The simulated parallel gripper with GelSight-style pads.
//!
//! There is no public full Phy-Tac data set, so this simulator is what
//! every learned and closed-loop result of phytac stands on. Every force,
//! slip and imprint follows from the physics stated in the module docs:
//! [`objects`] (geometry and material), [`sensor`] (gel optics),
//! [`contact`] (pressure and force), [`grasp_physics`] (stability, slip
//! force, outcomes), [`lift`] (shear, slip and drop through the lift), [`trial`] (gripper and protocol), [`dataset`] (the
//! on-disk format shared with real data).

pub mod contact;
pub mod dataset;
pub mod grasp_physics;
pub mod lift;
pub mod objects;
pub mod sensor;
pub mod trial;

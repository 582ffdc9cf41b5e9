//! The phytac client side: meshes, built-in shapes, an in-process server for
//! one-command use, and the RankGrasps command.
//!
//! The simulated gripper, dataset generation and the demo grow here; the
//! binary `phytac-client` only parses arguments and calls this library.

pub mod commands;
pub mod inproc;
pub mod mesh;
pub mod rank;
pub mod shapes;
pub mod sim;

pub use mesh::{Mesh, MeshError};

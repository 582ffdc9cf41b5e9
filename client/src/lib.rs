//! The phytac client side: the simulated gripper and tactile sensor
//! ([`sim`]), data-set generation, the closed-loop Phy-Tac grasp
//! ([`episode`]) with its demo and evaluation ([`demo`]), the grasp
//! experiment against the baselines ([`experiment`]), meshes, built-in
//! shapes, and an in-process server for one-command use.
//!
//! The binary `phytac-client` only parses arguments and calls this library.

pub mod calibrate;
pub mod commands;
pub mod demo;
pub mod episode;
pub mod experiment;
pub mod inproc;
pub mod load;
pub mod mesh;
pub mod rank;
pub mod shapes;
pub mod sim;

pub use mesh::{Mesh, MeshError};

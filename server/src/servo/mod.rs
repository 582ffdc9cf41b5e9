//! Numerics of the latent-space LQR servo (DESIGN §8): the Riccati solver
//! and gain ([`lqr`]), and online identification of the error dynamics by
//! recursive least squares ([`rls`]), the per-session law ([`controller`])
//! and the state a session keeps between frames ([`state`]).

pub mod controller;
pub mod lqr;
pub mod rls;
pub mod state;

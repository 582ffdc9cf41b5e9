//! Numerics of the latent-space LQR servo (DESIGN §8): the Riccati solver
//! and gain ([`lqr`]), and online identification of the error dynamics by
//! recursive least squares ([`rls`]).

pub mod controller;
pub mod lqr;
pub mod rls;

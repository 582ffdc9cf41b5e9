//! The service over real gRPC on loopback, end to end: one test binary
//! with a module per part of the API, so that the tonic client and server
//! stacks are compiled and linked once for all of them instead of once a
//! file (each file as its own binary cost about a minute of build).

mod common;
mod contract;
mod goal;
mod metrics;
mod rank;
mod security;
mod servo;

//! The service over real gRPC on loopback, end to end: one test binary
//! with a module per part of the API, so that the tonic client and server
//! stacks are compiled and linked once for all of them instead of once a
//! file (docs/benchmarks.md, "Build and CI time", has what that saves).

mod common;
mod contract;
mod goal;
mod metrics;
mod rank;
mod security;
mod servo;

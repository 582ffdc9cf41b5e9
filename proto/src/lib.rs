//! Wire types and gRPC stubs of the phytac service, generated from
//! `proto/phytac/v1/phytac.proto` at build time (protox: no system protoc).
//!
//! The `.proto` file is the reference for every field: units, frames, image
//! encodings and the status codes each RPC returns.

#![allow(clippy::all, missing_docs)]

/// `phytac.v1`: the service and its messages.
pub mod v1 {
    tonic::include_proto!("phytac.v1");
}

/// Encoded `FileDescriptorSet` of the phytac protos, for server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("phytac_descriptor");

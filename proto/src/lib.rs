//! The `facestream.v1` wire types, the tonic client and server stubs, and the encoded
//! file descriptor set that the server's reflection service publishes.
//!
//! Only the transports (`server::api`) and the client use this crate: everything below
//! the transports works on plain Rust types.

#[allow(clippy::all, missing_docs)]
pub mod v1 {
    tonic::include_proto!("facestream.v1");
}

/// Encoded `FileDescriptorSet` of `facestream.v1`, for `tonic-reflection`.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/facestream_descriptor.bin"));

//! Transports, kept thin: decode the wire, call [`crate::session::drive`], encode what
//! comes back, map errors. Only this module knows protobuf, tonic and axum, and
//! `lib.rs`, which builds the tonic and axum servers from its services.
//!
//! - [`grpc`]: `facestream.v1.FaceAnimation` (Animate, ListModels), health, reflection;
//! - [`ws`]: the same session over WebSocket at `GET /v1/animate` (PROTOCOL.md);
//! - [`http`]: the axum router: `/v1/animate`, `/healthz`, `/readyz`, `/v1/models`, `/metrics`;
//! - [`a2f`]: NVIDIA Audio2Face-3D's `ProcessAudioStream`, on the gRPC listener and on
//!   `--a2f-addr`;
//! - [`demo`]: the demo page at `/` (`server/demo/`, compiled in);
//! - [`convert`]: protobuf <-> session types, and the error mappings;
//! - [`listen`]: every listener's accept loop, connection limits and TLS, below tonic
//!   and hyper;
//! - [`conns`]: each connection's open streams, counted below tonic and hyper: idle
//!   connections are closed, and the longest idle makes room when the cap is reached.

pub mod a2f;
pub mod conns;
pub mod convert;
pub mod demo;
pub mod grpc;
pub mod http;
pub mod listen;
pub mod ws;

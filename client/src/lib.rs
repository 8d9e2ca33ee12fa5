//! The facestream client library: open a session over gRPC or WebSocket, stream PCM in
//! chunks (paced in real time or as fast as possible), and collect what comes back with
//! the timing needed to measure latency; plus the load and capacity drivers built on it.
//!
//! - [`conn`]: one connection, either transport, as two channels (audio out, events in);
//! - [`session`]: one session run to its end, with send and receive times;
//! - [`report`]: latency histograms and the load report;
//! - [`load`], [`capacity`]: many real-time sessions, and the search for how many fit;
//! - [`livelink`]: frames as Live Link Face UDP datagrams, for Unreal;
//! - [`audio`]: WAV/raw input and the generated speech-like signal;
//! - [`tls`]: the roots `grpcs://` and `wss://` targets are verified against.

pub mod audio;
pub mod capacity;
pub mod conn;
pub mod livelink;
pub mod load;
pub mod report;
pub mod session;
pub mod tls;

pub use conn::Target;

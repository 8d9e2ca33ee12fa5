//! One client's session and the transport-agnostic driver that runs it.
//!
//! A transport decodes its wire messages into [`ClientMessage`]s, hands the stream of
//! them to [`drive`], and encodes the [`ServerMessage`]s it gets back. Everything between
//! (validation, the audio clock, resampling, columns, the engine round trip, smoothing,
//! quaternions, frame counting, end-of-audio flushing) happens here, once, so the same
//! audio gives the same frames on every transport.
//!
//! Frame `t` is made as soon as it is certain to exist and its window's audio is in:
//! the input has passed `t / fps` (frames are owed for `ceil(D * fps)`) and the 44.1 kHz
//! signal reaches the window's end. No frame waits for later audio than that.
//!
//! The files, one job each:
//!
//! - [`messages`]: [`ClientMessage`], [`ServerMessage`] and what they carry;
//! - [`validate`]: a [`SessionConfig`] checked into the session's settings;
//! - [`state`]: [`Session`], the signal-side state of one session;
//! - [`snapshot`]: the snapshot body of a session's state, written and read;
//! - [`pose`]: rotation parameters to quaternions and head angles;
//! - [`driver`]: [`drive`], the loop both transports run;
//! - [`parked`]: sessions kept for a resume by token, and taking them back;
//! - [`service`]: [`Service`], what every session and transport shares (models, the
//!   engine handle, limits, admission, the parked table, the drain).

mod driver;
mod messages;
mod parked;
mod pose;
pub mod service;
mod snapshot;
mod state;
#[cfg(test)]
mod tests;
mod validate;

pub use crate::rig::{ControlRequest, Rig};
pub use driver::{drive, Outbound};
pub use messages::*;
pub use parked::ParkedSession;
pub use pose::{head_angles, quaternion};
pub use service::{Limits, Readiness, Service};
pub use state::Session;
pub use validate::{
    FPS_RANGE, MAX_CHANNELS, MAX_LABEL_BYTES, MAX_MODEL_NAME_BYTES, MAX_SMOOTHING,
    MIN_SNAPSHOT_INTERVAL_MS,
};

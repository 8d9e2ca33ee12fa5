//! The session's messages in and out, as the transports decode and encode them: no
//! wire format here, only what each message means.

use std::sync::Arc;
use std::time::Instant;

use bytes::Bytes;

use crate::dsp::pcm::Encoding;
use crate::metrics as m;
use crate::rig::{ControlRequest, Rig};

/// Which transport a session arrived on: a metric label.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transport {
    Grpc,
    WebSocket,
    /// The offline `animate` command.
    File,
    /// The Audio2Face-3D-compatible gRPC endpoint.
    A2f,
}

impl Transport {
    /// Whether its clients can resume a session (tokens and snapshots are in the
    /// facestream API only).
    pub fn resumes(self) -> bool {
        matches!(self, Transport::Grpc | Transport::WebSocket)
    }

    pub fn label(self) -> &'static str {
        match self {
            Transport::Grpc => "grpc",
            Transport::WebSocket => "websocket",
            Transport::File => "file",
            Transport::A2f => "a2f",
        }
    }
}

/// A session's configuration as the client sent it (0 and "" mean "default").
#[derive(Debug, Clone, Default)]
pub struct SessionConfig {
    pub sample_rate: u32,
    pub encoding: Option<Encoding>,
    pub channels: u32,
    pub fps: f64,
    pub model: String,
    pub rig: Rig,
    pub smoothing: f32,
    /// Per-channel strength, offset and clamping of the output rig's weights.
    pub output: ControlRequest,
    pub client_label: String,
    /// Continue an earlier session instead of starting one.
    pub resume: Option<Resume>,
    /// Send a snapshot every this many milliseconds of frames (0: only at a drain), so
    /// that the client can go on from the last one if this server dies.
    pub snapshot_interval_ms: u32,
}

/// What a config continues: a session whose connection dropped (by its token, on the
/// replica that issued it) or a drained session (by its snapshot, on any replica).
#[derive(Debug, Clone)]
pub enum ResumeFrom {
    Token(String),
    Snapshot(Bytes),
}

/// A config's request to continue a session.
#[derive(Debug, Clone)]
pub struct Resume {
    pub from: ResumeFrom,
    /// The first frame the client still needs.
    pub from_frame: u64,
}

/// A change of a live session's output: frames made after it use it.
#[derive(Debug, Clone, Default)]
pub struct OutputUpdate {
    /// Replaces the session's controls as a whole when present.
    pub output: Option<ControlRequest>,
    /// Replaces the smoothing factor when present.
    pub smoothing: Option<f32>,
}

#[derive(Debug, Clone)]
pub enum ClientMessage {
    Config(SessionConfig),
    Audio(Bytes),
    Update(OutputUpdate),
    End,
}

#[derive(Debug, Clone)]
pub struct SessionStarted {
    pub session_id: String,
    pub model: String,
    pub channels: Arc<[String]>,
    pub fps: f64,
    pub look_ahead_ms: f64,
    pub resampler_delay_ms: f64,
    pub sample_rate: u32,
    /// Continues this session after a dropped connection; empty when it cannot resume.
    pub resume_token: String,
    /// Whether this stream continues an earlier one.
    pub resumed: bool,
    /// The first frame index this stream sends.
    pub next_frame: u64,
    /// Sample frames of audio the session already holds: the client sends from there.
    pub audio_samples: u64,
}

/// A drained session's sealed state, sent before `ended` (see [`crate::resume`]).
#[derive(Debug, Clone)]
pub struct StateSnapshot {
    pub data: Bytes,
    pub next_frame: u64,
    pub audio_samples: u64,
}

#[derive(Debug, Clone)]
pub struct FrameOut {
    pub index: u64,
    pub timestamp: f64,
    /// Unit quaternion (w, x, y, z), w >= 0.
    pub rotation: [f64; 4],
    /// The same rotation as yaw, pitch, roll in radians ([`head_angles`]).
    pub head_angles: [f64; 3],
    pub weights: Vec<f32>,
    /// When the audio that completed this frame arrived: the start of its latency.
    pub audio_arrived: Instant,
    /// The serving model's name, for the latency histogram's label.
    pub model: Arc<str>,
}

impl FrameOut {
    /// Seconds from the audio's arrival to now; transports call it as the frame leaves,
    /// and it records the latency histogram.
    pub fn finish_latency(&self, transport: Transport) -> f64 {
        let latency = self.audio_arrived.elapsed().as_secs_f64();
        ::metrics::histogram!(m::FRAME_LATENCY_SECONDS, "transport" => transport.label(), "model" => self.model.to_string())
            .record(latency);
        latency
    }
}

#[derive(Debug, Clone)]
pub struct SessionEnded {
    pub frames: u64,
    pub audio_seconds: f64,
    pub reason: EndReason,
}

/// Why a session ended with its frames all sent (`SessionEnded.reason`). All but
/// `Completed` are followed by an error for the transport to report.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EndReason {
    /// The client ended its audio: `end`, or a half-close / close frame.
    Completed,
    /// The server is shutting down.
    Draining,
    /// No audio for the idle timeout.
    Idle,
    /// The session reached `--max-session-secs`.
    MaxDuration,
}

impl EndReason {
    /// The WebSocket protocol's name for it.
    pub fn name(self) -> &'static str {
        match self {
            EndReason::Completed => "completed",
            EndReason::Draining => "draining",
            EndReason::Idle => "idle",
            EndReason::MaxDuration => "max_duration",
        }
    }
}

#[derive(Debug, Clone)]
pub enum ServerMessage {
    Started(SessionStarted),
    Frame(FrameOut),
    Snapshot(StateSnapshot),
    Ended(SessionEnded),
}

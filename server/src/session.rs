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

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::{Duration, Instant};

use bytes::Bytes;
use futures::{Stream, StreamExt};
use tokio::sync::{mpsc, OwnedSemaphorePermit};

use crate::dsp::{
    self, clock,
    pcm::{Encoding, PcmDecoder},
    resample::{Resampler, ResamplerBank},
    stft::ColumnStream,
    BINS, WINDOW_COLUMNS,
};
use crate::engine::Step;
use crate::error::{Error, ErrorKind};
use crate::metrics as m;
use crate::model::Model;
use crate::resume::{self, Reader, SnapshotError, Writer};
pub use crate::rig::{ControlRequest, Rig};
use crate::rig::{OutputControls, RigMap};
use crate::service::Service;

/// Highest smoothing factor: above it the face lags the voice visibly.
pub const MAX_SMOOTHING: f32 = 0.95;
/// Frame rates a session may ask for.
pub const FPS_RANGE: std::ops::RangeInclusive<f64> = resume::MIN_FPS as f64..=120.0;
/// Shortest `snapshot_interval_ms` taken: each snapshot costs a seal and its bytes.
pub const MIN_SNAPSHOT_INTERVAL_MS: u32 = 500;
/// Most interleaved channels accepted.
pub const MAX_CHANNELS: u32 = 8;
/// Longest client label kept for logs.
pub const MAX_LABEL_BYTES: usize = 128;
/// Longest model name a config may give.
pub const MAX_MODEL_NAME_BYTES: usize = 128;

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

/// How [`stream_frames`] ended a session whose frames are all sent: the reason, and the
/// error that follows `ended` for every reason but completion.
struct Ending {
    /// What `ended` says.
    reason: EndReason,
    /// What follows `ended`: none after a completed session.
    error: Option<Error>,
    /// Whether a snapshot goes before `ended` (a drain of a session that can resume
    /// elsewhere: its last frames are left to the resumed session, not padded).
    snapshot: bool,
}

#[derive(Debug, Clone)]
pub enum ServerMessage {
    Started(SessionStarted),
    Frame(FrameOut),
    Snapshot(StateSnapshot),
    Ended(SessionEnded),
}

/// Validated settings of a session.
#[derive(Debug, Clone)]
struct Settings {
    sample_rate: u32,
    encoding: Encoding,
    channels: u16,
    fps: f64,
    model: usize,
    smoothing: f32,
    rig: Rig,
    controls: OutputControls,
    label: String,
}

fn check_smoothing(value: f32, field: &str) -> Result<f32, Error> {
    if !(0.0..=MAX_SMOOTHING).contains(&value) {
        return Err(Error::invalid(format!(
            "{field} {value} is out of range: 0 to {MAX_SMOOTHING}"
        )));
    }
    Ok(value)
}

/// Output channel names of `rig` on `model`, or why the model does not serve it.
fn rig_channels(model: &Model, rig: Rig) -> Result<Arc<[String]>, Error> {
    model.rig_channels(rig).map(|(c, _)| c).ok_or_else(|| {
        Error::invalid(format!(
            "config.rig {}: model {:?} has no map to it; it serves {}",
            rig.name(),
            model.name,
            model
                .rigs()
                .iter()
                .map(|r| r.name())
                .collect::<Vec<_>>()
                .join(", ")
        ))
    })
}

fn validate(service: &Service, c: SessionConfig) -> Result<Settings, Error> {
    if c.sample_rate == 0 {
        return Err(Error::invalid(
            "config.sample_rate is required (Hz, 8000 to 96000)",
        ));
    }
    if !(dsp::resample::MIN_RATE..=dsp::resample::MAX_RATE).contains(&c.sample_rate) {
        return Err(Error::invalid(format!(
            "config.sample_rate {} Hz is out of range: facestream takes {} to {} Hz",
            c.sample_rate,
            dsp::resample::MIN_RATE,
            dsp::resample::MAX_RATE
        )));
    }
    let encoding = c
        .encoding
        .ok_or_else(|| Error::invalid("config.encoding is required: pcm_s16le or pcm_f32le"))?;
    let channels = if c.channels == 0 { 1 } else { c.channels };
    if channels > MAX_CHANNELS {
        return Err(Error::invalid(format!(
            "config.channels {channels} is out of range: 1 to {MAX_CHANNELS}"
        )));
    }
    let fps = if c.fps == 0.0 { 30.0 } else { c.fps };
    if !FPS_RANGE.contains(&fps) {
        // An f64 can print as 300 digits; far out of range, the exponent says enough.
        let shown = if fps.abs() < 1e6 {
            fps.to_string()
        } else {
            format!("{fps:e}")
        };
        return Err(Error::invalid(format!(
            "config.fps {shown} is out of range: {} to {}",
            FPS_RANGE.start(),
            FPS_RANGE.end()
        )));
    }
    let smoothing = check_smoothing(c.smoothing, "config.smoothing")?;
    if c.model.len() > MAX_MODEL_NAME_BYTES {
        return Err(Error::invalid(format!(
            "config.model is longer than {MAX_MODEL_NAME_BYTES} bytes"
        )));
    }
    if c.client_label.len() > MAX_LABEL_BYTES {
        return Err(Error::invalid(format!(
            "config.client_label is longer than {MAX_LABEL_BYTES} bytes"
        )));
    }
    let model = service.find_model(&c.model)?;
    let outputs = rig_channels(&service.models()[model], c.rig)?;
    let controls =
        OutputControls::new(&c.output, &outputs, "config.output").map_err(Error::invalid)?;
    Ok(Settings {
        sample_rate: c.sample_rate,
        encoding,
        channels: channels as u16,
        fps,
        model,
        smoothing,
        rig: c.rig,
        controls,
        label: c.client_label,
    })
}

/// Counts the session in `facestream_active_sessions` while it lives and holds its
/// place under the session limit; both are given back on drop, however the session ends.
struct Admission {
    _permit: OwnedSemaphorePermit,
    transport: &'static str,
    model: String,
}

impl Admission {
    fn new(permit: OwnedSemaphorePermit, transport: Transport, model: &str) -> Self {
        ::metrics::gauge!(m::ACTIVE_SESSIONS, "transport" => transport.label(), "model" => model.to_owned()).increment(1.0);
        Self {
            _permit: permit,
            transport: transport.label(),
            model: model.to_owned(),
        }
    }
}

impl Drop for Admission {
    fn drop(&mut self) {
        ::metrics::gauge!(m::ACTIVE_SESSIONS, "transport" => self.transport, "model" => self.model.clone()).decrement(1.0);
    }
}

/// Decoded input and resampled output of one chunk. Per thread rather than per session:
/// a chunk goes through them without yielding, and a session between chunks keeps only
/// its own state.
#[derive(Default)]
struct Scratch {
    mono: Vec<f32>,
    resampled: Vec<f32>,
}

thread_local! {
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::default();
}

/// The signal-side state of one session: everything but the engine round trip.
pub struct Session {
    settings: Settings,
    model: Arc<Model>,
    model_name: Arc<str>,
    decoder: PcmDecoder,
    resampler: Resampler,
    columns: ColumnStream,
    /// The engine step, present between frames (it travels to the engine and back).
    /// Made at the first frame, so that an idle session holds no ring.
    step: Option<Step>,
    next_frame: u64,
    /// 44.1 kHz samples emitted by the resampler so far.
    resampled: u64,
    /// Smoothed rotation parameters and weights of the previous frame.
    smooth_rotation: [f32; 3],
    smooth_weights: Vec<f32>,
    /// The retarget to the session's rig; `None` sends the model's own channels.
    retarget: Option<Arc<RigMap>>,
    /// The output rig's channel names, in frame order.
    output_channels: Arc<[String]>,
    ended: bool,
    /// The last frames made, at most `replay` of them: what a resume by token sends
    /// again, since frames in flight when a connection fails are lost with it.
    recent: VecDeque<FrameOut>,
    replay: usize,
    /// Audio already counted in `facestream_audio_seconds_total` (a resumed session
    /// counts each second once).
    audio_reported: f64,
    /// When the session began (Unix ms), on whatever connection and replica: it travels
    /// with a parked session and in its snapshot, so `--max-session-secs` bounds the
    /// session's whole life, not each connection's.
    born_unix_ms: u64,
}

impl std::fmt::Debug for Session {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Session")
            .field("next_frame", &self.next_frame)
            .finish()
    }
}

impl Session {
    fn new(
        settings: Settings,
        model: Arc<Model>,
        resamplers: &ResamplerBank,
    ) -> Result<Self, Error> {
        let resampler = resamplers
            .resampler(settings.sample_rate)
            .map_err(|e| Error::invalid(e.to_string()))?;
        let retarget = match settings.rig {
            Rig::FaceWarehouse46 => None,
            Rig::Arkit52 => model.arkit52.clone(),
        };
        let output_channels = rig_channels(&model, settings.rig)?;
        Ok(Self {
            retarget,
            output_channels,
            decoder: PcmDecoder::new(settings.encoding, settings.channels),
            resampler,
            // Columns up to 0 are silence, which the step's ring supplies.
            columns: ColumnStream::new(Arc::clone(&model.stft), 1),
            step: None,
            next_frame: 0,
            resampled: 0,
            smooth_rotation: [0.0; 3],
            smooth_weights: vec![0.0; model.expression_channels()],
            settings,
            model_name: model.name.as_str().into(),
            model,
            ended: false,
            recent: VecDeque::new(),
            replay: 0,
            audio_reported: 0.0,
            born_unix_ms: resume::unix_ms(),
        })
    }

    /// How long the session has lived, over all its connections.
    fn age(&self) -> std::time::Duration {
        std::time::Duration::from_millis(resume::unix_ms().saturating_sub(self.born_unix_ms))
    }

    /// Keeps the last `frames` frames for a resume by token to send again.
    fn keep_recent(&mut self, frames: usize) {
        self.replay = frames;
        self.recent.truncate(frames);
    }

    /// Whether the session can continue on another connection: not ended, and its
    /// resampler's state can be saved (not the sinc path).
    pub fn resumable(&self) -> bool {
        !self.ended && self.resampler.state().is_some()
    }

    /// The session's state as a snapshot body (PROTOCOL.md, "State snapshot"); `None`
    /// when it cannot resume.
    fn snapshot_body(&self, id: &str, tenant: &str) -> Option<Vec<u8>> {
        let r = self.resampler.state()?;
        if self.ended {
            return None;
        }
        let s = &self.settings;
        let mut w = Writer::default();
        w.u64(resume::unix_ms());
        w.u64(self.born_unix_ms);
        w.str(id);
        w.str(tenant);
        w.str(&self.model.name);
        w.bytes32(&self.model.fingerprint);
        w.u32(s.sample_rate);
        w.u8(match s.encoding {
            Encoding::S16le => 1,
            Encoding::F32le => 2,
        });
        w.u16(s.channels);
        w.f64(s.fps);
        w.u8(match s.rig {
            Rig::FaceWarehouse46 => 1,
            Rig::Arkit52 => 2,
        });
        w.f32(s.smoothing);
        let (multipliers, offsets, clamp) = s.controls.parts();
        w.f32s(multipliers);
        w.f32s(offsets);
        w.u8(clamp as u8);
        w.str(&s.label);
        w.u64(self.next_frame);
        w.u64(self.resampled);
        w.u64(r.input_samples);
        w.u32(r.skip as u32);
        w.f32s(&r.pending);
        w.f32s(&r.last_chunk);
        let (base, next, signal) = self.columns.parts();
        w.i64(base);
        w.i64(next);
        w.f32s(signal);
        match &self.step {
            None => w.u8(0),
            Some(step) => {
                w.u8(1);
                let (data, head, len, seen) = step.ring.parts();
                w.u32(head as u32);
                w.u32(len as u32);
                w.u64(seen as u64);
                w.f32s(data);
                w.f32s(&step.state);
            }
        }
        for v in self.smooth_rotation {
            w.f32(v);
        }
        w.f32s(&self.smooth_weights);
        Some(w.0)
    }

    /// The session a snapshot body holds, checked against this server's models; with its
    /// id and tenant.
    fn from_snapshot(
        service: &Service,
        body: &[u8],
    ) -> Result<(Self, String, String), SnapshotError> {
        let bad = |m: String| SnapshotError::Mismatch(m);
        let mut r = Reader::new(body);
        resume::check_age(r.u64()?, service.parked().window())?;
        let born_unix_ms = r.u64()?;
        let id = r.str()?;
        let tenant = r.str()?;
        let model_name = r.str()?;
        let fingerprint = r.bytes32()?;
        let index = service
            .models()
            .iter()
            .position(|m| m.name == model_name)
            .ok_or_else(|| {
                bad(format!(
                    "it was made by model {:?}, which this server does not serve",
                    crate::error::truncate(&model_name)
                ))
            })?;
        let model = Arc::clone(&service.models()[index]);
        if model.fingerprint != fingerprint {
            return Err(bad(format!(
                "it was made by another build of model {model_name:?} (its graphs or manifest differ here)"
            )));
        }
        let sample_rate = r.u32()?;
        let encoding = match r.u8()? {
            1 => Encoding::S16le,
            2 => Encoding::F32le,
            e => return Err(bad(format!("unknown encoding {e}"))),
        };
        let channels = r.u16()?;
        let fps = r.f64()?;
        let rig = match r.u8()? {
            1 => Rig::FaceWarehouse46,
            2 => Rig::Arkit52,
            g => return Err(bad(format!("unknown rig {g}"))),
        };
        let smoothing = r.f32()?;
        if !(dsp::resample::MIN_RATE..=dsp::resample::MAX_RATE).contains(&sample_rate)
            || !(1..=MAX_CHANNELS as u16).contains(&channels)
            || !FPS_RANGE.contains(&fps)
            || !(0.0..=MAX_SMOOTHING).contains(&smoothing)
        {
            return Err(bad("its settings are out of range".into()));
        }
        let outputs = rig_channels(&model, rig).map_err(|e| bad(e.message))?;
        let (multipliers, offsets) = (r.f32s()?, r.f32s()?);
        let clamp = r.u8()? != 0;
        let controls =
            OutputControls::from_parts(outputs.len(), multipliers, offsets, clamp).map_err(bad)?;
        let label = r.str()?;
        let settings = Settings {
            sample_rate,
            encoding,
            channels,
            fps,
            model: index,
            smoothing,
            rig,
            controls,
            label,
        };
        let mut session = Session::new(settings, Arc::clone(&model), service.resamplers())
            .map_err(|e| bad(e.message))?;
        session.born_unix_ms = born_unix_ms;
        session.next_frame = r.u64()?;
        session.resampled = r.u64()?;
        let state = dsp::resample::ResamplerState {
            input_samples: r.u64()?,
            skip: r.u32()? as usize,
            pending: r.f32s()?,
            last_chunk: r.f32s()?,
        };
        session.resampler = service
            .resamplers()
            .restore(sample_rate, state)
            .map_err(bad)?;
        let (base, next) = (r.i64()?, r.i64()?);
        session.columns = ColumnStream::from_parts(Arc::clone(&model.stft), base, next, r.f32s()?)
            .map_err(bad)?;
        session.step = match r.u8()? {
            0 => None,
            1 => {
                let (head, len, seen) = (r.u32()? as usize, r.u32()? as usize, r.u64()? as usize);
                let mut step = Step::new(index, &model, fps);
                step.ring = crate::engine::ColumnRing::from_parts(
                    model.layout.column_width(),
                    fps,
                    r.f32s()?,
                    head,
                    len,
                    seen,
                )
                .map_err(bad)?;
                step.state = r.f32s()?;
                if step.state.len() != model.state_size {
                    return Err(bad(format!(
                        "its recurrent state has {} values; model {model_name:?} has {}",
                        step.state.len(),
                        model.state_size
                    )));
                }
                Some(step)
            }
            _ => return Err(SnapshotError::Truncated),
        };
        for v in &mut session.smooth_rotation {
            *v = r.f32()?;
        }
        session.smooth_weights = r.f32s()?;
        r.finish()?;
        let owed = session.owed();
        if session.smooth_weights.len() != model.expression_channels()
            || session.next_frame > owed
            || (session.step.is_none() != (session.next_frame == 0))
            || session.resampled > session.resampler.output_target()
        {
            return Err(bad("its counts do not agree with each other".into()));
        }
        Ok((session, id, tenant))
    }

    /// Audio in; nothing is kept from a chunk that fails. It waits, decoded, at its own
    /// rate until a frame needs it ([`Self::begin_frame`]).
    pub fn feed(&mut self, pcm: &[u8]) -> Result<(), Error> {
        SCRATCH.with_borrow_mut(|Scratch { mono, .. }| {
            mono.clear();
            self.decoder
                .decode(pcm, mono)
                .map_err(|e| Error::invalid(e.to_string()))?;
            self.resampler.defer(mono);
            Ok(())
        })
    }

    /// Resamples at least `want` samples of the audio waiting (what the next window
    /// lacks) and hands them to the column STFT; the rest waits at the input rate.
    fn pull_audio(&mut self, want: u64) {
        SCRATCH.with_borrow_mut(|Scratch { resampled, .. }| {
            resampled.clear();
            self.resampler.drain_at_least(want, resampled);
            self.resampled += resampled.len() as u64;
            self.columns.push(resampled);
        });
    }

    /// End of audio: flush the resampler and pad silence to the last owed frame's window
    /// (look-ahead included: past the audio, the model sees silence).
    pub fn end(&mut self) {
        self.ended = true;
        SCRATCH.with_borrow_mut(|Scratch { resampled, .. }| {
            resampled.clear();
            self.resampler.finish(self.resampled, resampled);
            self.resampled += resampled.len() as u64;
            self.columns.push(resampled);
        });
        let owed = self.owed();
        if owed > 0 {
            let need = clock::window_end(owed - 1, self.settings.fps, self.look_ahead());
            let have = self.columns.available();
            if need > have {
                self.columns.push(&vec![0.0; (need - have) as usize]);
            }
        }
    }

    /// The model's look-ahead in 44.1 kHz samples: every window ends this far past its
    /// frame's time, so every frame waits for this much more audio.
    fn look_ahead(&self) -> u64 {
        self.model.manifest.look_ahead_samples
    }

    /// Frames owed for the audio received so far.
    pub fn owed(&self) -> u64 {
        clock::frame_count(
            self.resampler.input_samples(),
            self.settings.sample_rate,
            self.settings.fps,
        )
    }

    /// Whether the next frame can be made now.
    pub fn frame_ready(&self) -> bool {
        self.next_frame < self.owed()
            && clock::window_end(self.next_frame, self.settings.fps, self.look_ahead())
                <= self.columns.available() + self.resampler.ready()
    }

    /// Takes the step for the next frame, with the new columns its window needs, written
    /// into `columns` (an empty buffer from
    /// [`EngineHandle::column_buffer`](crate::engine::EngineHandle::column_buffer)).
    pub fn begin_frame(&mut self, columns: Vec<f32>) -> Step {
        let mut step = self.step.take().unwrap_or_else(|| {
            assert_eq!(
                self.next_frame, 0,
                bug!("a frame is begun only after the last one finished")
            );
            Step::new(self.settings.model, &self.model, self.settings.fps)
        });
        #[cfg(feature = "fault-injection")]
        {
            step.panic_in_worker = self.settings.label == "fault:panic-in-inference";
        }
        let end = clock::window_end(self.next_frame, self.settings.fps, self.look_ahead());
        self.pull_audio(end.saturating_sub(self.columns.available()));
        let last = clock::newest_column(self.next_frame, self.settings.fps, self.look_ahead());
        let keep_from = last - WINDOW_COLUMNS as i64 + 1;
        debug_assert!(columns.is_empty());
        step.new_columns = columns;
        if last >= self.columns.next_column() {
            self.columns
                .take_columns(last, keep_from, &mut step.new_columns);
        }
        debug_assert!(step.new_columns.len() <= WINDOW_COLUMNS * BINS);
        step
    }

    /// The output rig's channel names, in the order of each frame's weights.
    pub fn output_channels(&self) -> &Arc<[String]> {
        &self.output_channels
    }

    /// Applies an update to the frames made from now on; on error nothing changes.
    pub fn update(&mut self, update: &OutputUpdate) -> Result<(), Error> {
        let smoothing = update
            .smoothing
            .map(|s| check_smoothing(s, "update.smoothing"))
            .transpose()?;
        if let Some(request) = &update.output {
            self.settings.controls =
                OutputControls::new(request, &self.output_channels, "update.output")
                    .map_err(Error::invalid)?;
        }
        if let Some(s) = smoothing {
            self.settings.smoothing = s;
        }
        Ok(())
    }

    /// Takes the step back from the engine and turns its outputs into the frame.
    pub fn finish_frame(&mut self, step: Step, audio_arrived: Instant) -> FrameOut {
        let a = self.settings.smoothing;
        if a > 0.0 && self.next_frame > 0 {
            for (s, x) in self.smooth_rotation.iter_mut().zip(step.rotation) {
                *s = a * *s + (1.0 - a) * x;
            }
            for (s, x) in self.smooth_weights.iter_mut().zip(&step.expression) {
                *s = a * *s + (1.0 - a) * x;
            }
        } else {
            self.smooth_rotation = step.rotation;
            self.smooth_weights.copy_from_slice(&step.expression);
        }
        let mut weights = match &self.retarget {
            Some(map) => {
                let mut out = Vec::with_capacity(map.channels.len());
                map.apply(&self.smooth_weights, &mut out);
                out
            }
            None => self.smooth_weights.clone(),
        };
        self.settings.controls.apply(&mut weights);
        let rotation = quaternion(self.smooth_rotation);
        let frame = FrameOut {
            index: self.next_frame,
            timestamp: self.next_frame as f64 / self.settings.fps,
            rotation,
            head_angles: head_angles(rotation),
            weights,
            audio_arrived,
            model: Arc::clone(&self.model_name),
        };
        self.next_frame += 1;
        self.step = Some(step);
        if self.replay > 0 {
            self.keep(&frame);
        }
        frame
    }

    /// Keeps a copy of `frame` among the recent ones, in the oldest one's buffers once
    /// they are all in use: no allocation per frame.
    fn keep(&mut self, frame: &FrameOut) {
        let oldest = (self.recent.len() == self.replay)
            .then(|| self.recent.pop_front())
            .flatten();
        let kept = match oldest {
            Some(mut old) => {
                old.index = frame.index;
                old.timestamp = frame.timestamp;
                old.rotation = frame.rotation;
                old.head_angles = frame.head_angles;
                old.weights.clone_from(&frame.weights);
                old.audio_arrived = frame.audio_arrived;
                old
            }
            None => frame.clone(),
        };
        self.recent.push_back(kept);
    }

    pub fn frames_made(&self) -> u64 {
        self.next_frame
    }

    pub fn audio_seconds(&self) -> f64 {
        self.resampler.input_samples() as f64 / f64::from(self.settings.sample_rate)
    }
}

/// The rotation's 3 free parameters (the vector part) to a unit quaternion (w, x, y, z)
/// with w >= 0. A vector part longer than 1 (tanh allows up to sqrt 3) is normalised:
/// it is then a half-turn.
pub fn quaternion(v: [f32; 3]) -> [f64; 4] {
    let [x, y, z] = v.map(f64::from);
    let n2 = x * x + y * y + z * z;
    let (w, x, y, z) = if n2 > 1.0 {
        let n = n2.sqrt();
        (0.0, x / n, y / n, z / n)
    } else {
        ((1.0 - n2).sqrt(), x, y, z)
    };
    let norm = (w * w + x * x + y * y + z * z).sqrt();
    [w / norm, x / norm, y / norm, z / norm]
}

/// A unit quaternion (w, x, y, z) as head angles (yaw, pitch, roll) in radians: the
/// rotation is `Ry(yaw) · Rx(pitch) · Rz(roll)` about the quaternion's axes: x across the
/// head (a nod is pitch), y up (a turn is yaw), z forward (a tilt is roll). Pitch lies in
/// [-π/2, π/2]; for small rotations each angle is twice the matching vector component.
pub fn head_angles(q: [f64; 4]) -> [f64; 3] {
    let [w, x, y, z] = q;
    let pitch = (2.0 * (w * x - y * z)).clamp(-1.0, 1.0).asin();
    let yaw = (2.0 * (x * z + w * y)).atan2(1.0 - 2.0 * (x * x + y * y));
    let roll = (2.0 * (x * y + w * z)).atan2(1.0 - 2.0 * (x * x + z * z));
    [yaw, pitch, roll]
}

/// How a session ended, for `facestream_sessions_total{outcome}`.
fn outcome(e: &Error) -> &'static str {
    match e.kind {
        ErrorKind::InvalidArgument => "invalid",
        ErrorKind::ResourceExhausted => "refused",
        ErrorKind::Unavailable => "draining",
        ErrorKind::DeadlineExceeded => "timeout",
        ErrorKind::Unauthenticated => "unauthenticated",
        ErrorKind::Internal => "failed",
        ErrorKind::Cancelled => "cancelled",
    }
}

/// Outbound side of a session: frames and the final error go here. A closed channel
/// means the client is gone.
pub type Outbound = mpsc::Sender<Result<ServerMessage, Error>>;

/// Why the driver stopped early without an error for the client.
struct ClientGone;

/// Runs one session from its first message to its end: checks the caller's API key
/// (`key`, from the transport's credentials), validates the config, streams frames as
/// audio arrives, flushes at end of audio (or when the server drains), and sends the
/// error, if any, as the last message. Returns when the session is over.
pub async fn drive<S>(
    service: Arc<Service>,
    transport: Transport,
    key: Option<String>,
    inbound: S,
    outbound: Outbound,
) where
    S: Stream<Item = Result<ClientMessage, Error>> + Send + Unpin,
{
    use futures::FutureExt;
    // A panic below is a bug; it must still end the session as a failure the client sees
    // (INTERNAL), never as a stream that just stops.
    let result = std::panic::AssertUnwindSafe(run(&service, transport, key, inbound, &outbound))
        .catch_unwind()
        .await
        .unwrap_or_else(|_| {
            ::metrics::counter!(m::PANICS_TOTAL, "where" => "session").increment(1);
            tracing::error!(transport = transport.label(), "a session task panicked");
            Ok(Err(Error::internal(concat!(
                bug!("the session failed inside the server"),
                " (counted in facestream_panics_total)"
            ))))
        });
    let label = match &result {
        Ok(Ok(())) => "completed",
        Ok(Err(e)) => outcome(e),
        Err(ClientGone) => "cancelled",
    };
    ::metrics::counter!(m::SESSIONS_TOTAL, "transport" => transport.label(), "outcome" => label)
        .increment(1);
    if let Ok(Err(e)) = result {
        ::metrics::counter!(m::ERRORS_TOTAL, "kind" => e.kind.label()).increment(1);
        tracing::info!(transport = transport.label(), kind = e.kind.label(), error = %e.message, "session refused or failed");
        // A client that is not reading cannot take the error either: bounded like a frame.
        let _ = tokio::time::timeout(service.limits.send_timeout, outbound.send(Err(e))).await;
    }
}

/// Why a message could not be handed to the transport.
enum SendFailed {
    /// The transport is gone (the client disconnected).
    Gone,
    /// The client took nothing for the send timeout.
    Stalled,
}

async fn send_within(
    outbound: &Outbound,
    msg: ServerMessage,
    limit: Duration,
) -> Result<(), SendFailed> {
    match tokio::time::timeout(limit, outbound.send(Ok(msg))).await {
        Ok(Ok(())) => Ok(()),
        Ok(Err(_)) => Err(SendFailed::Gone),
        Err(_) => Err(SendFailed::Stalled),
    }
}

/// A message out, or the session's end: a vanished client ends it quietly, one that
/// stopped reading with RESOURCE_EXHAUSTED (its place goes to someone who reads).
macro_rules! send {
    ($service:expr, $outbound:expr, $msg:expr) => {
        match send_within($outbound, $msg, $service.limits.send_timeout).await {
            Ok(()) => {}
            Err(SendFailed::Gone) => return Err(ClientGone),
            Err(SendFailed::Stalled) => {
                return Ok(Err(Error::exhausted(format!(
                    "client is not reading: no message taken for {} s; the session is closed",
                    $service.limits.send_timeout.as_secs_f64()
                ))))
            }
        }
    };
}

async fn run<S>(
    service: &Arc<Service>,
    transport: Transport,
    key: Option<String>,
    mut inbound: S,
    outbound: &Outbound,
) -> Result<Result<(), Error>, ClientGone>
where
    S: Stream<Item = Result<ClientMessage, Error>> + Send + Unpin,
{
    // Before anything else: a caller without a valid key gets nothing, not even the
    // config timeout's hold on a connection.
    let tenant = match service.authenticate(key.as_deref()) {
        Ok(t) => t,
        Err(e) => return Ok(Err(e)),
    };
    let first = match tokio::time::timeout(service.limits.config_timeout, inbound.next()).await {
        Err(_) => {
            return Ok(Err(Error::deadline(format!(
                "no config within {} s: the first message must be the session config",
                service.limits.config_timeout.as_secs_f64()
            ))))
        }
        Ok(None) => return Err(ClientGone),
        Ok(Some(Err(e))) => return Ok(Err(e)),
        Ok(Some(Ok(ClientMessage::Config(c)))) => c,
        Ok(Some(Ok(ClientMessage::Audio(_)))) => {
            return Ok(Err(Error::invalid(
                "audio before config: the first message must be the session config",
            )))
        }
        Ok(Some(Ok(ClientMessage::End))) => {
            return Ok(Err(Error::invalid(
                "end before config: the first message must be the session config",
            )))
        }
        Ok(Some(Ok(ClientMessage::Update(_)))) => {
            return Ok(Err(Error::invalid(
                "update before config: the first message must be the session config",
            )))
        }
    };
    let permit = match service.admit() {
        Ok(p) => p,
        Err(e) => return Ok(Err(e)),
    };
    let _tenant_slot = match service.admit_tenant(tenant.as_deref()) {
        Ok(t) => t,
        Err(e) => return Ok(Err(e)),
    };
    let tenant = tenant.unwrap_or_default();
    let mut first = first;
    let interval_ms = first.snapshot_interval_ms;
    if let Err(e) = check_snapshot_interval(service, interval_ms) {
        return Ok(Err(e));
    }
    let resume = first.resume.take();
    let resumed = resume.is_some();
    let (mut session, id, replay_from) = match resume {
        None => {
            let settings = match validate(service, first) {
                Ok(s) => s,
                Err(e) => return Ok(Err(e)),
            };
            let model = Arc::clone(&service.models()[settings.model]);
            match Session::new(settings, model, service.resamplers()) {
                Ok(s) => (s, uuid::Uuid::new_v4().to_string(), 0),
                Err(e) => return Ok(Err(e)),
            }
        }
        Some(r) => match take_back(service, &tenant, &first, r) {
            Ok(found) => found,
            Err(e) => {
                ::metrics::counter!(m::RESUMES_TOTAL, "outcome" => "refused").increment(1);
                return Ok(Err(e));
            }
        },
    };
    let snapshot_every = match snapshot_every(transport, &session, interval_ms) {
        Ok(every) => every,
        Err(e) => return Ok(Err(e)),
    };
    let model = Arc::clone(&session.model);
    let _admission = Admission::new(permit, transport, &model.name);
    #[cfg(feature = "fault-injection")]
    if session.settings.label == "fault:panic-in-session" {
        panic!("fault injection: a panic in a session task");
    }
    if !tenant.is_empty() && !resumed {
        ::metrics::counter!(m::TENANT_SESSIONS_TOTAL, "tenant" => tenant.clone()).increment(1);
    }
    // One second of frames is what a resume by token can send again.
    let resumable =
        !service.limits.resume_window.is_zero() && session.resumable() && transport.resumes();
    session.keep_recent(if resumable {
        session.settings.fps.ceil() as usize
    } else {
        0
    });
    let token = resumable.then(resume::new_token);
    let span = tracing::info_span!("session", %id, transport = transport.label(), model = %model.name, %tenant);
    let _enter = span.enter();
    tracing::info!(rate = session.settings.sample_rate, fps = session.settings.fps, label = ?session.settings.label, resumed, "session started");
    drop(_enter);
    send!(
        service,
        outbound,
        ServerMessage::Started(SessionStarted {
            session_id: id.clone(),
            model: model.name.clone(),
            channels: Arc::clone(session.output_channels()),
            fps: session.settings.fps,
            look_ahead_ms: model.look_ahead_ms(),
            resampler_delay_ms: session.resampler.delay_seconds() * 1000.0,
            sample_rate: session.settings.sample_rate,
            resume_token: token.clone().unwrap_or_default(),
            resumed,
            next_frame: if resumed { replay_from } else { 0 },
            audio_samples: session.resampler.input_samples(),
        })
    );
    if resumed {
        ::metrics::counter!(m::RESUMES_TOTAL, "outcome" => "resumed").increment(1);
        // Frames made before the connection failed that the client may not have: again,
        // stamped as sent now.
        let again: Vec<FrameOut> = session
            .recent
            .iter()
            .filter(|f| f.index >= replay_from)
            .cloned()
            .collect();
        for mut frame in again {
            frame.audio_arrived = Instant::now();
            send!(service, outbound, ServerMessage::Frame(frame));
        }
    }

    let interval = snapshot_every.map(|every| Interval {
        every,
        next: session.frames_made() + every,
        id: &id,
        tenant: &tenant,
    });
    let result = stream_frames(
        service,
        transport,
        &mut session,
        &mut inbound,
        outbound,
        interval,
    )
    .await;
    metrics_for(&mut session, transport);
    let ending = match result {
        Err(ClientGone) => {
            if let Some(token) = token {
                if session.resumable() {
                    span.in_scope(|| {
                        tracing::info!(
                            frames = session.frames_made(),
                            window_secs = service.limits.resume_window.as_secs_f64(),
                            "connection lost; the session waits to be resumed"
                        )
                    });
                    let share = service.tenant_cap(&tenant).unwrap_or(usize::MAX);
                    let parking =
                        service
                            .parked()
                            .park(token, &tenant, share, ParkedSession { session, id });
                    if parking == crate::resume::Parking::Refused {
                        span.in_scope(|| {
                            tracing::warn!("the table of parked sessions is full of other tenants' sessions; this one is not kept")
                        });
                    }
                    ::metrics::gauge!(m::PARKED_SESSIONS).set(service.parked().purge() as f64);
                }
            }
            return Err(ClientGone);
        }
        Ok(r) => r,
    };
    let result = match ending {
        Ok(ending) => {
            if ending.snapshot {
                let snapshot = seal(service, &session, &id, &tenant, "drain");
                send!(service, outbound, ServerMessage::Snapshot(snapshot));
            }
            send!(
                service,
                outbound,
                ServerMessage::Ended(SessionEnded {
                    frames: session.frames_made(),
                    audio_seconds: session.audio_seconds(),
                    reason: ending.reason,
                })
            );
            ending.error.map_or(Ok(()), Err)
        }
        Err(e) => Err(e),
    };
    span.in_scope(|| {
        tracing::info!(
            frames = session.frames_made(),
            audio_seconds = session.audio_seconds(),
            "session ended"
        )
    });
    Ok(result)
}

/// The session's state, sealed for a resume on any replica with the same key; `cause`
/// labels the count (`drain` or `interval`).
fn seal(
    service: &Service,
    session: &Session,
    id: &str,
    tenant: &str,
    cause: &'static str,
) -> StateSnapshot {
    let body = session
        .snapshot_body(id, tenant)
        .expect(bug!("a snapshot is asked for only of a resumable session"));
    let key = service
        .resume_key()
        .expect(bug!("a snapshot is asked for only with a key"));
    ::metrics::counter!(m::SNAPSHOTS_TOTAL, "cause" => cause).increment(1);
    StateSnapshot {
        data: key.seal(&body).into(),
        next_frame: session.frames_made(),
        audio_samples: session.resampler.input_samples(),
    }
}

/// Why a config's `snapshot_interval_ms` cannot be had on this server, if it cannot.
/// Checked before a resume takes its session, so a refusal leaves it where it was.
fn check_snapshot_interval(service: &Service, interval_ms: u32) -> Result<(), Error> {
    if interval_ms == 0 {
        return Ok(());
    }
    if service.resume_key().is_none() {
        return Err(Error::invalid(
            "config.snapshot_interval_ms: this server makes no snapshots (it runs without --resume-key)",
        ));
    }
    let window = service.limits.resume_window;
    if window.is_zero() {
        return Err(Error::invalid(
            "config.snapshot_interval_ms: resuming is off on this server (--resume-window-secs 0)",
        ));
    }
    let longest = u32::try_from(window.as_millis()).unwrap_or(u32::MAX);
    if !(MIN_SNAPSHOT_INTERVAL_MS..=longest).contains(&interval_ms) {
        return Err(Error::invalid(format!(
            "config.snapshot_interval_ms {interval_ms} is out of range: {MIN_SNAPSHOT_INTERVAL_MS} to {longest} (a snapshot older than this server's resume window is refused)"
        )));
    }
    Ok(())
}

/// Frames between the snapshots `interval_ms` asks for (`None`: none asked), or why
/// this session cannot have them.
fn snapshot_every(
    transport: Transport,
    session: &Session,
    interval_ms: u32,
) -> Result<Option<u64>, Error> {
    if interval_ms == 0 {
        return Ok(None);
    }
    if !(session.resumable() && transport.resumes()) {
        return Err(Error::invalid(format!(
            "config.snapshot_interval_ms: a session at {} Hz cannot resume, so it has no snapshots (PROTOCOL.md, \"Resuming a session\")",
            session.settings.sample_rate
        )));
    }
    let frames = (f64::from(interval_ms) / 1000.0 * session.settings.fps).ceil() as u64;
    Ok(Some(frames.max(1)))
}

/// A session whose connection failed, kept for a resume by token.
pub struct ParkedSession {
    session: Session,
    id: String,
}

/// The session a resume asks for, with its id and the first frame to send, or why it
/// cannot be had. The config's own fields may be unset; set, they must agree.
fn take_back(
    service: &Service,
    tenant: &str,
    config: &SessionConfig,
    resume: Resume,
) -> Result<(Session, String, u64), Error> {
    // Every check runs before a parked session leaves the table, so a refused resume (a
    // mistaken retry, another tenant's replayed token) leaves it there for the right one.
    let check =
        |owner: &str, session: &Session| resumable_by(tenant, config, &resume, owner, session);
    let (session, id) = match &resume.from {
        ResumeFrom::Token(token) => {
            let parked = service
                .parked()
                .take_if(token, |owner, parked| check(owner, &parked.session))?
                .ok_or_else(|| {
                    Error::invalid(format!(
                        "config.resume_token is not known here: a token continues a session whose connection failed, on the replica that issued it, for {} s",
                        service.limits.resume_window.as_secs_f64()
                    ))
                })?;
            ::metrics::gauge!(m::PARKED_SESSIONS).set(service.parked().purge() as f64);
            (parked.session, parked.id)
        }
        ResumeFrom::Snapshot(data) => {
            let key = service.resume_key().ok_or_else(|| {
                Error::invalid("config.resume_snapshot: this server takes no snapshots (it runs without --resume-key)")
            })?;
            let (session, id, owner) = key
                .open(data)
                .and_then(|body| Session::from_snapshot(service, body))
                .map_err(|e| Error::invalid(e.to_string()))?;
            check(&owner, &session)?;
            (session, id)
        }
    };
    Ok((session, id, resume.from_frame))
}

/// Why `session` (of tenant `owner`) cannot be resumed by this config, if it cannot: it
/// belongs to another tenant, a field the config sets differs from it, or the frame to go
/// on from is out of its reach.
fn resumable_by(
    tenant: &str,
    config: &SessionConfig,
    resume: &Resume,
    owner: &str,
    session: &Session,
) -> Result<(), Error> {
    if owner != tenant {
        return Err(Error::invalid(
            "the session to resume belongs to another API key's tenant",
        ));
    }
    let s = &session.settings;
    let differs = [
        (
            "sample_rate",
            config.sample_rate != 0 && config.sample_rate != s.sample_rate,
        ),
        ("encoding", config.encoding.is_some_and(|e| e != s.encoding)),
        (
            "channels",
            config.channels != 0 && config.channels != u32::from(s.channels),
        ),
        ("fps", config.fps != 0.0 && config.fps != s.fps),
        (
            "model",
            !config.model.is_empty() && config.model != session.model.name,
        ),
        ("rig", config.rig != Rig::default() && config.rig != s.rig),
    ];
    if let Some((field, _)) = differs.iter().find(|(_, d)| *d) {
        return Err(Error::invalid(format!(
            "config.{field} differs from the resumed session's; leave it unset on a resume"
        )));
    }
    let next = session.frames_made();
    let oldest = session.recent.front().map_or(next, |f| f.index);
    if !(oldest..=next).contains(&resume.from_frame) {
        return Err(Error::invalid(format!(
            "config.resume_from_frame {} is out of reach: this session can go on from frame {oldest} to {next}",
            resume.from_frame
        )));
    }
    Ok(())
}

fn metrics_for(session: &mut Session, transport: Transport) {
    let seconds = session.audio_seconds();
    m::add_audio_seconds(
        transport.label(),
        &session.model.name,
        seconds - session.audio_reported,
    );
    session.audio_reported = seconds;
}

/// When a session asked for snapshots as it goes (`snapshot_interval_ms`), the next.
struct Interval<'a> {
    /// Frames from one to the next.
    every: u64,
    /// The frame count that calls for the next one.
    next: u64,
    /// What the snapshot body names (the session's id and tenant).
    id: &'a str,
    tenant: &'a str,
}

async fn stream_frames<S>(
    service: &Arc<Service>,
    transport: Transport,
    session: &mut Session,
    inbound: &mut S,
    outbound: &Outbound,
    mut interval: Option<Interval<'_>>,
) -> Result<Result<Ending, Error>, ClientGone>
where
    S: Stream<Item = Result<ClientMessage, Error>> + Send + Unpin,
{
    let frames_counter = ::metrics::counter!(m::FRAMES_TOTAL, "transport" => transport.label(), "model" => session.model.name.clone());
    let started = tokio::time::Instant::now();
    // What the session lived on earlier connections counts against --max-session-secs.
    let lived_before = session.age();
    let mut last_audio = started;
    // Set when the session is ended for a reason other than the client's end of audio.
    let mut ending: Option<Ending> = None;
    loop {
        // Only audio keeps a session: updates and empty chunks do not.
        let idle_end = last_audio + service.limits.idle_timeout;
        let session_end = service
            .limits
            .max_session
            .map(|m| started + m.saturating_sub(lived_before));
        let deadline = session_end.map_or(idle_end, |e| e.min(idle_end));
        // `None`: the input is over. The frames still owed are made and sent, then `ended`.
        let msg = tokio::select! {
            biased;
            _ = service.draining().cancelled() => {
                // A session that can go on elsewhere leaves its last frames to the resumed
                // session (they need audio not yet here); any other flushes what it owes.
                let snapshot =
                    service.resume_key().is_some() && session.resumable() && transport.resumes();
                let error = Error::unavailable(if snapshot {
                    "the server is shutting down; resume with the snapshot just sent on another replica"
                } else {
                    "the server is shutting down; this session's frames are all sent: connect again (another replica) to go on"
                });
                ending = Some(Ending { reason: EndReason::Draining, error: Some(error), snapshot });
                None
            }
            msg = tokio::time::timeout_at(deadline, inbound.next()) => match msg {
                Err(_) if session_end.is_some_and(|e| e <= idle_end) => {
                    ending = Some(Ending { reason: EndReason::MaxDuration, error: Some(Error::deadline(format!(
                        "the session reached its maximum length of {} s; start a new one",
                        service.limits.max_session.unwrap_or_default().as_secs_f64()))), snapshot: false });
                    None
                }
                Err(_) => {
                    ending = Some(Ending { reason: EndReason::Idle, error: Some(Error::deadline(format!(
                        "no audio for {} s; the session is closed", service.limits.idle_timeout.as_secs_f64()))), snapshot: false });
                    None
                }
                // The client finished sending (a half-close, a close frame) without `end`:
                // it means the same.
                Ok(None) => None,
                Ok(Some(m)) => Some(m),
            },
        };
        let arrived = Instant::now();
        match msg {
            Some(Err(e)) if e.kind == ErrorKind::Cancelled => return Err(ClientGone),
            Some(Err(e)) => return Ok(Err(e)),
            Some(Ok(ClientMessage::Config(_))) => {
                return Ok(Err(Error::invalid(
                    "a second config: a session takes exactly one, as its first message",
                )))
            }
            Some(Ok(ClientMessage::Audio(pcm))) => {
                if pcm.len() > service.limits.max_chunk_bytes {
                    return Ok(Err(Error::invalid(format!(
                        "audio chunk of {} bytes exceeds the limit of {} bytes",
                        pcm.len(),
                        service.limits.max_chunk_bytes
                    ))));
                }
                if let Err(e) = session.feed(&pcm) {
                    return Ok(Err(e));
                }
                if !pcm.is_empty() {
                    last_audio = tokio::time::Instant::now();
                }
            }
            Some(Ok(ClientMessage::Update(u))) => {
                if let Err(e) = session.update(&u) {
                    return Ok(Err(e));
                }
            }
            // A drain that leaves the rest to a resumed session: no flush.
            None if ending.as_ref().is_some_and(|e| e.snapshot) => {}
            // End of audio, the input's end, a drain or a time limit: flush what is owed.
            Some(Ok(ClientMessage::End)) | None => session.end(),
        }
        while session.frame_ready() {
            let step = session.begin_frame(service.engine().column_buffer());
            let step = match service.engine().step(step).await {
                Ok(s) => s,
                Err(e) => return Ok(Err(e.into())),
            };
            let frame = session.finish_frame(step, arrived);
            send!(service, outbound, ServerMessage::Frame(frame));
            frames_counter.increment(1);
        }
        // Between audio messages, with every frame it allows made: the state a resume
        // continues exactly (as at a drain).
        if let Some(i) = interval.as_mut() {
            if ending.is_none() && !session.ended && session.frames_made() >= i.next {
                let snapshot = seal(service, session, i.id, i.tenant, "interval");
                send!(service, outbound, ServerMessage::Snapshot(snapshot));
                i.next = session.frames_made() + i.every;
            }
        }
        if let Some(ending) = ending.take_if(|e| e.snapshot) {
            return Ok(Ok(ending));
        }
        if session.ended {
            debug_assert_eq!(session.frames_made(), session.owed());
            return Ok(Ok(ending.unwrap_or(Ending {
                reason: EndReason::Completed,
                snapshot: false,
                error: None,
            })));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::PlanOptions;

    /// The default model's graphs with the given look-ahead in its manifest.
    fn model_with_look_ahead(look_ahead: u64) -> Arc<Model> {
        let folder =
            std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../models/default"));
        let mut model =
            Model::load(folder, &PlanOptions::default()).expect("the shipped model loads");
        model.manifest.look_ahead_samples = look_ahead;
        Arc::new(model)
    }

    fn session(model: Arc<Model>, bank: &ResamplerBank) -> Session {
        let settings = Settings {
            sample_rate: 44_100,
            encoding: Encoding::S16le,
            channels: 1,
            fps: 30.0,
            model: 0,
            smoothing: 0.0,
            rig: Rig::FaceWarehouse46,
            controls: OutputControls::identity(46),
            label: String::new(),
        };
        Session::new(settings, model, bank).unwrap()
    }

    #[test]
    fn the_frames_kept_for_a_resume_are_the_last_ones_made() {
        let bank = ResamplerBank::new();
        let mut s = session(model_with_look_ahead(0), &bank);
        s.keep_recent(3);
        let pcm: Vec<u8> = (0..44_100)
            .flat_map(|i| ((i % 200) as i16 * 50).to_le_bytes())
            .collect();
        s.feed(&pcm).unwrap();
        let mut made = vec![];
        while s.frame_ready() {
            let step = s.begin_frame(Vec::new());
            made.push(s.finish_frame(step, Instant::now()));
        }
        assert!(made.len() > 3, "{} frames", made.len());
        let view = |f: &FrameOut| (f.index, f.weights.clone(), f.rotation);
        let kept: Vec<_> = s.recent.iter().map(view).collect();
        let last: Vec<_> = made[made.len() - 3..].iter().map(view).collect();
        assert_eq!(kept, last);
    }

    /// Feeds `total` samples of 44.1 kHz audio in chunks of `chunk`, then ends; returns,
    /// for each frame, how many input samples had arrived when it became ready (`None`
    /// for the frames only the end of audio released).
    fn readiness(look_ahead: u64, total: usize, chunk: usize) -> Vec<Option<usize>> {
        let bank = ResamplerBank::new();
        let mut s = session(model_with_look_ahead(look_ahead), &bank);
        let mut ready_at = vec![];
        let mut fed = 0;
        let drain = |s: &mut Session, at: Option<usize>, ready_at: &mut Vec<Option<usize>>| {
            while s.frame_ready() {
                let step = s.begin_frame(Vec::new());
                s.finish_frame(step, Instant::now());
                ready_at.push(at);
            }
        };
        while fed < total {
            let n = chunk.min(total - fed);
            let pcm: Vec<u8> = (0..n)
                .flat_map(|i| (((fed + i) % 200) as i16 * 50).to_le_bytes())
                .collect();
            s.feed(&pcm).unwrap();
            fed += n;
            drain(&mut s, Some(fed), &mut ready_at);
        }
        s.end();
        drain(&mut s, None, &mut ready_at);
        assert_eq!(s.frames_made(), s.owed());
        ready_at
    }

    /// Ry(yaw) · Rx(pitch) · Rz(roll) as a quaternion (w, x, y, z).
    fn from_angles([yaw, pitch, roll]: [f64; 3]) -> [f64; 4] {
        let mul = |a: [f64; 4], b: [f64; 4]| {
            [
                a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
                a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
                a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
                a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
            ]
        };
        let (y, p, r) = (yaw / 2.0, pitch / 2.0, roll / 2.0);
        let q = mul(
            mul([y.cos(), 0.0, y.sin(), 0.0], [p.cos(), p.sin(), 0.0, 0.0]),
            [r.cos(), 0.0, 0.0, r.sin()],
        );
        if q[0] < 0.0 {
            q.map(|v| -v)
        } else {
            q
        }
    }

    #[test]
    fn head_angles_rebuild_the_quaternion_and_are_twice_the_vector_part_when_small() {
        for angles in [
            [0.3, -0.2, 0.1],
            [-1.2, 0.7, -0.4],
            [2.5, 0.1, 3.0],
            [0.0, 1.4, 0.0],
        ] {
            let got = head_angles(from_angles(angles));
            for (g, w) in got.iter().zip(angles) {
                assert!((g - w).abs() < 1e-9, "{angles:?} -> {got:?}");
            }
        }
        let q = quaternion([0.01, 0.02, -0.005]);
        let [yaw, pitch, roll] = head_angles(q);
        assert!(
            (pitch - 0.02).abs() < 1e-3 && (yaw - 0.04).abs() < 1e-3 && (roll + 0.01).abs() < 1e-3,
            "{:?}",
            [yaw, pitch, roll]
        );
    }

    #[test]
    fn a_look_ahead_model_sends_each_frame_once_its_look_ahead_has_arrived() {
        let look = 3_840; // 30 hops, 87 ms
        let total = 44_100 + 1_000; // not a whole number of frames
        let chunk = 128;
        for (l, ready) in [
            (0, readiness(0, total, chunk)),
            (look, readiness(look, total, chunk)),
        ] {
            // Exactly ceil(D * fps) frames, look-ahead or not.
            assert_eq!(
                ready.len() as u64,
                clock::frame_count(total as u64, 44_100, 30.0),
                "look-ahead {l}"
            );
            for (t, at) in ready.iter().enumerate() {
                let t = t as u64;
                // The earliest a frame may go: its time has come (it is owed) and its
                // window, look-ahead included, is in.
                let due = (clock::window_end(t, 30.0, l) as usize)
                    .max((t as f64 * 44_100.0 / 30.0).floor() as usize + 1);
                match at {
                    Some(at) => {
                        assert!(
                            *at >= due,
                            "look-ahead {l}: frame {t} sent at {at} samples, before {due}"
                        );
                        assert!(
                            *at < due + chunk,
                            "look-ahead {l}: frame {t} waited past {due} (sent at {at})"
                        );
                    }
                    // Only frames whose window reaches past the audio wait for the end.
                    None => assert!(
                        due > total,
                        "look-ahead {l}: frame {t} (due at {due}) waited for the end"
                    ),
                }
            }
        }
        let with = readiness(look, total, chunk);
        assert_eq!(
            with[0],
            Some(look as usize),
            "the first frame waits for its look-ahead"
        );
        // The end of audio releases the frames whose look-ahead reaches past the audio.
        let flushed = with.iter().filter(|a| a.is_none()).count();
        assert!(
            (2..=3).contains(&flushed),
            "{flushed} frames released by the end of audio"
        );
        assert_eq!(
            readiness(0, total, chunk)
                .iter()
                .filter(|a| a.is_none())
                .count(),
            0
        );
    }
}

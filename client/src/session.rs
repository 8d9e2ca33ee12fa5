//! One session, start to end: stream the audio in chunks (in real time, or as fast as
//! the connection takes it), collect every event with its arrival time, and work out
//! each frame's end-to-end latency afterwards.

use std::time::{Duration, Instant};

use tokio::time::sleep_until;

use crate::audio::Pcm;
use crate::conn::{self, ClientConfig, Event, Frame, Outgoing, Target};

#[derive(Debug, Clone)]
pub struct SessionOptions {
    pub target: Target,
    pub config: ClientConfig,
    /// Audio per chunk, milliseconds.
    pub chunk_ms: f64,
    /// Pace chunks at real time (else send as fast as possible).
    pub realtime: bool,
}

#[derive(Debug, Clone, Default)]
pub struct SessionResult {
    pub session_id: Option<String>,
    pub channels: Vec<String>,
    /// From SessionStarted: the model's look-ahead in milliseconds.
    pub look_ahead_ms: f64,
    /// The server refused the session (RESOURCE_EXHAUSTED / UNAVAILABLE).
    pub refused: bool,
    pub error: Option<String>,
    /// `ceil(seconds sent x fps)`.
    pub expected: u64,
    /// Frame indices in arrival order.
    pub indices: Vec<u64>,
    /// From SessionEnded: frames the server says it sent, and audio seconds it received.
    pub ended: Option<(u64, f64)>,
    pub end_to_end: Vec<f64>,
    pub server_latency: Vec<f64>,
    /// From the first chunk sent to the first frame received.
    pub first_frame: Option<f64>,
}

impl SessionResult {
    pub fn missing(&self) -> u64 {
        let mut seen = self.indices.clone();
        seen.sort_unstable();
        seen.dedup();
        let in_range = seen.iter().filter(|&&i| i < self.expected).count() as u64;
        self.expected - in_range
    }
    pub fn duplicated(&self) -> u64 {
        let mut seen = self.indices.clone();
        seen.sort_unstable();
        let total = seen.len();
        seen.dedup();
        (total - seen.len()) as u64
    }
    pub fn out_of_order(&self) -> u64 {
        self.indices.windows(2).filter(|w| w[1] <= w[0]).count() as u64
    }
}

/// Frames owed for `samples` at `rate`: the server's rule, `ceil(D x fps)`.
pub fn frame_count(samples: u64, rate: u32, fps: f64) -> u64 {
    ((samples as f64 * fps / f64::from(rate)) - 1e-9)
        .ceil()
        .max(0.0) as u64
}

/// Input samples the server needs before it can send frame `t`: its timestamp must be
/// passed, and the 44.1 kHz window end (the model's look-ahead past the frame's time)
/// plus the resampler's delay must be in.
fn samples_needed(t: u64, rate: u32, fps: f64, look_ahead_s: f64, resampler_delay_s: f64) -> u64 {
    let owed = (t as f64 * f64::from(rate) / fps).floor() as u64 + 1;
    let look_ahead = (look_ahead_s * 44100.0).round() as u64;
    let end44 = 128 * (((t as f64 * 44100.0 / fps) + 0.5).floor() as u64 / 128) + look_ahead;
    let window = ((end44 as f64 / 44100.0 + resampler_delay_s) * f64::from(rate)).ceil() as u64;
    owed.max(window)
}

fn refused_code(code: &str) -> bool {
    matches!(
        code,
        "ResourceExhausted"
            | "RESOURCE_EXHAUSTED"
            | "close 4429"
            | "Unavailable"
            | "UNAVAILABLE"
            | "close 4503"
    )
}

pub async fn run(
    opts: &SessionOptions,
    pcm: &Pcm,
    mut on_frame: impl FnMut(&Frame),
) -> SessionResult {
    let mut result = SessionResult {
        expected: frame_count(pcm.frames(), pcm.rate, opts.config.fps),
        ..Default::default()
    };
    let conn = match conn::open(&opts.target, &opts.config).await {
        Ok(c) => c,
        Err(e) => {
            result.error = Some(error_chain(&e));
            return result;
        }
    };
    let conn::Conn { tx, mut rx } = conn;
    let chunk_frames = ((opts.chunk_ms / 1000.0 * f64::from(pcm.rate)).round() as usize).max(1);
    let chunk_bytes = chunk_frames * pcm.frame_bytes();
    let bytes = pcm.bytes.clone();
    let frame_bytes = pcm.frame_bytes();
    let realtime = opts.realtime;
    let chunk_dur = Duration::from_secs_f64(chunk_frames as f64 / f64::from(pcm.rate));
    let start = Instant::now();
    // Each chunk's cumulative end (in sample frames) and send time.
    let sender = tokio::spawn(async move {
        let mut sends: Vec<(u64, Instant)> =
            Vec::with_capacity(bytes.len() / chunk_bytes.max(1) + 1);
        let mut sent = 0u64;
        for (k, c) in bytes.chunks(chunk_bytes).enumerate() {
            if realtime {
                sleep_until((start + chunk_dur * k as u32).into()).await;
            }
            sent += (c.len() / frame_bytes) as u64;
            sends.push((sent, Instant::now()));
            if tx.send(Outgoing::Audio(c.to_vec())).await.is_err() {
                return sends;
            }
        }
        let _ = tx.send(Outgoing::End).await;
        sends
    });
    let mut received: Vec<(u64, Instant, f64)> = Vec::with_capacity(result.expected as usize);
    let mut delay = 0.0;
    while let Some((at, ev)) = rx.recv().await {
        match ev {
            Event::Started {
                session_id,
                channels,
                look_ahead_ms,
                resampler_delay_ms,
                ..
            } => {
                result.session_id = Some(session_id);
                result.channels = channels;
                result.look_ahead_ms = look_ahead_ms;
                delay = resampler_delay_ms / 1000.0;
            }
            Event::Frame(f) => {
                on_frame(&f);
                received.push((f.index, at, f.server_latency));
            }
            Event::Ended {
                frames,
                audio_seconds,
            } => {
                result.ended = Some((frames, audio_seconds));
                break;
            }
            Event::Error { code, message } => {
                result.refused = refused_code(&code) && received.is_empty();
                result.error = Some(format!("{code}: {message}"));
                break;
            }
            Event::Closed => {
                result.error = Some("connection closed before the session ended".into());
                break;
            }
        }
    }
    drop(rx);
    let sends = if result.error.is_some() {
        sender.abort();
        sender.await.unwrap_or_default()
    } else {
        sender.await.unwrap_or_default()
    };
    let first_send = sends.first().map(|s| s.1);
    for (index, at, server) in &received {
        result.indices.push(*index);
        result.server_latency.push(*server);
        let need = samples_needed(
            *index,
            pcm.rate,
            opts.config.fps,
            result.look_ahead_ms / 1000.0,
            delay,
        )
        .min(pcm.frames());
        // The chunk whose end first covers `need` completed this frame's window.
        let pos = sends.partition_point(|(end, _)| *end < need);
        if let Some((_, sent_at)) = sends.get(pos) {
            result
                .end_to_end
                .push(at.saturating_duration_since(*sent_at).as_secs_f64());
        }
    }
    if let (Some(first), Some((_, at, _))) = (first_send, received.first()) {
        result.first_frame = Some(at.saturating_duration_since(first).as_secs_f64());
    }
    result
}

/// `e` and its causes on one line, leaving out a cause its parent already quotes (tonic
/// and rustls both repeat their source in their own message).
fn error_chain(e: &anyhow::Error) -> String {
    let mut parts: Vec<String> = Vec::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if !parts.last().is_some_and(|p| p.contains(&text)) {
            parts.push(text);
        }
    }
    parts.join(": ")
}

//! One session, start to end: stream the audio in chunks (in real time, or as fast as
//! the connection takes it), collect every event with its arrival time, and work out
//! each frame's end-to-end latency afterwards.

use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::time::sleep_until;

use crate::audio::Pcm;
use crate::conn::{self, ClientConfig, Event, Frame, Outgoing, ResumeWith, Target};

#[derive(Debug, Clone)]
pub struct SessionOptions {
    pub target: Target,
    /// Where a drained session goes on, in turn after `target` (its snapshot is good on
    /// any replica with the same --resume-key).
    pub others: Vec<Target>,
    pub config: ClientConfig,
    /// Audio per chunk, milliseconds.
    pub chunk_ms: f64,
    /// Pace chunks at real time (else send as fast as possible).
    pub realtime: bool,
    /// Reconnections a session may make after a failed or drained connection (audio
    /// from a file only: a live stream cannot be sent again).
    pub max_reconnects: u32,
    /// Drop the connection once after this many seconds of audio, as a network failure
    /// would (to try resuming).
    pub drop_after: Option<f64>,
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
    /// Audio sent: sample frames / rate.
    pub audio_seconds: f64,
    /// Things the user should know that did not fail the session.
    pub warnings: Vec<String>,
    /// New connections the session made to go on (resumes).
    pub reconnects: u32,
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

/// An error as the report shows it: the code, the server's reason if it gave one, the
/// message.
fn error_text(code: &str, reason: Option<&str>, message: &str) -> String {
    match reason {
        Some(r) => format!("{code} ({r}): {message}"),
        None => format!("{code}: {message}"),
    }
}

/// Whether an error refused the session for want of a place (the server or the tenant
/// full, the server overloaded or draining): by the server's reason, else (an error
/// without one) by its code.
fn refused(code: &str, reason: Option<&str>) -> bool {
    if let Some(reason) = reason {
        return matches!(
            reason,
            "SERVER_FULL" | "TENANT_FULL" | "OVERLOADED" | "DRAINING"
        );
    }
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

/// Where a session's audio comes from.
pub enum Source {
    /// Audio held in memory, sent in chunks (paced at real time when `realtime`); shared,
    /// since a load's sessions all send the same audio, and a reconnection sends it again.
    Memory(Arc<Pcm>),
    /// A live stream (a pipe from a microphone): each chunk is sent as soon as it has
    /// been read, in the config's encoding, unpaced (the source keeps its own time).
    Reader(Box<dyn tokio::io::AsyncRead + Send + Unpin>),
}

/// What the sender did: each chunk's cumulative end (in sample frames) and send time.
#[derive(Default)]
struct Sent {
    sends: Vec<(u64, Instant)>,
    frames: u64,
    /// Bytes at the end of a stream that did not make a whole sample frame.
    trailing: usize,
    /// Reading the stream failed.
    read_error: Option<String>,
}

/// Streams `pcm` (s16le, as [`crate::audio`] holds it; `opts.config` says s16 at its rate
/// and channels) and collects what comes back.
pub async fn run(
    opts: &SessionOptions,
    pcm: &Pcm,
    on_frame: impl FnMut(&Frame, &[String]),
) -> SessionResult {
    run_source(opts, Source::Memory(Arc::new(pcm.clone())), on_frame).await
}

/// How one connection of a session ended.
enum Outcome {
    /// The session is over (completed, or failed for good).
    Over,
    /// Go on over a new connection.
    Reconnect { to: usize, resume: ResumeWith },
    /// A resume by token found no server to take it (it died): go on from the last
    /// snapshot instead, in place of that reconnection.
    Fallback { to: usize, resume: ResumeWith },
}

/// What a session gathers over all its connections.
struct Gathered {
    result: SessionResult,
    /// Frame index, arrival, server latency, in arrival order.
    received: Vec<(u64, Instant, f64)>,
    sent: Sent,
    /// The resampler's delay, seconds.
    delay: f64,
    /// The first frame still needed.
    next_frame: u64,
    /// When the first connection's audio started: real-time pacing keeps to it.
    start: Option<Instant>,
    /// The last snapshot the server sent (its data and next frame): where the session
    /// goes on after a drain, or after its server dies.
    snapshot: Option<(Vec<u8>, u64)>,
}

/// Streams `source` at the config's rate, channels and encoding, and collects what comes
/// back; the frames expected are those owed for the audio actually sent. Audio in memory
/// survives a failed or drained connection: the session reconnects (up to
/// `opts.max_reconnects` times) and resumes, by its token on the same server after a
/// failure, by the drain's snapshot on the next target after a drain.
pub async fn run_source(
    opts: &SessionOptions,
    source: Source,
    mut on_frame: impl FnMut(&Frame, &[String]),
) -> SessionResult {
    let rate = opts.config.sample_rate;
    // Audio in memory is owed its frames whether or not it all got sent (a failed session
    // misses the rest); a stream is owed those of what it delivered.
    let (pcm, mut reader) = match source {
        Source::Memory(pcm) => (Some(pcm), None),
        Source::Reader(r) => (None, Some(r)),
    };
    let intended = pcm.as_ref().map(|p| p.frames());
    let targets: Vec<&Target> = std::iter::once(&opts.target).chain(&opts.others).collect();
    let mut g = Gathered {
        result: SessionResult::default(),
        received: Vec::new(),
        sent: Sent::default(),
        delay: 0.0,
        next_frame: 0,
        start: None,
        snapshot: None,
    };
    let (mut at, mut resume) = (0usize, None::<ResumeWith>);
    let mut drop_after = opts.drop_after;
    loop {
        let source = match (&pcm, reader.take()) {
            (Some(p), _) => Source::Memory(Arc::clone(p)),
            (None, Some(r)) => Source::Reader(r),
            (None, None) => break,
        };
        let mut config = opts.config.clone();
        config.resume = resume.take();
        let outcome = connection(
            opts,
            targets[at],
            &config,
            source,
            drop_after.take(),
            &mut g,
            &mut on_frame,
        )
        .await;
        match outcome {
            Outcome::Over => break,
            Outcome::Reconnect { to, resume: r } => {
                if g.result.reconnects >= opts.max_reconnects || pcm.is_none() {
                    break;
                }
                g.result.reconnects += 1;
                g.result.error = None;
                at = to % targets.len();
                resume = Some(r);
            }
            Outcome::Fallback { to, resume: r } => {
                g.result.error = None;
                at = to % targets.len();
                resume = Some(r);
            }
        }
    }
    let Gathered {
        mut result,
        received,
        sent,
        delay,
        ..
    } = g;
    let frame_bytes = opts.config.channels.max(1) as usize * if opts.config.float { 4 } else { 2 };
    if let Some(e) = sent.read_error {
        result.error.get_or_insert(e);
    }
    if sent.trailing > 0 {
        result.warnings.push(format!(
            "the audio ended {} bytes into a sample frame of {frame_bytes} bytes; those bytes were not sent",
            sent.trailing
        ));
    }
    result.expected = frame_count(intended.unwrap_or(sent.frames), rate, opts.config.fps);
    result.audio_seconds = sent.frames as f64 / f64::from(rate);
    let sends = sent.sends;
    let first_send = sends.first().map(|s| s.1);
    for (index, at, server) in &received {
        result.indices.push(*index);
        result.server_latency.push(*server);
        let need = samples_needed(
            *index,
            rate,
            opts.config.fps,
            result.look_ahead_ms / 1000.0,
            delay,
        )
        .min(intended.unwrap_or(sent.frames));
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

/// Error codes that mean the connection failed rather than the session: worth a resume
/// by token. An INTERNAL without facestream's reason came from a proxy between (nginx
/// resets the stream so when its upstream dies), not from the server.
fn connection_failed(code: &str, reason: Option<&str>) -> bool {
    matches!(
        code,
        "DROPPED" | "TRANSPORT" | "Unknown" | "Cancelled" | "Unavailable" | "close 1006"
    ) || (code == "Internal" && reason.is_none())
}

/// A resume by token can reach the server before it has seen the old connection fail;
/// this many tries, `RETRY_GAP` apart, give it time.
const TOKEN_TRIES: u32 = 10;
const RETRY_GAP: Duration = Duration::from_millis(200);

/// One connection: open it (retrying a token the server does not know yet), send the
/// audio from where the server has it, and gather what comes back.
async fn connection(
    opts: &SessionOptions,
    target: &Target,
    config: &ClientConfig,
    source: Source,
    drop_after: Option<f64>,
    g: &mut Gathered,
    on_frame: &mut impl FnMut(&Frame, &[String]),
) -> Outcome {
    let rate = opts.config.sample_rate;
    let mut tries = 0;
    let (conn, started) = loop {
        tries += 1;
        let mut conn = match conn::open(target, config).await {
            Ok(c) => c,
            Err(e) if config.resume.is_some() && tries < TOKEN_TRIES => {
                let _ = e;
                tokio::time::sleep(RETRY_GAP).await;
                continue;
            }
            Err(e) => {
                if let Some(o) = fallback(opts, target, config, g) {
                    return o;
                }
                g.result.error = Some(error_chain(&e));
                return Outcome::Over;
            }
        };
        // Audio goes once the server has said where the session stands.
        match conn.rx.recv().await {
            Some((_, ev @ Event::Started { .. })) => break (conn, ev),
            Some((
                _,
                Event::Error {
                    code,
                    reason,
                    message,
                },
            )) => {
                // The token's server may not have seen the old connection fail yet, or
                // be dying (its socket still takes a connection, then resets it).
                let retry = config.resume.as_ref().is_some_and(|r| r.token.is_some())
                    && (reason.as_deref() == Some("RESUME_TOKEN_UNKNOWN")
                        || connection_failed(&code, reason.as_deref()));
                if retry && tries < TOKEN_TRIES {
                    tokio::time::sleep(RETRY_GAP).await;
                    continue;
                }
                if retry {
                    if let Some(o) = fallback(opts, target, config, g) {
                        return o;
                    }
                }
                g.result.refused = refused(&code, reason.as_deref()) && g.received.is_empty();
                g.result.error = Some(error_text(&code, reason.as_deref(), &message));
                return Outcome::Over;
            }
            _ => {
                if let Some(o) = fallback(opts, target, config, g) {
                    return o;
                }
                g.result.error = Some("connection closed before the session started".into());
                return Outcome::Over;
            }
        }
    };
    let conn::Conn { tx, mut rx } = conn;
    let mut token = String::new();
    let mut offset = 0;
    if let Event::Started {
        session_id,
        channels,
        look_ahead_ms,
        resampler_delay_ms,
        resume_token,
        audio_samples,
        ..
    } = started
    {
        g.result.session_id.get_or_insert(session_id);
        g.result.channels = channels;
        g.result.look_ahead_ms = look_ahead_ms;
        g.delay = resampler_delay_ms / 1000.0;
        token = resume_token;
        offset = audio_samples;
    }
    let frame_bytes = opts.config.channels.max(1) as usize * if opts.config.float { 4 } else { 2 };
    let chunk_frames = ((opts.chunk_ms / 1000.0 * f64::from(rate)).round() as usize).max(1);
    let chunk_bytes = chunk_frames * frame_bytes;
    let realtime = opts.realtime;
    let start = *g.start.get_or_insert_with(Instant::now);
    let per_sample = 1.0 / f64::from(rate);
    // What was sent past the server's point is sent again.
    g.sent.sends.retain(|(end, _)| *end <= offset);
    g.sent.frames = offset;
    let already = std::mem::take(&mut g.sent);
    let sender = tokio::spawn(async move {
        let mut sent = already;
        match source {
            Source::Memory(pcm) => {
                let from = (offset as usize * frame_bytes).min(pcm.bytes.len());
                for c in pcm.bytes[from..].chunks(chunk_bytes) {
                    if realtime {
                        let due = start + Duration::from_secs_f64(sent.frames as f64 * per_sample);
                        sleep_until(due.into()).await;
                    }
                    if drop_after.is_some_and(|d| sent.frames as f64 * per_sample >= d) {
                        let _ = tx.send(Outgoing::Drop).await;
                        return sent;
                    }
                    sent.frames += (c.len() / frame_bytes) as u64;
                    sent.sends.push((sent.frames, Instant::now()));
                    if tx.send(Outgoing::Audio(c.to_vec())).await.is_err() {
                        return sent;
                    }
                }
            }
            Source::Reader(mut reader) => {
                use tokio::io::AsyncReadExt;
                let mut buf = vec![0u8; chunk_bytes];
                let mut filled = 0;
                loop {
                    let n = match reader.read(&mut buf[filled..]).await {
                        Ok(n) => n,
                        Err(e) => {
                            sent.read_error = Some(format!("reading the audio failed: {e}"));
                            break;
                        }
                    };
                    filled += n;
                    // A chunk goes once it holds `chunk_ms` of audio, or at the end.
                    let whole = filled / frame_bytes * frame_bytes;
                    if n == 0 || filled == buf.len() {
                        if whole > 0 {
                            sent.frames += (whole / frame_bytes) as u64;
                            sent.sends.push((sent.frames, Instant::now()));
                            if tx
                                .send(Outgoing::Audio(buf[..whole].to_vec()))
                                .await
                                .is_err()
                            {
                                return sent;
                            }
                            buf.copy_within(whole..filled, 0);
                            filled -= whole;
                        }
                        if n == 0 {
                            sent.trailing = filled;
                            break;
                        }
                    }
                }
            }
        }
        let _ = tx.send(Outgoing::End).await;
        sent
    });
    // After a failed connection: the same server, by the token (if it gave one).
    let by_token = |from_frame| {
        if token.is_empty() {
            return Outcome::Over;
        }
        Outcome::Reconnect {
            to: opts_index(opts, target),
            resume: ResumeWith {
                token: Some(token.clone()),
                snapshot: None,
                from_frame,
            },
        }
    };
    // Going on from a snapshot older than the last frame received, the server sends the
    // frames from the snapshot's on again: those this session has are not counted twice.
    let resent_below = match &config.resume {
        Some(r) if r.snapshot.is_some() => g.next_frame,
        _ => 0,
    };
    let mut drained = false;
    let mut outcome = Outcome::Over;
    while let Some((at, ev)) = rx.recv().await {
        match ev {
            Event::Started { .. } => {}
            Event::Frame(f) if f.index < resent_below => {}
            Event::Frame(f) => {
                on_frame(&f, &g.result.channels);
                g.next_frame = g.next_frame.max(f.index + 1);
                g.received.push((f.index, at, f.latency));
            }
            Event::Snapshot {
                data, next_frame, ..
            } => g.snapshot = Some((data, next_frame)),
            Event::Ended {
                frames,
                audio_seconds,
                reason,
            } => {
                g.result.ended = Some((frames, audio_seconds));
                if reason == "completed" {
                    break;
                }
                drained = reason == "draining";
                // Every frame the server owed came, but the session was cut short: the
                // error that follows says why (this stands if none comes).
                g.result.error = Some(format!(
                    "the server ended the session early ({reason}) after {audio_seconds:.2} s of audio"
                ));
            }
            Event::Error {
                code,
                reason,
                message,
            } => {
                g.result.refused = refused(&code, reason.as_deref()) && g.received.is_empty();
                g.result.error = Some(error_text(&code, reason.as_deref(), &message));
                if let (true, Some((data, from_frame))) = (drained, g.snapshot.clone()) {
                    outcome = Outcome::Reconnect {
                        to: opts_index(opts, target) + 1,
                        resume: ResumeWith {
                            token: None,
                            snapshot: Some(data),
                            from_frame,
                        },
                    };
                } else if !drained && connection_failed(&code, reason.as_deref()) {
                    outcome = by_token(g.next_frame);
                }
                break;
            }
            Event::Closed => {
                if g.result.ended.is_none() {
                    g.result.error = Some("connection closed before the session ended".into());
                    outcome = by_token(g.next_frame);
                }
                break;
            }
        }
    }
    drop(rx);
    if g.result.error.is_some() {
        sender.abort();
    }
    g.sent = sender.await.unwrap_or_default();
    if matches!(outcome, Outcome::Reconnect { .. }) {
        g.result.ended = None;
    }
    outcome
}

/// When a resume by token found no server that knows the token (it died, or came back
/// without it): the session's last snapshot, on the next target.
fn fallback(
    opts: &SessionOptions,
    target: &Target,
    config: &ClientConfig,
    g: &Gathered,
) -> Option<Outcome> {
    let by_token = config.resume.as_ref().is_some_and(|r| r.token.is_some());
    let (data, from_frame) = g.snapshot.clone().filter(|_| by_token)?;
    Some(Outcome::Fallback {
        to: opts_index(opts, target) + 1,
        resume: ResumeWith {
            token: None,
            snapshot: Some(data),
            from_frame,
        },
    })
}

/// Where `target` is in the session's list (the first, then `others`).
fn opts_index(opts: &SessionOptions, target: &Target) -> usize {
    if *target == opts.target {
        return 0;
    }
    opts.others
        .iter()
        .position(|t| t == target)
        .map_or(0, |i| i + 1)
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

//! The driver both transports share: admission, the config, then frames as audio
//! arrives, timeouts, the drain, snapshots and the end; metrics as it goes.

use std::sync::Arc;
use std::time::{Duration, Instant};

use futures::{Stream, StreamExt};
use tokio::sync::{mpsc, OwnedSemaphorePermit};

use super::messages::{
    ClientMessage, EndReason, FrameOut, ServerMessage, SessionEnded, SessionStarted, Transport,
};
use super::parked::{take_back, ParkedSession};
use super::service::Service;
use super::snapshot::{check_snapshot_interval, seal, snapshot_every};
use super::state::Session;
use super::validate::validate;
use crate::error::{Error, ErrorKind, Reason};
use crate::metrics as m;
use crate::resume;

/// How [`stream_frames`] ended a session whose frames are all sent: the reason, and the
/// error that follows `ended` for every reason but completion.
pub(super) struct Ending {
    /// What `ended` says.
    pub(super) reason: EndReason,
    /// What follows `ended`: none after a completed session.
    pub(super) error: Option<Error>,
    /// Whether a snapshot goes before `ended` (a drain of a session that can resume
    /// elsewhere: its last frames are left to the resumed session, not padded).
    pub(super) snapshot: bool,
}

/// Counts the session in `facestream_active_sessions` while it lives and holds its
/// place under the session limit; both are given back on drop, however the session ends.
pub(super) struct Admission {
    pub(super) _permit: OwnedSemaphorePermit,
    pub(super) transport: &'static str,
    pub(super) model: String,
}

impl Admission {
    pub(super) fn new(permit: OwnedSemaphorePermit, transport: Transport, model: &str) -> Self {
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

/// How a session ended, for `facestream_sessions_total{outcome}`.
pub(super) fn outcome(e: &Error) -> &'static str {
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
pub(super) struct ClientGone;

/// Longest a refused caller's first message is waited for before its refusal is sent.
const REFUSAL_GRACE: Duration = Duration::from_secs(1);

/// How a session past `--max-session-secs` ends.
fn max_duration(service: &Service) -> Ending {
    Ending {
        reason: EndReason::MaxDuration,
        error: Some(Error::deadline(format!(
            "the session reached its maximum length of {} s; start a new one",
            service.limits.max_session.unwrap_or_default().as_secs_f64()
        ))),
        snapshot: false,
    }
}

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
pub(super) enum SendFailed {
    /// The transport is gone (the client disconnected).
    Gone,
    /// The client took nothing for the send timeout.
    Stalled,
}

pub(super) async fn send_within(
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
                ))
                .because(Reason::ClientNotReading)))
            }
        }
    };
}

pub(super) async fn run<S>(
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
    // config timeout's hold on a connection. On gRPC the refusal does wait for the
    // client's first message, at most REFUSAL_GRACE: a client writes its config as the
    // call opens, and that write is then done when the status comes. grpcio's asyncio
    // client reports a write that meets an ended call as INTERNAL "Internal error from
    // Core" in place of the server's status (grpc/grpc#36066), which a refusal sent
    // before the config raced into for one client in four. A WebSocket is refused at
    // once: a client streaming audio after its config would have its socket reset under
    // the close frame.
    let tenant = match service.authenticate(key.as_deref()) {
        Ok(t) => t,
        Err(e) => {
            if transport == Transport::Grpc {
                let grace = REFUSAL_GRACE.min(service.limits.config_timeout);
                let _ = tokio::time::timeout(grace, inbound.next()).await;
            }
            return Ok(Err(e));
        }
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
    let token = resumable.then(|| resume::new_token_of(service.replica()));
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

pub(super) fn metrics_for(session: &mut Session, transport: Transport) {
    let seconds = session.audio_seconds();
    m::add_audio_seconds(
        transport.label(),
        &session.model.name,
        seconds - session.audio_reported,
    );
    session.audio_reported = seconds;
}

/// When a session asked for snapshots as it goes (`snapshot_interval_ms`), the next.
pub(super) struct Interval<'a> {
    /// Frames from one to the next.
    pub(super) every: u64,
    /// The frame count that calls for the next one.
    pub(super) next: u64,
    /// What the snapshot body names (the session's id and tenant).
    pub(super) id: &'a str,
    pub(super) tenant: &'a str,
}

pub(super) async fn stream_frames<S>(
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
        // A client whose audio is always waiting (sent faster than it is animated) would
        // never let the timeout below fire: the length limit is also checked here.
        let msg = if session_end.is_some_and(|e| tokio::time::Instant::now() >= e) {
            ending = Some(max_duration(service));
            None
        } else {
            tokio::select! {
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
                        ending = Some(max_duration(service));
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
            }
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

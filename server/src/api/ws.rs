//! WebSocket at `GET /v1/animate`: the Animate session with JSON text control messages
//! and binary audio (PROTOCOL.md has the wire format byte by byte). Frames go back as
//! JSON text, or as binary serialized `AnimateResponse`s when the config asks.

use std::sync::atomic::{AtomicBool, AtomicU16, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use axum::extract::ws::{CloseFrame, Message, WebSocket};
use facestream_proto::ws as wire;
use futures::{SinkExt, StreamExt};
use prost::Message as _;
use tokio::sync::mpsc;

use super::convert;
use crate::dsp::pcm::Encoding;
use crate::error::Error;
use crate::session::Service;
use crate::session::{
    self, ClientMessage, ControlRequest, FrameOut, OutputUpdate, Rig, ServerMessage, SessionConfig,
    Transport,
};

fn controls(c: wire::Controls) -> ControlRequest {
    ControlRequest {
        multipliers: c.multipliers.into_iter().collect(),
        offsets: c.offsets.into_iter().collect(),
        clamp: c.clamp,
    }
}

/// Enum names are accepted as the proto spells them (`AUDIO_ENCODING_PCM_S16LE`) or
/// without their prefix, in any case (`pcm_s16le`).
fn enum_name(value: &str, prefix: &str) -> String {
    let upper = value.to_ascii_uppercase();
    upper
        .strip_prefix(prefix)
        .map(str::to_owned)
        .unwrap_or(upper)
}

fn parse_config(c: wire::Config) -> Result<(SessionConfig, bool), Error> {
    let encoding = match c
        .encoding
        .as_deref()
        .map(|v| enum_name(v, "AUDIO_ENCODING_"))
    {
        None => None,
        Some(v) if v == "PCM_S16LE" || v == "S16LE" => Some(Encoding::S16le),
        Some(v) if v == "PCM_F32LE" || v == "F32LE" => Some(Encoding::F32le),
        Some(v) if v == "UNSPECIFIED" => None,
        Some(v) => {
            return Err(Error::invalid(format!(
                "config.encoding {:?} is not pcm_s16le or pcm_f32le",
                crate::error::truncate(&v)
            )))
        }
    };
    let rig = match c.rig.as_deref().map(|v| enum_name(v, "OUTPUT_RIG_")) {
        None => Rig::FaceWarehouse46,
        Some(v) if v == "FACEWAREHOUSE_46" || v == "UNSPECIFIED" => Rig::FaceWarehouse46,
        Some(v) if v == "ARKIT_52" => Rig::Arkit52,
        Some(v) => {
            return Err(Error::invalid(format!(
                "config.rig {:?} is not facewarehouse_46 or arkit_52",
                crate::error::truncate(&v)
            )))
        }
    };
    let protobuf = match c
        .frame_encoding
        .as_deref()
        .map(|v| enum_name(v, "FRAME_ENCODING_"))
    {
        None => false,
        Some(v) if v == "JSON" || v == "UNSPECIFIED" => false,
        Some(v) if v == "PROTOBUF" => true,
        Some(v) => {
            return Err(Error::invalid(format!(
                "config.frame_encoding {:?} is not json or protobuf",
                crate::error::truncate(&v)
            )))
        }
    };
    let snapshot = if c.resume_snapshot.is_empty() {
        Vec::new()
    } else {
        use base64::Engine as _;
        // Checked before decoding: a base64 text is 4/3 of its bytes.
        if c.resume_snapshot.len() > crate::resume::MAX_SNAPSHOT_BYTES / 3 * 4 + 4 {
            return Err(Error::invalid(format!(
                "config.resume_snapshot is longer than a snapshot can be ({} bytes)",
                crate::resume::MAX_SNAPSHOT_BYTES
            )));
        }
        base64::engine::general_purpose::STANDARD
            .decode(c.resume_snapshot.as_bytes())
            .map_err(|e| Error::invalid(format!("config.resume_snapshot is not base64: {e}")))?
    };
    let resume = convert::resume(c.resume_token, snapshot, c.resume_from_frame)?;
    let config = SessionConfig {
        resume,
        snapshot_interval_ms: c.snapshot_interval_ms,
        sample_rate: c.sample_rate,
        encoding,
        channels: c.channels,
        fps: c.fps,
        model: c.model,
        rig,
        smoothing: c.smoothing,
        output: c.output.map(controls).unwrap_or_default(),
        client_label: c.client_label,
    };
    Ok((config, protobuf))
}

/// One incoming WebSocket message as a session message; `None` skips it (ping, pong).
fn decode(msg: Message, protobuf: &AtomicBool) -> Option<Result<ClientMessage, Error>> {
    match msg {
        Message::Binary(pcm) => Some(Ok(ClientMessage::Audio(pcm))),
        Message::Text(text) => Some(match serde_json::from_str::<wire::ClientText>(text.as_str()) {
            Ok(wire::ClientText::Config(c)) => parse_config(c).map(|(config, pb)| {
                protobuf.store(pb, Ordering::SeqCst);
                ClientMessage::Config(config)
            }),
            Ok(wire::ClientText::End(_)) => Ok(ClientMessage::End),
            Ok(wire::ClientText::Update(u)) => Ok(ClientMessage::Update(OutputUpdate {
                output: u.output.map(controls),
                smoothing: u.smoothing,
            })),
            // serde's message quotes the client's field names and values: cut to a size
            // that still names the field expected.
            Err(e) => Err(Error::invalid(format!(
                "bad control message ({}); text messages are JSON with \"type\": \"config\", \"update\" or \"end\"",
                crate::error::truncate_to(&e.to_string(), 240)
            ))),
        }),
        // Close ends the inbound stream before decoding (see `serve_socket`).
        Message::Ping(_) | Message::Pong(_) | Message::Close(_) => None,
    }
}

/// A frame as the wire (and the frame files) carry it, with its latency.
pub fn frame(f: &FrameOut, latency: f64) -> wire::Frame<'_> {
    let [w, x, y, z] = f.rotation;
    let [yaw, pitch, roll] = f.head_angles;
    wire::Frame {
        index: f.index,
        timestamp: f.timestamp,
        rotation: wire::Rotation { w, x, y, z },
        weights: std::borrow::Cow::Borrowed(&f.weights),
        head_angles: wire::HeadAngles { yaw, pitch, roll },
        latency,
    }
}

/// A session message as the JSON text the client reads.
pub fn text(msg: &ServerMessage) -> String {
    use std::borrow::Cow;
    let text = match msg {
        ServerMessage::Started(s) => wire::ServerText::Started(wire::Started {
            session_id: Cow::Borrowed(&s.session_id),
            model: Cow::Borrowed(&s.model),
            channels: Cow::Borrowed(&*s.channels),
            fps: s.fps,
            look_ahead_ms: s.look_ahead_ms,
            resampler_delay_ms: s.resampler_delay_ms,
            sample_rate: s.sample_rate,
            resume_token: Cow::Borrowed(&s.resume_token),
            resumed: s.resumed,
            next_frame: s.next_frame,
            audio_samples: s.audio_samples,
        }),
        ServerMessage::Snapshot(snap) => {
            use base64::Engine as _;
            wire::ServerText::Snapshot(wire::Snapshot {
                data: Cow::Owned(base64::engine::general_purpose::STANDARD.encode(&snap.data)),
                next_frame: snap.next_frame,
                audio_samples: snap.audio_samples,
            })
        }
        ServerMessage::Frame(f) => {
            wire::ServerText::Frame(frame(f, f.finish_latency(Transport::WebSocket)))
        }
        ServerMessage::Ended(e) => wire::ServerText::Ended(wire::Ended {
            frames: e.frames,
            audio_seconds: e.audio_seconds,
            reason: Cow::Borrowed(e.reason.name()),
        }),
    };
    serde_json::to_string(&text).expect("the server's messages serialise")
}

/// An error as the JSON text the client reads.
fn error_text(e: &Error) -> String {
    use std::borrow::Cow;
    serde_json::to_string(&wire::ServerText::Error(wire::ErrorText {
        code: Cow::Borrowed(convert::code_name(e.kind)),
        reason: Cow::Borrowed(e.reason.name()),
        message: Cow::Borrowed(&e.message),
    }))
    .expect("an error serialises")
}

/// What a failed read means for the session, and the close code it asks for (0: the
/// error's own): a protocol violation (1002), text that is not UTF-8 (1007) or an
/// oversized message (INVALID_ARGUMENT, 4400) ends it with an error; anything else means
/// the connection is gone (CANCELLED).
fn read_error(e: axum::Error, max_message: usize) -> (u16, Error) {
    use tungstenite::error::Error as WsError;
    let e = e.into_inner();
    match e.downcast_ref::<WsError>() {
        Some(WsError::Capacity(c)) => (
            0,
            Error::invalid(format!("message larger than {max_message} bytes: {c}")),
        ),
        Some(WsError::Utf8(detail)) => (
            1007,
            Error::invalid(format!(
                "a text message is not UTF-8 ({}); audio goes in binary messages",
                crate::error::truncate(detail)
            )),
        ),
        // The peer's TCP connection ended without a close frame: it is gone (a network
        // failure, a killed process), not a client breaking the protocol.
        Some(WsError::Protocol(
            tungstenite::error::ProtocolError::ResetWithoutClosingHandshake,
        )) => (
            0,
            Error::cancelled("the connection ended without a close frame"),
        ),
        Some(WsError::Protocol(p)) => (
            1002,
            Error::invalid(format!("WebSocket protocol violation: {p}")),
        ),
        _ => (0, Error::cancelled(format!("the connection failed: {e}"))),
    }
}

fn millis(d: Duration) -> u64 {
    u64::try_from(d.as_millis()).unwrap_or(u64::MAX)
}

/// A close frame's reason: RFC 6455 leaves 123 bytes of the control frame's 125 for it,
/// and a peer refuses the whole frame when it is longer, so the message is cut to that on
/// a character boundary (the ellipsis included).
fn close_reason(message: &str) -> String {
    const MAX_REASON_BYTES: usize = 123;
    crate::error::truncate_to(message, MAX_REASON_BYTES - '…'.len_utf8())
}

/// How long the server goes on reading (and discarding) after its close frame, waiting
/// for the client's: under the shutdown's ending grace, so a drained session's
/// connection is gone before the server stops.
pub(crate) const CLOSE_HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(3);

/// Runs one WebSocket session to its end.
pub async fn serve_socket(
    socket: WebSocket,
    service: Arc<Service>,
    max_message: usize,
    key: Option<String>,
) {
    let (mut sink, mut stream) = socket.split();
    let protobuf = Arc::new(AtomicBool::new(false));
    let flag = Arc::clone(&protobuf);
    // The close code a protocol error asks for (1002, 1007), if one ended the input.
    let violation = Arc::new(AtomicU16::new(0));
    let seen = Arc::clone(&violation);
    // A client that stops reading cannot answer a ping, however much its kernel buffers
    // of what is sent to it: the writer pings every send timeout and gives the session
    // up when no pong has come for twice that (its last ping unanswered a whole send
    // timeout). Milliseconds after `opened` of the last pong.
    let opened = std::time::Instant::now();
    let answered = Arc::new(AtomicU64::new(0));
    let pong = Arc::clone(&answered);
    let send_timeout = service.limits.send_timeout;
    // Borrowed, so the socket can still be read once the session is over (below).
    let inbound = (&mut stream)
        // A close frame ends the session's input, as the end of a gRPC stream does: the
        // driver takes it as the end of audio (though the frames still owed can no longer
        // reach a client that has closed).
        .take_while(|m| std::future::ready(!matches!(m, Ok(Message::Close(_)))))
        .inspect(move |m| {
            if let Ok(Message::Pong(_)) = m {
                pong.store(millis(opened.elapsed()), Ordering::Relaxed);
            }
        })
        .map(move |m| match m {
            Ok(msg) => decode(msg, &flag),
            Err(e) => {
                let (code, e) = read_error(e, max_message);
                seen.store(code, Ordering::SeqCst);
                Some(Err(e))
            }
        })
        .filter_map(std::future::ready);
    let (tx, mut rx) = mpsc::channel(64);
    let driver = session::drive(service, Transport::WebSocket, key, Box::pin(inbound), tx);
    let writer = async move {
        // A session ended by the drain closes with 1001 ("going away"), after its error.
        let mut drained = false;
        let mut ping =
            tokio::time::interval_at(tokio::time::Instant::now() + send_timeout, send_timeout);
        ping.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            let msg = tokio::select! {
                m = rx.recv() => match m {
                    Some(m) => m,
                    None => break,
                },
                _ = ping.tick() => {
                    let last = Duration::from_millis(answered.load(Ordering::Relaxed));
                    if opened.elapsed().saturating_sub(last) > 2 * send_timeout {
                        // Not reading: dropping the receiver ends the session as a
                        // client that is gone, and frees its place.
                        tracing::info!(send_timeout_secs = send_timeout.as_secs_f64(), "WebSocket client answers no ping: it is not reading; session closed");
                        return false;
                    }
                    if sink.send(Message::Ping(Default::default())).await.is_err() {
                        return false;
                    }
                    continue;
                }
            };
            if let Ok(ServerMessage::Ended(e)) = &msg {
                drained = e.reason == session::EndReason::Draining;
            }
            let sent = match msg {
                Ok(m) if protobuf.load(Ordering::SeqCst) => {
                    sink.send(Message::Binary(
                        convert::response(&m, Transport::WebSocket)
                            .encode_to_vec()
                            .into(),
                    ))
                    .await
                }
                Ok(m) => sink.send(Message::Text(text(&m).into())).await,
                Err(e) => {
                    let _ = sink.send(Message::Text(error_text(&e).into())).await;
                    let reason = close_reason(&e.message);
                    let close = CloseFrame {
                        code: match violation.load(Ordering::SeqCst) {
                            0 if drained => 1001,
                            0 => convert::ws_close_code(e.kind),
                            code => code,
                        },
                        reason: reason.into(),
                    };
                    return sink.send(Message::Close(Some(close))).await.is_ok();
                }
            };
            if sent.is_err() {
                return false;
            }
        }
        sink.send(Message::Close(Some(CloseFrame {
            code: 1000,
            reason: "session ended".into(),
        })))
        .await
        .is_ok()
    };
    let ((), closed) = tokio::join!(driver, writer);
    if closed {
        // RFC 6455's closing handshake: the server reads until the client's close frame
        // (or the end of the stream) before it drops the connection. A socket closed with
        // unread input (audio the client sent before it saw our close) is reset rather
        // than closed, and a reset throws away what is still queued to send: the last
        // frames, `snapshot`, `ended` and the close frame itself, whenever the client
        // (or a proxy before it) reads slower than the server wrote.
        let _ = tokio::time::timeout(CLOSE_HANDSHAKE_TIMEOUT, async {
            while let Some(Ok(m)) = stream.next().await {
                if matches!(m, Message::Close(_)) {
                    break;
                }
            }
        })
        .await;
    }
}

#[cfg(test)]
mod properties {
    use super::*;
    use proptest::prelude::*;

    const FIELDS: &[&str] = &[
        "type",
        "sample_rate",
        "encoding",
        "channels",
        "fps",
        "model",
        "rig",
        "smoothing",
        "frame_encoding",
        "client_label",
        "output",
        "multipliers",
        "offsets",
        "clamp",
    ];

    /// JSON values of every kind, nested, with keys that are mostly the protocol's own.
    fn json() -> impl Strategy<Value = serde_json::Value> {
        let leaf = prop_oneof![
            Just(serde_json::Value::Null),
            any::<bool>().prop_map(Into::into),
            any::<i64>().prop_map(Into::into),
            any::<f64>().prop_map(
                |f| serde_json::Number::from_f64(f).map_or(serde_json::Value::Null, Into::into)
            ),
            "[a-z_]{0,12}".prop_map(Into::into),
            "config|update|end|frame".prop_map(Into::into),
            ".{0,300}".prop_map(Into::into),
        ];
        let key = prop_oneof![
            4 => proptest::sample::select(FIELDS).prop_map(str::to_owned),
            1 => ".{0,300}",
        ];
        leaf.prop_recursive(3, 24, 6, move |inner| {
            prop_oneof![
                proptest::collection::vec(inner.clone(), 0..4).prop_map(Into::into),
                proptest::collection::btree_map(key.clone(), inner, 0..6)
                    .prop_map(|m| serde_json::Value::Object(m.into_iter().collect())),
            ]
        })
    }

    fn check(msg: Message) -> Result<(), TestCaseError> {
        let flag = AtomicBool::new(false);
        if let Some(Err(e)) = decode(msg, &flag) {
            prop_assert_eq!(e.kind, crate::error::ErrorKind::InvalidArgument);
            prop_assert!(!e.message.is_empty());
            prop_assert!(
                e.message.len() <= 400,
                "an unbounded echo: {} bytes",
                e.message.len()
            );
        }
        Ok(())
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(3_000))]

        /// Whatever text arrives, the parser gives a message or a short INVALID_ARGUMENT.
        #[test]
        fn any_text_is_a_message_or_a_short_clear_error(text in ".{0,400}") {
            check(Message::Text(text.into()))?;
        }

        #[test]
        fn any_json_is_a_message_or_a_short_clear_error(
            mut value in json(),
            kind in "config|update|end|frame",
        ) {
            if let serde_json::Value::Object(m) = &mut value {
                m.insert("type".into(), kind.into());
            }
            check(Message::Text(value.to_string().into()))?;
        }

        #[test]
        fn any_binary_message_is_audio(bytes in proptest::collection::vec(any::<u8>(), 0..64)) {
            let flag = AtomicBool::new(false);
            prop_assert!(matches!(decode(Message::Binary(bytes.into()), &flag), Some(Ok(ClientMessage::Audio(_)))));
        }
    }

    #[test]
    fn close_reasons_fit_a_control_frame_whatever_the_text() {
        for text in [
            "x".repeat(500),
            "é".repeat(200),
            format!("unknown field `{}`", "ключ€🙂".repeat(30)),
            "short".to_owned(),
        ] {
            let reason = close_reason(&text);
            assert!(reason.len() <= 123, "{} bytes", reason.len());
            assert!(text.starts_with(reason.trim_end_matches('…')));
            if text.len() > 123 {
                assert!(
                    reason.len() > 115,
                    "cut more than it must: {}",
                    reason.len()
                );
            }
        }
    }

    #[test]
    fn a_connection_that_ends_without_a_close_frame_is_gone_not_a_violation() {
        use tungstenite::error::{Error as WsError, ProtocolError};
        let reset = axum::Error::new(WsError::Protocol(
            ProtocolError::ResetWithoutClosingHandshake,
        ));
        let (code, e) = read_error(reset, 1024);
        assert_eq!((code, e.kind), (0, crate::error::ErrorKind::Cancelled));
        let violation = axum::Error::new(WsError::Protocol(ProtocolError::NonZeroReservedBits));
        assert_eq!(read_error(violation, 1024).0, 1002);
    }
}

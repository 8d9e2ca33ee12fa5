//! One connection to a server, either transport, as channels: [`Outgoing`] audio in,
//! [`Event`]s out, each stamped with the instant it was received.

use std::sync::{Arc, Mutex};
use std::time::Instant;

use anyhow::{bail, Context};
use facestream_proto::v1 as pb;
use futures::{SinkExt, StreamExt};
use prost::Message as _;
use tokio::sync::mpsc;
use tokio_tungstenite::tungstenite::{self, client::IntoClientRequest, Message};

pub use crate::tls::Tls;

/// Where to connect: `grpc://HOST:PORT`, `ws://HOST:PORT/v1/animate`, or their TLS forms
/// `grpcs://` and `wss://`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Target {
    Grpc {
        /// As tonic takes it: `http://HOST:PORT` or `https://HOST:PORT`.
        uri: String,
        /// Set for `grpcs://`: the roots the server's certificate is checked against.
        tls: Option<Tls>,
    },
    WebSocket {
        url: String,
        /// Set for `wss://`.
        tls: Option<Tls>,
    },
}

/// gRPC's conventional port when the URL gives none; TLS forms default to 443, where
/// TLS terminators listen.
const GRPC_PORT: u16 = 50051;

impl std::str::FromStr for Target {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> anyhow::Result<Self> {
        let url = url::Url::parse(s).with_context(|| format!("--target {s:?} is not a URL"))?;
        let host = || -> anyhow::Result<String> {
            let h = url.host_str().context("--target needs a host")?;
            // An IPv6 literal keeps its brackets in a URI.
            Ok(if h.contains(':') && !h.starts_with('[') {
                format!("[{h}]")
            } else {
                h.to_owned()
            })
        };
        match url.scheme() {
            "grpc" | "http" => Ok(Target::Grpc {
                uri: format!("http://{}:{}", host()?, url.port().unwrap_or(GRPC_PORT)),
                tls: None,
            }),
            "grpcs" | "https" => Ok(Target::Grpc {
                uri: format!("https://{}:{}", host()?, url.port().unwrap_or(443)),
                tls: Some(Tls::load(None)?),
            }),
            "ws" | "wss" => {
                let mut u = url.clone();
                if u.path() == "/" || u.path().is_empty() {
                    u.set_path("/v1/animate");
                }
                let tls = if url.scheme() == "wss" {
                    Some(Tls::load(None)?)
                } else {
                    None
                };
                Ok(Target::WebSocket {
                    url: u.to_string(),
                    tls,
                })
            }
            other => bail!("--target scheme {other:?} is not grpc://, grpcs://, ws:// or wss://"),
        }
    }
}

impl Target {
    /// Also trust the PEM certificates in `ca_cert` (a private CA, a self-signed server).
    pub fn with_ca_cert(self, ca_cert: Option<&std::path::Path>) -> anyhow::Result<Self> {
        let Some(path) = ca_cert else {
            return Ok(self);
        };
        let tls = Some(Tls::load(Some(path))?);
        Ok(match self {
            Target::Grpc { uri, tls: Some(_) } => Target::Grpc { uri, tls },
            Target::WebSocket { url, tls: Some(_) } => Target::WebSocket { url, tls },
            plain => bail!("--ca-cert is for grpcs:// and wss:// targets, not {plain}"),
        })
    }
}

impl std::fmt::Display for Target {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Target::Grpc { uri, .. } => write!(
                f,
                "{}",
                uri.replacen("https://", "grpcs://", 1)
                    .replacen("http://", "grpc://", 1)
            ),
            Target::WebSocket { url, .. } => write!(f, "{url}"),
        }
    }
}

/// What the client sends after the config.
#[derive(Debug)]
pub enum Outgoing {
    Audio(Vec<u8>),
    End,
    /// Drops the connection at once, without ending the stream or closing the socket:
    /// what a network failure looks like to the server (`--drop-after-secs`).
    Drop,
}

/// One received frame: the WebSocket schema's own type, whichever transport brought it
/// (the frame files write it as it is, `facestream_proto::output`).
pub type Frame = facestream_proto::ws::Frame<'static>;

#[derive(Debug, Clone)]
pub enum Event {
    Started {
        session_id: String,
        model: String,
        channels: Vec<String>,
        fps: f64,
        /// The model's look-ahead: each frame waits for this much audio past its time.
        look_ahead_ms: f64,
        resampler_delay_ms: f64,
        /// Continues the session if this connection fails (empty: it cannot).
        resume_token: String,
        /// The first frame this stream sends.
        next_frame: u64,
        /// Sample frames the session already has: audio goes from there.
        audio_samples: u64,
    },
    Frame(Frame),
    /// A session's sealed state (at a drain, and every `snapshot_interval_ms` when asked),
    /// to resume it on another replica.
    Snapshot {
        data: Vec<u8>,
        next_frame: u64,
        audio_samples: u64,
    },
    Ended {
        frames: u64,
        audio_seconds: f64,
        /// `completed`, `draining`, `idle`, `max_duration` (the WebSocket names).
        reason: String,
    },
    /// A gRPC status or a WebSocket error message / close code.
    Error {
        code: String,
        /// The server's reason (`RESUME_TOKEN_UNKNOWN`, …; PROTOCOL.md, "Errors"): what a
        /// client acts on. None when the error is the client's own or the transport's.
        reason: Option<String>,
        message: String,
    },
    /// The connection ended without `Ended` or an error.
    Closed,
}

/// Session settings the client sends as its config.
#[derive(Debug, Clone)]
pub struct ClientConfig {
    pub sample_rate: u32,
    pub channels: u32,
    /// f32le when true, s16le otherwise.
    pub float: bool,
    pub fps: f64,
    pub model: String,
    pub smoothing: f32,
    /// Ask for ARKit's 52 blendshapes instead of the model's own channels.
    pub arkit52: bool,
    /// WebSocket only: ask for binary protobuf frames.
    pub protobuf_frames: bool,
    /// Sent as `authorization: Bearer …` when set.
    pub api_key: Option<String>,
    /// Continue an earlier session (set by the session runner on a reconnect).
    pub resume: Option<ResumeWith>,
    /// Ask for a snapshot every this many milliseconds of frames (0: none), to resume
    /// from after a server dies.
    pub snapshot_interval_ms: u32,
}

/// How a config continues an earlier session.
#[derive(Debug, Clone)]
pub struct ResumeWith {
    pub token: Option<String>,
    pub snapshot: Option<Vec<u8>>,
    /// The first frame still needed.
    pub from_frame: u64,
}

pub struct Conn {
    pub tx: mpsc::Sender<Outgoing>,
    pub rx: mpsc::Receiver<(Instant, Event)>,
}

fn pb_config(c: &ClientConfig) -> pb::SessionConfig {
    pb::SessionConfig {
        sample_rate: c.sample_rate,
        encoding: if c.float {
            pb::AudioEncoding::PcmF32le
        } else {
            pb::AudioEncoding::PcmS16le
        } as i32,
        channels: c.channels,
        fps: c.fps,
        model: c.model.clone(),
        rig: if c.arkit52 {
            pb::OutputRig::Arkit52
        } else {
            pb::OutputRig::Facewarehouse46
        } as i32,
        smoothing: c.smoothing,
        frame_encoding: if c.protobuf_frames {
            pb::FrameEncoding::Protobuf
        } else {
            pb::FrameEncoding::Json
        } as i32,
        client_label: "facestream-client".into(),
        output: None,
        resume_token: c
            .resume
            .as_ref()
            .and_then(|r| r.token.clone())
            .unwrap_or_default(),
        resume_snapshot: c
            .resume
            .as_ref()
            .and_then(|r| r.snapshot.clone())
            .unwrap_or_default(),
        resume_from_frame: c.resume.as_ref().map_or(0, |r| r.from_frame),
        snapshot_interval_ms: c.snapshot_interval_ms,
    }
}

fn from_pb(r: pb::AnimateResponse) -> Option<Event> {
    use pb::animate_response::Kind;
    Some(match r.kind? {
        Kind::Started(s) => Event::Started {
            session_id: s.session_id,
            model: s.model,
            channels: s.channels,
            fps: s.fps,
            look_ahead_ms: s.look_ahead_ms,
            resampler_delay_ms: s.resampler_delay_ms,
            resume_token: s.resume_token,
            next_frame: s.next_frame,
            audio_samples: s.audio_samples,
        },
        Kind::Snapshot(s) => Event::Snapshot {
            data: s.data,
            next_frame: s.next_frame,
            audio_samples: s.audio_samples,
        },
        Kind::Frame(f) => {
            let q = f.rotation.unwrap_or_default();
            let a = f.head_angles.unwrap_or_default();
            Event::Frame(Frame {
                index: f.index,
                timestamp: f.timestamp,
                rotation: facestream_proto::ws::Rotation {
                    w: q.w,
                    x: q.x,
                    y: q.y,
                    z: q.z,
                },
                head_angles: facestream_proto::ws::HeadAngles {
                    yaw: a.yaw,
                    pitch: a.pitch,
                    roll: a.roll,
                },
                weights: std::borrow::Cow::Owned(f.weights),
                latency: f.latency,
            })
        }
        Kind::Ended(e) => Event::Ended {
            frames: e.frames,
            audio_seconds: e.audio_seconds,
            reason: match e.reason() {
                pb::EndReason::Completed => "completed",
                pb::EndReason::Draining => "draining",
                pb::EndReason::Idle => "idle",
                pb::EndReason::MaxDuration => "max_duration",
                pb::EndReason::Unspecified => "unspecified",
            }
            .into(),
        },
    })
}

fn from_json(text: &str) -> anyhow::Result<Event> {
    use facestream_proto::ws::ServerText;
    let msg: ServerText = serde_json::from_str(text).with_context(|| {
        format!(
            "server sent a text message this client cannot read: {:?}",
            text.chars().take(200).collect::<String>()
        )
    })?;
    Ok(match msg {
        ServerText::Started(s) => Event::Started {
            session_id: s.session_id.into_owned(),
            model: s.model.into_owned(),
            channels: s.channels.into_owned(),
            fps: s.fps,
            look_ahead_ms: s.look_ahead_ms,
            resampler_delay_ms: s.resampler_delay_ms,
            resume_token: s.resume_token.into_owned(),
            next_frame: s.next_frame,
            audio_samples: s.audio_samples,
        },
        ServerText::Snapshot(s) => {
            use base64::Engine as _;
            Event::Snapshot {
                data: base64::engine::general_purpose::STANDARD
                    .decode(s.data.as_bytes())
                    .context("snapshot data is not base64")?,
                next_frame: s.next_frame,
                audio_samples: s.audio_samples,
            }
        }
        ServerText::Frame(f) => Event::Frame(f.into_owned()),
        ServerText::Ended(e) => Event::Ended {
            frames: e.frames,
            audio_seconds: e.audio_seconds,
            reason: e.reason.into_owned(),
        },
        ServerText::Error(e) => Event::Error {
            code: e.code.into_owned(),
            reason: Some(e.reason.into_owned()),
            message: e.message.into_owned(),
        },
    })
}

/// The config message of a WebSocket session.
fn ws_config(c: &ClientConfig) -> facestream_proto::ws::ClientText {
    use base64::Engine as _;
    let resume = c.resume.as_ref();
    facestream_proto::ws::ClientText::Config(facestream_proto::ws::Config {
        sample_rate: c.sample_rate,
        encoding: Some(if c.float { "pcm_f32le" } else { "pcm_s16le" }.into()),
        channels: c.channels,
        fps: c.fps,
        model: c.model.clone(),
        rig: Some(
            if c.arkit52 {
                "arkit_52"
            } else {
                "facewarehouse_46"
            }
            .into(),
        ),
        smoothing: c.smoothing,
        frame_encoding: Some(
            if c.protobuf_frames {
                "protobuf"
            } else {
                "json"
            }
            .into(),
        ),
        client_label: "facestream-client".into(),
        output: None,
        resume_token: resume.and_then(|r| r.token.clone()).unwrap_or_default(),
        resume_snapshot: resume
            .and_then(|r| r.snapshot.as_ref())
            .map(|s| base64::engine::general_purpose::STANDARD.encode(s))
            .unwrap_or_default(),
        resume_from_frame: resume.map_or(0, |r| r.from_frame),
        snapshot_interval_ms: c.snapshot_interval_ms,
    })
}

/// Connects and sends the config; the returned channels carry the rest.
/// The header (gRPC metadata) a resume by token carries the replica's name in, for a
/// balancer to route it back to the replica that holds the session (PROTOCOL.md,
/// "Resuming a session").
pub const REPLICA_HEADER: &str = "x-facestream-replica";

impl ClientConfig {
    /// The replica a resume by token goes back to: the name in front of its token
    /// (`NAME.HEX`), when the server has one.
    pub fn replica(&self) -> Option<&str> {
        let token = self.resume.as_ref()?.token.as_deref()?;
        token.split_once('.').map(|(name, _)| name)
    }
}

pub async fn open(target: &Target, config: &ClientConfig) -> anyhow::Result<Conn> {
    let (tx, mut out_rx) = mpsc::channel::<Outgoing>(64);
    let (ev_tx, rx) = mpsc::channel::<(Instant, Event)>(1024);
    match target {
        Target::Grpc { uri, tls } => {
            let mut endpoint = tonic::transport::Endpoint::from_shared(uri.clone())?;
            if let Some(tls) = tls {
                endpoint = endpoint.tls_config(tls.tonic_config())?;
            }
            // Our own connector, the one tonic's would be, but it keeps a handle on the
            // socket: `Outgoing::Drop` cuts it, as a failing network would.
            let socket = Arc::new(Mutex::new(None::<std::net::TcpStream>));
            let kept = Arc::clone(&socket);
            let connector = tower::service_fn(move |uri: tonic::codegen::http::Uri| {
                let kept = Arc::clone(&kept);
                async move {
                    let host = uri.host().unwrap_or_default().trim_matches(['[', ']']);
                    let port = uri.port_u16().unwrap_or(GRPC_PORT);
                    let tcp = tokio::net::TcpStream::connect((host, port)).await?;
                    tcp.set_nodelay(true)?;
                    let std = tcp.into_std()?;
                    *kept.lock().unwrap_or_else(|p| p.into_inner()) = Some(std.try_clone()?);
                    Ok::<_, std::io::Error>(hyper_util::rt::TokioIo::new(
                        tokio::net::TcpStream::from_std(std)?,
                    ))
                }
            });
            let channel = endpoint
                .connect_with_connector(connector)
                .await
                .with_context(|| format!("cannot connect to {target}"))?;
            let mut client = pb::face_animation_client::FaceAnimationClient::new(channel)
                .max_decoding_message_size(16 << 20)
                .max_encoding_message_size(16 << 20);
            let first = pb::AnimateRequest {
                kind: Some(pb::animate_request::Kind::Config(pb_config(config))),
            };
            let dropped = tokio_util::sync::CancellationToken::new();
            let drop_now = dropped.clone();
            let requests = async_stream(
                first,
                move |tx: mpsc::Sender<pb::AnimateRequest>| async move {
                    while let Some(o) = out_rx.recv().await {
                        let kind = match o {
                            Outgoing::Audio(pcm) => {
                                pb::animate_request::Kind::Audio(pb::AudioChunk { pcm })
                            }
                            Outgoing::End => pb::animate_request::Kind::End(pb::EndOfAudio {}),
                            Outgoing::Drop => {
                                if let Some(tcp) =
                                    socket.lock().unwrap_or_else(|p| p.into_inner()).take()
                                {
                                    let _ = tcp.shutdown(std::net::Shutdown::Both);
                                }
                                drop_now.cancel();
                                return;
                            }
                        };
                        if tx
                            .send(pb::AnimateRequest { kind: Some(kind) })
                            .await
                            .is_err()
                        {
                            return;
                        }
                    }
                },
            );
            let mut request = tonic::Request::new(requests);
            if let Some(key) = &config.api_key {
                request
                    .metadata_mut()
                    .insert("authorization", format!("Bearer {key}").parse()?);
            }
            if let Some(replica) = config.replica() {
                request
                    .metadata_mut()
                    .insert(REPLICA_HEADER, replica.parse()?);
            }
            let response = client.animate(request).await;
            tokio::spawn(async move {
                let mut stream = match response {
                    Ok(r) => r.into_inner(),
                    Err(status) => {
                        let _ = ev_tx.send((Instant::now(), status_event(&status))).await;
                        return;
                    }
                };
                loop {
                    let message = tokio::select! {
                        m = stream.message() => m,
                        _ = dropped.cancelled() => {
                            // The response stream and the channel go with this task: the
                            // server sees the stream reset.
                            drop(stream);
                            drop(client);
                            let _ = ev_tx.send((Instant::now(), Event::Error {
                                code: "DROPPED".into(),
                                reason: None,
                                message: "the client dropped the connection".into(),
                            })).await;
                            return;
                        }
                    };
                    let ev = match message {
                        Ok(Some(r)) => match from_pb(r) {
                            Some(e) => e,
                            None => continue,
                        },
                        Ok(None) => {
                            let _ = ev_tx.send((Instant::now(), Event::Closed)).await;
                            return;
                        }
                        Err(status) => {
                            let _ = ev_tx.send((Instant::now(), status_event(&status))).await;
                            return;
                        }
                    };
                    if ev_tx.send((Instant::now(), ev)).await.is_err() {
                        return;
                    }
                }
            });
        }
        Target::WebSocket { url, tls } => {
            let mut request = url.as_str().into_client_request()?;
            if let Some(key) = &config.api_key {
                request
                    .headers_mut()
                    .insert("authorization", format!("Bearer {key}").parse()?);
            }
            if let Some(replica) = config.replica() {
                request
                    .headers_mut()
                    .insert(REPLICA_HEADER, replica.parse()?);
            }
            let connector = tls
                .as_ref()
                .map(|t| tokio_tungstenite::Connector::Rustls(t.rustls_config()));
            let (socket, _) =
                tokio_tungstenite::connect_async_tls_with_config(request, None, true, connector)
                    .await
                    .with_context(|| format!("cannot connect to {target}"))?;
            let (mut sink, mut stream) = socket.split();
            sink.send(Message::text(serde_json::to_string(&ws_config(config))?))
                .await?;
            let dropped = tokio_util::sync::CancellationToken::new();
            let drop_now = dropped.clone();
            let writer = tokio::spawn(async move {
                while let Some(o) = out_rx.recv().await {
                    let msg = match o {
                        Outgoing::Audio(pcm) => Message::binary(pcm),
                        Outgoing::End => Message::text(
                            serde_json::to_string(&facestream_proto::ws::ClientText::End(
                                facestream_proto::ws::End {},
                            ))
                            .expect("end serialises"),
                        ),
                        Outgoing::Drop => {
                            drop_now.cancel();
                            return Some(sink);
                        }
                    };
                    if sink.send(msg).await.is_err() {
                        return None;
                    }
                }
                None
            });
            tokio::spawn(async move {
                let mut errored = false;
                loop {
                    let msg = tokio::select! {
                        m = stream.next() => m,
                        _ = dropped.cancelled() => {
                            // Both halves go without a close frame: the TCP connection
                            // just ends, as when a network fails.
                            if let Ok(Some(sink)) = writer.await {
                                // Dropped whole, a socket sends no close frame.
                                drop(sink.reunite(stream));
                            }
                            let _ = ev_tx.send((Instant::now(), Event::Error {
                                code: "DROPPED".into(),
                                reason: None,
                                message: "the client dropped the connection".into(),
                            })).await;
                            return;
                        }
                    };
                    let Some(msg) = msg else { break };
                    let now = Instant::now();
                    let ev = match msg {
                        Ok(Message::Text(t)) => match from_json(t.as_str()) {
                            Ok(e) => e,
                            Err(e) => Event::Error {
                                code: "CLIENT".into(),
                                reason: None,
                                message: e.to_string(),
                            },
                        },
                        Ok(Message::Binary(b)) => match pb::AnimateResponse::decode(b.as_ref()) {
                            Ok(r) => match from_pb(r) {
                                Some(e) => e,
                                None => continue,
                            },
                            Err(e) => Event::Error {
                                code: "CLIENT".into(),
                                reason: None,
                                message: format!("bad protobuf frame: {e}"),
                            },
                        },
                        Ok(Message::Close(frame)) => {
                            if let Some(f) = frame {
                                let code = u16::from(f.code);
                                if code != 1000 && !errored {
                                    let _ = ev_tx
                                        .send((
                                            now,
                                            Event::Error {
                                                code: format!("close {code}"),
                                                reason: None,
                                                message: f.reason.to_string(),
                                            },
                                        ))
                                        .await;
                                }
                            }
                            break;
                        }
                        Ok(_) => continue,
                        Err(tungstenite::Error::ConnectionClosed) => break,
                        Err(e) => Event::Error {
                            code: "TRANSPORT".into(),
                            reason: None,
                            message: e.to_string(),
                        },
                    };
                    errored |= matches!(ev, Event::Error { .. });
                    if ev_tx.send((now, ev)).await.is_err() {
                        return;
                    }
                }
                let _ = ev_tx.send((Instant::now(), Event::Closed)).await;
            });
        }
    }
    Ok(Conn { tx, rx })
}

/// The reason of a failed call: the `google.rpc.ErrorInfo` of domain `facestream` in its
/// status details (PROTOCOL.md, "Reasons").
pub fn status_reason(status: &tonic::Status) -> Option<String> {
    use tonic_types::StatusExt;
    status
        .get_details_error_info()
        .filter(|i| i.domain == facestream_proto::REASON_DOMAIN)
        .map(|i| i.reason)
}

fn status_event(status: &tonic::Status) -> Event {
    Event::Error {
        code: format!("{:?}", status.code()),
        reason: status_reason(status),
        message: status.message().to_owned(),
    }
}

/// A request stream that yields `first` and then whatever `fill` sends.
fn async_stream<F, Fut>(
    first: pb::AnimateRequest,
    fill: F,
) -> impl futures::Stream<Item = pb::AnimateRequest> + Send + 'static
where
    F: FnOnce(mpsc::Sender<pb::AnimateRequest>) -> Fut + Send + 'static,
    Fut: std::future::Future<Output = ()> + Send + 'static,
{
    let (tx, rx) = mpsc::channel(64);
    tokio::spawn(fill(tx));
    futures::stream::once(async move { first })
        .chain(tokio_stream::wrappers::ReceiverStream::new(rx))
}

#[cfg(test)]
mod tests {
    use super::Target;

    #[test]
    fn targets_parse_with_their_default_ports_and_paths() {
        let t: Target = "grpc://127.0.0.1".parse().unwrap();
        assert!(matches!(&t, Target::Grpc { uri, tls: None } if uri == "http://127.0.0.1:50051"));
        assert_eq!(t.to_string(), "grpc://127.0.0.1:50051");
        let t: Target = "grpcs://example.org".parse().unwrap();
        assert!(
            matches!(&t, Target::Grpc { uri, tls: Some(_) } if uri == "https://example.org:443")
        );
        assert_eq!(t.to_string(), "grpcs://example.org:443");
        let t: Target = "wss://example.org:8443".parse().unwrap();
        assert!(matches!(&t, Target::WebSocket { tls: Some(_), .. }));
        assert_eq!(t.to_string(), "wss://example.org:8443/v1/animate");
        let t: Target = "grpc://[::1]:9000".parse().unwrap();
        assert_eq!(t.to_string(), "grpc://[::1]:9000");
        let e = "tcp://x:1".parse::<Target>().unwrap_err().to_string();
        assert!(e.contains("is not grpc://"), "{e}");
        let e = "ws://x:1"
            .parse::<Target>()
            .unwrap()
            .with_ca_cert(Some("/nonexistent.pem".as_ref()))
            .unwrap_err()
            .to_string();
        assert!(e.contains("cannot read --ca-cert"), "{e}");
    }
}

//! Property tests of the session driver, the code both transports share: random configs
//! (in range and out, odd rates, unknown models, rigs, controls, long strings) followed by
//! random audio chunks, updates and an optional end (the input's end means the same).
//! Never a panic: either a clear INVALID_ARGUMENT before any frame, or `started`, frames
//! with contiguous indices and weights in range, and `ended` owning exactly the frames the
//! audio was owed.

use std::sync::Arc;

use clap::Parser as _;
use facestream_server::dsp::pcm::Encoding;
use facestream_server::error::ErrorKind;
use facestream_server::rig::{ControlRequest, Rig};
use facestream_server::session::{
    self, ClientMessage, OutputUpdate, ServerMessage, SessionConfig, Transport,
};
use facestream_tests::default_model_dir;
use proptest::prelude::*;

/// A server in this process on the default model, one worker, with `extra` flags.
fn server_with(extra: &[&str]) -> facestream_server::Server {
    let models = default_model_dir().display().to_string();
    let mut args = vec!["facestream-server", "--models", &models, "--workers", "1"];
    args.extend_from_slice(extra);
    let cli = facestream_server::config::Cli::try_parse_from(args).unwrap();
    facestream_server::Server::build(&cli.serve).unwrap()
}

fn server() -> facestream_server::Server {
    server_with(&["--max-sessions", "4"])
}

fn text() -> impl Strategy<Value = String> {
    prop_oneof![
        3 => Just(String::new()),
        1 => Just("default".to_string()),
        1 => ".{0,40}",
        1 => "[a-z]{200,300}",
    ]
}

fn controls() -> impl Strategy<Value = ControlRequest> {
    let name = prop_oneof![
        Just("jawOpen".to_string()),
        Just("mouthClose".to_string()),
        "[a-zA-Z_]{0,12}"
    ];
    let value = prop_oneof![8 => -3.0f32..3.0, 1 => Just(f32::NAN), 1 => Just(f32::INFINITY), 1 => Just(1e30f32)];
    (
        proptest::collection::vec((name.clone(), value.clone()), 0..3),
        proptest::collection::vec((name, value), 0..3),
        proptest::option::of(any::<bool>()),
    )
        .prop_map(|(multipliers, offsets, clamp)| ControlRequest {
            multipliers,
            offsets,
            clamp,
        })
}

/// Mostly configs a client would send (so that sessions run), and wild ones.
fn config() -> impl Strategy<Value = SessionConfig> {
    prop_oneof![3 => plausible_config(), 1 => wild_config()]
}

fn plausible_config() -> impl Strategy<Value = SessionConfig> {
    (
        prop_oneof![
            Just(16_000u32),
            Just(44_100),
            Just(48_000),
            Just(16_001),
            8_000u32..96_000
        ],
        prop_oneof![Just(Encoding::S16le), Just(Encoding::F32le)],
        0u32..3,
        prop_oneof![Just(0.0f64), 15.0f64..90.0],
        prop_oneof![Just(Rig::FaceWarehouse46), Just(Rig::Arkit52)],
        prop_oneof![Just(0.0f32), 0.0f32..0.9],
        prop_oneof![3 => Just(ControlRequest::default()), 1 => controls()],
    )
        .prop_map(
            |(sample_rate, encoding, channels, fps, rig, smoothing, output)| SessionConfig {
                sample_rate,
                encoding: Some(encoding),
                channels,
                fps,
                model: String::new(),
                rig,
                smoothing,
                output,
                client_label: "proptest".into(),
                resume: None,
                snapshot_interval_ms: 0,
            },
        )
}

fn wild_config() -> impl Strategy<Value = SessionConfig> {
    (
        prop_oneof![
            Just(0u32),
            Just(16_000),
            Just(44_100),
            Just(16_001),
            7_000u32..100_000,
            any::<u32>()
        ],
        proptest::option::of(prop_oneof![Just(Encoding::S16le), Just(Encoding::F32le)]),
        prop_oneof![0u32..4, any::<u32>()],
        prop_oneof![
            Just(0.0f64),
            0.5f64..200.0,
            Just(f64::NAN),
            Just(-30.0),
            Just(1e300)
        ],
        text(),
        prop_oneof![Just(Rig::FaceWarehouse46), Just(Rig::Arkit52)],
        prop_oneof![0.0f32..0.99, Just(f32::NAN), Just(-1.0), Just(2.0)],
        controls(),
        text(),
        prop_oneof![Just(0u32), any::<u32>()],
    )
        .prop_map(
            |(
                sample_rate,
                encoding,
                channels,
                fps,
                model,
                rig,
                smoothing,
                output,
                client_label,
                snapshot_interval_ms,
            )| SessionConfig {
                sample_rate,
                encoding,
                channels,
                fps,
                model,
                rig,
                smoothing,
                output,
                client_label,
                resume: None,
                snapshot_interval_ms,
            },
        )
}

/// What follows the config: audio as samples (encoded in the session's format, so it
/// decodes), raw bytes (which mostly do not), updates, and a second config.
#[derive(Debug, Clone)]
enum Later {
    Samples(Vec<f32>),
    Message(ClientMessage),
}

fn later() -> impl Strategy<Value = Later> {
    prop_oneof![
        6 => proptest::collection::vec(-1.5f32..1.5, 0..2_000).prop_map(Later::Samples),
        2 => proptest::collection::vec(any::<u8>(), 0..3_000)
            .prop_map(|b| Later::Message(ClientMessage::Audio(b.into()))),
        1 => (proptest::option::of(controls()), proptest::option::of(-1.0f32..1.5))
            .prop_map(|(output, smoothing)| Later::Message(ClientMessage::Update(OutputUpdate { output, smoothing }))),
        1 => config().prop_map(|c| Later::Message(ClientMessage::Config(c))),
    ]
}

/// `samples` (interleaved) as the config's PCM, whole frames only.
fn encode(c: &SessionConfig, samples: &[f32]) -> Vec<u8> {
    let channels = c.channels.max(1) as usize;
    let whole = &samples[..samples.len() / channels * channels];
    match c.encoding {
        Some(Encoding::F32le) => whole.iter().flat_map(|x| x.to_le_bytes()).collect(),
        _ => whole
            .iter()
            .flat_map(|x| ((x.clamp(-1.0, 1.0) * 32767.0) as i16).to_le_bytes())
            .collect(),
    }
}

/// Bytes of whole frames a chunk holds, if the config would decode it.
fn frame_bytes(c: &SessionConfig) -> usize {
    let per = match c.encoding {
        Some(Encoding::F32le) => 4,
        _ => 2,
    };
    per * c.channels.max(1) as usize
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    #[test]
    fn the_driver_never_panics_and_answers_clearly(
        first in config(),
        rest in proptest::collection::vec(later(), 0..6),
        end in any::<bool>(),
    ) {
        static SERVER: std::sync::OnceLock<(tokio::runtime::Runtime, facestream_server::Server)> = std::sync::OnceLock::new();
        let (rt, server) = SERVER.get_or_init(|| {
            let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
            let server = rt.block_on(async { server() });
            (rt, server)
        });
        let service = Arc::clone(server.service());
        let rest: Vec<ClientMessage> = rest
            .into_iter()
            .map(|l| match l {
                Later::Samples(x) => ClientMessage::Audio(encode(&first, &x).into()),
                Later::Message(m) => m,
            })
            .collect();
        let mut inbound = vec![ClientMessage::Config(first.clone())];
        inbound.extend(rest.iter().cloned());
        if end {
            inbound.push(ClientMessage::End);
        }
        let replies = rt.block_on(async move {
            let (tx, mut rx) = tokio::sync::mpsc::channel(1 << 16);
            let stream = futures::stream::iter(inbound.into_iter().map(Ok));
            session::drive(service, Transport::Grpc, None, Box::pin(stream), tx).await;
            let mut out = Vec::new();
            while let Some(r) = rx.recv().await {
                out.push(r);
            }
            out
        });
        let mut frames = 0u64;
        let mut started = false;
        let mut ended = false;
        for r in &replies {
            match r {
                Ok(ServerMessage::Started(s)) => {
                    prop_assert!(!started, "started twice");
                    started = true;
                    prop_assert!(s.fps.is_finite() && s.fps > 0.0);
                }
                Ok(ServerMessage::Frame(f)) => {
                    prop_assert!(started);
                    prop_assert_eq!(f.index, frames, "frame indices have a gap");
                    frames += 1;
                    prop_assert!(f.weights.iter().all(|w| w.is_finite()));
                    prop_assert!(f.rotation.iter().all(|x| x.is_finite()));
                }
                Ok(ServerMessage::Snapshot(_)) => {
                    prop_assert!(false, "a snapshot without a drain");
                }
                Ok(ServerMessage::Ended(e)) => {
                    // The input's end is the end of audio, `end` or not.
                    prop_assert_eq!(e.reason, session::EndReason::Completed);
                    prop_assert_eq!(e.frames, frames);
                    ended = true;
                }
                Err(e) => {
                    prop_assert!(
                        matches!(e.kind, ErrorKind::InvalidArgument),
                        "{:?}: {}", e.kind, e.message
                    );
                    prop_assert!(!e.message.is_empty() && e.message.len() <= 400, "{}", e.message);
                }
            }
        }
        let last_is_error = matches!(replies.last(), Some(Err(_)));
        if !started {
            prop_assert!(last_is_error, "neither started nor refused: {replies:?}");
            prop_assert_eq!(replies.len(), 1);
        } else if !last_is_error {
            prop_assert!(ended, "a session that did not fail ended without `ended`");
            // Every chunk was whole frames, else the session ended with an error.
            let audio: usize = rest
                .iter()
                .map(|m| match m {
                    ClientMessage::Audio(b) => b.len() / frame_bytes(&first),
                    _ => 0,
                })
                .sum();
            let fps = if first.fps == 0.0 { 30.0 } else { first.fps };
            let owed = facestream_server::dsp::clock::frame_count(audio as u64, first.sample_rate, fps);
            prop_assert_eq!(frames, owed);
        }
    }
}

/// What goes wrong on the way back of one reconnect, before the right resume.
#[derive(Debug, Clone, Copy)]
enum Wrong {
    /// Another tenant's key with the right token.
    OtherTenant,
    /// A first frame out of the session's reach.
    FrameOutOfReach,
    /// A config field that differs from the session's.
    OtherRate,
}

fn wrong() -> impl Strategy<Value = Wrong> {
    prop_oneof![
        Just(Wrong::OtherTenant),
        Just(Wrong::FrameOutOfReach),
        Just(Wrong::OtherRate)
    ]
}

fn keyed_server(dir: &std::path::Path) -> facestream_server::Server {
    let keys = dir.join("keys.txt");
    std::fs::write(
        &keys,
        "acme:acme-key-0123456789:4\nbeta:beta-key-0123456789:4\n",
    )
    .unwrap();
    server_with(&[
        "--max-sessions",
        "8",
        "--api-keys-file",
        keys.to_str().unwrap(),
        // Drained sessions seal their state; any server with the key takes it back.
        "--resume-key",
        "resume-key-shared-by-the-replicas",
    ])
}

/// One connection whose server drains while it is open: its messages, then nothing
/// more until the server, told to drain once the session has started, ends it (with its
/// snapshot).
async fn drained_connection(
    service: &Arc<facestream_server::session::Service>,
    key: &str,
    messages: Vec<ClientMessage>,
) -> Vec<Result<ServerMessage, facestream_server::error::Error>> {
    let (tx, mut rx) = tokio::sync::mpsc::channel(1 << 16);
    let inbound = futures::StreamExt::chain(
        futures::stream::iter(messages.into_iter().map(Ok)),
        futures::stream::pending(),
    );
    let driver = tokio::spawn(session::drive(
        Arc::clone(service),
        Transport::Grpc,
        Some(key.to_owned()),
        Box::pin(inbound),
        tx,
    ));
    let mut out = Vec::new();
    while let Some(r) = rx.recv().await {
        if matches!(r, Ok(ServerMessage::Started(_))) {
            service.start_drain();
        }
        out.push(r);
    }
    driver.await.expect("the driver does not panic");
    out
}

/// One connection: its messages, then (when `drop`) a transport failure instead of an end.
async fn connection(
    service: &Arc<facestream_server::session::Service>,
    key: &str,
    messages: Vec<ClientMessage>,
    drop: bool,
) -> Vec<Result<ServerMessage, facestream_server::error::Error>> {
    let (tx, mut rx) = tokio::sync::mpsc::channel(1 << 16);
    let mut inbound: Vec<Result<ClientMessage, facestream_server::error::Error>> =
        messages.into_iter().map(Ok).collect();
    if drop {
        inbound.push(Err(facestream_server::error::Error::cancelled(
            "the connection dropped",
        )));
    }
    session::drive(
        Arc::clone(service),
        Transport::Grpc,
        Some(key.to_owned()),
        Box::pin(futures::stream::iter(inbound)),
        tx,
    )
    .await;
    let mut out = Vec::new();
    while let Some(r) = rx.recv().await {
        out.push(r);
    }
    out
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]

    /// Random drops and drains, wrong retries (another tenant's key, a frame out of reach,
    /// a differing rate) before each right resume (by token after a drop, by snapshot on
    /// another server after a drain): every frame of the audio comes once, in order, the
    /// refused retries leave the session where it was, and no tenant takes another's
    /// session.
    #[test]
    fn resumes_lose_no_frame_and_cross_no_tenant(
        chunks in 4usize..14,
        drops in proptest::collection::btree_set(1usize..13, 0..4),
        drains in proptest::collection::vec(any::<bool>(), 4),
        wrongs in proptest::collection::vec(proptest::collection::vec(wrong(), 0..3), 4),
    ) {
        // The server cases begin on: replaced by the one that took over when a case drains it.
        type Current = std::sync::Mutex<facestream_server::Server>;
        static SERVER: std::sync::OnceLock<(tokio::runtime::Runtime, Current, std::path::PathBuf)> = std::sync::OnceLock::new();
        let (rt, current, dir) = SERVER.get_or_init(|| {
            let dir = std::env::temp_dir().join(format!("facestream-prop-resume-{}", std::process::id()));
            std::fs::create_dir_all(&dir).unwrap();
            let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
            let server = rt.block_on(async { keyed_server(&dir) });
            (rt, std::sync::Mutex::new(server), dir)
        });
        let mut service = Arc::clone(current.lock().unwrap().service());
        let rate = 16_000u32;
        // 100 ms chunks of a tone that changes each chunk.
        let chunk_samples = 1600usize;
        let pcm: Vec<u8> = (0..chunks * chunk_samples)
            .flat_map(|i| {
                let f = 200.0 + 40.0 * (i / chunk_samples) as f32;
                let v = (0.3 * (i as f32 * f * std::f32::consts::TAU / rate as f32).sin() * 32767.0) as i16;
                v.to_le_bytes()
            })
            .collect();
        let drops: Vec<usize> = drops.into_iter().filter(|d| *d < chunks).collect();
        let config = SessionConfig { sample_rate: rate, encoding: Some(Encoding::S16le), ..Default::default() };
        let dir = dir.clone();
        let (indices, ended, took_over) = rt.block_on(async move {
            let mut indices: Vec<u64> = Vec::new();
            let mut token = String::new();
            // After a drain: the sealed state, resumed on a server of its own; the servers
            // that took over are kept until the case ends.
            let mut snapshot: Option<bytes::Bytes> = None;
            let mut servers = Vec::new();
            let mut sent_to = 0usize; // bytes of audio the server holds
            let mut ended = None;
            for (k, segment_end) in drops.iter().copied().chain([chunks]).enumerate() {
                let last = segment_end == chunks;
                let drain = !last && drains[k.min(drains.len() - 1)];
                let mut first = config.clone();
                let from = match &snapshot {
                    Some(data) => session::ResumeFrom::Snapshot(data.clone()),
                    None => session::ResumeFrom::Token(token.clone()),
                };
                if k > 0 {
                    // Wrong retries first: each is refused and must leave the session parked.
                    for w in &wrongs[k.min(wrongs.len() - 1)] {
                        let mut c = SessionConfig::default();
                        let mut key = "acme-key-0123456789";
                        let mut at = indices.len() as u64;
                        match w {
                            Wrong::OtherTenant => key = "beta-key-0123456789",
                            Wrong::FrameOutOfReach => at += 1000,
                            Wrong::OtherRate => c.sample_rate = 8000,
                        }

                        c.resume = Some(session::Resume { from: from.clone(), from_frame: at });
                        let replies = connection(&service, key, vec![ClientMessage::Config(c)], false).await;
                        let refused = matches!(replies.as_slice(), [Err(e)] if e.kind == ErrorKind::InvalidArgument);
                        assert!(refused, "{w:?} was not refused: {replies:?}");
                    }
                    first = SessionConfig::default();
                    first.resume = Some(session::Resume { from, from_frame: indices.len() as u64 });
                }
                let mut messages = vec![ClientMessage::Config(first)];
                // The audio from where the server has it, to this segment's end.
                let from = sent_to;
                let to = segment_end * chunk_samples * 2;
                messages.extend(pcm[from.min(to)..to].chunks(chunk_samples * 2).map(|c| ClientMessage::Audio(c.to_vec().into())));
                if last {
                    messages.push(ClientMessage::End);
                }
                let replies = if drain {
                    drained_connection(&service, "acme-key-0123456789", messages).await
                } else {
                    connection(&service, "acme-key-0123456789", messages, !last).await
                };
                snapshot = None;
                for r in replies {
                    match r {
                        Ok(ServerMessage::Started(s)) => {
                            assert_eq!(s.next_frame, indices.len() as u64, "a resume goes on where the client is");
                            // In process nothing is lost in flight: the server holds all it
                            // was sent (or all its snapshot held).
                            assert_eq!(s.audio_samples as usize * 2, from, "segment {k}");
                            assert_eq!(s.resumed, k > 0, "segment {k}");
                            token = s.resume_token.clone();
                        }
                        Ok(ServerMessage::Frame(f)) => indices.push(f.index),
                        Ok(ServerMessage::Snapshot(shot)) => {
                            assert!(drain, "segment {k}: a snapshot without a drain");
                            assert_eq!(shot.next_frame, indices.len() as u64, "the snapshot goes on after the last frame sent");
                            sent_to = shot.audio_samples as usize * 2;
                            snapshot = Some(shot.data);
                        }
                        Ok(ServerMessage::Ended(e)) if drain => {
                            assert_eq!(e.reason, session::EndReason::Draining, "segment {k}");
                        }
                        // What a drained session ends with after its snapshot and `ended`.
                        Err(e) if drain && e.kind == ErrorKind::Unavailable => {}
                        Ok(ServerMessage::Ended(e)) => ended = Some(e),
                        Err(e) => panic!("segment {k}: {e:?}"),
                    }
                }
                if drain {
                    assert!(snapshot.is_some(), "segment {k}: drained without a snapshot");
                    // The drained server is gone; the session goes on on another.
                    let next = keyed_server(&dir);
                    service = Arc::clone(next.service());
                    servers.push(next);
                } else {
                    sent_to = to;
                }
            }
            (indices, ended, servers.pop())
        });
        if let Some(server) = took_over {
            *current.lock().unwrap() = server;
        }
        let owed = facestream_server::dsp::clock::frame_count((chunks * chunk_samples) as u64, rate, 30.0);
        prop_assert_eq!(indices, (0..owed).collect::<Vec<_>>());
        let ended = ended.expect("the last connection ends the session");
        prop_assert_eq!(ended.reason, session::EndReason::Completed);
        prop_assert_eq!(ended.frames, owed);
    }
}

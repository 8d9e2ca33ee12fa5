//! Bad input gets a clear INVALID_ARGUMENT (WebSocket: an error message and close code
//! 4400) that says what was wrong, and hurts no other session; a full server answers
//! RESOURCE_EXHAUSTED; a client that vanishes frees its place at once.

use std::time::{Duration, Instant};

use facestream_client::audio;
use facestream_client::session::{self, SessionOptions};
use facestream_proto::v1 as pb;
use facestream_tests::*;
use tokio_tungstenite::tungstenite::Message;

fn cfg(f: impl FnOnce(&mut pb::SessionConfig)) -> pb::AnimateRequest {
    let mut c = pb::SessionConfig {
        sample_rate: 16_000,
        encoding: pb::AudioEncoding::PcmS16le as i32,
        ..Default::default()
    };
    f(&mut c);
    pb::AnimateRequest {
        kind: Some(pb::animate_request::Kind::Config(c)),
    }
}

fn update(output: Option<pb::OutputControls>, smoothing: Option<f32>) -> pb::AnimateRequest {
    pb::AnimateRequest {
        kind: Some(pb::animate_request::Kind::Update(pb::OutputUpdate {
            output,
            smoothing,
        })),
    }
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// (name, gRPC requests, WebSocket messages, expected substring of the message)
fn cases() -> Vec<(
    &'static str,
    Vec<pb::AnimateRequest>,
    Vec<Message>,
    &'static str,
)> {
    let ws_cfg = |extra: &str| {
        Message::text(format!(
            r#"{{"type":"config","sample_rate":16000,"encoding":"pcm_s16le"{extra}}}"#
        ))
    };
    let end = || Message::text(r#"{"type":"end"}"#);
    vec![
        (
            "audio before config",
            vec![audio_request(vec![0; 640])],
            vec![Message::binary(vec![0u8; 640])],
            "audio before config",
        ),
        (
            "end before config",
            vec![end_request()],
            vec![end()],
            "end before config",
        ),
        (
            "second config",
            vec![cfg(|_| {}), cfg(|_| {})],
            vec![ws_cfg(""), ws_cfg("")],
            "second config",
        ),
        (
            "unknown model",
            vec![cfg(|c| c.model = "nope".into())],
            vec![ws_cfg(r#","model":"nope""#)],
            "unknown model \"nope\"",
        ),
        (
            "a model name of 10 000 bytes",
            vec![cfg(|c| c.model = "x".repeat(10_000))],
            vec![ws_cfg(&format!(r#","model":"{}""#, "x".repeat(10_000)))],
            "config.model is longer than 128 bytes",
        ),
        (
            "an unknown model's name is cut in the error",
            vec![cfg(|c| c.model = "y".repeat(100))],
            vec![ws_cfg(&format!(r#","model":"{}""#, "y".repeat(100)))],
            "yyyy…\"; this server serves",
        ),
        (
            "missing sample rate",
            vec![cfg(|c| c.sample_rate = 0)],
            vec![Message::text(r#"{"type":"config","encoding":"pcm_s16le"}"#)],
            "sample_rate is required",
        ),
        (
            "rate too low",
            vec![cfg(|c| c.sample_rate = 7_999)],
            vec![Message::text(
                r#"{"type":"config","sample_rate":7999,"encoding":"pcm_s16le"}"#,
            )],
            "out of range",
        ),
        (
            "rate too high",
            vec![cfg(|c| c.sample_rate = 200_000)],
            vec![Message::text(
                r#"{"type":"config","sample_rate":200000,"encoding":"pcm_s16le"}"#,
            )],
            "out of range",
        ),
        (
            "fps out of range",
            vec![cfg(|c| c.fps = 500.0)],
            vec![ws_cfg(r#","fps":500"#)],
            "fps 500",
        ),
        (
            "missing encoding",
            vec![cfg(|c| c.encoding = 0)],
            vec![Message::text(r#"{"type":"config","sample_rate":16000}"#)],
            "encoding is required",
        ),
        (
            "too many channels",
            vec![cfg(|c| c.channels = 9)],
            vec![ws_cfg(r#","channels":9"#)],
            "channels 9",
        ),
        (
            "smoothing out of range",
            vec![cfg(|c| c.smoothing = 2.0)],
            vec![ws_cfg(r#","smoothing":2.0"#)],
            "smoothing",
        ),
        (
            "unknown channel in the multipliers",
            vec![cfg(|c| {
                c.output = Some(output_controls(&[("nope", 1.0)], &[], None))
            })],
            vec![ws_cfg(r#","output":{"multipliers":{"nope":1}}"#)],
            "config.output.multipliers: \"nope\" is not an output channel",
        ),
        (
            "a FaceWarehouse name on the ARKit rig",
            vec![cfg(|c| {
                c.rig = pb::OutputRig::Arkit52 as i32;
                c.output = Some(output_controls(&[], &[("JawOpen", 0.1)], None));
            })],
            vec![ws_cfg(
                r#","rig":"arkit_52","output":{"offsets":{"JawOpen":0.1}}"#,
            )],
            "config.output.offsets: \"JawOpen\" is not an output channel",
        ),
        (
            "NaN or negative strength",
            vec![cfg(|c| {
                c.output = Some(output_controls(&[("JawOpen", f32::NAN)], &[], None))
            })],
            vec![ws_cfg(r#","output":{"multipliers":{"JawOpen":-1}}"#)],
            "is outside 0 to 10",
        ),
        (
            "offset out of range",
            vec![cfg(|c| {
                c.output = Some(output_controls(&[], &[("JawOpen", 2.0)], None))
            })],
            vec![ws_cfg(r#","output":{"offsets":{"JawOpen":2}}"#)],
            "config.output.offsets[JawOpen] = 2 is outside -1 to 1",
        ),
        (
            "update before config",
            vec![update(None, Some(0.5))],
            vec![Message::text(r#"{"type":"update","smoothing":0.5}"#)],
            "update before config",
        ),
        (
            "update with bad smoothing",
            vec![cfg(|_| {}), update(None, Some(2.0))],
            vec![
                ws_cfg(""),
                Message::text(r#"{"type":"update","smoothing":2}"#),
            ],
            "update.smoothing 2 is out of range",
        ),
        (
            "update with an unknown channel",
            vec![
                cfg(|_| {}),
                update(
                    Some(output_controls(&[("mouthClose", 1.0)], &[], None)),
                    None,
                ),
            ],
            vec![
                ws_cfg(""),
                Message::text(r#"{"type":"update","output":{"multipliers":{"mouthClose":1}}}"#),
            ],
            "update.output.multipliers: \"mouthClose\" is not an output channel",
        ),
        (
            "odd byte count",
            vec![cfg(|_| {}), audio_request(vec![0; 3])],
            vec![ws_cfg(""), Message::binary(vec![0u8; 3])],
            "not a whole number of 2-byte sample frames",
        ),
        (
            "NaN sample",
            vec![
                cfg(|c| c.encoding = pb::AudioEncoding::PcmF32le as i32),
                audio_request(f32_bytes(&[0.1, f32::NAN])),
            ],
            vec![
                Message::text(r#"{"type":"config","sample_rate":16000,"encoding":"pcm_f32le"}"#),
                Message::binary(f32_bytes(&[0.1, f32::NAN])),
            ],
            "must be finite",
        ),
        (
            "infinite sample",
            vec![
                cfg(|c| c.encoding = pb::AudioEncoding::PcmF32le as i32),
                audio_request(f32_bytes(&[f32::INFINITY])),
            ],
            vec![
                Message::text(r#"{"type":"config","sample_rate":16000,"encoding":"pcm_f32le"}"#),
                Message::binary(f32_bytes(&[f32::NEG_INFINITY])),
            ],
            "must be finite",
        ),
        (
            "oversized chunk",
            vec![cfg(|_| {}), audio_request(vec![0; 8192])],
            vec![ws_cfg(""), Message::binary(vec![0u8; 8192])],
            "exceeds the limit of 4096 bytes",
        ),
        (
            "message beyond the transport limit",
            // Past what a transport reads (room for a config carrying the largest snapshot).
            vec![
                cfg(|_| {}),
                audio_request(vec![0; 2 * facestream_server::resume::MAX_SNAPSHOT_BYTES]),
            ],
            vec![
                ws_cfg(""),
                Message::binary(vec![0u8; 2 * facestream_server::resume::MAX_SNAPSHOT_BYTES]),
            ],
            "message",
        ),
    ]
}

async fn good_session(target: String) -> session::SessionResult {
    let pcm = audio::speech_like(16_000, 2.0, 1);
    let config = client_config(16_000);
    let opts = SessionOptions {
        target: target.parse().unwrap(),
        config,
        chunk_ms: 20.0,
        realtime: true,
        others: vec![],
        max_reconnects: 0,
        drop_after: None,
    };
    session::run(&opts, &pcm, |_, _| {}).await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_bad_input_is_refused_clearly_and_others_keep_their_cadence() {
    let server = TestServer::start(&["--max-chunk-bytes", "4096"])
        .await
        .unwrap();
    // A well-behaved real-time session runs the whole time.
    let good = tokio::spawn(good_session(server.grpc_target()));
    for (name, grpc, ws, want) in cases() {
        let (_, status) = grpc_raw(server.grpc, grpc).await.unwrap();
        let status = status.unwrap_or_else(|| panic!("{name}: gRPC session was not refused"));
        assert_eq!(
            status.code(),
            tonic::Code::InvalidArgument,
            "{name}: {status:?}"
        );
        assert!(
            status.message().contains(want),
            "{name}: gRPC message {:?} lacks {want:?}",
            status.message()
        );

        let (texts, close) = ws_raw(&server.ws_target(), ws).await.unwrap();
        let err = texts
            .iter()
            .rev()
            .find(|t| t.contains("\"error\""))
            .unwrap_or_else(|| panic!("{name}: no WebSocket error message in {texts:?}"));
        let v: serde_json::Value = serde_json::from_str(err).unwrap();
        assert_eq!(v["code"], "INVALID_ARGUMENT", "{name}");
        assert!(
            v["message"].as_str().unwrap().contains(want),
            "{name}: WebSocket message {v} lacks {want:?}"
        );
        // Past the socket's own limit the WebSocket layer has failed the connection: the
        // error message still goes out, a close frame may not.
        if name != "message beyond the transport limit" || close.is_some() {
            assert_eq!(close, Some(4400), "{name}: close code");
        }
    }
    // WebSocket-only: text that is not a control message. The third's error quotes a
    // non-ASCII key far past what a close frame's reason can hold (123 bytes).
    for (text, want) in [
        ("not json".to_owned(), "bad control message"),
        (
            r#"{"type":"config","sample_rate":16000,"encodng":"pcm_s16le"}"#.to_owned(),
            "unknown field",
        ),
        (
            format!(
                r#"{{"type":"config","sample_rate":16000,"{}":1}}"#,
                "ключ€".repeat(40)
            ),
            "unknown field",
        ),
    ] {
        let (texts, close) = ws_raw(&server.ws_target(), vec![Message::text(text.clone())])
            .await
            .unwrap();
        assert!(texts.last().unwrap().contains(want), "{text}: {texts:?}");
        assert_eq!(close, Some(4400));
    }
    // WebSocket-only: frames that break the protocol itself, sent raw.
    {
        use tokio_tungstenite::tungstenite::protocol::frame::coding::{Data, OpCode};
        use tokio_tungstenite::tungstenite::protocol::frame::Frame;
        for (frame, want_code, want) in [
            (
                Frame::message(
                    &b"{\"type\":\"end\xff\"}"[..],
                    OpCode::Data(Data::Text),
                    true,
                ),
                1007,
                "not UTF-8",
            ),
            (
                Frame::message(&b"what"[..], OpCode::Data(Data::Reserved(3)), true),
                1002,
                "protocol violation",
            ),
        ] {
            let (texts, close) = ws_raw(&server.ws_target(), vec![Message::Frame(frame)])
                .await
                .unwrap();
            let last = texts
                .last()
                .unwrap_or_else(|| panic!("{want}: no error message"));
            assert!(
                last.contains("INVALID_ARGUMENT") && last.contains(want),
                "{want}: {texts:?}"
            );
            assert_eq!(close, Some(want_code), "{want}");
        }
    }
    // gRPC-only: a request with no kind set.
    let (_, status) = grpc_raw(server.grpc, vec![pb::AnimateRequest { kind: None }])
        .await
        .unwrap();
    assert!(status.unwrap().message().contains("empty AnimateRequest"));

    let r = good.await.unwrap();
    assert_eq!(r.error, None, "the good session failed");
    assert_eq!(
        r.indices.len() as u64,
        r.expected,
        "the good session lost frames"
    );
    let mut lat = r.server_latency.clone();
    lat.sort_by(f64::total_cmp);
    assert!(
        lat[lat.len() / 2] < 0.05,
        "the good session lost its cadence: median server latency {} s",
        lat[lat.len() / 2]
    );
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_server_answers_resource_exhausted() {
    use futures::{SinkExt, StreamExt};
    let server = TestServer::start(&["--max-sessions", "2"]).await.unwrap();
    let mut held = vec![];
    for _ in 0..2 {
        let (mut ws, _) = tokio_tungstenite::connect_async(server.ws_target())
            .await
            .unwrap();
        ws.send(Message::text(
            r#"{"type":"config","sample_rate":16000,"encoding":"pcm_s16le"}"#,
        ))
        .await
        .unwrap();
        held.push(ws);
    }
    // Both admitted: each has its `started`.
    for ws in &mut held {
        let started = tokio::time::timeout(Duration::from_secs(10), ws.next())
            .await
            .expect("started within 10 s");
        assert!(
            matches!(&started, Some(Ok(Message::Text(t))) if t.contains("\"started\"")),
            "{started:?}"
        );
    }
    let (_, status) = grpc_raw(
        server.grpc,
        vec![config_request(16_000, pb::AudioEncoding::PcmS16le)],
    )
    .await
    .unwrap();
    let status = status.expect("refused");
    assert_eq!(status.code(), tonic::Code::ResourceExhausted, "{status:?}");
    assert_eq!(status_reason(&status).as_deref(), Some("SERVER_FULL"));
    assert!(status.message().contains("full"), "{}", status.message());
    let (texts, close) = ws_raw(
        &server.ws_target(),
        vec![Message::text(
            r#"{"type":"config","sample_rate":16000,"encoding":"pcm_s16le"}"#,
        )],
    )
    .await
    .unwrap();
    assert_eq!(close, Some(4429));
    assert!(texts.last().unwrap().contains("RESOURCE_EXHAUSTED"));
    assert_eq!(
        ws_error_reason(texts.last().unwrap()).as_deref(),
        Some("SERVER_FULL")
    );
    drop(held);
    // Places come back as soon as the held sessions' connections close.
    let resp = poll_until("places freed", Duration::from_secs(5), || async {
        let (resp, status) = grpc_raw(
            server.grpc,
            vec![
                config_request(16_000, pb::AudioEncoding::PcmS16le),
                end_request(),
            ],
        )
        .await
        .unwrap();
        status.map_or(Ok(resp), Err)
    })
    .await;
    assert!(matches!(
        resp.last().unwrap().kind,
        Some(pb::animate_response::Kind::Ended(_))
    ));
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_that_vanishes_frees_its_session_at_once() {
    use facestream_proto::v1::face_animation_client::FaceAnimationClient;
    let server = TestServer::start(&["--max-sessions", "1"]).await.unwrap();
    {
        let mut client = FaceAnimationClient::connect(format!("http://{}", server.grpc))
            .await
            .unwrap();
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        tx.send(config_request(16_000, pb::AudioEncoding::PcmS16le))
            .await
            .unwrap();
        tx.send(audio_request(vec![0; 3200])).await.unwrap();
        let mut resp = client
            .animate(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await
            .unwrap()
            .into_inner();
        let first = resp.message().await.unwrap().unwrap();
        assert!(matches!(
            first.kind,
            Some(pb::animate_response::Kind::Started(_))
        ));
        // The client goes away mid-session: no end, no close, the connection just drops.
        drop(resp);
        drop(tx);
        drop(client);
    }
    let begin = Instant::now();
    poll_until(
        "the vanished client's place freed",
        Duration::from_secs(2),
        || async {
            let (_, status) = grpc_raw(
                server.grpc,
                vec![
                    config_request(16_000, pb::AudioEncoding::PcmS16le),
                    end_request(),
                ],
            )
            .await
            .unwrap();
            match status {
                None => Ok(()),
                Some(s) => {
                    assert_eq!(s.code(), tonic::Code::ResourceExhausted, "{s:?}");
                    Err(s.code())
                }
            }
        },
    )
    .await;
    eprintln!(
        "place freed {:.0} ms after the client vanished",
        begin.elapsed().as_secs_f64() * 1e3
    );
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn huge_floats_at_a_resampled_rate_are_clamped_not_a_panic() {
    let server = TestServer::start(&[]).await.unwrap();
    // Both resampler paths: the FFT one (22050 Hz) and the sinc one (22051 Hz).
    for rate in [22_050u32, 22_051] {
        let pcm: Vec<f32> = (0..rate)
            .map(|i| if i % 100 < 50 { 1e37 } else { -3e38 })
            .collect();
        let reqs = vec![
            cfg(|c| {
                c.sample_rate = rate;
                c.encoding = pb::AudioEncoding::PcmF32le as i32;
            }),
            audio_request(f32_bytes(&pcm)),
            end_request(),
        ];
        let (resp, status) = grpc_raw(server.grpc, reqs).await.unwrap();
        assert!(status.is_none(), "{rate} Hz: {status:?}");
        let frames = frame_count(&resp);
        assert_eq!(frames, 30, "{rate} Hz: one second, every frame");
        assert!(matches!(
            resp.last().unwrap().kind,
            Some(pb::animate_response::Kind::Ended(_))
        ));
    }
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn time_limits_end_sessions_with_deadline_exceeded_and_cannot_be_gamed() {
    let server = TestServer::start(&[
        "--config-timeout-secs",
        "0.5",
        "--idle-timeout-secs",
        "1",
        "--max-session-secs",
        "2.5",
    ])
    .await
    .unwrap();
    // No config.
    let (tx, rx) = tokio::sync::mpsc::channel::<pb::AnimateRequest>(4);
    let mut client =
        pb::face_animation_client::FaceAnimationClient::connect(format!("http://{}", server.grpc))
            .await
            .unwrap();
    let mut resp = client
        .animate(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let status = resp.message().await.unwrap_err();
    assert_eq!(status.code(), tonic::Code::DeadlineExceeded, "{status:?}");
    assert!(status.message().contains("no config within 0.5 s"));
    drop(tx);
    let (texts, close) = ws_raw(&server.ws_target(), vec![]).await.unwrap();
    assert_eq!(close, Some(4408), "{texts:?}");

    // Empty chunks (and updates) every 200 ms do not keep a session: audio does.
    let (tx, rx) = tokio::sync::mpsc::channel::<pb::AnimateRequest>(64);
    tx.send(cfg(|_| {})).await.unwrap();
    let mut resp = client
        .animate(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    let t0 = Instant::now();
    let feeder = tokio::spawn(async move {
        for _ in 0..40 {
            if tx.send(audio_request(vec![])).await.is_err() {
                return;
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    });
    let mut reason = None;
    let status = loop {
        match resp.message().await {
            Ok(Some(m)) => {
                if let Some(pb::animate_response::Kind::Ended(e)) = m.kind {
                    reason = Some(e.reason());
                }
            }
            Ok(None) => panic!("ended without a status"),
            Err(s) => break s,
        }
    };
    assert_eq!(
        reason,
        Some(pb::EndReason::Idle),
        "ended, with why, before the status"
    );
    assert_eq!(status.code(), tonic::Code::DeadlineExceeded);
    assert!(
        status.message().contains("no audio for 1 s"),
        "{}",
        status.message()
    );
    let waited = t0.elapsed();
    assert!(
        waited >= Duration::from_millis(900) && waited < Duration::from_secs(4),
        "{waited:?}"
    );
    feeder.abort();

    // Real-time audio keeps it, up to --max-session-secs.
    let pcm = audio::speech_like(16_000, 10.0, 3);
    let opts = SessionOptions {
        target: server.grpc_target().parse().unwrap(),
        config: client_config(16_000),
        chunk_ms: 20.0,
        realtime: true,
        others: vec![],
        max_reconnects: 0,
        drop_after: None,
    };
    let t0 = Instant::now();
    let r = session::run(&opts, &pcm, |_, _| {}).await;
    let e = r.error.unwrap();
    assert!(
        e.contains("DeadlineExceeded") && e.contains("maximum length of 2.5 s"),
        "{e}"
    );
    assert!(t0.elapsed() < Duration::from_secs(5));
    assert!(
        r.indices.len() >= 60,
        "frames until the limit: {}",
        r.indices.len()
    );
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_that_stops_reading_loses_its_slot() {
    let server = TestServer::start(&["--max-sessions", "1", "--send-timeout-secs", "1"])
        .await
        .unwrap();
    // Two minutes of audio sent as fast as it goes, and not one response read. HTTP/2's
    // smallest windows, so that the server feels it soon (hyper's defaults hold 2 MiB).
    let (tx, rx) = tokio::sync::mpsc::channel::<pb::AnimateRequest>(16);
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{}", server.grpc))
        .unwrap()
        .initial_stream_window_size(65_535)
        .initial_connection_window_size(65_535)
        .connect()
        .await
        .unwrap();
    let mut client = pb::face_animation_client::FaceAnimationClient::new(channel);
    let pcm = audio::speech_like(16_000, 120.0, 8);
    let feeder = tokio::spawn(async move {
        let _ = tx.send(cfg(|_| {})).await;
        for c in pcm.bytes.chunks(3200) {
            if tx.send(audio_request(c.to_vec())).await.is_err() {
                return;
            }
        }
        // Keep the request stream open.
        tokio::time::sleep(Duration::from_secs(60)).await;
    });
    let stalled = client
        .animate(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .unwrap();
    let t0 = Instant::now();
    poll_until(
        "the stalled session's slot freed",
        Duration::from_secs(20),
        || async {
            let r = good_session(server.grpc_target()).await;
            match r.error {
                None => Ok(()),
                Some(e) => {
                    assert!(r.refused, "{e}");
                    Err(e)
                }
            }
        },
    )
    .await;
    eprintln!(
        "slot freed {:.1} s after the stalled session began",
        t0.elapsed().as_secs_f64()
    );
    let (_, metrics) = http_get(server.http, "/metrics").await.unwrap();
    assert!(metrics.contains(r#"facestream_errors_total{kind="resource_exhausted"}"#));
    drop(stalled);
    feeder.abort();
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_panic_ends_only_its_session_with_internal_and_the_worker_restarts() {
    // TestServer runs one worker: the second fault lands on the worker every later
    // session needs.
    // A session's panic touches no other session; a worker's fails its whole batch
    // (whichever sessions were batched with the fault), so the bystander runs beside the
    // first fault only.
    let server = TestServer::start(&[]).await.unwrap();
    let mut good = Some(tokio::spawn(good_session(server.grpc_target())));
    for label in ["fault:panic-in-session", "fault:panic-in-inference"] {
        if label == "fault:panic-in-inference" {
            let r = good.take().unwrap().await.unwrap();
            assert_eq!(r.error, None, "beside a session's panic");
            assert_eq!(r.indices.len() as u64, r.expected);
        }
        let pcm = audio::speech_like(16_000, 0.5, 2);
        let reqs = vec![
            cfg(|c| c.client_label = label.into()),
            audio_request(pcm.bytes.clone()),
            end_request(),
        ];
        let (_, status) = grpc_raw(server.grpc, reqs).await.unwrap();
        let status = status.unwrap_or_else(|| panic!("{label}: a panic looked like success"));
        assert_eq!(status.code(), tonic::Code::Internal, "{label}: {status:?}");
        assert!(
            status.message().contains("this is a bug"),
            "{label}: {}",
            status.message()
        );
        let ws = vec![
            Message::text(format!(
                r#"{{"type":"config","sample_rate":16000,"encoding":"pcm_s16le","client_label":"{label}"}}"#
            )),
            Message::binary(pcm.bytes.clone()),
            Message::text(r#"{"type":"end"}"#),
        ];
        let (texts, close) = ws_raw(&server.ws_target(), ws).await.unwrap();
        assert_eq!(close, Some(1011), "{label}: {texts:?}");
        assert!(texts.last().unwrap().contains("INTERNAL"));
    }
    // The restarted worker serves.
    assert_eq!(good_session(server.grpc_target()).await.error, None);
    assert_eq!(http_get(server.http, "/readyz").await.unwrap().0, 200);
    let (_, metrics) = http_get(server.http, "/metrics").await.unwrap();
    assert!(
        metrics.contains(r#"facestream_panics_total{where="session"}"#),
        "{metrics}"
    );
    assert!(metrics.contains(r#"facestream_panics_total{where="inference"}"#));
    server.stop().await.unwrap();
}

//! The server as an operator runs it: the real binaries, graceful shutdown, the offline
//! file mode, and the bundled client's load mode, including a server killed mid-run.

use std::process::Command;
use std::time::Duration;

use facestream_client::audio;
use facestream_client::load::{self, LoadOptions};
use facestream_client::session::SessionOptions;
use facestream_tests::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_flushes_live_sessions_and_ends_them() {
    // No --resume-key: a drained session flushes what it owes.
    let server = TestServer::start(&["--shutdown-timeout-secs", "0.5"])
        .await
        .unwrap();
    let pcm = audio::speech_like(16_000, 5.0, 2);
    let opts = SessionOptions {
        target: server.grpc_target().parse().unwrap(),
        config: client_config(16_000),
        chunk_ms: 20.0,
        realtime: true,
        others: vec![],
        max_reconnects: 0,
        drop_after: None,
    };
    // A second of its frames in: the session is well under way when the drain comes.
    let (live, signal) = spawn_session(opts, pcm, 30);
    under_way(signal).await;
    server.stop().await.unwrap();
    let (r, _) = live.await.unwrap();
    let (frames, seconds) = r
        .ended
        .expect("the live session was ended with SessionEnded, not cut off");
    assert!(
        seconds > 0.9 && seconds < 4.0,
        "audio received before the drain: {seconds}"
    );
    assert_eq!(
        frames,
        ((seconds * 30.0) - 1e-9).ceil() as u64,
        "every frame owed for the audio received was sent"
    );
    assert_eq!(r.indices.len() as u64, frames);
}

#[test]
fn the_binary_logs_its_addresses_and_serves() {
    let server = ChildServer::spawn(&[]).unwrap();
    let out = Command::new(binary("facestream-client"))
        .args([
            "--target",
            &format!("grpc://{}", server.grpc),
            "--json",
            "load",
            "--sessions",
            "3",
            "--duration",
            "2",
            "--quiet",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "load failed: {}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let rep: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(rep["started"], 3);
    assert_eq!(rep["completed"], 3);
    assert_eq!(rep["frames_expected"], 180);
    assert_eq!(rep["frames_received"], 180);
    assert_eq!(rep["frames_missing"], 0);
    assert!(rep["server"]["p99_ms"].as_f64().unwrap() > 0.0);
    assert!(rep["end_to_end"]["p99_ms"].as_f64().unwrap() > 0.0);
    eprintln!("load of 3 sessions: {}", rep["end_to_end"]);
    // The WebSocket side of the same binary.
    let out = Command::new(binary("facestream-client"))
        .args([
            "--target",
            &format!("ws://{}/v1/animate", server.http),
            "--json",
            "load",
            "--sessions",
            "2",
            "--duration",
            "1",
            "--quiet",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// `--inference-scheduling batch` puts every inference thread, and no other, under
/// SCHED_BATCH before the server listens; `inherit` leaves them as the process started.
#[test]
fn inference_threads_take_the_scheduling_policy_asked_for() {
    const SCHED_OTHER: u32 = 0;
    const SCHED_BATCH: u32 = 3;
    for (value, expected) in [("batch", SCHED_BATCH), ("inherit", SCHED_OTHER)] {
        let server =
            ChildServer::spawn(&["--inference-scheduling", value, "--workers", "2"]).unwrap();
        // Its addresses are logged once the engine has started, each worker having
        // applied its policy before it took work.
        assert_eq!(
            server.thread_policies("facestream-infe"),
            vec![expected; 2],
            "--inference-scheduling {value}"
        );
        let others = server.thread_policies("");
        assert_eq!(
            others.iter().filter(|&&p| p == SCHED_BATCH).count(),
            if value == "batch" { 2 } else { 0 },
            "only the inference threads change: {others:?}"
        );
        let logged = if value == "batch" { "Batch" } else { "Inherit" };
        let lines = server.log.lock().unwrap().clone();
        assert_eq!(
            lines
                .iter()
                .filter(|l| l.contains("inference threads started") && l.contains(logged))
                .count(),
            1,
            "the start-up log says which policy the inference threads run under"
        );
    }
}

/// `kill -9` leaves sessions that asked for no snapshots nothing to resume: no snapshot
/// was made and the token's session died with the process. Each session tries its token
/// again (the client cannot tell a dead server from a dropped connection), then fails
/// with what it had; the frames it had not received are lost, and counted.
#[test]
fn a_server_killed_mid_run_is_reported_as_failures() {
    let mut server = ChildServer::spawn(&[]).unwrap();
    let target = format!("grpc://{}", server.grpc);
    let client = std::thread::spawn(move || {
        Command::new(binary("facestream-client"))
            .args([
                "--target",
                &target,
                "--json",
                "load",
                "--sessions",
                "4",
                "--duration",
                "4",
                "--quiet",
            ])
            .output()
            .unwrap()
    });
    // A second of each session's frames sent, then the kill.
    tokio::runtime::Runtime::new()
        .unwrap()
        .block_on(wait_for_metric(
            &server.http,
            "facestream_frames_total",
            4.0 * 30.0,
        ));
    server.child.kill().unwrap();
    let out = client.join().unwrap();
    assert_eq!(
        out.status.code(),
        Some(1),
        "the load must fail: {}",
        String::from_utf8_lossy(&out.stdout)
    );
    let rep: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(rep["failed"], 4, "{rep}");
    assert!(rep["frames_missing"].as_u64().unwrap() > 0);
    assert_eq!(
        rep["frames_received"].as_u64().unwrap() + rep["frames_missing"].as_u64().unwrap(),
        rep["frames_expected"].as_u64().unwrap(),
        "what is lost is counted: {rep}"
    );
    // Each session's last try found no server there: refused as it connected, or cut
    // off on a socket the dying process still held.
    assert!(
        rep["errors"].as_array().unwrap().iter().all(|e| {
            let e = e.as_str().unwrap();
            e.contains("Connection refused") || e.contains("transport error")
        }),
        "the last tries name the dead server: {rep}"
    );
}

#[test]
fn animate_writes_every_frame_of_a_file() {
    let dir = tempdir("animate");
    let wav = espeak_wav(&dir, "Open the window, please.", 16_000).unwrap();
    let pcm = audio::read(&wav, None).unwrap();
    let expected = ((pcm.frames() as f64 * 30.0 / 16_000.0) - 1e-9).ceil() as usize;
    let json = dir.join("frames.json");
    let animate_json = |flags: &[&str]| -> serde_json::Value {
        let st = Command::new(binary("facestream-server"))
            .arg("animate")
            .args(flags)
            .arg(&wav)
            .arg("-o")
            .arg(&json)
            .status()
            .unwrap();
        assert!(st.success(), "animate {flags:?}");
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap()
    };
    let v = animate_json(&[]);
    assert_eq!(v["frames"].as_array().unwrap().len(), expected);
    assert_eq!(v["channels"].as_array().unwrap().len(), 46);
    assert_eq!(v["look_ahead_ms"], 0.0);
    // A look-ahead model, chosen by name: same frame count, its look-ahead reported.
    let look = look_ahead_model(&dir, 3_840).unwrap();
    let models = format!("{},{}", default_model_dir().display(), look.display());
    let la = animate_json(&["--models", &models, "--model", "look-ahead-test"]);
    assert_eq!(la["model"], "look-ahead-test");
    assert!((la["look_ahead_ms"].as_f64().unwrap() - 3_840.0 / 44.1).abs() < 1e-9);
    assert_eq!(la["frames"].as_array().unwrap().len(), expected);
    assert_ne!(
        la["frames"][expected / 2]["weights"],
        v["frames"][expected / 2]["weights"]
    );
    // ARKit's 52 from the same run: the model's map of its own channels (smile reads one
    // to one), the head as it was.
    let ar = animate_json(&["--rig", "arkit52"]);
    assert_eq!(ar["channels"].as_array().unwrap().len(), 52);
    assert_eq!(ar["channels"][17], "jawOpen");
    assert_eq!(ar["channels"][23], "mouthSmileLeft");
    assert_eq!(v["channels"][30], "MouthSmile_L");
    assert_eq!(ar["frames"].as_array().unwrap().len(), expected);
    // Two processes: tract's plans are chosen by their timing at load, so on the tract
    // path the same frame may be summed in another order (last bits only).
    let close = |a: &serde_json::Value, b: &serde_json::Value| {
        (a.as_f64().unwrap() - b.as_f64().unwrap()).abs() < 1e-6
    };
    for t in [0, expected / 2, expected - 1] {
        assert!(
            close(
                &ar["frames"][t]["weights"][23],
                &v["frames"][t]["weights"][30]
            ),
            "frame {t}"
        );
        for angle in ["yaw", "pitch", "roll"] {
            assert!(
                close(
                    &ar["frames"][t]["head_angles"][angle],
                    &v["frames"][t]["head_angles"][angle]
                ),
                "frame {t} {angle}"
            );
        }
    }
    let csv = dir.join("frames.csv");
    let st = Command::new(binary("facestream-server"))
        .arg("animate")
        .arg(&wav)
        .arg("-o")
        .arg(&csv)
        .status()
        .unwrap();
    assert!(st.success());
    let text = std::fs::read_to_string(&csv).unwrap();
    assert_eq!(
        text.lines().count(),
        expected + 1,
        "header + one line per frame"
    );
    assert!(text.starts_with("index,timestamp,qw,qx,qy,qz,yaw,pitch,roll,latency,EyeBlink_L"));
    let st = Command::new(binary("facestream-server"))
        .arg("animate")
        .arg(dir.join("missing.wav"))
        .arg("-o")
        .arg(&csv)
        .output()
        .unwrap();
    assert!(!st.status.success());
    assert!(String::from_utf8_lossy(&st.stderr).contains("missing.wav"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn load_of_a_few_sessions_in_process_has_no_errors() {
    let server = TestServer::start(&[]).await.unwrap();
    let pcm = audio::speech_like(16_000, 2.0, 5);
    let opts = LoadOptions {
        session: SessionOptions {
            target: server.ws_target().parse().unwrap(),
            config: client_config(16_000),
            chunk_ms: 20.0,
            realtime: true,
            others: vec![],
            max_reconnects: 0,
            drop_after: None,
        },
        sessions: 5,
        ramp_per_second: 20.0,
        progress: false,
    };
    let rep = load::run(&opts, &pcm).await;
    assert_eq!(rep.error_count(), 0, "{}", rep.human());
    assert_eq!(rep.frames_received, 5 * 60);
    server.stop().await.unwrap();
}

#[test]
fn sigterm_drains_and_exits_cleanly() {
    let mut server = ChildServer::spawn(&["--shutdown-timeout-secs", "5"]).unwrap();
    let pid = server.child.id().to_string();
    let st = Command::new("kill").args(["-TERM", &pid]).status().unwrap();
    assert!(st.success());
    let code = poll_until_blocking("exit after SIGTERM", Duration::from_secs(15), || {
        server.child.try_wait().unwrap().ok_or("running")
    });
    assert!(code.success(), "exit status after SIGTERM: {code}");
}

/// One second of 16 kHz s16 audio: 30 frames.
fn one_second() -> Vec<u8> {
    audio::speech_like(16_000, 1.0, 4).bytes
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_half_close_without_end_is_the_end_of_audio() {
    use facestream_proto::v1 as pb;
    let server = TestServer::start(&[]).await.unwrap();
    let (responses, status) = grpc_raw(
        server.grpc,
        vec![
            config_request(16_000, pb::AudioEncoding::PcmS16le),
            audio_request(one_second()),
        ],
    )
    .await
    .unwrap();
    assert!(status.is_none(), "{status:?}");
    let frames = frame_count(&responses);
    assert_eq!(frames, 30, "every frame owed");
    let Some(pb::animate_response::Kind::Ended(e)) = &responses.last().unwrap().kind else {
        panic!("no ended after a half-close");
    };
    assert_eq!(e.reason(), pb::EndReason::Completed);
    assert_eq!(e.frames, 30);
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_drained_session_says_so_on_both_transports() {
    use facestream_proto::v1 as pb;
    use futures::{SinkExt, StreamExt};
    use tokio_tungstenite::tungstenite::Message;
    let server = TestServer::start(&["--shutdown-timeout-secs", "0.5"])
        .await
        .unwrap();
    // gRPC: a session that has sent half a second and is waiting for more.
    let (tx, mut grpc) = open_stream(
        server.grpc,
        vec![
            config_request(16_000, pb::AudioEncoding::PcmS16le),
            audio_request(s16_bytes(&vec![0.1; 8_000])),
        ],
    )
    .await;
    // WebSocket: the same.
    let (mut ws, _) = tokio_tungstenite::connect_async(server.ws_target())
        .await
        .unwrap();
    ws.send(Message::text(
        r#"{"type":"config","sample_rate":16000,"encoding":"pcm_s16le"}"#,
    ))
    .await
    .unwrap();
    ws.send(Message::binary(s16_bytes(&vec![0.1; 8_000])))
        .await
        .unwrap();
    // Both have their first frames before the drain begins.
    let first = grpc.message().await.unwrap().unwrap();
    assert!(matches!(
        first.kind,
        Some(pb::animate_response::Kind::Started(_))
    ));
    loop {
        match ws.next().await.unwrap().unwrap() {
            Message::Text(t) if t.contains("\"frame\"") => break,
            _ => {}
        }
    }
    let stopping = tokio::spawn(server.stop());
    let mut frames = 0;
    let status = loop {
        match tokio::time::timeout(Duration::from_secs(20), grpc.message())
            .await
            .expect("the drained gRPC session ended")
        {
            Ok(Some(m)) => match m.kind {
                Some(pb::animate_response::Kind::Frame(_)) => frames += 1,
                Some(pb::animate_response::Kind::Ended(e)) => {
                    assert_eq!(e.reason(), pb::EndReason::Draining);
                    assert_eq!(e.frames, 15, "half a second's frames, all of them");
                }
                _ => {}
            },
            Ok(None) => panic!("the stream ended OK: a drain must not look like completion"),
            Err(s) => break s,
        }
    };
    assert_eq!(frames, 15);
    assert_eq!(status.code(), tonic::Code::Unavailable, "{status:?}");
    assert!(status.message().contains("shutting down"), "{status:?}");
    drop(tx);
    let mut texts = Vec::new();
    let close = loop {
        match tokio::time::timeout(Duration::from_secs(20), ws.next())
            .await
            .expect("the drained WebSocket session ended")
        {
            Some(Ok(Message::Text(t))) => texts.push(t.to_string()),
            Some(Ok(Message::Close(f))) => break f.map(|f| u16::from(f.code)),
            Some(Ok(_)) => {}
            Some(Err(e)) => panic!("{e}"),
            None => break None,
        }
    };
    let ended = texts
        .iter()
        .find(|t| t.contains("\"ended\""))
        .expect("ended before the close");
    assert!(ended.contains("\"reason\":\"draining\""), "{ended}");
    assert!(texts.last().unwrap().contains("UNAVAILABLE"), "{texts:?}");
    assert_eq!(close, Some(1001), "going away");
    stopping.await.unwrap().unwrap();
}

/// The gRPC health of the whole server ("") and the HTTP readiness, as a balancer sees
/// them.
async fn readiness(server: &TestServer) -> (i32, u16, String) {
    use tonic_health::pb::{health_client::HealthClient, HealthCheckRequest};
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{}", server.grpc))
        .expect("a URI")
        .connect()
        .await
        .expect("the server accepts connections");
    let mut health = HealthClient::new(channel);
    let status = health
        .check(HealthCheckRequest {
            service: String::new(),
        })
        .await
        .expect("health answers")
        .into_inner()
        .status;
    let (code, body) = http_get(server.http, "/readyz").await.expect("/readyz");
    (status, code, body)
}

/// Polls [`readiness`] (at most 10 s) until `want` holds.
async fn readiness_until(
    server: &TestServer,
    what: &str,
    want: impl Fn(&(i32, u16, String)) -> bool,
) -> (i32, u16, String) {
    poll_until(what, Duration::from_secs(10), || async {
        let r = readiness(server).await;
        if want(&r) {
            Ok(r)
        } else {
            Err(r)
        }
    })
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn readiness_goes_false_at_the_high_water_mark_and_back_below_it() {
    use tonic_health::ServingStatus;
    let (serving, not_serving) = (
        ServingStatus::Serving as i32,
        ServingStatus::NotServing as i32,
    );
    let server = TestServer::start(&["--max-sessions", "3", "--ready-max-sessions", "2"])
        .await
        .unwrap();
    let r = readiness(&server).await;
    assert_eq!((r.0, r.1, r.2.as_str()), (serving, 200, "ready\n"));
    let mut held = vec![held_session(server.grpc, None).await];
    assert_eq!(
        readiness(&server).await.1,
        200,
        "one session: below the mark"
    );
    held.push(held_session(server.grpc, None).await);
    let r = readiness_until(&server, "at the mark", |r| r.0 == not_serving).await;
    assert_eq!((r.1, r.2.as_str()), (503, "full\n"));
    // Full for the balancer, not for the server: a third session still gets in, and the
    // ones open go on.
    held.push(held_session(server.grpc, None).await);
    for (tx, stream) in &mut held {
        tx.send(audio_request(s16_bytes(&vec![0.1; 1_600])))
            .await
            .unwrap();
        assert!(stream.message().await.expect("still served").is_some());
    }
    held.truncate(1);
    let r = readiness_until(&server, "below the mark", |r| r.0 == serving && r.1 == 200).await;
    assert_eq!(r.2, "ready\n");
    drop(held);
    server.stop().await.unwrap();
}

/// A WebSocket client that is still sending when the session ends, and reads only after
/// the server has let the connection go, still gets every frame, `ended` and the close
/// frame. Its receive window is kept tiny, so most of that is still queued in the server
/// when it finishes: a server that dropped the socket with the client's last audio unread
/// would reset the connection, and a reset throws the queue away (what a slow reader, or
/// a proxy under load, loses). The server reads on until the client's close frame, or,
/// as here where the client does not read, until its bound; then the connection ends
/// with a plain FIN and the queue drains as the client reads.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_still_sending_when_the_session_ends_gets_all_of_it() {
    use futures::{SinkExt, StreamExt};
    use tokio_tungstenite::tungstenite::Message;
    let server = ChildServer::spawn(&[]).unwrap();
    let http: std::net::SocketAddr = server.http.parse().unwrap();
    let socket = tokio::net::TcpSocket::new_v4().unwrap();
    socket.set_recv_buffer_size(1024).unwrap();
    let tcp = socket.connect(http).await.unwrap();
    let url = format!("ws://{http}/v1/animate");
    let (mut ws, _) = tokio_tungstenite::client_async(url, tcp).await.unwrap();
    ws.send(Message::text(
        r#"{"type":"config","sample_rate":16000,"encoding":"pcm_s16le"}"#,
    ))
    .await
    .unwrap();
    let chunk = s16_bytes(&[0.1; 320]);
    // 0.2 s of audio: six frames, whose text (with `ended`) outgrows the window but not
    // the server's send buffer, so its writer finishes without the client reading.
    for _ in 0..10 {
        ws.send(Message::binary(chunk.clone())).await.unwrap();
    }
    ws.send(Message::text(r#"{"type":"end"}"#)).await.unwrap();
    // Audio after the end: the server's session no longer reads it.
    for _ in 0..10 {
        ws.send(Message::binary(chunk.clone())).await.unwrap();
    }
    // The connection gone from the server's count (only the scrape's own is left).
    wait_for_metric_to(
        &server.http,
        "facestream_connections",
        "down to the scrape's own",
        |v| v <= 1.0,
    )
    .await;
    let mut frames = 0;
    let mut texts = Vec::new();
    let close = loop {
        match tokio::time::timeout(Duration::from_secs(20), ws.next())
            .await
            .expect("the rest of the session within 20 s")
        {
            Some(Ok(Message::Text(t))) if t.contains("\"frame\"") => frames += 1,
            Some(Ok(Message::Text(t))) => texts.push(t.to_string()),
            Some(Ok(Message::Close(f))) => break f.map(|f| u16::from(f.code)),
            Some(Ok(_)) => {}
            Some(Err(e)) => panic!("after {frames} frames and {texts:?}: {e}"),
            None => panic!("after {frames} frames and {texts:?}: no close frame"),
        }
    };
    assert_eq!(frames, 6, "{texts:?}");
    assert!(
        texts.last().is_some_and(|t| t.contains("\"ended\"")),
        "{texts:?}"
    );
    assert_eq!(close, Some(1000));
}

//! Sessions that outlive their connection: a drained session resumed from its snapshot on
//! another replica, a dropped connection resumed by its token, a rolling restart of two
//! real server binaries under load, and what the server refuses to resume.

use std::process::Command;
use std::time::Duration;

use facestream_client::audio::{self, Pcm};
use facestream_client::conn::Frame;
use facestream_client::session::{self, SessionOptions, SessionResult};
use facestream_tests::*;

const KEY: &str = "a-resume-key-shared-by-the-replicas";

fn options(target: String, others: Vec<String>, pcm: &Pcm) -> SessionOptions {
    SessionOptions {
        target: target.parse().unwrap(),
        others: others.iter().map(|t| t.parse().unwrap()).collect(),
        config: client_config(pcm.rate),
        chunk_ms: 20.0,
        realtime: true,
        max_reconnects: 3,
        drop_after: None,
    }
}

async fn run(opts: SessionOptions, pcm: Pcm) -> (SessionResult, Vec<Frame>) {
    tokio::spawn(async move {
        let mut frames = vec![];
        let r = session::run(&opts, &pcm, |f, _| frames.push(f.clone())).await;
        (r, frames)
    })
    .await
    .unwrap()
}

/// The same audio in one unbroken session, as fast as it goes.
async fn reference(target: String, pcm: &Pcm) -> Vec<Frame> {
    let mut opts = options(target, vec![], pcm);
    opts.realtime = false;
    let (r, frames) = run(opts, pcm.clone()).await;
    assert_eq!(r.error, None);
    frames
}

/// Every frame owed, once, in order, and each equal to the unbroken session's.
fn assert_continuous(r: &SessionResult, frames: &[Frame], reference: &[Frame], what: &str) {
    assert_eq!(r.error, None, "{what}");
    assert_eq!(r.missing(), 0, "{what}: frames lost");
    assert_eq!(r.duplicated(), 0, "{what}: frames twice");
    assert_eq!(frames.len(), reference.len(), "{what}: ceil(D·fps) frames");
    for (i, (f, g)) in frames.iter().zip(reference).enumerate() {
        assert_eq!(f.index, i as u64, "{what}: indices contiguous");
        let worst = max_difference(
            f.weights.iter().map(|&w| f64::from(w)),
            g.weights.iter().map(|&w| f64::from(w)),
        );
        let rot = max_difference(f.rotation.to_array(), g.rotation.to_array());
        assert!(
            worst <= 1e-5 && rot <= 1e-5,
            "{what}: frame {i} differs from the unbroken session by {worst} (weights), {rot} (rotation)"
        );
    }
}

/// The largest absolute difference between two sequences, item by item.
fn max_difference(a: impl IntoIterator<Item = f64>, b: impl IntoIterator<Item = f64>) -> f64 {
    a.into_iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

fn speech(name: &str) -> Pcm {
    let dir = tempdir(name);
    let wav = espeak_wav(
        &dir,
        "Bob bought a blue boat; we moved it over the pool, and you opened the window.",
        16_000,
    )
    .unwrap();
    let pcm = audio::read(&wav, None).unwrap();
    // Three seconds: the drain or the drop falls in the middle of speech.
    let keep = (3 * pcm.rate) as usize * 2;
    Pcm {
        bytes: pcm.bytes[..keep.min(pcm.bytes.len())].to_vec(),
        ..pcm
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_drained_session_resumes_from_its_snapshot_on_another_replica() {
    let pcm = speech("resume-snapshot");
    let dir = tempdir("resume-snapshot-models");
    // The default model, and one whose streams carry a running mean in their snapshot.
    let normalised = normalised_model(&dir).unwrap();
    let normalised = normalised.to_str().unwrap();
    for (model, ws) in [("default", false), ("default", true), (normalised, false)] {
        let mut flags = vec![
            "--resume-key",
            KEY,
            "--shutdown-timeout-secs",
            "1",
            "--drain-grace-secs",
            "0",
        ];
        if model != "default" {
            flags.extend(["--models", model]);
        }
        drained_and_resumed(&pcm, &flags, ws).await;
    }
}

/// A session on replica a, drained mid-speech, goes on on replica b with every frame
/// equal to an unbroken session's.
async fn drained_and_resumed(pcm: &Pcm, flags: &[&str], ws: bool) {
    let b = TestServer::start(flags).await.unwrap();
    let expected = reference(b.grpc_target(), pcm).await;
    let a = TestServer::start(flags).await.unwrap();
    let (at, to) = if ws {
        (a.ws_target(), b.ws_target())
    } else {
        (a.grpc_target(), b.grpc_target())
    };
    // Half a second of frames in before the drain.
    let (live, signal) = spawn_session(options(at, vec![to], pcm), pcm.clone(), 15);
    under_way(signal).await;
    // Live sessions go on for the shutdown timeout, then get their snapshot.
    a.stop().await.unwrap();
    let (r, frames) = live.await.unwrap();
    assert_eq!(
        r.reconnects, 1,
        "one move (ws {ws}, {flags:?}): {:?}",
        r.error
    );
    assert_continuous(&r, &frames, &expected, &format!("ws {ws}, {flags:?}"));
    b.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dropped_connection_resumes_by_its_token() {
    let pcm = speech("resume-token");
    let server = TestServer::start(&[]).await.unwrap();
    let expected = reference(server.grpc_target(), &pcm).await;
    for target in [server.grpc_target(), server.ws_target()] {
        let mut opts = options(target.clone(), vec![], &pcm);
        opts.drop_after = Some(1.3);
        let (r, frames) = run(opts, pcm.clone()).await;
        assert_eq!(r.reconnects, 1, "{target}: {:?}", r.error);
        assert_continuous(&r, &frames, &expected, &target);
    }
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn resumes_that_cannot_be_are_refused() {
    use facestream_proto::v1 as pb;
    let a = TestServer::start(&["--resume-key", KEY]).await.unwrap();
    let other_key = TestServer::start(&["--resume-key", "another-key-of-the-replicas"])
        .await
        .unwrap();
    let resume = |token: &str, snapshot: Vec<u8>, from: u64| pb::AnimateRequest {
        kind: Some(pb::animate_request::Kind::Config(pb::SessionConfig {
            resume_token: token.into(),
            resume_snapshot: snapshot,
            resume_from_frame: from,
            ..Default::default()
        })),
    };
    refused(
        a.grpc,
        resume("0123abcd", vec![], 0),
        "RESUME_TOKEN_UNKNOWN",
        "resume_token is not known here",
    )
    .await;
    refused(
        a.grpc,
        resume("", b"FSRS\x01\x00".to_vec(), 0),
        "RESUME_SNAPSHOT_REJECTED",
        "not a facestream snapshot",
    )
    .await;
    refused(
        a.grpc,
        resume(
            "",
            vec![0; facestream_server::resume::MAX_SNAPSHOT_BYTES + 1],
            0,
        ),
        "RESUME_SNAPSHOT_REJECTED",
        "more than the",
    )
    .await;
    refused(a.grpc, resume("t", vec![1], 0), "BAD_REQUEST", "send one").await;

    // A real snapshot: a drained session's.
    let b = TestServer::start(&["--resume-key", KEY, "--shutdown-timeout-secs", "0.3"])
        .await
        .unwrap();
    let (tx, mut stream) = open_stream(
        b.grpc,
        vec![
            config_request(16_000, pb::AudioEncoding::PcmS16le),
            audio_request(s16_bytes(&vec![0.1; 8_000])),
        ],
    )
    .await;
    // Stopping before the server has taken the audio would refuse the session or drain it
    // with nothing to hold: the first frame says all 8000 samples are in.
    loop {
        match stream.message().await {
            Ok(Some(pb::AnimateResponse {
                kind: Some(pb::animate_response::Kind::Frame(_)),
            })) => break,
            Ok(Some(_)) => {}
            other => panic!("a frame before the drain: {other:?}"),
        }
    }
    let stopping = tokio::spawn(b.stop());
    let mut snapshot = None;
    let status = loop {
        match stream.message().await {
            Ok(Some(m)) => {
                if let Some(pb::animate_response::Kind::Snapshot(s)) = m.kind {
                    snapshot = Some(s);
                }
            }
            Ok(None) => break None,
            Err(s) => break Some(s),
        }
    };
    assert_eq!(status.map(|s| s.code()), Some(tonic::Code::Unavailable));
    stopping.await.unwrap().unwrap();
    drop(tx);
    let snap = snapshot.expect("a drained session under --resume-key gets a snapshot");
    eprintln!(
        "snapshot of a session at frame {}: {} bytes",
        snap.next_frame,
        snap.data.len()
    );
    assert_eq!(snap.audio_samples, 8_000);
    assert!(snap.next_frame > 0 && snap.next_frame <= 15);

    // Another key: forged. One changed byte: forged. The wrong frame: out of reach. Other
    // settings: refused. Another build of the model: refused.
    refused(
        other_key.grpc,
        resume("", snap.data.clone(), snap.next_frame),
        "RESUME_SNAPSHOT_REJECTED",
        "does not verify",
    )
    .await;
    let mut changed = snap.data.clone();
    let at = changed.len() / 2;
    changed[at] ^= 0x10;
    refused(
        a.grpc,
        resume("", changed, snap.next_frame),
        "RESUME_SNAPSHOT_REJECTED",
        "does not verify",
    )
    .await;
    refused(
        a.grpc,
        resume("", snap.data.clone(), snap.next_frame + 1),
        "BAD_REQUEST",
        "out of reach",
    )
    .await;
    let mut other_rate = resume("", snap.data.clone(), snap.next_frame);
    if let Some(pb::animate_request::Kind::Config(c)) = &mut other_rate.kind {
        c.sample_rate = 48_000;
    }
    refused(
        a.grpc,
        other_rate,
        "BAD_REQUEST",
        "config.sample_rate differs",
    )
    .await;
    let dir = tempdir("resume-other-model");
    let window = window_only_model(&dir).unwrap();
    let again = || resume("", snap.data.clone(), snap.next_frame);
    let flags = |models: &std::path::Path| {
        vec![
            "--resume-key".to_owned(),
            KEY.into(),
            "--models".into(),
            models.display().to_string(),
        ]
    };
    refused_by(
        &flags(&window),
        again(),
        "RESUME_SNAPSHOT_REJECTED",
        "does not serve",
    )
    .await;
    // The same name on other files: the default model's, its manifest written anew.
    let copy = dir.join("default");
    std::fs::create_dir_all(&copy).unwrap();
    for f in ["column.onnx", "frame.onnx", "window.onnx"] {
        std::fs::copy(default_model_dir().join(f), copy.join(f)).unwrap();
    }
    let manifest: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(default_model_dir().join("manifest.json")).unwrap(),
    )
    .unwrap();
    std::fs::write(copy.join("manifest.json"), manifest.to_string()).unwrap();
    refused_by(
        &flags(&copy),
        again(),
        "RESUME_SNAPSHOT_REJECTED",
        "another build",
    )
    .await;
    // Older than the window of the server it is shown to.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let brief = ["--resume-key", KEY, "--resume-window-secs", "0.2"].map(String::from);
    refused_by(&brief, again(), "RESUME_SNAPSHOT_REJECTED", "resume window").await;
    // The real one resumes: the rest of its frames for the audio it holds, then more.
    let (responses, status) = grpc_raw(
        a.grpc,
        vec![
            resume("", snap.data.clone(), snap.next_frame),
            audio_request(s16_bytes(&vec![0.1; 8_000])),
            end_request(),
        ],
    )
    .await
    .unwrap();
    assert!(status.is_none(), "{status:?}");
    let Some(pb::animate_response::Kind::Started(s)) = &responses[0].kind else {
        panic!("started first");
    };
    assert!(s.resumed);
    assert_eq!((s.next_frame, s.audio_samples), (snap.next_frame, 8_000));
    assert_eq!(frame_count(&responses) as u64, 30 - snap.next_frame);
    a.stop().await.unwrap();
    other_key.stop().await.unwrap();
}

/// A config's snapshot_interval_ms: a snapshot after each interval's frames, every one of
/// which a second replica resumes; and what cannot have them is refused.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn snapshots_come_as_often_as_asked_and_each_resumes() {
    use facestream_proto::v1 as pb;
    let a = TestServer::start(&["--resume-key", KEY]).await.unwrap();
    let b = TestServer::start(&["--resume-key", KEY]).await.unwrap();
    let asking = |rate: u32, interval_ms: u32| {
        let mut c = config_request(rate, pb::AudioEncoding::PcmS16le);
        if let Some(pb::animate_request::Kind::Config(c)) = &mut c.kind {
            c.snapshot_interval_ms = interval_ms;
        }
        c
    };
    // 3.2 s in 100 ms chunks, at 30 fps: snapshots after frames 30, 60 and 90.
    let chunk = s16_bytes(&vec![0.1; 1_600]);
    let mut requests = vec![asking(16_000, 1_000)];
    requests.extend((0..32).map(|_| audio_request(chunk.clone())));
    requests.push(end_request());
    let (responses, status) = grpc_raw(a.grpc, requests).await.unwrap();
    assert!(status.is_none(), "{status:?}");
    let mut frames = 0u64;
    let mut snapshots = vec![];
    for r in &responses {
        match &r.kind {
            Some(pb::animate_response::Kind::Frame(_)) => frames += 1,
            Some(pb::animate_response::Kind::Snapshot(s)) => {
                assert_eq!(
                    s.next_frame, frames,
                    "a snapshot follows the frames it holds"
                );
                snapshots.push(s.clone());
            }
            _ => {}
        }
    }
    assert_eq!(frames, 96);
    let bytes = |kind: fn(&pb::animate_response::Kind) -> bool| -> usize {
        use prost::Message as _;
        responses
            .iter()
            .filter(|r| r.kind.as_ref().is_some_and(kind))
            .map(|r| r.encoded_len())
            .sum()
    };
    eprintln!(
        "on the wire (gRPC, protobuf): {} bytes of 96 frames, {} of {} snapshots",
        bytes(|k| matches!(k, pb::animate_response::Kind::Frame(_))),
        bytes(|k| matches!(k, pb::animate_response::Kind::Snapshot(_))),
        snapshots.len()
    );
    let at: Vec<u64> = snapshots.iter().map(|s| s.next_frame).collect();
    // Each after the 100 ms chunk that completes its frame.
    assert_eq!(at, [30, 60, 90], "{at:?}");
    let ended = responses.last().and_then(|r| match &r.kind {
        Some(pb::animate_response::Kind::Ended(e)) => Some(e.reason),
        _ => None,
    });
    assert_eq!(ended, Some(pb::EndReason::Completed as i32));
    // Each resumes elsewhere, with the rest of the audio, to the same 96 frames.
    for s in &snapshots {
        let from = s.audio_samples as usize;
        assert_eq!(from % 1_600, 0, "taken between chunks");
        let mut requests = vec![pb::AnimateRequest {
            kind: Some(pb::animate_request::Kind::Config(pb::SessionConfig {
                resume_snapshot: s.data.clone(),
                resume_from_frame: s.next_frame,
                ..Default::default()
            })),
        }];
        requests.extend((from / 1_600..32).map(|_| audio_request(chunk.clone())));
        requests.push(end_request());
        let (again, status) = grpc_raw(b.grpc, requests).await.unwrap();
        assert!(status.is_none(), "{status:?}");
        assert_eq!(frame_count(&again) as u64, 96 - s.next_frame);
    }
    // What cannot have them.
    refused(
        a.grpc,
        asking(16_000, 100),
        "BAD_REQUEST",
        "out of range: 500 to 30000",
    )
    .await;
    refused(
        a.grpc,
        asking(16_000, 31_000),
        "BAD_REQUEST",
        "out of range",
    )
    .await;
    refused(
        a.grpc,
        asking(16_001, 1_000),
        "BAD_REQUEST",
        "cannot resume",
    )
    .await;
    let plain = TestServer::start(&[]).await.unwrap();
    refused(
        plain.grpc,
        asking(16_000, 1_000),
        "BAD_REQUEST",
        "without --resume-key",
    )
    .await;
    plain.stop().await.unwrap();
    a.stop().await.unwrap();
    b.stop().await.unwrap();
}

/// `request` is refused with INVALID_ARGUMENT and `reason` in its `ErrorInfo`, its message
/// holding `needle`.
async fn refused(
    addr: std::net::SocketAddr,
    request: facestream_proto::v1::AnimateRequest,
    reason: &str,
    needle: &str,
) {
    let (_, status) = grpc_raw(addr, vec![request]).await.unwrap();
    let s = status.expect("refused");
    assert_eq!(s.code(), tonic::Code::InvalidArgument, "{s:?}");
    assert_eq!(status_reason(&s).as_deref(), Some(reason), "{s:?}");
    assert!(
        s.message().contains(needle),
        "{needle:?} in {:?}",
        s.message()
    );
}

/// [`refused`] by a server of its own, started with `flags`.
async fn refused_by(
    flags: &[String],
    request: facestream_proto::v1::AnimateRequest,
    reason: &str,
    needle: &str,
) {
    let flags: Vec<&str> = flags.iter().map(String::as_str).collect();
    let server = TestServer::start(&flags).await.unwrap();
    refused(server.grpc, request, reason, needle).await;
    server.stop().await.unwrap();
}

/// Two real server binaries with one --resume-key, a load over both, and each restarted
/// in turn: every session completes with every frame, in order, once.
#[test]
fn a_rolling_restart_loses_no_frame() {
    let flags = [
        "--resume-key",
        KEY,
        "--shutdown-timeout-secs",
        "1",
        "--drain-grace-secs",
        "0.5",
    ];
    let a = ChildServer::spawn(&flags).unwrap();
    let b = ChildServer::spawn(&flags).unwrap();
    let (grpc_a, grpc_b) = (a.grpc.clone(), b.grpc.clone());
    let targets = format!("grpc://{grpc_a},grpc://{grpc_b}");
    // Beside the load, one session of real speech writes its frames, to hold them to an
    // unbroken session's.
    let dir = tempdir("rolling-restart");
    let wav = espeak_wav(
        &dir,
        "Bob bought a blue boat. We moved the boat over the pool, and you opened the window \
         wide, so the moon and the warm wind came in, by the open door, before the morning.",
        16_000,
    )
    .unwrap();
    let moved = dir.join("moved.jsonl");
    let streamed = {
        let (targets, wav, moved) = (targets.clone(), wav.clone(), moved.clone());
        std::thread::spawn(move || {
            Command::new(binary("facestream-client"))
                .args(["--target", &targets, "stream"])
                .arg(&wav)
                .arg("-o")
                .arg(&moved)
                .output()
                .unwrap()
        })
    };
    let client = std::thread::spawn(move || {
        Command::new(binary("facestream-client"))
            .args([
                "--target",
                &targets,
                "--json",
                "load",
                "--sessions",
                "4",
                "--duration",
                "9",
                "--ramp",
                "100",
                "--quiet",
            ])
            .output()
            .unwrap()
    });
    let stop = |mut s: ChildServer| {
        s.signal("TERM");
        poll_until_blocking("exit after SIGTERM", Duration::from_secs(20), || {
            s.child.try_wait().unwrap().ok_or("running")
        });
    };
    let rt = tokio::runtime::Runtime::new().unwrap();
    // A's sessions (the stream and half the load) under way: a second of frames each.
    rt.block_on(wait_for_metric(&a.http, "facestream_frames_total", 90.0));
    stop(a);
    // The same address again: the client knows the replicas by address. B's sessions
    // go there once it is ready.
    let a = ChildServer::spawn_at(&grpc_a, &flags).unwrap();
    rt.block_on(a.wait_for_log("ready"));
    stop(b);
    let out = client.join().unwrap();
    let streamed = streamed.join().unwrap();
    let log = String::from_utf8_lossy(&streamed.stderr);
    assert!(streamed.status.success(), "{log}");
    assert!(log.contains("resumed over"), "the stream moved: {log}");
    assert_same_as_unbroken(&grpc_a, &wav, &moved);
    drop(a);
    let rep = assert_lossless_load(&out, 4 * 270);
    // Each session was on a restarted server at least once.
    assert!(rep["reconnects"].as_u64().unwrap() >= 4, "{rep}");
}

/// The frames `stream -o` wrote to `got` for `wav`: each equal (1e-5) to an unbroken
/// session's of the same audio on the server at `grpc`, with contiguous indices and as
/// many.
fn assert_same_as_unbroken(grpc: &str, wav: &std::path::Path, got: &std::path::Path) {
    let reference = got.with_extension("reference.jsonl");
    let st = Command::new(binary("facestream-client"))
        .args(["--target", &format!("grpc://{grpc}"), "stream", "--fast"])
        .arg(wav)
        .arg("-o")
        .arg(&reference)
        .status()
        .unwrap();
    assert!(st.success());
    let frames = |p: &std::path::Path| -> Vec<facestream_proto::ws::Frame<'static>> {
        std::fs::read_to_string(p)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    };
    let (got, want) = (frames(got), frames(&reference));
    assert_eq!(got.len(), want.len(), "ceil(D·fps) frames");
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert_eq!(g.index, i as u64, "contiguous");
        let (gr, wr) = (g.rotation, w.rotation);
        let rotation = [gr.w - wr.w, gr.x - wr.x, gr.y - wr.y, gr.z - wr.z];
        let weights = g
            .weights
            .iter()
            .zip(w.weights.iter())
            .map(|(x, y)| f64::from(x - y));
        for (key, d) in weights
            .map(|d| ("weights", d))
            .chain(rotation.map(|d| ("rotation", d)))
        {
            assert!(
                d.abs() <= 1e-5,
                "frame {i} {key} differs by {d} from the unbroken session"
            );
        }
    }
}

/// `load --json`'s report: every session completed with all `expected` frames, once and
/// in order.
fn assert_lossless_load(out: &std::process::Output, expected: u64) -> serde_json::Value {
    let rep: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "{e}: {}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        )
    });
    // The client's log, if any, with the report: what a failure needs to be understood.
    let why = format!("{rep}\n{}", String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{why}");
    assert_eq!(rep["completed"], rep["sessions"], "{why}");
    assert_eq!(rep["failed"], 0, "{why}");
    assert_eq!(rep["frames_missing"], 0, "{why}");
    assert_eq!(rep["frames_duplicated"], 0, "{why}");
    assert_eq!(rep["frames_out_of_order"], 0, "{why}");
    assert_eq!(rep["frames_expected"], expected, "{why}");
    assert_eq!(rep["frames_received"], expected, "{why}");
    rep
}

/// `kill -9` of a server whose sessions asked for snapshots as they go: each goes on from
/// its last one on the other replica (its token's server is gone), resending the audio
/// from there, and loses nothing: the frames after the snapshot come again, and the
/// client keeps one of each.
#[test]
fn a_killed_servers_sessions_go_on_from_their_last_snapshot() {
    let flags = ["--resume-key", KEY];
    let mut a = ChildServer::spawn(&flags).unwrap();
    let b = ChildServer::spawn(&flags).unwrap();
    let dir = tempdir("kill-snapshot");
    let wav = espeak_wav(
        &dir,
        "Bob bought a blue boat. We moved the boat over the pool, and you opened the window.",
        16_000,
    )
    .unwrap();
    let client = |args: Vec<String>| {
        std::thread::spawn(move || {
            Command::new(binary("facestream-client"))
                .args(args)
                .output()
                .unwrap()
        })
    };
    let args = |s: &str| s.split(' ').map(String::from).collect::<Vec<_>>();
    // The stream over WebSocket, the load over gRPC; snapshots every second.
    let moved = dir.join("moved.jsonl");
    let mut stream = args(&format!(
        "--target ws://{}/v1/animate,ws://{}/v1/animate --snapshot-interval-secs 1 stream",
        a.http, b.http
    ));
    stream.extend([
        wav.display().to_string(),
        "-o".into(),
        moved.display().to_string(),
    ]);
    let streamed = client(stream);
    let load = client(args(&format!(
        "--target grpc://{},grpc://{} --snapshot-interval-secs 1 --json load --sessions 4 --duration 5 --ramp 100 --quiet",
        a.grpc, b.grpc
    )));
    // Two snapshots of each of a's three sessions (the stream and half the load), then
    // the kill.
    tokio::runtime::Runtime::new()
        .unwrap()
        .block_on(wait_for_metric(&a.http, "facestream_snapshots_total", 6.0));
    a.child.kill().unwrap();
    let out = load.join().unwrap();
    let streamed = streamed.join().unwrap();
    let log = String::from_utf8_lossy(&streamed.stderr);
    assert!(streamed.status.success(), "{log}");
    assert!(
        log.contains("resumed over 1 new connection"),
        "the stream moved once: {log}"
    );
    assert_same_as_unbroken(&b.grpc, &wav, &moved);
    let rep = assert_lossless_load(&out, 4 * 150);
    // The two sessions that started on the killed server moved, once each.
    assert_eq!(rep["reconnects"], 2, "{rep}");
}

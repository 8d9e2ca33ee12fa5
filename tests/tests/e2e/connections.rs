//! Connections that cannot be used to starve the server: sockets that send nothing, HTTP/1
//! headers sent a byte at a time, a bare HTTP/2 preface, connections that carry no stream
//! (closed when idle, evicted when the cap is reached), more busy connections than the
//! cap, and a flood past the process's file-descriptor limit. Each is closed or bounded, and a
//! real client is served afterwards.

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use facestream_proto::v1 as pb;
use facestream_tests::*;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

/// Waits (at most `within`) for the server to close `s`; returns how long it took.
async fn closed_within(s: &mut TcpStream, within: Duration) -> Option<Duration> {
    let t = Instant::now();
    let mut buf = [0u8; 4096];
    loop {
        match tokio::time::timeout(within.saturating_sub(t.elapsed()), s.read(&mut buf)).await {
            Err(_) => return None,
            Ok(Ok(0)) | Ok(Err(_)) => return Some(t.elapsed()),
            Ok(Ok(_)) => {}
        }
    }
}

/// One full session of 0.5 s of audio over gRPC: every frame and `ended`.
async fn a_session_works(grpc: SocketAddr) {
    let pcm = s16_bytes(&vec![0.1; 8_000]);
    let (responses, status) = grpc_raw(
        grpc,
        vec![
            config_request(16_000, pb::AudioEncoding::PcmS16le),
            audio_request(pcm),
            end_request(),
        ],
    )
    .await
    .unwrap();
    assert!(status.is_none(), "{status:?}");
    let frames = frame_count(&responses);
    assert_eq!(frames, 15);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn silent_sockets_slowloris_headers_and_bare_http2_prefaces_are_closed() {
    let server = TestServer::start(&[
        "--handshake-timeout-secs",
        "1",
        "--keepalive-interval-secs",
        "1",
        "--keepalive-timeout-secs",
        "1",
    ])
    .await
    .unwrap();
    let mut idle = Vec::new();
    for addr in [server.grpc, server.http] {
        for _ in 0..20 {
            idle.push(TcpStream::connect(addr).await.unwrap());
        }
    }
    for s in &mut idle {
        let took = closed_within(s, Duration::from_secs(5)).await;
        assert!(took.is_some(), "a silent socket was still open after 5 s");
    }

    // Headers a byte every 200 ms: never complete, so closed at the header timeout.
    let mut slow = TcpStream::connect(server.http).await.unwrap();
    let trickle = async {
        for b in b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: "
            .iter()
            .cycle()
        {
            if slow.write_all(&[*b]).await.is_err() {
                return;
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    };
    let t = Instant::now();
    tokio::time::timeout(Duration::from_secs(8), trickle)
        .await
        .expect("the slow client was still being read after 8 s");
    eprintln!("slowloris headers closed after {:?}", t.elapsed());

    // The HTTP/2 preface and SETTINGS, then silence: the server's ping goes unanswered.
    for addr in [server.grpc, server.http] {
        let mut h2 = TcpStream::connect(addr).await.unwrap();
        h2.write_all(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n\x00\x00\x00\x04\x00\x00\x00\x00\x00")
            .await
            .unwrap();
        let took = closed_within(&mut h2, Duration::from_secs(8)).await;
        eprintln!("bare HTTP/2 preface on {addr} closed after {took:?}");
        assert!(took.is_some(), "a bare HTTP/2 preface was kept over 8 s");
    }

    // Counted, and the server still serves.
    let (_, metrics) = http_get(server.http, "/metrics").await.unwrap();
    let refused = metrics
        .lines()
        .find(|l| {
            l.starts_with("facestream_connections_refused_total")
                && l.contains("listener=\"grpc\"")
                && l.contains("reason=\"handshake_timeout\"")
        })
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse::<f64>().ok())
        .unwrap_or(0.0);
    assert!(
        refused >= 20.0,
        "refused silent gRPC sockets counted: {refused}"
    );
    a_session_works(server.grpc).await;
    server.stop().await.unwrap();
}

/// A bare HTTP/2 client: the preface and an empty SETTINGS frame, then nothing of its
/// own (it opens no stream), held until the server's SETTINGS come back, so it is past
/// every gate when this returns.
async fn bare_http2(addr: SocketAddr) -> TcpStream {
    let mut s = TcpStream::connect(addr).await.unwrap();
    s.write_all(b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n\x00\x00\x00\x04\x00\x00\x00\x00\x00")
        .await
        .unwrap();
    let mut header = [0u8; 9];
    tokio::time::timeout(Duration::from_secs(10), s.read_exact(&mut header))
        .await
        .expect("the server's SETTINGS within 10 s")
        .expect("the server answers the preface");
    assert_eq!(header[3], 4, "the server's first frame is SETTINGS");
    s
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_that_carry_nothing_never_shut_out_those_that_work() {
    let dir = tempdir("idle-flood");
    let keys = dir.join("keys");
    std::fs::write(&keys, "acme:key-of-acme-0123456789abcdef\n").unwrap();
    let server = TestServer::start(&[
        "--max-connections",
        "6",
        "--api-keys-file",
        keys.to_str().unwrap(),
        "--metrics-addr",
        "127.0.0.1:0",
        // No pings during the test: the flood would answer them anyway.
        "--keepalive-interval-secs",
        "600",
        "--idle-connection-secs",
        "600",
    ])
    .await
    .unwrap();
    let metrics_addr = server.metrics.unwrap();
    // Keyless bare HTTP/2 connections take every place, on the gRPC and HTTP listeners.
    let mut flood = Vec::new();
    for k in 0..6 {
        flood.push(bare_http2(if k % 2 == 0 { server.grpc } else { server.http }).await);
    }
    // Each of these needs a place; each takes one from the flood.
    let (status, _) = http_get(server.http, "/healthz").await.unwrap();
    assert_eq!(status, 200, "/healthz under the flood");
    let (status, body) = http_get(metrics_addr, "/metrics").await.unwrap();
    assert_eq!(status, 200, "/metrics under the flood");
    assert!(
        metric_sum(
            &body,
            "facestream_connections_closed_total",
            &["reason=\"evicted\""]
        ) >= 1.0,
        "the eviction is counted"
    );
    let mut held = Vec::new();
    for _ in 0..4 {
        held.push(held_session(server.grpc, Some("key-of-acme-0123456789abcdef")).await);
    }
    // Six places: four sessions and at most two idle connections, so four or more of the
    // flood were closed to make room, oldest first.
    let mut closed = 0;
    for s in &mut flood {
        if closed_within(s, Duration::from_secs(2)).await.is_some() {
            closed += 1;
        }
    }
    assert!(closed >= 4, "only {closed} of the flood were closed");

    // With every place carrying a session, the next connection is refused at once.
    held.push(held_session(server.grpc, Some("key-of-acme-0123456789abcdef")).await);
    held.push(held_session(server.grpc, Some("key-of-acme-0123456789abcdef")).await);
    let mut over = TcpStream::connect(server.grpc).await.unwrap();
    assert!(
        closed_within(&mut over, Duration::from_secs(2))
            .await
            .is_some(),
        "a seventh connection got in beside six busy ones"
    );
    // A place comes back when a session ends.
    held.pop();
    let (status, body) = loop {
        // The ended session's connection closes a moment after its stream: retry until then.
        if let Ok(r) = http_get(metrics_addr, "/metrics").await {
            break r;
        }
        tokio::task::yield_now().await;
    };
    assert_eq!(status, 200);
    assert!(
        metric_sum(
            &body,
            "facestream_connections_refused_total",
            &["reason=\"limit\""]
        ) >= 1.0
    );
    drop(held);
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_with_no_open_stream_are_closed_after_the_idle_time() {
    let server = TestServer::start(&[
        "--idle-connection-secs",
        "1",
        "--keepalive-interval-secs",
        "600",
    ])
    .await
    .unwrap();
    // A session opened first, and kept open past the idle time without a byte.
    let (tx, mut session) = held_session(server.grpc, None).await;
    let t = Instant::now();
    let mut bare = bare_http2(server.grpc).await;
    let took = closed_within(&mut bare, Duration::from_secs(8)).await;
    eprintln!("bare HTTP/2 connection closed after {took:?}");
    let took = took.expect("an HTTP/2 connection with no stream was kept over 8 s");
    assert!(
        took >= Duration::from_millis(900),
        "closed before its idle time: {took:?}"
    );
    // HTTP/1: one request, then keep-alive with nothing more.
    let mut keep_alive = TcpStream::connect(server.http).await.unwrap();
    keep_alive
        .write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .await
        .unwrap();
    let took = closed_within(&mut keep_alive, Duration::from_secs(8)).await;
    assert!(
        took.is_some(),
        "an idle HTTP/1 keep-alive connection was kept over 8 s"
    );
    // The session's connection had a stream open all along: it still works.
    assert!(t.elapsed() >= Duration::from_secs(1));
    tx.send(audio_request(s16_bytes(&vec![0.1; 16_000])))
        .await
        .unwrap();
    tx.send(end_request()).await.unwrap();
    let mut frames = 0;
    while let Some(m) = session
        .message()
        .await
        .expect("the held session is still served")
    {
        if matches!(m.kind, Some(pb::animate_response::Kind::Frame(_))) {
            frames += 1;
        }
    }
    assert_eq!(
        frames, 30,
        "a second of audio at 30 fps after the idle time"
    );
    let (_, metrics) = http_get(server.http, "/metrics").await.unwrap();
    assert!(
        metric_sum(
            &metrics,
            "facestream_connections_closed_total",
            &["reason=\"idle\""]
        ) >= 2.0
    );
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn http2_streams_per_connection_are_capped() {
    let server = TestServer::start(&["--max-streams-per-connection", "2"])
        .await
        .unwrap();
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{}", server.grpc))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let open = |channel: tonic::transport::Channel| async move {
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        tx.send(config_request(16_000, pb::AudioEncoding::PcmS16le))
            .await
            .unwrap();
        let mut client = pb::face_animation_client::FaceAnimationClient::new(channel);
        let mut stream = client
            .animate(tokio_stream::wrappers::ReceiverStream::new(rx))
            .await
            .unwrap()
            .into_inner();
        let started = stream.message().await.unwrap().is_some();
        (tx, stream, started)
    };
    let first = open(channel.clone()).await;
    let second = open(channel.clone()).await;
    assert!(first.2 && second.2);
    // The third waits for a stream of its connection to free up.
    let mut third = tokio::spawn(open(channel.clone()));
    assert!(
        tokio::time::timeout(Duration::from_millis(1500), &mut third)
            .await
            .is_err(),
        "a third stream opened on a connection capped at two"
    );
    drop(first);
    let third = tokio::time::timeout(Duration::from_secs(10), third)
        .await
        .expect("the third stream opened once the first ended")
        .unwrap();
    assert!(third.2);
    drop((second, third));
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn running_out_of_file_descriptors_backs_off_and_recovers() {
    let server = ChildServer::spawn_with_fd_limit(
        160,
        &[
            "--models",
            default_model_dir().to_str().unwrap(),
            "--workers",
            "1",
            "--handshake-timeout-secs",
            "2",
        ],
    )
    .unwrap();
    let http: SocketAddr = server.http.parse().unwrap();
    let grpc: SocketAddr = server.grpc.parse().unwrap();
    // More connections than the server has descriptors for, on both listeners; the
    // kernel completes them into the backlog whatever the server does.
    let mut flood = Vec::new();
    for k in 0..400 {
        let addr = if k % 2 == 0 { http } else { grpc };
        match tokio::time::timeout(Duration::from_secs(2), TcpStream::connect(addr)).await {
            Ok(Ok(s)) => flood.push(s),
            _ => break,
        }
    }
    // The event: the server has met the descriptor limit (it logs it once per listener).
    server.wait_for_log("cannot accept connections").await;
    let fds = server.open_fds();
    let cpu = server.cpu_seconds();
    tokio::time::sleep(Duration::from_secs(2)).await;
    let busy = server.cpu_seconds() - cpu;
    eprintln!(
        "{} connections against a 160-fd limit: server holds {fds} fds, used {busy:.2} s of CPU in 2 s",
        flood.len()
    );
    assert!(busy < 0.5, "the server spun: {busy:.2} s of CPU in 2 s");
    assert!(
        server.logged("cannot accept connections") >= 1,
        "the accept failure was not logged"
    );
    let warnings = server.logged("cannot accept connections");
    drop(flood);
    // The flood's sockets the server took are closed at the handshake timeout; once it
    // says it accepts again, a real client is served.
    server.wait_for_log("accepting connections again").await;
    a_session_works(grpc).await;
    assert!(
        warnings <= 2,
        "the accept failure was logged {warnings} times, not once per listener"
    );
}

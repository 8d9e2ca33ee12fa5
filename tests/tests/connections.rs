//! Connections that cannot be used to starve the server: sockets that send nothing, HTTP/1
//! headers sent a byte at a time, a bare HTTP/2 preface, more connections than the cap,
//! and a flood past the process's file-descriptor limit. Each is closed or bounded, and a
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

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_over_the_cap_are_closed_at_once_and_places_come_back() {
    let server = TestServer::start(&["--max-connections", "4", "--handshake-timeout-secs", "30"])
        .await
        .unwrap();
    let mut held = Vec::new();
    for _ in 0..4 {
        let mut s = TcpStream::connect(server.http).await.unwrap();
        // One byte of a request: past the first-byte check, so it holds its place.
        s.write_all(b"G").await.unwrap();
        held.push(s);
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    let mut over = TcpStream::connect(server.grpc).await.unwrap();
    let took = closed_within(&mut over, Duration::from_secs(2)).await;
    assert!(took.is_some(), "the fifth connection was not closed");
    drop(held);
    tokio::time::sleep(Duration::from_millis(200)).await;
    a_session_works(server.grpc).await;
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
    tokio::time::sleep(Duration::from_millis(500)).await;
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
    // The flood's sockets the server took are closed at the handshake timeout; then a
    // real client is served again.
    tokio::time::sleep(Duration::from_secs(3)).await;
    a_session_works(grpc).await;
    assert!(
        warnings <= 2,
        "the accept failure was logged {warnings} times, not once per listener"
    );
    assert!(server.logged("accepting connections again") >= 1);
}

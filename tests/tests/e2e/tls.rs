//! The bundled client over TLS (`grpcs://`, `wss://`): against the server's own TLS
//! (`--tls-cert`, a certificate of a private CA, reloaded on SIGHUP), and against the
//! server behind a TLS terminator, the way it is deployed behind a load balancer. The CA
//! given with `--ca-cert` is trusted, an unknown one refused; and the API key each
//! transport carries. Mutual TLS is tested with grpcio and websockets
//! (tests/python/test_interop.py).

use std::path::PathBuf;
use std::process::{Command, Output};

use facestream_tests::*;

/// One second of speech-like audio at 16 kHz: 30 frames at 30 fps.
fn wav(dir: &std::path::Path) -> PathBuf {
    wav_of(dir, 1.0)
}

fn wav_of(dir: &std::path::Path, seconds: f64) -> PathBuf {
    let pcm = facestream_client::audio::speech_like(16_000, seconds, 3);
    let path = dir.join(format!("speech-{seconds}s.wav"));
    let spec = hound::WavSpec {
        channels: 1,
        sample_rate: 16_000,
        bits_per_sample: 16,
        sample_format: hound::SampleFormat::Int,
    };
    let mut w = hound::WavWriter::create(&path, spec).unwrap();
    for s in pcm.bytes.chunks_exact(2) {
        w.write_sample(i16::from_le_bytes([s[0], s[1]])).unwrap();
    }
    w.finalize().unwrap();
    path
}

async fn client(args: Vec<String>) -> Output {
    tokio::task::spawn_blocking(move || {
        Command::new(binary("facestream-client"))
            .args(&args)
            .output()
            .unwrap()
    })
    .await
    .unwrap()
}

fn args(target: &str, ca: Option<&PathBuf>, file: &std::path::Path) -> Vec<String> {
    let mut a = vec!["--target".to_string(), target.to_string(), "--json".into()];
    if let Some(ca) = ca {
        a.extend(["--ca-cert".to_string(), ca.display().to_string()]);
    }
    a.extend([
        "stream".to_string(),
        "--fast".into(),
        file.display().to_string(),
    ]);
    a
}

/// Asserts the client's run got every one of `frames` frames.
fn assert_all_frames(target: &str, out: &Output, frames: u64) {
    assert!(
        out.status.success(),
        "{target}: {}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let s: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(s["frames_expected"], frames, "{target}: {s}");
    assert_eq!(s["frames_received"], frames, "{target}: {s}");
    assert!(s["error"].is_null(), "{target}: {s}");
}

/// The client's error, lowercased, from a run that must have failed.
fn failure(target: &str, out: &Output) -> String {
    assert_eq!(out.status.code(), Some(1), "{target} must fail");
    let s: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(s["frames_received"], 0, "{target}: {s}");
    s["error"].as_str().unwrap_or_default().to_lowercase()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_server_serves_tls_itself_on_both_transports() {
    let dir = tempdir("server-tls");
    let file = wav(&dir);
    let pki = TestPki::generate(&dir, "").unwrap();
    let mut flags = pki.server_flags();
    flags.extend(["--handshake-timeout-secs".into(), "1".into()]);
    let server = TestServer::start(&flags.iter().map(String::as_str).collect::<Vec<_>>())
        .await
        .unwrap();
    // A socket that never starts its handshake is closed at the handshake timeout.
    {
        use tokio::io::AsyncReadExt;
        let mut silent = tokio::net::TcpStream::connect(server.grpc).await.unwrap();
        let mut byte = [0u8; 1];
        let read =
            tokio::time::timeout(std::time::Duration::from_secs(5), silent.read(&mut byte)).await;
        assert!(
            matches!(read, Ok(Ok(0)) | Ok(Err(_))),
            "a silent socket on the TLS port was kept: {read:?}"
        );
    }
    let other = TestPki::generate(&dir, "other-").unwrap();
    for target in [
        format!("grpcs://{}", server.grpc),
        format!("wss://{}/v1/animate", server.http),
    ] {
        assert_all_frames(
            &target,
            &client(args(&target, Some(&pki.ca), &file)).await,
            30,
        );
        let error = failure(
            &target,
            &client(args(&target, Some(&other.ca), &file)).await,
        );
        assert!(
            error.contains("invalid peer certificate"),
            "{target}: {error}"
        );
    }
    // A plaintext client on a TLS port fails (its preface is no TLS hello), and promptly.
    for target in [
        format!("grpc://{}", server.grpc),
        format!("ws://{}/v1/animate", server.http),
    ] {
        let t = std::time::Instant::now();
        let error = failure(&target, &client(args(&target, None, &file)).await);
        assert!(
            t.elapsed() < std::time::Duration::from_secs(10),
            "{target}: {error}"
        );
    }
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sighup_reloads_the_certificate_and_live_sessions_keep_going() {
    let dir = tempdir("server-tls-reload");
    let short = wav(&dir);
    let long = wav_of(&dir, 3.0);
    let first = TestPki::generate(&dir, "first-").unwrap();
    let second = TestPki::generate(&dir, "second-").unwrap();
    let (cert, key) = (dir.join("server.pem"), dir.join("server-key.pem"));
    std::fs::copy(&first.server_cert, &cert).unwrap();
    std::fs::copy(&first.server_key, &key).unwrap();
    let server = ChildServer::spawn(&[
        "--models",
        default_model_dir().to_str().unwrap(),
        "--tls-cert",
        cert.to_str().unwrap(),
        "--tls-key",
        key.to_str().unwrap(),
    ])
    .unwrap();
    let target = format!("grpcs://{}", server.grpc);
    assert_all_frames(
        &target,
        &client(args(&target, Some(&first.ca), &short)).await,
        30,
    );
    // A session in real time (3 s) across the reload.
    let mut live = args(&target, Some(&first.ca), &long);
    live.retain(|a| a != "--fast");
    let live = tokio::spawn(client(live));
    // Its session has started (the first was the short one's) before the reload.
    server.wait_for_logged("session started", 2).await;
    std::fs::copy(&second.server_cert, &cert).unwrap();
    std::fs::copy(&second.server_key, &key).unwrap();
    server.signal("HUP");
    server.wait_for_log("TLS certificate reloaded").await;
    assert_all_frames(
        &target,
        &client(args(&target, Some(&second.ca), &short)).await,
        30,
    );
    let error = failure(
        &target,
        &client(args(&target, Some(&first.ca), &short)).await,
    );
    assert!(error.contains("invalid peer certificate"), "{error}");
    assert_all_frames("the session across the reload", &live.await.unwrap(), 90);
    // A broken file is refused and the certificate in force stays.
    std::fs::write(&cert, "not a certificate").unwrap();
    server.signal("HUP");
    server.wait_for_log("TLS certificate not reloaded").await;
    assert_all_frames(
        &target,
        &client(args(&target, Some(&second.ca), &short)).await,
        30,
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpcs_and_wss_stream_every_frame_through_a_tls_terminator() {
    let dir = tempdir("tls");
    let file = wav(&dir);
    let server = TestServer::start(&[]).await.unwrap();
    let grpc = TlsProxy::start(server.grpc, &dir).await.unwrap();
    let http = TlsProxy::start(server.http, &dir).await.unwrap();
    for target in [
        format!("grpcs://{}", grpc.addr),
        format!("wss://{}/v1/animate", http.addr),
    ] {
        let ca = if target.starts_with("grpcs") {
            &grpc.cert_pem
        } else {
            &http.cert_pem
        };
        let out = client(args(&target, Some(ca), &file)).await;
        assert!(
            out.status.success(),
            "{target}: {}\n{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        let s: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(s["frames_expected"], 30, "{target}: {s}");
        assert_eq!(s["frames_received"], 30, "{target}: {s}");
        assert_eq!(s["frames_missing"], 0, "{target}: {s}");
        assert!(s["error"].is_null(), "{target}: {s}");
    }
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_untrusted_certificate_is_refused_with_a_clear_error() {
    let dir = tempdir("tls-untrusted");
    let file = wav(&dir);
    let server = TestServer::start(&[]).await.unwrap();
    let grpc = TlsProxy::start(server.grpc, &dir).await.unwrap();
    let http = TlsProxy::start(server.http, &dir).await.unwrap();
    // Each proxy's certificate is its own: trusting the other one must not help.
    for (target, wrong_ca) in [
        (format!("grpcs://{}", grpc.addr), &http.cert_pem),
        (format!("wss://{}/v1/animate", http.addr), &grpc.cert_pem),
    ] {
        for ca in [None, Some(wrong_ca)] {
            let out = client(args(&target, ca, &file)).await;
            assert_eq!(out.status.code(), Some(1), "{target} must fail");
            let s: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
            let error = s["error"].as_str().unwrap_or_default().to_lowercase();
            eprintln!("{target}, --ca-cert {ca:?}: {error}");
            assert!(
                error.contains("invalid peer certificate"),
                "{target} with {ca:?}: the error names the certificate problem: {error}"
            );
            assert_eq!(s["frames_received"], 0);
        }
    }
    // --ca-cert on a plain target is a mistake worth saying.
    let out = client(args(
        &format!("grpc://{}", server.grpc),
        Some(&grpc.cert_pem),
        &file,
    ))
    .await;
    assert_eq!(out.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("--ca-cert is for grpcs:// and wss://"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_api_key_is_sent_as_a_bearer_token_on_both_transports() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let dir = tempdir("api-key");
    let file = wav(&dir);
    // gRPC: a server that answers every call with the authorization header it saw.
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let grpc = listener.local_addr().unwrap();
    let echo = tonic::service::InterceptorLayer::new(|r: tonic::Request<()>| {
        let seen = r
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok())
            .unwrap_or("none")
            .to_owned();
        Err::<tonic::Request<()>, _>(tonic::Status::unauthenticated(format!("saw [{seen}]")))
    });
    let (_, health) = tonic_health::server::health_reporter();
    let grpc_server = tokio::spawn(
        tonic::transport::Server::builder()
            .layer(echo)
            .add_service(health)
            .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener)),
    );
    // WebSocket: a peer that reads the upgrade request and refuses it.
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let ws = listener.local_addr().unwrap();
    let ws_peer = tokio::spawn(async move {
        let (mut s, _) = listener.accept().await.unwrap();
        let mut head = Vec::new();
        let mut buf = [0u8; 1024];
        while !head.windows(4).any(|w| w == b"\r\n\r\n") {
            let n = s.read(&mut buf).await.unwrap();
            assert!(n > 0, "request head cut short");
            head.extend_from_slice(&buf[..n]);
        }
        s.write_all(b"HTTP/1.1 401 Unauthorized\r\ncontent-length: 0\r\n\r\n")
            .await
            .unwrap();
        String::from_utf8(head).unwrap().to_lowercase()
    });
    let key = ["--api-key".to_string(), "s3cret-key".into()];
    let mut a = args(&format!("grpc://{grpc}"), None, &file);
    a.splice(0..0, key.clone());
    let out = client(a).await;
    assert_eq!(out.status.code(), Some(1));
    let s: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(
        s["error"]
            .as_str()
            .unwrap()
            .contains("saw [Bearer s3cret-key]"),
        "{s}"
    );
    let mut a = args(&format!("ws://{ws}/v1/animate"), None, &file);
    a.splice(0..0, key);
    let out = client(a).await;
    assert_eq!(out.status.code(), Some(1));
    let head = ws_peer.await.unwrap();
    assert!(
        head.contains("\r\nauthorization: bearer s3cret-key\r\n"),
        "{head}"
    );
    grpc_server.abort();
}

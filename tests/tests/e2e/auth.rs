//! API keys end to end: every session (gRPC, WebSocket, Audio2Face-3D) and the model
//! lists need a key from `--api-keys-file`; per-tenant caps; SIGHUP reloads the file
//! without dropping sessions.

use std::time::Duration;

use facestream_client::audio;
use facestream_client::session::{self, SessionOptions};
use facestream_proto::v1 as pb;
use facestream_tests::*;
use tokio_tungstenite::tungstenite::Message;

fn sha256_hex(s: &str) -> String {
    let out = std::process::Command::new("sha256sum")
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .and_then(|mut c| {
            use std::io::Write;
            c.stdin.take().unwrap().write_all(s.as_bytes())?;
            c.wait_with_output()
        })
        .unwrap();
    String::from_utf8(out.stdout).unwrap()[..64].to_owned()
}

async fn session_with(target: &str, key: Option<&str>) -> session::SessionResult {
    let pcm = audio::speech_like(16_000, 0.5, 1);
    let mut config = client_config(16_000);
    config.api_key = key.map(str::to_owned);
    let opts = SessionOptions {
        target: target.parse().unwrap(),
        config,
        chunk_ms: 20.0,
        realtime: false,
        others: vec![],
        max_reconnects: 0,
        drop_after: None,
    };
    session::run(&opts, &pcm, |_, _| {}).await
}

async fn list_models(
    addr: std::net::SocketAddr,
    key: Option<&str>,
) -> Result<pb::ListModelsResponse, tonic::Status> {
    let mut client =
        pb::face_animation_client::FaceAnimationClient::connect(format!("http://{addr}"))
            .await
            .unwrap();
    let mut req = tonic::Request::new(pb::ListModelsRequest {});
    if let Some(k) = key {
        req.metadata_mut()
            .insert("authorization", format!("Bearer {k}").parse().unwrap());
    }
    client.list_models(req).await.map(|r| r.into_inner())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_and_model_lists_need_a_key_on_every_transport() {
    let dir = tempdir("keys");
    let file = dir.join("keys.txt");
    std::fs::write(
        &file,
        format!(
            "# tenants\nacme:acme-key:1\nbeta:sha256:{}\n",
            sha256_hex("beta-key")
        ),
    )
    .unwrap();
    let server = TestServer::start(&["--api-keys-file", file.to_str().unwrap()])
        .await
        .unwrap();
    for target in [server.grpc_target(), server.ws_target()] {
        let r = session_with(&target, None).await;
        let e = r.error.unwrap_or_default();
        assert!(
            e.to_ascii_lowercase().contains("unauthenticated") && e.contains("needs an API key"),
            "{target}: {e}"
        );
        let e = session_with(&target, Some("wrong"))
            .await
            .error
            .unwrap_or_default();
        assert!(e.contains("the API key is not valid"), "{target}: {e}");
        assert_eq!(
            session_with(&target, Some("acme-key")).await.error,
            None,
            "{target}"
        );
        assert_eq!(
            session_with(&target, Some("beta-key")).await.error,
            None,
            "{target}: a digest entry"
        );
    }
    // Browsers cannot set headers on a WebSocket: the access_token query parameter.
    let msgs = || {
        vec![
            Message::text(r#"{"type":"config","sample_rate":16000,"encoding":"pcm_s16le"}"#),
            Message::binary(vec![0u8; 3200]),
            Message::text(r#"{"type":"end"}"#),
        ]
    };
    let (_, close) = ws_raw(
        &format!("{}?access_token=beta-key", server.ws_target()),
        msgs(),
    )
    .await
    .unwrap();
    assert_eq!(close, Some(1000));
    let (texts, close) = ws_raw(&format!("{}?access_token=nope", server.ws_target()), msgs())
        .await
        .unwrap();
    assert_eq!(close, Some(4401));
    assert!(
        texts.last().unwrap().contains("UNAUTHENTICATED"),
        "{texts:?}"
    );

    assert_eq!(
        list_models(server.grpc, None).await.unwrap_err().code(),
        tonic::Code::Unauthenticated
    );
    assert_eq!(
        list_models(server.grpc, Some("acme-key"))
            .await
            .unwrap()
            .default_model,
        "default"
    );
    assert_eq!(http_get(server.http, "/v1/models").await.unwrap().0, 401);
    assert_eq!(
        http_get(server.http, "/v1/models?access_token=acme-key")
            .await
            .unwrap()
            .0,
        200
    );
    assert_eq!(
        http_get(server.http, "/healthz").await.unwrap().0,
        200,
        "probes stay open"
    );

    // The Audio2Face-3D endpoint too: an ERROR status, then UNAUTHENTICATED.
    {
        use facestream_proto::a2f::controller::a2f_controller_service_client::A2fControllerServiceClient;
        let mut a2f = A2fControllerServiceClient::connect(format!("http://{}", server.grpc))
            .await
            .unwrap();
        let mut stream = a2f
            .process_audio_stream(futures::stream::pending())
            .await
            .unwrap()
            .into_inner();
        let first = stream.message().await.unwrap().unwrap();
        assert!(
            format!("{first:?}").contains("needs an API key"),
            "{first:?}"
        );
        assert_eq!(
            stream.message().await.unwrap_err().code(),
            tonic::Code::Unauthenticated
        );
    }

    // acme may hold one session: a second is refused, beta is not affected.
    let (tx, mut held) = held_session(server.grpc, Some("acme-key")).await;
    let e = session_with(&server.grpc_target(), Some("acme-key")).await;
    let error = e.error.unwrap();
    assert!(
        e.refused && error.contains("(TENANT_FULL): tenant acme holds its maximum of 1"),
        "{error}"
    );
    assert_eq!(
        session_with(&server.grpc_target(), Some("beta-key"))
            .await
            .error,
        None
    );
    drop(tx);
    while held.message().await.ok().flatten().is_some() {}
    // The slot is given back when the session ends.
    poll_until("acme's slot given back", Duration::from_secs(5), || async {
        match session_with(&server.grpc_target(), Some("acme-key"))
            .await
            .error
        {
            None => Ok(()),
            Some(e) => Err(e),
        }
    })
    .await;
    let (_, metrics) = http_get(server.http, "/metrics").await.unwrap();
    assert!(
        metrics.contains(r#"facestream_errors_total{kind="unauthenticated"}"#),
        "{metrics}"
    );
    assert!(metrics.contains(r#"facestream_tenant_sessions_total{tenant="beta"}"#));
    server.stop().await.unwrap();
}

#[test]
fn a_bad_key_file_stops_the_server_and_sighup_reloads_a_good_one() {
    let dir = tempdir("keys-reload");
    let file = dir.join("keys.txt");
    std::fs::write(&file, "a:b:c:d:e\n").unwrap();
    let out = std::process::Command::new(binary("facestream-server"))
        .args([
            "--grpc-addr",
            "127.0.0.1:0",
            "--http-addr",
            "127.0.0.1:0",
            "--api-keys-file",
        ])
        .arg(&file)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("keys.txt:1: expected KEY"), "{err}");

    std::fs::write(&file, "old-key\n").unwrap();
    let server = ChildServer::spawn(&["--api-keys-file", file.to_str().unwrap()]).unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let target = format!("grpc://{}", server.grpc);
    rt.block_on(async {
        assert_eq!(session_with(&target, Some("old-key")).await.error, None);
        // A live session on the old key, across the reload.
        let pcm = audio::speech_like(16_000, 3.0, 2);
        let mut config = client_config(16_000);
        config.api_key = Some("old-key".into());
        let opts = SessionOptions {
            target: target.parse().unwrap(),
            config,
            chunk_ms: 20.0,
            realtime: true,
            others: vec![],
            max_reconnects: 0,
            drop_after: None,
        };
        // Its first frame says it is live before the reload.
        let first = std::sync::Arc::new(tokio::sync::Notify::new());
        let live = {
            let first = std::sync::Arc::clone(&first);
            tokio::spawn(async move { session::run(&opts, &pcm, |_, _| first.notify_one()).await })
        };
        tokio::time::timeout(Duration::from_secs(10), first.notified())
            .await
            .expect("the live session's first frame within 10 s");
        std::fs::write(&file, "new-key\n").unwrap();
        let hup = |pid: u32| {
            std::process::Command::new("kill")
                .args(["-HUP", &pid.to_string()])
                .status()
                .unwrap()
        };
        assert!(hup(server.child.id()).success());
        poll_until("new key working", Duration::from_secs(10), || async {
            match session_with(&target, Some("new-key")).await.error {
                None => Ok(()),
                Some(e) => Err(e),
            }
        })
        .await;
        assert!(session_with(&target, Some("old-key"))
            .await
            .error
            .unwrap()
            .contains("not valid"));
        // A broken file on reload: the keys in force stay.
        std::fs::write(&file, "").unwrap();
        assert!(hup(server.child.id()).success());
        server.wait_for_log("API keys not reloaded").await;
        assert_eq!(session_with(&target, Some("new-key")).await.error, None);
        let r = live.await.unwrap();
        assert_eq!(r.error, None, "the live session outlived the reloads");
        assert_eq!(r.indices.len() as u64, r.expected);
    });
}

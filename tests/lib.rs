//! Helpers for the end-to-end tests: a real server on 127.0.0.1 port 0 (in process, or
//! the real binary as a child process), real audio, and small raw clients for the cases
//! the bundled client is too polite to produce (bad input).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use anyhow::Context;
use clap::Parser as _;
use facestream_server::config::Cli;
use tokio::net::TcpListener;
use tokio::sync::oneshot;

pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ has a parent")
        .to_owned()
}

pub fn default_model_dir() -> PathBuf {
    repo_root().join("models").join("default")
}

/// A server running in this process on 127.0.0.1:0; shut down on drop.
pub struct TestServer {
    pub grpc: std::net::SocketAddr,
    pub http: std::net::SocketAddr,
    /// The `/metrics` listener, when `extra` asked for `--metrics-addr`.
    pub metrics: Option<std::net::SocketAddr>,
    shutdown: Option<oneshot::Sender<()>>,
    task: Option<tokio::task::JoinHandle<anyhow::Result<()>>>,
}

impl TestServer {
    /// Starts with the default model and `extra` flags (e.g. `["--max-sessions", "2"]`).
    pub async fn start(extra: &[&str]) -> anyhow::Result<Self> {
        let mut args = vec![
            "facestream-server",
            "--grpc-addr",
            "127.0.0.1:0",
            "--http-addr",
            "127.0.0.1:0",
            "--workers",
            "1",
        ];
        let models = default_model_dir();
        let models = models.to_str().expect("utf-8 path").to_owned();
        if !extra.contains(&"--models") {
            args.extend(["--models", &models]);
        }
        // Tests stop servers often; the grace a load balancer needs would only wait.
        if !extra.contains(&"--drain-grace-secs") {
            args.extend(["--drain-grace-secs", "0"]);
        }
        args.extend_from_slice(extra);
        let cli = Cli::try_parse_from(&args)?;
        let mut server = facestream_server::Server::build(&cli.serve)?;
        let mut metrics = None;
        if cli.serve.metrics_addr.is_some() {
            let l = TcpListener::bind("127.0.0.1:0").await?;
            metrics = Some(l.local_addr()?);
            server = server.with_metrics_listener(l);
        }
        let grpc = TcpListener::bind("127.0.0.1:0").await?;
        let http = TcpListener::bind("127.0.0.1:0").await?;
        let (grpc_addr, http_addr) = (grpc.local_addr()?, http.local_addr()?);
        let (tx, rx) = oneshot::channel::<()>();
        let task = tokio::spawn(server.run(grpc, http, async move {
            let _ = rx.await;
        }));
        Ok(Self {
            grpc: grpc_addr,
            http: http_addr,
            metrics,
            shutdown: Some(tx),
            task: Some(task),
        })
    }

    pub fn grpc_target(&self) -> String {
        format!("grpc://{}", self.grpc)
    }

    pub fn ws_target(&self) -> String {
        format!("ws://{}/v1/animate", self.http)
    }

    pub fn http_url(&self, path: &str) -> String {
        format!("http://{}{}", self.http, path)
    }

    /// Shuts down and waits (bounded) for the server to stop.
    pub async fn stop(mut self) -> anyhow::Result<()> {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
        let task = self.task.take().expect("stopped once");
        tokio::time::timeout(Duration::from_secs(30), task)
            .await
            .context("server did not stop within 30 s")??
    }
}

impl Drop for TestServer {
    fn drop(&mut self) {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
    }
}

/// The real `facestream-server` binary as a child process on port 0; killed on drop.
pub struct ChildServer {
    pub child: Child,
    pub grpc: String,
    pub http: String,
    /// Every line it has logged so far.
    pub log: std::sync::Arc<std::sync::Mutex<Vec<String>>>,
}

impl ChildServer {
    pub fn spawn(extra: &[&str]) -> anyhow::Result<Self> {
        Self::spawn_with(
            Command::new(binary("facestream-server")),
            "127.0.0.1:0",
            extra,
        )
    }

    /// The server with its gRPC listener on `grpc` (a restarted replica's old address).
    pub fn spawn_at(grpc: &str, extra: &[&str]) -> anyhow::Result<Self> {
        Self::spawn_with(Command::new(binary("facestream-server")), grpc, extra)
    }

    /// The server under `ulimit -n fds`.
    pub fn spawn_with_fd_limit(fds: u32, extra: &[&str]) -> anyhow::Result<Self> {
        let mut sh = Command::new("sh");
        sh.args(["-c", &format!("ulimit -n {fds} && exec \"$0\" \"$@\"")])
            .arg(binary("facestream-server"));
        Self::spawn_with(sh, "127.0.0.1:0", extra)
    }

    fn spawn_with(mut command: Command, grpc: &str, extra: &[&str]) -> anyhow::Result<Self> {
        let mut child = command
            .args(["--grpc-addr", grpc, "--http-addr", "127.0.0.1:0"])
            .args(extra)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .with_context(|| format!("cannot start {command:?}"))?;
        let stderr = child.stderr.take().expect("piped");
        let (tx, rx) = std::sync::mpsc::channel();
        let log = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let lines = std::sync::Arc::clone(&log);
        std::thread::spawn(move || {
            use std::io::BufRead;
            let mut grpc = None;
            let mut http = None;
            for line in std::io::BufReader::new(stderr)
                .lines()
                .map_while(Result::ok)
            {
                lines.lock().unwrap().push(line.clone());
                if let Some(a) = line.split("grpc listening on ").nth(1) {
                    grpc = Some(a.trim().to_owned());
                }
                if let Some(a) = line.split("http listening on ").nth(1) {
                    http = Some(a.trim().to_owned());
                }
                if let (Some(g), Some(h)) = (&grpc, &http) {
                    let _ = tx.send((g.clone(), h.clone()));
                    grpc = None;
                }
            }
        });
        let (grpc, http) = rx
            .recv_timeout(Duration::from_secs(60))
            .context("the server did not log its listening addresses within 60 s")?;
        Ok(Self {
            child,
            grpc,
            http,
            log,
        })
    }

    /// Log lines so far that contain `text`.
    pub fn logged(&self, text: &str) -> usize {
        self.log
            .lock()
            .unwrap()
            .iter()
            .filter(|l| l.contains(text))
            .count()
    }

    /// Waits (at most 10 s) until a line containing `text` has been logged.
    pub async fn wait_for_log(&self, text: &str) {
        self.wait_for_logged(text, 1).await;
    }

    /// Waits (at most 10 s) until `times` lines containing `text` have been logged.
    pub async fn wait_for_logged(&self, text: &str, times: usize) {
        let what = format!("the server logging {text:?} {times} times");
        poll_until(&what, Duration::from_secs(10), || async {
            match self.logged(text) {
                n if n >= times => Ok(()),
                n => Err(format!("{n} times")),
            }
        })
        .await
    }

    /// Sends a signal (`HUP`, `TERM`...) with kill(1).
    pub fn signal(&self, name: &str) {
        let ok = Command::new("kill")
            .args([&format!("-{name}"), &self.child.id().to_string()])
            .status()
            .expect("kill(1) runs");
        assert!(ok.success(), "kill -{name} failed");
    }

    /// User plus system CPU seconds the process has used (from /proc/PID/stat).
    pub fn cpu_seconds(&self) -> f64 {
        let stat = std::fs::read_to_string(format!("/proc/{}/stat", self.child.id()))
            .expect("/proc/PID/stat");
        // utime and stime are the 14th and 15th fields of the line.
        let ticks: f64 = stat_field(&stat, 14).parse::<f64>().unwrap()
            + stat_field(&stat, 15).parse::<f64>().unwrap();
        ticks / 100.0
    }

    /// The Linux scheduling policy (0 SCHED_OTHER, 3 SCHED_BATCH...; field 41 of
    /// /proc/PID/task/TID/stat) of each of the process's threads whose name starts with
    /// `prefix`.
    pub fn thread_policies(&self, prefix: &str) -> Vec<u32> {
        let tasks =
            std::fs::read_dir(format!("/proc/{}/task", self.child.id())).expect("/proc/PID/task");
        let mut policies = Vec::new();
        for task in tasks.map_while(Result::ok) {
            let (Ok(comm), Ok(stat)) = (
                std::fs::read_to_string(task.path().join("comm")),
                std::fs::read_to_string(task.path().join("stat")),
            ) else {
                continue; // a thread that ended as it was read
            };
            if comm.starts_with(prefix) {
                policies.push(stat_field(&stat, 41).parse().expect("a number"));
            }
        }
        policies
    }

    /// File descriptors the process holds now.
    pub fn open_fds(&self) -> usize {
        std::fs::read_dir(format!("/proc/{}/fd", self.child.id()))
            .map(|d| d.count())
            .unwrap_or(0)
    }
}

impl Drop for ChildServer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Field `n` (counted from 1, as proc(5) does) of a /proc stat line. The command name
/// (field 2) is parenthesised and may hold spaces, so fields are counted after its `)`.
fn stat_field(stat: &str, n: usize) -> &str {
    let rest = &stat[stat.rfind(')').expect("(comm)") + 2..];
    rest.split(' ').nth(n - 3).expect("a field of /proc stat")
}

/// A binary of this workspace, from the same target directory as the test.
pub fn binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test binary path");
    let dir = exe
        .parent()
        .and_then(|p| p.parent())
        .expect("target/<profile>/deps");
    dir.join(name)
}

/// Speech from espeak-ng, resampled by sox to `rate`, as a WAV path in `dir`.
pub fn espeak_wav(dir: &Path, text: &str, rate: u32) -> anyhow::Result<PathBuf> {
    let raw = dir.join("espeak.wav");
    let out = dir.join(format!("speech-{rate}.wav"));
    let st = Command::new("espeak-ng")
        .args(["-w"])
        .arg(&raw)
        .arg(text)
        .status()
        .context("espeak-ng is needed (apt-get install espeak-ng)")?;
    anyhow::ensure!(st.success(), "espeak-ng failed");
    let st = Command::new("sox")
        .arg(&raw)
        .args(["-r", &rate.to_string(), "-b", "16"])
        .arg(&out)
        .status()
        .context("sox is needed (apt-get install sox)")?;
    anyhow::ensure!(st.success(), "sox failed");
    Ok(out)
}

pub fn tempdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("facestream-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("temp dir");
    d
}

/// A copy of the default model with only its window graph listed.
pub fn window_only_model(dir: &Path) -> anyhow::Result<PathBuf> {
    let src = default_model_dir();
    let dst = dir.join("window-only");
    std::fs::create_dir_all(&dst)?;
    std::fs::copy(src.join("window.onnx"), dst.join("window.onnx"))?;
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("manifest.json"))?)?;
    m["name"] = "window-only".into();
    m["graphs"]
        .as_object_mut()
        .expect("graphs object")
        .retain(|k, _| k == "window");
    std::fs::write(dst.join("manifest.json"), serde_json::to_string_pretty(&m)?)?;
    Ok(dst)
}

/// The default model's graphs under another name with a look-ahead of `samples` in its
/// manifest: the serving side of a look-ahead, tested apart from any trained weights.
pub fn look_ahead_model(dir: &Path, samples: u64) -> anyhow::Result<PathBuf> {
    edited_model(dir, "look-ahead-test", |m| {
        m["look_ahead_samples"] = samples.into()
    })
}

/// The default model's graphs with per-session normalisation (MODELS.md,
/// "Normalisation"): a flat prior and a short prior weight, so the running mean moves
/// the columns far within a few seconds of speech, and reaches its `max_columns` step.
pub fn normalised_model(dir: &Path) -> anyhow::Result<PathBuf> {
    edited_model(dir, "normalised-test", |m| {
        m["features"]["normalisation"] = serde_json::json!({
            "prior_db": vec![-10.0; 128],
            "gate_db": -35.0,
            "prior_columns": 20.0,
            "max_columns": 60.0,
        })
    })
}

/// A copy of the default model named `name` under `dir`, its manifest changed by `edit`.
fn edited_model(
    dir: &Path,
    name: &str,
    edit: impl FnOnce(&mut serde_json::Value),
) -> anyhow::Result<PathBuf> {
    let src = default_model_dir();
    let dst = dir.join(name);
    std::fs::create_dir_all(&dst)?;
    for g in ["column.onnx", "frame.onnx", "window.onnx"] {
        std::fs::copy(src.join(g), dst.join(g))?;
    }
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("manifest.json"))?)?;
    m["name"] = name.into();
    edit(&mut m);
    std::fs::write(dst.join("manifest.json"), serde_json::to_string_pretty(&m)?)?;
    Ok(dst)
}

/// Sends `requests` as one Animate call and collects the responses and the final status
/// (None when the stream ended cleanly).
pub async fn grpc_raw(
    addr: std::net::SocketAddr,
    requests: Vec<facestream_proto::v1::AnimateRequest>,
) -> anyhow::Result<(
    Vec<facestream_proto::v1::AnimateResponse>,
    Option<tonic::Status>,
)> {
    use facestream_proto::v1::face_animation_client::FaceAnimationClient;
    let mut client = FaceAnimationClient::connect(format!("http://{addr}"))
        .await?
        .max_decoding_message_size(64 << 20)
        .max_encoding_message_size(64 << 20);
    let stream = futures::stream::iter(requests);
    let mut out = vec![];
    let mut resp = match client.animate(stream).await {
        Ok(r) => r.into_inner(),
        Err(s) => return Ok((out, Some(s))),
    };
    loop {
        match tokio::time::timeout(Duration::from_secs(30), resp.message())
            .await
            .context("no response within 30 s")?
        {
            Ok(Some(m)) => out.push(m),
            Ok(None) => return Ok((out, None)),
            Err(s) => return Ok((out, Some(s))),
        }
    }
}

pub use facestream_client::conn::status_reason;

/// The `reason` of a WebSocket `error` message, if `text` is one.
pub fn ws_error_reason(text: &str) -> Option<String> {
    match serde_json::from_str(text).ok()? {
        facestream_proto::ws::ServerText::Error(e) => Some(e.reason.into_owned()),
        _ => None,
    }
}

/// Sends `messages` on a WebSocket session; returns the text messages received and the
/// close code (None if the connection dropped without one).
pub async fn ws_raw(
    url: &str,
    messages: Vec<tokio_tungstenite::tungstenite::Message>,
) -> anyhow::Result<(Vec<String>, Option<u16>)> {
    use futures::{SinkExt, StreamExt};
    use tokio_tungstenite::tungstenite::Message;
    let (mut ws, _) = tokio_tungstenite::connect_async(url).await?;
    for m in messages {
        if ws.send(m).await.is_err() {
            break;
        }
    }
    let mut texts = vec![];
    loop {
        match tokio::time::timeout(Duration::from_secs(30), ws.next())
            .await
            .context("no message within 30 s")?
        {
            Some(Ok(Message::Text(t))) => texts.push(t.to_string()),
            Some(Ok(Message::Close(f))) => return Ok((texts, f.map(|f| u16::from(f.code)))),
            Some(Ok(_)) => {}
            Some(Err(_)) | None => return Ok((texts, None)),
        }
    }
}

/// A client session run in the background, with its frames; the receiver fires once
/// `frames` of them have arrived: what a test waits on for "the session is under way"
/// (an in-process server's metrics are the whole test process's, so they cannot say it).
pub fn spawn_session(
    opts: facestream_client::session::SessionOptions,
    pcm: facestream_client::audio::Pcm,
    frames: usize,
) -> (
    tokio::task::JoinHandle<(
        facestream_client::session::SessionResult,
        Vec<facestream_client::conn::Frame>,
    )>,
    oneshot::Receiver<()>,
) {
    let (tx, rx) = oneshot::channel();
    let task = tokio::spawn(async move {
        let mut got = vec![];
        let mut tx = Some(tx);
        let r = facestream_client::session::run(&opts, &pcm, |f, _| {
            got.push(f.clone());
            if got.len() >= frames {
                if let Some(tx) = tx.take() {
                    let _ = tx.send(());
                }
            }
        })
        .await;
        (r, got)
    });
    (task, rx)
}

/// Waits (at most 20 s) for [`spawn_session`]'s signal.
pub async fn under_way(signal: oneshot::Receiver<()>) {
    tokio::time::timeout(Duration::from_secs(20), signal)
        .await
        .expect("the session's frames within 20 s")
        .expect("the session ran until its frames came");
}

/// The sum of a metric's samples in a Prometheus text page, over the label sets that
/// have every one of `labels` (`reason="idle"`; none: all of them).
pub fn metric_sum(page: &str, name: &str, labels: &[&str]) -> f64 {
    page.lines()
        .filter(|l| {
            l.strip_prefix(name)
                .is_some_and(|rest| rest.starts_with(' ') || rest.starts_with('{'))
                && labels.iter().all(|x| l.contains(x))
        })
        .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .sum()
}

/// Waits (at most 20 s, reading `/metrics` on `addr` every 50 ms) until `name` sums to at
/// least `at_least`: for a test to wait on a child server's own count of the event it
/// needs (frames sent, snapshots made) instead of a sleep. Not for an in-process server:
/// its metrics are the whole test process's.
pub async fn wait_for_metric(addr: &str, name: &str, at_least: f64) {
    wait_for_metric_to(addr, name, &format!("reaching {at_least}"), |v| {
        v >= at_least
    })
    .await
}

/// [`wait_for_metric`] with any condition on the sum (`what` says it in the failure):
/// `|v| v <= 0.0` waits for a gauge to come down, as when sessions have ended.
pub async fn wait_for_metric_to(addr: &str, name: &str, what: &str, ok: impl Fn(f64) -> bool) {
    let addr: std::net::SocketAddr = addr.parse().expect("an address");
    let what = format!("{name} {what}");
    poll_until(&what, Duration::from_secs(20), || async {
        match http_get(addr, "/metrics").await {
            Ok((200, page)) => match metric_sum(&page, name, &[]) {
                v if ok(v) => Ok(()),
                v => Err(format!("{v}")),
            },
            other => Err(format!("/metrics gave {other:?}")),
        }
    })
    .await
}

/// Runs `check` every 50 ms until it gives `Ok`, and returns that; fails after `within`
/// naming `what` and the last `Err` (the state seen). The tests' one polling loop: each
/// wait is on the event it needs, its step and bound stated here once.
pub async fn poll_until<T, E: std::fmt::Debug, F, Fut>(
    what: &str,
    within: Duration,
    mut check: F,
) -> T
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Result<T, E>>,
{
    let deadline = std::time::Instant::now() + within;
    loop {
        match check().await {
            Ok(v) => return v,
            Err(last) => assert!(
                std::time::Instant::now() < deadline,
                "no {what} within {within:?}: last {last:?}"
            ),
        }
        tokio::time::sleep(POLL_STEP).await;
    }
}

/// [`poll_until`] for a test without a runtime (child processes waited on from a thread).
pub fn poll_until_blocking<T, E: std::fmt::Debug>(
    what: &str,
    within: Duration,
    mut check: impl FnMut() -> Result<T, E>,
) -> T {
    let deadline = std::time::Instant::now() + within;
    loop {
        match check() {
            Ok(v) => return v,
            Err(last) => assert!(
                std::time::Instant::now() < deadline,
                "no {what} within {within:?}: last {last:?}"
            ),
        }
        std::thread::sleep(POLL_STEP);
    }
}

/// How often the polling waits look again.
const POLL_STEP: Duration = Duration::from_millis(50);

/// A minimal HTTP/1.1 GET over a fresh connection: (status, body).
pub async fn http_get(addr: std::net::SocketAddr, path: &str) -> anyhow::Result<(u16, String)> {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(addr).await?;
    s.write_all(
        format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n").as_bytes(),
    )
    .await?;
    let mut buf = Vec::new();
    tokio::time::timeout(Duration::from_secs(10), s.read_to_end(&mut buf)).await??;
    let text = String::from_utf8_lossy(&buf).to_string();
    let status: u16 = text
        .split_whitespace()
        .nth(1)
        .context("no status line")?
        .parse()?;
    let body = text
        .split_once("\r\n\r\n")
        .map(|(_, b)| b.to_owned())
        .unwrap_or_default();
    // Bodies may be chunked; tests only look for substrings, so strip the chunk sizes.
    let body = if text
        .to_ascii_lowercase()
        .contains("transfer-encoding: chunked")
    {
        dechunk(&body)
    } else {
        body
    };
    Ok((status, body))
}

fn dechunk(body: &str) -> String {
    let mut out = String::new();
    let mut rest = body;
    while let Some((size, tail)) = rest.split_once("\r\n") {
        let n = usize::from_str_radix(size.trim(), 16).unwrap_or(0);
        if n == 0 || tail.len() < n {
            break;
        }
        out.push_str(&tail[..n]);
        rest = tail[n..].strip_prefix("\r\n").unwrap_or(&tail[n..]);
    }
    out
}

pub fn s16_bytes(samples: &[f32]) -> Vec<u8> {
    samples
        .iter()
        .flat_map(|s| ((s.clamp(-1.0, 1.0) * 32767.0) as i16).to_le_bytes())
        .collect()
}

pub fn config_request(
    rate: u32,
    encoding: facestream_proto::v1::AudioEncoding,
) -> facestream_proto::v1::AnimateRequest {
    use facestream_proto::v1 as pb;
    pb::AnimateRequest {
        kind: Some(pb::animate_request::Kind::Config(pb::SessionConfig {
            sample_rate: rate,
            encoding: encoding as i32,
            ..Default::default()
        })),
    }
}

pub fn audio_request(pcm: Vec<u8>) -> facestream_proto::v1::AnimateRequest {
    use facestream_proto::v1 as pb;
    pb::AnimateRequest {
        kind: Some(pb::animate_request::Kind::Audio(pb::AudioChunk { pcm })),
    }
}

/// How many of `responses` are frames.
pub fn frame_count(responses: &[facestream_proto::v1::AnimateResponse]) -> usize {
    use facestream_proto::v1::animate_response::Kind;
    responses
        .iter()
        .filter(|r| matches!(r.kind, Some(Kind::Frame(_))))
        .count()
}

pub fn end_request() -> facestream_proto::v1::AnimateRequest {
    use facestream_proto::v1 as pb;
    pb::AnimateRequest {
        kind: Some(pb::animate_request::Kind::End(pb::EndOfAudio {})),
    }
}

/// The bundled client's config for s16 mono at `rate`, 30 fps, default model.
pub fn client_config(rate: u32) -> facestream_client::conn::ClientConfig {
    facestream_client::conn::ClientConfig {
        sample_rate: rate,
        channels: 1,
        float: false,
        fps: 30.0,
        model: String::new(),
        smoothing: 0.0,
        arkit52: false,
        protobuf_frames: false,
        api_key: None,
        resume: None,
        snapshot_interval_ms: 0,
    }
}

/// A TLS terminator in front of one of the server's ports, as a load balancer stands in
/// front of it in production: a self-signed certificate for 127.0.0.1 and localhost,
/// ALPN h2 and http/1.1, bytes copied both ways. It stops when dropped.
pub struct TlsProxy {
    pub addr: std::net::SocketAddr,
    /// The certificate, PEM, for the client's `--ca-cert`.
    pub cert_pem: PathBuf,
    accept: tokio::task::JoinHandle<()>,
}

impl TlsProxy {
    pub async fn start(upstream: std::net::SocketAddr, dir: &Path) -> anyhow::Result<Self> {
        let certified = rcgen::generate_simple_self_signed(vec![
            "127.0.0.1".to_string(),
            "localhost".to_string(),
        ])?;
        let cert_pem = dir.join(format!("proxy-{}.pem", upstream.port()));
        std::fs::write(&cert_pem, certified.cert.pem())?;
        let key =
            rustls::pki_types::PrivateKeyDer::Pkcs8(certified.key_pair.serialize_der().into());
        #[allow(deprecated)]
        let provider = std::sync::Arc::new(rustls::crypto::ring::default_provider());
        let mut config = rustls::ServerConfig::builder_with_provider(provider)
            .with_safe_default_protocol_versions()?
            .with_no_client_auth()
            .with_single_cert(vec![certified.cert.der().clone()], key)?;
        config.alpn_protocols = vec![b"h2".to_vec(), b"http/1.1".to_vec()];
        let acceptor = tokio_rustls::TlsAcceptor::from(std::sync::Arc::new(config));
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        let addr = listener.local_addr()?;
        let accept = tokio::spawn(async move {
            while let Ok((tcp, _)) = listener.accept().await {
                let acceptor = acceptor.clone();
                tokio::spawn(async move {
                    // A client that rejects the certificate ends here, as it should.
                    let Ok(mut tls) = acceptor.accept(tcp).await else {
                        return;
                    };
                    let Ok(mut up) = tokio::net::TcpStream::connect(upstream).await else {
                        return;
                    };
                    let _ = tokio::io::copy_bidirectional(&mut tls, &mut up).await;
                });
            }
        });
        Ok(TlsProxy {
            addr,
            cert_pem,
            accept,
        })
    }
}

impl Drop for TlsProxy {
    fn drop(&mut self) {
        self.accept.abort();
    }
}

/// A private CA and what it signed, as PEM files in a folder: a server certificate for
/// 127.0.0.1 and localhost, and a client certificate (for mutual TLS).
#[derive(Debug, Clone)]
pub struct TestPki {
    pub ca: PathBuf,
    pub server_cert: PathBuf,
    pub server_key: PathBuf,
    pub client_cert: PathBuf,
    pub client_key: PathBuf,
}

impl TestPki {
    /// Makes a new CA and its certificates (rcgen) under `dir`, with `prefix` on each
    /// file name.
    pub fn generate(dir: &Path, prefix: &str) -> anyhow::Result<Self> {
        use rcgen::{
            BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, KeyPair,
        };
        let mut ca_params = CertificateParams::new(Vec::<String>::new())?;
        ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        ca_params
            .distinguished_name
            .push(DnType::CommonName, format!("facestream test CA {prefix}"));
        let ca_key = KeyPair::generate()?;
        let ca = ca_params.self_signed(&ca_key)?;
        let mut server = CertificateParams::new(vec!["127.0.0.1".to_string(), "localhost".into()])?;
        server.extended_key_usages = vec![ExtendedKeyUsagePurpose::ServerAuth];
        let server_key = KeyPair::generate()?;
        let server = server.signed_by(&server_key, &ca, &ca_key)?;
        let mut client = CertificateParams::new(vec!["client.facestream.test".to_string()])?;
        client.extended_key_usages = vec![ExtendedKeyUsagePurpose::ClientAuth];
        let client_key = KeyPair::generate()?;
        let client = client.signed_by(&client_key, &ca, &ca_key)?;
        let file = |name: &str, pem: String| -> anyhow::Result<PathBuf> {
            let path = dir.join(format!("{prefix}{name}"));
            std::fs::write(&path, pem)?;
            Ok(path)
        };
        Ok(Self {
            ca: file("ca.pem", ca.pem())?,
            server_cert: file("server.pem", server.pem())?,
            server_key: file("server-key.pem", server_key.serialize_pem())?,
            client_cert: file("client.pem", client.pem())?,
            client_key: file("client-key.pem", client_key.serialize_pem())?,
        })
    }

    /// The server's `--tls-cert` and `--tls-key` flags.
    pub fn server_flags(&self) -> Vec<String> {
        vec![
            "--tls-cert".into(),
            self.server_cert.display().to_string(),
            "--tls-key".into(),
            self.server_key.display().to_string(),
        ]
    }
}

/// The libonnxruntime.so the `onnxruntime` Python wheel ships (or `FACESTREAM_ORT_DYLIB`).
pub fn ort_dylib() -> anyhow::Result<PathBuf> {
    if let Some(p) = std::env::var_os("FACESTREAM_ORT_DYLIB") {
        return Ok(PathBuf::from(p));
    }
    let out = Command::new("python3")
        .args([
            "-c",
            "import glob, os, onnxruntime; print(sorted(glob.glob(os.path.join(os.path.dirname(onnxruntime.__file__), 'capi', 'libonnxruntime.so*')))[0])",
        ])
        .output()
        .context("python3 is needed to find onnxruntime's library")?;
    anyhow::ensure!(
        out.status.success(),
        "the onnxruntime wheel is needed (pip install onnxruntime): {}",
        String::from_utf8_lossy(&out.stderr)
    );
    Ok(PathBuf::from(String::from_utf8(out.stdout)?.trim()))
}

/// A session that holds its place: config sent (with `key` as its bearer token), started,
/// and then nothing. It ends when the sender is dropped.
pub async fn held_session(
    addr: std::net::SocketAddr,
    key: Option<&str>,
) -> (
    tokio::sync::mpsc::Sender<facestream_proto::v1::AnimateRequest>,
    tonic::Streaming<facestream_proto::v1::AnimateResponse>,
) {
    held_session_at(addr, key, 16_000).await
}

/// [`held_session`] of s16 audio at `rate`.
pub async fn held_session_at(
    addr: std::net::SocketAddr,
    key: Option<&str>,
    rate: u32,
) -> (
    tokio::sync::mpsc::Sender<facestream_proto::v1::AnimateRequest>,
    tonic::Streaming<facestream_proto::v1::AnimateResponse>,
) {
    use facestream_proto::v1 as pb;
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tx.send(config_request(rate, pb::AudioEncoding::PcmS16le))
        .await
        .expect("the request stream is open");
    let mut client =
        pb::face_animation_client::FaceAnimationClient::connect(format!("http://{addr}"))
            .await
            .expect("the server accepts connections");
    let mut req = tonic::Request::new(tokio_stream::wrappers::ReceiverStream::new(rx));
    if let Some(k) = key {
        req.metadata_mut().insert(
            "authorization",
            format!("Bearer {k}").parse().expect("a valid header"),
        );
    }
    let mut held = client
        .animate(req)
        .await
        .expect("the call opens")
        .into_inner();
    assert!(held.message().await.expect("no error").is_some(), "started");
    (tx, held)
}

/// A gRPC session opened with `first` sent, whose requests go on through the sender;
/// the response stream.
pub async fn open_stream(
    addr: std::net::SocketAddr,
    first: Vec<facestream_proto::v1::AnimateRequest>,
) -> (
    tokio::sync::mpsc::Sender<facestream_proto::v1::AnimateRequest>,
    tonic::Streaming<facestream_proto::v1::AnimateResponse>,
) {
    use facestream_proto::v1 as pb;
    let (tx, rx) = tokio::sync::mpsc::channel(first.len().max(8));
    for r in first {
        tx.send(r).await.expect("the request stream is open");
    }
    let mut client =
        pb::face_animation_client::FaceAnimationClient::connect(format!("http://{addr}"))
            .await
            .expect("the server accepts connections");
    let stream = client
        .animate(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .expect("the call opens")
        .into_inner();
    (tx, stream)
}

/// `OutputControls` from (channel, value) pairs.
pub fn output_controls(
    multipliers: &[(&str, f32)],
    offsets: &[(&str, f32)],
    clamp: Option<bool>,
) -> facestream_proto::v1::OutputControls {
    let map = |pairs: &[(&str, f32)]| pairs.iter().map(|(k, v)| (k.to_string(), *v)).collect();
    facestream_proto::v1::OutputControls {
        multipliers: map(multipliers),
        offsets: map(offsets),
        clamp,
    }
}

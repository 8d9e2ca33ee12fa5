//! The server's one configuration struct. Every flag of `serve` is also an environment
//! variable (`FACESTREAM_…`; `animate`'s are flags only), and its doc comment is its
//! `--help` text.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::{Args, Parser, Subcommand, ValueEnum};

/// The flags' value parsers: a value is checked where it is read, so a bad one is refused
/// with the flag's name (`invalid value '0' for '--max-sessions <MAX_SESSIONS>': ...`)
/// before anything loads, and the builders only convert.
pub mod parse {
    use std::time::Duration;

    fn number(s: &str) -> Result<f64, String> {
        let v: f64 = s
            .trim()
            .parse()
            .map_err(|_| format!("{s:?} is not a number of seconds"))?;
        if v.is_finite() {
            Ok(v)
        } else {
            Err(format!("{s:?} is not a number of seconds"))
        }
    }

    /// Seconds, more than 0.
    pub fn positive_seconds(s: &str) -> Result<Duration, String> {
        let v = number(s)?;
        if v > 0.0 {
            Ok(Duration::from_secs_f64(v))
        } else {
            Err("must be a positive number of seconds".into())
        }
    }

    /// Seconds, 0 or more.
    pub fn seconds(s: &str) -> Result<Duration, String> {
        let v = number(s)?;
        if v >= 0.0 {
            Ok(Duration::from_secs_f64(v))
        } else {
            Err("must be 0 or a positive number of seconds".into())
        }
    }

    /// A count of at least `MIN`.
    pub fn at_least<const MIN: usize>(s: &str) -> Result<usize, String> {
        let v: usize = s
            .trim()
            .parse()
            .map_err(|_| format!("{s:?} is not a whole number"))?;
        if v >= MIN {
            Ok(v)
        } else {
            Err(format!("must be at least {MIN}"))
        }
    }

    /// A count of at least 1, as the 32 bits HTTP/2 settings carry.
    pub fn at_least_one_u32(s: &str) -> Result<u32, String> {
        let v = at_least::<1>(s)?;
        u32::try_from(v).map_err(|_| format!("must be at most {}", u32::MAX))
    }
}

/// The repository's shipped models, found from the source tree this binary was built in.
pub const DEFAULT_MODELS_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../models");

/// Live speech to 3D face animation: a gRPC and WebSocket server.
#[derive(Debug, Parser)]
#[command(
    name = "facestream-server",
    version,
    args_conflicts_with_subcommands = true
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Option<Command>,
    #[command(flatten)]
    pub serve: ServeConfig,
}

// Parsed once at start: the variants' sizes do not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Serve gRPC and HTTP/WebSocket (what runs with no subcommand).
    Serve(ServeConfig),
    /// Animate a WAV file offline through the same pipeline, to JSON or CSV.
    Animate(AnimateArgs),
}

#[derive(Debug, Clone, Args)]
pub struct ServeConfig {
    /// Address for gRPC (facestream.v1, health, reflection). Port 0 picks a free port.
    #[arg(long, env = "FACESTREAM_GRPC_ADDR", default_value = "0.0.0.0:50051")]
    pub grpc_addr: SocketAddr,
    /// Address for HTTP: WebSocket /v1/animate, /healthz, /readyz, /v1/models, /metrics.
    #[arg(long, env = "FACESTREAM_HTTP_ADDR", default_value = "0.0.0.0:8080")]
    pub http_addr: SocketAddr,
    /// Also serve the Audio2Face-3D-compatible endpoint (and gRPC health) on this address,
    /// e.g. 0.0.0.0:52000 where A2F-3D clients expect it; it is on the gRPC address always.
    #[arg(long, env = "FACESTREAM_A2F_ADDR")]
    pub a2f_addr: Option<SocketAddr>,
    /// API keys every session needs (one per line: KEY, NAME:KEY or NAME:KEY:MAX_SESSIONS;
    /// NAME:sha256:HEX for a key's digest; `#` comments). Reloaded on SIGHUP. Without it
    /// the server is open to anyone who can reach it.
    #[arg(long, env = "FACESTREAM_API_KEYS_FILE")]
    pub api_keys_file: Option<PathBuf>,
    /// Secret shared by the replicas (at least 16 bytes) that seals the state snapshots
    /// drained sessions get, so any replica with it can resume them. Without it, drained
    /// sessions get no snapshot and flush their last frames instead.
    #[arg(long, env = "FACESTREAM_RESUME_KEY", hide_env_values = true)]
    pub resume_key: Option<String>,
    /// This replica's name (letters, digits and `-`, at most 63), put at the front of the
    /// resume tokens it issues (`NAME.HEX`) so that a balancer can send a resume back to
    /// it: clients send the name as `x-facestream-replica` (deploy/nginx/facestream.conf
    /// routes on it). In Kubernetes, the pod's name.
    #[arg(long, env = "FACESTREAM_REPLICA_ID", value_parser = replica_name)]
    pub replica_id: Option<String>,
    /// Serve `/metrics` on this address instead of the HTTP address (keep it off the
    /// public port).
    #[arg(long, env = "FACESTREAM_METRICS_ADDR")]
    pub metrics_addr: Option<SocketAddr>,
    /// Origins (e.g. `https://app.example.com`) browsers may open WebSocket sessions
    /// from, comma-separated; others get 403. Default: any. Clients that send no Origin
    /// header (not browsers) are not affected.
    #[arg(long, env = "FACESTREAM_ALLOWED_ORIGINS", value_delimiter = ',')]
    pub allowed_origins: Option<Vec<String>>,
    /// Do not serve the demo page at `/` on the HTTP address.
    #[arg(long, env = "FACESTREAM_NO_DEMO")]
    pub no_demo: bool,
    #[command(flatten)]
    pub models: ModelConfig,
    #[command(flatten)]
    pub engine: EngineConfig,
    #[command(flatten)]
    pub limits: LimitsConfig,
    #[command(flatten)]
    pub connections: ConnectionConfig,
    #[command(flatten)]
    pub log: LogConfig,
}

#[derive(Debug, Clone, Args)]
pub struct ConnectionConfig {
    /// Serve TLS on the gRPC, HTTP and A2F listeners with this certificate chain (PEM,
    /// leaf first). Reloaded, with the key, on SIGHUP.
    #[arg(long, env = "FACESTREAM_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// The private key of --tls-cert (PEM).
    #[arg(long, env = "FACESTREAM_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// Mutual TLS: clients must present a certificate signed by one of these CAs (PEM).
    #[arg(long, env = "FACESTREAM_TLS_CLIENT_CA", requires = "tls_cert")]
    pub tls_client_ca: Option<PathBuf>,
    /// TCP connections open at once over all listeners. One more takes the place of the
    /// connection that has had no open stream for longest; when every one has a stream
    /// open, it is closed as soon as it is accepted.
    #[arg(long, env = "FACESTREAM_MAX_CONNECTIONS", default_value_t = 4096, value_parser = parse::at_least::<1>)]
    pub max_connections: usize,
    /// Seconds a connection may stay open with no stream (no gRPC call, HTTP request or
    /// WebSocket) before the server closes it, pings answered or not (0: never). Clients
    /// reconnect when they next call.
    #[arg(long, env = "FACESTREAM_IDLE_CONNECTION_SECS", default_value = "30", value_parser = parse::seconds)]
    pub idle_connection_secs: Duration,
    /// Kernel send buffer of each HTTP/WebSocket connection, bytes (0: the kernel's own,
    /// which autotunes to megabytes). A WebSocket client that stops reading is found by
    /// `--send-timeout-secs` only once the bytes ahead of it are queued; a small buffer
    /// keeps that to seconds of frames, where the autotuned one held about 90 s of them.
    #[arg(
        long,
        env = "FACESTREAM_HTTP_SEND_BUFFER_BYTES",
        default_value_t = 65536
    )]
    pub http_send_buffer_bytes: usize,
    /// Seconds a new connection has to finish its TLS handshake (without TLS: to send a
    /// first byte), and an HTTP/1 request to send its headers.
    #[arg(
        long,
        env = "FACESTREAM_HANDSHAKE_TIMEOUT_SECS",
        default_value = "10",
        value_parser = parse::positive_seconds
    )]
    pub handshake_timeout_secs: Duration,
    /// Seconds between HTTP/2 pings on a connection.
    #[arg(
        long,
        env = "FACESTREAM_KEEPALIVE_INTERVAL_SECS",
        default_value = "20",
        value_parser = parse::positive_seconds
    )]
    pub keepalive_interval_secs: Duration,
    /// Seconds a ping may go unanswered before its connection is closed.
    #[arg(
        long,
        env = "FACESTREAM_KEEPALIVE_TIMEOUT_SECS",
        default_value = "10",
        value_parser = parse::positive_seconds
    )]
    pub keepalive_timeout_secs: Duration,
    /// HTTP/2 streams (gRPC calls, so sessions) open at once on one connection.
    #[arg(
        long,
        env = "FACESTREAM_MAX_STREAMS_PER_CONNECTION",
        default_value_t = 128,
        value_parser = parse::at_least_one_u32
    )]
    pub max_streams_per_connection: u32,
}

#[derive(Debug, Clone, Args)]
pub struct ModelConfig {
    /// Model folders to serve: each a folder with manifest.json, or a folder of such
    /// folders. Comma-separated.
    #[arg(long, env = "FACESTREAM_MODELS", value_delimiter = ',', default_value = DEFAULT_MODELS_DIR)]
    pub models: Vec<PathBuf>,
    /// Model a session gets when its config names none (default: "default" if served,
    /// else the first model found).
    #[arg(long, env = "FACESTREAM_DEFAULT_MODEL")]
    pub default_model: Option<String>,
    /// Serve every model through its whole-window graph even when it can be split
    /// (slower; for comparisons).
    #[arg(long, env = "FACESTREAM_FORCE_WINDOW")]
    pub force_window: bool,
}

/// `--idle-spin-us`'s default (the bench's too).
pub const DEFAULT_IDLE_SPIN_US: u64 = 100;

#[derive(Debug, Clone, Args)]
pub struct EngineConfig {
    /// Inference threads; 0 means one per core.
    #[arg(long, env = "FACESTREAM_WORKERS", default_value_t = 0)]
    pub workers: usize,
    /// Most frames in one batch.
    #[arg(long, env = "FACESTREAM_MAX_BATCH", default_value_t = 64, value_parser = parse::at_least::<1>)]
    pub max_batch: usize,
    /// Longest a frame waits for companions to fill a batch, in microseconds. 0 runs what
    /// is queued as soon as a worker is free (lowest latency; batches still form under load).
    #[arg(long, env = "FACESTREAM_MAX_WAIT_US", default_value_t = 0)]
    pub max_wait_us: u64,
    /// How long an inference thread that finds no frame queued keeps watching for one
    /// before it sleeps, in microseconds (yielding its core to any other thread): a frame
    /// that arrives meanwhile starts without the cost of waking a thread, which a client
    /// that sends its next frame only once it has the last one pays on every frame. A
    /// watching thread takes each frame alone, so it watches only after 16 batches in a
    /// row during which no frame arrived (when batches could not grow anyway); one thread
    /// watches at a time. 0 sleeps at once.
    #[arg(long, env = "FACESTREAM_IDLE_SPIN_US", default_value_t = DEFAULT_IDLE_SPIN_US)]
    pub idle_spin_us: u64,
    /// How the OS schedules the inference threads. `batch` (Linux's SCHED_BATCH: the same
    /// share of the cores and nice value as the default policy, no privilege needed): a
    /// woken inference thread does not preempt the network thread that queued its frame,
    /// which goes on queuing the frames it has ready first; fewer switches and larger
    /// batches on busy cores. `inherit`: as the process was started.
    #[arg(long, env = "FACESTREAM_INFERENCE_SCHEDULING", value_enum, default_value_t = InferenceScheduling::Inherit)]
    pub inference_scheduling: InferenceScheduling,
    /// Inference library: tract (pure Rust, always built) or ort (onnxruntime, in builds
    /// with `--features ort`; needs --ort-dylib).
    #[arg(long, env = "FACESTREAM_BACKEND", value_enum, default_value_t = Backend::Tract)]
    pub backend: Backend,
    /// The libonnxruntime.so the ort backend loads, e.g. the one the `onnxruntime` Python
    /// wheel ships in site-packages/onnxruntime/capi/.
    #[arg(long, env = "FACESTREAM_ORT_DYLIB")]
    pub ort_dylib: Option<PathBuf>,
    /// facestream's own kernel for the model's convolutions and the layers after them:
    /// `auto` runs it on the best instruction set the CPU has (AVX-512F, else AVX2+FMA,
    /// else portable code), `avx512`, `avx2` or `portable` name one (refused at start on a
    /// CPU without it), `off` leaves the whole graphs to tract (the start-up log's
    /// `convolutions=` says which runs).
    #[arg(long, env = "FACESTREAM_KERNEL", value_enum, default_value_t = Kernel::Auto)]
    pub kernel: Kernel,
    /// Which models' convolutions, dense layers and GRU products run in bfloat16 (sums,
    /// activations and state in f32: twice the products per instruction). `auto`: each
    /// model whose manifest records that bfloat16 was measured to hold for it
    /// (`reduced_precision.bf16`, MODELS.md), where the kernel's avx512 path runs on a CPU
    /// with AVX512-BF16; f32 elsewhere. `none`: every model in f32. Model names
    /// (comma-separated): those models, refused at start where bfloat16 cannot run.
    #[arg(
        long,
        env = "FACESTREAM_BF16",
        value_delimiter = ',',
        default_value = "auto"
    )]
    pub bf16: Vec<String>,
    /// Frames that may wait for a worker before new ones are refused as overload.
    #[arg(long, env = "FACESTREAM_QUEUE_CAPACITY", default_value_t = 8192, value_parser = parse::at_least::<1>)]
    pub queue_capacity: usize,
    /// Column counts that get a dedicated column-graph plan (comma-separated; tract
    /// only, and only where tract runs the column graph: with `--kernel off`, since
    /// facestream's kernel takes any count).
    #[arg(
        long,
        env = "FACESTREAM_COLUMN_BUCKETS",
        value_delimiter = ',',
        default_value = "12,24,48,96,192,384",
        value_parser = parse::at_least::<1>
    )]
    pub column_buckets: Vec<usize>,
    /// Batch sizes that get a dedicated frame-graph plan (comma-separated). Used only where
    /// tract runs the frame graph: with `--kernel off`, or for a model without the split
    /// layout (window.onnx); the kernel's own frame tail needs no plans.
    #[arg(
        long,
        env = "FACESTREAM_FRAME_BUCKETS",
        value_delimiter = ',',
        default_value = "1,2,4,8,16,32,64",
        value_parser = parse::at_least::<1>
    )]
    pub frame_buckets: Vec<usize>,
}

/// The `--kernel` values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Kernel {
    Auto,
    Avx512,
    Avx2,
    Portable,
    Off,
}

/// The `--inference-scheduling` values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum InferenceScheduling {
    Inherit,
    Batch,
}

/// The `--backend` values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Backend {
    Tract,
    Ort,
}

#[derive(Debug, Clone, Args)]
pub struct LimitsConfig {
    /// Sessions open at once; one more is refused with RESOURCE_EXHAUSTED.
    #[arg(long, env = "FACESTREAM_MAX_SESSIONS", default_value_t = 1000, value_parser = parse::at_least::<1>)]
    pub max_sessions: usize,
    /// Readiness (`/readyz` 503 "full", gRPC health NOT_SERVING) goes false while this many
    /// sessions are open, and true again below it; sessions are still admitted up to
    /// `--max-sessions`. A balancer then sends new sessions to other replicas before
    /// this one is past what its cores sustain. At most `--max-sessions`; unset, readiness
    /// does not look at sessions.
    #[arg(long, env = "FACESTREAM_READY_MAX_SESSIONS", value_parser = parse::at_least::<1>)]
    pub ready_max_sessions: Option<usize>,
    /// Largest audio chunk accepted, in bytes.
    #[arg(long, env = "FACESTREAM_MAX_CHUNK_BYTES", default_value_t = 1 << 20, value_parser = parse::at_least::<8>)]
    pub max_chunk_bytes: usize,
    /// Seconds a new stream may take to send its config.
    #[arg(long, env = "FACESTREAM_CONFIG_TIMEOUT_SECS", default_value = "10", value_parser = parse::positive_seconds)]
    pub config_timeout_secs: Duration,
    /// Seconds a session may go without audio before it is ended (other messages and
    /// empty chunks do not keep it alive).
    #[arg(long, env = "FACESTREAM_IDLE_TIMEOUT_SECS", default_value = "60", value_parser = parse::positive_seconds)]
    pub idle_timeout_secs: Duration,
    /// A session whose client has not taken a frame for this long is ended ("client is
    /// not reading") and its place freed.
    #[arg(long, env = "FACESTREAM_SEND_TIMEOUT_SECS", default_value = "10", value_parser = parse::positive_seconds)]
    pub send_timeout_secs: Duration,
    /// Longest a session may last (default: no limit).
    #[arg(long, env = "FACESTREAM_MAX_SESSION_SECS", value_parser = parse::positive_seconds)]
    pub max_session_secs: Option<Duration>,
    /// Seconds after SIGTERM that live sessions may go on streaming; then each is ended
    /// with reason draining (with a state snapshot under --resume-key) and the server
    /// exits.
    #[arg(long, env = "FACESTREAM_SHUTDOWN_TIMEOUT_SECS", default_value = "10", value_parser = parse::positive_seconds)]
    pub shutdown_timeout_secs: Duration,
    /// Seconds after SIGTERM that the listeners stay open, answering /readyz and health
    /// with "not serving" and new sessions with UNAVAILABLE, so a load balancer sees
    /// the pod leave before its connections are refused. 0: close them at once.
    #[arg(long, env = "FACESTREAM_DRAIN_GRACE_SECS", default_value = "5", value_parser = parse::seconds)]
    pub drain_grace_secs: Duration,
    /// Seconds a session whose connection failed is kept for its client to resume with
    /// SessionStarted.resume_token, and how old a state snapshot may be. 0: no resuming.
    #[arg(long, env = "FACESTREAM_RESUME_WINDOW_SECS", default_value = "30", value_parser = parse::seconds)]
    pub resume_window_secs: Duration,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    Text,
    Json,
}

#[derive(Debug, Clone, Args)]
pub struct LogConfig {
    /// Log line format.
    #[arg(long, env = "FACESTREAM_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    pub log_format: LogFormat,
    /// Log filter, in tracing's EnvFilter syntax (e.g. "info", "facestream_server=debug").
    #[arg(long, env = "FACESTREAM_LOG", default_value = "info")]
    pub log: String,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum OutputFormat {
    Json,
    Csv,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum RigArg {
    Facewarehouse46,
    Arkit52,
}

impl From<RigArg> for crate::rig::Rig {
    fn from(r: RigArg) -> Self {
        match r {
            RigArg::Facewarehouse46 => crate::rig::Rig::FaceWarehouse46,
            RigArg::Arkit52 => crate::rig::Rig::Arkit52,
        }
    }
}

#[derive(Debug, Clone, Args)]
pub struct AnimateArgs {
    /// WAV file to animate (any rate from 8 to 96 kHz, mono or multichannel, int or float).
    pub input: PathBuf,
    /// Where to write the frames; `-` is standard output.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Output format; by default taken from the output's extension (.json or .csv).
    #[arg(long, value_enum)]
    pub format: Option<OutputFormat>,
    /// Video frames per second.
    #[arg(long, default_value_t = 30.0)]
    pub fps: f64,
    /// Model name (default: the default model).
    #[arg(long, default_value = "")]
    pub model: String,
    /// Exponential smoothing of the weights, 0 to 0.95.
    #[arg(long, default_value_t = 0.0)]
    pub smoothing: f32,
    /// Output rig: the model's own channels, or ARKit's 52 through the model's map.
    #[arg(long, value_enum, default_value_t = RigArg::Facewarehouse46)]
    pub rig: RigArg,
    #[command(flatten)]
    pub models: ModelConfig,
    #[command(flatten)]
    pub engine: EngineConfig,
}

/// A replica name as it may stand in a resume token and an HTTP header.
fn replica_name(v: &str) -> Result<String, String> {
    let ok =
        !v.is_empty() && v.len() <= 63 && v.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-');
    if ok {
        Ok(v.to_owned())
    } else {
        Err(format!(
            "{:?} is not a replica name: letters, digits and '-', 1 to 63 of them",
            crate::error::truncate(v)
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(args: &[&str]) -> Result<ServeConfig, String> {
        let mut all = vec!["facestream-server"];
        all.extend_from_slice(args);
        Cli::try_parse_from(all)
            .map(|c| c.serve)
            .map_err(|e| e.to_string())
    }

    #[test]
    fn a_bad_value_is_refused_with_its_flag_and_why() {
        for (args, flag, why) in [
            (
                &["--max-sessions", "0"][..],
                "--max-sessions",
                "must be at least 1",
            ),
            (
                &["--ready-max-sessions", "0"],
                "--ready-max-sessions",
                "must be at least 1",
            ),
            (
                &["--max-chunk-bytes", "7"],
                "--max-chunk-bytes",
                "must be at least 8",
            ),
            (&["--max-batch", "0"], "--max-batch", "must be at least 1"),
            (
                &["--queue-capacity", "0"],
                "--queue-capacity",
                "must be at least 1",
            ),
            (
                &["--column-buckets", "12,0"],
                "--column-buckets",
                "must be at least 1",
            ),
            (
                &["--frame-buckets", "x"],
                "--frame-buckets",
                "is not a whole number",
            ),
            (
                &["--max-connections", "0"],
                "--max-connections",
                "must be at least 1",
            ),
            (
                &["--max-streams-per-connection", "0"],
                "--max-streams-per-connection",
                "must be at least 1",
            ),
            (
                &["--idle-timeout-secs", "0"],
                "--idle-timeout-secs",
                "must be a positive number of seconds",
            ),
            (
                &["--config-timeout-secs", "inf"],
                "--config-timeout-secs",
                "is not a number of seconds",
            ),
            (
                &["--max-session-secs=-1"],
                "--max-session-secs",
                "must be a positive number of seconds",
            ),
            (
                &["--resume-window-secs=-0.5"],
                "--resume-window-secs",
                "must be 0 or a positive number of seconds",
            ),
            (
                &["--idle-connection-secs", "NaN"],
                "--idle-connection-secs",
                "is not a number of seconds",
            ),
        ] {
            let e = parse(args).expect_err(flag);
            assert!(e.contains(flag) && e.contains(why), "{args:?}: {e}");
        }
    }

    #[test]
    fn good_values_arrive_as_durations_and_counts() {
        let c = parse(&[
            "--drain-grace-secs",
            "0",
            "--send-timeout-secs",
            "2.5",
            "--max-session-secs",
            "90",
            "--idle-connection-secs",
            "0",
        ])
        .unwrap();
        assert_eq!(c.limits.drain_grace_secs, Duration::ZERO);
        assert_eq!(c.limits.send_timeout_secs, Duration::from_millis(2500));
        assert_eq!(c.limits.max_session_secs, Some(Duration::from_secs(90)));
        assert_eq!(c.connections.idle_connection_secs, Duration::ZERO);
        // The defaults, through the same parsers.
        assert_eq!(c.limits.config_timeout_secs, Duration::from_secs(10));
        assert_eq!(c.limits.resume_window_secs, Duration::from_secs(30));
        assert_eq!(c.engine.frame_buckets, vec![1, 2, 4, 8, 16, 32, 64]);
    }
}

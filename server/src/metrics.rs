//! Every metric's name, description and buckets, in one place (README.md's "Metrics" lists
//! them for users). Names are `facestream_<name>_<unit>`; labels come from small fixed
//! sets (transport, model, kind, stage, outcome, listener), never a session id.

use std::collections::BTreeMap;
use std::sync::{Mutex, OnceLock};

use metrics::{describe_counter, describe_gauge, describe_histogram, Unit};
use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle};

pub const FRAME_LATENCY_SECONDS: &str = "facestream_frame_latency_seconds";
pub const INFERENCE_SECONDS: &str = "facestream_inference_seconds";
pub const QUEUE_WAIT_SECONDS: &str = "facestream_queue_wait_seconds";
pub const BATCH_SIZE: &str = "facestream_batch_size";
pub const COLUMN_BATCH_SIZE: &str = "facestream_column_batch_size";
pub const IDLE_WATCHES_TOTAL: &str = "facestream_idle_watches_total";
pub const QUEUE_DEPTH: &str = "facestream_queue_depth";
pub const ACTIVE_SESSIONS: &str = "facestream_active_sessions";
pub const SESSIONS_TOTAL: &str = "facestream_sessions_total";
pub const TENANT_SESSIONS_TOTAL: &str = "facestream_tenant_sessions_total";
pub const PANICS_TOTAL: &str = "facestream_panics_total";
pub const FRAMES_TOTAL: &str = "facestream_frames_total";
pub const AUDIO_SECONDS_TOTAL: &str = "facestream_audio_seconds_total";
pub const ERRORS_TOTAL: &str = "facestream_errors_total";
pub const CONNECTIONS: &str = "facestream_connections";
pub const CONNECTIONS_REFUSED_TOTAL: &str = "facestream_connections_refused_total";
pub const CONNECTIONS_CLOSED_TOTAL: &str = "facestream_connections_closed_total";
pub const ACCEPT_ERRORS_TOTAL: &str = "facestream_accept_errors_total";
pub const RESUMES_TOTAL: &str = "facestream_resumes_total";
pub const PARKED_SESSIONS: &str = "facestream_parked_sessions";
pub const SNAPSHOTS_TOTAL: &str = "facestream_snapshots_total";
pub const SESSION_LIMIT: &str = "facestream_session_limit";

const LATENCY_BUCKETS: &[f64] = &[
    0.0005, 0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.015, 0.02, 0.03, 0.05, 0.1, 0.25, 0.5, 1.0,
];
const BATCH_BUCKETS: &[f64] = &[
    1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0, 512.0, 1024.0,
];

static HANDLE: OnceLock<PrometheusHandle> = OnceLock::new();

/// The process-wide recorder, installed and described on first use. Every server in
/// the process (tests start several) shares it, as a scrape of one process would.
pub fn install() -> PrometheusHandle {
    HANDLE
        .get_or_init(|| {
            let handle = PrometheusBuilder::new()
                .set_buckets_for_metric(Matcher::Suffix("_seconds".into()), LATENCY_BUCKETS)
                .and_then(|b| {
                    b.set_buckets_for_metric(Matcher::Suffix("batch_size".into()), BATCH_BUCKETS)
                })
                .expect("bucket lists are non-empty constants")
                .install_recorder()
                .expect("no other metrics recorder is installed in this process");
            describe();
            handle
        })
        .clone()
}

fn describe() {
    describe_histogram!(
        FRAME_LATENCY_SECONDS,
        Unit::Seconds,
        "From the session driver taking the audio message that completed a frame's window (after the transport decoded it) to the transport encoding the frame for the socket"
    );
    describe_histogram!(
        INFERENCE_SECONDS,
        Unit::Seconds,
        "Time of one batched model run, by stage (column, frame)"
    );
    describe_histogram!(
        QUEUE_WAIT_SECONDS,
        Unit::Seconds,
        "Time a frame waited in the engine queue before its batch ran"
    );
    describe_histogram!(BATCH_SIZE, "Frames per frame-graph batch");
    describe_histogram!(COLUMN_BATCH_SIZE, "Columns per column-graph batch");
    describe_gauge!(QUEUE_DEPTH, "Frames waiting in the engine queue");
    describe_counter!(
        IDLE_WATCHES_TOTAL,
        "Times an inference worker watched the empty queue (--idle-spin-us) before sleeping, by outcome (frame: one came and was taken without a wake; timeout: it slept)"
    );
    describe_gauge!(ACTIVE_SESSIONS, "Sessions open now");
    describe_counter!(
        SESSIONS_TOTAL,
        "Sessions ended, by outcome (completed, cancelled, invalid, refused, draining, unauthenticated, timeout, failed)"
    );
    describe_counter!(
        TENANT_SESSIONS_TOTAL,
        "Sessions admitted, by the tenant their API key names (only with --api-keys-file)"
    );
    describe_counter!(
        PANICS_TOTAL,
        "Panics caught, by where (session, inference): each is a bug; its sessions got INTERNAL"
    );
    describe_counter!(FRAMES_TOTAL, "Frames sent");
    describe_counter!(ERRORS_TOTAL, "Errors, by kind");
    describe_gauge!(
        CONNECTIONS,
        "TCP connections open now, by listener (grpc, http, a2f, metrics), handshaking ones included"
    );
    describe_counter!(
        CONNECTIONS_REFUSED_TOTAL,
        "Connections closed before any request, by listener and reason (limit, handshake_timeout, handshake)"
    );
    describe_counter!(
        CONNECTIONS_CLOSED_TOTAL,
        "Connections the server closed for carrying nothing, by listener and reason (idle: no open stream for --idle-connection-secs; evicted: the longest idle, to make room at --max-connections)"
    );
    describe_counter!(
        ACCEPT_ERRORS_TOTAL,
        "Failed accepts (out of file descriptors or memory), by listener; each backs off up to 1 s"
    );
    describe_counter!(
        RESUMES_TOTAL,
        "Resume requests (a config with resume_token or resume_snapshot), by outcome (resumed, refused)"
    );
    describe_gauge!(
        PARKED_SESSIONS,
        "Sessions whose connection failed, kept for --resume-window-secs to be resumed by token"
    );
    describe_gauge!(
        SESSION_LIMIT,
        "The session limits this server runs with, by kind: max (--max-sessions: refused past it), ready (--ready-max-sessions: readiness false at it; absent without it). Alerts and autoscalers divide facestream_active_sessions by them"
    );
    describe_counter!(
        SNAPSHOTS_TOTAL,
        "State snapshots sent (with --resume-key), by cause: drain (a drained session's last) or interval (a config's snapshot_interval_ms)"
    );
}

/// `metrics` counters are integers; audio seconds are not, so this one counter is kept
/// here and appended to the scrape in the same exposition format.
static AUDIO_SECONDS: Mutex<BTreeMap<(&'static str, String), f64>> = Mutex::new(BTreeMap::new());

pub fn add_audio_seconds(transport: &'static str, model: &str, seconds: f64) {
    let mut m = AUDIO_SECONDS.lock().expect("audio seconds poisoned");
    *m.entry((transport, model.to_owned())).or_default() += seconds;
}

/// The whole scrape: the recorder's metrics, then the audio seconds counter.
pub fn render(handle: &PrometheusHandle) -> String {
    let mut out = handle.render();
    out.push_str(&format!(
        "# HELP {AUDIO_SECONDS_TOTAL} Seconds of audio received\n# TYPE {AUDIO_SECONDS_TOTAL} counter\n"
    ));
    let m = AUDIO_SECONDS.lock().expect("audio seconds poisoned");
    for ((transport, model), v) in m.iter() {
        let model = model.replace('\\', "\\\\").replace('"', "\\\"");
        out.push_str(&format!(
            "{AUDIO_SECONDS_TOTAL}{{transport=\"{transport}\",model=\"{model}\"}} {v}\n"
        ));
    }
    out
}

/// Publishes the session limits ([`SESSION_LIMIT`]) once, when a server is built.
pub fn set_session_limits(max_sessions: usize, ready_max_sessions: Option<usize>) {
    ::metrics::gauge!(SESSION_LIMIT, "kind" => "max").set(max_sessions as f64);
    if let Some(mark) = ready_max_sessions {
        ::metrics::gauge!(SESSION_LIMIT, "kind" => "ready").set(mark as f64);
    }
}

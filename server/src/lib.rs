//! facestream: live speech in, 3D face animation out.
//!
//! A tour, top to bottom (dependencies point down only):
//!
//! - [`api`]: the transports. gRPC (`facestream.v1`, health, reflection) and HTTP
//!   (WebSocket `/v1/animate`, `/healthz`, `/readyz`, `/v1/models`, `/metrics`). Thin:
//!   decode, call the session driver, encode, map errors.
//! - [`session`]: one client's session and the driver both transports share: config
//!   validation, the audio clock, frame readiness, end-of-audio flushing, resuming.
//! - [`resume`]: the sealed state snapshot and the sessions kept after a dropped
//!   connection, by resume token.
//! - [`engine`]: inference worker threads, the batching policy, the queue handle.
//! - [`model`]: manifests, model folders, the `Backend` trait and its tract implementation.
//! - [`dsp`]: PCM decoding, resampling, the column STFT, frame timing.
//!
//! [`Server::build`] loads the models and starts the engine; [`Server::run`] serves bound
//! listeners until a shutdown future completes, so tests bind port 0 and stop it at will.

/// The message of a check that only fails through a bug in facestream itself (an
/// internal invariant, never bad input): `assert!(ok, bug!("what held"))`,
/// `.expect(bug!("why it cannot fail"))`. Every one ends the same way, so a report of one
/// is recognisable as ours, and the tests can tell a contained panic by it.
macro_rules! bug {
    ($what:literal) => {
        concat!($what, "; this is a bug")
    };
}

pub mod animate;
pub mod api;
pub mod auth;
pub mod config;
pub mod dsp;
pub mod engine;
pub mod error;
pub mod metrics;
pub mod model;
pub mod resume;
pub mod rig;
pub mod session;

use std::future::Future;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use tokio::net::TcpListener;
use tokio_util::task::TaskTracker;

use crate::api::listen::{ConnectionLimits, Gate, Tls, TlsFiles};
use crate::config::{
    ConnectionConfig, EngineConfig, InferenceScheduling, LimitsConfig, ModelConfig, ServeConfig,
};
use crate::engine::{BatchPolicy, Engine, EngineOptions, Scheduling};
use crate::model::{BackendChoice, Model, PlanOptions};
use crate::session::{Limits, Service};

/// Loads every model folder the config names, in order, failing on the first bad one.
pub fn load_models(config: &ModelConfig, engine: &EngineConfig) -> anyhow::Result<Vec<Arc<Model>>> {
    let backend = match (engine.backend, &engine.ort_dylib) {
        (config::Backend::Tract, _) => BackendChoice::Tract,
        (config::Backend::Ort, Some(dylib)) => BackendChoice::Onnxruntime {
            dylib: dylib.clone(),
        },
        (config::Backend::Ort, None) => {
            anyhow::bail!("--backend ort needs --ort-dylib (the path of libonnxruntime.so)")
        }
    };
    let options = PlanOptions {
        backend,
        column_buckets: engine.column_buckets.clone(),
        frame_buckets: engine.frame_buckets.clone(),
        force_window: config.force_window,
        own_convolutions: engine.kernel != config::Kernel::Off,
        own_frame_tail: engine.kernel != config::Kernel::Off,
        bf16: bf16_choice(&engine.bf16)?,
    };
    let isa = match engine.kernel {
        config::Kernel::Avx512 => Some(model::kernel::Isa::Avx512),
        config::Kernel::Avx2 => Some(model::kernel::Isa::Avx2),
        config::Kernel::Portable => Some(model::kernel::Isa::Portable),
        config::Kernel::Auto | config::Kernel::Off => None,
    };
    if let Some(isa) = isa {
        model::kernel::select(isa).map_err(|e| anyhow::anyhow!("--kernel: {e}"))?;
    }
    if matches!(options.bf16, model::Bf16::Models(_)) {
        anyhow::ensure!(
            engine.kernel != config::Kernel::Off
                && model::kernel::isa() == model::kernel::Isa::Avx512
                && model::kernel::bf16_available(),
            "--bf16 needs the kernel's avx512 path on a CPU with AVX512-BF16 (here: --kernel {}, path {}, AVX512-BF16 {})",
            format!("{:?}", engine.kernel).to_lowercase(),
            model::kernel::isa().name(),
            if model::kernel::bf16_available() { "present" } else { "absent" }
        );
    }
    anyhow::ensure!(
        !options.column_buckets.is_empty(),
        "--column-buckets needs a size"
    );
    anyhow::ensure!(
        !options.frame_buckets.is_empty(),
        "--frame-buckets needs a size"
    );
    let mut models = Vec::new();
    for path in &config.models {
        for folder in model::discover(path)? {
            let t = Instant::now();
            let m = Model::load(&folder, &options)?;
            tracing::info!(model = %m.name, folder = %folder.display(), layout = ?m.layout, backend = ?options.backend,
                convolutions = %m.runtime.convolutions(), architecture = m.manifest.architecture.name(), ms = t.elapsed().as_millis() as u64, "model loaded");
            anyhow::ensure!(
                !models.iter().any(|o: &Arc<Model>| o.name == m.name),
                "two model folders are both named {:?} (the second is {})",
                m.name,
                folder.display()
            );
            models.push(Arc::new(m));
        }
    }
    if let model::Bf16::Models(names) = &options.bf16 {
        if let Some(missing) = names.iter().find(|n| !models.iter().any(|m| &m.name == *n)) {
            anyhow::bail!(
                "--bf16 names {missing:?}, which is not among the loaded models ({})",
                names_of(&models)
            );
        }
    }
    Ok(models)
}

/// `--bf16`'s values: `auto`, `none`, or model names.
fn bf16_choice(values: &[String]) -> anyhow::Result<model::Bf16> {
    match values {
        [v] if v == "auto" => Ok(model::Bf16::WhereMeasured),
        [v] if v == "none" => Ok(model::Bf16::Off),
        names => {
            anyhow::ensure!(
                names
                    .iter()
                    .all(|n| !n.is_empty() && n != "auto" && n != "none"),
                "--bf16 takes `auto`, `none`, or model names, not a mix ({})",
                names.join(",")
            );
            Ok(model::Bf16::Models(names.to_vec()))
        }
    }
}

/// What the server and `animate` both start from: the models the flags name, loaded,
/// the default among them (its index), and the engine running them.
pub fn start_engine(
    models: &ModelConfig,
    engine: &EngineConfig,
) -> anyhow::Result<(Engine, usize)> {
    let loaded = load_models(models, engine)?;
    let default = default_model_index(&loaded, models.default_model.as_deref())?;
    let options = engine_options(engine)?;
    let (workers, scheduling) = (options.workers, options.scheduling);
    let started = Engine::start(loaded, options)?;
    tracing::info!(workers, scheduling = ?scheduling, "inference threads started");
    Ok((started, default))
}

/// The models' names, for an error that says what there is.
fn names_of(models: &[Arc<Model>]) -> String {
    models
        .iter()
        .map(|m| m.name.as_str())
        .collect::<Vec<_>>()
        .join(", ")
}

/// Which model is the default: the named one, else "default", else the first.
pub fn default_model_index(models: &[Arc<Model>], name: Option<&str>) -> anyhow::Result<usize> {
    match name {
        Some(n) => models.iter().position(|m| m.name == n).with_context(|| {
            format!(
                "--default-model {n:?} is not among the loaded models ({})",
                names_of(models)
            )
        }),
        None => Ok(models.iter().position(|m| m.name == "default").unwrap_or(0)),
    }
}

/// The engine's options from its flags (each already checked by its value parser).
pub fn engine_options(e: &EngineConfig) -> anyhow::Result<EngineOptions> {
    let workers = if e.workers == 0 {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    } else {
        e.workers
    };
    Ok(EngineOptions {
        workers,
        policy: BatchPolicy {
            max_batch: e.max_batch,
            max_wait: Duration::from_micros(e.max_wait_us),
        },
        queue_capacity: e.queue_capacity,
        idle_spin: Duration::from_micros(e.idle_spin_us),
        scheduling: match e.inference_scheduling {
            InferenceScheduling::Inherit => Scheduling::Inherit,
            InferenceScheduling::Batch => Scheduling::Batch,
        },
    })
}

/// The session limits from their flags (each already checked by its value parser; what
/// is left is what one flag cannot check alone).
pub fn limits(l: &LimitsConfig) -> anyhow::Result<Limits> {
    if let Some(mark) = l.ready_max_sessions {
        anyhow::ensure!(
            mark <= l.max_sessions,
            "--ready-max-sessions must be between 1 and --max-sessions ({}), not {mark}",
            l.max_sessions
        );
    }
    Ok(Limits {
        max_sessions: l.max_sessions,
        ready_max_sessions: l.ready_max_sessions,
        max_chunk_bytes: l.max_chunk_bytes,
        config_timeout: l.config_timeout_secs,
        idle_timeout: l.idle_timeout_secs,
        send_timeout: l.send_timeout_secs,
        max_session: l.max_session_secs,
        resume_window: l.resume_window_secs,
    })
}

/// The connection limits from their flags (each already checked by its value parser).
pub fn connection_limits(c: &ConnectionConfig) -> ConnectionLimits {
    ConnectionLimits {
        max_connections: c.max_connections,
        idle_after: Some(c.idle_connection_secs).filter(|d| !d.is_zero()),
        handshake_timeout: c.handshake_timeout_secs,
        keepalive_interval: c.keepalive_interval_secs,
        keepalive_timeout: c.keepalive_timeout_secs,
        max_streams: c.max_streams_per_connection,
        http_send_buffer: (c.http_send_buffer_bytes > 0).then_some(c.http_send_buffer_bytes),
    }
}

/// The TLS configuration `--tls-cert`/`--tls-key` ask for, if they do.
pub fn tls(c: &ConnectionConfig) -> anyhow::Result<Option<Arc<Tls>>> {
    let (Some(cert), Some(key)) = (&c.tls_cert, &c.tls_key) else {
        return Ok(None);
    };
    let tls = Tls::load(TlsFiles {
        cert: cert.clone(),
        key: key.clone(),
        client_ca: c.tls_client_ca.clone(),
    })?;
    tracing::info!(
        cert = %cert.display(),
        client_certificates = tls.mutual(),
        "TLS on the gRPC, HTTP and A2F listeners"
    );
    Ok(Some(Arc::new(tls)))
}

/// A built server: models loaded, engine running, not yet listening.
pub struct Server {
    service: Arc<Service>,
    engine: Engine,
    /// The extra listener of the Audio2Face-3D endpoint, when one is bound.
    a2f: Option<TcpListener>,
    /// What the HTTP listener serves beyond the API.
    http: api::http::HttpOptions,
    /// `/metrics` on a listener of its own, when one is bound.
    metrics_listener: Option<TcpListener>,
    metrics: metrics_exporter_prometheus::PrometheusHandle,
    /// The connection cap and limits every listener's connections pass.
    gate: Gate,
    /// TLS for the gRPC, HTTP and A2F listeners, reloadable.
    tls: Option<Arc<Tls>>,
    /// From SIGTERM to the end of live sessions.
    shutdown_timeout: Duration,
    /// From SIGTERM to the listeners' close.
    drain_grace: Duration,
}

impl std::fmt::Debug for Server {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Server")
            .field("service", &self.service)
            .finish()
    }
}

impl Server {
    pub fn build(config: &ServeConfig) -> anyhow::Result<Self> {
        let metrics = crate::metrics::install();
        let (engine, default) = start_engine(&config.models, &config.engine)?;
        let limits = limits(&config.limits)?;
        crate::metrics::set_session_limits(limits.max_sessions, limits.ready_max_sessions);
        let resume_key = config
            .resume_key
            .as_deref()
            .map(|k| resume::ResumeKey::new(k.as_bytes()).map_err(anyhow::Error::msg))
            .transpose()?;
        let service = match &config.api_keys_file {
            Some(path) => {
                let text = std::fs::read_to_string(path)
                    .with_context(|| format!("--api-keys-file: cannot read {}", path.display()))?;
                let keys = auth::KeyRing::parse(&text, &path.display().to_string())
                    .map_err(|e| anyhow::anyhow!("--api-keys-file: {e}"))?;
                tracing::info!(keys = keys.len(), file = %path.display(), "API keys in force");
                Service::with_keys(engine.handle(), default, limits, keys, path.clone())
            }
            None => {
                tracing::warn!(
                    "no --api-keys-file: anyone who can reach this server may open sessions"
                );
                Service::new(engine.handle(), default, limits)
            }
        };
        let service = match resume_key {
            Some(key) => {
                tracing::info!("--resume-key set: drained sessions get a state snapshot");
                Service::with_resume_key(service, key)
            }
            None => service,
        };
        let service = match &config.replica_id {
            Some(name) => Service::with_replica(service, name.clone()),
            None => service,
        };
        Ok(Self {
            service,
            engine,
            a2f: None,
            http: api::http::HttpOptions {
                demo: !config.no_demo,
                metrics: config.metrics_addr.is_none(),
                allowed_origins: config.allowed_origins.clone(),
            },
            metrics_listener: None,
            metrics,
            gate: Gate::new(connection_limits(&config.connections)),
            tls: tls(&config.connections)?,
            shutdown_timeout: config.limits.shutdown_timeout_secs,
            drain_grace: config.limits.drain_grace_secs,
        })
    }

    pub fn service(&self) -> &Arc<Service> {
        &self.service
    }

    /// The TLS configuration, for reloading on SIGHUP.
    pub fn tls(&self) -> Option<&Arc<Tls>> {
        self.tls.as_ref()
    }

    /// Serve `/metrics` on `listener` (bound for `--metrics-addr`).
    pub fn with_metrics_listener(mut self, listener: TcpListener) -> Self {
        self.metrics_listener = Some(listener);
        self
    }

    /// Also serve the Audio2Face-3D endpoint (and health) on `listener`.
    pub fn with_a2f_listener(mut self, listener: TcpListener) -> Self {
        self.a2f = Some(listener);
        self
    }

    /// Serves until `shutdown` completes, then drains in order: readiness goes false and
    /// new sessions are refused (UNAVAILABLE) while the listeners stay open for the drain
    /// grace; live sessions go on until they end or the shutdown timeout ends them
    /// (reason draining, with a snapshot under `--resume-key`); then the engine stops.
    pub async fn run(
        mut self,
        grpc: TcpListener,
        http: TcpListener,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> anyhow::Result<()> {
        use facestream_proto::a2f::controller::a2f_controller_service_server::A2fControllerServiceServer;
        use facestream_proto::v1::face_animation_server::FaceAnimationServer;

        let tracker = TaskTracker::new();
        let service = Arc::clone(&self.service);
        let (health, health_service) = tonic_health::server::health_reporter();
        health
            .set_serving::<FaceAnimationServer<api::grpc::GrpcApi>>()
            .await;
        let reflection = tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(facestream_proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
            .build_v1()
            .context("building the reflection service")?;
        let reflection_alpha = tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(facestream_proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
            .build_v1alpha()
            .context("building the reflection service")?;
        let max_message = self.service.limits.max_message_bytes();
        let animation = FaceAnimationServer::new(api::grpc::GrpcApi::new(
            Arc::clone(&service),
            tracker.clone(),
        ))
        .max_decoding_message_size(max_message);
        let a2f = || {
            A2fControllerServiceServer::new(api::a2f::A2fApi::new(
                Arc::clone(&service),
                tracker.clone(),
            ))
            .max_decoding_message_size(max_message)
        };

        // Shutdown in three steps: readiness false and new sessions refused at once; the
        // listeners close after the drain grace; live sessions end at the shutdown
        // timeout, unless they have ended before.
        let drain = service.draining().clone();
        let close = tokio_util::sync::CancellationToken::new();
        let drain_trigger = {
            let service = Arc::clone(&service);
            let health = health.clone();
            let close = close.clone();
            let (grace, timeout) = (self.drain_grace, self.shutdown_timeout);
            async move {
                shutdown.await;
                tracing::info!(
                    grace_secs = grace.as_secs_f64(),
                    timeout_secs = timeout.as_secs_f64(),
                    "shutdown requested: not ready, refusing new sessions"
                );
                // First, so that the high-water watcher below sets nothing after this.
                service.stop_admitting();
                health
                    .set_not_serving::<FaceAnimationServer<api::grpc::GrpcApi>>()
                    .await;
                // The empty name is the whole server's health: what A2F-3D clients check.
                health
                    .set_service_status("", tonic_health::ServingStatus::NotServing)
                    .await;
                let ending = {
                    let service = Arc::clone(&service);
                    async move {
                        tokio::time::sleep(timeout).await;
                        tracing::info!("shutdown timeout: ending live sessions (draining)");
                        service.start_drain();
                    }
                };
                tokio::spawn(ending);
                tokio::time::sleep(grace).await;
                tracing::info!("drain grace over: listeners closed");
                close.cancel();
            }
        };
        tokio::spawn(drain_trigger);

        // With --ready-max-sessions, gRPC health follows the session count as /readyz
        // does (which asks at each request): NOT_SERVING at the mark, SERVING below it.
        if service.limits.ready_max_sessions.is_some() {
            let (service, health) = (Arc::clone(&service), health.clone());
            tokio::spawn(async move {
                let mut tick = tokio::time::interval(READINESS_POLL);
                let mut was = session::Readiness::Ready;
                loop {
                    tokio::select! {
                        _ = tick.tick() => {}
                        _ = service.stopping().cancelled() => break,
                    }
                    let now = service.readiness();
                    if now == was || service.stopping().is_cancelled() {
                        continue;
                    }
                    let status = if now == session::Readiness::Ready {
                        tonic_health::ServingStatus::Serving
                    } else {
                        tonic_health::ServingStatus::NotServing
                    };
                    tracing::info!(
                        readiness = now.name(),
                        sessions = service.sessions_open(),
                        "readiness changed"
                    );
                    health
                        .set_service_status("facestream.v1.FaceAnimation", status)
                        .await;
                    health.set_service_status("", status).await;
                    was = now;
                }
            });
        }

        // Parked sessions are dropped when their window ends, not at the next park or
        // take: what they hold (a resampler channel, the ring) goes back on time.
        let window = service.limits.resume_window;
        if !window.is_zero() {
            let (service, drain) = (Arc::clone(&service), drain.clone());
            tokio::spawn(async move {
                let mut tick = tokio::time::interval((window / 4).max(Duration::from_millis(250)));
                loop {
                    tokio::select! {
                        _ = tick.tick() => {
                            let kept = service.parked().purge();
                            ::metrics::gauge!(crate::metrics::PARKED_SESSIONS).set(kept as f64);
                        }
                        _ = drain.cancelled() => break,
                    }
                }
            });
        }

        let limits = self.gate.limits().clone();
        let grpc_builder = || {
            tonic::transport::Server::builder()
                .layer(api::conns::CountStreamsLayer)
                .layer(tower::util::MapRequestLayer::new(
                    api::grpc::watch_request_body,
                ))
                .http2_keepalive_interval(Some(limits.keepalive_interval))
                .http2_keepalive_timeout(Some(limits.keepalive_timeout))
                .max_concurrent_streams(Some(limits.max_streams))
        };
        let grpc_server = grpc_builder()
            .add_service(health_service.clone())
            .add_service(reflection)
            .add_service(reflection_alpha)
            .add_service(animation)
            .add_service(a2f())
            .serve_with_incoming_shutdown(
                self.gate
                    .accept(grpc, "grpc", self.tls.clone(), close.clone()),
                {
                    let close = close.clone();
                    async move { close.cancelled().await }
                },
            );
        let a2f_server = self.a2f.take().map(|listener| {
            grpc_builder()
                .add_service(health_service.clone())
                .add_service(a2f())
                .serve_with_incoming_shutdown(
                    self.gate
                        .accept(listener, "a2f", self.tls.clone(), close.clone()),
                    {
                        let close = close.clone();
                        async move { close.cancelled().await }
                    },
                )
        });
        let app = api::http::router(
            Arc::clone(&service),
            self.metrics.clone(),
            tracker.clone(),
            &self.http,
        );
        let metrics_server = self.metrics_listener.take().map(|l| {
            api::listen::serve_http(
                self.gate.accept(l, "metrics", None, close.clone()),
                api::http::metrics_router(self.metrics.clone()),
                &limits,
                close.clone(),
            )
        });
        let http_server = api::listen::serve_http(
            self.gate
                .accept(http, "http", self.tls.clone(), close.clone()),
            app,
            &limits,
            close.clone(),
        );
        let grace = ENDING_GRACE;
        let (g, h, a, _) = tokio::join!(
            bounded(grpc_server, drain.clone(), grace),
            bounded(http_server, drain.clone(), grace),
            async {
                match a2f_server {
                    Some(s) => bounded(s, drain.clone(), grace).await,
                    None => Some(Ok(())),
                }
            },
            async {
                if let Some(m) = metrics_server {
                    bounded(m, drain.clone(), grace).await;
                }
            },
        );
        // WebSocket sessions outlive their HTTP connection's task: they are awaited here,
        // as long as they may go on (until the drain ends them, and its grace after).
        tracker.close();
        if bounded(tracker.wait(), drain.clone(), grace)
            .await
            .is_none()
        {
            tracing::warn!(
                remaining = tracker.len(),
                "sessions still open after the shutdown timeout"
            );
        }
        self.engine.shutdown();
        match g {
            Some(r) => r.context("gRPC server")?,
            None => tracing::warn!("gRPC connections still open after the shutdown timeout"),
        }
        if h.is_none() {
            tracing::warn!("HTTP connections still open after the shutdown timeout");
        }
        match a {
            Some(r) => r.context("Audio2Face-3D server")?,
            None => tracing::warn!("A2F connections still open after the shutdown timeout"),
        }
        tracing::info!("stopped");
        Ok(())
    }
}

/// How long sessions ended by the drain get to send their last frames, snapshot and
/// `ended` before the server stops.
const ENDING_GRACE: Duration = Duration::from_secs(5);
// A WebSocket session's closing handshake is bounded below this grace, so a drained
// session's connection ends before the server stops waiting for it.
const _: () = assert!(api::ws::CLOSE_HANDSHAKE_TIMEOUT.as_millis() < ENDING_GRACE.as_millis());

// `--idle-spin-us`'s help (config, below the engine) names the quiet batches that open
// the watch.
const _: () = assert!(engine::policy::QUIET_BATCHES_BEFORE_WATCH == 16);

/// How often gRPC health looks at the session count under `--ready-max-sessions`: a
/// balancer's health checks come seconds apart.
const READINESS_POLL: Duration = Duration::from_millis(250);

/// Runs `fut` to completion, or until `grace` after live sessions were ended, whichever
/// is first.
async fn bounded<F: Future>(
    fut: F,
    drain: tokio_util::sync::CancellationToken,
    grace: Duration,
) -> Option<F::Output> {
    tokio::select! {
        r = fut => Some(r),
        _ = async { drain.cancelled().await; tokio::time::sleep(grace).await } => None,
    }
}

/// Binds both listeners and logs each address actually bound, one line per listener.
pub async fn bind(config: &ServeConfig) -> anyhow::Result<(TcpListener, TcpListener)> {
    let grpc = TcpListener::bind(config.grpc_addr)
        .await
        .with_context(|| format!("binding gRPC to {}", config.grpc_addr))?;
    let http = TcpListener::bind(config.http_addr)
        .await
        .with_context(|| format!("binding HTTP to {}", config.http_addr))?;
    tracing::info!("grpc listening on {}", grpc.local_addr()?);
    tracing::info!("http listening on {}", http.local_addr()?);
    Ok((grpc, http))
}

/// Binds the metrics listener when `--metrics-addr` asks for one.
pub async fn bind_metrics(config: &ServeConfig) -> anyhow::Result<Option<TcpListener>> {
    let Some(addr) = config.metrics_addr else {
        return Ok(None);
    };
    let l = TcpListener::bind(addr)
        .await
        .with_context(|| format!("binding /metrics to {addr}"))?;
    tracing::info!("metrics listening on {}", l.local_addr()?);
    Ok(Some(l))
}

/// Binds the Audio2Face-3D listener when `--a2f-addr` asks for one.
pub async fn bind_a2f(config: &ServeConfig) -> anyhow::Result<Option<TcpListener>> {
    let Some(addr) = config.a2f_addr else {
        return Ok(None);
    };
    let l = TcpListener::bind(addr)
        .await
        .with_context(|| format!("binding the Audio2Face-3D endpoint to {addr}"))?;
    tracing::info!("a2f listening on {}", l.local_addr()?);
    Ok(Some(l))
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_servers_debug_assertions_run_in_tests() {
        // Cargo.toml's [profile.test.package.facestream-server]: without it the
        // `debug_assert!`s in the session, the engine and the kernel would never run.
        const { assert!(cfg!(debug_assertions)) };
    }
}

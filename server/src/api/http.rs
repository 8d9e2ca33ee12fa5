//! The HTTP side: the WebSocket endpoint, health and readiness, the model list, the
//! Prometheus scrape, and the demo page.

use std::sync::Arc;

use axum::extract::{State, WebSocketUpgrade};
use axum::http::{header, HeaderMap, StatusCode, Uri};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use metrics_exporter_prometheus::PrometheusHandle;
use tokio_util::task::TaskTracker;

use super::{convert, ws};
use crate::error::Error;
use crate::session::{Readiness, Service};

#[derive(Clone)]
struct AppState {
    service: Arc<Service>,
    metrics: PrometheusHandle,
    tracker: TaskTracker,
    /// Origins a browser's WebSocket upgrade may come from; `None`: any.
    allowed_origins: Option<Arc<[String]>>,
}

/// What the HTTP listener serves beyond the API.
#[derive(Debug, Clone, Default)]
pub struct HttpOptions {
    /// The demo page at `/`.
    pub demo: bool,
    /// `/metrics` here (else on a listener of its own, [`metrics_router`]).
    pub metrics: bool,
    /// Origins a browser's WebSocket upgrade may come from (`Origin` header); `None`: any.
    /// Requests without an `Origin` (not from a browser) are not affected.
    pub allowed_origins: Option<Vec<String>>,
}

pub fn router(
    service: Arc<Service>,
    metrics: PrometheusHandle,
    tracker: TaskTracker,
    options: &HttpOptions,
) -> Router {
    let pages = if options.demo {
        super::demo::routes()
    } else {
        Router::new()
    };
    let mut app = pages
        .route("/v1/animate", get(animate))
        .route("/v1/models", get(models))
        .route("/healthz", get(|| async { "ok\n" }))
        .route("/readyz", get(readyz));
    if options.metrics {
        app = app.route("/metrics", get(scrape));
    }
    app.with_state(AppState {
        service,
        metrics,
        tracker,
        allowed_origins: options.allowed_origins.clone().map(Into::into),
    })
}

/// `/metrics` alone, for `--metrics-addr`.
pub fn metrics_router(metrics: PrometheusHandle) -> Router {
    Router::new().route(
        "/metrics",
        get(move || {
            let metrics = metrics.clone();
            async move {
                (
                    [(header::CONTENT_TYPE, "text/plain; version=0.0.4")],
                    crate::metrics::render(&metrics),
                )
            }
        }),
    )
}

impl IntoResponse for Error {
    fn into_response(self) -> Response {
        let body = serde_json::json!({
            "code": convert::code_name(self.kind),
            "reason": self.reason.name(),
            "message": self.message,
        });
        (convert::http_status(self.kind), Json(body)).into_response()
    }
}

/// The API key of a request: `Authorization: Bearer KEY`, else (for browsers, which
/// cannot set headers on a WebSocket) the `access_token` query parameter. Neither is
/// ever logged.
fn request_key(headers: &HeaderMap, uri: &Uri) -> Option<String> {
    if let Some(v) = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
    {
        return crate::auth::bearer(v).map(str::to_owned);
    }
    url::form_urlencoded::parse(uri.query()?.as_bytes())
        .find(|(k, _)| k == "access_token")
        .map(|(_, v)| v.into_owned())
}

async fn animate(
    State(s): State<AppState>,
    headers: HeaderMap,
    uri: Uri,
    upgrade: WebSocketUpgrade,
) -> Response {
    let key = request_key(&headers, &uri);
    if let (Some(allowed), Some(origin)) = (&s.allowed_origins, headers.get(header::ORIGIN)) {
        let origin = origin.to_str().unwrap_or("");
        if !allowed.iter().any(|a| a == origin) {
            return (
                StatusCode::FORBIDDEN,
                Json(serde_json::json!({
                    "code": "PERMISSION_DENIED",
                    "message": format!("WebSocket upgrades from origin {:?} are not allowed (--allowed-origins)", crate::error::truncate(origin)),
                })),
            )
                .into_response();
        }
    }
    // A server that is shutting down still upgrades: the session driver refuses the
    // session with UNAVAILABLE (close 4503), which a WebSocket client can read.
    let max = s.service.limits.max_message_bytes();
    let service = Arc::clone(&s.service);
    let tracker = s.tracker.clone();
    // Small socket buffers: the default 128 KiB read buffer per socket costs more than
    // all of a session's own state, and a 20 ms chunk is under 4 KiB (a larger message is
    // read in several reads; --max-chunk-bytes bounds it). bench/memory.py measures what
    // a session costs.
    upgrade
        .read_buffer_size(4 << 10)
        .write_buffer_size(4 << 10)
        .max_message_size(max)
        .max_frame_size(max)
        .on_upgrade(move |socket| tracker.track_future(ws::serve_socket(socket, service, max, key)))
}

async fn readyz(State(s): State<AppState>) -> Response {
    let readiness = s.service.readiness();
    let status = match readiness {
        Readiness::Ready => StatusCode::OK,
        _ => StatusCode::SERVICE_UNAVAILABLE,
    };
    (status, format!("{}\n", readiness.name())).into_response()
}

async fn models(State(s): State<AppState>, headers: HeaderMap, uri: Uri) -> Response {
    if let Err(e) = s
        .service
        .authenticate(request_key(&headers, &uri).as_deref())
    {
        ::metrics::counter!(crate::metrics::ERRORS_TOTAL, "kind" => e.kind.label()).increment(1);
        return e.into_response();
    }
    let models: Vec<serde_json::Value> = s
        .service
        .models()
        .iter()
        .map(|m| {
            let info = convert::model_info(m);
            serde_json::json!({
                "name": info.name, "architecture": info.architecture, "channels": info.channels,
                "split": info.split, "state_size": info.state_size,
                "look_ahead_ms": info.look_ahead_ms,
                "convolutions": m.runtime.convolutions(),
                "rigs": m.rigs().into_iter().filter_map(|r| {
                    let (channels, unmapped) = m.rig_channels(r)?;
                    Some(serde_json::json!({ "rig": r.name(), "channels": &*channels, "unmapped": unmapped }))
                }).collect::<Vec<_>>(),
                "training": m.manifest.training, "evaluation": m.manifest.evaluation,
            })
        })
        .collect();
    Json(serde_json::json!({ "models": models, "default_model": s.service.default_model().name }))
        .into_response()
}

async fn scrape(State(s): State<AppState>) -> Response {
    (
        [(header::CONTENT_TYPE, "text/plain; version=0.0.4")],
        crate::metrics::render(&s.metrics),
    )
        .into_response()
}

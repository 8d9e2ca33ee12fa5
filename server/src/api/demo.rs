//! The demo page at `GET /`: microphone in, a 3D head out, in any browser. Its files are
//! compiled into the binary (`server/demo/`; three.js vendored there with its licence by
//! `scripts/vendor-three`), so it needs no CDN and no build step at run time. The page
//! speaks the public WebSocket API, as a customer's page would. `--no-demo` leaves it out.

use axum::http::header;
use axum::response::IntoResponse;
use axum::routing::get;
use axum::Router;

const INDEX: &str = include_str!("../../demo/index.html");
const APP: &str = include_str!("../../demo/app.js");
const WORKLET: &str = include_str!("../../demo/capture-worklet.js");
const THREE: &str = include_str!("../../demo/vendor/three.min.js");
const THREE_LICENSE: &str = include_str!("../../demo/vendor/THREE-LICENSE");

fn file(body: &'static str, content_type: &'static str) -> impl IntoResponse {
    (
        [
            (header::CONTENT_TYPE, content_type),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        body,
    )
}

/// The page's routes, to merge into the HTTP router.
pub fn routes<S: Clone + Send + Sync + 'static>() -> Router<S> {
    Router::new()
        .route(
            "/",
            get(|| async { file(INDEX, "text/html; charset=utf-8") }),
        )
        .route(
            "/demo/app.js",
            get(|| async { file(APP, "text/javascript; charset=utf-8") }),
        )
        .route(
            "/demo/capture-worklet.js",
            get(|| async { file(WORKLET, "text/javascript; charset=utf-8") }),
        )
        .route(
            "/demo/vendor/three.min.js",
            get(|| async { file(THREE, "text/javascript; charset=utf-8") }),
        )
        .route(
            "/demo/vendor/THREE-LICENSE",
            get(|| async { file(THREE_LICENSE, "text/plain; charset=utf-8") }),
        )
}

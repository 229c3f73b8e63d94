//! `GET /`: the page to try the service. A newcomer presses "Try a sample" (a built-in
//! synthetic pair) or picks a t2b and a b2t image, chooses the method (`/v1/models` lists what
//! the server runs), an optional rig.json and the frames, and compares the GS frames with the
//! inputs (wipe) frame by frame with their scan times and the server's timings; the live mode
//! streams two local videos over the WebSocket API. The assets are embedded in the binary;
//! there is no build step and no third-party script.
//!
//! * `index.html`, `style.css`; `app.js`: the REST flow and the viewer; `live.js`: the live
//!   mode; `pb.js`: the protobuf messages it needs, by hand.
//! * `sample/{t2b,b2t}.png`: a 320×256 pair rendered by `drsc synth` (objects, fast pan) from
//!   scikit-image's `rocket.jpg` (NASA, public domain).

use super::AppState;
use axum::http::header;
use axum::response::IntoResponse;
use axum::routing::get;
use axum::Router;

const INDEX: &str = include_str!("web/index.html");
const APP_JS: &str = include_str!("web/app.js");
const LIVE_JS: &str = include_str!("web/live.js");
const PB_JS: &str = include_str!("web/pb.js");
const STYLE: &str = include_str!("web/style.css");
const SAMPLE_T2B: &[u8] = include_bytes!("web/sample/t2b.png");
const SAMPLE_B2T: &[u8] = include_bytes!("web/sample/b2t.png");

const JS: &str = "text/javascript; charset=utf-8";

pub fn routes() -> Router<AppState> {
    Router::new()
        .route(
            "/",
            get(|| async { asset("text/html; charset=utf-8", INDEX) }),
        )
        .route("/app.js", get(|| async { asset(JS, APP_JS) }))
        .route("/live.js", get(|| async { asset(JS, LIVE_JS) }))
        .route("/pb.js", get(|| async { asset(JS, PB_JS) }))
        .route(
            "/style.css",
            get(|| async { asset("text/css; charset=utf-8", STYLE) }),
        )
        .route("/sample/t2b.png", get(|| async { png(SAMPLE_T2B) }))
        .route("/sample/b2t.png", get(|| async { png(SAMPLE_B2T) }))
}

fn asset(content_type: &'static str, body: &'static str) -> impl IntoResponse {
    (
        [
            (header::CONTENT_TYPE, content_type),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        body,
    )
}

fn png(body: &'static [u8]) -> impl IntoResponse {
    (
        [
            (header::CONTENT_TYPE, "image/png"),
            (header::CACHE_CONTROL, "public, max-age=86400"),
        ],
        body,
    )
}

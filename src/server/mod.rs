//! The HTTP/WebSocket server: `app(state) -> Router` and [`serve`] with graceful shutdown.
//!
//! # Layout
//! * [`rest`]: `POST /v1/correct`, `GET /v1/models`; [`encode`]: response formats.
//! * [`ws`]: `GET /v1/stream`, live correction over protobuf messages ([`crate::proto`]).
//! * [`health`]: KServe v2 liveness/readiness. [`metrics`]: Prometheus text and the HTTP
//!   metrics middleware. [`web`]: the embedded web page. [`openapi`]: `GET /openapi.json`.
//! * [`admit`]: the one admission path of REST and WebSocket pairs (probe, size match, limits,
//!   schedule, pixel budget, decode, submit).
//! * [`options`]: the per-request `method` and `rig` options of REST and WebSocket.
//!   [`rig_sessions`]: the rig misalignment pooled over a REST client's `session`.
//! * [`auth`]: bearer tokens from `--api-keys-file` on `/v1/*`. [`body`]: draining unread
//!   request bodies so that early errors reach the client. [`tls`]: the rustls listener.
//! * [`error`]: [`ApiError`], the JSON error every route returns, and the middleware that turns
//!   errors produced outside the handlers (405, 413, 414, layer errors) into the same JSON.
//!
//! The server sees the engine only as [`Infer`]; it never touches `tch` types.

pub mod admit;
pub mod auth;
pub mod body;
pub mod cors;
pub mod encode;
pub mod error;
pub mod health;
pub mod metrics;
pub mod openapi;
pub mod options;
pub mod rest;
pub mod rig_sessions;
pub mod sync_probe;
pub mod tls;
pub mod web;
pub mod ws;

pub use error::ApiError;

use crate::engine::Infer;
use axum::extract::DefaultBodyLimit;
use axum::http::{HeaderName, Request};
use axum::Router;
use std::future::Future;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::Duration;
use tokio::sync::{watch, Notify};
use tower::ServiceBuilder;
use tower_http::request_id::{
    MakeRequestId, PropagateRequestIdLayer, RequestId, SetRequestIdLayer,
};
use tower_http::trace::{DefaultOnResponse, TraceLayer};
use tower_http::LatencyUnit;

/// Request limits (`--max-body-mb`, `--max-pixels`, `--max-frames`).
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    pub max_body_bytes: usize,
    /// Pixels per input image (W·H).
    pub max_pixels: usize,
    /// Output frames per pair.
    pub max_frames: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_body_bytes: 64 << 20,
            max_pixels: 4096 * 4096,
            max_frames: 64,
        }
    }
}

/// WebSocket session settings.
#[derive(Debug, Clone, Copy)]
pub struct WsConfig {
    /// Credits granted when the client asks for 0.
    pub default_window: u32,
    /// Largest window a client may ask for.
    pub max_window: u32,
    /// Server pings this often.
    pub ping_interval: Duration,
    /// A session with no message from the client for this long and nothing in flight closes.
    pub idle_timeout: Duration,
    /// Open sessions server-wide (`--max-ws-sessions`); an upgrade beyond it gets 503.
    pub max_sessions: usize,
    /// Bytes one session may hold in flight (`--ws-max-session-mb`): encoded pairs received
    /// and not yet answered plus encoded frames not yet sent. A pair beyond it is refused
    /// (`overloaded`), and finished pairs wait (under the pixel budget) until the client reads.
    pub max_session_bytes: usize,
}

impl Default for WsConfig {
    fn default() -> Self {
        Self {
            default_window: 4,
            max_window: 32,
            ping_interval: Duration::from_secs(15),
            idle_timeout: Duration::from_secs(60),
            max_sessions: 64,
            max_session_bytes: 256 << 20,
        }
    }
}

/// Server settings.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    pub limits: Limits,
    /// Deadline of one request (`--request-timeout`): 504 after it.
    pub request_timeout: Duration,
    /// Bound on finishing in-flight work at shutdown (`--drain-timeout`).
    pub drain_timeout: Duration,
    /// Concurrent `POST /v1/correct` requests being handled (uploads included); more get 429.
    pub max_concurrent_requests: usize,
    /// Server-wide budget of pixels held by admitted pairs (`--max-inflight-pixels`): from
    /// admission (before decoding) until the response is encoded, a pair of W×H with N frames
    /// holds W·H·(2 + N). A pair beyond the budget gets 429 (413 if it exceeds the whole budget).
    pub max_inflight_pixels: usize,
    pub ws: WsConfig,
    /// The rig calibration applied to every b2t image unless a request gives its own or
    /// `rig=none` (`--rig`).
    pub rig: Option<Arc<crate::rig::Rig>>,
    /// Origins whose pages may call the API from a browser (`--cors-origin`); `None`: only
    /// the server's own.
    pub cors: Option<cors::CorsOrigins>,
}

/// The default `--max-inflight-pixels`: one request at the default limits (4096², 64 frames)
/// plus some; see README "Bounded memory" for the bytes per budget pixel.
pub const DEFAULT_MAX_INFLIGHT_PIXELS: usize = 4096 * 4096 * 72;

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            limits: Limits::default(),
            request_timeout: Duration::from_secs(30),
            drain_timeout: Duration::from_secs(30),
            max_concurrent_requests: 256,
            max_inflight_pixels: DEFAULT_MAX_INFLIGHT_PIXELS,
            ws: WsConfig::default(),
            rig: None,
            cors: None,
        }
    }
}

/// Shared state of every handler. Cheap to clone.
#[derive(Clone)]
pub struct AppState {
    pub engine: Arc<dyn Infer>,
    pub cfg: Arc<ServerConfig>,
    pub metrics: metrics::Metrics,
    /// True once shutdown began: readiness fails, WebSocket sessions wind down.
    shutting_down: Arc<AtomicBool>,
    shutdown_tx: Arc<watch::Sender<bool>>,
    shutdown_at: Arc<OnceLock<std::time::Instant>>,
    /// Open WebSocket sessions; `serve` waits for them at shutdown.
    sessions: Arc<Sessions>,
    /// Pixels held by admitted pairs ([`ServerConfig::max_inflight_pixels`]).
    pub budget: Arc<admit::PixelBudget>,
    /// Accepted bearer tokens; `None`: `/v1/*` is open.
    pub keys: Option<Arc<auth::ApiKeys>>,
    /// The rig's misalignment pooled per REST `session` ([`rig_sessions`]).
    pub rig_sessions: Arc<rig_sessions::RigSessions>,
}

/// Counts open WebSocket sessions (each holds a [`SessionGuard`]).
#[derive(Debug, Default)]
pub struct Sessions {
    open: AtomicUsize,
    closed: Notify,
}

/// Held by a session while it runs.
#[derive(Debug)]
pub struct SessionGuard(Arc<Sessions>);

impl Drop for SessionGuard {
    fn drop(&mut self) {
        self.0.open.fetch_sub(1, Ordering::SeqCst);
        self.0.closed.notify_waiters();
    }
}

impl Sessions {
    /// Open sessions now.
    pub fn open(&self) -> usize {
        self.open.load(Ordering::SeqCst)
    }

    async fn all_closed(&self) {
        loop {
            let n = self.closed.notified();
            if self.open() == 0 {
                return;
            }
            n.await;
        }
    }
}

impl AppState {
    /// State over an engine; `metrics` should hold the engine's metrics registry.
    pub fn new(engine: Arc<dyn Infer>, cfg: ServerConfig, metrics: metrics::Metrics) -> Self {
        let (shutdown_tx, _) = watch::channel(false);
        let budget = Arc::new(admit::PixelBudget::new(cfg.max_inflight_pixels));
        Self {
            engine,
            budget,
            keys: None,
            cfg: Arc::new(cfg),
            metrics,
            shutting_down: Arc::new(AtomicBool::new(false)),
            shutdown_tx: Arc::new(shutdown_tx),
            shutdown_at: Arc::default(),
            sessions: Arc::default(),
            rig_sessions: Arc::default(),
        }
    }

    pub fn is_shutting_down(&self) -> bool {
        self.shutting_down.load(Ordering::SeqCst)
    }

    /// A receiver that changes to `true` when shutdown begins.
    pub fn shutdown_signal(&self) -> watch::Receiver<bool> {
        self.shutdown_tx.subscribe()
    }

    /// Starts shutting down: readiness fails, no new engine work, sessions are told.
    pub fn begin_shutdown(&self) {
        if !self.shutting_down.swap(true, Ordering::SeqCst) {
            let _ = self.shutdown_at.set(std::time::Instant::now());
            self.engine.close();
            let _ = self.shutdown_tx.send(true);
        }
    }

    /// Requires a bearer token from `keys` on `/v1/*`.
    pub fn with_api_keys(mut self, keys: Arc<auth::ApiKeys>) -> Self {
        self.keys = Some(keys);
        self
    }

    /// A guard that keeps [`serve`] waiting while a session is open; `None` when
    /// [`WsConfig::max_sessions`] are open already.
    pub fn session_guard(&self) -> Option<SessionGuard> {
        let max = self.cfg.ws.max_sessions;
        self.sessions
            .open
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| {
                (n < max).then_some(n + 1)
            })
            .ok()?;
        Some(SessionGuard(Arc::clone(&self.sessions)))
    }

    /// Open WebSocket sessions.
    pub fn open_sessions(&self) -> usize {
        self.sessions.open()
    }
}

/// `x-request-id`: taken from the client if present, else `drsc-<n>`.
#[derive(Clone, Default)]
struct Counter(Arc<AtomicU64>);

impl MakeRequestId for Counter {
    fn make_request_id<B>(&mut self, _: &Request<B>) -> Option<RequestId> {
        let n = self.0.fetch_add(1, Ordering::Relaxed);
        format!("drsc-{n}").parse().ok().map(RequestId::new)
    }
}

/// The whole application: every route, with request ids, tracing and HTTP metrics.
pub fn app(state: AppState) -> Router {
    let request_id = HeaderName::from_static("x-request-id");
    let body_limit = state.cfg.limits.max_body_bytes;
    // `/v1/*`: tokens checked before any work; unread bodies drained (outermost) so that every
    // early answer, 401 included, reaches a client that is still uploading.
    let v1 = Router::new()
        .merge(rest::routes(&state))
        .merge(ws::routes())
        .route_layer(axum::middleware::from_fn_with_state(
            state.clone(),
            auth::require_token,
        ))
        .route_layer(axum::middleware::from_fn_with_state(
            state.clone(),
            body::drain_unread,
        ));
    let routes = Router::new()
        .merge(v1)
        .merge(health::routes())
        .merge(metrics::routes())
        .merge(openapi::routes())
        .merge(web::routes())
        .fallback(|| async {
            ApiError::new(
                axum::http::StatusCode::NOT_FOUND,
                "not_found",
                "no such route",
            )
        })
        .layer(DefaultBodyLimit::max(body_limit))
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            metrics::track_http,
        ))
        .with_state(state.clone());
    // The routes as one service under the JSON errors: a layer on the routes themselves runs
    // inside each method router, before it adds the `Allow` header of its 405. (The HTTP
    // metrics stay inside, where the matched route is known.)
    let cors = state.cfg.cors.as_ref().map(cors::layer);
    Router::new()
        .fallback_service(routes)
        .layer(axum::middleware::from_fn(error::json_errors))
        // Outside the routes: preflights are answered before the token check, and every
        // answer, errors included, carries the headers.
        .layer(tower::util::option_layer(cors))
        .layer(
            ServiceBuilder::new()
                .layer(SetRequestIdLayer::new(request_id.clone(), Counter::default()))
                .layer(TraceLayer::new_for_http().make_span_with(|req: &Request<axum::body::Body>| {
                    let id = req
                        .headers()
                        .get("x-request-id")
                        .and_then(|v| v.to_str().ok())
                        .unwrap_or("-");
                    tracing::info_span!("request", id = %id, method = %req.method(), uri = %req.uri())
                })
                .on_response(DefaultOnResponse::new().level(tracing::Level::INFO).latency_unit(LatencyUnit::Micros)))
                .layer(PropagateRequestIdLayer::new(request_id)),
        )
        .with_state(state)
}

/// Turns off Nagle's algorithm on an accepted connection: a response's or a WebSocket
/// frame's last segment leaves at once instead of waiting for the previous one's
/// acknowledgement (live correction is latency-bound; the segments are large anyway).
pub fn no_delay(stream: &mut tokio::net::TcpStream) {
    if let Err(e) = stream.set_nodelay(true) {
        tracing::debug!(error = %e, "cannot set TCP_NODELAY");
    }
}

/// [`serve`] on a plain TCP listener, with [`no_delay`] on every connection.
///
/// # Errors
/// I/O errors of the listener.
pub async fn serve_tcp(
    listener: tokio::net::TcpListener,
    state: AppState,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    use axum::serve::ListenerExt;
    serve(listener.tap_io(no_delay), state, shutdown).await
}

/// Serves `state` on `listener` until `shutdown` completes, then shuts down gracefully: stops
/// accepting, fails readiness, lets in-flight requests and WebSocket sessions finish (sessions
/// close with 1001), drains the engine — all within `drain_timeout`.
///
/// # Errors
/// I/O errors of the listener.
pub async fn serve<L>(
    listener: L,
    state: AppState,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()>
where
    L: axum::serve::Listener,
    L::Addr: std::fmt::Debug,
{
    let drain = state.cfg.drain_timeout;
    let mut signal = state.shutdown_signal();
    let st = state.clone();
    let app = app(state.clone());
    let trigger = async move {
        tokio::select! {
            _ = shutdown => {}
            _ = signal.wait_for(|v| *v) => {}
        }
        tracing::info!("shutdown: no new connections; draining in-flight work");
        st.begin_shutdown();
    };
    let server = axum::serve(listener, app).with_graceful_shutdown(trigger);
    let mut started = state.shutdown_signal();
    let deadline = async move {
        let _ = started.wait_for(|v| *v).await;
        tokio::time::sleep(drain).await;
    };
    tokio::select! {
        r = server => r?,
        _ = deadline => tracing::warn!("drain timeout: closing with HTTP work still in flight"),
    }
    let t0 = state
        .shutdown_at
        .get()
        .copied()
        .unwrap_or_else(std::time::Instant::now);
    // WebSocket connections are upgraded out of axum's connection tracking: wait for them.
    let left = drain.saturating_sub(t0.elapsed());
    if tokio::time::timeout(left, state.sessions.all_closed())
        .await
        .is_err()
    {
        tracing::warn!(
            open = state.open_sessions(),
            "drain timeout: WebSocket sessions still open"
        );
    }
    let engine = Arc::clone(&state.engine);
    let left = drain.saturating_sub(t0.elapsed());
    let drained = tokio::task::spawn_blocking(move || engine.drain(left))
        .await
        .unwrap_or(false);
    tracing::info!(drained, "shutdown complete");
    Ok(())
}

#[cfg(test)]
mod tests {
    /// Accepted connections leave Nagle's algorithm off (sockets start with it on).
    #[tokio::test]
    async fn accepted_connections_send_without_delay() {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let client = tokio::net::TcpStream::connect(addr).await.unwrap();
        let (mut server, _) = listener.accept().await.unwrap();
        assert!(!server.nodelay().unwrap());
        super::no_delay(&mut server);
        assert!(server.nodelay().unwrap());
        drop(client);
    }
}

//! `drsc serve`: flags → engine and server configs, then [`crate::server::serve`] until SIGINT
//! or SIGTERM.

use super::model_args::ModelArgs;
use super::values::{MethodArg, PresetArg};
use crate::engine::{Engine, EngineConfig, Factory, Hooks};
use crate::infer::{CorrectorSpec, Method, WeightsSource};
use crate::server::{self, metrics::Metrics, AppState, Limits, ServerConfig, WsConfig};
use crate::{Error, Result};
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// Address to listen on.
    #[arg(long, env = "DRSC_LISTEN", default_value = "127.0.0.1:8080")]
    pub listen: SocketAddr,
    #[command(flatten)]
    pub model: ModelArgs,
    /// `auto` (default): the network for `--model`/`--demo-weights`; without them the embedded
    /// default model unless its recorded evaluation scored it below the training-free geometric
    /// corrector, which then serves; `network`: the network (`--model`, else the embedded
    /// model); `geometric`: always the geometric corrector.
    #[arg(long, value_enum, env = "DRSC_METHOD", default_value = "auto")]
    pub method: MethodArg,
    /// Serve only the `--method` corrector. By default the server also runs the alternative a
    /// request may ask for with `method`: the geometric corrector beside a learned model, and
    /// the learned model (`--model`, else the embedded one) beside the geometric corrector.
    #[arg(long, env = "DRSC_SINGLE_METHOD")]
    pub single_method: bool,
    /// Rig calibration (`drsc calibrate`'s rig.json) applied to every b2t image, unless a
    /// request gives its own (`rig`) or `rig=none`.
    #[arg(long, env = "DRSC_RIG")]
    pub rig: Option<std::path::PathBuf>,
    /// Serve UNTRAINED deterministic weights of this preset instead of a model file: only to
    /// try the API and measure speed (the frames are not corrected images).
    #[arg(long, value_enum, env = "DRSC_DEMO_WEIGHTS", conflicts_with = "model")]
    pub demo_weights: Option<PresetArg>,
    /// Model workers (each a dedicated thread with its own model replica).
    #[arg(long, env = "DRSC_WORKERS", default_value_t = 1)]
    pub workers: usize,
    /// Queued requests beyond which new ones are refused at once (429).
    #[arg(long, env = "DRSC_QUEUE_CAPACITY", default_value_t = 64)]
    pub queue_capacity: usize,
    /// Network calls per forward batch (calls of same-size requests are batched together).
    #[arg(long, env = "DRSC_MAX_BATCH", default_value_t = 4)]
    pub max_batch: usize,
    /// How long the oldest queued request may wait for a fuller batch, ms.
    #[arg(long, env = "DRSC_BATCH_DELAY_MS", default_value_t = 2.0)]
    pub batch_delay_ms: f64,
    /// Deadline of one request, seconds (504 after it).
    #[arg(long, env = "DRSC_REQUEST_TIMEOUT", default_value_t = 30.0)]
    pub request_timeout: f64,
    /// On SIGTERM/SIGINT, time allowed to finish in-flight work, seconds.
    #[arg(long, env = "DRSC_DRAIN_TIMEOUT", default_value_t = 30.0)]
    pub drain_timeout: f64,
    /// Largest request body (a multipart upload or a WebSocket message), MiB.
    #[arg(long, env = "DRSC_MAX_BODY_MB", default_value_t = 64)]
    pub max_body_mb: usize,
    /// Largest input image, pixels (W·H).
    #[arg(long, env = "DRSC_MAX_PIXELS", default_value_t = 4096 * 4096)]
    pub max_pixels: usize,
    /// Most GS frames per pair.
    #[arg(long, env = "DRSC_MAX_FRAMES", default_value_t = 64)]
    pub max_frames: usize,
    /// Concurrent POST /v1/correct requests in progress (uploads included); more get 429.
    #[arg(long, env = "DRSC_MAX_CONCURRENT_REQUESTS", default_value_t = 256)]
    pub max_concurrent_requests: usize,
    /// WebSocket: pairs in flight granted by default (clients may ask up to --ws-max-window).
    #[arg(long, env = "DRSC_WS_WINDOW", default_value_t = 4)]
    pub ws_window: u32,
    #[arg(long, env = "DRSC_WS_MAX_WINDOW", default_value_t = 32)]
    pub ws_max_window: u32,
    /// WebSocket: close sessions silent this long with nothing in flight, seconds.
    #[arg(long, env = "DRSC_WS_IDLE_TIMEOUT", default_value_t = 60.0)]
    pub ws_idle_timeout: f64,
    /// WebSocket: server ping interval, seconds.
    #[arg(long, env = "DRSC_WS_PING_INTERVAL", default_value_t = 15.0)]
    pub ws_ping_interval: f64,
    /// WebSocket sessions open at once, server-wide; an upgrade beyond it gets 503.
    #[arg(long, env = "DRSC_MAX_WS_SESSIONS", default_value_t = 64)]
    pub max_ws_sessions: usize,
    /// WebSocket: bytes one session may hold in flight (pairs not yet answered plus frames
    /// not yet sent), MiB.
    #[arg(long, env = "DRSC_WS_MAX_SESSION_MB", default_value_t = 256)]
    pub ws_max_session_mb: usize,
    /// Pixels held by all admitted pairs together (a W×H pair with N frames holds
    /// W·H·(2+N) from admission until its answer is encoded); beyond it 429.
    #[arg(long, env = "DRSC_MAX_INFLIGHT_PIXELS", default_value_t = server::DEFAULT_MAX_INFLIGHT_PIXELS)]
    pub max_inflight_pixels: usize,
    /// File of API tokens, one per line: `/v1/*` then requires `Authorization: Bearer TOKEN`
    /// (or `?token=`). Reloaded on SIGHUP and when the file changes.
    #[arg(long, env = "DRSC_API_KEYS_FILE")]
    pub api_keys_file: Option<std::path::PathBuf>,
    /// Web origins besides the server's own whose pages may call the API from a browser
    /// (CORS), e.g. `https://dash.example.com:8443`; repeat, or comma-separate; `*` for any.
    /// Default: none.
    #[arg(long = "cors-origin", env = "DRSC_CORS_ORIGINS", value_name = "ORIGIN")]
    pub cors_origins: Vec<String>,
    /// Serve HTTPS/WSS with this PEM certificate chain (needs --tls-key).
    #[arg(long, env = "DRSC_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<std::path::PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, env = "DRSC_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<std::path::PathBuf>,
}

fn secs(name: &str, v: f64) -> Result<Duration> {
    Duration::try_from_secs_f64(v)
        .ok()
        .filter(|d| !d.is_zero())
        .ok_or_else(|| Error::InvalidArgument(format!("--{name} must be > 0 seconds, got {v}")))
}

impl ServeArgs {
    /// The validated engine and server settings.
    pub fn configs(&self) -> Result<(EngineConfig, ServerConfig)> {
        if self.workers == 0 || self.queue_capacity == 0 || self.max_batch == 0 {
            return Err(Error::InvalidArgument(
                "--workers, --queue-capacity and --max-batch must be at least 1".into(),
            ));
        }
        if self.model.threads == Some(0) {
            return Err(Error::InvalidArgument(
                "--threads must be at least 1".into(),
            ));
        }
        let batch_delay = Duration::try_from_secs_f64(self.batch_delay_ms / 1e3).map_err(|_| {
            Error::InvalidArgument(format!(
                "--batch-delay-ms must be ≥ 0, got {}",
                self.batch_delay_ms
            ))
        })?;
        let engine = EngineConfig {
            workers: self.workers,
            threads: self.model.threads,
            queue_capacity: self.queue_capacity,
            max_batch: self.max_batch,
            batch_delay,
            ..EngineConfig::default()
        };
        let server = ServerConfig {
            limits: Limits {
                max_body_bytes: self.max_body_mb.saturating_mul(1 << 20),
                max_pixels: self.max_pixels,
                max_frames: self.max_frames,
            },
            request_timeout: secs("request-timeout", self.request_timeout)?,
            drain_timeout: secs("drain-timeout", self.drain_timeout)?,
            max_concurrent_requests: self.max_concurrent_requests,
            max_inflight_pixels: self.max_inflight_pixels,
            ws: WsConfig {
                default_window: self.ws_window.max(1),
                max_window: self.ws_max_window.max(self.ws_window).max(1),
                ping_interval: secs("ws-ping-interval", self.ws_ping_interval)?,
                idle_timeout: secs("ws-idle-timeout", self.ws_idle_timeout)?,
                max_sessions: self.max_ws_sessions,
                max_session_bytes: self.ws_max_session_mb.saturating_mul(1 << 20),
            },
            rig: self
                .rig
                .as_deref()
                .map(crate::rig::Rig::load)
                .transpose()?
                .map(Arc::new),
            cors: server::cors::parse_origins(&self.cors_origins)?,
        };
        Ok((engine, server))
    }

    /// The corrector every worker builds.
    pub fn spec(&self) -> CorrectorSpec {
        let mut spec = self.model.spec(self.method);
        if let Some(p) = self.demo_weights {
            spec.weights = WeightsSource::Demo(p.into());
        }
        spec.max_batch = self.max_batch;
        spec
    }

    /// Builds one replica; the factory every worker calls.
    pub fn factory(&self) -> Factory {
        let spec = self.spec();
        Arc::new(move |worker| spec.build(worker))
    }

    /// The primary factory, then one per alternative corrector (none with `--single-method`).
    pub fn factories(&self) -> Vec<Factory> {
        let mut out = vec![self.factory()];
        if !self.single_method {
            for spec in self.spec().alternatives() {
                out.push(Arc::new(move |worker| spec.build(worker)));
            }
        }
        out
    }

    /// `--method` with `auto` resolved.
    pub fn resolved_method(&self) -> Method {
        self.spec().resolved_method()
    }
}

pub fn run(a: ServeArgs) -> Result<()> {
    crate::alloc::keep_freed_memory();
    let (engine_cfg, server_cfg) = a.configs()?;
    let keys = a
        .api_keys_file
        .as_ref()
        .map(server::auth::ApiKeys::load)
        .transpose()?
        .map(Arc::new);
    let tls = match (&a.tls_cert, &a.tls_key) {
        (Some(c), Some(k)) => Some(server::tls::acceptor(c, k)?),
        _ => None,
    };
    let factories = a.factories();
    // Fail fast, with the loader's message, before binding anything (no model, bad file). An
    // alternative that cannot load is left out with a warning: the primary still serves.
    drop(factories[0](0)?);
    let factories: Vec<Factory> = factories
        .into_iter()
        .enumerate()
        .filter(|(i, f)| {
            *i == 0
                || f(0)
                    .map_err(
                        |e| tracing::warn!(error = %e, "an alternative corrector is not offered"),
                    )
                    .is_ok()
        })
        .map(|(_, f)| f)
        .collect();
    if let Some(note) = a.spec().auto_note() {
        tracing::warn!("{note}");
    }
    if a.demo_weights.is_some() {
        tracing::warn!("serving UNTRAINED demo weights: output frames are not real corrections");
    }
    let metrics = Metrics::new().map_err(|e| Error::Internal(e.to_string()))?;
    let engine = Engine::start_with(
        engine_cfg,
        factories,
        Hooks::default(),
        metrics.engine.clone(),
    )
    .map_err(|e| Error::io("worker threads", e))?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| Error::io("tokio runtime", e))?;
    let mut state = AppState::new(engine.clone(), server_cfg, metrics);
    if let Some(keys) = keys {
        tracing::info!(file = %keys.path().display(), tokens = keys.len(), "/v1 requires an API token");
        let _rt = rt.enter();
        keys.watch();
        state = state.with_api_keys(keys);
    }
    let listen = a.listen;
    let workers = a.workers;
    let served = rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind(listen)
            .await
            .map_err(|e| Error::io(listen.to_string(), e))?;
        let scheme = if tls.is_some() { "https" } else { "http" };
        tracing::info!(
            addr = %listen,
            workers,
            "listening on {scheme}://{listen} (web page at /, readiness at /v2/health/ready)"
        );
        match tls {
            Some(acceptor) => {
                let listener = server::tls::TlsListener::new(listener, acceptor)
                    .map_err(|e| Error::io(listen.to_string(), e))?;
                server::serve(listener, state, shutdown_signal()).await
            }
            None => server::serve_tcp(listener, state, shutdown_signal()).await,
        }
        .map_err(|e| Error::io(listen.to_string(), e))
    });
    // Encodes and decodes still running on blocking threads are abandoned.
    rt.shutdown_timeout(Duration::from_secs(1));
    stop_workers(&engine);
    served
}

/// How long shutdown waits for a worker to reach its next unit boundary (one network call or
/// one geometric frame) after the drain deadline.
const JOIN_GRACE: Duration = Duration::from_secs(20);

/// Joins the workers (they stop at their next unit boundary once the drain deadline has
/// passed), so that the process never tears libtorch down under a running worker: returning
/// from `main` runs libtorch's static destructors, which crash a thread still inside an op.
/// A worker stuck beyond [`JOIN_GRACE`] leaves through `_exit`, which skips them.
fn stop_workers(engine: &Engine) {
    if engine.join(JOIN_GRACE) {
        tracing::info!("workers stopped");
        return;
    }
    tracing::error!(
        grace_s = JOIN_GRACE.as_secs(),
        "a worker did not stop in time; exiting without running library destructors"
    );
    use std::io::Write;
    let _ = std::io::stderr().flush();
    let _ = std::io::stdout().flush();
    // SAFETY: `_exit` ends the process at once; nothing runs after it, so no Rust invariant
    // can be observed broken.
    unsafe { libc::_exit(super::EXIT_INTERNAL) }
}

/// SIGINT (Ctrl-C) or SIGTERM.
async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => tracing::info!("SIGINT received"),
        _ = term => tracing::info!("SIGTERM received"),
    }
}

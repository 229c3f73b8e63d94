//! `GET /metrics` (Prometheus text format) and the middleware that counts HTTP requests.
//!
//! Metric names are part of the deployment contract: `drsc_http_requests_total{route,status}`,
//! `drsc_http_request_duration_seconds{route,status}`, `drsc_ready`, plus the engine's
//! ([`crate::engine::EngineMetrics`]).

use super::AppState;
use crate::engine::EngineMetrics;
use axum::extract::{MatchedPath, Request, State};
use axum::http::{header, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use prometheus::{Encoder, HistogramOpts, HistogramVec, IntCounterVec, IntGauge, Opts, Registry};
use std::time::Instant;

/// Every metric of the server, and the registry that exports them.
#[derive(Clone)]
pub struct Metrics {
    pub registry: Registry,
    pub engine: EngineMetrics,
    pub http_requests: IntCounterVec,
    pub http_duration: HistogramVec,
    pub ready: IntGauge,
}

impl Metrics {
    /// A fresh registry with the engine's and the server's metrics.
    ///
    /// # Errors
    /// Only if a name were registered twice (a programming error).
    pub fn new() -> prometheus::Result<Self> {
        let registry = Registry::new();
        let engine = EngineMetrics::register(&registry)?;
        let http_requests = IntCounterVec::new(
            Opts::new(
                "drsc_http_requests_total",
                "HTTP requests by route and status",
            ),
            &["route", "status"],
        )?;
        let http_duration = HistogramVec::new(
            HistogramOpts::new(
                "drsc_http_request_duration_seconds",
                "HTTP request latency by route and status",
            )
            .buckets(vec![
                0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0,
                60.0,
            ]),
            &["route", "status"],
        )?;
        let ready = IntGauge::new("drsc_ready", "1 when every worker is ready to serve")?;
        registry.register(Box::new(http_requests.clone()))?;
        registry.register(Box::new(http_duration.clone()))?;
        registry.register(Box::new(ready.clone()))?;
        Ok(Self {
            registry,
            engine,
            http_requests,
            http_duration,
            ready,
        })
    }

    /// The Prometheus text exposition of every metric.
    pub fn render(&self) -> String {
        let mut buf = Vec::new();
        let enc = prometheus::TextEncoder::new();
        if let Err(e) = enc.encode(&self.registry.gather(), &mut buf) {
            tracing::error!(error = %e, "encoding metrics");
        }
        String::from_utf8(buf).unwrap_or_default()
    }
}

pub fn routes() -> Router<AppState> {
    Router::new().route("/metrics", get(metrics))
}

/// Prometheus metrics.
#[utoipa::path(get, path = "/metrics", tag = "operations",
    responses((status = 200, description = "Prometheus text format", content_type = "text/plain")))]
pub async fn metrics(State(state): State<AppState>) -> Response {
    let h = state.engine.health();
    state
        .metrics
        .ready
        .set(i64::from(h.ready && !state.is_shutting_down()));
    (
        StatusCode::OK,
        [(header::CONTENT_TYPE, prometheus::TEXT_FORMAT)],
        state.metrics.render(),
    )
        .into_response()
}

/// Counts every request by matched route and status, with its latency.
pub async fn track_http(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| "unmatched".to_string(), |p| p.as_str().to_string());
    let t = Instant::now();
    let resp = next.run(req).await;
    let status = resp.status().as_u16().to_string();
    let labels = [route.as_str(), status.as_str()];
    state.metrics.http_requests.with_label_values(&labels).inc();
    state
        .metrics
        .http_duration
        .with_label_values(&labels)
        .observe(t.elapsed().as_secs_f64());
    resp
}

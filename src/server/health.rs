//! Health in the KServe v2 style: `GET /v2/health/live`, `GET /v2/health/ready`.

use super::{ApiError, AppState};
use axum::extract::State;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use serde::Serialize;

pub fn routes() -> Router<AppState> {
    Router::new()
        .route("/v2/health/live", get(live))
        .route("/v2/health/ready", get(ready))
}

/// Liveness / readiness answer.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct HealthBody {
    pub live: bool,
    pub ready: bool,
    pub workers: usize,
    pub workers_ready: usize,
    pub queue_depth: usize,
    pub queue_capacity: usize,
    pub worker_restarts: u64,
}

fn body(state: &AppState) -> HealthBody {
    let h = state.engine.health();
    HealthBody {
        live: true,
        ready: h.ready && !state.is_shutting_down(),
        workers: h.workers,
        workers_ready: h.workers_ready,
        queue_depth: h.queue_depth,
        queue_capacity: h.queue_capacity,
        worker_restarts: h.restarts,
    }
}

/// The process is up (always 200 while it answers).
#[utoipa::path(get, path = "/v2/health/live", tag = "operations",
    responses((status = 200, body = HealthBody)))]
pub async fn live(State(state): State<AppState>) -> Json<HealthBody> {
    Json(body(&state))
}

/// 200 once every worker has loaded the model and run its warm-up; 503 before that and while
/// shutting down.
#[utoipa::path(get, path = "/v2/health/ready", tag = "operations",
    responses((status = 200, body = HealthBody), (status = 503, body = super::error::ErrorBody)))]
pub async fn ready(State(state): State<AppState>) -> Response {
    let b = body(&state);
    if b.ready {
        (StatusCode::OK, Json(b)).into_response()
    } else if state.is_shutting_down() {
        ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "shutting_down",
            "the server is shutting down",
        )
        .into_response()
    } else {
        ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "not_ready",
            format!(
                "{} of {} workers ready (loading the model or warming up)",
                b.workers_ready, b.workers
            ),
        )
        .with_retry_after(1)
        .into_response()
    }
}

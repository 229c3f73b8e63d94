//! `GET /openapi.json`: the OpenAPI 3 document of the REST API, generated from the handlers.

use super::AppState;
use axum::routing::get;
use axum::{Json, Router};
use utoipa::OpenApi;

#[derive(OpenApi)]
#[openapi(
    info(
        title = "drsc",
        description = "Dual reversed rolling-shutter correction: t2b/b2t pairs in, \
        global-shutter frames out. Live streaming: WebSocket GET /v1/stream, subprotocol drsc.v1, \
        messages in proto/drsc/v1/stream.proto."
    ),
    paths(
        super::rest::correct,
        super::rest::models,
        super::health::live,
        super::health::ready,
        super::metrics::metrics,
    ),
    components(schemas(
        super::error::ErrorBody,
        super::error::ErrorDetail,
        super::rest::ModelsBody,
        super::health::HealthBody
    ))
)]
pub struct ApiDoc;

pub fn routes() -> Router<AppState> {
    Router::new().route("/openapi.json", get(|| async { Json(ApiDoc::openapi()) }))
}

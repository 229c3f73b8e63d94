//! [`ApiError`]: one error type that is also a response, `{"error": {"code", "message"}}`, and
//! [`json_errors`], which gives errors produced outside the handlers (axum's 405 with its
//! `Allow`, body-limit 413, layer errors) the same body.

use crate::engine::EngineError;
use crate::Error;
use axum::body::Body;
use axum::extract::Request;
use axum::http::{header, HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use serde::Serialize;

/// Longest request target (path and query) accepted; longer ones get a JSON 414.
pub const MAX_URI_BYTES: usize = 8 * 1024;

/// A client-visible error: status, machine-readable code, human message.
#[derive(Debug, Clone, PartialEq)]
pub struct ApiError {
    pub status: StatusCode,
    pub code: &'static str,
    pub message: String,
    /// Seconds for `Retry-After` (429, 503).
    pub retry_after: Option<u32>,
}

/// The JSON body of every error.
#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

#[derive(Debug, Serialize, utoipa::ToSchema)]
pub struct ErrorDetail {
    /// Machine-readable: bad_request, bad_method, bad_rig, invalid_image, size_changed, too_large,
    /// unsupported_format, decode, unauthorized, overloaded, not_ready, shutting_down,
    /// too_many_sessions, timeout, internal, not_found, method_not_allowed, uri_too_long,
    /// unsupported_media_type.
    pub code: String,
    pub message: String,
}

impl ApiError {
    pub fn new(status: StatusCode, code: &'static str, message: impl Into<String>) -> Self {
        Self {
            status,
            code,
            message: message.into(),
            retry_after: None,
        }
    }

    pub fn bad_request(message: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, "bad_request", message)
    }

    pub fn too_large(message: impl Into<String>) -> Self {
        Self::new(StatusCode::PAYLOAD_TOO_LARGE, "too_large", message)
    }

    pub fn internal(message: impl Into<String>) -> Self {
        Self::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", message)
    }

    pub fn with_retry_after(mut self, secs: u32) -> Self {
        self.retry_after = Some(secs);
        self
    }
}

impl From<Error> for ApiError {
    fn from(e: Error) -> Self {
        let msg = e.to_string();
        match e {
            Error::InvalidArgument(_) => Self::bad_request(msg),
            Error::InvalidImage(_) => Self::new(StatusCode::BAD_REQUEST, "invalid_image", msg),
            Error::UnsupportedFormat(_) => Self::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported_format",
                msg,
            ),
            Error::Decode { .. } => Self::new(StatusCode::UNPROCESSABLE_ENTITY, "decode", msg),
            other => {
                tracing::error!(error = %other, "internal error");
                Self::internal("internal error")
            }
        }
    }
}

impl From<super::encode::EncodeError> for ApiError {
    fn from(e: super::encode::EncodeError) -> Self {
        tracing::error!(error = %e, "encoder failed");
        Self::internal(e.to_string())
    }
}

impl From<EngineError> for ApiError {
    fn from(e: EngineError) -> Self {
        let msg = e.to_string();
        match e {
            EngineError::QueueFull { .. } => {
                Self::new(StatusCode::TOO_MANY_REQUESTS, "overloaded", msg).with_retry_after(1)
            }
            EngineError::NotReady => {
                Self::new(StatusCode::SERVICE_UNAVAILABLE, "not_ready", msg).with_retry_after(1)
            }
            EngineError::ShuttingDown => {
                Self::new(StatusCode::SERVICE_UNAVAILABLE, "shutting_down", msg)
            }
            EngineError::DeadlineExceeded => Self::new(StatusCode::GATEWAY_TIMEOUT, "timeout", msg),
            // Only reachable when a requester is gone; a status for the log.
            EngineError::Cancelled => Self::new(StatusCode::REQUEST_TIMEOUT, "cancelled", msg),
            EngineError::Invalid(_) => Self::new(StatusCode::BAD_REQUEST, "invalid_image", msg),
            EngineError::UnknownMethod { .. } => {
                Self::new(StatusCode::BAD_REQUEST, "bad_method", msg)
            }
            EngineError::WorkerFailed(_) => Self::internal(msg),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = ErrorBody {
            error: ErrorDetail {
                code: self.code.to_string(),
                message: self.message,
            },
        };
        let mut resp = (self.status, axum::Json(body)).into_response();
        if let Some(s) = self.retry_after {
            resp.headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from(s));
        }
        resp
    }
}

/// The code of an error status produced outside the handlers.
fn status_code_name(status: StatusCode) -> &'static str {
    match status {
        StatusCode::BAD_REQUEST => "bad_request",
        StatusCode::UNAUTHORIZED => "unauthorized",
        StatusCode::NOT_FOUND => "not_found",
        StatusCode::METHOD_NOT_ALLOWED => "method_not_allowed",
        StatusCode::REQUEST_TIMEOUT | StatusCode::GATEWAY_TIMEOUT => "timeout",
        StatusCode::PAYLOAD_TOO_LARGE => "too_large",
        StatusCode::URI_TOO_LONG => "uri_too_long",
        StatusCode::UNSUPPORTED_MEDIA_TYPE => "unsupported_media_type",
        StatusCode::UNPROCESSABLE_ENTITY => "decode",
        StatusCode::TOO_MANY_REQUESTS => "overloaded",
        StatusCode::SERVICE_UNAVAILABLE => "not_ready",
        s if s.is_server_error() => "internal",
        _ => "bad_request",
    }
}

fn is_json(resp: &Response) -> bool {
    resp.headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("application/json"))
}

/// Middleware: every 4xx/5xx response leaves as [`ErrorBody`] JSON. Responses of the handlers
/// already are; the others (axum's 405, extractor rejections in text/plain, layer errors) get
/// a JSON body with the code of their status and a message (their own text, else the method
/// and path), keeping their headers (`Allow`, `Retry-After`, `WWW-Authenticate`). Request
/// targets over [`MAX_URI_BYTES`] are refused with 414 before routing.
pub async fn json_errors(req: Request, next: Next) -> Response {
    let target_len = req.uri().path_and_query().map_or(0, |p| p.as_str().len());
    if target_len > MAX_URI_BYTES {
        return ApiError::new(
            StatusCode::URI_TOO_LONG,
            "uri_too_long",
            format!("the request target is {target_len} bytes; this server accepts at most {MAX_URI_BYTES}"),
        )
        .into_response();
    }
    let (method, path) = (req.method().clone(), req.uri().path().to_string());
    let resp = next.run(req).await;
    let status = resp.status();
    if !(status.is_client_error() || status.is_server_error()) || is_json(&resp) {
        return resp;
    }
    let (mut parts, body) = resp.into_parts();
    // Bodies of non-JSON errors are short texts (rejections) or empty.
    let text = axum::body::to_bytes(body, 64 * 1024)
        .await
        .map(|b| String::from_utf8_lossy(&b).trim().to_string())
        .unwrap_or_default();
    let message = match (status, text.is_empty()) {
        (StatusCode::METHOD_NOT_ALLOWED, _) => {
            let allow = parts
                .headers
                .get(header::ALLOW)
                .and_then(|v| v.to_str().ok())
                .unwrap_or("")
                .to_string();
            format!("{method} is not allowed on {path}; allowed: {allow}")
        }
        (_, false) => text,
        (_, true) => format!(
            "{method} {path}: {}",
            status.canonical_reason().unwrap_or("error")
        ),
    };
    let json = ApiError::new(status, status_code_name(status), message).into_response();
    let (jparts, jbody) = json.into_parts();
    parts.headers.remove(header::CONTENT_LENGTH);
    for (k, v) in jparts.headers.iter() {
        parts.headers.insert(k.clone(), v.clone());
    }
    Response::from_parts(parts, Body::new(jbody))
}

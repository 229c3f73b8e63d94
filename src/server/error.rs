//! [`ApiError`]: one error type that is also a response, `{"error": {"code", "message"}}`.

use crate::engine::EngineError;
use crate::Error;
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::Serialize;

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
    /// Machine-readable: bad_request, invalid_image, too_large, unsupported_format, decode,
    /// overloaded, not_ready, shutting_down, timeout, internal, not_found.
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

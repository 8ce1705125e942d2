//! The one error shape of the API: `{"error": "...", "error_type": "..."}` with a fitting status.
//!
//! The service's own errors (`server::error::ForecastError`) become this shape here, once; the
//! errors that only HTTP has (auth, routes, media types, the timeout) are made here directly.

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::Serialize;

use crate::server::error::ForecastError;

/// An HTTP error response: status, `error_type`, message and an optional Retry-After.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ApiError {
    pub(crate) status: StatusCode,
    pub(crate) error_type: &'static str,
    pub(crate) message: String,
    /// Seconds for a Retry-After header (429).
    pub(crate) retry_after: Option<u64>,
}

#[derive(Serialize)]
struct Body<'a> {
    error: &'a str,
    error_type: &'a str,
}

impl ApiError {
    fn new(status: StatusCode, error_type: &'static str, message: impl Into<String>) -> Self {
        Self {
            status,
            error_type,
            message: message.into(),
            retry_after: None,
        }
    }
    /// The request is well-formed HTTP but its content is wrong (422).
    fn validation(message: impl Into<String>) -> Self {
        Self::new(StatusCode::UNPROCESSABLE_ENTITY, "validation", message)
    }
    pub(crate) fn empty(message: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, "empty", message)
    }
    pub(crate) fn bad_request(message: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, "bad_request", message)
    }
    pub(crate) fn unsupported_media_type(message: impl Into<String>) -> Self {
        Self::new(StatusCode::UNSUPPORTED_MEDIA_TYPE, "unsupported_media_type", message)
    }
    pub(crate) fn payload_too_large(limit: usize) -> Self {
        ForecastError::body_over(limit).into()
    }
    /// A frame over the pixel limit, refused from its header.
    fn frame_too_large(message: impl Into<String>) -> Self {
        Self::new(StatusCode::PAYLOAD_TOO_LARGE, "frame_too_large", message)
    }
    pub(crate) fn overloaded(retry_after: u64) -> Self {
        Self {
            retry_after: Some(retry_after),
            ..Self::new(
                StatusCode::TOO_MANY_REQUESTS,
                "overloaded",
                "the request queue is full; retry later",
            )
        }
    }
    pub(crate) fn timeout(secs: f64) -> Self {
        Self::new(
            StatusCode::GATEWAY_TIMEOUT,
            "timeout",
            format!("the forecast did not finish within {secs} s"),
        )
    }
    pub(crate) fn unauthorized() -> Self {
        Self::new(
            StatusCode::UNAUTHORIZED,
            "unauthorized",
            "missing or wrong bearer token",
        )
    }
    pub(crate) fn not_found(message: impl Into<String>) -> Self {
        Self::new(StatusCode::NOT_FOUND, "not_found", message)
    }
    pub(crate) fn method_not_allowed() -> Self {
        Self::new(
            StatusCode::METHOD_NOT_ALLOWED,
            "method_not_allowed",
            "method not allowed on this route",
        )
    }
    /// `GET /live` without a WebSocket upgrade.
    pub(crate) fn upgrade_required(message: impl Into<String>) -> Self {
        Self::new(StatusCode::UPGRADE_REQUIRED, "upgrade_required", message)
    }
    pub(crate) fn unhealthy(message: impl Into<String>) -> Self {
        Self::new(StatusCode::SERVICE_UNAVAILABLE, "unhealthy", message)
    }
    /// The model failed on valid input: our fault, not the client's.
    pub(crate) fn backend(message: impl Into<String>) -> Self {
        Self::new(StatusCode::INTERNAL_SERVER_ERROR, "backend", message)
    }
    /// The model produced NaN or infinity (damaged or diverged weights): never served as a forecast.
    fn non_finite_output(message: impl Into<String>) -> Self {
        Self::new(StatusCode::INTERNAL_SERVER_ERROR, "non_finite_output", message)
    }
}

impl From<ForecastError> for ApiError {
    fn from(e: ForecastError) -> Self {
        let message = e.to_string();
        match e {
            ForecastError::Invalid(_) => Self::validation(message),
            ForecastError::Empty(_) => Self::empty(message),
            ForecastError::Malformed(_) => Self::bad_request(message),
            ForecastError::BodyTooLarge(_) => Self::new(StatusCode::PAYLOAD_TOO_LARGE, "payload_too_large", message),
            ForecastError::FrameTooLarge(_) => Self::frame_too_large(message),
            ForecastError::Overloaded => Self::overloaded(1),
            ForecastError::WorkerStopped => Self::unhealthy(message),
            ForecastError::NonFinite(_) => Self::non_finite_output(message),
            ForecastError::Model(_) => Self::backend(message),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = serde_json::to_vec(&Body {
            error: &self.message,
            error_type: self.error_type,
        })
        .unwrap_or_default();
        let mut res = (
            self.status,
            [(header::CONTENT_TYPE, HeaderValue::from_static("application/json"))],
            body,
        )
            .into_response();
        if let Some(secs) = self.retry_after {
            res.headers_mut().insert(header::RETRY_AFTER, HeaderValue::from(secs));
        }
        res
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_service_error_keeps_its_status_and_error_type() {
        let m = || "m".to_string();
        let cases = [
            (ForecastError::Invalid(m()), 422, "validation"),
            (ForecastError::Empty(m()), 400, "empty"),
            (ForecastError::Malformed(m()), 400, "bad_request"),
            (ForecastError::BodyTooLarge(m()), 413, "payload_too_large"),
            (ForecastError::FrameTooLarge(m()), 413, "frame_too_large"),
            (ForecastError::Overloaded, 429, "overloaded"),
            (ForecastError::WorkerStopped, 503, "unhealthy"),
            (ForecastError::NonFinite(m()), 500, "non_finite_output"),
            (ForecastError::Model(m()), 500, "backend"),
        ];
        for (e, status, kind) in cases {
            let message = e.to_string();
            let api = ApiError::from(e);
            assert_eq!((api.status.as_u16(), api.error_type), (status, kind), "{message}");
            assert_eq!(api.message, message);
        }
        assert_eq!(ApiError::from(ForecastError::Overloaded).retry_after, Some(1));
    }
}

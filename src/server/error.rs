//! What can go wrong with a forecast request, in the service's own terms.
//!
//! Input checking, the queue and the model worker speak this type; the HTTP edge
//! (`http::error::ApiError`) maps each kind to a status code and an `error_type` once, and the offline
//! forecast shows it as any other error. Each variant holds the whole message the caller sees.

/// A forecast request that cannot be, or was not, served.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ForecastError {
    /// The content is wrong: counts, shapes, values, options, frames that do not decode.
    #[error("{0}")]
    Invalid(String),
    /// Nothing was sent where something is needed.
    #[error("{0}")]
    Empty(String),
    /// The request is not well formed (a broken multipart body, a body that cannot be read).
    #[error("{0}")]
    Malformed(String),
    /// The request body is over the service's byte limit.
    #[error("{0}")]
    BodyTooLarge(String),
    /// A frame's header declares more pixels than the service admits (refused before decoding).
    #[error("{0}")]
    FrameTooLarge(String),
    /// Every queue slot is taken; the caller may retry.
    #[error("the request queue is full; retry later")]
    Overloaded,
    /// The model worker thread has ended.
    #[error("the model worker has stopped")]
    WorkerStopped,
    /// The model produced NaN or infinity: damaged or diverged weights, never served as a forecast.
    #[error("{0}")]
    NonFinite(String),
    /// The model failed on valid input: the service's fault, not the caller's.
    #[error("{0}")]
    Model(String),
}

impl ForecastError {
    /// The body-limit message, naming the limit.
    pub(crate) fn body_over(limit: usize) -> Self {
        Self::BodyTooLarge(format!("request body exceeds the limit of {limit} bytes"))
    }
}

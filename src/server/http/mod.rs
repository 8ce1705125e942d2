//! Routes, handlers and middleware.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::body::Body;
use axum::extract::{DefaultBodyLimit, FromRequest, MatchedPath, Multipart, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use base64::Engine;
use metrics_exporter_prometheus::PrometheusHandle;
use serde::Serialize;
use tokio::sync::OwnedSemaphorePermit;
use tower_http::catch_panic::CatchPanicLayer;

mod error;
mod live;
pub(crate) use error::ApiError;

use super::error::ForecastError;
use super::input::{self, InputSpec};
use super::output::{self, ForecastResponse, ModelIdentity};
use super::queue::Queue;

/// The OpenAPI document, the same file as openapi.yaml at the repository root.
pub(crate) const OPENAPI_YAML: &str = include_str!("../../../openapi.yaml");

/// (method, path) of every route; tests hold openapi.yaml to this list.
pub const ROUTES: [(&str, &str); 8] = [
    ("get", "/"),
    ("get", "/demo/example.json"),
    ("post", "/forecast"),
    ("get", "/live"),
    ("get", "/health"),
    ("get", "/info"),
    ("get", "/metrics"),
    ("get", "/openapi.yaml"),
];

#[derive(Debug, Clone, Serialize)]
pub(crate) struct ModelInfo {
    pub(crate) model: ModelIdentity,
    /// Side of the square model input and output frames, in pixels.
    pub(crate) input_size: usize,
    pub(crate) history: usize,
    pub(crate) chunk: usize,
    pub(crate) horizon: usize,
    pub(crate) modes: Vec<String>,
    pub(crate) max_batch_size: usize,
    /// Where the model computes: `cpu` or `cuda:N`.
    pub(crate) device: String,
    /// Matmul precision, `f32` or `bf16` (`--dtype`).
    pub(crate) precision: crate::device::Precision,
    /// How forecast latents become frames: `direct`, `last_frame_residual` or `composer`.
    pub(crate) frame_composition: &'static str,
}

pub(crate) struct AppState {
    pub(crate) queue: Queue,
    pub(crate) spec: InputSpec,
    pub(crate) info: ModelInfo,
    pub(crate) api_key: Option<String>,
    pub(crate) request_timeout: Duration,
    pub(crate) max_body_bytes: usize,
    pub(crate) worker_alive: Arc<AtomicBool>,
    pub(crate) metrics: PrometheusHandle,
    /// Forecast requests admitted at once (read, decoded, queued or running): the queue's capacity
    /// plus the batch the model runs. Taken before the body is read, so a 429 costs nothing.
    pub(crate) admission: Arc<tokio::sync::Semaphore>,
    /// Requests decoding their frames at once (CPU and memory for decoded frames are bounded).
    pub(crate) decode_slots: Arc<tokio::sync::Semaphore>,
    /// Forecast requests admitted so far: the idle memory release (`release_memory_when_idle`)
    /// runs once after each burst.
    pub(crate) admitted: AtomicU64,
    /// Live sessions (`GET /live`) open at once.
    pub(crate) live_sessions: Arc<tokio::sync::Semaphore>,
    /// A live session silent this long is closed.
    pub(crate) live_idle_timeout: Duration,
}

pub(crate) fn router(state: Arc<AppState>) -> Router {
    let max_body = state.max_body_bytes;
    Router::new()
        .route("/forecast", post(forecast))
        .route("/", get(demo_page))
        .route("/demo/example.json", get(demo_example))
        .route("/live", get(live::upgrade))
        .route("/health", get(health))
        .route("/info", get(info))
        .route("/metrics", get(metrics_text))
        .route("/openapi.yaml", get(openapi))
        .fallback(|| async { ApiError::not_found("no such route; see GET /openapi.yaml") })
        .method_not_allowed_fallback(|| async { ApiError::method_not_allowed() })
        .layer(middleware::from_fn_with_state(state.clone(), auth))
        .layer(middleware::from_fn(track))
        .layer(DefaultBodyLimit::max(max_body))
        .layer(CatchPanicLayer::custom(|_| {
            ApiError::backend("internal error: a handler panicked").into_response()
        }))
        .with_state(state)
}

/// The request's id: the client's `x-request-id` when it is 1-128 visible ASCII characters,
/// otherwise one made here (process start time and a counter).
fn request_id(req: &Request) -> String {
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    static EPOCH: std::sync::OnceLock<u64> = std::sync::OnceLock::new();
    let given = req
        .headers()
        .get("x-request-id")
        .and_then(|v| v.to_str().ok())
        .filter(|v| !v.is_empty() && v.len() <= 128 && v.bytes().all(|b| b.is_ascii_graphic()));
    match given {
        Some(v) => v.to_string(),
        None => {
            let epoch = *EPOCH.get_or_init(|| {
                std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map(|d| d.as_secs())
                    .unwrap_or(0)
            });
            format!("{epoch:x}-{:06x}", NEXT.fetch_add(1, Ordering::Relaxed))
        }
    }
}

/// Metrics and one access-log line per request, under a request id that the response echoes.
async fn track(req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_owned())
        .unwrap_or_else(|| "unmatched".into());
    let id = request_id(&req);
    let (method, path) = (req.method().clone(), req.uri().path().to_owned());
    let start = Instant::now();
    let mut res = next.run(req).await;
    let status = res.status().as_u16();
    let seconds = start.elapsed().as_secs_f64();
    metrics::counter!("surgwam_requests_total", "route" => route.clone(), "status" => status.to_string()).increment(1);
    metrics::histogram!("surgwam_request_seconds", "route" => route).record(seconds);
    tracing::info!(request_id = %id, %method, path, status, ms = seconds * 1e3, "request");
    if let Ok(v) = axum::http::HeaderValue::from_str(&id) {
        res.headers_mut().insert("x-request-id", v);
    }
    res
}

async fn auth(State(st): State<Arc<AppState>>, req: Request, next: Next) -> Response {
    if let Some(key) = &st.api_key {
        // The health probe, and the demo page with its example: static, no model work (the page asks
        // for the key and sends it with its forecast).
        let public = matches!(req.uri().path(), "/health" | "/" | "/demo/example.json");
        let ok = req
            .headers()
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "))
            .is_some_and(|token| constant_time_eq(token.as_bytes(), key.as_bytes()));
        if !public && !ok {
            tracing::warn!(
                path = req.uri().path(),
                "authentication failed: missing or wrong bearer token"
            );
            return ApiError::unauthorized().into_response();
        }
    }
    next.run(req).await
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

async fn health(State(st): State<Arc<AppState>>) -> Response {
    if st.worker_alive.load(Ordering::SeqCst) {
        Json(serde_json::json!({"status": "ok"})).into_response()
    } else {
        ApiError::unhealthy("the model worker has stopped").into_response()
    }
}

async fn info(State(st): State<Arc<AppState>>) -> Json<ModelInfo> {
    Json(st.info.clone())
}

async fn metrics_text(State(st): State<Arc<AppState>>) -> Response {
    metrics::gauge!("surgwam_queue_depth").set(st.queue.depth() as f64);
    (
        [(header::CONTENT_TYPE, "text/plain; version=0.0.4")],
        st.metrics.render(),
    )
        .into_response()
}

/// The demo page, served from the binary (no network needed).
async fn demo_page() -> Response {
    (
        [(header::CONTENT_TYPE, "text/html; charset=utf-8")],
        include_str!("demo.html"),
    )
        .into_response()
}

/// The bundled example (`examples/`, built into the binary) as the demo page loads it.
async fn demo_example() -> Response {
    let b64 = |bytes: &[u8]| base64::engine::general_purpose::STANDARD.encode(bytes);
    let frames = [
        include_bytes!("../../../examples/frame_1.png").as_slice(),
        include_bytes!("../../../examples/frame_2.png"),
        include_bytes!("../../../examples/frame_3.png"),
        include_bytes!("../../../examples/frame_4.png"),
        include_bytes!("../../../examples/frame_5.png"),
    ];
    let points: serde_json::Value =
        serde_json::from_str(include_str!("../../../examples/points.json")).unwrap_or_default();
    Json(serde_json::json!({
        "frames": frames.iter().map(|f| b64(f)).collect::<Vec<_>>(),
        "points": points,
    }))
    .into_response()
}

async fn openapi() -> Response {
    ([(header::CONTENT_TYPE, "application/yaml")], OPENAPI_YAML).into_response()
}

async fn read_body(body: Body, headers: &HeaderMap, limit: usize) -> Result<axum::body::Bytes, ApiError> {
    let declared = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<usize>().ok());
    if declared.is_some_and(|n| n > limit) {
        return Err(ApiError::payload_too_large(limit));
    }
    axum::body::to_bytes(body, limit).await.map_err(|e| {
        if is_length_limit(&e) {
            ApiError::payload_too_large(limit)
        } else {
            ApiError::bad_request(format!("could not read the request body: {e:#}"))
        }
    })
}

/// Whether reading a body stopped at the byte limit: the limiter's own error type, anywhere in the
/// chain, rather than the wording of its message.
fn is_length_limit(e: &(dyn std::error::Error + 'static)) -> bool {
    std::iter::successors(Some(e), |e| e.source()).any(|e| e.is::<http_body_util::LengthLimitError>())
}

/// Takes an admission slot for one forecast, or answers 429 at once (before anything is read).
fn admit(st: &AppState) -> Result<OwnedSemaphorePermit, ApiError> {
    let permit = st
        .admission
        .clone()
        .try_acquire_owned()
        .map_err(|_| ApiError::overloaded(1))?;
    st.admitted.fetch_add(1, Ordering::Relaxed);
    Ok(permit)
}

/// Runs CPU-bound input decoding on the blocking pool, in one of the decode slots. The slot moves
/// into the task: a request that times out still holds it until its decode ends.
async fn decode_in_slot<T: Send + 'static>(
    st: &AppState,
    work: impl FnOnce() -> Result<T, ForecastError> + Send + 'static,
) -> Result<T, ApiError> {
    let slot = st
        .decode_slots
        .clone()
        .acquire_owned()
        .await
        .map_err(|_| ApiError::backend("the decode pool is closed"))?;
    tokio::task::spawn_blocking(move || {
        let _slot = slot;
        work()
    })
    .await
    .map_err(|_| ApiError::backend("input decoding task failed"))?
    .map_err(ApiError::from)
}

/// Queues a decoded request and answers it whole: the response with its frames encoded (off the
/// runtime) and its timings, `total` since `arrived`; the stage histograms are recorded. The caller's
/// timeout bounds the wait.
async fn whole_forecast(
    st: &AppState,
    input: input::ForecastInput,
    arrived: Instant,
) -> Result<ForecastResponse, ApiError> {
    let (input_size, options) = (input.input_size, input.options.clone());
    let rx = st.queue.submit(input, None)?;
    let out = rx
        .await
        .map_err(|_| ApiError::backend("the model worker dropped the request"))??;
    let identity = st.info.model.clone();
    let mut response =
        tokio::task::spawn_blocking(move || output::build_response(&identity, input_size, &options, &out))
            .await
            .map_err(|_| ApiError::backend("response encoding task failed"))?
            .map_err(|e| ApiError::backend(format!("could not encode the response: {e:#}")))?;
    response.timings_ms.total = arrived.elapsed().as_secs_f64() * 1e3;
    record_stage_seconds(&response.timings_ms);
    Ok(response)
}

/// The stage histograms of one answered forecast (streamed or whole).
fn record_stage_seconds(t: &output::TimingsMs) {
    for (stage, ms) in [
        ("queue", t.queue),
        ("encode", t.encode),
        ("rollout", t.rollout),
        ("decode", t.decode),
        ("total", t.total),
    ] {
        metrics::histogram!("surgwam_stage_seconds", "stage" => stage).record(ms / 1e3);
    }
}

async fn forecast(State(st): State<Arc<AppState>>, req: Request) -> Result<Response, ApiError> {
    let arrived = Instant::now();
    // Admission first: an overloaded server answers 429 before reading or decoding anything.
    let admitted = admit(&st)?;
    // The timeout covers everything: reading the body, decoding, the queue, the model, encoding
    // (a streamed forecast's lines after the first keep to the same deadline).
    match tokio::time::timeout(
        st.request_timeout,
        forecast_admitted(st.clone(), req, arrived, admitted),
    )
    .await
    {
        Ok(result) => result,
        Err(_) => Err(ApiError::timeout(st.request_timeout.as_secs_f64())),
    }
}

/// Whether the client asked for the forecast as a stream of JSON lines.
fn accepts_ndjson(headers: &HeaderMap) -> bool {
    headers
        .get_all(header::ACCEPT)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .any(|m| m.split(';').next().unwrap_or("").trim().eq_ignore_ascii_case(NDJSON))
}

const NDJSON: &str = "application/x-ndjson";

async fn forecast_admitted(
    st: Arc<AppState>,
    req: Request,
    arrived: Instant,
    admitted: OwnedSemaphorePermit,
) -> Result<Response, ApiError> {
    let stream = accepts_ndjson(req.headers());
    let content_type = req
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_ascii_lowercase();
    // The media type must match exactly (parameters such as charset or boundary aside):
    // `application/json-patch+json` is not JSON forecast input.
    let media = content_type.split(';').next().unwrap_or("").trim().to_string();
    let raw = if media == "application/json" {
        let (parts, body) = req.into_parts();
        let bytes = read_body(body, &parts.headers, st.max_body_bytes).await?;
        input::parse_json(&bytes, &st.spec)?
    } else if media == "multipart/form-data" {
        let mp = Multipart::from_request(req, &())
            .await
            .map_err(|e| ApiError::bad_request(format!("bad multipart request: {}", e.body_text())))?;
        input::parse_multipart(mp, &st.spec).await?
    } else {
        let (parts, body) = req.into_parts();
        let bytes = read_body(body, &parts.headers, st.max_body_bytes).await?;
        if bytes.is_empty() {
            return Err(ApiError::empty(
                "request body is empty; send application/json or multipart/form-data",
            ));
        }
        let shown = if content_type.is_empty() {
            "none".to_string()
        } else {
            content_type
        };
        return Err(ApiError::unsupported_media_type(format!(
            "content type {shown} is not accepted; send application/json or multipart/form-data"
        )));
    };

    let spec = st.spec.clone();
    let input = decode_in_slot(&st, move || input::build(&spec, raw)).await?;
    if stream {
        return stream_forecast(st, input, arrived, admitted).await;
    }
    // The request timeout around this whole function bounds the wait.
    let response = whole_forecast(&st, input, arrived).await?;
    let t = &response.timings_ms;
    let mut res = (StatusCode::OK, Json(&response)).into_response();
    let headers = res.headers_mut();
    for (name, ms) in [
        ("x-queue-time-ms", t.queue),
        ("x-encode-time-ms", t.encode),
        ("x-rollout-time-ms", t.rollout),
        ("x-decode-time-ms", t.decode),
        ("x-total-time-ms", t.total),
    ] {
        if let Ok(v) = HeaderValue::from_str(&format!("{ms:.2}")) {
            headers.insert(name, v);
        }
    }
    headers.insert("x-batch-size", HeaderValue::from(response.batch_size));
    Ok(res)
}

/// `POST /forecast` with `Accept: application/x-ndjson`: one JSON line per chunk as soon as it is
/// predicted and decoded, then a `done` line with the model identity and the totals. An error before
/// the first line keeps its status and shape; one after it is the last line, `{"type": "error", ...}`.
async fn stream_forecast(
    st: Arc<AppState>,
    input: input::ForecastInput,
    arrived: Instant,
    admitted: OwnedSemaphorePermit,
) -> Result<Response, ApiError> {
    let (input_size, options) = (input.input_size, input.options.clone());
    let (progress_tx, mut progress) = tokio::sync::mpsc::unbounded_channel();
    let mut done = st.queue.submit(input, Some(progress_tx))?;
    // The first event decides the status: a chunk starts the stream, an error is answered as usual.
    let first = tokio::select! {
        biased;
        chunk = progress.recv() => chunk,
        result = &mut done => match result {
            Ok(Err(e)) => return Err(e.into()),
            Err(_) => return Err(ApiError::backend("the model worker dropped the request")),
            // Chunks are sent before the result, so one is waiting if there was any.
            Ok(Ok(_)) => progress.try_recv().ok(),
        },
    };
    let Some(first) = first else {
        return Err(ApiError::backend("the forecast ended without a chunk"));
    };
    let chunk_len = first.points.len();
    let deadline = tokio::time::Instant::from_std(arrived + st.request_timeout);
    let timeout_s = st.request_timeout.as_secs_f64();
    let identity = st.info.model.clone();
    let (lines, body) = tokio::sync::mpsc::channel::<axum::body::Bytes>(2);
    tokio::spawn(async move {
        let _admitted = admitted;
        let to_bytes = |line: &output::StreamLine| {
            let mut bytes = serde_json::to_vec(line).unwrap_or_default();
            bytes.push(b'\n');
            axum::body::Bytes::from(bytes)
        };
        let error_line = |e: ApiError| output::StreamLine::Error {
            error: e.message,
            error_type: e.error_type.to_string(),
        };
        let mut next = Some(first);
        loop {
            let chunk = match next.take() {
                Some(chunk) => chunk,
                None => match tokio::time::timeout_at(deadline, progress.recv()).await {
                    Ok(Some(chunk)) => chunk,
                    Ok(None) => break, // the worker is done with this request
                    Err(_) => {
                        let _ = lines.send(to_bytes(&error_line(ApiError::timeout(timeout_s)))).await;
                        return;
                    }
                },
            };
            let options = options.clone();
            let since_arrival = arrived.elapsed().as_secs_f64() * 1e3;
            let line = tokio::task::spawn_blocking(move || {
                output::chunk_line(&chunk, chunk_len, &options, input_size, since_arrival)
            })
            .await;
            let line = match line {
                Ok(Ok(line)) => line,
                Ok(Err(e)) => error_line(ApiError::backend(format!("could not encode the chunk: {e:#}"))),
                Err(_) => error_line(ApiError::backend("chunk encoding task failed")),
            };
            let failed = matches!(line, output::StreamLine::Error { .. });
            if lines.send(to_bytes(&line)).await.is_err() || failed {
                return; // the client has gone, or the error line was the last
            }
        }
        let last = match tokio::time::timeout_at(deadline, done).await {
            Ok(Ok(Ok(out))) => {
                let timings = output::timings_ms(&out.timings, arrived.elapsed().as_secs_f64() * 1e3);
                record_stage_seconds(&timings);
                output::done_line(&identity, input_size, &options, &out, timings)
            }
            Ok(Ok(Err(e))) => error_line(e.into()),
            Ok(Err(_)) => error_line(ApiError::backend("the model worker dropped the request")),
            Err(_) => error_line(ApiError::timeout(timeout_s)),
        };
        let _ = lines.send(to_bytes(&last)).await;
    });
    let mut res = Response::new(Body::from_stream(Lines(body)));
    res.headers_mut()
        .insert(header::CONTENT_TYPE, HeaderValue::from_static(NDJSON));
    Ok(res)
}

/// A receiver of lines as a response body stream.
struct Lines(tokio::sync::mpsc::Receiver<axum::body::Bytes>);

impl futures_core::Stream for Lines {
    type Item = Result<axum::body::Bytes, std::convert::Infallible>;

    fn poll_next(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Option<Self::Item>> {
        self.0.poll_recv(cx).map(|line| line.map(Ok))
    }
}

/// Once no forecast has been in flight for a whole tick (a second), hands the memory the burst
/// before freed back to the OS, once per burst: the allocator keeps freed tensors for reuse
/// (`crate::alloc`), which would otherwise hold resident memory at the highest concurrency seen.
/// It ends with the server (it holds the state weakly, so as not to keep the model alive).
pub(crate) async fn release_memory_when_idle(st: std::sync::Weak<AppState>, admission_capacity: usize) {
    let mut released_after = 0;
    let mut idle_ticks = 0;
    let mut tick = tokio::time::interval(Duration::from_secs(1));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        let Some(st) = st.upgrade() else { return };
        let admitted = st.admitted.load(Ordering::Relaxed);
        let idle = st.admission.available_permits() == admission_capacity;
        drop(st);
        idle_ticks = if idle { idle_ticks + 1 } else { 0 };
        if idle_ticks >= 2 && admitted != released_after {
            released_after = admitted;
            let released = tokio::task::spawn_blocking(crate::alloc::release_free_memory).await;
            metrics::counter!("surgwam_idle_memory_releases_total").increment(1);
            tracing::debug!(?released, admitted, "idle: returned free memory to the OS");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_body_over_the_limit_is_told_by_its_error_type() {
        let over = axum::body::to_bytes(Body::from(vec![0u8; 10]), 5).await.unwrap_err();
        assert!(is_length_limit(&over), "{over:#}");
        let broken = Body::from_stream(futures_stream());
        let other = axum::body::to_bytes(broken, 1 << 20).await.unwrap_err();
        assert!(!is_length_limit(&other), "{other:#}");
    }

    /// A body stream that fails with an I/O error (not a limit).
    fn futures_stream() -> impl futures_core::Stream<Item = Result<axum::body::Bytes, std::io::Error>> + Send {
        struct Failing;
        impl futures_core::Stream for Failing {
            type Item = Result<axum::body::Bytes, std::io::Error>;
            fn poll_next(
                self: std::pin::Pin<&mut Self>,
                _: &mut std::task::Context<'_>,
            ) -> std::task::Poll<Option<Self::Item>> {
                std::task::Poll::Ready(Some(Err(std::io::Error::other("connection reset"))))
            }
        }
        Failing
    }
}

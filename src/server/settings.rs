//! The settings of `surgwam serve`.

use std::path::PathBuf;

/// Settings of `surgwam serve` (its flags, which can also come from `SURGWAM_*` environment
/// variables, live in the binary; their defaults are these).
#[derive(Debug, Clone)]
pub struct ServeSettings {
    /// Model bundle directory: config.toml plus safetensors weights.
    pub weights: PathBuf,
    /// Encoder weights to use instead of the bundle's (e.g. SurgMotion-vitl.pt).
    pub encoder_weights: Option<PathBuf>,
    /// Matmul precision (`--dtype`): f32, or bf16 weights and products.
    pub precision: crate::device::Precision,
    /// Address to listen on.
    pub host: String,
    /// 0 picks a free port (it is logged).
    pub port: u16,
    /// Largest number of requests run through the model together.
    pub max_batch_size: usize,
    /// How long the batcher waits for more requests after the first, in milliseconds.
    pub max_batch_wait_ms: u64,
    /// Requests that may wait for the model; beyond this the server answers 429 at once.
    pub queue_capacity: usize,
    /// Per-request limit, in seconds, from arrival to answer.
    pub request_timeout_s: f64,
    /// Largest accepted request body, in bytes.
    pub max_body_bytes: usize,
    /// History clips whose encodings are kept across requests, so that a client sending a sliding
    /// window pays for its new frames only (ViT-L: 2 MB per clip). 0 turns the cache off.
    pub step_cache: usize,
    /// Largest frame accepted, in pixels (width x height, read from the header before any decoding);
    /// larger frames get 413.
    pub max_frame_pixels: u64,
    /// Largest frame returned with `output_size=input`, in pixels; larger inputs get 422 for it
    /// (`output_size=model` always works).
    pub max_output_pixels: u64,
    /// Open connections at most. At the bound the oldest connection running no request is closed to
    /// make room; only when all are running one do new connections wait in the kernel's backlog.
    pub max_connections: usize,
    /// A client must send a request's headers within this many seconds, or its connection closes.
    pub header_read_timeout_s: f64,
    /// After SIGTERM / ctrl-c, how long in-flight requests may take to finish before open connections
    /// are dropped and the process exits.
    pub shutdown_timeout_s: f64,
    /// Live sessions (`GET /live`, WebSocket) open at once; beyond it the upgrade gets 429.
    pub max_live_sessions: usize,
    /// A live session with no message for this many seconds is closed (code 1001).
    pub live_idle_timeout_s: f64,
    /// Require `Authorization: Bearer <key>` on every route but /health.
    pub api_key: Option<String>,
}

impl Default for ServeSettings {
    fn default() -> Self {
        Self {
            weights: "weights".into(),
            encoder_weights: None,
            precision: crate::device::Precision::F32,
            host: "127.0.0.1".into(),
            port: 8080,
            max_batch_size: 4,
            max_batch_wait_ms: 5,
            queue_capacity: 32,
            request_timeout_s: 60.0,
            max_body_bytes: 32 * 1024 * 1024,
            step_cache: 64,
            max_frame_pixels: crate::server::input::DEFAULT_MAX_FRAME_PIXELS,
            max_output_pixels: crate::server::input::DEFAULT_MAX_OUTPUT_PIXELS,
            max_connections: 1024,
            header_read_timeout_s: 10.0,
            shutdown_timeout_s: 30.0,
            max_live_sessions: 8,
            live_idle_timeout_s: 30.0,
            api_key: None,
        }
    }
}

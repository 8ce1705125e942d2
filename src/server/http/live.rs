//! `GET /live`: a WebSocket session for live video. The client sends one frame and its point per
//! message; from the history length's (fifth) frame on, each frame is answered with the forecast from
//! the latest five.
//!
//! - Client to server, one text message per frame: `{"frame": "<base64 PNG or JPEG>", "point": [x, y]}`
//!   (pixels of that frame). Options come once, in the upgrade URL's query: `mode`, `horizon`,
//!   `return_frames`, `output_size`, as for multipart.
//! - Server to client, one text message per frame: `{"type": "buffering", "frame": n, "needed": 5}`
//!   until the window is full, then `{"type": "forecast", "frame": n, ...}` with the fields of the
//!   `/forecast` response; `{"type": "error", "frame": n, "error": ..., "error_type": ...}` for a
//!   frame that is refused (it is dropped; the session and its window go on) or a forecast that
//!   fails.
//! - Each frame is decoded once, into the session's window of five model-size planes (about 1 MB for
//!   the tiny model, whatever the input size); the step cache encodes each history step once.
//! - Sessions are limited (`--max-live-sessions`; beyond it the upgrade is refused with 429), and a
//!   session with no message for `--live-idle-timeout-s` is closed (code 1001, "idle").

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Instant;

use axum::extract::ws::rejection::WebSocketUpgradeRejection;
use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::{Query, State};
use axum::http::Uri;
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use tokio::sync::OwnedSemaphorePermit;

use super::{ApiError, AppState};
use crate::server::error::ForecastError;
use crate::server::input::{self, ForecastInput, ForecastOptions};
use crate::server::output;

/// WebSocket close code for a session closed for being idle ("going away").
const CLOSE_IDLE: u16 = 1001;

pub(super) async fn upgrade(
    State(st): State<Arc<AppState>>,
    uri: Uri,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Result<Response, ApiError> {
    // Both rejections in the API's error shape, not the framework's plain text.
    let Query(query) = Query::<Vec<(String, String)>>::try_from_uri(&uri)
        .map_err(|e| ApiError::from(ForecastError::Invalid(format!("bad query: {}", e.body_text()))))?;
    let options = input::options_from_query(&st.spec, &query)?;
    let ws = ws.map_err(|e| {
        ApiError::upgrade_required(format!(
            "GET /live is a WebSocket: {} (send Connection: Upgrade, Upgrade: websocket)",
            e.body_text()
        ))
    })?;
    let Ok(session) = st.live_sessions.clone().try_acquire_owned() else {
        return Err(ApiError::overloaded(1));
    };
    let max_message = st.max_body_bytes;
    Ok(ws
        .max_message_size(max_message)
        .on_upgrade(move |socket| run(st, socket, options, session))
        .into_response())
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct FrameMessage {
    frame: String,
    point: [f64; 2],
}

#[derive(Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
enum Reply<'a> {
    Buffering {
        frame: usize,
        needed: usize,
    },
    Forecast {
        frame: usize,
        #[serde(flatten)]
        forecast: &'a output::ForecastResponse,
    },
    Error {
        frame: usize,
        error: String,
        error_type: &'static str,
    },
}

/// One history step of the session's window.
struct Step {
    plane: Vec<f32>,
    point: [f32; 2],
}

/// The session's last `history` frames, all of one input size.
struct Window {
    steps: VecDeque<Step>,
    history: usize,
    input_size: Option<(u32, u32)>,
}

async fn run(st: Arc<AppState>, mut socket: WebSocket, options: ForecastOptions, _session: OwnedSemaphorePermit) {
    let history = st.spec.rollout.history;
    let mut window = Window {
        steps: VecDeque::with_capacity(history + 1),
        history,
        input_size: None,
    };
    let mut frame = 0;
    loop {
        let message = match tokio::time::timeout(st.live_idle_timeout, socket.recv()).await {
            Err(_) => {
                let close = CloseFrame {
                    code: CLOSE_IDLE,
                    reason: "idle".into(),
                };
                let _ = socket.send(Message::Close(Some(close))).await;
                return;
            }
            Ok(None) | Ok(Some(Err(_))) => return,
            Ok(Some(Ok(message))) => message,
        };
        let text = match message {
            Message::Text(text) => text,
            Message::Close(_) => return,
            Message::Ping(_) | Message::Pong(_) => continue,
            Message::Binary(_) => {
                frame += 1;
                let e = ApiError::from(ForecastError::Invalid(
                    "send each frame as a text message {\"frame\": \"<base64>\", \"point\": [x, y]}".into(),
                ));
                if send(&mut socket, &error_reply(frame, e)).await.is_err() {
                    return;
                }
                continue;
            }
        };
        frame += 1;
        let reply = match step(&st, &mut window, &options, text.as_str()).await {
            Ok(None) => serde_json::to_string(&Reply::Buffering { frame, needed: history }),
            Ok(Some(forecast)) => serde_json::to_string(&Reply::Forecast {
                frame,
                forecast: &forecast,
            }),
            Err(e) => Ok(error_reply(frame, e)),
        };
        let Ok(reply) = reply else { return };
        if send(&mut socket, &reply).await.is_err() {
            return;
        }
    }
}

fn error_reply(frame: usize, e: ApiError) -> String {
    serde_json::to_string(&Reply::Error {
        frame,
        error: e.message,
        error_type: e.error_type,
    })
    .unwrap_or_default()
}

async fn send(socket: &mut WebSocket, text: &str) -> Result<(), axum::Error> {
    socket.send(Message::Text(text.into())).await
}

/// Takes one frame into the window; the forecast once the window is full. A refused frame leaves
/// the window as it was.
async fn step(
    st: &Arc<AppState>,
    window: &mut Window,
    options: &ForecastOptions,
    text: &str,
) -> Result<Option<output::ForecastResponse>, ApiError> {
    let arrived = Instant::now();
    let message: FrameMessage = serde_json::from_str(text).map_err(|e| {
        ApiError::from(ForecastError::Invalid(format!(
            "each message is {{\"frame\": \"<base64 PNG or JPEG>\", \"point\": [x, y]}}: {e}"
        )))
    })?;
    let bytes = input::frame_from_base64("frame", &message.frame)?;
    let (spec, output_size) = (st.spec.clone(), options.output_size);
    let (size, plane) = super::decode_in_slot(st, move || {
        let size = input::check_frame(&spec, 0, &bytes, output_size)?;
        let img = input::decode_checked(0, &bytes)?;
        Ok((size, input::model_plane(&spec, img)))
    })
    .await?;
    if let Some(first) = window.input_size.filter(|&s| s != size) {
        return Err(ForecastError::Invalid(format!(
            "this session's frames are {}x{}; this one is {}x{}",
            first.0, first.1, size.0, size.1
        ))
        .into());
    }
    let point = input::normalise_point(0, message.point, size)?;
    window.input_size = Some(size);
    window.steps.push_back(Step { plane, point });
    while window.steps.len() > window.history {
        window.steps.pop_front();
    }
    if window.steps.len() < window.history {
        return Ok(None);
    }
    let forecast = ForecastInput {
        frames: window.steps.iter().flat_map(|s| s.plane.iter().copied()).collect(),
        points: window.steps.iter().map(|s| s.point).collect(),
        input_size: size,
        options: options.clone(),
    };
    let _admitted = super::admit(st)?;
    let deadline = st.request_timeout;
    match tokio::time::timeout(deadline, super::whole_forecast(st, forecast, arrived)).await {
        Ok(result) => result.map(Some),
        Err(_) => Err(ApiError::timeout(deadline.as_secs_f64())),
    }
}

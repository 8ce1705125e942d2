//! Turning a request (JSON or multipart) into a validated forecast job.
//!
//! Frames go through the same resize rule as training and evaluation (`data::reader::resize_to_model`:
//! the whole frame to the model's square input, aspect not kept) and points are normalised by the input
//! size (x / width, y / height), which that resize leaves unchanged.

use axum::extract::multipart::{Multipart, MultipartError};
use base64::Engine;
use serde::Deserialize;

use super::error::ForecastError;
use crate::model::config::RolloutConfig;
use crate::model::RolloutMode;

/// Size of the returned frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum OutputSize {
    /// Frames at the model's resolution.
    Model,
    /// Frames resized (bicubic) back to the input frames' size.
    Input,
}

/// What a request asks for besides its frames and points.
#[derive(Debug, Clone, PartialEq)]
pub struct ForecastOptions {
    /// Chunked or one-shot prediction.
    pub mode: RolloutMode,
    /// Future steps to predict.
    pub horizon: usize,
    /// Whether to decode and return the predicted frames.
    pub return_frames: bool,
    /// Size of the returned frames.
    pub output_size: OutputSize,
}

/// What the model needs from one request.
#[derive(Debug, Clone)]
pub struct ForecastInput {
    /// [history, 3, side, side] RGB in [0, 1], flattened.
    pub(crate) frames: Vec<f32>,
    /// `[history]` normalised points.
    pub(crate) points: Vec<[f32; 2]>,
    /// (width, height) of the input frames.
    pub(crate) input_size: (u32, u32),
    pub(crate) options: ForecastOptions,
}

/// A request whose fields are parsed but whose frames are not decoded yet (decoding is CPU work that
/// belongs off the async runtime).
#[derive(Debug, Clone)]
pub struct RawRequest {
    /// The encoded history frames (PNG or JPEG), oldest first.
    pub frames: Vec<Vec<u8>>,
    /// The history points as sent; [`build`] checks them.
    pub points: serde_json::Value,
    /// The parsed options.
    pub options: ForecastOptions,
}

/// What the request must look like, from the model config.
#[derive(Debug, Clone)]
pub struct InputSpec {
    pub(crate) side: usize,
    /// History length and the horizon rule.
    pub(crate) rollout: RolloutConfig,
    /// The rollout modes the model has predictors for; the first is the default.
    pub(crate) modes: Vec<RolloutMode>,
    /// Frames over this many pixels are refused from their header, before decoding (413).
    pub(crate) max_frame_pixels: u64,
    /// `output_size=input` is refused for frames over this many pixels (422).
    pub(crate) max_output_pixels: u64,
}

/// 16.8 megapixels (4096 x 4096): well above endoscopic video (1920 x 1080), and a decoded RGB frame
/// of at most 50 MB.
pub const DEFAULT_MAX_FRAME_PIXELS: u64 = 4096 * 4096;
/// 1920 x 1080: fifteen such frames are 93 MB of RGB before PNG encoding.
pub const DEFAULT_MAX_OUTPUT_PIXELS: u64 = 1920 * 1080;
/// Frames smaller than this on a side carry no usable image (a 1 x 1 "frame" is refused).
pub(crate) const MIN_FRAME_SIDE: u32 = 16;

impl InputSpec {
    /// The limits a request must meet for this model (history length, horizons, modes it has).
    pub fn for_model(model: &crate::model::WorldModel) -> Self {
        let cfg = &model.cfg;
        let modes = [RolloutMode::Chunked, RolloutMode::Oneshot]
            .into_iter()
            .filter(|&m| model.predictor(m).is_ok())
            .collect();
        Self {
            side: cfg.encoder.image_size,
            rollout: cfg.rollout.clone(),
            modes,
            max_frame_pixels: DEFAULT_MAX_FRAME_PIXELS,
            max_output_pixels: DEFAULT_MAX_OUTPUT_PIXELS,
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct JsonRequest {
    frames: Vec<String>,
    points: serde_json::Value,
    mode: Option<String>,
    horizon: Option<serde_json::Value>,
    return_frames: Option<bool>,
    output_size: Option<OutputSize>,
}

pub(crate) fn parse_json(body: &[u8], spec: &InputSpec) -> Result<RawRequest, ForecastError> {
    if body.iter().all(u8::is_ascii_whitespace) {
        return Err(ForecastError::Empty("request body is empty".into()));
    }
    let req: JsonRequest =
        serde_json::from_slice(body).map_err(|e| ForecastError::Invalid(format!("invalid JSON request: {e}")))?;
    let frames = req
        .frames
        .iter()
        .enumerate()
        .map(|(i, s)| frame_from_base64(&format!("frames[{i}]"), s))
        .collect::<Result<Vec<_>, _>>()?;
    let horizon = match req.horizon {
        None => None,
        Some(v) => Some(
            v.as_u64()
                .ok_or_else(|| ForecastError::Invalid(format!("horizon must be a whole number, got {v}")))?
                as usize,
        ),
    };
    let options = options(spec, req.mode.as_deref(), horizon, req.return_frames, req.output_size)?;
    Ok(RawRequest {
        frames,
        points: req.points,
        options,
    })
}

fn multipart_error(e: MultipartError) -> ForecastError {
    if e.status() == axum::http::StatusCode::PAYLOAD_TOO_LARGE {
        ForecastError::BodyTooLarge(format!("request body too large: {e}"))
    } else {
        ForecastError::Malformed(format!("malformed multipart body: {}", e.body_text()))
    }
}

pub(crate) async fn parse_multipart(mut mp: Multipart, spec: &InputSpec) -> Result<RawRequest, ForecastError> {
    let mut frames = Vec::new();
    let (mut points, mut mode, mut horizon, mut return_frames, mut output_size) = (None, None, None, None, None);
    let mut any = false;
    let mut seen = std::collections::HashSet::new();
    while let Some(field) = mp.next_field().await.map_err(multipart_error)? {
        any = true;
        let name = field.name().unwrap_or("").to_string();
        // One value per option field: a repeated one would silently be last-wins.
        if !matches!(name.as_str(), "frame" | "frames") && !seen.insert(name.clone()) {
            return Err(ForecastError::Invalid(format!(
                "multipart field '{name}' is given more than once"
            )));
        }
        let data = field.bytes().await.map_err(multipart_error)?;
        let text = || {
            String::from_utf8(data.to_vec())
                .map_err(|_| ForecastError::Invalid(format!("field '{name}' is not UTF-8 text")))
        };
        match name.as_str() {
            "frame" | "frames" => frames.push(data.to_vec()),
            "points" => points = Some(text()?),
            "mode" => mode = Some(text()?),
            "horizon" => horizon = Some(parse_horizon_text(&text()?)?),
            "return_frames" => return_frames = Some(parse_bool_text("return_frames", &text()?)?),
            "output_size" => output_size = Some(parse_output_size_text(&text()?)?),
            other => return Err(ForecastError::Invalid(format!("unknown multipart field '{other}'"))),
        }
    }
    if !any {
        return Err(ForecastError::Empty("multipart body has no fields".into()));
    }
    let points = points.ok_or_else(|| ForecastError::Invalid("missing field 'points'".into()))?;
    let points: serde_json::Value = serde_json::from_str(&points).map_err(|e| {
        let lower = points.to_ascii_lowercase();
        if lower.contains("nan") || lower.contains("inf") {
            ForecastError::Invalid("points must be finite numbers (NaN and infinity are not allowed)".into())
        } else {
            ForecastError::Invalid(format!("points is not valid JSON: {e}"))
        }
    })?;
    let options = options(spec, mode.as_deref(), horizon, return_frames, output_size)?;
    Ok(RawRequest {
        frames,
        points,
        options,
    })
}

fn parse_horizon_text(t: &str) -> Result<usize, ForecastError> {
    t.trim()
        .parse::<usize>()
        .map_err(|_| ForecastError::Invalid(format!("horizon must be a whole number, got '{}'", clipped(t))))
}

fn parse_bool_text(name: &str, t: &str) -> Result<bool, ForecastError> {
    match t.trim() {
        "true" | "1" => Ok(true),
        "false" | "0" => Ok(false),
        _ => Err(ForecastError::Invalid(format!(
            "{name} must be true or false, got '{}'",
            clipped(t)
        ))),
    }
}

fn parse_output_size_text(t: &str) -> Result<OutputSize, ForecastError> {
    match t.trim() {
        "model" => Ok(OutputSize::Model),
        "input" => Ok(OutputSize::Input),
        _ => Err(ForecastError::Invalid(format!(
            "output_size must be 'model' or 'input', got '{}'",
            clipped(t)
        ))),
    }
}

/// The options of a live session, from its URL's query (`mode`, `horizon`, `return_frames`,
/// `output_size`, as text, like multipart fields); an unknown or repeated one is refused.
pub(crate) fn options_from_query(
    spec: &InputSpec,
    query: &[(String, String)],
) -> Result<ForecastOptions, ForecastError> {
    let (mut mode, mut horizon, mut return_frames, mut output_size) = (None, None, None, None);
    let mut seen = std::collections::HashSet::new();
    for (name, value) in query {
        if !seen.insert(name.as_str()) {
            return Err(ForecastError::Invalid(format!(
                "query parameter '{name}' is given more than once"
            )));
        }
        match name.as_str() {
            "mode" => mode = Some(value.clone()),
            "horizon" => horizon = Some(parse_horizon_text(value)?),
            "return_frames" => return_frames = Some(parse_bool_text("return_frames", value)?),
            "output_size" => output_size = Some(parse_output_size_text(value)?),
            other => {
                return Err(ForecastError::Invalid(format!(
                    "unknown query parameter '{}'",
                    clipped(other)
                )))
            }
        }
    }
    options(spec, mode.as_deref(), horizon, return_frames, output_size)
}

fn options(
    spec: &InputSpec,
    mode: Option<&str>,
    horizon: Option<usize>,
    return_frames: Option<bool>,
    output_size: Option<OutputSize>,
) -> Result<ForecastOptions, ForecastError> {
    let available = || spec.modes.iter().map(|m| m.as_str()).collect::<Vec<_>>().join(", ");
    let mode = match mode {
        None => *spec
            .modes
            .first()
            .ok_or_else(|| ForecastError::Model("the model has no predictor".into()))?,
        Some(m) => m
            .parse::<RolloutMode>()
            .map_err(|e| ForecastError::Invalid(e.to_string()))?,
    };
    if !spec.modes.contains(&mode) {
        return Err(ForecastError::Invalid(format!(
            "mode '{}' is not available: this model has {}",
            mode.as_str(),
            available()
        )));
    }
    let horizon = horizon.unwrap_or(spec.rollout.horizon);
    spec.rollout.check_horizon(horizon).map_err(ForecastError::Invalid)?;
    Ok(ForecastOptions {
        mode,
        horizon,
        return_frames: return_frames.unwrap_or(true),
        output_size: output_size.unwrap_or(OutputSize::Model),
    })
}

fn parse_points(v: &serde_json::Value, history: usize) -> Result<Vec<[f64; 2]>, ForecastError> {
    let shape_err = || ForecastError::Invalid(format!("points must be {history} pairs [x, y] in input pixels"));
    let arr = v.as_array().ok_or_else(shape_err)?;
    if arr.len() != history {
        return Err(ForecastError::Invalid(format!(
            "expected {history} points, got {}",
            arr.len()
        )));
    }
    arr.iter()
        .enumerate()
        .map(|(i, p)| {
            let xy = p.as_array().filter(|a| a.len() == 2).ok_or_else(shape_err)?;
            let num = |j: usize| {
                xy[j]
                    .as_f64()
                    .ok_or_else(|| ForecastError::Invalid(format!("points[{i}][{j}] is not a number: {}", xy[j])))
            };
            Ok([num(0)?, num(1)?])
        })
        .collect()
}

/// A number for an error message: plain when short, in exponent form when huge (1e308 would print
/// as 309 digits).
fn shown(x: f64) -> String {
    if x.abs() < 1e9 {
        format!("{x}")
    } else {
        format!("{x:e}")
    }
}

/// A client's text for an error message, cut to 40 characters.
/// A frame sent as base64 text (a data URL prefix is accepted); `what` names it in the error.
pub(crate) fn frame_from_base64(what: &str, text: &str) -> Result<Vec<u8>, ForecastError> {
    let text = text.split_once("base64,").map(|(_, b)| b).unwrap_or(text);
    base64::engine::general_purpose::STANDARD
        .decode(text.trim())
        .map_err(|e| ForecastError::Invalid(format!("{what} is not valid base64: {e}")))
}

fn clipped(t: &str) -> String {
    let t = t.trim();
    match t.char_indices().nth(40) {
        Some((i, _)) => format!("{}...", &t[..i]),
        None => t.to_string(),
    }
}

/// Decodes, checks and resizes the frames; checks and normalises the points.
pub fn build(spec: &InputSpec, raw: RawRequest) -> Result<ForecastInput, ForecastError> {
    let RawRequest {
        frames,
        points,
        options,
    } = raw;
    if frames.len() != spec.rollout.history {
        return Err(ForecastError::Invalid(format!(
            "expected {} frames, got {}",
            spec.rollout.history,
            frames.len()
        )));
    }
    let points = parse_points(&points, spec.rollout.history)?;
    // Every frame's container walked whole first (a cut-short file refused) and its size taken
    // from the header: nothing is decoded for a request that will be refused.
    for (i, bytes) in frames.iter().enumerate() {
        check_frame(spec, i, bytes, options.output_size)?;
    }
    let mut images = Vec::with_capacity(frames.len());
    for (i, bytes) in frames.iter().enumerate() {
        images.push(decode_checked(i, bytes)?);
    }
    let (w, h) = images[0].dimensions();
    if let Some((i, img)) = images.iter().enumerate().find(|(_, img)| img.dimensions() != (w, h)) {
        return Err(ForecastError::Invalid(format!(
            "frames differ in size: frame 0 is {w}x{h}, frame {i} is {}x{}",
            img.width(),
            img.height()
        )));
    }
    let norm = points
        .iter()
        .enumerate()
        .map(|(i, &p)| normalise_point(i, p, (w, h)))
        .collect::<Result<Vec<_>, _>>()?;
    let plane = 3 * spec.side * spec.side;
    let mut data = vec![0f32; spec.rollout.history * plane];
    for (i, img) in images.into_iter().enumerate() {
        data[i * plane..(i + 1) * plane].copy_from_slice(&model_plane(spec, img));
    }
    Ok(ForecastInput {
        frames: data,
        points: norm,
        input_size: (w, h),
        options,
    })
}

/// Frame `i` checked from its container alone (complete, within the pixel limits, not too small),
/// before anything is decoded; its (width, height).
pub(crate) fn check_frame(
    spec: &InputSpec,
    i: usize,
    bytes: &[u8],
    output_size: OutputSize,
) -> Result<(u32, u32), ForecastError> {
    if bytes.is_empty() {
        return Err(ForecastError::Invalid(format!("frame {i} is empty")));
    }
    let (w, h) = crate::data::frame_file::check_complete(bytes)
        .map_err(|e| ForecastError::Invalid(format!("frame {i}: {e}")))?;
    let pixels = w as u64 * h as u64;
    if pixels > spec.max_frame_pixels {
        return Err(ForecastError::FrameTooLarge(format!(
            "frame {i} is {w}x{h} = {pixels} pixels, over the limit of {} pixels (--max-frame-pixels)",
            spec.max_frame_pixels
        )));
    }
    if w < MIN_FRAME_SIDE || h < MIN_FRAME_SIDE {
        return Err(ForecastError::Invalid(format!(
            "frame {i} is {w}x{h}; frames must be at least {MIN_FRAME_SIDE} pixels on each side"
        )));
    }
    if output_size == OutputSize::Input && pixels > spec.max_output_pixels {
        return Err(ForecastError::Invalid(format!(
            "output_size=input would return frames of {w}x{h} = {pixels} pixels, over the limit of {} \
             (--max-output-pixels); ask for output_size=model",
            spec.max_output_pixels
        )));
    }
    Ok((w, h))
}

/// Decodes frame `i`, already passed by `check_frame`.
pub(crate) fn decode_checked(i: usize, bytes: &[u8]) -> Result<image::RgbImage, ForecastError> {
    image::load_from_memory(bytes)
        .map(|img| img.to_rgb8())
        .map_err(|e| ForecastError::Invalid(format!("frame {i}: cannot be decoded: {e}")))
}

/// Point `i` in pixels of a `size` frame, checked (finite, inside) and normalised.
pub(crate) fn normalise_point(i: usize, [x, y]: [f64; 2], (w, h): (u32, u32)) -> Result<[f32; 2], ForecastError> {
    if !x.is_finite() || !y.is_finite() {
        return Err(ForecastError::Invalid(format!("points[{i}] is not finite")));
    }
    if x < 0.0 || y < 0.0 || x > w as f64 || y > h as f64 {
        return Err(ForecastError::Invalid(format!(
            "points[{i}] = [{}, {}] lies outside the {w}x{h} frame",
            shown(x),
            shown(y)
        )));
    }
    Ok([(x / w as f64) as f32, (y / h as f64) as f32])
}

/// A decoded frame as the model's input: resized to the model side, [3, side, side] in [0, 1].
pub(crate) fn model_plane(spec: &InputSpec, img: image::RgbImage) -> Vec<f32> {
    let mut plane = vec![0f32; 3 * spec.side * spec.side];
    let rgb = crate::data::reader::resize_to_model(img, spec.side);
    crate::data::reader::hwc_to_chw(rgb.as_raw(), &mut plane);
    plane
}

//! The forecast response: trajectory in input pixels and normalised, frames as base64 PNG.

use base64::Engine;
use serde::Serialize;

use super::input::{ForecastOptions, OutputSize};
use super::worker::{ChunkOutput, ForecastOutput, StageTimings};

#[derive(Debug, Clone, Serialize)]
pub(crate) struct ModelIdentity {
    pub(crate) preset: String,
    /// sha256 over the weights files' own sha256 values (in file-name order); null when untrained.
    pub(crate) weights_sha256: Option<String>,
    pub(crate) files: Vec<WeightsFile>,
    /// False when the server runs a randomly initialised model because no trained weights were found.
    pub(crate) trained: bool,
}

#[derive(Debug, Clone, Serialize)]
pub(crate) struct WeightsFile {
    pub(crate) file: String,
    pub(crate) sha256: String,
}

#[derive(Debug, Clone, Serialize)]
pub(crate) struct Size {
    pub(crate) width: u32,
    pub(crate) height: u32,
}

#[derive(Debug, Clone, Serialize)]
pub(crate) struct TrajectoryPoint {
    /// 1-based future step (t + step).
    pub(crate) step: usize,
    /// Input-frame pixels, origin top-left.
    pub(crate) x: f64,
    pub(crate) y: f64,
    pub(crate) x_norm: f64,
    pub(crate) y_norm: f64,
}

#[derive(Debug, Clone, Serialize)]
pub(crate) struct FrameOut {
    pub(crate) step: usize,
    pub(crate) width: u32,
    pub(crate) height: u32,
    pub(crate) png_base64: String,
}

#[derive(Debug, Clone, Serialize)]
pub(crate) struct TimingsMs {
    pub(crate) queue: f64,
    pub(crate) encode: f64,
    pub(crate) rollout: f64,
    pub(crate) decode: f64,
    /// Arrival to response, including input decoding and PNG encoding.
    pub(crate) total: f64,
}

#[derive(Debug, Clone, Serialize)]
pub(crate) struct ForecastResponse {
    pub(crate) model: ModelIdentity,
    pub(crate) mode: String,
    pub(crate) horizon: usize,
    pub(crate) input_size: Size,
    pub(crate) trajectory: Vec<TrajectoryPoint>,
    /// Absent when return_frames is false.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(crate) frames: Option<Vec<FrameOut>>,
    pub(crate) batch_size: usize,
    /// History steps of this request's batch encoded now and taken from the step cache.
    pub(crate) history_steps: crate::model::step_cache::StepCounts,
    pub(crate) timings_ms: TimingsMs,
}

pub(crate) fn timings_ms(t: &StageTimings, total_ms: f64) -> TimingsMs {
    TimingsMs {
        queue: t.queue_ms,
        encode: t.encode_ms,
        rollout: t.rollout_ms,
        decode: t.decode_ms,
        total: total_ms,
    }
}

/// Builds the response; PNG encoding happens here, off the model thread.
/// `input_size` and `options` are the request's: all the response needs of it, so the request's
/// decoded frames can move into the queue instead of being copied.
pub(crate) fn build_response(
    model: &ModelIdentity,
    input_size: (u32, u32),
    options: &ForecastOptions,
    out: &ForecastOutput,
) -> anyhow::Result<ForecastResponse> {
    let mut response = response_without_frames(model, input_size, options, out);
    response.frames = match &out.frames {
        None => None,
        Some(frames) => Some(frames_out(frames, 0, out.side, options, input_size)?),
    };
    Ok(response)
}

/// Frames `first_step..` of a forecast as base64 PNG at the size `options` asks for.
fn frames_out(
    frames: &[Vec<u8>],
    first_step: usize,
    side: usize,
    options: &ForecastOptions,
    input_size: (u32, u32),
) -> anyhow::Result<Vec<FrameOut>> {
    images(frames, side, options, input_size)?
        .iter()
        .enumerate()
        .map(|(j, img)| {
            Ok(FrameOut {
                step: first_step + j + 1,
                width: img.width(),
                height: img.height(),
                png_base64: base64::engine::general_purpose::STANDARD.encode(encode_png(img)?),
            })
        })
        .collect()
}

/// The forecast's frames as images at the size `options` asks for, step 1 first; `None` when the
/// forecast has none. The service sends them as base64 PNG, the offline forecast writes PNG files.
pub(crate) fn frame_images(
    out: &ForecastOutput,
    options: &ForecastOptions,
    input_size: (u32, u32),
) -> anyhow::Result<Option<Vec<image::RgbImage>>> {
    out.frames
        .as_ref()
        .map(|frames| images(frames, out.side, options, input_size))
        .transpose()
}

fn images(
    frames: &[Vec<u8>],
    side: usize,
    options: &ForecastOptions,
    input_size: (u32, u32),
) -> anyhow::Result<Vec<image::RgbImage>> {
    let (w, h) = input_size;
    let side = side as u32;
    frames
        .iter()
        .map(|rgb| {
            let img = image::RgbImage::from_raw(side, side, rgb.clone())
                .ok_or_else(|| anyhow::anyhow!("frame buffer has the wrong size"))?;
            Ok(match options.output_size {
                OutputSize::Model => img,
                OutputSize::Input => image::imageops::resize(&img, w, h, image::imageops::FilterType::CatmullRom),
            })
        })
        .collect()
}

/// Normalised points of steps `first_step..` in input pixels and normalised.
fn trajectory(points: &[[f32; 2]], first_step: usize, input_size: (u32, u32)) -> Vec<TrajectoryPoint> {
    let (w, h) = input_size;
    points
        .iter()
        .enumerate()
        .map(|(j, p)| TrajectoryPoint {
            step: first_step + j + 1,
            x: p[0] as f64 * w as f64,
            y: p[1] as f64 * h as f64,
            x_norm: p[0] as f64,
            y_norm: p[1] as f64,
        })
        .collect()
}

/// The response with its trajectory and identity, and no frames.
pub(crate) fn response_without_frames(
    model: &ModelIdentity,
    input_size: (u32, u32),
    options: &ForecastOptions,
    out: &ForecastOutput,
) -> ForecastResponse {
    let (w, h) = input_size;
    ForecastResponse {
        model: model.clone(),
        mode: options.mode.as_str().to_string(),
        horizon: options.horizon,
        input_size: Size { width: w, height: h },
        trajectory: trajectory(&out.points, 0, input_size),
        frames: None,
        batch_size: out.batch_size,
        history_steps: out.steps,
        timings_ms: timings_ms(&out.timings, 0.0),
    }
}

/// One line of a streamed forecast (`Accept: application/x-ndjson`): a chunk's steps, the totals
/// at the end, or an error after the first line.
#[derive(Debug, Clone, Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub(crate) enum StreamLine {
    /// Steps of one chunk, sent as soon as they are predicted and decoded.
    Chunk {
        /// 1-based chunk number.
        chunk: usize,
        trajectory: Vec<TrajectoryPoint>,
        #[serde(skip_serializing_if = "Option::is_none")]
        frames: Option<Vec<FrameOut>>,
        /// The batch's stages so far; `total` is the time since the request arrived.
        timings_ms: TimingsMs,
    },
    /// The last line: the response without its trajectory and frames (the chunks carried them).
    Done {
        model: ModelIdentity,
        mode: String,
        horizon: usize,
        input_size: Size,
        batch_size: usize,
        history_steps: crate::model::step_cache::StepCounts,
        timings_ms: TimingsMs,
    },
    /// A failure after the first line (the status is already 200): the API's error shape.
    Error { error: String, error_type: String },
}

/// The stream line of one chunk (PNG encoding happens here, off the model thread).
pub(crate) fn chunk_line(
    chunk: &ChunkOutput,
    chunk_len: usize,
    options: &ForecastOptions,
    input_size: (u32, u32),
    since_arrival_ms: f64,
) -> anyhow::Result<StreamLine> {
    let frames = match (&chunk.frames, options.return_frames) {
        (Some(frames), true) => Some(frames_out(frames, chunk.first_step, chunk.side, options, input_size)?),
        _ => None,
    };
    Ok(StreamLine::Chunk {
        chunk: chunk.first_step / chunk_len.max(1) + 1,
        trajectory: trajectory(&chunk.points, chunk.first_step, input_size),
        frames,
        timings_ms: timings_ms(&chunk.timings, since_arrival_ms),
    })
}

/// The last stream line of a finished forecast.
pub(crate) fn done_line(
    model: &ModelIdentity,
    (width, height): (u32, u32),
    options: &ForecastOptions,
    out: &ForecastOutput,
    timings_ms: TimingsMs,
) -> StreamLine {
    StreamLine::Done {
        model: model.clone(),
        mode: options.mode.as_str().to_string(),
        horizon: options.horizon,
        input_size: Size { width, height },
        batch_size: out.batch_size,
        history_steps: out.steps,
        timings_ms,
    }
}

pub(crate) fn encode_png(img: &image::RgbImage) -> anyhow::Result<Vec<u8>> {
    let mut buf = std::io::Cursor::new(Vec::new());
    img.write_to(&mut buf, image::ImageFormat::Png)?;
    Ok(buf.into_inner())
}

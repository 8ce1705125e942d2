//! The model worker: one dedicated OS thread owns the model and runs whole batches.
//!
//! A dedicated thread rather than tokio's blocking pool, so that candle's rayon threads do not
//! compete with other blocking tasks for the cores.

use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use candle_core::Tensor;
use tokio::sync::{mpsc, oneshot};

use super::error::ForecastError;
use super::input::ForecastInput;
use crate::model::step_cache::{StepCache, StepCounts};
use crate::model::weights::first_non_finite;
use crate::model::{LatentState, RolloutMode, WorldModel};

/// Seconds spent in each stage of a batch.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub(crate) struct StageTimings {
    pub(crate) queue_ms: f64,
    pub(crate) encode_ms: f64,
    pub(crate) rollout_ms: f64,
    pub(crate) decode_ms: f64,
}

/// One request's forecast, as the model thread hands it back.
#[derive(Debug, Clone)]
pub struct ForecastOutput {
    /// `[horizon]` normalised points.
    pub points: Vec<[f32; 2]>,
    /// `[horizon]` RGB8 frames of side x side, when asked for.
    pub(crate) frames: Option<Vec<Vec<u8>>>,
    pub(crate) side: usize,
    pub(crate) timings: StageTimings,
    pub(crate) batch_size: usize,
    /// History steps of the whole batch encoded now / taken from the step cache.
    pub(crate) steps: StepCounts,
}

pub(crate) struct Job {
    pub(crate) input: ForecastInput,
    pub(crate) reply: oneshot::Sender<Result<ForecastOutput, ForecastError>>,
    /// A streaming request's chunks, each sent as soon as it is predicted and decoded (before the
    /// whole forecast goes to `reply`).
    pub(crate) progress: Option<mpsc::UnboundedSender<ChunkOutput>>,
    pub(crate) enqueued: Instant,
}

/// Steps `first_step..first_step + points.len()` (0-based) of one request's forecast.
#[derive(Debug, Clone)]
pub(crate) struct ChunkOutput {
    pub(crate) first_step: usize,
    /// Normalised points of the chunk's steps.
    pub(crate) points: Vec<[f32; 2]>,
    /// RGB8 frames of side x side, when asked for.
    pub(crate) frames: Option<Vec<Vec<u8>>>,
    pub(crate) side: usize,
    /// The batch's time so far (queue time not yet filled in).
    pub(crate) timings: StageTimings,
}

pub(crate) type Batch = Vec<Job>;

/// Starts the worker thread. `alive` turns false if the thread ever ends. `step_cache` clips are
/// remembered across requests (`model::step_cache`; 0 turns it off).
pub(crate) fn spawn(
    model: WorldModel,
    mut batches: mpsc::Receiver<Batch>,
    alive: Arc<AtomicBool>,
    step_cache: usize,
) -> std::io::Result<std::thread::JoinHandle<()>> {
    std::thread::Builder::new().name("surgwam-model".into()).spawn(move || {
        let mut cache = StepCache::new(step_cache);
        while let Some(batch) = batches.blocking_recv() {
            let started = Instant::now();
            let inputs: Vec<&ForecastInput> = batch.iter().map(|j| &j.input).collect();
            let mut send_chunk = |first: usize, end: usize, so_far: &PartialForecast| {
                for (i, job) in batch.iter().enumerate() {
                    let Some(progress) = &job.progress else { continue };
                    let end = end.min(job.input.options.horizon);
                    if first >= end {
                        continue;
                    }
                    let mut timings = so_far.timings;
                    timings.queue_ms = started.duration_since(job.enqueued).as_secs_f64() * 1e3;
                    let _ = progress.send(ChunkOutput {
                        first_step: first,
                        points: so_far.points[i][first..end].to_vec(),
                        frames: so_far.frames.as_ref().map(|f| f[i][first..end].to_vec()),
                        side: so_far.side,
                        timings,
                    });
                }
            };
            let result = std::panic::catch_unwind(AssertUnwindSafe(|| {
                run_batch_each(&model, &inputs, Some(&mut cache), &mut send_chunk)
            }));
            if result.is_err() {
                // A panic may have left the cache half-updated; start clean.
                cache = StepCache::new(step_cache);
            }
            let result = match result {
                Ok(Ok(outs)) => Ok(outs),
                Ok(Err(e)) => Err(match e.downcast::<ForecastError>() {
                    Ok(known) => known,
                    Err(e) => ForecastError::Model(format!("model failed: {e:#}")),
                }),
                Err(_) => Err(ForecastError::Model("model panicked on this batch".into())),
            };
            let n = batch.len();
            match result {
                Ok(outs) => {
                    for (job, mut out) in batch.into_iter().zip(outs) {
                        out.timings.queue_ms = started.duration_since(job.enqueued).as_secs_f64() * 1e3;
                        out.batch_size = n;
                        let _ = job.reply.send(Ok(out));
                    }
                }
                Err(e) => {
                    tracing::error!(error = %e, batch = n, "batch failed");
                    for job in batch {
                        let _ = job.reply.send(Err(e.clone()));
                    }
                }
            }
        }
        alive.store(false, Ordering::SeqCst);
    })
}

/// The error for NaN or infinity in the model's `what`: the weights are damaged or diverged.
fn non_finite(what: &str) -> ForecastError {
    ForecastError::NonFinite(format!(
        "the model produced non-finite values in its {what}: its weights are damaged or diverged; \
         nothing is returned rather than a wrong forecast"
    ))
}

/// Runs requests of one mode as one batch: the longest horizon asked for, each request then keeping
/// its own prefix (a chunked rollout's first steps do not depend on how far it goes on). With a
/// cache, history clips seen in earlier requests are not encoded again.
pub fn run_batch(
    model: &WorldModel,
    inputs: &[&ForecastInput],
    cache: Option<&mut StepCache>,
) -> anyhow::Result<Vec<ForecastOutput>> {
    run_batch_each(model, inputs, cache, &mut |_, _, _| {})
}

/// A batch's forecast as far as it has got: every request's points and frames of the steps so far.
pub(crate) struct PartialForecast {
    /// `[request][step]` normalised points.
    pub(crate) points: Vec<Vec<[f32; 2]>>,
    /// `[request][step]` RGB8 frames, when any request asks for frames.
    pub(crate) frames: Option<Vec<Vec<Vec<u8>>>>,
    pub(crate) side: usize,
    pub(crate) timings: StageTimings,
}

/// `run_batch`, calling `on_chunk(first, end, so_far)` each time steps `first..end` (0-based) of
/// every request are predicted and decoded: chunk by chunk, each before the next is predicted in a
/// chunked rollout; in chunks of the same length, after the one forward, in a one-shot prediction.
/// Streamed and whole forecasts come from this one path, so they are the same numbers.
pub(crate) fn run_batch_each(
    model: &WorldModel,
    inputs: &[&ForecastInput],
    cache: Option<&mut StepCache>,
    on_chunk: &mut dyn FnMut(usize, usize, &PartialForecast),
) -> anyhow::Result<Vec<ForecastOutput>> {
    let dev = model.device().clone();
    let cfg = &model.cfg;
    let (k, side) = (cfg.rollout.history, cfg.encoder.image_size);
    let b = inputs.len();
    let mode: RolloutMode = inputs[0].options.mode;
    anyhow::ensure!(
        inputs.iter().all(|i| i.options.mode == mode),
        "a batch must hold one mode"
    );
    let horizon = inputs
        .iter()
        .map(|i| i.options.horizon)
        .max()
        .unwrap_or(cfg.rollout.horizon);

    let frames: Vec<f32> = inputs.iter().flat_map(|i| i.frames.iter().copied()).collect();
    let frames = Tensor::from_vec(frames, (b, k, 3, side, side), &dev)?;
    let points: Vec<f32> = inputs.iter().flat_map(|i| i.points.iter().flat_map(|p| *p)).collect();
    let points = Tensor::from_vec(points, (b, k, 2), &dev)?;

    let t0 = Instant::now();
    let (history, steps) = match cache {
        Some(cache) => model.encode_history_cached(&frames, &points, cache)?,
        None => (
            model.encode_history(&frames, &points)?,
            StepCounts {
                encoded: b * k,
                reused: 0,
            },
        ),
    };
    metrics::counter!("surgwam_history_steps_total", "source" => "encoded").increment(steps.encoded as u64);
    metrics::counter!("surgwam_history_steps_total", "source" => "cache").increment(steps.reused as u64);
    let t1 = Instant::now();
    let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
    let want_frames = inputs.iter().any(|i| i.options.return_frames);
    let last_frame = frames.narrow(1, k - 1, 1)?.squeeze(1)?;
    let mut so_far = PartialForecast {
        points: vec![Vec::with_capacity(horizon); b],
        frames: want_frames.then(|| vec![Vec::with_capacity(horizon); b]),
        side,
        timings: StageTimings {
            encode_ms: ms(t1 - t0),
            ..StageTimings::default()
        },
    };
    let chunk = cfg.rollout.chunk;
    let mut failure: Option<ForecastError> = None;
    let mut predicted_at = t1;
    let mut on_predicted = |pred: &LatentState| -> candle_core::Result<()> {
        let predicted = Instant::now();
        so_far.timings.rollout_ms += ms(predicted - predicted_at);
        if first_non_finite(&pred.points)?.is_some() {
            failure = Some(non_finite("predicted trajectory"));
            candle_core::bail!("non-finite prediction");
        }
        // The frames are clamped to [0, 1] after decoding, which would hide a NaN: check the latents.
        if first_non_finite(&pred.grids()?)?.is_some() {
            failure = Some(non_finite("predicted latents"));
            candle_core::bail!("non-finite prediction");
        }
        let n = pred.steps()?;
        for start in (0..n).step_by(chunk) {
            let len = chunk.min(n - start);
            let part = pred.narrow_steps(start, len)?;
            let decode_started = Instant::now();
            // The forecast step of this part's first frame (the composer reads how far ahead it is).
            let first_step = so_far.points[0].len();
            for (i, p) in part.points.to_vec3::<f32>()?.into_iter().enumerate() {
                so_far.points[i].extend(p.into_iter().map(|p| [p[0], p[1]]));
            }
            if let Some(frames) = &mut so_far.frames {
                let rgb = (model.render(&part, &history, &last_frame, first_step)? * 255.0)?
                    .round()?
                    .clamp(0f32, 255f32)?
                    .to_dtype(candle_core::DType::U8)?
                    // [b, len, 3, s, s] -> [b, len, s, s, 3]
                    .permute((0, 1, 3, 4, 2))?
                    .contiguous()?;
                for (i, frames) in frames.iter_mut().enumerate() {
                    for j in 0..len {
                        frames.push(rgb.get(i)?.get(j)?.flatten_all()?.to_vec1::<u8>()?);
                    }
                }
            }
            so_far.timings.decode_ms += ms(decode_started.elapsed());
            let first = so_far.points[0].len() - len;
            on_chunk(first, first + len, &so_far);
        }
        predicted_at = Instant::now();
        Ok(())
    };
    let rolled = model.rollout_each(&history, mode, horizon, &mut on_predicted);
    if let Some(e) = failure {
        return Err(e.into());
    }
    rolled?;
    let timings = so_far.timings;

    let mut outs = Vec::with_capacity(b);
    let mut frames = so_far.frames.map(|f| f.into_iter());
    for (i, input) in inputs.iter().enumerate() {
        let h = input.options.horizon;
        let own_frames = frames.as_mut().and_then(|f| f.next());
        let frames = match own_frames {
            Some(mut f) if input.options.return_frames => {
                f.truncate(h);
                Some(f)
            }
            _ => None,
        };
        let mut points = std::mem::take(&mut so_far.points[i]);
        points.truncate(h);
        outs.push(ForecastOutput {
            points,
            frames,
            side,
            timings,
            batch_size: b,
            steps,
        });
    }
    Ok(outs)
}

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
use crate::model::{RolloutMode, WorldModel};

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
    pub(crate) enqueued: Instant,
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
            let result = std::panic::catch_unwind(AssertUnwindSafe(|| run_batch(&model, &inputs, Some(&mut cache))));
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
    let future = model.rollout(&history, mode, horizon)?;
    if first_non_finite(&future.points)?.is_some() {
        return Err(non_finite("predicted trajectory").into());
    }
    // The frames are clamped to [0, 1] after decoding, which would hide a NaN: check the latents.
    if first_non_finite(&future.grids()?)?.is_some() {
        return Err(non_finite("predicted latents").into());
    }
    let pred_points = future.points.to_vec3::<f32>()?;
    let t2 = Instant::now();
    let decoded = if inputs.iter().any(|i| i.options.return_frames) {
        let last_frame = frames.narrow(1, k - 1, 1)?.squeeze(1)?;
        let rgb = (model.render(&future, &history, &last_frame)? * 255.0)?
            .round()?
            .clamp(0f32, 255f32)?
            .to_dtype(candle_core::DType::U8)?;
        // [b, h, 3, s, s] -> [b, h, s, s, 3]
        Some(rgb.permute((0, 1, 3, 4, 2))?.contiguous()?)
    } else {
        None
    };
    let t3 = Instant::now();
    let ms = |a: Instant, b: Instant| b.duration_since(a).as_secs_f64() * 1e3;
    let timings = StageTimings {
        queue_ms: 0.0,
        encode_ms: ms(t0, t1),
        rollout_ms: ms(t1, t2),
        decode_ms: ms(t2, t3),
    };

    let mut outs = Vec::with_capacity(b);
    for (i, input) in inputs.iter().enumerate() {
        let h = input.options.horizon;
        let frames = match (&decoded, input.options.return_frames) {
            (Some(rgb), true) => Some(
                (0..h)
                    .map(|j| rgb.get(i)?.get(j)?.flatten_all()?.to_vec1::<u8>())
                    .collect::<candle_core::Result<Vec<_>>>()?,
            ),
            _ => None,
        };
        let points = pred_points[i][..h].iter().map(|p| [p[0], p[1]]).collect();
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

//! Evaluation metrics, pinned to written definitions (docs/METRICS.md) and checked against reference
//! implementations (tests/eval_metrics.rs, fixtures from tools/make_metric_fixtures.py).
//!
//! - [`image_metrics`]: PSNR (data range 1) and SSIM in named variants ([`SsimVariant`](image_metrics::SsimVariant)).
//! - [`lpips`]: LPIPS v0.1, AlexNet trunk, in candle; weights come from a user-supplied file, and without
//!   one the metric is [`lpips::LpipsStatus::Unavailable`], never zero.
//! - [`trajectory_metrics`](mod@trajectory_metrics): ADE, FDE, discrete Fréchet, symmetric Hausdorff, path-length error, and the
//!   paper's segments / the benchmark's horizons ([`SEGMENTS`], [`trajectory_metrics::HORIZONS`]).
//! - [`resize`]: the bicubic upsample used by `--score-at original`.
//! - [`baselines`]: constant velocity, copy-last and the nearest-neighbour baseline, per segment.
//! - [`report`] / [`settings`] / [`run`] / [`results`] / [`table`] / [`outputs`] / `figures`: `surgwam eval`, the
//!   evaluation pipeline (docs/EVALUATION.md): `run` predicts and scores each row into `results`,
//!   which `table`, `outputs` and `figures` read; rows, segments, horizons, difficulty breakdown, files and figures.
//! - `paired`: the chunked rollout against each row the bar names, per clip, with bootstrap intervals.
//! - [`score`]: `surgwam score`, the same image metrics for any pair, folders or eval predictions.
//! - [`shard`]: `surgwam eval --shard I/N` and `surgwam eval merge`, one evaluation split across processes.
//!
//! Images are planar RGB (CHW) `f32` in [0, 1], as [`ImageView`](image_metrics::ImageView) / [`ImageF32`] or candle tensors shaped
//! `[3, H, W]` or `[N, 3, H, W]`. Metric arithmetic runs in `f64` except LPIPS (candle, `f32`).

pub mod baselines;
pub(crate) mod figures;
mod floats;
pub mod image_metrics;
pub mod lpips;
pub mod outputs;
pub(crate) mod paired;
pub mod report;
pub mod resize;
pub mod results;
pub mod run;
pub mod score;
pub mod settings;
pub mod shard;
pub mod table;
pub mod trajectory_metrics;

pub(crate) use image_metrics::psnr_tensor;
pub use image_metrics::ImageF32;
pub(crate) use trajectory_metrics::HORIZONS;
pub use trajectory_metrics::SEGMENTS;

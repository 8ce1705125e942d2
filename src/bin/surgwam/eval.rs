//! `surgwam eval` and `surgwam eval merge`: their flags, turned into the library's settings.

use std::path::PathBuf;

use clap::Parser;
use surgwam::data::Split;
use surgwam::eval::image_metrics::SsimVariant;
use surgwam::eval::settings::{EvalSettings, ScoreAt, Shard};
use surgwam::model::{FrameComposition, RolloutMode};

/// Evaluate a model bundle: Table 1 layout, baselines, horizons, difficulty breakdown, figures.
#[derive(Debug, Clone, Parser)]
#[command(name = "surgwam eval")]
pub(crate) struct EvalArgs {
    /// Dataset root in the SurgWMBench layout (manifests/, clips/, ...).
    #[arg(long)]
    data: PathBuf,
    #[arg(long, default_value = "test")]
    split: Split,
    /// Model bundle directory (config.toml, encoder, decoder, predictor_{chunked,oneshot}).
    #[arg(long, env = "SURGWAM_WEIGHTS", default_value = "weights")]
    weights: PathBuf,
    /// Latent cache root: reuse (or build) the encoder latents of the split instead of encoding here.
    #[arg(long)]
    cache: Option<PathBuf>,
    /// Output directory (default `runs/eval-<split>`).
    #[arg(long)]
    out: Option<PathBuf>,
    /// LPIPS weights (safetensors, docs/METRICS.md). Default: weights/lpips_alex.safetensors if it exists.
    #[arg(long, conflicts_with = "no_lpips")]
    lpips: Option<PathBuf>,
    /// Do not compute LPIPS even if the default weights file exists.
    #[arg(long)]
    no_lpips: bool,
    /// SSIM variant (docs/METRICS.md): wang, skimage-default, global, global-pooled.
    #[arg(long, default_value = "wang")]
    ssim: SsimVariant,
    #[arg(long, value_enum, default_value_t = ScoreAt::Model)]
    score_at: ScoreAt,
    /// Evaluate only the first N clips of the split.
    #[arg(long)]
    max_clips: Option<usize>,
    /// Evaluate one deterministic shard I/N (I = 0..N-1) of those clips: the I-th of N contiguous,
    /// near-equal runs in split order. Also writes shard.json, which `surgwam eval merge` combines into
    /// the tables of one whole run.
    #[arg(long)]
    shard: Option<Shard>,
    /// Model rows to evaluate.
    #[arg(long, value_delimiter = ',', default_value = "chunked,oneshot")]
    modes: Vec<RolloutMode>,
    /// Diagnosis rows: the chunked predictor with true latents and / or true points fed back after each
    /// chunk, and the decoder on the true future latents (docs/EVALUATION.md).
    #[arg(long)]
    diagnose: bool,
    /// k of the nearest-neighbour trajectory baseline (fitted on the train split of --data).
    #[arg(long, default_value_t = surgwam::eval::baselines::NeighbourBaseline::DEFAULT_K,
          value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    neighbours: usize,
    /// How forecast latents become frames, overriding the bundle's `decoder.composition`:
    /// direct (the paper), last_frame_residual, or composer (a trained composer.safetensors; docs/EVALUATION.md).
    #[arg(long)]
    composition: Option<FrameComposition>,
    /// Overrides the bundle's `decoder.composition_deadband` (docs/EVALUATION.md).
    #[arg(long)]
    composition_deadband: Option<f32>,
    /// Overrides the bundle's `rollout.ensemble`: how many chunked rollouts, from the history and
    /// from copies with noisy points, are averaged into the forecast (docs/EVALUATION.md).
    #[arg(long, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    ensemble: Option<usize>,
    /// Overrides the bundle's `rollout.ensemble_point_noise`: the standard deviation of the
    /// ensemble's point noise, as a fraction of the frame's side.
    #[arg(long)]
    ensemble_noise: Option<f32>,
    /// Matmul precision: f32, or bf16 weights and products (docs/PERFORMANCE.md, "bf16").
    #[arg(long, value_enum, default_value_t = surgwam::device::Precision::F32)]
    dtype: surgwam::device::Precision,
    /// Clips in the qualitative figure (high-difficulty clips first, in split order).
    #[arg(long, default_value_t = 1)]
    figure_clips: usize,
    /// Leave out clips whose manifest row, annotations or frames are unusable, and list them (in the
    /// table's notes and results.json) instead of failing the run.
    #[arg(long)]
    skip_bad_clips: bool,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

impl From<EvalArgs> for EvalSettings {
    fn from(a: EvalArgs) -> Self {
        EvalSettings {
            data: a.data,
            split: a.split,
            weights: a.weights,
            cache: a.cache,
            lpips: a.lpips,
            no_lpips: a.no_lpips,
            ssim: a.ssim,
            score_at: a.score_at,
            max_clips: a.max_clips,
            shard: a.shard,
            modes: a.modes,
            diagnose: a.diagnose,
            neighbours: a.neighbours,
            composition: a.composition,
            composition_deadband: a.composition_deadband,
            ensemble: a.ensemble,
            ensemble_noise: a.ensemble_noise,
            precision: a.dtype,
            figure_clips: a.figure_clips,
            quiet: a.quiet,
            skip_bad_clips: a.skip_bad_clips,
        }
    }
}

impl EvalArgs {
    pub(crate) fn out_dir(&self) -> PathBuf {
        self.out
            .clone()
            .unwrap_or_else(|| PathBuf::from(format!("runs/eval-{}", self.split)))
    }
}

/// `surgwam eval merge`: combine the outputs of `surgwam eval --shard I/N` into one run's files.
#[derive(Debug, Clone, Parser)]
#[command(name = "surgwam eval merge")]
pub(crate) struct MergeArgs {
    /// Output directories of `surgwam eval --shard I/N`, one per shard, in any order.
    #[arg(required = true)]
    pub(crate) shards: Vec<PathBuf>,
    /// Output directory of the merged run.
    #[arg(long, default_value = "runs/eval-merged")]
    pub(crate) out: PathBuf,
}

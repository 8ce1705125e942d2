//! `surgwam eval`: the paper's Table 1 (and more) for a model bundle on any SurgWMBench-layout split.
//! Conventions and output schemas: docs/EVALUATION.md; metric definitions: docs/METRICS.md.

use std::path::PathBuf;

use clap::Parser;

use super::image_metrics::SsimVariant;
use super::settings::{EvalSettings, ScoreAt};
use crate::data::Split;
use crate::model::RolloutMode;

/// Evaluate a model bundle: Table 1 layout, baselines, horizons, difficulty breakdown, figures.
#[derive(Debug, Clone, Parser)]
#[command(name = "surgwam eval")]
pub struct EvalArgs {
    /// Dataset root in the SurgWMBench layout (manifests/, clips/, ...).
    #[arg(long)]
    pub(crate) data: PathBuf,
    #[arg(long, default_value = "test")]
    pub(crate) split: Split,
    /// Model bundle directory (config.toml, encoder, decoder, predictor_{chunked,oneshot}).
    #[arg(long, env = "SURGWAM_WEIGHTS", default_value = "weights")]
    pub(crate) weights: PathBuf,
    /// Latent cache root: reuse (or build) the encoder latents of the split instead of encoding here.
    #[arg(long)]
    pub(crate) cache: Option<PathBuf>,
    /// Output directory (default `runs/eval-<split>`).
    #[arg(long)]
    pub(crate) out: Option<PathBuf>,
    /// LPIPS weights (safetensors, docs/METRICS.md). Default: weights/lpips_alex.safetensors if it exists.
    #[arg(long, conflicts_with = "no_lpips")]
    pub(crate) lpips: Option<PathBuf>,
    /// Do not compute LPIPS even if the default weights file exists.
    #[arg(long)]
    pub(crate) no_lpips: bool,
    /// SSIM variant (docs/METRICS.md): wang, skimage-default, global, global-pooled.
    #[arg(long, default_value = "wang")]
    pub(crate) ssim: SsimVariant,
    #[arg(long, value_enum, default_value_t = ScoreAt::Model)]
    pub(crate) score_at: ScoreAt,
    /// Evaluate only the first N clips of the split.
    #[arg(long)]
    pub(crate) max_clips: Option<usize>,
    /// Evaluate one deterministic shard I/N (I = 0..N-1) of those clips: the I-th of N contiguous,
    /// near-equal runs in split order. Also writes shard.json, which `surgwam eval merge` combines into
    /// the tables of one whole run.
    #[arg(long)]
    pub(crate) shard: Option<super::settings::Shard>,
    /// Model rows to evaluate.
    #[arg(long, value_delimiter = ',', default_value = "chunked,oneshot")]
    pub(crate) modes: Vec<RolloutMode>,
    /// Diagnosis rows: the chunked predictor with true latents and / or true points fed back after each
    /// chunk, and the decoder on the true future latents (docs/EVALUATION.md).
    #[arg(long)]
    pub(crate) diagnose: bool,
    /// k of the nearest-neighbour trajectory baseline (fitted on the train split of --data).
    #[arg(long, default_value_t = crate::eval::baselines::NeighbourBaseline::DEFAULT_K,
          value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    pub(crate) neighbours: usize,
    /// How forecast latents become frames, overriding the bundle's `decoder.composition`:
    /// direct (the paper) or last_frame_residual (docs/EVALUATION.md).
    #[arg(long)]
    pub(crate) composition: Option<crate::model::FrameComposition>,
    /// Overrides the bundle's `decoder.composition_deadband` (docs/EVALUATION.md).
    #[arg(long)]
    pub(crate) composition_deadband: Option<f32>,
    /// Clips in the qualitative figure (high-difficulty clips first, in split order).
    #[arg(long, default_value_t = 1)]
    pub(crate) figure_clips: usize,
    /// No progress bar.
    #[arg(long)]
    pub(crate) quiet: bool,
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
            figure_clips: a.figure_clips,
            quiet: a.quiet,
        }
    }
}

impl EvalArgs {
    pub(crate) fn out_dir(&self) -> PathBuf {
        self.out
            .clone()
            .unwrap_or_else(|| PathBuf::from(format!("runs/eval-{}", self.split.as_str())))
    }
}

/// Runs the evaluation on `device`, writes every output file and prints the tables.
pub fn run(args: EvalArgs, device: &candle_core::Device) -> anyhow::Result<()> {
    let out = args.out_dir();
    let eval = super::run::evaluate(&args.into(), &out, device)?;
    report(&eval, &out)
}

/// `surgwam eval merge`: combine the outputs of `surgwam eval --shard I/N` into one run's files.
#[derive(Debug, Clone, Parser)]
#[command(name = "surgwam eval merge")]
pub struct MergeArgs {
    /// Output directories of `surgwam eval --shard I/N`, one per shard, in any order.
    #[arg(required = true)]
    pub(crate) shards: Vec<PathBuf>,
    /// Output directory of the merged run.
    #[arg(long, default_value = "runs/eval-merged")]
    pub(crate) out: PathBuf,
}

/// Merges the shards, writes every output file and prints the tables.
pub fn merge(args: MergeArgs) -> anyhow::Result<()> {
    let eval = super::shard::merge(&args.shards)?;
    eprintln!(
        "merged {} shards ({} clips); figures are not merged: each is in the output of the shard that held its clip",
        args.shards.len(),
        eval.clips.len()
    );
    report(&eval, &args.out)
}

fn report(eval: &super::results::Evaluation, out: &std::path::Path) -> anyhow::Result<()> {
    let written = super::outputs::write_all(eval, out)?;
    print!("{}", super::table::render_text(eval));
    println!();
    for p in written {
        eprintln!("wrote {}", p.display());
    }
    eprintln!(
        "evaluated {} clips in {:.1} s ({:.2} s per clip)",
        eval.clips.len(),
        eval.wall_s,
        eval.wall_s / eval.clips.len().max(1) as f64
    );
    Ok(())
}

//! The settings of an evaluation, apart from the command line that fills them in.

use std::ops::Range;
use std::path::PathBuf;

use super::image_metrics::SsimVariant;
use crate::data::Split;
use crate::model::RolloutMode;

/// Where images are scored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ScoreAt {
    /// At the model's square resolution, against the anchor frames resized by the data layer's rule.
    Model,
    /// At the clip's original size: predictions upsampled (bicubic), truth read from the frame files.
    Original,
}

impl ScoreAt {
    pub(crate) fn as_str(self) -> &'static str {
        match self {
            ScoreAt::Model => "model",
            ScoreAt::Original => "original",
        }
    }
}

/// What `surgwam eval` evaluates and how: the plain settings its flags turn into (the
/// binary's `EvalArgs`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EvalSettings {
    /// Dataset root in the SurgWMBench layout (manifests/, clips/, ...).
    pub data: PathBuf,
    /// The split to evaluate.
    pub split: Split,
    /// Model bundle directory (config.toml, encoder, decoder, predictor_{chunked,oneshot}).
    pub weights: PathBuf,
    /// Latent cache root: reuse (or build) the encoder latents of the split instead of encoding here.
    pub cache: Option<PathBuf>,
    /// LPIPS weights (safetensors, docs/METRICS.md). Default: weights/lpips_alex.safetensors if it exists.
    pub lpips: Option<PathBuf>,
    /// Do not compute LPIPS even if the default weights file exists.
    pub no_lpips: bool,
    /// SSIM variant (docs/METRICS.md): wang, skimage-default, global, global-pooled.
    pub ssim: SsimVariant,
    /// Where images are scored.
    pub score_at: ScoreAt,
    /// Evaluate only the first N clips of the split.
    pub max_clips: Option<usize>,
    /// Evaluate only this shard of those clips (`eval merge` combines the shards).
    pub shard: Option<Shard>,
    /// Model rows to evaluate.
    pub modes: Vec<RolloutMode>,
    /// Diagnosis rows: the chunked predictor with true latents and / or true points fed back after each
    /// chunk, and the decoder on the true future latents (docs/EVALUATION.md).
    pub diagnose: bool,
    /// k of the nearest-neighbour trajectory baseline (fitted on the train split of --data).
    pub neighbours: usize,
    /// How forecast latents become frames, overriding the bundle's `decoder.composition`:
    /// direct (the paper), last_frame_residual or composer (docs/EVALUATION.md).
    pub composition: Option<crate::model::FrameComposition>,
    /// Overrides the bundle's `decoder.composition_deadband` (docs/EVALUATION.md).
    pub composition_deadband: Option<f32>,
    /// Overrides the bundle's `rollout.ensemble`: chunked rollouts averaged into the forecast.
    #[serde(default)]
    pub ensemble: Option<usize>,
    /// Overrides the bundle's `rollout.ensemble_point_noise` (a fraction of the frame's side).
    #[serde(default)]
    pub ensemble_noise: Option<f32>,
    /// Matmul precision of the model (`--dtype`): f32, or bf16 weights and products.
    #[serde(default)]
    pub precision: crate::device::Precision,
    /// Clips in the qualitative figure (high-difficulty clips first, in split order).
    pub figure_clips: usize,
    /// Leave out clips whose annotations or frames are unusable, and report them, instead of failing.
    #[serde(default)]
    pub skip_bad_clips: bool,
    /// No progress bar.
    pub quiet: bool,
}

/// `I/N`: shard I (0-based) of N.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Shard {
    /// This shard, 0-based.
    pub index: usize,
    /// How many shards the evaluation is split into.
    pub count: usize,
}

impl Shard {
    /// The clip indices of this shard among `n` clips: the I-th of N contiguous runs whose lengths
    /// differ by at most one.
    pub fn range(self, n: usize) -> Range<usize> {
        (self.index * n / self.count)..((self.index + 1) * n / self.count)
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl std::str::FromStr for Shard {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let (i, n) = s
            .split_once('/')
            .ok_or_else(|| format!("expected I/N (for example 0/3), got '{s}'"))?;
        let parse = |t: &str, what: &str| {
            t.trim()
                .parse::<usize>()
                .map_err(|_| format!("the shard {what} '{t}' is not a whole number"))
        };
        let (index, count) = (parse(i, "index")?, parse(n, "count")?);
        if count == 0 {
            return Err("the shard count must be at least 1".into());
        }
        if index >= count {
            return Err(format!(
                "shard index {index} is out of range: shards of {count} are 0/{count} .. {}/{count}",
                count - 1
            ));
        }
        Ok(Self { index, count })
    }
}

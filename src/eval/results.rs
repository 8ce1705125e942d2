//! What an evaluation produces: its rows, each clip's predictions and scores, and the finished
//! [`Evaluation`] that the table, the files, the figures and the shard merge read. `run` fills it in.

use std::path::PathBuf;

use super::image_metrics::ImageF32;
use super::lpips::LpipsStatus;
use super::settings::EvalSettings;
use super::trajectory_metrics::Point;
use crate::model::rollout::Feedback;
use crate::model::RolloutMode;

/// The message the tables show for LPIPS when no weights were given.
pub const LPIPS_UNAVAILABLE: &str = "unavailable (no LPIPS weights: pass --lpips FILE; see docs/METRICS.md)";

/// What a row of the table predicts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub(crate) enum RowKind {
    Model(RolloutMode),
    /// The chunked predictor, with the true latents and / or true points of each chunk's steps slid into
    /// the window after it instead of its own predictions (`--diagnose`).
    Feedback(Feedback),
    /// The decoder applied to the encoder's latents of the true frames of anchors 6-20 (`--diagnose`):
    /// the upper bound of every image metric; no trajectory.
    DecoderCeiling,
    /// `p5 + k (p5 - p4)` clipped to the image (the benchmark's baseline); no images.
    ConstantVelocity,
    /// `p5` repeated; no images.
    CopyLast,
    /// The mean future (relative to p5) of the k nearest train-split histories, added to p5
    /// (`eval::baselines::NeighbourBaseline`); no images.
    NearestNeighbour {
        k: usize,
    },
    /// The model's own trajectory prior from the observed history, with no learned residual (the
    /// bundle's neighbour bank, or constant velocity), not clipped like the model rows: what the
    /// rollouts forecast if their trajectory heads output zero; no images.
    TrajectoryPrior,
    /// Anchor 5's frame repeated; no trajectory.
    LastFrame,
    /// The decoder applied to the step-5 latent state, repeated; no trajectory.
    DecodedLast,
}

impl RowKind {
    pub(crate) fn key(self) -> &'static str {
        match self {
            RowKind::Model(RolloutMode::Chunked) => "chunked",
            RowKind::Model(RolloutMode::Oneshot) => "oneshot",
            RowKind::Feedback(f) => match (f.true_latents, f.true_points) {
                (true, true) => "chunked_teacher_forced",
                (false, true) => "chunked_true_points",
                (true, false) => "chunked_true_latents",
                (false, false) => "chunked_closed_loop",
            },
            RowKind::DecoderCeiling => "decoder_ceiling",
            RowKind::ConstantVelocity => "constant_velocity",
            RowKind::CopyLast => "copy_last",
            RowKind::NearestNeighbour { .. } => "nearest_neighbour",
            RowKind::TrajectoryPrior => "trajectory_prior",
            RowKind::LastFrame => "last_frame",
            RowKind::DecodedLast => "decoded_last_latent",
        }
    }

    pub(crate) fn name(self) -> String {
        match self {
            RowKind::Model(RolloutMode::Chunked) => "Chunked rollout",
            RowKind::Model(RolloutMode::Oneshot) => "Direct one-shot prediction",
            RowKind::Feedback(f) => match (f.true_latents, f.true_points) {
                (true, true) => "Chunked, teacher forced",
                (false, true) => "Chunked, true points fed back",
                (true, false) => "Chunked, true latents fed back",
                (false, false) => "Chunked, closed loop",
            },
            RowKind::DecoderCeiling => "Decoder ceiling",
            RowKind::ConstantVelocity => "Constant velocity (clipped)",
            RowKind::CopyLast => "Copy last point",
            RowKind::NearestNeighbour { k } => return format!("Nearest neighbour (k={k}, train split)"),
            RowKind::TrajectoryPrior => "Model's trajectory prior alone",
            RowKind::LastFrame => "Last observed frame",
            RowKind::DecodedLast => "Decoded last latent",
        }
        .to_string()
    }

    pub(crate) fn has_images(self) -> bool {
        !matches!(
            self,
            RowKind::ConstantVelocity | RowKind::CopyLast | RowKind::NearestNeighbour { .. } | RowKind::TrajectoryPrior
        )
    }

    pub(crate) fn has_trajectory(self) -> bool {
        !matches!(
            self,
            RowKind::LastFrame | RowKind::DecodedLast | RowKind::DecoderCeiling
        )
    }
}

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub(crate) struct Row {
    pub(crate) kind: RowKind,
    /// Why the row has no numbers (e.g. the bundle lacks that predictor).
    pub(crate) unavailable: Option<String>,
}

/// One row's output on one clip: per predicted step (15).
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub(crate) struct ClipRow {
    /// Infinite where a frame equals the truth; `super::floats` writes non-finite values as text.
    #[serde(with = "super::floats")]
    pub(crate) psnr: Vec<f64>,
    #[serde(with = "super::floats")]
    pub(crate) ssim: Vec<f64>,
    #[serde(with = "super::floats::opt")]
    pub(crate) lpips: Option<Vec<f64>>,
    pub(crate) points_norm: Option<Vec<Point>>,
    pub(crate) points_px: Option<Vec<Point>>,
    /// Saved predicted frames (paths relative to the output directory), one per step.
    pub(crate) frames: Vec<String>,
}

/// One evaluated clip: its ids, points and every row's prediction and scores.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ClipResult {
    pub(crate) index: usize,
    pub(crate) clip_id: String,
    pub(crate) difficulty: Option<String>,
    pub(crate) original_size: (u32, u32),
    pub(crate) history_norm: Vec<Point>,
    pub(crate) history_px: Vec<Point>,
    pub(crate) truth_norm: Vec<Point>,
    pub(crate) truth_px: Vec<Point>,
    /// Anchor frame files 1..=20 of the clip.
    pub(crate) anchor_frames: Vec<PathBuf>,
    /// Parallel to `Evaluation::rows`; None where the row is unavailable.
    pub(crate) rows: Vec<Option<ClipRow>>,
}

/// Frames kept in memory for the qualitative figure (model resolution).
pub(crate) struct FigureClip {
    /// Position in `Evaluation::clips`.
    pub(crate) clip: usize,
    pub(crate) truth: Vec<ImageF32>,
    pub(crate) preds: Vec<(RowKind, Option<Vec<ImageF32>>)>,
}

fn cpu_name() -> String {
    "cpu".to_string()
}

/// A finished evaluation: every row and clip, ready for the table, the files and the figures. It
/// serialises whole but for the figures (`shard.json`, `super::shard`).
#[derive(serde::Serialize, serde::Deserialize)]
pub struct Evaluation {
    pub(crate) settings: EvalSettings,
    pub(crate) rows: Vec<Row>,
    /// Every evaluated clip, in dataset order.
    pub clips: Vec<ClipResult>,
    #[serde(skip)]
    pub(crate) figures: Vec<FigureClip>,
    pub(crate) lpips: LpipsRecord,
    pub(crate) image_size: usize,
    pub(crate) preset: String,
    pub(crate) composition: crate::model::FrameComposition,
    /// What the model rows' trajectory residual is added to (`predictor.traj_prior`), in words.
    #[serde(default)]
    pub(crate) trajectory_prior: String,
    /// The chunked rollout's ensemble (`rollout.ensemble`, `rollout.ensemble_point_noise`): 1 is the
    /// paper's single rollout.
    #[serde(default)]
    pub(crate) ensemble: RolloutEnsemble,
    /// Where the model computed (`cpu`, `cuda:N`).
    #[serde(default = "cpu_name")]
    pub(crate) device: String,
    pub(crate) weights_sha256: Vec<(String, String)>,
    pub(crate) dataset_clips: usize,
    /// Clips of the whole evaluation (the split, or `--max-clips` of it); more than `clips` holds in a
    /// sharded run (`--shard`).
    pub(crate) clips_total: usize,
    pub(crate) cache_dir: Option<PathBuf>,
    /// The nearest-neighbour baseline's fit: train clips it was fitted on (None when unavailable).
    pub(crate) neighbour_train_clips: Option<usize>,
    /// Evaluated clips that are also train clips: their own clip was left out of their neighbours.
    pub(crate) neighbour_left_out: usize,
    /// Clips left out by `--skip-bad-clips`, with why.
    #[serde(default)]
    pub skipped: Vec<crate::data::SkippedClip>,
    /// Wall time of the evaluation in seconds.
    pub wall_s: f64,
}

impl Evaluation {
    pub(crate) fn lpips_available(&self) -> bool {
        matches!(self.lpips, LpipsRecord::Available { .. })
    }
}

/// Whether LPIPS was scored, as the outputs report it (the network itself stays in `evaluate`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub(crate) enum LpipsRecord {
    Available { path: PathBuf },
    Unavailable { reason: String },
}

impl LpipsRecord {
    pub(crate) fn of(status: &LpipsStatus) -> Self {
        match status {
            LpipsStatus::Available { path, .. } => Self::Available { path: path.clone() },
            LpipsStatus::Unavailable { reason } => Self::Unavailable { reason: reason.clone() },
        }
    }
}

/// The frames a row predicts for one clip.
pub(crate) enum Frames {
    /// A trajectory-only row.
    None,
    /// One frame per predicted step, at model resolution.
    Steps(Vec<ImageF32>),
    /// One frame at model resolution standing for every step (the decoded last latent).
    Held(ImageF32),
    /// The last observed frame itself, for every step.
    LastObserved,
}

/// A planar [0, 1] image as 8-bit RGB (rounded).
pub(crate) fn to_rgb(img: &ImageF32) -> image::RgbImage {
    let (w, h) = (img.width, img.height);
    image::RgbImage::from_fn(w as u32, h as u32, |x, y| {
        let i = y as usize * w + x as usize;
        let v = |c: usize| (img.data[c * w * h + i].clamp(0.0, 1.0) * 255.0).round() as u8;
        image::Rgb([v(0), v(1), v(2)])
    })
}

/// The chunked rollout's ensemble an evaluation ran with (`rollout.ensemble`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub(crate) struct RolloutEnsemble {
    /// Rollouts averaged.
    pub(crate) members: usize,
    /// Standard deviation of the point noise of every member but the first (fraction of the frame).
    pub(crate) point_noise: f32,
    /// Where the noise went.
    #[serde(default)]
    pub(crate) noise_at: crate::model::config::EnsembleNoise,
    /// What was averaged.
    #[serde(default)]
    pub(crate) mean: crate::model::config::EnsembleMean,
}

impl Default for RolloutEnsemble {
    /// What evaluations recorded before the ensemble existed ran: one rollout.
    fn default() -> Self {
        Self {
            members: 1,
            point_noise: 0.0,
            noise_at: Default::default(),
            mean: Default::default(),
        }
    }
}

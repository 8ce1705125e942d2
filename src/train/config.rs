//! Training configuration. Defaults are the paper's recipe; a stage's TOML file overrides any value.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::model::RolloutMode;

/// Which component a run trains.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// Encoder and decoder together on frame reconstruction (the tiny preset has no pretrained encoder).
    Autoencoder,
    /// Decoder only, on a frozen encoder (e.g. real SurgMotion weights).
    Decoder,
    /// The paper's stage: the predictor, with encoder and decoder frozen; latents from the cache.
    Predictor,
    /// Beyond the paper: the learned frame composer (`decoder.composition = "composer"`) on the
    /// frozen `mode` predictor's closed-loop forecasts; everything else frozen.
    Composer,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OptimConfig {
    pub lr: f64,
    pub(crate) weight_decay: f64,
    pub(crate) beta1: f64,
    pub(crate) beta2: f64,
    pub(crate) eps: f64,
    /// Global-norm gradient clipping; 0 turns it off.
    pub(crate) grad_clip: f64,
    /// Per-parameter multipliers of the learning rate (and of its weight decay), by the parameter's
    /// name in the weights file, e.g. `lr_scale = { depth_embed = 20.0 }`: a parameter added to a
    /// trained model as zeros (`surgwam convert --depth-embedding`) can learn at a higher rate than
    /// the fine-tune of the rest. `"*"` sets the scale of every parameter not named (default 1), and
    /// a scale of 0 leaves a parameter as it is, so `{ "*" = 0.0, depth_embed = 1.0 }` trains the
    /// depth embedding alone. Every other name must be a trainable parameter of the stage.
    pub(crate) lr_scale: std::collections::BTreeMap<String, f64>,
}

impl Default for OptimConfig {
    fn default() -> Self {
        Self {
            lr: 7e-5,
            weight_decay: 1e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            grad_clip: 1.0,
            lr_scale: Default::default(),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScheduleConfig {
    pub warmup_epochs: f64,
    pub max_epochs: usize,
    /// The cosine decays to this fraction of the initial rate at `max_epochs`.
    pub final_lr_fraction: f64,
    /// Early stopping: epochs without a better validation score before stopping.
    pub patience: usize,
}

impl Default for ScheduleConfig {
    fn default() -> Self {
        Self {
            warmup_epochs: 5.0,
            max_epochs: 70,
            final_lr_fraction: 0.05,
            patience: 14,
        }
    }
}

/// Scheduled sampling (paper eq. 9): the chance of feeding a predicted state, per history state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SamplingConfig {
    /// Before this epoch the probability is 0.
    pub start_epoch: f64,
    /// The probability reaches `max_prob` here, rising linearly from `start_epoch`.
    pub full_epoch: f64,
    pub(crate) max_prob: f64,
    /// Beyond the paper: keep gradients through the fed-back predictions (a rollout loss over all
    /// chunks, as V-JEPA 2-AC trains). The paper detaches them (false).
    pub(crate) backprop_through_rollout: bool,
    /// Beyond the paper: standard deviation, in normalised image units, of Gaussian noise on every
    /// point slid into the window during a chunked training rollout (0: none, the paper).
    pub(crate) point_noise: f64,
    /// Beyond the paper, with `backprop_through_rollout`: gradients reach back through at most this
    /// many chunks of the rollout (the window is detached after every this many chunks), a truncated
    /// rollout loss: 2 is V-JEPA 2-AC's two-step rollout. 0 (the default): through all of them.
    pub(crate) backprop_chunks: usize,
}

impl Default for SamplingConfig {
    fn default() -> Self {
        Self {
            start_epoch: 8.0,
            full_epoch: 45.0,
            max_prob: 0.75,
            backprop_through_rollout: false,
            point_noise: 0.0,
            backprop_chunks: 0,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LossConfig {
    pub(crate) token_mse: f64,
    pub(crate) token_cosine: f64,
    pub(crate) rgb: f64,
    pub(crate) sobel: f64,
    pub(crate) temporal_diff: f64,
    /// Beyond the paper: weight of `1 - SSIM` (Wang et al., as the evaluation scores frames) of the
    /// decoded steps against the truth, an image term that pays for structure where the MSE pays a
    /// blur. 0 (the default, the paper's loss) leaves it out.
    pub(crate) ssim: f64,
    pub(crate) traj_position: f64,
    pub(crate) velocity: f64,
    pub(crate) endpoint: f64,
    /// Beyond the paper (stage 29, docs/ABLATION.md): weight of an L1 between the chunked rollout's
    /// points and the bundle's frozen one-shot predictor's forecast from the same true history (a
    /// teacher's targets, smoother than the true track's unforeseeable turns), in the trajectory
    /// terms' units and step weights. 0 (the default) leaves it out; the chunked stage only, and the
    /// bundle must hold a one-shot predictor. Validation scores leave it out, so scores compare.
    pub(crate) oneshot_teacher: f64,
    /// The units the three trajectory terms measure point errors in (`TrajUnits`).
    pub(crate) traj_units: TrajUnits,
    /// Per-step weights rise linearly from `step_weight_first` (step 1) to `step_weight_last` (step H).
    pub(crate) step_weight_first: f64,
    pub(crate) step_weight_last: f64,
    /// Future steps decoded per sample for the RGB, Sobel and temporal-difference losses: a random
    /// contiguous run of this many steps (0 or >= horizon: all of them, as in the paper).
    pub rgb_steps_per_sample: usize,
}

impl LossConfig {
    /// Whether any term needs decoded frames (and so the training frames in memory).
    pub(crate) fn has_image_terms(&self) -> bool {
        self.rgb != 0.0 || self.sobel != 0.0 || self.temporal_diff != 0.0 || self.ssim != 0.0
    }
}

impl Default for LossConfig {
    fn default() -> Self {
        Self {
            token_mse: 1.0,
            token_cosine: 0.05,
            rgb: 0.25,
            sobel: 0.10,
            temporal_diff: 0.10,
            ssim: 0.0,
            traj_position: 5.0,
            velocity: 2.0,
            endpoint: 2.0,
            oneshot_teacher: 0.0,
            traj_units: TrajUnits::Normalised,
            step_weight_first: 1.0,
            step_weight_last: 1.8,
            rgb_steps_per_sample: 0,
        }
    }
}

/// The units of the trajectory loss terms (position, velocity, endpoint).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrajUnits {
    /// The paper's: x / width and y / height. On a 480 x 270 frame a pixel of vertical error then
    /// costs 480 / 270 = 1.78 times a pixel of horizontal error.
    #[default]
    Normalised,
    /// Beyond the paper: both axes in units of the frame's longer side, so a pixel of error costs
    /// the same in x and in y, as it does in ADE and FDE (the longer axis keeps its scale).
    Pixels,
}

/// Which tip displacement moves the composer's tool layer while it trains (stage `composer`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ToolMotion {
    /// The frozen predictor's forecast tip, as in service: the composer learns what those forecasts
    /// get right, and where the forecast tip is off it learns to move little (a faded tool).
    #[default]
    Forecast,
    /// Beyond the default: the true future tip. Only where the true displacement moves the tool
    /// layer does moving it pay exactly, so the tool map learns which pixels are the instrument; in
    /// service it is still moved by the forecast tip, so the instrument is drawn where the action
    /// forecast puts it. Validation scores the forecast motion either way.
    Truth,
}

/// The composer stage's own settings.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ComposerTrainConfig {
    pub tool_motion: ToolMotion,
    /// Beyond the default: weight of an extra RGB MSE over only the pixels that change, those where
    /// the true future frame differs from the last observed frame by more than 0.1 in a channel
    /// (mostly the moving instruments, a few percent of the frame, which the whole-frame terms
    /// barely see). 0 leaves it out. Validation scores without it, so runs stay comparable.
    pub motion_weight: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DataConfig {
    /// Dataset root in the SurgWMBench layout.
    pub root: PathBuf,
    /// Latent cache directory (predictor stage).
    pub cache: PathBuf,
    /// Use at most this many clips of a split (0: all).
    pub(crate) max_train_clips: usize,
    pub(crate) max_val_clips: usize,
}

impl Default for DataConfig {
    fn default() -> Self {
        Self {
            root: "data/synth".into(),
            cache: "runs/cache".into(),
            max_train_clips: 0,
            max_val_clips: 0,
        }
    }
}

/// A training run's config, as in `configs/*.toml`; every field has a default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// The component to train.
    pub stage: Stage,
    /// The predictor stage's rollout mode.
    pub mode: RolloutMode,
    /// Model preset, or a model config TOML path (`model_config`) that wins over it.
    pub preset: String,
    /// A model config TOML file, used instead of `preset`.
    pub model_config: Option<PathBuf>,
    /// Clips per optimiser step.
    pub batch_size: usize,
    /// Seed of initialisation, sampling and shuffling.
    pub seed: u64,
    /// Decoder stage: start from the bundle's decoder (fine-tuning on the frozen encoder) instead of
    /// a freshly seeded one. Predictor stage: start from the bundle's predictor of this mode (a longer
    /// schedule run as a second stage).
    pub init_from_bundle: bool,
    /// With `init_from_bundle`: name prefixes of variables the bundle's file may lack, left at their
    /// fresh initialisation (a part the bundle's model did not have, such as `traj_head.pool.` when
    /// `predictor.traj_head_pool` turns from `mean` to `attention`). Every other missing variable is
    /// still an error, and each one left fresh is logged.
    pub init_fresh: Vec<String>,
    /// AdamW settings.
    pub optim: OptimConfig,
    /// Epochs, warm-up, learning-rate decay and early stopping.
    pub schedule: ScheduleConfig,
    /// Scheduled sampling of the predictor stage.
    pub sampling: SamplingConfig,
    /// Loss weights.
    pub loss: LossConfig,
    /// Where the training data comes from.
    pub data: DataConfig,
    /// The composer stage's settings.
    pub composer: ComposerTrainConfig,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            stage: Stage::Predictor,
            mode: RolloutMode::Chunked,
            preset: "tiny".into(),
            model_config: None,
            batch_size: 1,
            seed: 0,
            init_from_bundle: false,
            init_fresh: Vec::new(),
            optim: OptimConfig::default(),
            schedule: ScheduleConfig::default(),
            sampling: SamplingConfig::default(),
            loss: LossConfig::default(),
            data: DataConfig::default(),
            composer: ComposerTrainConfig::default(),
        }
    }
}

impl TrainConfig {
    /// Parses and checks a training config; fields left out take their defaults.
    pub fn from_toml_str(text: &str) -> anyhow::Result<Self> {
        let cfg: Self = toml::from_str(text)?;
        anyhow::ensure!(cfg.batch_size >= 1, "batch_size must be at least 1");
        anyhow::ensure!(cfg.schedule.max_epochs >= 1, "schedule.max_epochs must be at least 1");
        anyhow::ensure!(
            cfg.sampling.backprop_chunks == 0 || cfg.sampling.backprop_through_rollout,
            "sampling.backprop_chunks truncates the gradient through the rollout, so it needs \
             sampling.backprop_through_rollout = true"
        );
        let teacher = cfg.loss.oneshot_teacher;
        anyhow::ensure!(
            teacher.is_finite() && teacher >= 0.0,
            "loss.oneshot_teacher is {teacher}: a weight, finite and at least 0"
        );
        anyhow::ensure!(
            teacher == 0.0 || (cfg.stage == Stage::Predictor && cfg.mode == RolloutMode::Chunked),
            "loss.oneshot_teacher trains the chunked predictor towards the one-shot one's forecast: it \
             needs stage = \"predictor\" and mode = \"chunked\""
        );
        Ok(cfg)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_truncated_rollout_loss_needs_the_rollout_loss() {
        let c =
            TrainConfig::from_toml_str("[sampling]\nbackprop_through_rollout = true\nbackprop_chunks = 2\n").unwrap();
        assert_eq!(c.sampling.backprop_chunks, 2);
        let err = TrainConfig::from_toml_str("[sampling]\nbackprop_chunks = 2\n").unwrap_err();
        assert!(err.to_string().contains("backprop_through_rollout"), "{err}");
    }

    #[test]
    fn the_oneshot_teacher_is_a_weight_of_the_chunked_predictor_stage() {
        let c =
            TrainConfig::from_toml_str("stage = \"predictor\"\nmode = \"chunked\"\n[loss]\noneshot_teacher = 2.0\n")
                .unwrap();
        assert_eq!(c.loss.oneshot_teacher, 2.0);
        for bad in [
            "stage = \"predictor\"\nmode = \"oneshot\"\n[loss]\noneshot_teacher = 1.0\n",
            "stage = \"decoder\"\n[loss]\noneshot_teacher = 1.0\n",
            "stage = \"predictor\"\nmode = \"chunked\"\n[loss]\noneshot_teacher = -1.0\n",
            "stage = \"predictor\"\nmode = \"chunked\"\n[loss]\noneshot_teacher = nan\n",
        ] {
            let err = TrainConfig::from_toml_str(bad).unwrap_err();
            assert!(err.to_string().contains("oneshot_teacher"), "{bad}: {err}");
        }
        assert_eq!(
            TrainConfig::default().loss.oneshot_teacher,
            0.0,
            "off in the paper's recipe"
        );
    }

    #[test]
    fn the_composers_tool_motion_parses_and_unknown_motions_are_refused() {
        let c = TrainConfig::from_toml_str("stage = \"composer\"\n[composer]\ntool_motion = \"truth\"\n").unwrap();
        assert_eq!(c.composer.tool_motion, ToolMotion::Truth);
        let err = TrainConfig::from_toml_str("[composer]\ntool_motion = \"sideways\"\n").unwrap_err();
        assert!(format!("{err:#}").contains("sideways"), "{err:#}");
    }

    #[test]
    fn defaults_are_the_papers_recipe() {
        let c = TrainConfig::default();
        assert_eq!((c.optim.lr, c.optim.weight_decay, c.batch_size), (7e-5, 1e-4, 1));
        assert_eq!(
            (
                c.schedule.warmup_epochs,
                c.schedule.max_epochs,
                c.schedule.final_lr_fraction,
                c.schedule.patience
            ),
            (5.0, 70, 0.05, 14)
        );
        assert_eq!(
            (c.sampling.start_epoch, c.sampling.full_epoch, c.sampling.max_prob),
            (8.0, 45.0, 0.75)
        );
        assert!(!c.sampling.backprop_through_rollout);
        assert_eq!(c.sampling.point_noise, 0.0);
        assert_eq!(c.composer.tool_motion, ToolMotion::Forecast);
        assert_eq!(c.composer.motion_weight, 0.0);
        let l = &c.loss;
        assert_eq!(
            [
                l.token_mse,
                l.token_cosine,
                l.rgb,
                l.sobel,
                l.temporal_diff,
                l.traj_position,
                l.velocity,
                l.endpoint
            ],
            [1.0, 0.05, 0.25, 0.10, 0.10, 5.0, 2.0, 2.0]
        );
        assert_eq!((l.step_weight_first, l.step_weight_last), (1.0, 1.8));
        assert_eq!(l.ssim, 0.0, "the SSIM term is beyond the paper and off by default");
    }

    #[test]
    fn a_partial_toml_overrides_only_what_it_names() {
        let c = TrainConfig::from_toml_str("stage = \"autoencoder\"\n[optim]\nlr = 1e-3\n").unwrap();
        assert_eq!(c.stage, Stage::Autoencoder);
        assert_eq!(c.optim.lr, 1e-3);
        assert_eq!(c.optim.weight_decay, 1e-4);
        assert!(
            TrainConfig::from_toml_str("[optim]\nlearning_rate = 1\n").is_err(),
            "unknown keys are refused"
        );
    }
}

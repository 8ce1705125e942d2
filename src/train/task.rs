//! What each stage computes: a type per objective with the loss of one optimiser step and a
//! validation pass, so that the loop in `trainer` is the same for every stage.
//!
//! The predictor stage learns from cached latents (and frames, for its image losses); the
//! autoencoder and decoder stages both reconstruct frames (which variables move is decided when the
//! stage's model is built, not here).

use anyhow::Context;
use candle_core::{Device, Tensor};

use super::batch;
use super::config::{ToolMotion, TrainConfig};
use super::objective::{self, LossTerms, Truth};
use super::validate::{self, Validation};
use crate::data::{Dataset, FrameCache, LatentCache};
use crate::model::composer::Composer;
use crate::model::state::LatentState;
use crate::model::{Predictor, WorldModel};
use crate::rng::Rng;

/// Anchor steps reconstructed per clip in the autoencoder and decoder stages.
const RECON_STEPS: usize = 4;

/// One stage's objective over its data.
pub(crate) trait StageTask {
    /// The loss of one optimiser step on train clips `clips`, at scheduled-sampling probability `rho`;
    /// draws from `rng` (sampling, decoded steps), so a resumed run repeats them exactly.
    fn loss(&self, clips: &[usize], rho: f64, rng: &mut Rng) -> anyhow::Result<(Tensor, LossTerms)>;
    /// The validation pass whose score picks the best epoch.
    fn validate(&self) -> anyhow::Result<Validation>;
}

/// The frames of the first `n_train` train clips, when some loss reads them, and of the first `n_val`
/// val clips (validation always decodes), streamed from files beside the latent cache.
fn frame_caches(
    cfg: &TrainConfig,
    train: &Dataset,
    n_train: usize,
    val: &Dataset,
    n_val: usize,
    image_losses: bool,
) -> anyhow::Result<(Option<FrameCache>, FrameCache)> {
    let train_frames = if image_losses {
        Some(FrameCache::open_or_build(&cfg.data.cache, train, n_train)?)
    } else {
        None
    };
    Ok((train_frames, FrameCache::open_or_build(&cfg.data.cache, val, n_val)?))
}

/// The latent caches of both splits under `model`'s encoder (opened, or built once).
fn latent_caches(
    cfg: &TrainConfig,
    model: &WorldModel,
    train: &Dataset,
    val: &Dataset,
    device: &Device,
) -> anyhow::Result<(LatentCache, LatentCache)> {
    let hash = model
        .encoder_sha256()
        .context("the encoder's weights hash is unknown")?
        .to_string();
    Ok((
        LatentCache::open_or_build(&cfg.data.cache, train, model, &hash, device)?,
        LatentCache::open_or_build(&cfg.data.cache, val, model, &hash, device)?,
    ))
}

/// The predictor stage: the chunked or one-shot rollout against the true future, from cached latents.
pub(crate) struct PredictorTask<'a> {
    model: WorldModel,
    predictor: Predictor,
    /// The frozen one-shot predictor whose forecasts `loss.oneshot_teacher` trains towards (loaded
    /// by the trainer's setup exactly when the weight is not 0).
    teacher: Option<Predictor>,
    train_cache: LatentCache,
    val_cache: LatentCache,
    /// Present when an image loss is on (`loss.rgb`, `sobel`, `temporal_diff`, `ssim`).
    train_frames: Option<FrameCache>,
    val_frames: FrameCache,
    n_val: usize,
    cfg: &'a TrainConfig,
    device: Device,
}

impl<'a> PredictorTask<'a> {
    /// Opens (or builds) the latent caches of both splits and the frame caches this stage reads.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn open(
        model: WorldModel,
        predictor: Predictor,
        teacher: Option<Predictor>,
        cfg: &'a TrainConfig,
        train: &Dataset,
        n_train: usize,
        val: &Dataset,
        n_val: usize,
        device: &Device,
    ) -> anyhow::Result<Self> {
        let image_losses = cfg.loss.has_image_terms();
        let (train_frames, val_frames) = frame_caches(cfg, train, n_train, val, n_val, image_losses)?;
        let (train_cache, val_cache) = latent_caches(cfg, &model, train, val, device)?;
        Ok(Self {
            model,
            predictor,
            teacher,
            train_cache,
            val_cache,
            train_frames,
            val_frames,
            n_val,
            cfg,
            device: device.clone(),
        })
    }
}

impl StageTask for PredictorTask<'_> {
    fn loss(&self, clips: &[usize], rho: f64, rng: &mut Rng) -> anyhow::Result<(Tensor, LossTerms)> {
        // One read of each clip's latent file gives its latents, points and size; the points come
        // from the frame cache when the image terms read it anyway.
        let batch::CachedBatch {
            mid,
            last,
            points,
            sizes,
        } = batch::cached(&self.train_cache, clips)?;
        let points = match &self.train_frames {
            Some(f) => f.points(clips, &self.device)?,
            None => points,
        };
        let truth = Truth {
            sizes,
            state: LatentState { mid, last, points },
            frames: self
                .train_frames
                .as_ref()
                .map(|f| f.frames(clips, &self.device))
                .transpose()?,
        };
        let history = self.model.cfg.rollout.history;
        let feed = objective::TrainFeedback::at(rho, &self.cfg.sampling);
        let pred = objective::training_rollout(&self.predictor, history, &truth.state, &feed, rng)?;
        let teacher = self
            .teacher
            .as_ref()
            .map(|t| objective::teacher_points(t, history, &truth.state))
            .transpose()?;
        let l = objective::predictor_loss(
            &self.model,
            &pred,
            &truth,
            history,
            &self.cfg.loss,
            teacher.as_ref(),
            rng,
        )?;
        Ok((l.total, l.terms))
    }

    fn validate(&self) -> anyhow::Result<Validation> {
        validate::validate_predictor(
            &self.model,
            &self.predictor,
            &self.val_cache,
            &self.val_frames,
            self.n_val,
            self.cfg,
        )
    }
}

/// The autoencoder and decoder stages: frames through the encoder and back through the decoder.
pub(crate) struct ReconstructionTask<'a> {
    model: WorldModel,
    train_frames: FrameCache,
    val_frames: FrameCache,
    cfg: &'a TrainConfig,
    device: Device,
}

impl<'a> ReconstructionTask<'a> {
    /// Opens (or builds) the frame caches of both splits.
    pub(crate) fn open(
        model: WorldModel,
        cfg: &'a TrainConfig,
        train: &Dataset,
        n_train: usize,
        val: &Dataset,
        n_val: usize,
        device: &Device,
    ) -> anyhow::Result<Self> {
        let (train_frames, val_frames) = frame_caches(cfg, train, n_train, val, n_val, true)?;
        Ok(Self {
            model,
            train_frames: train_frames.context("the reconstruction stages read frames")?,
            val_frames,
            cfg,
            device: device.clone(),
        })
    }
}

impl StageTask for ReconstructionTask<'_> {
    fn loss(&self, clips: &[usize], _rho: f64, rng: &mut Rng) -> anyhow::Result<(Tensor, LossTerms)> {
        let frames = self.train_frames.frames(clips, &self.device)?;
        let total = frames.dim(1)?;
        let steps: Vec<usize> = (0..RECON_STEPS).map(|_| rng.below(total)).collect();
        objective::reconstruction_loss(&self.model, &frames, &steps, self.cfg)
    }

    fn validate(&self) -> anyhow::Result<Validation> {
        validate::validate_reconstruction(&self.model, &self.val_frames, self.cfg)
    }
}

/// The composer stage: the frozen predictor's closed-loop forecast of every train clip, decoded by
/// the frozen decoder, composed onto the clip's last observed frame and scored against the true
/// future frames with the reconstruction loss (`loss.sobel`, `loss.ssim` as in the decoder stages).
pub(crate) struct ComposerTask<'a> {
    model: WorldModel,
    composer: Composer,
    train_cache: LatentCache,
    val_cache: LatentCache,
    train_frames: FrameCache,
    val_frames: FrameCache,
    n_val: usize,
    cfg: &'a TrainConfig,
    device: Device,
}

impl<'a> ComposerTask<'a> {
    /// Opens (or builds) the latent and frame caches of both splits.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn open(
        model: WorldModel,
        composer: Composer,
        cfg: &'a TrainConfig,
        train: &Dataset,
        n_train: usize,
        val: &Dataset,
        n_val: usize,
        device: &Device,
    ) -> anyhow::Result<Self> {
        let (train_frames, val_frames) = frame_caches(cfg, train, n_train, val, n_val, true)?;
        let (train_cache, val_cache) = latent_caches(cfg, &model, train, val, device)?;
        Ok(Self {
            model,
            composer,
            train_cache,
            val_cache,
            train_frames: train_frames.context("the composer stage reads frames")?,
            val_frames,
            n_val,
            cfg,
            device: device.clone(),
        })
    }

    /// The composed forecast of `clips` and its target, each [b, horizon, 3, s, s], and the last
    /// observed frame [b, 3, s, s]; with `true_motion` the composer is given the true future tip in
    /// place of the forecast one, so its moved layers follow the truth (`ToolMotion::Truth`).
    fn compose(
        &self,
        cache: &LatentCache,
        frames: &FrameCache,
        clips: &[usize],
        true_motion: bool,
    ) -> anyhow::Result<(Tensor, Tensor, Tensor)> {
        let r = &self.model.cfg.rollout;
        let (mid, last) = batch::latents(cache, clips)?;
        let truth = LatentState {
            mid,
            last,
            points: frames.points(clips, &self.device)?,
        };
        let video = frames.frames(clips, &self.device)?;
        let history = truth.narrow_steps(0, r.history)?;
        // The forecast is frozen: only the composer learns, so nothing of the rollout is tracked.
        let mut pred = self.model.rollout(&history, self.cfg.mode, r.horizon)?.detach();
        if true_motion {
            pred.points = truth.points.narrow(1, r.history, r.horizon)?;
        }
        let last_frame = video.narrow(1, r.history - 1, 1)?.squeeze(1)?;
        let composed = self.model.compose(&self.composer, &pred, &history, &last_frame, 0)?;
        Ok((composed, video.narrow(1, r.history, r.horizon)?, last_frame))
    }
}

impl StageTask for ComposerTask<'_> {
    fn loss(&self, clips: &[usize], _rho: f64, _rng: &mut Rng) -> anyhow::Result<(Tensor, LossTerms)> {
        let true_motion = self.cfg.composer.tool_motion == ToolMotion::Truth;
        let (composed, target, last_frame) = self.compose(&self.train_cache, &self.train_frames, clips, true_motion)?;
        let (mut total, mut terms) = objective::reconstruction_terms(&composed, &target, self.cfg)?;
        let weight = self.cfg.composer.motion_weight;
        if weight != 0.0 {
            let moving = objective::moving_pixel_mse(&composed, &target, &last_frame)?;
            terms.total += weight * super::losses::scalar(&moving)?;
            total = (total + (moving * weight)?)?;
        }
        Ok((total, terms))
    }

    fn validate(&self) -> anyhow::Result<Validation> {
        validate::score_frames(self.n_val, self.cfg, |clips| {
            let (composed, target, _) = self.compose(&self.val_cache, &self.val_frames, clips, false)?;
            Ok((composed.detach(), target))
        })
    }
}

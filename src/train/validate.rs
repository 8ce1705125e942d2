//! Validation after each epoch: fully closed loop for the predictor, reconstruction for the
//! autoencoder and decoder stages. The scores drive early stopping and the choice of best weights.

use candle_core::Tensor;
use serde::Serialize;

use super::batch;
use super::config::TrainConfig;
use super::objective::{self, LossTerms, Truth};
use crate::data::{FrameCache, LatentCache};
use crate::eval::trajectory_metrics::to_pixels;
use crate::model::state::LatentState;
use crate::model::{Predictor, WorldModel};
use crate::rng::Rng;

#[derive(Debug, Clone, Serialize)]
pub(crate) struct Validation {
    /// Closed-loop weighted loss (predictor) or reconstruction loss (autoencoder, decoder): the
    /// early-stopping score, lower is better.
    pub(crate) score: f64,
    pub(crate) terms: LossTerms,
    /// Closed-loop ADE / FDE over the 15 steps, in original pixels (predictor stage).
    pub(crate) ade_px: Option<f64>,
    pub(crate) fde_px: Option<f64>,
    /// Mean PSNR (dB) of decoded frames against the truth.
    pub(crate) psnr: Option<f64>,
}

/// Mean PSNR (data range 1) of [b, s, 3, h, w] predictions against the truth, per frame.
pub(crate) fn psnr(pred: &Tensor, truth: &Tensor) -> anyhow::Result<Vec<f64>> {
    let (b, s, c, h, w) = pred.dims5()?;
    crate::eval::psnr_tensor(
        &pred.clamp(0f32, 1f32)?.reshape((b * s, c, h, w))?,
        &truth.reshape((b * s, c, h, w))?,
    )
}

/// Validation clips rolled out, decoded and scored at once by `validate_predictor`. Its image terms
/// decode all 15 steps of every clip, and the SSIM term's dozen intermediates of that size are the
/// predictor stage's peak memory: 4 clips rather than 8 took a chunked epoch of the tiny recipe on
/// 2,100 clips from 918,356 to 757,512 kB peak RSS (docs/PERFORMANCE.md), for a validation score
/// that moves in the 8th digit (ADE and PSNR unchanged).
const PREDICTOR_VAL_CLIPS: usize = 4;

/// Closed loop over the validation clips: the model sees only its own predictions after the history.
pub(crate) fn validate_predictor(
    model: &WorldModel,
    predictor: &Predictor,
    cache: &LatentCache,
    frames: &FrameCache,
    n: usize,
    cfg: &TrainConfig,
) -> anyhow::Result<Validation> {
    let dev = model.device().clone();
    let r = &model.cfg.rollout;
    let mut terms = LossTerms::default();
    let (mut ade, mut fde, mut psnrs) = (0.0, 0.0, Vec::new());
    let mut rng = Rng::new(cfg.seed ^ 0x5a5a);
    let loss_cfg = crate::train::config::LossConfig {
        rgb_steps_per_sample: 0,
        ..cfg.loss.clone()
    };
    let idx: Vec<usize> = (0..n).collect();
    for clips in idx.chunks(PREDICTOR_VAL_CLIPS) {
        let (mid, last) = batch::latents(cache, clips)?;
        let truth = Truth {
            state: LatentState {
                mid,
                last,
                points: frames.points(clips, &dev)?,
            },
            frames: Some(frames.frames(clips, &dev)?),
            // `points` above checked every clip index.
            sizes: clips.iter().map(|&c| frames.sizes()[c]).collect(),
        };
        let history = truth.state.narrow_steps(0, r.history)?;
        // Detached: nothing is trained here, so the loss and the decode below keep no graph alive
        // (same values; the rollout's graph is freed at once instead of with the loss).
        let pred = crate::model::rollout::rollout(predictor, r, &history, r.horizon)?.detach();
        let loss = objective::predictor_loss(model, &pred, &truth, r.history, &loss_cfg, None, &mut rng)?;
        let mut t = loss.terms;
        t.scale(clips.len() as f64);
        terms.add(&t);
        let p = pred.points.to_vec3::<f32>()?;
        let g = truth.state.points.narrow(1, r.history, r.horizon)?.to_vec3::<f32>()?;
        let as_points = |steps: &[Vec<f32>]| steps.iter().map(|q| [q[0] as f64, q[1] as f64]).collect::<Vec<_>>();
        for (i, &(w, h)) in truth.sizes.iter().enumerate() {
            let (w, h) = (w as f64, h as f64);
            let (pp, gp) = (to_pixels(&as_points(&p[i]), w, h), to_pixels(&as_points(&g[i]), w, h));
            ade += crate::eval::trajectory_metrics::ade(&pp, &gp)?;
            fde += crate::eval::trajectory_metrics::fde(&pp, &gp)?;
        }
        // The loss decoded every step already (rgb_steps_per_sample 0) unless no image term has weight.
        let decoded = match loss.decoded {
            Some((0, d)) if d.dim(1)? == r.horizon => d,
            _ => model.decoder.decode_steps(&pred.grids()?)?,
        };
        psnrs.extend(psnr(
            &decoded,
            &truth.frames.as_ref().unwrap().narrow(1, r.history, r.horizon)?,
        )?);
    }
    terms.scale(1.0 / n as f64);
    Ok(Validation {
        score: terms.total,
        terms,
        ade_px: Some(ade / n as f64),
        fde_px: Some(fde / n as f64),
        psnr: Some(psnrs.iter().sum::<f64>() / psnrs.len() as f64),
    })
}

pub(crate) fn validate_reconstruction(
    model: &WorldModel,
    frames: &FrameCache,
    cfg: &TrainConfig,
) -> anyhow::Result<Validation> {
    let dev = model.device().clone();
    score_frames(frames.len(), cfg, |clips| {
        let f = frames.frames(clips, &dev)?;
        let steps: Vec<usize> = [0usize, 4, 9, 14, 19]
            .into_iter()
            .filter(|&s| s < f.dim(1).unwrap_or(0))
            .collect();
        Ok(objective::reconstruct(model, &f, &steps)?)
    })
}

/// The reconstruction terms and mean PSNR of `n` validation clips, made eight at a time by `frames`
/// (the clips' indices -> the frames made and their targets), each batch weighted by its clips.
pub(crate) fn score_frames(
    n: usize,
    cfg: &TrainConfig,
    mut frames: impl FnMut(&[usize]) -> anyhow::Result<(Tensor, Tensor)>,
) -> anyhow::Result<Validation> {
    let mut terms = LossTerms::default();
    let mut psnrs = Vec::new();
    let idx: Vec<usize> = (0..n).collect();
    for clips in idx.chunks(8) {
        let (made, target) = frames(clips)?;
        let (_, mut t) = objective::reconstruction_terms(&made, &target, cfg)?;
        t.scale(clips.len() as f64);
        terms.add(&t);
        psnrs.extend(psnr(&made, &target)?);
    }
    terms.scale(1.0 / n as f64);
    Ok(Validation {
        score: terms.total,
        terms,
        ade_px: None,
        fde_px: None,
        psnr: Some(psnrs.iter().sum::<f64>() / psnrs.len() as f64),
    })
}

//! What one training sample costs: the predictor rollout with scheduled sampling and the paper's
//! weighted loss terms, and the autoencoder's reconstruction loss.

use candle_core::{Device, Result, Tensor};
use serde::Serialize;

use super::config::{LossConfig, TrainConfig, TrajUnits};
use super::losses;
use crate::model::kernels::autograd::{broadcast_add, broadcast_mul};
use crate::model::state::{slide_window, LatentState};
use crate::model::{Predictor, RolloutMode, WorldModel};
use crate::rng::Rng;

/// Every loss term (unweighted) and the weighted total, for logs.
#[derive(Debug, Clone, Default, Serialize)]
pub struct LossTerms {
    pub(crate) total: f64,
    pub(crate) token_mse: f64,
    pub(crate) token_cosine: f64,
    pub(crate) rgb: f64,
    pub(crate) sobel: f64,
    pub(crate) temporal_diff: f64,
    /// `1 - SSIM` of the decoded steps; 0 unless `loss.ssim` has weight.
    pub(crate) ssim: f64,
    pub(crate) traj_position: f64,
    pub(crate) velocity: f64,
    pub(crate) endpoint: f64,
    /// The points' L1 to the one-shot teacher's forecast (`loss.oneshot_teacher`); 0 without one.
    pub(crate) teacher: f64,
}

impl LossTerms {
    pub(crate) fn add(&mut self, o: &LossTerms) {
        for (a, b) in self.fields_mut().into_iter().zip(o.fields()) {
            *a += b;
        }
    }
    pub(crate) fn scale(&mut self, k: f64) {
        for a in self.fields_mut() {
            *a *= k;
        }
    }
    fn fields(&self) -> [f64; 11] {
        [
            self.total,
            self.token_mse,
            self.token_cosine,
            self.rgb,
            self.sobel,
            self.temporal_diff,
            self.ssim,
            self.traj_position,
            self.velocity,
            self.endpoint,
            self.teacher,
        ]
    }
    fn fields_mut(&mut self) -> [&mut f64; 11] {
        [
            &mut self.total,
            &mut self.token_mse,
            &mut self.token_cosine,
            &mut self.rgb,
            &mut self.sobel,
            &mut self.temporal_diff,
            &mut self.ssim,
            &mut self.traj_position,
            &mut self.velocity,
            &mut self.endpoint,
            &mut self.teacher,
        ]
    }
}

/// Ground truth of a batch: all 20 anchors. Latents [b, 20, n, d]; points [b, 20, 2]; frames
/// [b, 20, 3, s, s] (needed only when an image loss has weight); each clip's original (width,
/// height), which `loss.traj_units = "pixels"` measures point errors by.
pub(crate) struct Truth {
    pub(crate) state: LatentState,
    pub(crate) frames: Option<Tensor>,
    pub(crate) sizes: Vec<(u32, u32)>,
}

/// Per-clip factors [b, 1, 2] that turn normalised points (x / width, y / height) into units of
/// the frame's longer side: (width, height) / max(width, height). `None` for the paper's
/// normalised units.
pub(crate) fn traj_unit_scale(units: TrajUnits, sizes: &[(u32, u32)], dev: &Device) -> Result<Option<Tensor>> {
    match units {
        TrajUnits::Normalised => Ok(None),
        TrajUnits::Pixels => {
            let mut f = Vec::with_capacity(sizes.len() * 2);
            for &(w, h) in sizes {
                if w == 0 || h == 0 {
                    candle_core::bail!("a clip's original size is {w} x {h}: trajectory units need both sides");
                }
                let m = w.max(h) as f32;
                f.extend([w as f32 / m, h as f32 / m]);
            }
            Tensor::from_vec(f, (sizes.len(), 1, 2), dev).map(Some)
        }
    }
}

/// How predictions are fed back into the window during a training rollout.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct TrainFeedback {
    /// The chance of feeding a predicted state instead of the true one, per batch element and step
    /// (paper eq. 9).
    pub(crate) rho: f64,
    /// Keep the graph through fed-back predictions, so that later chunks' losses train earlier
    /// chunks (a rollout loss). The paper detaches them.
    pub(crate) backprop: bool,
    /// Standard deviation (normalised units) of Gaussian noise added to every point slid into the
    /// window, true or predicted: the model learns to correct a perturbed track.
    pub(crate) point_noise: f64,
    /// With `backprop`: the window is detached after every this many chunks (0: never), so the
    /// gradient reaches back through at most this many (`SamplingConfig::backprop_chunks`).
    pub(crate) backprop_chunks: usize,
}

impl TrainFeedback {
    /// The feedback of a training config's `[sampling]` at sampling probability `rho` (the schedule's
    /// value for the epoch).
    pub(crate) fn at(rho: f64, sampling: &super::config::SamplingConfig) -> Self {
        Self {
            rho,
            backprop: sampling.backprop_through_rollout,
            point_noise: sampling.point_noise,
            backprop_chunks: sampling.backprop_chunks,
        }
    }
}

/// Chooses, per batch element and per step, the predicted state with probability `rho` and the
/// ground truth otherwise (paper eq. 9). Predictions are detached unless `feed.backprop`.
fn mix_states(pred: &LatentState, truth: &LatentState, feed: &TrainFeedback, rng: &mut Rng) -> Result<LatentState> {
    let mixed = if feed.rho <= 0.0 {
        truth.clone()
    } else {
        let (b, s) = (pred.batch()?, pred.steps()?);
        let mask: Vec<f32> = (0..b * s)
            .map(|_| if rng.chance(feed.rho) { 1.0 } else { 0.0 })
            .collect();
        let dev = pred.points.device();
        let m = Tensor::from_vec(mask, (b, s), dev)?;
        let pick = |p: &Tensor, t: &Tensor| -> Result<Tensor> {
            let mut shape = vec![b, s];
            shape.resize(p.rank(), 1);
            // [b, s, 1, ..]: broadcast by the ops, so the backward sums no gradient for the mask.
            let m = m.reshape(shape)?;
            let p = if feed.backprop { p.clone() } else { p.detach() };
            broadcast_add(&broadcast_mul(&p, &m)?, &t.broadcast_mul(&m.affine(-1.0, 1.0)?)?)
        };
        LatentState {
            mid: pick(&pred.mid, &truth.mid)?,
            last: pick(&pred.last, &truth.last)?,
            points: pick(&pred.points, &truth.points)?,
        }
    };
    if feed.point_noise <= 0.0 {
        return Ok(mixed);
    }
    let n = mixed.points.elem_count();
    let noise: Vec<f32> = (0..n).map(|_| (feed.point_noise * rng.normal()) as f32).collect();
    let noise = Tensor::from_vec(noise, mixed.points.shape(), mixed.points.device())?;
    Ok(LatentState {
        points: mixed.points.add(&noise)?,
        ..mixed
    })
}

/// Predicts the 15 future states of a batch as in training: chunked with scheduled sampling
/// (`feed`), or one-shot.
pub(crate) fn training_rollout(
    predictor: &Predictor,
    history: usize,
    truth: &LatentState,
    feed: &TrainFeedback,
    rng: &mut Rng,
) -> Result<LatentState> {
    let total = truth.steps()?;
    let window = truth.narrow_steps(0, history)?;
    // The clips trained on are in the neighbour prior's bank: leave each one's own entry out.
    let plan = predictor.rollout_plan(&window, true)?;
    match predictor.mode() {
        RolloutMode::Oneshot => predictor.forward_at(&window, &plan, 0),
        RolloutMode::Chunked => {
            let chunk = predictor.steps_per_forward()?;
            let mut window = window;
            let mut preds = Vec::new();
            let mut next = history;
            while next < total {
                let pred = predictor.forward_at(&window, &plan, next - history)?;
                let gt = truth.narrow_steps(next, chunk)?;
                window = slide_window(&window, &mix_states(&pred, &gt, feed, rng)?)?;
                preds.push(pred);
                if feed.backprop_chunks > 0 && preds.len() % feed.backprop_chunks == 0 {
                    window = window.detach();
                }
                next += chunk;
            }
            let refs: Vec<&LatentState> = preds.iter().collect();
            LatentState::cat_steps(&refs)
        }
    }
}

/// The frozen one-shot predictor's forecast points [b, horizon, 2] (normalised) from the true
/// history of `truth`, as it forecasts in service, but with each training clip's own entry left out
/// of the neighbour prior as in training: the targets of `loss.oneshot_teacher`. Untracked.
pub(crate) fn teacher_points(teacher: &Predictor, history: usize, truth: &LatentState) -> Result<Tensor> {
    if teacher.mode() != RolloutMode::Oneshot {
        candle_core::bail!("the teacher of loss.oneshot_teacher is a one-shot predictor");
    }
    let window = truth.narrow_steps(0, history)?;
    let plan = teacher.rollout_plan(&window, true)?;
    Ok(teacher.forward_at(&window, &plan, 0)?.points.detach())
}

/// The weighted loss of a batch, its terms, and the frames decoded for the image terms.
pub(crate) struct PredictorLoss {
    pub(crate) total: Tensor,
    pub(crate) terms: LossTerms,
    /// (first 0-based future step, decoded frames [b, n, 3, s, s]) when an image term was computed.
    pub(crate) decoded: Option<(usize, Tensor)>,
}

/// The paper's weighted loss of predicted future states against the truth, and with `teacher`
/// (`teacher_points`) the `loss.oneshot_teacher` term beyond it.
pub(crate) fn predictor_loss(
    model: &WorldModel,
    pred: &LatentState,
    truth: &Truth,
    history: usize,
    loss: &LossConfig,
    teacher: Option<&Tensor>,
    rng: &mut Rng,
) -> anyhow::Result<PredictorLoss> {
    let dev = pred.points.device().clone();
    let h = pred.steps()?;
    let steps: Vec<usize> = (1..=h).collect();
    let w = losses::step_weights(&steps, h, loss.step_weight_first, loss.step_weight_last, &dev)?;
    let gt = truth.state.narrow_steps(history, h)?;
    let (pg, tg) = (pred.grids()?, gt.grids()?);
    let p_last = truth.state.points.narrow(1, history - 1, 1)?;
    // The trajectory terms' points, in the units `loss.traj_units` measures errors in.
    let scale = traj_unit_scale(loss.traj_units, &truth.sizes, &dev)?;
    let in_units = |p: &Tensor| -> Result<Tensor> {
        match &scale {
            Some(s) => p.broadcast_mul(s),
            None => Ok(p.clone()),
        }
    };
    let (pred_points, gt_points, p_last) = (in_units(&pred.points)?, in_units(&gt.points)?, in_units(&p_last)?);

    let mut terms = LossTerms::default();
    let mut total = Tensor::zeros((), candle_core::DType::F32, &dev)?;
    let mut add = |value: Tensor, weight: f64, slot: &mut f64| -> Result<()> {
        *slot = losses::scalar(&value)?;
        if weight != 0.0 {
            total = total.add(&(value * weight)?)?;
        }
        Ok(())
    };
    let (token_mse, token_cosine) = losses::token_terms(&pg, &tg, &w)?;
    add(token_mse, loss.token_mse, &mut terms.token_mse)?;
    add(token_cosine, loss.token_cosine, &mut terms.token_cosine)?;
    add(
        losses::trajectory_position(&pred_points, &gt_points, &w)?,
        loss.traj_position,
        &mut terms.traj_position,
    )?;
    add(
        losses::velocity(&pred_points, &gt_points, &p_last, &w)?,
        loss.velocity,
        &mut terms.velocity,
    )?;
    add(
        losses::endpoint(&pred_points, &gt_points)?,
        loss.endpoint,
        &mut terms.endpoint,
    )?;
    if let Some(teacher) = teacher {
        add(
            losses::trajectory_position(&pred_points, &in_units(teacher)?, &w)?,
            loss.oneshot_teacher,
            &mut terms.teacher,
        )?;
    }

    let mut decoded_run = None;
    let image_terms = loss.has_image_terms();
    if let (true, Some(frames)) = (image_terms, &truth.frames) {
        // A random contiguous run of decoded steps (all of them by default, as the paper).
        let n = if loss.rgb_steps_per_sample == 0 {
            h
        } else {
            loss.rgb_steps_per_sample.min(h)
        };
        let start = if n < h { rng.below(h - n + 1) } else { 0 };
        let run = LatentState::from_grids(&pg.narrow(1, start, n)?, pred.points.narrow(1, start, n)?)?;
        let decoded = model.decoder.decode_steps(&run.grids()?)?;
        let target = frames.narrow(1, history + start, n)?;
        let run_steps: Vec<usize> = (start + 1..=start + n).collect();
        let wr = losses::step_weights(&run_steps, h, loss.step_weight_first, loss.step_weight_last, &dev)?;
        let wd = match n >= 2 {
            true => Some(losses::step_weights(
                &run_steps[1..],
                h,
                loss.step_weight_first,
                loss.step_weight_last,
                &dev,
            )?),
            false => None,
        };
        let (rgb, sobel, temporal) = losses::frame_terms(&decoded, &target, &wr, wd.as_ref())?;
        add(rgb, loss.rgb, &mut terms.rgb)?;
        add(sobel, loss.sobel, &mut terms.sobel)?;
        if let Some(temporal) = temporal {
            add(temporal, loss.temporal_diff, &mut terms.temporal_diff)?;
        }
        if loss.ssim != 0.0 {
            add(losses::ssim_loss(&decoded, &target, &wr)?, loss.ssim, &mut terms.ssim)?;
        }
        decoded_run = Some((start, decoded));
    }
    terms.total = losses::scalar(&total)?;
    Ok(PredictorLoss {
        total,
        terms,
        decoded: decoded_run,
    })
}

/// Reconstructs each chosen step's frame from its causal latent grid (the same (frame t-1, frame t)
/// clip the rollout history uses). frames: [b, 20, 3, s, s]; `steps` are 0-based anchor indices.
/// Returns (reconstruction, target), each [b, steps, 3, s, s].
pub(crate) fn reconstruct(model: &WorldModel, frames: &Tensor, steps: &[usize]) -> Result<(Tensor, Tensor)> {
    let dev: Device = frames.device().clone();
    let idx = Tensor::new(steps.iter().map(|&s| s as u32).collect::<Vec<_>>().as_slice(), &dev)?;
    let prev = Tensor::new(
        steps
            .iter()
            .map(|&s| s.saturating_sub(1) as u32)
            .collect::<Vec<_>>()
            .as_slice(),
        &dev,
    )?;
    let cur = frames.index_select(&idx, 1)?;
    let before = frames.index_select(&prev, 1)?;
    let (b, k, c, h, w) = cur.dims5()?;
    let clips = Tensor::stack(&[&before, &cur], 3)?.reshape((b * k, c, 2, h, w))?;
    let cfg = model.encoder.config();
    let mean = Tensor::new(&cfg.image_mean, &dev)?.reshape((1, 3, 1, 1, 1))?;
    let std = Tensor::new(&cfg.image_std, &dev)?.reshape((1, 3, 1, 1, 1))?;
    let out = model
        .encoder
        .forward(&clips.broadcast_sub(&mean)?.broadcast_div(&std)?)?;
    let grids = Tensor::cat(&[&out.mid, &out.last], 2)?;
    let recon = model.decoder.forward(&grids)?.reshape((b, k, c, h, w))?;
    Ok((recon, cur))
}

/// Autoencoder / decoder stages: RGB MSE plus the Sobel-edge term (weight `loss.sobel`) and, beyond the
/// paper, the `1 - SSIM` term (weight `loss.ssim`, 0 by default).
pub(crate) fn reconstruction_loss(
    model: &WorldModel,
    frames: &Tensor,
    steps: &[usize],
    cfg: &TrainConfig,
) -> anyhow::Result<(Tensor, LossTerms)> {
    let (recon, target) = reconstruct(model, frames, steps)?;
    reconstruction_terms(&recon, &target, cfg)
}

/// The reconstruction loss of [b, k, 3, s, s] frames against their targets.
pub(crate) fn reconstruction_terms(
    recon: &Tensor,
    target: &Tensor,
    cfg: &TrainConfig,
) -> anyhow::Result<(Tensor, LossTerms)> {
    let k = recon.dim(1)?;
    let w = Tensor::from_vec(vec![1f32 / k as f32; k], k, recon.device())?;
    let rgb = losses::rgb_mse(recon, target, &w)?;
    let sobel = losses::sobel_l1(recon, target, &w)?;
    let mut total = (rgb.clone() + (sobel.clone() * cfg.loss.sobel)?)?;
    let mut ssim = 0.0;
    if cfg.loss.ssim != 0.0 {
        let term = losses::ssim_loss(recon, target, &w)?;
        ssim = losses::scalar(&term)?;
        total = (total + (term * cfg.loss.ssim)?)?;
    }
    let terms = LossTerms {
        total: losses::scalar(&total)?,
        rgb: losses::scalar(&rgb)?,
        sobel: losses::scalar(&sobel)?,
        ssim,
        ..Default::default()
    };
    Ok((total, terms))
}

/// A channel change above this, from the last observed frame to a true future one, marks a moving
/// pixel (`composer.motion_weight`).
const MOVING_PIXEL_CHANGE: f64 = 0.1;

/// The RGB MSE of `recon` against `target` (each [b, s, 3, H, W]) over only the pixels where the
/// target differs from `last_frame` ([b, 3, H, W]) by more than `MOVING_PIXEL_CHANGE` in a channel;
/// zero when none does.
pub(crate) fn moving_pixel_mse(recon: &Tensor, target: &Tensor, last_frame: &Tensor) -> anyhow::Result<Tensor> {
    let moving = target
        .broadcast_sub(&last_frame.unsqueeze(1)?)?
        .abs()?
        .max_keepdim(2)?
        .ge(MOVING_PIXEL_CHANGE)?
        .to_dtype(recon.dtype())?; // [b, s, 1, H, W]
    let count = moving.sum_all()?.to_scalar::<f32>()? as f64 * recon.dim(2)? as f64;
    let squared = (recon - target)?.sqr()?.broadcast_mul(&moving)?.sum_all()?;
    Ok(squared.affine(1.0 / count.max(1.0), 0.0)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::init::seeded_var_builder;
    use crate::model::ModelConfig;
    use candle_core::Var;
    use candle_nn::VarMap;

    fn chunked_predictor(cfg: &ModelConfig) -> Predictor {
        let vars = VarMap::new();
        let vb = seeded_var_builder(&vars, 3, &Device::Cpu);
        Predictor::new(&cfg.predictor, &cfg.encoder, &cfg.rollout, RolloutMode::Chunked, vb).unwrap()
    }

    /// A 20-step truth whose points are a Var, so gradients with respect to them can be read.
    fn truth(cfg: &ModelConfig) -> (LatentState, Var) {
        let dev = Device::Cpu;
        let (n, d) = (cfg.encoder.tokens_per_grid(), cfg.encoder.hidden_size);
        let mut rng = Rng::new(11);
        let mut draw = |len: usize| -> Vec<f32> { (0..len).map(|_| rng.normal() as f32).collect() };
        let mid = Tensor::from_vec(draw(20 * n * d), (1, 20, n, d), &dev).unwrap();
        let last = Tensor::from_vec(draw(20 * n * d), (1, 20, n, d), &dev).unwrap();
        let pts: Vec<f32> = (0..20)
            .flat_map(|t| [0.3 + 0.01 * t as f32, 0.5 - 0.005 * t as f32])
            .collect();
        let points = Var::from_tensor(&Tensor::from_vec(pts, (1, 20, 2), &dev).unwrap()).unwrap();
        (
            LatentState {
                mid,
                last,
                points: points.as_tensor().clone(),
            },
            points,
        )
    }

    /// A random tiny model and a truth of a 480 x 270 clip without frames, with its 15 future steps.
    fn model_and_truth() -> (WorldModel, Truth, LatentState) {
        let cfg = ModelConfig::tiny();
        let (model, _vars) = WorldModel::random(&cfg, &Device::Cpu).unwrap();
        let (state, _) = truth(&cfg);
        let truth = Truth {
            state,
            frames: None,
            sizes: vec![(480, 270)],
        };
        let future = truth.state.narrow_steps(5, 15).unwrap();
        (model, truth, future)
    }

    /// Points normalised on a 480 x 270 frame, moved by (dx, dy) pixels at every step.
    fn moved_px(points: &Tensor, dx: f32, dy: f32) -> Tensor {
        points
            .broadcast_add(&Tensor::from_vec(vec![dx / 480.0, dy / 270.0], (1, 1, 2), &Device::Cpu).unwrap())
            .unwrap()
    }

    #[test]
    fn pixel_units_make_a_pixel_of_error_cost_the_same_in_x_and_in_y() {
        let (model, truth, future) = model_and_truth();
        // The truth's own future, its points moved 12 px right or 12 px down at every step.
        let moved = |dx: f32, dy: f32| LatentState {
            points: moved_px(&future.points, dx, dy),
            ..future.clone()
        };
        let terms = |pred: &LatentState, units: TrajUnits| {
            let loss = LossConfig {
                traj_units: units,
                ..LossConfig::default()
            };
            predictor_loss(&model, pred, &truth, 5, &loss, None, &mut Rng::new(0))
                .unwrap()
                .terms
        };
        let (right, down) = (moved(12.0, 0.0), moved(0.0, 12.0));
        let paper = (
            terms(&right, TrajUnits::Normalised),
            terms(&down, TrajUnits::Normalised),
        );
        let pixels = (terms(&right, TrajUnits::Pixels), terms(&down, TrajUnits::Pixels));
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-4 * b.abs().max(1e-12);
        // The paper's units: 12 px down costs 480 / 270 times 12 px right.
        assert!(paper.0.traj_position > 0.0);
        assert!(close(paper.1.traj_position / paper.0.traj_position, 480.0 / 270.0));
        assert!(close(paper.1.endpoint / paper.0.endpoint, 480.0 / 270.0));
        // Pixel units: the same cost either way, and the longer axis keeps its scale.
        assert!(close(pixels.1.traj_position, pixels.0.traj_position));
        assert!(close(pixels.1.endpoint, pixels.0.endpoint));
        assert!(close(pixels.0.traj_position, paper.0.traj_position));
        // The velocity term sees the offset once, in the step from the last observed point.
        assert!(close(paper.1.velocity / paper.0.velocity, 480.0 / 270.0));
        assert!(close(pixels.1.velocity, pixels.0.velocity));
        // The token terms are untouched by the units.
        assert_eq!(pixels.1.token_mse, paper.1.token_mse);
        // A clip without a size cannot be measured in pixels.
        assert!(traj_unit_scale(TrajUnits::Pixels, &[(480, 0)], &Device::Cpu).is_err());
        assert!(traj_unit_scale(TrajUnits::Normalised, &[(480, 0)], &Device::Cpu)
            .unwrap()
            .is_none());
    }

    #[test]
    fn the_oneshot_teacher_term_is_the_position_term_against_the_teachers_forecast() {
        let (model, truth, future) = model_and_truth();
        let shifted = |dx: f32| moved_px(&future.points, dx, 0.0);
        let pred = LatentState {
            points: shifted(12.0),
            ..future.clone()
        };
        let loss = LossConfig {
            traj_units: TrajUnits::Pixels,
            oneshot_teacher: 3.0,
            ..LossConfig::default()
        };
        let run = |teacher: Option<&Tensor>| {
            predictor_loss(&model, &pred, &truth, 5, &loss, teacher, &mut Rng::new(0)).unwrap()
        };
        let alone = run(None);
        assert_eq!(alone.terms.teacher, 0.0, "no teacher, no term");
        // A teacher that forecasts what the rollout did costs nothing.
        let agree = run(Some(&pred.points));
        assert_eq!(agree.terms.teacher, 0.0);
        assert!((agree.terms.total - alone.terms.total).abs() <= 1e-6 * alone.terms.total.abs());
        // A teacher at the truth: the term is the position term against the truth, weighted 3.
        let at_truth = run(Some(&future.points));
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-5 * b.abs().max(1e-12);
        assert!(at_truth.terms.teacher > 0.0);
        assert!(close(at_truth.terms.teacher, alone.terms.traj_position));
        assert!(close(
            at_truth.terms.total - alone.terms.total,
            3.0 * alone.terms.traj_position
        ));
        // 24 px off where the rollout is 12 px off the truth: twice the cost.
        let far = run(Some(&shifted(-12.0)));
        assert!(close(far.terms.teacher, 2.0 * alone.terms.traj_position));
        // The term alone trains the rollout: its gradient reaches the points.
        let points = Var::from_tensor(&pred.points).unwrap();
        let tracked = LatentState {
            points: points.as_tensor().clone(),
            ..future.clone()
        };
        let teacher_only = LossConfig {
            token_mse: 0.0,
            token_cosine: 0.0,
            traj_position: 0.0,
            velocity: 0.0,
            endpoint: 0.0,
            ..loss.clone()
        };
        let t = predictor_loss(
            &model,
            &tracked,
            &truth,
            5,
            &teacher_only,
            Some(&future.points),
            &mut Rng::new(0),
        )
        .unwrap();
        let g = t
            .total
            .backward()
            .unwrap()
            .get(points.as_tensor())
            .unwrap()
            .to_vec3::<f32>()
            .unwrap();
        // 12 px right of the teacher at every step: pulled left, the harder the later the step.
        assert!(g[0].iter().all(|p| p[0] > 0.0), "pulled left: {g:?}");
        assert!(g[0].windows(2).all(|w| w[1][0] > w[0][0]), "{g:?}");
    }

    #[test]
    fn the_teachers_forecast_is_a_oneshot_predictors_untracked_horizon() {
        let cfg = ModelConfig::tiny();
        let (state, _) = truth(&cfg);
        let err = teacher_points(&chunked_predictor(&cfg), 5, &state).unwrap_err();
        assert!(err.to_string().contains("one-shot"), "{err}");
        let vars = VarMap::new();
        let vb = seeded_var_builder(&vars, 4, &Device::Cpu);
        let oneshot = Predictor::new(&cfg.predictor, &cfg.encoder, &cfg.rollout, RolloutMode::Oneshot, vb).unwrap();
        let p = teacher_points(&oneshot, 5, &state).unwrap();
        assert_eq!(p.dims(), &[1, 15, 2]);
        assert!(!p.track_op(), "the teacher's targets are constants of the step");
        // The forecast of the history alone: the truth with another future gives the same.
        let other = LatentState {
            mid: Tensor::cat(
                &[
                    &state.mid.narrow(1, 0, 5).unwrap(),
                    &state.mid.narrow(1, 5, 15).unwrap().zeros_like().unwrap(),
                ],
                1,
            )
            .unwrap(),
            points: Tensor::cat(
                &[
                    &state.points.narrow(1, 0, 5).unwrap(),
                    &Tensor::zeros((1, 15, 2), candle_core::DType::F32, &Device::Cpu).unwrap(),
                ],
                1,
            )
            .unwrap(),
            ..state.clone()
        };
        let q = teacher_points(&oneshot, 5, &other).unwrap();
        assert_eq!(p.to_vec3::<f32>().unwrap(), q.to_vec3::<f32>().unwrap());
    }

    /// The last chunk's points as a function of the history: with rho = 1 its window holds only
    /// predictions, so the history reaches it only through fed-back predictions.
    fn last_chunk_grad_norm(backprop: bool, backprop_chunks: usize) -> f32 {
        let cfg = ModelConfig::tiny();
        let predictor = chunked_predictor(&cfg);
        let (truth, points) = truth(&cfg);
        let feed = TrainFeedback {
            rho: 1.0,
            backprop,
            point_noise: 0.0,
            backprop_chunks,
        };
        let pred = training_rollout(&predictor, 5, &truth, &feed, &mut Rng::new(1)).unwrap();
        let last_chunk = pred.points.narrow(1, 12, 3).unwrap().sum_all().unwrap();
        let grads = last_chunk.backward().unwrap();
        grads
            .get(points.as_tensor())
            .map(|g| g.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap())
            .unwrap_or(0.0)
    }

    #[test]
    fn the_moving_pixel_mse_scores_only_the_pixels_that_change_from_the_last_frame() {
        let dev = Device::Cpu;
        let last = Tensor::full(0.5f32, (1, 3, 4, 4), &dev).unwrap();
        // Step 0 is static; step 1 changes one pixel (row 1, column 2) in its red channel only.
        let mut t = vec![0.5f32; 2 * 3 * 16];
        t[48 + 6] = 0.9;
        let target = Tensor::from_vec(t, (1, 2, 3, 4, 4), &dev).unwrap();
        // Off by 0.2 everywhere: the MSE over the one moving pixel's three channels is 0.04.
        let recon = (&target + 0.2).unwrap();
        let mse = moving_pixel_mse(&recon, &target, &last)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!((mse - 0.04).abs() < 1e-6, "{mse}");
        // Nothing moves: zero, not a division by zero.
        let still = Tensor::full(0.5f32, (1, 2, 3, 4, 4), &dev).unwrap();
        let zero = moving_pixel_mse(&recon, &still, &last)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(zero, 0.0);
    }

    #[test]
    fn gradients_flow_through_the_rollout_only_when_asked() {
        assert_eq!(
            last_chunk_grad_norm(false, 0),
            0.0,
            "the paper's rollout detaches fed-back states"
        );
        let g = last_chunk_grad_norm(true, 0);
        assert!(g.is_finite() && g > 0.0, "gradient norm through the rollout: {g}");
        // Truncated to two chunks (detached after chunks 2 and 4), the fifth chunk's window holds
        // nothing the history reaches it through; truncated to five, it is the whole rollout.
        assert_eq!(
            last_chunk_grad_norm(true, 2),
            0.0,
            "the truncation let the gradient through"
        );
        assert_eq!(last_chunk_grad_norm(true, 5), g);
    }

    #[test]
    fn training_with_the_neighbour_prior_never_takes_the_clips_own_future() {
        let mut cfg = ModelConfig::tiny();
        cfg.predictor.traj_prior = crate::model::config::TrajPrior::Neighbour;
        let (truth, _) = truth(&cfg);
        let own: Vec<[f64; 2]> = truth
            .points
            .squeeze(0)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap()
            .iter()
            .map(|p| [p[0] as f64, p[1] as f64])
            .collect();
        // The clip itself and three others whose futures bend away from it.
        let (mut h, mut f) = (vec![own[..5].to_vec()], vec![own[5..].to_vec()]);
        for c in 1..=3 {
            let bent: Vec<[f64; 2]> = own
                .iter()
                .enumerate()
                .map(|(t, p)| {
                    [
                        p[0] + 1e-4 * c as f64,
                        p[1] + if t >= 5 { 0.002 * c as f64 * (t - 4) as f64 } else { 0.0 },
                    ]
                })
                .collect();
            h.push(bent[..5].to_vec());
            f.push(bent[5..].to_vec());
        }
        let bank = crate::model::neighbours::NeighbourBaseline::fit(&h, &f, 2).unwrap();
        let vars = VarMap::new();
        let vb = seeded_var_builder(&vars, 3, &Device::Cpu);
        let predictor = Predictor::new(&cfg.predictor, &cfg.encoder, &cfg.rollout, RolloutMode::Chunked, vb)
            .unwrap()
            .with_prior(Some(std::sync::Arc::new(bank.clone())))
            .unwrap();
        for (name, var) in vars.data().lock().unwrap().iter() {
            if crate::model::predictor::TRAJ_HEAD_OUTPUT.contains(&name.as_str()) {
                var.set(&var.zeros_like().unwrap()).unwrap();
            }
        }
        let feed = TrainFeedback {
            rho: 1.0,
            backprop: false,
            point_noise: 0.0,
            backprop_chunks: 0,
        };
        let pred = training_rollout(&predictor, 5, &truth, &feed, &mut Rng::new(1)).unwrap();
        let got = pred.points.squeeze(0).unwrap().to_vec2::<f32>().unwrap();
        let close = |want: &[[f64; 2]]| {
            got.iter()
                .zip(want)
                .all(|(g, w)| (g[0] as f64 - w[0]).abs() < 1e-5 && (g[1] as f64 - w[1]).abs() < 1e-5)
        };
        assert!(close(&bank.predict_leaving_out_exact(&own[..5]).unwrap()), "{got:?}");
        assert!(
            !close(&bank.predict(&own[..5]).unwrap()),
            "the clip's own entry was a neighbour"
        );
    }

    #[test]
    fn point_noise_perturbs_fed_back_points_only_when_set() {
        let cfg = ModelConfig::tiny();
        let (truth, _) = truth(&cfg);
        let (pred, gt) = (truth.narrow_steps(5, 3).unwrap(), truth.narrow_steps(8, 3).unwrap());
        let diff = |noise: f64| -> Vec<f32> {
            let feed = TrainFeedback {
                rho: 0.0,
                backprop: false,
                point_noise: noise,
                backprop_chunks: 0,
            };
            let mixed = mix_states(&pred, &gt, &feed, &mut Rng::new(5)).unwrap();
            (mixed.points - &gt.points)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap()
        };
        assert!(diff(0.0).iter().all(|&d| d == 0.0));
        let d = diff(0.01);
        assert!(d.iter().all(|&x| x != 0.0 && x.abs() < 0.06), "{d:?}");
    }
}

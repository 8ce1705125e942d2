//! Chunked autoregressive rollout and direct one-shot prediction over the same predictor API.

use candle_core::Result;

use super::config::{RolloutConfig, RolloutMode};
use super::predictor::Predictor;
use super::state::{slide_window, LatentState};

/// Forecasts `horizon` future states from a history window of `rollout.history` states.
///
/// Chunked: each forward predicts `chunk` states; the oldest `chunk` states of the window are dropped
/// and the predictions appended (`slide_window`), `horizon / chunk` times. Inference feeds back only
/// the model's own predictions (fully closed loop).
///
/// One-shot: one forward predicts all `rollout.horizon` states; the first `horizon` are kept.
///
/// With the `neighbour` trajectory prior, its forecast is made once from `history` and each chunk
/// takes its own steps of it (`Predictor::forward_at`).
pub fn rollout(
    predictor: &Predictor,
    rollout: &RolloutConfig,
    history: &LatentState,
    horizon: usize,
) -> Result<LatentState> {
    rollout_each(predictor, rollout, history, horizon, &mut |_| Ok(()))
}

/// `rollout`, handing each forward's prediction to `on_predicted` as soon as it exists: every chunk
/// of a chunked rollout in turn (before the next is predicted), the whole horizon of a one-shot
/// prediction at once. The service streams a forecast chunk by chunk from here.
pub fn rollout_each(
    predictor: &Predictor,
    rollout: &RolloutConfig,
    history: &LatentState,
    horizon: usize,
    on_predicted: &mut dyn FnMut(&LatentState) -> Result<()>,
) -> Result<LatentState> {
    rollout.check_horizon(horizon).map_err(candle_core::Error::msg)?;
    match predictor.mode() {
        RolloutMode::Oneshot => {
            let pred = predictor.forward(history)?.narrow_steps(0, horizon)?;
            on_predicted(&pred)?;
            Ok(pred)
        }
        RolloutMode::Chunked => {
            let chunk = predictor.steps_per_forward()?;
            let plan = predictor.rollout_plan(history, false)?;
            let mut window = history.clone();
            let mut chunks = Vec::with_capacity(horizon / chunk);
            for j in 0..horizon / chunk {
                let pred = predictor.forward_at(&window, &plan, j * chunk)?;
                on_predicted(&pred)?;
                window = slide_window(&window, &pred)?;
                chunks.push(pred);
            }
            let refs: Vec<&LatentState> = chunks.iter().collect();
            LatentState::cat_steps(&refs)
        }
    }
}

/// What the chunked rollout slides into its window after each chunk, in place of its own
/// predictions (the diagnosis rows of `surgwam eval --diagnose`). Both false is `rollout`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize, serde::Deserialize)]
pub struct Feedback {
    /// Slide in the true latents (mid and last grids) of the chunk's steps instead of the predicted ones.
    pub true_latents: bool,
    /// Slide in the true points of the chunk's steps instead of the predicted ones.
    pub true_points: bool,
}

impl Feedback {
    /// Predictions only (closed loop): what `rollout` does.
    pub const CLOSED_LOOP: Feedback = Feedback {
        true_latents: false,
        true_points: false,
    };
    /// True latents and true points (teacher forcing).
    pub const TEACHER_FORCED: Feedback = Feedback {
        true_latents: true,
        true_points: true,
    };

    /// Whether anything true is fed back (then `truth` must hold the future steps).
    pub(crate) fn uses_truth(self) -> bool {
        self.true_latents || self.true_points
    }
}

/// The chunked rollout of `rollout`, except that after each chunk the window slides with the true
/// latents and / or points of that chunk's steps, as `feed` says, instead of the model's own.
///
/// `truth` holds the whole clip: steps `0..rollout.history` are the history window, step
/// `rollout.history + i` the truth of predicted step i (needed for `i < horizon` whenever
/// `feed.uses_truth()`). The returned state is what the predictor predicted for every step, chunk
/// after chunk; the truth is only ever fed back, never returned. With `Feedback::CLOSED_LOOP` the
/// result is `rollout` on the history, bit for bit; with `Feedback::TEACHER_FORCED` chunk j is one
/// forward on the true window (steps `j * chunk .. j * chunk + history`). A one-shot predictor feeds
/// nothing back: its result is `rollout` whatever `feed` says.
pub fn rollout_with_feedback(
    predictor: &Predictor,
    rollout_cfg: &RolloutConfig,
    truth: &LatentState,
    horizon: usize,
    feed: Feedback,
) -> Result<LatentState> {
    rollout_cfg.check_horizon(horizon).map_err(candle_core::Error::msg)?;
    let k = rollout_cfg.history;
    let have = truth.steps()?;
    let need = if feed.uses_truth() { k + horizon } else { k };
    if have < need {
        candle_core::bail!(
            "the truth has {have} steps; feeding back true {} for {horizon} predicted steps needs {need} \
             ({k} history + {horizon})",
            match (feed.true_latents, feed.true_points) {
                (true, true) => "latents and points",
                (true, false) => "latents",
                _ => "points",
            }
        );
    }
    let history = truth.narrow_steps(0, k)?;
    match predictor.mode() {
        RolloutMode::Oneshot => rollout(predictor, rollout_cfg, &history, horizon),
        RolloutMode::Chunked => {
            let chunk = predictor.steps_per_forward()?;
            let plan = predictor.rollout_plan(&history, false)?;
            let mut window = history;
            let mut chunks = Vec::with_capacity(horizon / chunk);
            for j in 0..horizon / chunk {
                let pred = predictor.forward_at(&window, &plan, j * chunk)?;
                let fed = if feed.uses_truth() {
                    let t = truth.narrow_steps(k + j * chunk, chunk)?;
                    let (mid, last) = if feed.true_latents {
                        (t.mid, t.last)
                    } else {
                        (pred.mid.clone(), pred.last.clone())
                    };
                    let points = if feed.true_points {
                        t.points
                    } else {
                        pred.points.clone()
                    };
                    LatentState { mid, last, points }
                } else {
                    pred.clone()
                };
                window = slide_window(&window, &fed)?;
                chunks.push(pred);
            }
            let refs: Vec<&LatentState> = chunks.iter().collect();
            LatentState::cat_steps(&refs)
        }
    }
}

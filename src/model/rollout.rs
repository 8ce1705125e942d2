//! Chunked autoregressive rollout and direct one-shot prediction over the same predictor API.

use candle_core::Result;

use super::config::{RolloutConfig, RolloutMode};
use super::predictor::Predictor;
use super::state::{slide_window, LatentState};

/// Checks that `horizon` is a positive multiple of the chunk, at most the configured maximum.
pub fn check_horizon(rollout: &RolloutConfig, horizon: usize) -> std::result::Result<(), String> {
    if horizon == 0 || horizon % rollout.chunk != 0 || horizon > rollout.horizon {
        return Err(format!(
            "horizon {horizon} must be a multiple of {} between {} and {}",
            rollout.chunk, rollout.chunk, rollout.horizon
        ));
    }
    Ok(())
}

/// Forecasts `horizon` future states from a history window of `rollout.history` states.
///
/// Chunked: each forward predicts `chunk` states; the oldest `chunk` states of the window are dropped
/// and the predictions appended (`slide_window`), `horizon / chunk` times. Inference feeds back only
/// the model's own predictions (fully closed loop).
///
/// One-shot: one forward predicts all `rollout.horizon` states; the first `horizon` are kept.
pub fn rollout(
    predictor: &Predictor,
    rollout: &RolloutConfig,
    history: &LatentState,
    horizon: usize,
) -> Result<LatentState> {
    check_horizon(rollout, horizon).map_err(candle_core::Error::msg)?;
    match predictor.mode() {
        RolloutMode::Oneshot => predictor.forward(history)?.narrow_steps(0, horizon),
        RolloutMode::Chunked => {
            let chunk = predictor.steps_per_forward()?;
            let mut window = history.clone();
            let mut chunks = Vec::with_capacity(horizon / chunk);
            for _ in 0..horizon / chunk {
                let pred = predictor.forward(&window)?;
                window = slide_window(&window, &pred)?;
                chunks.push(pred);
            }
            let refs: Vec<&LatentState> = chunks.iter().collect();
            LatentState::cat_steps(&refs)
        }
    }
}

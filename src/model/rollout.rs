//! Chunked autoregressive rollout and direct one-shot prediction over the same predictor API.

use candle_core::{Result, Tensor};

use super::config::{EnsembleMean, EnsembleNoise, RolloutConfig, RolloutMode};
use super::predictor::Predictor;
use super::state::{slide_window, LatentState};
use crate::rng::Rng;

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
///
/// With `rollout.ensemble` > 1 (beyond the paper) the forecast is the mean of several rollouts
/// from noisy copies of the history or with noisy fed-back points (`RolloutConfig::ensemble`).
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
            // One forward feeds nothing back, so only noise on the history makes members differ.
            let pred = if rollout.ensemble > 1 && rollout.ensemble_noise_at == EnsembleNoise::History {
                let all = predictor.forward(&ensemble_histories(rollout, history)?)?;
                member_mean(&all, rollout.ensemble, history.batch()?, rollout.ensemble_mean)?
            } else {
                predictor.forward(history)?
            };
            let pred = pred.narrow_steps(0, horizon)?;
            on_predicted(&pred)?;
            Ok(pred)
        }
        RolloutMode::Chunked => {
            let chunk = predictor.steps_per_forward()?;
            let members = rollout.ensemble.max(1);
            let batch = history.batch()?;
            // The members ride in one batch, member-major: rows m * batch .. (m + 1) * batch.
            let start = if members > 1 {
                ensemble_histories(rollout, history)?
            } else {
                history.clone()
            };
            let plan = predictor.rollout_plan(&start, false)?;
            let mut window = start;
            let mut chunks = Vec::with_capacity(horizon / chunk);
            for j in 0..horizon / chunk {
                let pred = predictor.forward_at(&window, &plan, j * chunk)?;
                // Each member feeds back its own predictions; only the forecast is the mean.
                let fed = if members > 1 && rollout.ensemble_noise_at == EnsembleNoise::Feedback {
                    LatentState {
                        points: with_member_noise(rollout, &pred.points, batch, j as u64 + 1)?,
                        ..pred.clone()
                    }
                } else {
                    pred.clone()
                };
                window = slide_window(&window, &fed)?;
                let pred = if members > 1 {
                    member_mean(&pred, members, batch, rollout.ensemble_mean)?
                } else {
                    pred
                };
                on_predicted(&pred)?;
                chunks.push(pred);
            }
            let refs: Vec<&LatentState> = chunks.iter().collect();
            LatentState::cat_steps(&refs)
        }
    }
}

/// The ensemble's starting windows: `rollout.ensemble` copies of `history` along the batch dim,
/// member-major; with `ensemble_noise_at = "history"` member m > 0 gets Gaussian noise of
/// `ensemble_point_noise` on its points (member 0 never does).
fn ensemble_histories(rollout: &RolloutConfig, history: &LatentState) -> Result<LatentState> {
    let copies = vec![history; rollout.ensemble];
    let stacked = LatentState::cat_batch(&copies)?;
    if rollout.ensemble_noise_at != EnsembleNoise::History {
        return Ok(stacked);
    }
    let points = with_member_noise(rollout, &stacked.points, history.batch()?, 0)?;
    Ok(LatentState { points, ..stacked })
}

/// `points` of a member-major ensemble ([members * batch, steps, 2]) with each member m > 0's
/// Gaussian noise of `ensemble_point_noise` added, in antithetic pairs (`ensemble` is odd). Draw `draw` (0 for the history, j + 1 after chunk
/// j) of (member, step, coordinate) comes from `ensemble_seed` alone, so every clip of a batch gets
/// the same draws and a clip's forecast does not depend on its batch.
fn with_member_noise(rollout: &RolloutConfig, points: &Tensor, batch: usize, draw: u64) -> Result<Tensor> {
    let members = rollout.ensemble;
    let (steps, coords) = (points.dim(1)?, points.dim(2)?);
    let sigma = f64::from(rollout.ensemble_point_noise);
    let per_member = steps * coords;
    let mut noise = vec![0f32; members * per_member];
    // Antithetic pairs: member 2q - 1 draws e, member 2q takes -e. The draws are the same for
    // every clip, so unpaired ones would not average out over clips either: their mean would shift
    // every forecast the same way. Paired, the noise sums to zero over the members.
    for q in 1..=(members - 1) / 2 {
        let mut rng = Rng::derive(rollout.ensemble_seed, &[ENSEMBLE_NOISE, q as u64, draw]);
        for i in 0..per_member {
            let e = (sigma * rng.normal()) as f32;
            noise[(2 * q - 1) * per_member + i] = e;
            noise[2 * q * per_member + i] = -e;
        }
    }
    let noise = Tensor::from_vec(noise, (members, 1, steps, coords), points.device())?.to_dtype(points.dtype())?;
    points
        .reshape((members, batch, steps, coords))?
        .broadcast_add(&noise)?
        .reshape((members * batch, steps, coords))
}

/// The forecast of a member-major ensemble prediction of `members * batch` rows: the members' mean
/// points, and their mean latents (`EnsembleMean::All`) or member 0's (`EnsembleMean::Points`).
fn member_mean(pred: &LatentState, members: usize, batch: usize, what: EnsembleMean) -> Result<LatentState> {
    let mean = |t: &Tensor| -> Result<Tensor> {
        let mut dims = t.dims().to_vec();
        dims[0] = batch;
        dims.insert(0, members);
        t.reshape(dims)?.mean(0)
    };
    let (mid, last) = match what {
        EnsembleMean::All => (mean(&pred.mid)?, mean(&pred.last)?),
        EnsembleMean::Points => (pred.mid.narrow(0, 0, batch)?, pred.last.narrow(0, 0, batch)?),
    };
    Ok(LatentState {
        mid,
        last,
        points: mean(&pred.points)?,
    })
}

/// `Rng::derive` label of the ensemble's point noise.
const ENSEMBLE_NOISE: u64 = 0xe75e_b1e0;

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
/// nothing back: its result is `rollout` whatever `feed` says. A `rollout.ensemble` applies to the
/// closed loop only; a rollout fed anything true is the single rollout from the history as given.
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
    if !feed.uses_truth() {
        return rollout(predictor, rollout_cfg, &history, horizon);
    }
    match predictor.mode() {
        RolloutMode::Oneshot => rollout(predictor, rollout_cfg, &history, horizon),
        RolloutMode::Chunked => {
            let chunk = predictor.steps_per_forward()?;
            let plan = predictor.rollout_plan(&history, false)?;
            let mut window = history;
            let mut chunks = Vec::with_capacity(horizon / chunk);
            for j in 0..horizon / chunk {
                let pred = predictor.forward_at(&window, &plan, j * chunk)?;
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
                let fed = LatentState { mid, last, points };
                window = slide_window(&window, &fed)?;
                chunks.push(pred);
            }
            let refs: Vec<&LatentState> = chunks.iter().collect();
            LatentState::cat_steps(&refs)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::max_diff;
    use crate::model::{ModelConfig, WorldModel};
    use candle_core::Device;

    /// A random tiny model and the encoded history of `batch` clips with different point tracks.
    fn setup(batch: usize) -> (WorldModel, LatentState) {
        let mut cfg = ModelConfig::tiny();
        // Heads far from zero, so the forecast is not close to linear in the points (antithetic
        // noise would cancel in a linear one, and the tests could not see the members differ).
        cfg.predictor.head_init_std = 0.3;
        let dev = Device::Cpu;
        let (model, _vars) = WorldModel::random(&cfg, &dev).unwrap();
        let (k, s) = (cfg.rollout.history, cfg.encoder.image_size);
        let frames = Tensor::rand(0f32, 1f32, (batch, k, 3, s, s), &dev).unwrap();
        let pts: Vec<f32> = (0..batch)
            .flat_map(|b| (0..k).flat_map(move |t| [0.3 + 0.01 * (t + b) as f32, 0.6 - 0.02 * t as f32]))
            .collect();
        let points = Tensor::from_vec(pts, (batch, k, 2), &dev).unwrap();
        let history = model.encode_history(&frames, &points).unwrap();
        (model, history)
    }

    fn ensemble(members: usize, noise: f32) -> RolloutConfig {
        RolloutConfig {
            ensemble: members,
            ensemble_point_noise: noise,
            ensemble_seed: 3,
            ..RolloutConfig::default()
        }
    }

    fn assert_close(a: &LatentState, b: &LatentState, tol: f32, what: &str) {
        for (x, y, f) in [
            (&a.mid, &b.mid, "mid"),
            (&a.last, &b.last, "last"),
            (&a.points, &b.points, "points"),
        ] {
            let d = max_diff(x, y);
            assert!(d <= tol, "{what}: {f} differs by {d}");
        }
    }

    #[test]
    fn an_ensemble_is_the_mean_of_its_members_own_rollouts() {
        let (model, history) = setup(2);
        let p = model.predictor(RolloutMode::Chunked).unwrap();
        let cfg = ensemble(3, 0.01);
        let got = rollout(p, &cfg, &history, 15).unwrap();
        // Each member rolled out alone from its own noisy history, feeding back its own predictions.
        let starts = ensemble_histories(&cfg, &history).unwrap();
        let single = RolloutConfig::default();
        let members: Vec<LatentState> = (0..3)
            .map(|m| rollout(p, &single, &starts.narrow(0, 2 * m, 2).unwrap(), 15).unwrap())
            .collect();
        let mean = |f: fn(&LatentState) -> &Tensor| {
            let sum = members
                .iter()
                .skip(1)
                .fold(f(&members[0]).clone(), |acc, m| (acc + f(m)).unwrap());
            (sum / 3.0).unwrap()
        };
        let want = LatentState {
            mid: mean(|s| &s.mid),
            last: mean(|s| &s.last),
            points: mean(|s| &s.points),
        };
        assert_close(&got, &want, 1e-5, "ensemble against its members");
        // The noise acts: the ensemble is not the single rollout.
        let plain = rollout(p, &single, &history, 15).unwrap();
        assert!(max_diff(&got.points, &plain.points) > 1e-4);
        // And it is a function of the input: the same call gives the same forecast.
        assert_close(&rollout(p, &cfg, &history, 15).unwrap(), &got, 0.0, "a second call");
    }

    #[test]
    fn ensemble_noise_spares_member_zero_comes_in_opposite_pairs_and_is_the_same_for_every_clip() {
        let (model, history) = setup(2);
        let cfg = ensemble(5, 0.02);
        let starts = ensemble_histories(&cfg, &history).unwrap();
        assert_eq!(starts.batch().unwrap(), 10);
        assert_eq!(max_diff(&starts.points.narrow(0, 0, 2).unwrap(), &history.points), 0.0);
        assert_eq!(max_diff(&starts.last.narrow(0, 8, 2).unwrap(), &history.last), 0.0);
        let noise = starts
            .points
            .reshape((5, 2, 5, 2))
            .unwrap()
            .broadcast_sub(&history.points.unsqueeze(0).unwrap())
            .unwrap();
        // Clip 0 and clip 1 of each member carry the same draws.
        let (a, b) = (noise.narrow(1, 0, 1).unwrap(), noise.narrow(1, 1, 1).unwrap());
        assert!(max_diff(&a, &b) < 1e-6);
        // Members 1 and 2, 3 and 4 carry opposite draws, different from pair to pair.
        let member = |m: usize| noise.narrow(0, m, 1).unwrap();
        assert!(max_diff(&member(1), &member(2).neg().unwrap()) < 1e-6);
        assert!(max_diff(&member(3), &member(4).neg().unwrap()) < 1e-6);
        assert!(max_diff(&member(1), &member(3)) > 1e-3);
        let drawn: Vec<f32> = noise.narrow(0, 1, 4).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let rms = (drawn.iter().map(|v| v * v).sum::<f32>() / drawn.len() as f32).sqrt();
        assert!((0.01..0.04).contains(&rms), "noise rms {rms} for sigma 0.02");
        // A clip's forecast does not depend on the batch it rides in.
        let p = model.predictor(RolloutMode::Chunked).unwrap();
        let both = rollout(p, &cfg, &history, 6).unwrap();
        let alone = rollout(p, &cfg, &history.narrow(0, 1, 1).unwrap(), 6).unwrap();
        assert_close(&both.narrow(0, 1, 1).unwrap(), &alone, 1e-5, "clip 1 alone");
    }

    #[test]
    fn feedback_noise_spares_the_first_chunk_and_a_points_mean_keeps_the_plain_latents() {
        let (model, history) = setup(2);
        let p = model.predictor(RolloutMode::Chunked).unwrap();
        let single = rollout(p, &RolloutConfig::default(), &history, 15).unwrap();
        let feedback = RolloutConfig {
            ensemble_noise_at: EnsembleNoise::Feedback,
            ..ensemble(5, 0.02)
        };
        let got = rollout(p, &feedback, &history, 15).unwrap();
        // Chunk 1 is predicted from the history alone, the same for every member.
        assert_close(
            &got.narrow_steps(0, 3).unwrap(),
            &single.narrow_steps(0, 3).unwrap(),
            1e-5,
            "chunk 1",
        );
        // From chunk 2 on the members have fed back different points.
        let later = |s: &LatentState| s.narrow_steps(3, 12).unwrap();
        assert!(max_diff(&later(&got).points, &later(&single).points) > 1e-4);
        assert!(max_diff(&later(&got).last, &later(&single).last) > 1e-6);
        // Averaging the points only leaves member 0's latents: the single rollout's, whatever the noise.
        for noise_at in [EnsembleNoise::History, EnsembleNoise::Feedback] {
            let points_only = RolloutConfig {
                ensemble_noise_at: noise_at,
                ensemble_mean: EnsembleMean::Points,
                ..ensemble(5, 0.02)
            };
            let got = rollout(p, &points_only, &history, 15).unwrap();
            assert_eq!(max_diff(&got.mid, &single.mid), 0.0, "{noise_at:?}");
            assert_eq!(max_diff(&got.last, &single.last), 0.0, "{noise_at:?}");
            assert!(max_diff(&got.points, &single.points) > 1e-4, "{noise_at:?}");
        }
    }

    #[test]
    fn a_noiseless_ensemble_is_the_single_rollout_and_one_shot_averages_noisy_histories_only() {
        let (model, history) = setup(1);
        let single = RolloutConfig::default();
        for mode in [RolloutMode::Chunked, RolloutMode::Oneshot] {
            let p = model.predictor(mode).unwrap();
            let want = rollout(p, &single, &history, 15).unwrap();
            assert_close(
                &rollout(p, &ensemble(3, 0.0), &history, 15).unwrap(),
                &want,
                1e-4,
                "noiseless",
            );
        }
        let p = model.predictor(RolloutMode::Oneshot).unwrap();
        let plain = rollout(p, &single, &history, 15).unwrap();
        // History noise: the mean of the members' forwards.
        let cfg = ensemble(3, 0.1);
        let starts = ensemble_histories(&cfg, &history).unwrap();
        let sum = (0..3).fold(None, |acc: Option<Tensor>, m| {
            let f = p.forward(&starts.narrow(0, m, 1).unwrap()).unwrap().points;
            Some(acc.map_or(f.clone(), |a| (a + f).unwrap()))
        });
        let want = (sum.unwrap() / 3.0).unwrap();
        let got = rollout(p, &cfg, &history, 15).unwrap();
        assert!(max_diff(&got.points, &want) < 1e-6);
        assert!(max_diff(&got.points, &plain.points) > 1e-4);
        // Feedback noise: one forward feeds nothing back, so it is the single forward.
        let feedback = RolloutConfig {
            ensemble_noise_at: EnsembleNoise::Feedback,
            ..cfg
        };
        assert_close(
            &rollout(p, &feedback, &history, 15).unwrap(),
            &plain,
            0.0,
            "one-shot, feedback noise",
        );
    }
}

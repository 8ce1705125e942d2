//! `model::rollout::rollout_with_feedback`, the rollout behind `surgwam eval --diagnose`: with nothing
//! fed back it is `rollout`; with everything fed back each chunk is a forward on the true window; the
//! mixed modes slide in exactly the parts they name.

mod common;
use candle_core::{Device, Tensor};
use common::max_abs_diff;
use surgwam::model::rollout::{rollout, rollout_with_feedback, Feedback};
use surgwam::model::state::{slide_window, LatentState};
use surgwam::model::{ModelConfig, RolloutMode, WorldModel};

const STEPS: usize = 20;

/// A seeded random model (plain weights, as a loaded bundle) and a clip's true state over 20 steps:
/// random frames encoded by the causal rule, points on a curve.
fn setup() -> (WorldModel, LatentState) {
    let dev = Device::Cpu;
    let cfg = ModelConfig::tiny();
    let model = WorldModel::random_frozen(&cfg, 11, &dev).unwrap();
    let s = cfg.encoder.image_size;
    let frames = Tensor::rand(0f32, 1f32, (1, STEPS, 3, s, s), &dev).unwrap();
    let pts: Vec<f32> = (0..STEPS)
        .flat_map(|t| {
            let t = t as f32;
            [0.2 + 0.03 * t, 0.5 + 0.2 * (0.3 * t).sin()]
        })
        .collect();
    let points = Tensor::from_vec(pts, (1, STEPS, 2), &dev).unwrap();
    let truth = model.encode_history(&frames, &points).unwrap();
    (model, truth)
}

fn assert_same(a: &LatentState, b: &LatentState, tol: f32, what: &str) {
    for (x, y, f) in [
        (&a.mid, &b.mid, "mid"),
        (&a.last, &b.last, "last"),
        (&a.points, &b.points, "points"),
    ] {
        let d = max_abs_diff(x, y);
        assert!(d <= tol, "{what}: {f} differs by {d}");
    }
}

fn feed(true_latents: bool, true_points: bool) -> Feedback {
    Feedback {
        true_latents,
        true_points,
    }
}

#[test]
fn closed_loop_feedback_is_rollout_bit_for_bit() {
    let (model, truth) = setup();
    let cfg = &model.cfg.rollout;
    let p = model.predictor(RolloutMode::Chunked).unwrap();
    let history = truth.narrow_steps(0, cfg.history).unwrap();
    for horizon in [3, 15] {
        let want = rollout(p, cfg, &history, horizon).unwrap();
        let got = rollout_with_feedback(p, cfg, &truth, horizon, Feedback::CLOSED_LOOP).unwrap();
        assert_eq!(got.steps().unwrap(), horizon);
        assert_same(&got, &want, 0.0, &format!("closed loop, horizon {horizon}"));
        // Nothing true is fed back, so the history alone is enough.
        let got = rollout_with_feedback(p, cfg, &history, horizon, Feedback::CLOSED_LOOP).unwrap();
        assert_same(&got, &want, 0.0, "closed loop from the history alone");
    }
}

#[test]
fn teacher_forced_chunks_are_forwards_on_the_true_window() {
    let (model, truth) = setup();
    let cfg = &model.cfg.rollout;
    let p = model.predictor(RolloutMode::Chunked).unwrap();
    let c = cfg.chunk;
    let tf = rollout_with_feedback(p, cfg, &truth, 15, Feedback::TEACHER_FORCED).unwrap();
    assert_eq!(tf.steps().unwrap(), 15);
    for j in 0..15 / c {
        let want = p.forward(&truth.narrow_steps(j * c, cfg.history).unwrap()).unwrap();
        assert_same(&tf.narrow_steps(j * c, c).unwrap(), &want, 0.0, &format!("chunk {j}"));
    }
    // The truth is fed back, never returned: the predictions differ from the true future.
    let d = max_abs_diff(&tf.points, &truth.narrow_steps(cfg.history, 15).unwrap().points);
    assert!(d > 1e-4, "teacher-forced points equal the truth ({d})");
    // And feeding the truth back changes chunks 2.. against the closed loop (chunk 1 is the same).
    let closed = rollout(p, cfg, &truth.narrow_steps(0, cfg.history).unwrap(), 15).unwrap();
    assert_same(
        &tf.narrow_steps(0, c).unwrap(),
        &closed.narrow_steps(0, c).unwrap(),
        0.0,
        "chunk 0",
    );
    let d = max_abs_diff(
        &tf.narrow_steps(c, 15 - c).unwrap().mid,
        &closed.narrow_steps(c, 15 - c).unwrap().mid,
    );
    assert!(d > 1e-4, "teacher forcing did not change the later chunks ({d})");
}

#[test]
fn mixed_feedback_slides_in_exactly_the_parts_it_names() {
    let (model, truth) = setup();
    let cfg = &model.cfg.rollout;
    let p = model.predictor(RolloutMode::Chunked).unwrap();
    let (k, c) = (cfg.history, cfg.chunk);
    for (tl, tp) in [(false, true), (true, false)] {
        let got = rollout_with_feedback(p, cfg, &truth, 9, feed(tl, tp)).unwrap();
        // The rule written out: predicted and true parts combined by hand.
        let mut window = truth.narrow_steps(0, k).unwrap();
        let mut chunks = Vec::new();
        for j in 0..3 {
            let pred = p.forward(&window).unwrap();
            let t = truth.narrow_steps(k + j * c, c).unwrap();
            let fed = LatentState {
                mid: if tl { t.mid.clone() } else { pred.mid.clone() },
                last: if tl { t.last.clone() } else { pred.last.clone() },
                points: if tp { t.points.clone() } else { pred.points.clone() },
            };
            window = slide_window(&window, &fed).unwrap();
            chunks.push(pred);
        }
        let want = LatentState::cat_steps(&chunks.iter().collect::<Vec<_>>()).unwrap();
        assert_same(&got, &want, 0.0, &format!("true latents {tl}, true points {tp}"));
        // Each mixed mode differs from both closed loop and teacher forcing after the first chunk.
        for other in [Feedback::CLOSED_LOOP, Feedback::TEACHER_FORCED] {
            let o = rollout_with_feedback(p, cfg, &truth, 9, other).unwrap();
            let d = max_abs_diff(
                &got.narrow_steps(c, 9 - c).unwrap().points,
                &o.narrow_steps(c, 9 - c).unwrap().points,
            );
            assert!(d > 1e-6, "({tl}, {tp}) equals {other:?} ({d})");
        }
    }
}

#[test]
fn feedback_needs_the_future_and_oneshot_ignores_it() {
    let (model, truth) = setup();
    let cfg = &model.cfg.rollout;
    let chunked = model.predictor(RolloutMode::Chunked).unwrap();
    let short = truth.narrow_steps(0, cfg.history + 6).unwrap();
    let err = rollout_with_feedback(chunked, cfg, &short, 15, Feedback::TEACHER_FORCED).unwrap_err();
    assert!(err.to_string().contains("needs 20"), "{err}");
    assert!(rollout_with_feedback(chunked, cfg, &short, 6, feed(false, true)).is_ok());
    assert!(rollout_with_feedback(chunked, cfg, &truth, 4, Feedback::TEACHER_FORCED).is_err());
    let oneshot = model.predictor(RolloutMode::Oneshot).unwrap();
    let want = rollout(oneshot, cfg, &truth.narrow_steps(0, cfg.history).unwrap(), 15).unwrap();
    for f in [Feedback::CLOSED_LOOP, Feedback::TEACHER_FORCED, feed(true, false)] {
        let got = rollout_with_feedback(oneshot, cfg, &truth, 15, f).unwrap();
        assert_same(&got, &want, 0.0, &format!("oneshot {f:?}"));
    }
}

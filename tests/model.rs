//! Model-level behaviour: rollout window rule, residual priors, gradient flow, fused vs
//! differentiable kernels, and the closed latent state.

mod common;
use candle_core::{Device, Tensor, Var};
use candle_nn::VarMap;
use common::max_abs_diff;
use surgwam::model::state::{slide_window, LatentState};
use surgwam::model::{ModelConfig, RolloutMode, WorldModel};

fn set_zero(vars: &VarMap, name: &str) {
    let data = vars.data().lock().unwrap();
    let var: &Var = data.get(name).unwrap_or_else(|| panic!("no variable {name}"));
    var.set(&var.zeros_like().unwrap()).unwrap();
}

fn history(cfg: &ModelConfig, batch: usize) -> (Tensor, Tensor) {
    let dev = Device::Cpu;
    let e = &cfg.encoder;
    let k = cfg.rollout.history;
    let frames = Tensor::rand(0f32, 1f32, (batch, k, 3, e.image_size, e.image_size), &dev).unwrap();
    // A point moving with constant velocity (0.01, -0.02) per step, plus a kink at the last step.
    let mut pts = Vec::new();
    for _ in 0..batch {
        for t in 0..k {
            pts.push(0.3 + 0.01 * t as f32);
            pts.push(0.6 - 0.02 * t as f32 + if t == k - 1 { 0.005 } else { 0.0 });
        }
    }
    (frames, Tensor::from_vec(pts, (batch, k, 2), &dev).unwrap())
}

fn vec2(t: &Tensor) -> Vec<Vec<f32>> {
    t.squeeze(0).unwrap().to_vec2::<f32>().unwrap()
}

#[test]
fn window_rule_drops_oldest_and_appends_predictions() {
    let dev = Device::Cpu;
    let state = |vals: &[f32]| {
        let s = vals.len();
        let g = Tensor::from_vec(vals.to_vec(), (1, s, 1, 1), &dev).unwrap();
        LatentState {
            mid: g.clone(),
            last: (g.clone() * 10.0).unwrap(),
            points: g.reshape((1, s, 1)).unwrap().repeat((1, 1, 2)).unwrap(),
        }
    };
    let window = state(&[1., 2., 3., 4., 5.]);
    let pred = state(&[6., 7., 8.]);
    let next = slide_window(&window, &pred).unwrap();
    let mid: Vec<f32> = next.mid.flatten_all().unwrap().to_vec1().unwrap();
    let last: Vec<f32> = next.last.flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(mid, vec![4., 5., 6., 7., 8.]);
    assert_eq!(last, vec![40., 50., 60., 70., 80.]);
    assert_eq!(next.points.dims(), &[1, 5, 2]);
}

#[test]
fn zero_residuals_give_latest_latent_and_constant_velocity_over_the_whole_rollout() {
    let cfg = ModelConfig::tiny();
    let (model, vars) = WorldModel::random(&cfg, &Device::Cpu).unwrap();
    for m in [&vars.chunked, &vars.oneshot] {
        for name in [
            "traj_head.mlp.fc2.weight",
            "traj_head.mlp.fc2.bias",
            "visual_head.out.weight",
            "visual_head.out.bias",
        ] {
            set_zero(m, name);
        }
    }
    let (frames, points) = history(&cfg, 1);
    let latest = model
        .encode_history(&frames, &points)
        .unwrap()
        .narrow_steps(4, 1)
        .unwrap();
    let p = vec2(&points);
    let (p5, v) = (&p[4], [p[4][0] - p[3][0], p[4][1] - p[3][1]]);
    for mode in [RolloutMode::Chunked, RolloutMode::Oneshot] {
        let f = model.forecast(&frames, &points, mode, 15, false).unwrap();
        let pred = vec2(f.points());
        assert_eq!(pred.len(), 15);
        for (j, q) in pred.iter().enumerate() {
            let j1 = (j + 1) as f32;
            assert!((q[0] - (p5[0] + j1 * v[0])).abs() < 1e-5, "{mode:?} step {j1}: {q:?}");
            assert!((q[1] - (p5[1] + j1 * v[1])).abs() < 1e-5, "{mode:?} step {j1}: {q:?}");
        }
        for j in 0..15 {
            let step = f.latents.narrow_steps(j, 1).unwrap();
            let d = max_abs_diff(&step.grids().unwrap(), &latest.grids().unwrap());
            assert!(d < 1e-6, "{mode:?}: step {j} latent moved");
        }
    }
}

#[test]
fn rollout_shapes_and_horizon_rule() {
    let cfg = ModelConfig::tiny();
    let (model, _vars) = WorldModel::random(&cfg, &Device::Cpu).unwrap();
    let (frames, points) = history(&cfg, 2);
    let n = cfg.encoder.tokens_per_grid();
    for mode in [RolloutMode::Chunked, RolloutMode::Oneshot] {
        for horizon in [3, 9, 15] {
            let f = model.forecast(&frames, &points, mode, horizon, true).unwrap();
            assert_eq!(f.latents.mid.dims(), &[2, horizon, n, cfg.encoder.hidden_size]);
            assert_eq!(f.points().dims(), &[2, horizon, 2]);
            let img = f.frames.unwrap();
            assert_eq!(img.dims(), &[2, horizon, 3, 128, 128]);
            let (lo, hi) = (
                img.min_all().unwrap().to_scalar::<f32>().unwrap(),
                img.max_all().unwrap().to_scalar::<f32>().unwrap(),
            );
            assert!((0.0..=1.0).contains(&lo) && (0.0..=1.0).contains(&hi));
        }
        for bad in [0, 4, 18] {
            let err = model.forecast(&frames, &points, mode, bad, false).unwrap_err();
            assert!(format!("{err:#}").contains("horizon"), "{err:#}");
        }
    }
}

#[test]
fn chunked_rollout_feeds_predictions_back() {
    // The second chunk must depend on the first chunk's predictions: perturbing the predictor's
    // visual head changes chunk 2 through the fed-back latents, not just chunk 1.
    let cfg = ModelConfig::tiny();
    let (model, _vars) = WorldModel::random(&cfg, &Device::Cpu).unwrap();
    let (frames, points) = history(&cfg, 1);
    let h = model.encode_history(&frames, &points).unwrap();
    let p = model.predictor(RolloutMode::Chunked).unwrap();
    let full = surgwam::model::rollout::rollout(p, &cfg.rollout, &h, 6).unwrap();
    let first = p.forward(&h).unwrap();
    let second = p.forward(&slide_window(&h, &first).unwrap()).unwrap();
    let manual = LatentState::cat_steps(&[&first, &second]).unwrap();
    let d = max_abs_diff(&full.grids().unwrap(), &manual.grids().unwrap());
    assert!(d < 1e-5);
    let dp = max_abs_diff(&full.points, &manual.points);
    assert!(dp < 1e-6);
}

fn assert_all_grads_nonzero(label: &str, vars: &VarMap, grads: &candle_core::backprop::GradStore) {
    let data = vars.data().lock().unwrap();
    assert!(!data.is_empty(), "{label}: no variables");
    let mut bad = Vec::new();
    for (name, var) in data.iter() {
        match grads.get(var.as_tensor()) {
            None => bad.push(format!("{name}: no gradient")),
            Some(g) => {
                let s = g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
                if !(s > 0.0 && s.is_finite()) {
                    bad.push(format!("{name}: gradient sum {s}"));
                }
            }
        }
    }
    assert!(
        bad.is_empty(),
        "{label}: {} of {} variables get no gradient:\n{}",
        bad.len(),
        data.len(),
        bad.join("\n")
    );
}

#[test]
fn every_predictor_and_decoder_variable_gets_a_gradient() {
    let cfg = ModelConfig::tiny();
    let dev = Device::Cpu;
    let (model, vars) = WorldModel::random(&cfg, &dev).unwrap();
    let (frames, points) = history(&cfg, 1);
    // Frozen encoder: its outputs are plain tensors.
    let h = model.encode_history(&frames, &points).unwrap().detach();
    for (mode, m) in [
        (RolloutMode::Chunked, &vars.chunked),
        (RolloutMode::Oneshot, &vars.oneshot),
    ] {
        let pred = model.predictor(mode).unwrap().forward(&h).unwrap();
        let target = Tensor::randn(0f32, 1f32, pred.mid.dims(), &dev).unwrap();
        let img = model.decoder.decode_steps(&pred.grids().unwrap()).unwrap();
        let loss = (surgwam::model::layers::mse(&pred.mid, &target).unwrap()
            + surgwam::model::layers::mse(&img, &img.ones_like().unwrap()).unwrap()
            + pred.points.sqr().unwrap().mean_all().unwrap())
        .unwrap();
        let grads = loss.backward().unwrap();
        assert_all_grads_nonzero(mode.as_str(), m, &grads);
        assert_all_grads_nonzero("decoder", &vars.decoder, &grads);
    }
}

#[test]
fn every_encoder_variable_gets_a_gradient_in_autoencoder_training() {
    let cfg = ModelConfig::tiny();
    let (model, vars) = WorldModel::random(&cfg, &Device::Cpu).unwrap();
    let (frames, points) = history(&cfg, 1);
    let h = model.encode_history(&frames, &points).unwrap();
    let recon = model.decoder.decode_steps(&h.grids().unwrap()).unwrap();
    let loss = surgwam::model::layers::mse(&recon, &frames).unwrap();
    let grads = loss.backward().unwrap();
    assert_all_grads_nonzero("encoder", &vars.encoder, &grads);
    assert_all_grads_nonzero("decoder", &vars.decoder, &grads);
}

#[test]
fn fused_inference_kernels_agree_with_differentiable_ones() {
    // The same weights, once as Vars (tracked: differentiable LayerNorm and softmax) and once as plain
    // tensors (untracked: candle's fused kernels).
    let cfg = ModelConfig::tiny();
    let dev = Device::Cpu;
    let (tracked, vars) = WorldModel::random(&cfg, &dev).unwrap();
    let plain = |m: &VarMap| surgwam::model::init::frozen_var_builder(m, &dev);
    let frozen = WorldModel::build(
        &cfg,
        plain(&vars.encoder),
        plain(&vars.decoder),
        Some(plain(&vars.chunked)),
        None,
    )
    .unwrap();
    let (frames, points) = history(&cfg, 1);
    let a = tracked
        .forecast(&frames, &points, RolloutMode::Chunked, 6, true)
        .unwrap();
    let b = frozen
        .forecast(&frames, &points, RolloutMode::Chunked, 6, true)
        .unwrap();
    assert!(a.latents.mid.track_op() && !b.latents.mid.track_op());
    let d = max_abs_diff(&a.latents.grids().unwrap(), &b.latents.grids().unwrap());
    assert!(d < 1e-4, "latents differ by {d}");
    let di = max_abs_diff(&a.frames.unwrap(), &b.frames.unwrap());
    assert!(di < 1e-4, "frames differ by {di}");
}

#[test]
fn bundle_round_trip_and_missing_predictor() {
    let cfg = ModelConfig::tiny();
    let dev = Device::Cpu;
    let (model, vars) = WorldModel::random(&cfg, &dev).unwrap();
    let dir = std::env::temp_dir().join(format!("surgwam-bundle-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("config.toml"), cfg.to_toml_string().unwrap()).unwrap();
    vars.encoder.save(dir.join("encoder.safetensors")).unwrap();
    vars.decoder.save(dir.join("decoder.safetensors")).unwrap();
    vars.chunked.save(dir.join("predictor_chunked.safetensors")).unwrap();
    let loaded = WorldModel::load(&dir, None, &dev).unwrap();
    assert_eq!(loaded.weights_sha256.len(), 3);
    let (frames, points) = history(&cfg, 1);
    let a = model
        .forecast(&frames, &points, RolloutMode::Chunked, 3, false)
        .unwrap();
    let b = loaded
        .forecast(&frames, &points, RolloutMode::Chunked, 3, false)
        .unwrap();
    let d = max_abs_diff(a.points(), b.points());
    assert!(d < 1e-5);
    let err = loaded
        .forecast(&frames, &points, RolloutMode::Oneshot, 3, false)
        .unwrap_err();
    assert!(format!("{err:#}").contains("no oneshot predictor"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn random_models_are_seeded() {
    let cfg = ModelConfig::tiny();
    let dev = Device::Cpu;
    let (a, _) = WorldModel::random(&cfg, &dev).unwrap();
    let (b, _) = WorldModel::random(&cfg, &dev).unwrap();
    let c = WorldModel::random_frozen(&cfg, 0, &dev).unwrap();
    let (d, _) = WorldModel::random_seeded(&cfg, 1, &dev).unwrap();
    let (frames, points) = history(&cfg, 1);
    let run = |m: &WorldModel| {
        m.forecast(&frames, &points, RolloutMode::Chunked, 3, false)
            .unwrap()
            .latents
            .grids()
            .unwrap()
    };
    let diff = max_abs_diff;
    let (ra, rb, rc, rd) = (run(&a), run(&b), run(&c), run(&d));
    assert_eq!(diff(&ra, &rb), 0.0, "same seed, same weights");
    assert!(diff(&ra, &rc) < 1e-4, "frozen copy of the same weights");
    assert!(diff(&ra, &rd) > 1e-3, "another seed differs");
}

/// The step cache: a sliding window re-encodes only its two new clips, the result equals a full
/// encoding, a repeated request encodes nothing, capacity 0 keeps nothing and old clips are evicted.
#[test]
fn step_cache_encodes_only_new_clips_and_changes_nothing() {
    use surgwam::model::step_cache::{StepCache, StepCounts};
    let cfg = ModelConfig::tiny();
    let dev = Device::Cpu;
    let model = WorldModel::random_frozen(&cfg, 5, &dev).unwrap();
    let e = &cfg.encoder;
    let k = cfg.rollout.history;
    // A stream of 7 frames; windows start at frame 0, 1, 2.
    let stream = Tensor::rand(0f32, 1f32, (1, k + 2, 3, e.image_size, e.image_size), &dev).unwrap();
    let window = |s: usize| stream.narrow(1, s, k).unwrap().contiguous().unwrap();
    let points = Tensor::zeros((1, k, 2), candle_core::DType::F32, &dev).unwrap();
    let mut cache = StepCache::new(64);
    let counts = |encoded, reused| StepCounts { encoded, reused };
    for (s, want) in [
        (0, counts(k, 0)),
        (1, counts(2, k - 2)),
        (1, counts(0, k)),
        (2, counts(2, k - 2)),
    ] {
        let (cached, got) = model.encode_history_cached(&window(s), &points, &mut cache).unwrap();
        assert_eq!(got, want, "window starting at frame {s}");
        let full = model.encode_history(&window(s), &points).unwrap();
        let d = max_abs_diff(&cached.grids().unwrap(), &full.grids().unwrap());
        assert!(d < 1e-5, "cached encoding of window {s} differs by {d}");
    }
    // Two requests in one batch sharing clips: each distinct clip encoded once.
    let batch = Tensor::cat(&[&window(0), &window(1)], 0).unwrap();
    let pts2 = Tensor::zeros((2, k, 2), candle_core::DType::F32, &dev).unwrap();
    let (_, got) = model
        .encode_history_cached(&batch, &pts2, &mut StepCache::new(64))
        .unwrap();
    assert_eq!(got, counts(k + 2, k - 2));
    // Capacity 0: nothing kept.
    let mut off = StepCache::new(0);
    for _ in 0..2 {
        let (_, got) = model.encode_history_cached(&window(0), &points, &mut off).unwrap();
        assert_eq!(got, counts(k, 0));
    }
    assert!(off.is_empty());
    // Capacity 3: the oldest clips go first, so window 0 again finds only the 3 most recent.
    let mut small = StepCache::new(3);
    model.encode_history_cached(&window(0), &points, &mut small).unwrap();
    assert_eq!(small.len(), 3);
    let (_, got) = model.encode_history_cached(&window(0), &points, &mut small).unwrap();
    assert_eq!(got.reused, 3, "the last three clips of window 0 were kept");
}

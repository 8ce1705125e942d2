//! Component timings of the candle model: matmul peak, encoder (with achieved GFLOP/s), predictor,
//! decoder, end-to-end forecast (the training step is `bench::train`).

use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use serde_json::{json, Value};

use crate::model::config::EncoderConfig;
use crate::model::{LatentState, RolloutMode, WorldModel};
use crate::rng::Rng;

/// Seconds of each of `runs` calls, after one untimed warm-up call. Each call is timed until `dev`
/// has finished its work: a GPU runs candle's ops asynchronously, so the clock stops only after
/// `synchronize` (a no-op on the CPU).
pub(crate) fn time_runs(
    dev: &Device,
    runs: usize,
    mut f: impl FnMut() -> anyhow::Result<()>,
) -> anyhow::Result<Vec<f64>> {
    f()?;
    dev.synchronize()?;
    let mut times = Vec::with_capacity(runs);
    for _ in 0..runs.max(1) {
        let t = Instant::now();
        f()?;
        dev.synchronize()?;
        times.push(t.elapsed().as_secs_f64());
    }
    Ok(times)
}

/// Nearest-rank percentile (q in [0, 1]) of unsorted samples.
pub(crate) fn percentile(samples: &[f64], q: f64) -> f64 {
    let mut v = samples.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    let rank = ((q * v.len() as f64).ceil() as usize).clamp(1, v.len());
    v[rank - 1]
}

pub(crate) fn median(samples: &[f64]) -> f64 {
    percentile(samples, 0.5)
}

/// Multiply-add FLOPs (2 per MAC) of encoding one history step: one clip of `tubelet` frames, i.e.
/// one temporal token position of n = grid^2 tokens. Patch matmul, then per block the qkv, proj,
/// fc1 and fc2 matmuls and the attention products QK^T and AV (n^2 d each, over all heads).
/// Norms, softmax, GELU, RoPE and biases are left out (they are O(n d), not O(n d^2)).
pub(crate) fn encoder_flops_per_step(e: &EncoderConfig) -> f64 {
    let n = e.tokens_per_grid() as f64;
    let (d, m) = (e.hidden_size as f64, e.mlp_hidden_size as f64);
    let patch = 2.0 * n * e.patch_dim() as f64 * d;
    let block = 2.0 * n * d * (3.0 * d) + 2.0 * n * d * d + 2.0 * (2.0 * n * d * m) + 2.0 * (2.0 * n * n * d);
    patch + e.num_layers as f64 * block
}

/// Best time of a 1024^3 f32 matmul, as GFLOP/s: this machine's practical peak for candle.
/// The 1024^3 matmul peak at the model items' precision: f32 through candle; bf16 through the
/// matmul the bf16 linear layers use here (`kernels::bf16::path`: the AVX-512 BF16 kernel on a
/// prepacked operand, or candle's bf16 matmul), so that the encoder's fraction of it compares like
/// with like.
pub(crate) fn matmul_peak(runs: usize, dev: &Device, precision: crate::device::Precision) -> anyhow::Result<Value> {
    use crate::model::kernels::bf16::{path, Bf16Path, PackedBf16};
    let n = 1024;
    let a = Tensor::randn(0f32, 1f32, (n, n), dev)?;
    let b = Tensor::randn(0f32, 1f32, (n, n), dev)?;
    let (times, how) = match precision {
        crate::device::Precision::F32 => (time_runs(dev, runs.max(5), || Ok(a.matmul(&b).map(|_| ())?))?, "f32"),
        crate::device::Precision::Bf16 if dev.is_cpu() && path() == Bf16Path::Avx512Bf16 => {
            let packed = PackedBf16::new(&b.t()?.contiguous()?)?;
            let t = time_runs(dev, runs.max(5), || Ok(packed.matmul_t(&a).map(|_| ())?))?;
            (t, path().name())
        }
        crate::device::Precision::Bf16 => {
            let (a, b) = (a.to_dtype(DType::BF16)?, b.to_dtype(DType::BF16)?);
            let t = time_runs(dev, runs.max(5), || Ok(a.matmul(&b).map(|_| ())?))?;
            (
                t,
                if dev.is_cpu() {
                    Bf16Path::Candle.name()
                } else {
                    "candle bf16"
                },
            )
        }
    };
    let best = percentile(&times, 0.0);
    let flops = 2.0 * (n as f64).powi(3);
    Ok(
        json!({"n": n, "precision": precision.as_str(), "kernel": how, "best_s": best,
        "median_s": median(&times), "gflops": flops / best / 1e9}),
    )
}

pub(crate) struct Inputs {
    pub(crate) frames: Tensor,
    pub(crate) points: Tensor,
    pub(crate) history: LatentState,
}

pub(crate) fn inputs(model: &WorldModel, frames: Tensor, points: Tensor) -> anyhow::Result<Inputs> {
    let history = model.encode_history(&frames, &points)?;
    Ok(Inputs {
        frames,
        points,
        history,
    })
}

/// Encoder time per history step: the K steps are encoded as the model does (one batch of K clips),
/// and the time divided by K. `peak_gflops` is the matmul peak of the same run.
pub(crate) fn encoder(model: &WorldModel, x: &Inputs, runs: usize, peak_gflops: Option<f64>) -> anyhow::Result<Value> {
    let k = model.cfg.rollout.history;
    let times = time_runs(model.device(), runs, || {
        Ok(model
            .encoder
            .encode_steps(&x.frames, model.cfg.causal_rule)
            .map(|_| ())?)
    })?;
    let per_step = median(&times) / k as f64;
    let flops = encoder_flops_per_step(&model.cfg.encoder);
    let gflops = flops / per_step / 1e9;
    Ok(json!({
        "history_steps": k,
        "history_s": median(&times),
        "per_step_s": per_step,
        "gflop_per_step": flops / 1e9,
        "gflops": gflops,
        "fraction_of_matmul_peak": peak_gflops.map(|p| gflops / p),
    }))
}

pub(crate) fn predictor(model: &WorldModel, x: &Inputs, runs: usize) -> anyhow::Result<Value> {
    let p = model.predictor(RolloutMode::Chunked)?;
    let times = time_runs(model.device(), runs, || Ok(p.forward(&x.history).map(|_| ())?))?;
    Ok(json!({"per_chunk_s": median(&times), "chunk": model.cfg.rollout.chunk}))
}

/// One frame: the latest history state through the decoder (with the clamp, as `WorldModel::decode`).
pub(crate) fn decoder(model: &WorldModel, x: &Inputs, runs: usize) -> anyhow::Result<Value> {
    let k = model.cfg.rollout.history;
    let last = x.history.narrow_steps(k - 1, 1)?;
    let times = time_runs(model.device(), runs, || Ok(model.decode(&last).map(|_| ())?))?;
    Ok(json!({"per_frame_s": median(&times)}))
}

/// Frames to decoded forecast, chunked, full horizon: what one service request computes.
pub(crate) fn forecast(model: &WorldModel, x: &Inputs, runs: usize) -> anyhow::Result<Value> {
    let h = model.cfg.rollout.horizon;
    let times = time_runs(model.device(), runs, || {
        model.forecast(&x.frames, &x.points, RolloutMode::Chunked, h, true)?;
        Ok(())
    })?;
    Ok(json!({
        "mode": "chunked", "horizon": h, "decode": true, "runs": times.len(),
        "p50_s": percentile(&times, 0.5), "p95_s": percentile(&times, 0.95),
    }))
}

/// Members of the `ensemble` item's forecast: the rollout without noise and four opposite pairs.
const ENSEMBLE_MEMBERS: usize = 9;

/// What a rollout ensemble (`rollout.ensemble`, history noise, points averaged) costs a service
/// request: the `forecast` item with one rollout and with `ENSEMBLE_MEMBERS`, the two timed in
/// turn (single, ensemble, ensemble, single, ...) so a change in the machine's load falls on both.
pub(crate) fn ensemble(model: &mut WorldModel, x: &Inputs, runs: usize) -> anyhow::Result<Value> {
    let h = model.cfg.rollout.horizon;
    let single = model.cfg.rollout.clone();
    let members = crate::model::config::RolloutConfig {
        ensemble: ENSEMBLE_MEMBERS,
        ensemble_point_noise: 0.0078,
        ensemble_mean: crate::model::config::EnsembleMean::Points,
        ..single.clone()
    };
    let time = |model: &mut WorldModel, rollout: &crate::model::config::RolloutConfig| -> anyhow::Result<f64> {
        model.cfg.rollout = rollout.clone();
        let t = Instant::now();
        let run = model.forecast(&x.frames, &x.points, RolloutMode::Chunked, h, true);
        model.device().synchronize()?;
        let elapsed = t.elapsed().as_secs_f64();
        model.cfg.rollout = single.clone();
        run?;
        Ok(elapsed)
    };
    time(model, &single)?;
    time(model, &members)?;
    let (mut one, mut many) = (Vec::new(), Vec::new());
    for r in 0..runs.max(1) {
        if r % 2 == 0 {
            one.push(time(model, &single)?);
            many.push(time(model, &members)?);
        } else {
            many.push(time(model, &members)?);
            one.push(time(model, &single)?);
        }
    }
    let ratios: Vec<f64> = many.iter().zip(&one).map(|(m, o)| m / o).collect();
    Ok(json!({
        "mode": "chunked", "horizon": h, "members": ENSEMBLE_MEMBERS, "runs": one.len(),
        "single_p50_s": median(&one), "ensemble_p50_s": median(&many),
        "paired_ratio_median": median(&ratios),
    }))
}

/// A client streaming video through the service's step cache: request r forecasts (chunked, full
/// horizon, decoded) from frames r..r+K of one seeded sequence, so each request brings one new frame.
/// Request 0 fills the cache and is the warm-up; requests 1..=runs are timed. The last request's
/// forecast is compared with a cold `forecast` of the same window.
pub(crate) fn stream(model: &WorldModel, seed: u64, runs: usize) -> anyhow::Result<Value> {
    let cfg = &model.cfg;
    let (k, s, h) = (cfg.rollout.history, cfg.encoder.image_size, cfg.rollout.horizon);
    let runs = runs.max(1);
    let dev = model.device().clone();
    let mut rng = Rng::derive(seed, &[0x57e4u64]);
    let n = k + runs;
    let pixels: Vec<f32> = (0..n * 3 * s * s).map(|_| rng.f64() as f32).collect();
    let sequence = Tensor::from_vec(pixels, (1, n, 3, s, s), &dev)?;
    let track: Vec<f32> = (0..n)
        .flat_map(|t| [0.3 + 0.01 * t as f32, 0.6 - 0.005 * t as f32])
        .collect();
    let track = Tensor::from_vec(track, (1, n, 2), &dev)?;
    let window = |r: usize| -> candle_core::Result<(Tensor, Tensor)> {
        Ok((
            sequence.narrow(1, r, k)?.contiguous()?,
            track.narrow(1, r, k)?.contiguous()?,
        ))
    };
    let mut cache = crate::model::step_cache::StepCache::new(64);
    let mut times = Vec::with_capacity(runs);
    let mut encoded = 0;
    let mut last = None;
    for r in 0..=runs {
        let (frames, points) = window(r)?;
        let t = Instant::now();
        let (history, counts) = model.encode_history_cached(&frames, &points, &mut cache)?;
        let last_frame = frames.narrow(1, k - 1, 1)?.squeeze(1)?;
        let out = model.forecast_from(&history, RolloutMode::Chunked, h, Some(&last_frame))?;
        dev.synchronize()?;
        if r > 0 {
            times.push(t.elapsed().as_secs_f64());
            encoded += counts.encoded;
        }
        last = Some(out);
    }
    let (frames, points) = window(runs)?;
    let cold = model.forecast(&frames, &points, RolloutMode::Chunked, h, true)?;
    let streamed = last.expect("at least one request");
    let diff = |a: &Tensor, b: &Tensor| -> candle_core::Result<f32> { a.sub(b)?.abs()?.max_all()?.to_scalar::<f32>() };
    let max_abs = diff(&streamed.latents.grids()?, &cold.latents.grids()?)?
        .max(diff(&streamed.latents.points, &cold.latents.points)?)
        .max(match (&streamed.frames, &cold.frames) {
            (Some(a), Some(b)) => diff(a, b)?,
            _ => 0.0,
        });
    Ok(json!({
        "p50_s": percentile(&times, 0.5), "p95_s": percentile(&times, 0.95), "requests": times.len(),
        "encoded_steps_per_request": encoded as f64 / times.len() as f64,
        "max_abs_vs_cold_forecast": max_abs,
    }))
}

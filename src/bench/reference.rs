//! A reproducible model and input shared with the PyTorch reference (tools/torch_reference.py).
//!
//! `seeded_model` draws every weight from the seeded generator of `model::init`, so the same seed
//! gives bit-identical weights in any process. Biases and LayerNorm parameters, constant at
//! initialisation, are then redrawn from the same seed: a parity check then sees every one of them,
//! and a bias or gain that is missing, swapped or misnamed changes the outputs. The model returned is
//! frozen (plain tensors, as `WorldModel::load` gives), so inference takes the fused kernels as in
//! the service; the `ModelVars` share its storage and save it as a bundle.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use candle_core::{Device, Tensor};
use candle_nn::VarMap;

use crate::model::{bundle, ModelConfig, ModelVars, RolloutMode, WorldModel};
use crate::rng::Rng;

/// Files that `export` writes into its directory.
pub(crate) const BUNDLE_DIR: &str = "bundle";
/// The input file of the reference export (history frames and points).
pub const INPUT: &str = "input.safetensors";
pub(crate) const CANDLE_OUTPUTS: &str = "candle_outputs.safetensors";

/// Redraws biases (0.02 N(0, 1)) and LayerNorm gains (1 + 0.1 N(0, 1)) and shifts from the seed.
pub(crate) fn randomise_constants(vars: &VarMap, seed: u64, component: u64) -> candle_core::Result<()> {
    let data = vars.data().lock().unwrap();
    for (name, var) in data.iter() {
        let mut parts = name.rsplit('.');
        let (last, parent) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""));
        let (base, scale) = match (parent.starts_with("norm"), last) {
            (_, "bias") => (0.0, 0.02),
            (true, "weight") => (1.0, 0.1),
            _ => continue,
        };
        let mut rng = Rng::derive(seed, &[0xb1a5, component, crate::model::init::name_hash(name)]);
        let values: Vec<f32> = (0..var.elem_count())
            .map(|_| (base + scale * rng.normal()) as f32)
            .collect();
        var.set(&Tensor::from_vec(values, var.shape(), var.device())?)?;
    }
    Ok(())
}

pub(crate) use crate::model::init::frozen_var_builder;

/// A seeded model with both predictors; see the module doc.
pub(crate) fn seeded_model(cfg: &ModelConfig, seed: u64, device: &Device) -> anyhow::Result<(WorldModel, ModelVars)> {
    let (_, vars) = WorldModel::random_seeded(cfg, seed, device)?;
    let maps = [&vars.encoder, &vars.decoder, &vars.chunked, &vars.oneshot];
    for (i, m) in maps.iter().enumerate() {
        randomise_constants(m, seed, i as u64)?;
    }
    let fz = |i: usize| frozen_var_builder(maps[i], device);
    let model = WorldModel::build(cfg, fz(0), fz(1), Some(fz(2)), Some(fz(3)))?;
    Ok((model, vars))
}

/// A fixed history: uniform noise frames [1, K, 3, s, s] and a jittered straight track [1, K, 2].
pub(crate) fn reference_input(cfg: &ModelConfig, seed: u64, device: &Device) -> candle_core::Result<(Tensor, Tensor)> {
    let (k, s) = (cfg.rollout.history, cfg.encoder.image_size);
    let mut rng = Rng::derive(seed, &[0x1a9u64]);
    let pixels: Vec<f32> = (0..k * 3 * s * s).map(|_| rng.f64() as f32).collect();
    let mut points = Vec::with_capacity(2 * k);
    for t in 0..k {
        points.push((0.3 + 0.03 * t as f64 + 0.01 * rng.normal()) as f32);
        points.push((0.6 - 0.02 * t as f64 + 0.01 * rng.normal()) as f32);
    }
    Ok((
        Tensor::from_vec(pixels, (1, k, 3, s, s), device)?,
        Tensor::from_vec(points, (1, k, 2), device)?,
    ))
}

/// Every output the parity check compares, by name: `encoder.{mid,last}` [1, K, n, d] and, per mode
/// with a predictor, `{mode}.{mid,last}` [1, H, n, d], `{mode}.points` [1, H, 2] and
/// `{mode}.frames` [1, H, 3, s, s] (decoded, clamped), for the full horizon H. The history is
/// encoded once for both modes; the rest is `WorldModel::forecast` step for step.
pub fn outputs(model: &WorldModel, frames: &Tensor, points: &Tensor) -> anyhow::Result<Vec<(String, Tensor)>> {
    let history = model.encode_history(frames, points)?;
    let mut out = vec![
        ("encoder.mid".to_string(), history.mid.contiguous()?),
        ("encoder.last".to_string(), history.last.contiguous()?),
    ];
    for mode in [RolloutMode::Chunked, RolloutMode::Oneshot] {
        if model.predictor(mode).is_err() {
            continue;
        }
        let latents = model.rollout(&history, mode, model.cfg.rollout.horizon)?;
        let m = mode.as_str();
        out.push((format!("{m}.frames"), model.decode(&latents)?.contiguous()?));
        out.push((format!("{m}.mid"), latents.mid.contiguous()?));
        out.push((format!("{m}.last"), latents.last.contiguous()?));
        out.push((format!("{m}.points"), latents.points.contiguous()?));
    }
    Ok(out)
}

pub(crate) fn save_tensors(path: &Path, tensors: &[(String, Tensor)]) -> anyhow::Result<()> {
    let map: HashMap<String, Tensor> = tensors.iter().cloned().collect();
    candle_core::safetensors::save(&map, path).with_context(|| format!("cannot write {}", path.display()))
}

/// Writes a bundle (config.toml + the four safetensors files) from seeded variables.
pub(crate) fn write_bundle(dir: &Path, cfg: &ModelConfig, vars: &ModelVars) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    std::fs::write(dir.join(bundle::CONFIG), cfg.to_toml_string()?)?;
    vars.encoder.save(dir.join(bundle::ENCODER))?;
    vars.decoder.save(dir.join(bundle::DECODER))?;
    vars.chunked.save(dir.join(bundle::predictor(RolloutMode::Chunked)))?;
    vars.oneshot.save(dir.join(bundle::predictor(RolloutMode::Oneshot)))?;
    Ok(())
}

/// `surgwam bench export-reference`: DIR/bundle/, DIR/input.safetensors (frames, points) and
/// DIR/candle_outputs.safetensors, the outputs of the bundle as `WorldModel::load` reads it back.
/// Returns the bundle directory.
pub fn export(dir: &Path, cfg: &ModelConfig, seed: u64, dev: &Device) -> anyhow::Result<PathBuf> {
    let dev = dev.clone();
    let bundle_dir = dir.join(BUNDLE_DIR);
    {
        let (_model, vars) = seeded_model(cfg, seed, &dev)?;
        write_bundle(&bundle_dir, cfg, &vars)?;
    }
    let (frames, points) = reference_input(cfg, seed, &dev)?;
    save_tensors(
        &dir.join(INPUT),
        &[("frames".into(), frames.clone()), ("points".into(), points.clone())],
    )?;
    let model = WorldModel::load(&bundle_dir, None, &dev)?;
    save_tensors(&dir.join(CANDLE_OUTPUTS), &outputs(&model, &frames, &points)?)?;
    Ok(bundle_dir)
}

/// The seeded model again, loaded through a bundle with its matmul weights in `matmul_dtype`
/// (`WorldModel::load_as`): how `surgwam bench --dtype bf16` times the reduced-precision path.
pub(crate) fn reload_as(
    cfg: &ModelConfig,
    vars: &ModelVars,
    matmul_dtype: candle_core::DType,
    dev: &Device,
) -> anyhow::Result<WorldModel> {
    let dir = std::env::temp_dir().join(format!("surgwam-bench-{}-{matmul_dtype:?}", std::process::id()));
    write_bundle(&dir, cfg, vars)?;
    let model = WorldModel::load_as(&dir, None, dev, matmul_dtype);
    std::fs::remove_dir_all(&dir).ok();
    model
}

/// Every `stride`-th element of the flattened tensor, from the first: how the committed fixture
/// keeps a few hundred KB of the outputs (tools/torch_reference.py --write-fixture does the same).
pub fn subsample(t: &Tensor, stride: usize) -> candle_core::Result<Vec<f32>> {
    let all = t.flatten_all()?.to_vec1::<f32>()?;
    Ok(all.into_iter().step_by(stride.max(1)).collect())
}

/// Mean over everything but dims 0 and 1, per step (dim 1), of a [1, steps, ...] tensor.
pub fn step_means(t: &Tensor) -> candle_core::Result<Vec<f32>> {
    let steps = t.dim(1)?;
    let v = t.flatten_all()?.to_vec1::<f32>()?;
    let per = v.len() / steps.max(1);
    Ok(v.chunks(per)
        .map(|c| (c.iter().map(|&x| x as f64).sum::<f64>() / per as f64) as f32)
        .collect())
}

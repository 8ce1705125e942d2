//! `surgwam summary`: what a model config builds, its parameter counts, and optional timings.

use candle_core::{Device, Tensor};

use crate::bench::harness::{median, time_runs};
use crate::model::{param_count, Decoder, Encoder, ModelConfig, Predictor, RolloutMode};

pub struct ParamCounts {
    pub encoder: usize,
    pub predictor_chunked: usize,
    pub predictor_oneshot: usize,
    pub decoder: usize,
}

pub fn param_counts(cfg: &ModelConfig) -> anyhow::Result<ParamCounts> {
    let pred = |mode| param_count(|vb| Predictor::new(&cfg.predictor, &cfg.encoder, &cfg.rollout, mode, vb));
    Ok(ParamCounts {
        encoder: param_count(|vb| Encoder::new(&cfg.encoder, vb))?,
        predictor_chunked: pred(RolloutMode::Chunked)?,
        predictor_oneshot: pred(RolloutMode::Oneshot)?,
        decoder: param_count(|vb| Decoder::new(&cfg.decoder, &cfg.encoder, vb))?,
    })
}

pub fn describe(cfg: &ModelConfig) -> anyhow::Result<String> {
    let c = param_counts(cfg)?;
    let e = &cfg.encoder;
    let r = &cfg.rollout;
    let m = |n: usize| format!("{:.2}M", n as f64 / 1e6);
    Ok(format!(
        "preset {preset}\n\
         input {s}x{s}, patch {p}, tubelet {t}, grid {g}x{g} = {n} tokens per step, causal rule {rule:?}\n\
         encoder   ViT width {w}, {l} blocks, {h} heads, MLP {mlp}, mid-layer tap after block {mid} (0-based): {pe} params\n\
         predictor width {pw}, {pl} temporal-spatial layers: chunked {pc}, one-shot {po} params\n\
         decoder   width {dw}, {dl} blocks: {pd} params\n\
         rollout   history {k}, chunk {c}, horizon {hz} ({chunks} chunks)",
        preset = cfg.preset,
        s = e.image_size,
        p = e.patch_size,
        t = e.tubelet_size,
        g = e.grid_side(),
        n = e.tokens_per_grid(),
        rule = cfg.causal_rule,
        w = e.hidden_size,
        l = e.num_layers,
        h = e.num_heads,
        mlp = e.mlp_hidden_size,
        mid = e.mid_layer,
        pe = m(c.encoder),
        pw = cfg.predictor.hidden_size,
        pl = cfg.predictor.num_layers,
        pc = m(c.predictor_chunked),
        po = m(c.predictor_oneshot),
        dw = cfg.decoder.hidden_size,
        dl = cfg.decoder.num_layers,
        pd = m(c.decoder),
        k = r.history,
        c = r.chunk,
        hz = r.horizon,
        chunks = r.horizon / r.chunk,
    ))
}

/// Times one encoder block alone (randomly initialised) at the config's per-step token count and at
/// 588 tokens (the count quoted for ViT-L in the SurgMotion / V-JEPA 2 configuration), without building the model.
/// Whole-model timings, against PyTorch, are `surgwam bench`.
pub fn time_encoder_block(cfg: &ModelConfig, runs: usize) -> anyhow::Result<String> {
    let dev = Device::Cpu;
    let e = &cfg.encoder;
    let vars = candle_nn::VarMap::new();
    let new_block = |vb| {
        crate::model::layers::Block::new(
            e.hidden_size,
            e.num_heads,
            e.mlp_hidden_size,
            e.qkv_bias,
            e.layer_norm_eps,
            vb,
        )
    };
    // Draw seeded weights, then rebuild from them as plain tensors so the fused inference kernels run.
    new_block(crate::model::init::seeded_var_builder(&vars, 0, &dev))?;
    let frozen = crate::model::init::frozen_var_builder(&vars, &dev);
    let block = new_block(frozen)?;
    let g = e.grid_side();
    let mut lines = vec![format!(
        "one encoder block (width {}, {} heads), median of {runs}, {} threads:",
        e.hidden_size,
        e.num_heads,
        candle_core::utils::get_num_threads()
    )];
    for grid in [(1, g, g), (3, 14, 14)] {
        let n = grid.0 * grid.1 * grid.2;
        let x = Tensor::randn(0f32, 1f32, (1, n, e.hidden_size), &dev)?;
        let rope = crate::model::encoder::rope_3d_tables(e.head_dim(), grid, e.rope_theta, &dev)?;
        let t = median(&time_runs(runs, || Ok(block.forward(&x, Some(&rope)).map(|_| ())?))?);
        lines.push(format!("  {n:>4} tokens: {t:.4} s"));
    }
    Ok(lines.join("\n"))
}

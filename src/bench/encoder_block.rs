//! `surgwam summary --time`: one encoder block alone, without building the model.

use candle_core::{Device, Tensor};

use super::harness::{median, time_runs};
use crate::model::ModelConfig;

/// Times one encoder block alone (randomly initialised) at the config's per-step token count and at
/// 588 tokens (the count quoted for ViT-L in the SurgMotion / V-JEPA 2 configuration), without building the model.
/// Whole-model timings, against PyTorch, are `surgwam bench`.
pub fn time_encoder_block(cfg: &ModelConfig, runs: usize, dev: &Device) -> anyhow::Result<String> {
    let dev = dev.clone();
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
        let t = median(&time_runs(x.device(), runs, || {
            Ok(block.forward(&x, Some(&rope)).map(|_| ())?)
        })?);
        lines.push(format!("  {n:>4} tokens: {t:.4} s"));
    }
    Ok(lines.join("\n"))
}

//! The frozen decoder D of equation (2): one latent grid to one RGB frame at model resolution.
//!
//! The paper does not describe it. This is the RAE-style design from ../shared/notes/encoder.md: a
//! small ViT over the tokens, a linear layer to patch pixels, and an unpatchify. It is all matmuls,
//! so it is fast on CPU and every op has a correct backward in candle (no bilinear upsample, whose
//! backward candle lacks), which the RGB, Sobel and temporal-difference losses need.

use candle_core::{Result, Tensor};
use candle_nn::{Module, VarBuilder};

use super::config::{DecoderConfig, EncoderConfig};
use super::layers::{embedding_param, Block, LayerNorm, Linear};

#[derive(Debug, Clone)]
pub struct Decoder {
    embed: Linear,
    pos_embed: Tensor,
    blocks: Vec<Block>,
    norm: LayerNorm,
    to_pixels: Linear,
    grid: usize,
    patch: usize,
    mean: Tensor,
    std: Tensor,
}

impl Decoder {
    pub fn new(cfg: &DecoderConfig, enc: &EncoderConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.hidden_size;
        let p = enc.patch_size;
        let dev = vb.device().clone();
        Ok(Self {
            embed: Linear::new(2 * enc.hidden_size, d, true, vb.pp("embed"))?,
            pos_embed: embedding_param(&[enc.tokens_per_grid(), d], "pos_embed", &vb)?,
            blocks: (0..cfg.num_layers)
                .map(|i| {
                    Block::new(
                        d,
                        cfg.num_heads,
                        cfg.mlp_hidden_size,
                        true,
                        cfg.layer_norm_eps,
                        vb.pp("blocks").pp(i),
                    )
                })
                .collect::<Result<_>>()?,
            norm: LayerNorm::new(d, cfg.layer_norm_eps, vb.pp("norm"))?,
            to_pixels: Linear::new(d, 3 * p * p, true, vb.pp("to_pixels"))?,
            grid: enc.grid_side(),
            patch: p,
            mean: Tensor::new(&enc.image_mean, &dev)?.reshape((1, 3, 1, 1))?,
            std: Tensor::new(&enc.image_std, &dev)?.reshape((1, 3, 1, 1))?,
        })
    }

    /// grids: [frames, tokens, 2 * encoder hidden] -> RGB [frames, 3, size, size], nominally in
    /// [0, 1] (unclamped, so losses see the raw output; clamp when exporting images).
    pub fn forward(&self, grids: &Tensor) -> Result<Tensor> {
        let f = grids.dim(0)?;
        let mut x = self.embed.forward(grids)?.broadcast_add(&self.pos_embed)?;
        for block in &self.blocks {
            x = block.forward(&x, None)?;
        }
        let patches = self.to_pixels.forward(&self.norm.forward(&x)?)?; // [f, n, 3 p p]
        let (g, p) = (self.grid, self.patch);
        let img = patches
            .reshape(vec![f, g, g, 3, p, p])?
            .permute(vec![0, 3, 1, 4, 2, 5])?
            .reshape((f, 3, g * p, g * p))?;
        img.broadcast_mul(&self.std)?.broadcast_add(&self.mean)
    }

    /// Decodes every step of [batch, steps, tokens, channels] into [batch, steps, 3, size, size].
    pub fn decode_steps(&self, grids: &Tensor) -> Result<Tensor> {
        let (b, s, n, c) = grids.dims4()?;
        let img = self.forward(&grids.reshape((b * s, n, c))?)?;
        let (_, ch, h, w) = img.dims4()?;
        img.reshape((b, s, ch, h, w))
    }
}

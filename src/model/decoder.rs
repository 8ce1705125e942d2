//! The frozen decoder D of equation (2): one latent grid to one RGB frame at model resolution.
//!
//! The paper does not describe it. This is an RAE-style design: a small ViT over the tokens, a
//! linear layer to patch pixels, and an unpatchify. It is all matmuls, so it is fast on CPU and
//! every op has a correct backward in candle (no bilinear upsample, whose backward candle lacks),
//! which the predictor's RGB, Sobel and temporal-difference losses need.
//!
//! With `DecoderConfig::patch_overlap` = m > 0 each token paints a (p + 2m)^2 patch that reaches m
//! pixels into its neighbours, and the patches are blended with linear ramps that sum to one
//! (`blend_matrix`). Disjoint patches are painted independently, so neighbours disagree at their
//! borders and 16 px seams show; blended ones must agree there. The blend is two matmuls per image
//! (S E S^T), cheap forward and backward, where a convolutional head on candle's CPU conv2d tripled
//! the decoder's training cost.

use candle_core::{Result, Tensor};
use candle_nn::{Module, VarBuilder};

use super::config::{DecoderConfig, EncoderConfig};
use super::kernels::autograd::{broadcast_add, broadcast_mul};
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
    /// Where each painted row or column lands, with its blend weight; None for disjoint patches.
    blend: Option<PatchBlend>,
    mean: Tensor,
    std: Tensor,
}

impl Decoder {
    pub(crate) fn new(cfg: &DecoderConfig, enc: &EncoderConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.hidden_size;
        let p = enc.patch_size;
        let dev = vb.device().clone();
        let painted = p + 2 * cfg.patch_overlap;
        let blend = if cfg.patch_overlap > 0 {
            Some(PatchBlend::new(enc.grid_side(), p, cfg.patch_overlap, &dev)?)
        } else {
            None
        };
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
            to_pixels: Linear::new(d, 3 * painted * painted, true, vb.pp("to_pixels"))?,
            grid: enc.grid_side(),
            patch: p,
            blend,
            mean: Tensor::new(&enc.image_mean, &dev)?.reshape((1, 3, 1, 1))?,
            std: Tensor::new(&enc.image_std, &dev)?.reshape((1, 3, 1, 1))?,
        })
    }

    /// grids: [frames, tokens, 2 * encoder hidden] -> RGB [frames, 3, size, size], nominally in
    /// [0, 1] (unclamped, so losses see the raw output; clamp when exporting images).
    pub(crate) fn forward(&self, grids: &Tensor) -> Result<Tensor> {
        let f = grids.dim(0)?;
        let mut x = broadcast_add(&self.embed.forward(grids)?, &self.pos_embed)?;
        for block in &self.blocks {
            x = block.forward(&x, None)?;
        }
        let patches = self.to_pixels.forward(&self.norm.forward(&x)?)?; // [f, n, 3 L L]
        let (g, p) = (self.grid, self.patch);
        let img = match &self.blend {
            None => patches
                .reshape(vec![f, g, g, 3, p, p])?
                .permute(vec![0, 3, 1, 4, 2, 5])?
                .reshape((f, 3, g * p, g * p))?,
            Some(s) => blend_patches(&patches, g, 3, s)?,
        };
        broadcast_add(&broadcast_mul(&img, &self.std)?, &self.mean)
    }

    /// Decodes every step of [batch, steps, tokens, channels] into [batch, steps, 3, size, size].
    pub fn decode_steps(&self, grids: &Tensor) -> Result<Tensor> {
        let (b, s, n, c) = grids.dims4()?;
        let img = self.forward(&grids.reshape((b * s, n, c))?)?;
        let (_, ch, h, w) = img.dims4()?;
        img.reshape((b, s, ch, h, w))
    }
}

/// The placement of overlapping painted patches (`blend_matrix`) as the blend's products read it:
/// the matrix S [side, grid * painted] and its values, made once with the decoder or composer that
/// paints through it.
#[derive(Debug, Clone)]
pub(crate) struct PatchBlend {
    matrix: Tensor,
    /// S's values, row-major: the training op's constant (`kernels::autograd::sandwich`).
    values: std::sync::Arc<Vec<f32>>,
}

impl PatchBlend {
    pub(crate) fn new(grid: usize, patch: usize, overlap: usize, device: &candle_core::Device) -> Result<Self> {
        let values = std::sync::Arc::new(blend_matrix(grid, patch, overlap));
        let matrix = Tensor::from_slice(&values, (grid * patch, grid * (patch + 2 * overlap)), device)?;
        Ok(Self { matrix, values })
    }
}

/// Paints per-token patches into images: `patches` [f, grid * grid tokens, channels * L * L] (token-major,
/// each token's channels of L x L pixels) through the placement `blend` (S [side, g * L],
/// `blend_matrix`), as image = S E S^T per channel, where E[(i, u), (j, v)] is pixel (u, v) of
/// token (i, j)'s patch. Returns [f, channels, side, side]; two batched matmuls, or in training
/// `kernels::autograd::sandwich`, differentiable in the patches only.
pub(crate) fn blend_patches(patches: &Tensor, grid: usize, channels: usize, blend: &PatchBlend) -> Result<Tensor> {
    let f = patches.dim(0)?;
    let s = &blend.matrix;
    let (side, gl) = s.dims2()?;
    let (g, l) = (grid, gl / grid);
    let e = patches
        .reshape(vec![f, g, g, channels, l, l])?
        .permute(vec![0, 3, 1, 4, 2, 5])?
        .reshape((f * channels, g * l, g * l))?;
    if crate::model::layers::tracked(&[&e]) && crate::model::layers::autograd_kernels(&[&e, s]) {
        // Training: one op whose backward computes the patches' gradient alone (the blend is a
        // constant), where candle's matmul backward would also compute the blend's.
        return crate::model::kernels::autograd::sandwich(&e, blend.values.clone(), side)?
            .reshape((f, channels, side, side));
    }
    let rows = s.broadcast_left(f * channels)?.matmul(&e)?; // [f c, side, g l]
    rows.matmul(&s.t()?.broadcast_left(f * channels)?)?
        .reshape((f, channels, side, side))
}

/// The 1-D placement of overlapping painted patches, row-major [grid * patch, grid * painted]:
/// entry (y, i * painted + u) is the weight with which pixel u of token i's painted patch (side
/// patch + 2 overlap, starting `overlap` pixels before the token's own patch) lands on image row y.
/// Weights ramp linearly over the 2 overlap pixels two neighbours share, so they sum to one there;
/// at the image border, where a patch has no neighbour, each row is renormalised to sum to one.
pub(crate) fn blend_matrix(grid: usize, patch: usize, overlap: usize) -> Vec<f32> {
    let painted = patch + 2 * overlap;
    let side = grid * patch;
    let ramp = |u: usize| -> f64 {
        if overlap == 0 {
            return 1.0;
        }
        let w = 2.0 * overlap as f64;
        ((u as f64 + 0.5) / w)
            .min((painted as f64 - u as f64 - 0.5) / w)
            .min(1.0)
    };
    let mut m = vec![0f64; side * grid * painted];
    for i in 0..grid {
        for u in 0..painted {
            let y = (i * patch + u) as isize - overlap as isize;
            if (0..side as isize).contains(&y) {
                m[y as usize * grid * painted + i * painted + u] = ramp(u);
            }
        }
    }
    for row in m.chunks_mut(grid * painted) {
        let sum: f64 = row.iter().sum();
        row.iter_mut().for_each(|w| *w /= sum);
    }
    m.into_iter().map(|w| w as f32).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Training paints through `kernels::autograd::sandwich`; inference and candle's composition
    /// through two matmuls: the same image and the same gradient for the patches.
    #[test]
    fn the_training_blend_paints_and_differentiates_as_the_two_matmuls() {
        let dev = candle_core::Device::Cpu;
        let (g, p, m, ch, f) = (3, 4, 1, 2, 5);
        let l = p + 2 * m;
        let blend = PatchBlend::new(g, p, m, &dev).unwrap();
        let patches =
            candle_core::Var::from_tensor(&Tensor::randn(0f32, 1.0, (f, g * g, ch * l * l), &dev).unwrap()).unwrap();
        let fused = blend_patches(patches.as_tensor(), g, ch, &blend).unwrap();
        // The same placement by candle's ops, written out.
        let e = patches
            .reshape(vec![f, g, g, ch, l, l])
            .unwrap()
            .permute(vec![0, 3, 1, 4, 2, 5])
            .unwrap()
            .reshape((f * ch, g * l, g * l))
            .unwrap();
        let s = &blend.matrix;
        let composed = s
            .broadcast_left(f * ch)
            .unwrap()
            .matmul(&e)
            .unwrap()
            .matmul(&s.t().unwrap().broadcast_left(f * ch).unwrap())
            .unwrap()
            .reshape((f, ch, g * p, g * p))
            .unwrap();
        // Relative L2 error, as the kernels' tests measure.
        let diff = |a: &Tensor, b: &Tensor| {
            let d = a.sub(b).unwrap().sqr().unwrap().sum_all().unwrap().sqrt().unwrap();
            let n = b.sqr().unwrap().sum_all().unwrap().sqrt().unwrap();
            (d.to_scalar::<f32>().unwrap() / n.to_scalar::<f32>().unwrap().max(1e-30)) as f64
        };
        assert_eq!(fused.dims(), &[f, ch, g * p, g * p]);
        assert!(diff(&fused, &composed) < 1e-5);
        // Untracked (inference) it is the two matmuls themselves.
        let plain = blend_patches(&patches.as_tensor().detach(), g, ch, &blend).unwrap();
        assert!(diff(&plain, &composed) < 1e-5);
        let w = Tensor::randn(0f32, 1.0, fused.shape(), &dev).unwrap();
        let grad = |out: &Tensor| {
            out.mul(&w)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap()
                .get(patches.as_tensor())
                .unwrap()
                .clone()
        };
        assert!(diff(&grad(&fused), &grad(&composed)) < 1e-5);
    }

    #[test]
    fn blend_rows_sum_to_one_and_reduce_to_disjoint_patches_without_overlap() {
        let (g, p, m) = (4, 16, 4);
        let l = p + 2 * m;
        let b = blend_matrix(g, p, m);
        for row in b.chunks(g * l) {
            assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        }
        // Interior rows away from any border come from one token's centre at full weight.
        let y = p + p / 2;
        assert_eq!(b[y * g * l + l + (y - p + m)], 1.0);
        // A row on a shared border is split between the two neighbours.
        let y = 2 * p;
        let (left, right) = (b[y * g * l + l + (p + m)], b[y * g * l + 2 * l + m]);
        assert!(
            left > 0.0 && right > 0.0 && (left + right - 1.0).abs() < 1e-6,
            "{left} {right}"
        );
        // No overlap: the identity placement of disjoint patches.
        let d = blend_matrix(g, p, 0);
        for (y, row) in d.chunks(g * p).enumerate() {
            for (x, &w) in row.iter().enumerate() {
                assert_eq!(w, if x == y { 1.0 } else { 0.0 });
            }
        }
    }
}

//! The learned frame composer (`decoder.composition = "composer"`, beyond the paper).
//!
//! The paper decodes every predicted latent on its own. A ViT decoder then redraws the whole frame
//! from 16 px tokens, and what the predictor is unsure of comes out blurred: the tissue texture and
//! the instruments fade, so every predicted frame scores below simply repeating the last observed
//! frame in SSIM (docs/ABLATION.md). The composer keeps the sharp observed frame as the canvas and
//! lets the forecast decide what changes on it, as flow- and mask-based video predictors do:
//!
//! - a *keep* map K chooses, per pixel, between the last observed frame x_K and the decoded forecast
//!   D(Z_hat_{K+j});
//! - a *tool* map T marks the pixels of x_K that move with the instrument tip; with
//!   `moves_tool`, x_K and T are translated by the forecast tip displacement
//!   d_j = p_hat_{K+j} - p_K (the trajectory head's own output, so the action drives the picture),
//!   and the moved instrument is laid over the canvas:
//!
//!   frame_{K+j} = T'(x) x_K(x - d_j) + (1 - T'(x)) [K(x) x_K(x) + (1 - K(x)) D(Z_hat_{K+j})(x)],
//!   with T'(x) = T(x - d_j).
//!
//! Both maps come from a small ViT over the predicted grid, the last observed grid, the token's
//! offsets to the last and the forecast tip and (`step_embedding`) which future step the frame is,
//! painted with the decoder's overlapping patches (and, with `pixel_hidden`, a per-pixel MLP's
//! correction). The maps start near "keep the last frame, move nothing" (logit offsets of +3 and
//! -3), so an untrained composer is close to the last-frame baseline and training has to earn every
//! change. It is
//! trained on the frozen predictor's closed-loop forecasts (`surgwam-train`, stage `composer`),
//! so it learns what those forecasts get right, not what true latents would.

use candle_core::{Result, Tensor, D};
use candle_nn::{Module, VarBuilder};

use super::config::{ComposerConfig, DecoderConfig, EncoderConfig};
use super::decoder::{blend_matrix, blend_patches};
use super::kernels::autograd::broadcast_add;
use super::layers::{embedding_param, Block, LayerNorm, Linear};

/// Logit offsets of the maps, so an untrained composer keeps the last frame (sigmoid(3) = 0.95) and
/// moves nothing (sigmoid(-3) = 0.05).
const KEEP_OFFSET: f64 = 3.0;
const TOOL_OFFSET: f64 = -3.0;
/// Per-pixel inputs of the pixel MLP: the last frame, the decoded frame, the moved last frame (RGB).
const PIXEL_FEATURES: usize = 9;
/// Tip offsets enter as (token centre - tip) / image side times this, about unit scale.
const OFFSET_SCALE: f64 = 4.0;

/// What the composer composes from.
pub(crate) struct Frames<'a> {
    /// [b, s, tokens, 2C]: the predicted grids.
    pub(crate) future: &'a Tensor,
    /// [b, tokens, 2C]: the last observed grid.
    pub(crate) last: &'a Tensor,
    /// [b, 3, H, W] in [0, 1]: the last observed frame.
    pub(crate) last_frame: &'a Tensor,
    /// [b, s, 3, H, W]: the decoder's frames of `future`.
    pub(crate) decoded: &'a Tensor,
    /// [b, s, 2]: the forecast points, normalised (x / width, y / height).
    pub(crate) future_points: &'a Tensor,
    /// [b, 2]: the last observed point, normalised.
    pub(crate) last_point: &'a Tensor,
    /// The 0-based future step of `future`'s first one (a chunk of a longer forecast).
    pub(crate) first_step: usize,
}

#[derive(Debug, Clone)]
pub struct Composer {
    embed: Linear,
    pos_embed: Tensor,
    /// [horizon, d]: which future step a frame is (`ComposerConfig::step_embedding`).
    step_embed: Option<Tensor>,
    blocks: Vec<Block>,
    norm: LayerNorm,
    to_maps: Linear,
    /// The per-pixel MLP (`ComposerConfig::pixel_hidden`), when on.
    pixel: Option<(Linear, Linear)>,
    grid: usize,
    patch: usize,
    /// [side, grid * painted], as the decoder's (`blend_matrix`).
    blend: Tensor,
    moves_tool: bool,
}

impl Composer {
    pub(crate) fn new(
        cfg: &ComposerConfig,
        dec: &DecoderConfig,
        enc: &EncoderConfig,
        horizon: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let d = cfg.hidden_size;
        let (g, p) = (enc.grid_side(), enc.patch_size);
        let painted = p + 2 * dec.patch_overlap;
        let blend = Tensor::from_vec(blend_matrix(g, p, dec.patch_overlap), (g * p, g * painted), vb.device())?;
        let maps = if cfg.moves_tool { 2 } else { 1 };
        Ok(Self {
            embed: Linear::new(4 * enc.hidden_size + 4, d, true, vb.pp("embed"))?,
            pos_embed: embedding_param(&[enc.tokens_per_grid(), d], "pos_embed", &vb)?,
            step_embed: if cfg.step_embedding {
                Some(embedding_param(&[horizon, d], "step_embed", &vb)?)
            } else {
                None
            },
            blocks: (0..cfg.num_layers)
                .map(|i| {
                    Block::new(
                        d,
                        cfg.num_heads,
                        cfg.mlp_hidden_size,
                        true,
                        dec.layer_norm_eps,
                        vb.pp("blocks").pp(i),
                    )
                })
                .collect::<Result<_>>()?,
            norm: LayerNorm::new(d, dec.layer_norm_eps, vb.pp("norm"))?,
            to_maps: Linear::with_std(d, maps * painted * painted, true, 2e-3, vb.pp("to_maps"))?,
            pixel: if cfg.pixel_hidden > 0 {
                Some((
                    Linear::new(PIXEL_FEATURES, cfg.pixel_hidden, true, vb.pp("pixel.fc1"))?,
                    Linear::with_std(cfg.pixel_hidden, maps, true, 2e-3, vb.pp("pixel.fc2"))?,
                ))
            } else {
                None
            },
            grid: g,
            patch: p,
            blend,
            moves_tool: cfg.moves_tool,
        })
    }

    /// Composes the frames of a forecast (`Frames` says what each input holds). Returns
    /// [b, s, 3, H, W] (unclamped, as the decoder's output).
    pub(crate) fn forward(&self, input: &Frames) -> Result<Tensor> {
        let Frames {
            future,
            last,
            last_frame,
            decoded,
            future_points,
            last_point,
            first_step,
        } = *input;
        let (b, s, n, c) = future.dims4()?;
        let (_, ch, h, w) = last_frame.dims4()?;
        let side = self.grid * self.patch;
        if (h, w) != (side, side) || decoded.dims5()? != (b, s, ch, h, w) {
            candle_core::bail!(
                "composer: last frame {:?} and decoded frames {:?} must be {side}x{side} with {b}x{s} steps",
                last_frame.dims(),
                decoded.dims()
            );
        }
        let fut = future_points.to_vec3::<f32>()?;
        let lastp = last_point.to_vec2::<f32>()?;
        // (token centre - tip) / side, for the last tip and the forecast one: [b, s, n, 4].
        let mut feats = Vec::with_capacity(b * s * n * 4);
        for (i, steps) in fut.iter().enumerate() {
            for q in steps {
                for t in 0..n {
                    let cx = ((t % self.grid) as f64 + 0.5) / self.grid as f64;
                    let cy = ((t / self.grid) as f64 + 0.5) / self.grid as f64;
                    for (px, py) in [(lastp[i][0], lastp[i][1]), (q[0], q[1])] {
                        feats.push(((cx - px as f64) * OFFSET_SCALE) as f32);
                        feats.push(((cy - py as f64) * OFFSET_SCALE) as f32);
                    }
                }
            }
        }
        let feats = Tensor::from_vec(feats, (b, s, n, 4), future.device())?;
        let last_b = last.unsqueeze(1)?.broadcast_as((b, s, n, c))?;
        let x = Tensor::cat(&[future, &last_b.contiguous()?, &feats], 3)?.reshape((b * s, n, 2 * c + 4))?;
        let mut x = broadcast_add(&self.embed.forward(&x)?, &self.pos_embed)?;
        if let Some(steps) = &self.step_embed {
            let horizon = steps.dim(0)?;
            if first_step + s > horizon {
                candle_core::bail!(
                    "composer: steps {first_step}..{} lie past its horizon of {horizon}",
                    first_step + s
                );
            }
            // [s, d] -> [b s, 1, d], one row per frame.
            let rows = steps
                .narrow(0, first_step, s)?
                .unsqueeze(0)?
                .broadcast_as((b, s, steps.dim(1)?))?
                .reshape((b * s, 1, steps.dim(1)?))?;
            x = x.broadcast_add(&rows)?;
        }
        for block in &self.blocks {
            x = block.forward(&x, None)?;
        }
        let maps = if self.moves_tool { 2 } else { 1 };
        let patches = self.to_maps.forward(&self.norm.forward(&x)?)?; // [bs, n, maps L L]
        let mut logits = blend_patches(&patches, self.grid, maps, &self.blend)?.reshape((b, s, maps, 1, side, side))?;
        let still = last_frame.unsqueeze(1)?;
        // The last frame moved by each step's tip displacement (what the tool map lays over).
        let moved = if self.moves_tool || self.pixel.is_some() {
            let mut moved = Vec::with_capacity(b * s);
            for (i, steps) in fut.iter().enumerate() {
                let frame = last_frame.get(i)?;
                for q in steps {
                    let (dx, dy) = displacement(q, &lastp[i], w, h);
                    moved.push(translate(&frame, dx, dy)?);
                }
            }
            Some(Tensor::stack(&moved, 0)?.reshape((b, s, ch, h, w))?)
        } else {
            None
        };
        if let (Some((fc1, fc2)), Some(moved)) = (&self.pixel, &moved) {
            let feats = Tensor::cat(
                &[&still.broadcast_as((b, s, ch, h, w))?.contiguous()?, decoded, moved],
                2,
            )?
            .permute((0, 1, 3, 4, 2))?
            .reshape((b * s * h * w, PIXEL_FEATURES))?;
            let per_pixel = fc2
                .forward(&fc1.forward(&feats)?.gelu()?)?
                .reshape((b, s, h, w, maps))?
                .permute((0, 1, 4, 2, 3))?
                .unsqueeze(3)?;
            logits = (logits + per_pixel)?;
        }
        let keep = sigmoid(&logits.narrow(2, 0, 1)?.squeeze(2)?.affine(1.0, KEEP_OFFSET)?)?; // [b, s, 1, H, W]
                                                                                             // K x_K + (1 - K) D = D + K (x_K - D).
        let canvas = (decoded + keep.broadcast_mul(&still.broadcast_sub(decoded)?)?)?;
        if !self.moves_tool {
            return Ok(canvas);
        }
        let moved = moved.expect("moved frames are made when the tool moves");
        let tool = sigmoid(&logits.narrow(2, 1, 1)?.squeeze(2)?.affine(1.0, TOOL_OFFSET)?)?; // [b, s, 1, H, W]
        let mut moved_tool = Vec::with_capacity(b * s);
        for (i, steps) in fut.iter().enumerate() {
            for (j, q) in steps.iter().enumerate() {
                let (dx, dy) = displacement(q, &lastp[i], w, h);
                moved_tool.push(translate(&tool.get(i)?.get(j)?, dx, dy)?);
            }
        }
        let moved_tool = Tensor::stack(&moved_tool, 0)?.reshape((b, s, 1, h, w))?;
        // T' x' + (1 - T') canvas = canvas + T' (x' - canvas).
        &canvas + moved_tool.broadcast_mul(&(moved - &canvas)?)?
    }
}

/// The tip displacement from `last` to `q` (normalised points) in pixels of a w x h frame.
fn displacement(q: &[f32], last: &[f32], w: usize, h: usize) -> (f64, f64) {
    ((q[0] - last[0]) as f64 * w as f64, (q[1] - last[1]) as f64 * h as f64)
}

/// sigmoid(x) = (1 + tanh(x / 2)) / 2, from ops candle differentiates.
fn sigmoid(x: &Tensor) -> Result<Tensor> {
    x.affine(0.5, 0.0)?.tanh()?.affine(0.5, 0.5)
}

/// `img` [c, h, w] moved by (dx, dy) pixels: out(y, x) = img(y - dy, x - dx), bilinear, with the
/// border replicated. Differentiable with respect to `img` (index_select's backward), not the shift.
pub(crate) fn translate(img: &Tensor, dx: f64, dy: f64) -> Result<Tensor> {
    let (_, h, w) = img.dims3()?;
    let dev = img.device();
    let index = |n: usize, shift: i64| -> Result<Tensor> {
        let v: Vec<u32> = (0..n as i64)
            .map(|i| (i - shift).clamp(0, n as i64 - 1) as u32)
            .collect();
        Tensor::from_vec(v, n, dev)
    };
    let (ix, iy) = (dx.floor(), dy.floor());
    let (fx, fy) = (dx - ix, dy - iy);
    let (ix, iy) = (ix as i64, iy as i64);
    let mut out: Option<Tensor> = None;
    for (sy, wy) in [(iy, 1.0 - fy), (iy + 1, fy)] {
        for (sx, wx) in [(ix, 1.0 - fx), (ix + 1, fx)] {
            let weight = wy * wx;
            if weight == 0.0 {
                continue;
            }
            let shifted = img
                .index_select(&index(h, sy)?, D::Minus2)?
                .index_select(&index(w, sx)?, D::Minus1)?
                .affine(weight, 0.0)?;
            out = Some(match out {
                None => shifted,
                Some(o) => (o + shifted)?,
            });
        }
    }
    out.ok_or_else(|| candle_core::Error::Msg("translate: no weight".into()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::max_diff;
    use candle_core::Device;

    fn ramp(h: usize, w: usize) -> Tensor {
        let v: Vec<f32> = (0..h * w).map(|i| i as f32).collect();
        Tensor::from_vec(v, (1, h, w), &Device::Cpu).unwrap()
    }

    #[test]
    fn translate_moves_by_whole_pixels_replicates_borders_and_interpolates_between() {
        let img = ramp(4, 5);
        let v = |t: &Tensor| t.squeeze(0).unwrap().to_vec2::<f32>().unwrap();
        let src = v(&img);
        // Right by 2, down by 1: out(y, x) = img(y - 1, x - 2), clamped at the border.
        let out = v(&translate(&img, 2.0, 1.0).unwrap());
        for (y, row) in out.iter().enumerate() {
            for (x, &v) in row.iter().enumerate() {
                let (sy, sx) = (y.saturating_sub(1), x.saturating_sub(2));
                assert_eq!(v, src[sy][sx], "({y}, {x})");
            }
        }
        // Half a pixel left: the mean of a pixel and its right neighbour.
        let half = v(&translate(&img, -0.5, 0.0).unwrap());
        assert!((half[2][1] - (src[2][1] + src[2][2]) / 2.0).abs() < 1e-5);
        // No shift is the identity.
        assert_eq!(v(&translate(&img, 0.0, 0.0).unwrap()), src);
    }

    #[test]
    fn untrained_composer_keeps_the_last_frame_and_moves_the_marked_tool() {
        use crate::model::init::seeded_var_builder;
        use crate::model::ModelConfig;
        let cfg = ModelConfig::tiny();
        let vars = candle_nn::VarMap::new();
        let vb = seeded_var_builder(&vars, 5, &Device::Cpu);
        let comp = Composer::new(&cfg.decoder.composer, &cfg.decoder, &cfg.encoder, 15, vb).unwrap();
        let (n, c2, side) = (
            cfg.encoder.tokens_per_grid(),
            2 * cfg.encoder.hidden_size,
            cfg.encoder.image_size,
        );
        let dev = Device::Cpu;
        let future = Tensor::randn(0f32, 1.0, (1, 2, n, c2), &dev).unwrap();
        let last = Tensor::randn(0f32, 1.0, (1, n, c2), &dev).unwrap();
        let last_frame = Tensor::rand(0f32, 1.0, (1, 3, side, side), &dev).unwrap();
        let decoded = Tensor::rand(0f32, 1.0, (1, 2, 3, side, side), &dev).unwrap();
        let lp = Tensor::new(&[[0.5f32, 0.5]], &dev).unwrap();
        let fp = Tensor::new(&[[[0.5f32, 0.5], [0.6, 0.5]]], &dev).unwrap();
        let mut input = Frames {
            future: &future,
            last: &last,
            last_frame: &last_frame,
            decoded: &decoded,
            future_points: &fp,
            last_point: &lp,
            first_step: 14,
        };
        assert!(comp.forward(&input).is_err(), "steps past the horizon were composed");
        input.first_step = 0;
        let out = comp.forward(&input).unwrap();
        assert_eq!(out.dims(), &[1, 2, 3, side, side]);
        // The head starts near zero: keep = sigmoid(3), tool = sigmoid(-3) nearly everywhere, so the
        // frames are within a few percent of the last frame (step 0 does not move: d = 0).
        let keep = 1.0 / (1.0 + (-KEEP_OFFSET).exp());
        let tool = 1.0 / (1.0 + (-TOOL_OFFSET).exp());
        let canvas =
            (&decoded + (last_frame.unsqueeze(1).unwrap().broadcast_sub(&decoded).unwrap() * keep).unwrap()).unwrap();
        let step0 = out.narrow(1, 0, 1).unwrap();
        let want0 = ((canvas.narrow(1, 0, 1).unwrap() * (1.0 - tool)).unwrap()
            + (last_frame.unsqueeze(1).unwrap() * tool).unwrap())
        .unwrap();
        let err = max_diff(&step0, &want0);
        assert!(err < 0.02, "step 0 is not the untrained blend: {err}");
        // Step 1 moves the tool layer 0.1 * side pixels to the right: its difference from the
        // canvas is tool * (moved frame - canvas).
        let moved = translate(&last_frame.get(0).unwrap(), 0.1 * side as f64, 0.0).unwrap();
        let want1 =
            ((canvas.get(0).unwrap().get(1).unwrap() * (1.0 - tool)).unwrap() + (moved * tool).unwrap()).unwrap();
        let got1 = out.get(0).unwrap().get(1).unwrap();
        let err = max_diff(&got1, &want1);
        assert!(err < 0.02, "step 1 does not move the tool layer: {err}");
    }
}

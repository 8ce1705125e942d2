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
//! With `motion_layers` = M > 0 the two maps give way to M + 2 layers mixed per pixel by a softmax
//! W_l(x): the decoded forecast and the last frame moved by a_k d_j, a_k = 0, 1/M, ..., 1:
//!
//!   frame_{K+j}(x) = W_D(x) D(Z_hat_{K+j})(x) + sum_k W_k(x) x_K(x - a_k d_j),
//!
//! so a shaft pivoting about its port, whose pixels move by a growing fraction of the tip's
//! displacement, can be drawn moved along its whole length (a_0 = 0 is the keep map's layer).
//!
//! The maps come from a small ViT over the predicted grid, the last observed grid, the token's
//! offsets to the last and the forecast tip and (`step_embedding`) which future step the frame is,
//! painted with the decoder's overlapping patches (and, with `pixel_hidden`, a per-pixel MLP's
//! correction). The maps start near "keep the last frame, move nothing" (logit offsets of +3 and
//! -3; the unmoved layer at weight 0.95), so an untrained composer is close to the last-frame
//! baseline and training has to earn every change. It is trained on the frozen predictor's
//! closed-loop forecasts (`surgwam-train`, stage `composer`), so it learns what those forecasts get
//! right, not what true latents would; with `composer.tool_motion = "truth"` its moved layers
//! follow the true tip while it trains (`train::ToolMotion`).

use candle_core::{Result, Tensor};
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
    /// `ComposerConfig::motion_layers`: 0 for the keep and tool maps.
    motion_layers: usize,
    /// Maps (or layers) painted per pixel (`map_count`).
    maps: usize,
    /// `ComposerConfig::hard_layers`.
    hard_layers: bool,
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
        if cfg.hard_layers && cfg.motion_layers == 0 {
            candle_core::bail!("decoder.composer: hard_layers chooses among motion_layers, which is 0");
        }
        if cfg.motion_layers > 0 && (cfg.pixel_hidden > 0 || !cfg.moves_tool) {
            candle_core::bail!(
                "decoder.composer: motion_layers needs moves_tool = true and pixel_hidden = 0 (the per-pixel \
                 MLP corrects the two maps only)"
            );
        }
        let maps = map_count(cfg);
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
            motion_layers: cfg.motion_layers,
            maps,
            hard_layers: cfg.hard_layers,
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
        let maps = self.maps;
        let patches = self.to_maps.forward(&self.norm.forward(&x)?)?; // [bs, n, maps L L]
        let mut logits = blend_patches(&patches, self.grid, maps, &self.blend)?.reshape((b, s, maps, 1, side, side))?;
        if self.motion_layers > 0 {
            return self.compose_layers(&logits, last_frame, decoded, &fut, &lastp);
        }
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

    /// The motion-layer composition (`motion_layers` = M > 0): per pixel, softmax weights over
    /// [decoded, x_K moved by 0, 1/M, ..., 1 of d_j] from `logits` [b, s, M + 2, 1, H, W]; the layer
    /// of the unmoved last frame starts at weight 0.95, as the keep map does.
    fn compose_layers(
        &self,
        logits: &Tensor,
        last_frame: &Tensor,
        decoded: &Tensor,
        fut: &[Vec<Vec<f32>>],
        lastp: &[Vec<f32>],
    ) -> Result<Tensor> {
        let &[b, s, maps, _, h, w] = logits.dims() else {
            candle_core::bail!(
                "composer: layer logits {:?} are not [b, s, layers, 1, H, W]",
                logits.dims()
            );
        };
        let m = self.motion_layers;
        // ln(19 (M + 1)): the unmoved layer's weight is 0.95 when every other logit is 0.
        let offset: Vec<f32> = (0..maps)
            .map(|k| if k == 1 { (19.0 * (m + 1) as f32).ln() } else { 0.0 })
            .collect();
        let offset = Tensor::from_vec(offset, (1, 1, maps, 1, 1, 1), logits.device())?;
        let logits = logits.broadcast_add(&offset)?;
        // Softmax over the layers, from ops candle differentiates (the max is only a shift).
        let shifted = logits.broadcast_sub(&logits.max_keepdim(2)?.detach())?.exp()?;
        let mut weights = shifted.broadcast_div(&shifted.sum_keepdim(2)?)?;
        if self.hard_layers {
            // One-hot of the arg max forward; the soft weights' gradient backward (straight through).
            let layer_ids = Tensor::arange(0u32, maps as u32, logits.device())?.reshape((1, 1, maps, 1, 1, 1))?;
            let hard = logits
                .argmax_keepdim(2)?
                .broadcast_eq(&layer_ids)?
                .to_dtype(weights.dtype())?;
            weights = (hard + (&weights - weights.detach())?)?;
        }
        let ch = last_frame.dim(1)?;
        let mut layers = Vec::with_capacity(b * s * maps);
        for (i, steps) in fut.iter().enumerate() {
            let frame = last_frame.get(i)?;
            for (j, q) in steps.iter().enumerate() {
                let (dx, dy) = displacement(q, &lastp[i], w, h);
                layers.push(decoded.get(i)?.get(j)?);
                layers.push(frame.clone());
                for k in 1..=m {
                    let a = k as f64 / m as f64;
                    layers.push(translate(&frame, a * dx, a * dy)?);
                }
            }
        }
        let layers = Tensor::stack(&layers, 0)?.reshape((b, s, maps, ch, h, w))?;
        weights.broadcast_mul(&layers)?.sum(2)
    }
}

/// Maps (or layers) the composer paints per pixel.
fn map_count(cfg: &ComposerConfig) -> usize {
    match (cfg.motion_layers, cfg.moves_tool) {
        (0, true) => 2,
        (0, false) => 1,
        (m, _) => m + 2,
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
/// border replicated. Differentiable with respect to `img` (narrow, cat and broadcast have a
/// backward), not the shift.
pub(crate) fn translate(img: &Tensor, dx: f64, dy: f64) -> Result<Tensor> {
    let (ix, iy) = (dx.floor(), dy.floor());
    let (fx, fy) = (dx - ix, dy - iy);
    let (ix, iy) = (ix as i64, iy as i64);
    let mut out: Option<Tensor> = None;
    for (sy, wy) in [(iy, 1.0 - fy), (iy + 1, fy)] {
        if wy == 0.0 {
            continue;
        }
        let rows = shift(img, 1, sy)?;
        for (sx, wx) in [(ix, 1.0 - fx), (ix + 1, fx)] {
            let weight = wy * wx;
            if weight == 0.0 {
                continue;
            }
            let shifted = shift(&rows, 2, sx)?.affine(weight, 0.0)?;
            out = Some(match out {
                None => shifted,
                Some(o) => (o + shifted)?,
            });
        }
    }
    out.ok_or_else(|| candle_core::Error::Msg("translate: no weight".into()))
}

/// `img` moved by a whole `by` along `dim`: out[i] = img[clamp(i - by, 0, n - 1)], the border
/// replicated (two contiguous pieces, cheaper on the CPU than a gather along the last dim).
fn shift(img: &Tensor, dim: usize, by: i64) -> Result<Tensor> {
    let n = img.dim(dim)?;
    let k = by.unsigned_abs().min(n as u64) as usize;
    if k == 0 {
        return Ok(img.clone());
    }
    let mut edge_shape = img.dims().to_vec();
    edge_shape[dim] = k;
    let edge = |at: usize| img.narrow(dim, at, 1)?.broadcast_as(edge_shape.as_slice());
    if k == n {
        return edge(if by > 0 { 0 } else { n - 1 })?.contiguous();
    }
    if by > 0 {
        Tensor::cat(&[&edge(0)?, &img.narrow(dim, 0, n - k)?], dim)
    } else {
        Tensor::cat(&[&img.narrow(dim, k, n - k)?, &edge(n - 1)?], dim)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::max_diff;
    use candle_core::Device;

    /// A composer of `cfg`'s size for a 15-step horizon, seeded (seed 5) into `vars`.
    fn seeded_composer(cfg: &crate::model::ModelConfig, vars: &candle_nn::VarMap) -> Result<Composer> {
        let vb = crate::model::init::seeded_var_builder(vars, 5, &Device::Cpu);
        Composer::new(&cfg.decoder.composer, &cfg.decoder, &cfg.encoder, 15, vb)
    }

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
        // A shift past the frame replicates the border it left from: up by 9 rows takes the last row.
        let far = v(&translate(&img, 0.0, -9.0).unwrap());
        assert!(far.iter().all(|row| row == &src[3]), "{far:?}");
    }

    #[test]
    fn untrained_composer_keeps_the_last_frame_and_moves_the_marked_tool() {
        use crate::model::ModelConfig;
        let cfg = ModelConfig::tiny();
        let comp = seeded_composer(&cfg, &candle_nn::VarMap::new()).unwrap();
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

    #[test]
    fn untrained_motion_layers_keep_the_last_frame_and_move_its_layers_by_fractions_of_the_tip() {
        use crate::model::ModelConfig;
        let mut cfg = ModelConfig::tiny();
        let m = 4;
        cfg.decoder.composer.motion_layers = m;
        let dev = Device::Cpu;
        let vars = candle_nn::VarMap::new();
        let comp = seeded_composer(&cfg, &vars).unwrap();
        let (n, c2, side) = (
            cfg.encoder.tokens_per_grid(),
            2 * cfg.encoder.hidden_size,
            cfg.encoder.image_size,
        );
        let future = Tensor::randn(0f32, 1.0, (1, 1, n, c2), &dev).unwrap();
        let last = Tensor::randn(0f32, 1.0, (1, n, c2), &dev).unwrap();
        let last_frame = Tensor::rand(0f32, 1.0, (1, 3, side, side), &dev).unwrap();
        let decoded = Tensor::rand(0f32, 1.0, (1, 1, 3, side, side), &dev).unwrap();
        let lp = Tensor::new(&[[0.5f32, 0.5]], &dev).unwrap();
        let fp = Tensor::new(&[[[0.6f32, 0.45]]], &dev).unwrap();
        let input = Frames {
            future: &future,
            last: &last,
            last_frame: &last_frame,
            decoded: &decoded,
            future_points: &fp,
            last_point: &lp,
            first_step: 3,
        };
        let out = comp.forward(&input).unwrap();
        assert_eq!(out.dims(), &[1, 1, 3, side, side]);
        // Near-zero logits: 0.95 of the unmoved last frame and 1 / (20 (M + 1)) of each other layer,
        // the decoded frame and the last frame moved by k / M of (0.1, -0.05) * side.
        let frame = last_frame.get(0).unwrap();
        let rest = 1.0 / (20.0 * (m + 1) as f64);
        let mut want = ((&frame * 0.95).unwrap() + (decoded.get(0).unwrap().get(0).unwrap() * rest).unwrap()).unwrap();
        for k in 1..=m {
            let a = k as f64 / m as f64;
            let moved = translate(&frame, a * 0.1 * side as f64, -a * 0.05 * side as f64).unwrap();
            want = (want + (moved * rest).unwrap()).unwrap();
        }
        let err = max_diff(&out.get(0).unwrap().get(0).unwrap(), &want);
        assert!(
            err < 0.01,
            "untrained motion layers are not the documented blend: {err}"
        );
        // The hard choice: every pixel takes the unmoved layer (the largest logit), exactly, and the
        // soft weights' gradient still reaches the map head (straight through).
        cfg.decoder.composer.hard_layers = true;
        let vars = candle_nn::VarMap::new();
        let hard = seeded_composer(&cfg, &vars).unwrap();
        let out = hard.forward(&input).unwrap();
        assert_eq!(max_diff(&out.get(0).unwrap().get(0).unwrap(), &frame), 0.0);
        let grads = out.sqr().unwrap().mean_all().unwrap().backward().unwrap();
        let head = vars.data().lock().unwrap()["to_maps.weight"].clone();
        let g = grads.get(&head).expect("no gradient reached the map head");
        assert!(g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0);
        cfg.decoder.composer.hard_layers = false;
        // Motion layers replace the two maps, so the per-pixel MLP (which corrects those) is refused.
        cfg.decoder.composer.pixel_hidden = 8;
        let vars = candle_nn::VarMap::new();
        let err = seeded_composer(&cfg, &vars).expect_err("motion layers with the pixel MLP were built");
        assert!(err.to_string().contains("motion_layers"), "{err}");
        // And a hard choice without layers to choose from.
        cfg.decoder.composer.pixel_hidden = 0;
        cfg.decoder.composer.motion_layers = 0;
        cfg.decoder.composer.hard_layers = true;
        let vars = candle_nn::VarMap::new();
        let err = seeded_composer(&cfg, &vars).expect_err("hard layers without motion layers were built");
        assert!(err.to_string().contains("hard_layers"), "{err}");
    }
}

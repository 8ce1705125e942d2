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
//! With `warp_layers` the moved layers are drawn as one warp instead, each pixel moved by its
//! weights' mean fraction (`warp`); `pivot_layers` = P adds P layers of x_K turned and scaled about
//! candidate pivots so that the last tip lands on the forecast one (`pivot_turn`), which moves a
//! shaft rigidly about its port; `motion_layers_until` = N leaves the frames after step N the
//! pivot layers only, where a blend of fractions of a large displacement would draw faded copies.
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
use rayon::prelude::*;

use super::config::{ComposerConfig, DecoderConfig, EncoderConfig};
use super::decoder::{blend_patches, PatchBlend};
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
    /// The patch placement, as the decoder's.
    blend: PatchBlend,
    moves_tool: bool,
    /// `ComposerConfig::motion_layers`: 0 for the keep and tool maps.
    motion_layers: usize,
    /// Maps (or layers) painted per pixel (`map_count`).
    maps: usize,
    /// `ComposerConfig::hard_layers`.
    hard_layers: bool,
    /// `ComposerConfig::warp_layers`.
    warp_layers: bool,
    /// `ComposerConfig::pivot_layers`.
    pivot_layers: usize,
    /// `ComposerConfig::layer_temperature`.
    layer_temperature: f64,
    /// `ComposerConfig::motion_layers_until`.
    motion_layers_until: usize,
    /// `ComposerConfig::single_pivot`.
    single_pivot: bool,
    /// `ComposerConfig::pivot_opacity`.
    pivot_opacity: f64,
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
        let blend = PatchBlend::new(g, p, dec.patch_overlap, vb.device())?;
        let layered = cfg.motion_layers + cfg.pivot_layers > 0;
        if cfg.hard_layers && !layered {
            candle_core::bail!(
                "decoder.composer: hard_layers chooses among motion_layers or pivot_layers, which are 0"
            );
        }
        if !(cfg.layer_temperature.is_finite() && cfg.layer_temperature > 0.0) {
            candle_core::bail!(
                "decoder.composer: layer_temperature must be finite and above 0, not {}",
                cfg.layer_temperature
            );
        }
        if cfg.layer_temperature != 1.0 && !layered {
            candle_core::bail!(
                "decoder.composer: layer_temperature sharpens the softmax over motion_layers or pivot_layers, which are 0"
            );
        }
        if cfg.warp_layers && (cfg.motion_layers == 0 || cfg.hard_layers || cfg.pivot_layers > 0) {
            candle_core::bail!(
                "decoder.composer: warp_layers warps by the motion_layers' weights, so it needs motion_layers > 0, \
                 hard_layers = false and pivot_layers = 0"
            );
        }
        if cfg.motion_layers_until > 0 && (cfg.motion_layers == 0 || cfg.pivot_layers == 0 || cfg.warp_layers) {
            candle_core::bail!(
                "decoder.composer: motion_layers_until hands the later steps from the motion_layers to the \
                 pivot_layers, so it needs both above 0 and warp_layers = false"
            );
        }
        if cfg.single_pivot && (cfg.pivot_layers == 0 || cfg.hard_layers) {
            candle_core::bail!(
                "decoder.composer: single_pivot chooses among the pivot_layers, so it needs pivot_layers > 0 and \
                 hard_layers = false (which chooses per pixel already)"
            );
        }
        if !(cfg.pivot_opacity > 0.0 && cfg.pivot_opacity <= 1.0) {
            candle_core::bail!(
                "decoder.composer: pivot_opacity must lie in (0, 1], not {}",
                cfg.pivot_opacity
            );
        }
        if cfg.pivot_opacity != 1.0 && !cfg.single_pivot {
            candle_core::bail!(
                "decoder.composer: pivot_opacity raises the weight of the one chosen pivot layer, so it needs \
                 single_pivot = true"
            );
        }
        if layered && (cfg.pixel_hidden > 0 || !cfg.moves_tool) {
            candle_core::bail!(
                "decoder.composer: motion_layers and pivot_layers need moves_tool = true and pixel_hidden = 0 (the \
                 per-pixel MLP corrects the two maps only)"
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
            warp_layers: cfg.warp_layers,
            pivot_layers: cfg.pivot_layers,
            layer_temperature: cfg.layer_temperature,
            motion_layers_until: cfg.motion_layers_until,
            single_pivot: cfg.single_pivot,
            pivot_opacity: cfg.pivot_opacity,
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
        if self.motion_layers + self.pivot_layers > 0 {
            return self.compose_layers(&logits, last_frame, decoded, &fut, &lastp, first_step);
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

    /// The layer composition (`motion_layers` = M, `pivot_layers` = P, M + P > 0): per pixel,
    /// softmax weights over [decoded, x_K moved by 0, 1/M, ..., 1 of d_j, x_K turned about each
    /// candidate pivot] from `logits` [b, s, M + P + 2, 1, H, W]; the layer of the unmoved last frame
    /// starts at weight 0.95, as the keep map does.
    fn compose_layers(
        &self,
        logits: &Tensor,
        last_frame: &Tensor,
        decoded: &Tensor,
        fut: &[Vec<Vec<f32>>],
        lastp: &[Vec<f32>],
        first_step: usize,
    ) -> Result<Tensor> {
        let &[b, s, maps, _, h, w] = logits.dims() else {
            candle_core::bail!(
                "composer: layer logits {:?} are not [b, s, layers, 1, H, W]",
                logits.dims()
            );
        };
        let m = self.motion_layers;
        // ln(19 (maps - 1)): the unmoved layer's weight is 0.95 when every other logit is 0.
        let offset: Vec<f32> = (0..maps)
            .map(|k| if k == 1 { (19.0 * (maps - 1) as f32).ln() } else { 0.0 })
            .collect();
        let offset = Tensor::from_vec(offset, (1, 1, maps, 1, 1, 1), logits.device())?;
        let mut logits = logits.broadcast_add(&offset)?;
        // Steps past `motion_layers_until` give the motion layers no weight (exp(-1e4) is 0 in f32).
        let handed_over = |j: usize| self.motion_layers_until > 0 && first_step + j + 1 > self.motion_layers_until;
        if (0..s).any(handed_over) {
            let mask: Vec<f32> = (0..s)
                .flat_map(|j| {
                    (0..maps).map(move |k| {
                        if handed_over(j) && (2..m + 2).contains(&k) {
                            -1e4
                        } else {
                            0.0
                        }
                    })
                })
                .collect();
            logits = logits.broadcast_add(&Tensor::from_vec(mask, (1, s, maps, 1, 1, 1), logits.device())?)?;
        }
        // A temperature of exactly 1 leaves the trained softmax bit for bit.
        let logits = if self.layer_temperature == 1.0 {
            logits
        } else {
            (logits / self.layer_temperature)?
        };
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
        if self.single_pivot {
            weights = single_pivot(&weights, m + 2)?;
            if self.pivot_opacity != 1.0 {
                weights = raise_pivot_opacity(&weights, m + 2, self.pivot_opacity)?;
            }
        }
        if self.warp_layers {
            // W_D D + (1 - W_D) x_K(x - f(x) d_j), f the moved layers' weighted mean fraction.
            let fractions: Vec<f32> = (0..maps)
                .map(|k| if k == 0 { 0.0 } else { (k - 1) as f32 / m as f32 })
                .collect();
            let fractions = Tensor::from_vec(fractions, (1, 1, maps, 1, 1, 1), logits.device())?;
            let decoded_weight = weights.narrow(2, 0, 1)?.squeeze(2)?; // [b, s, 1, H, W]
            let moved_weight = weights.narrow(2, 1, m + 1)?.sum(2)?;
            let fraction = weights
                .broadcast_mul(&fractions)?
                .sum(2)?
                .broadcast_div(&moved_weight.affine(1.0, 1e-6)?)?;
            let shifts: Vec<(f64, f64)> = fut
                .iter()
                .zip(lastp)
                .flat_map(|(steps, p)| steps.iter().map(move |q| displacement(q, p, w, h)))
                .collect();
            let warped = warp(last_frame, &fraction, &shifts)?;
            return decoded_weight.broadcast_mul(decoded)? + moved_weight.broadcast_mul(&warped)?;
        }
        let ch = last_frame.dim(1)?;
        let mut layers = Vec::with_capacity(b * s * maps);
        let pivots = pivot_candidates(self.pivot_layers, w, h);
        for (i, steps) in fut.iter().enumerate() {
            let frame = last_frame.get(i)?;
            let pixels = if pivots.is_empty() {
                Vec::new()
            } else {
                frame
                    .to_dtype(candle_core::DType::F32)?
                    .flatten_all()?
                    .to_vec1::<f32>()?
            };
            let tip = (lastp[i][0] as f64 * w as f64, lastp[i][1] as f64 * h as f64);
            for (j, q) in steps.iter().enumerate() {
                let (dx, dy) = displacement(q, &lastp[i], w, h);
                layers.push(decoded.get(i)?.get(j)?);
                layers.push(frame.clone());
                for k in 1..=m {
                    let a = k as f64 / m as f64;
                    // A handed-over step weighs its motion layers by 0: any frame will do.
                    layers.push(match handed_over(j) {
                        true => frame.clone(),
                        false => translate(&frame, a * dx, a * dy)?,
                    });
                }
                // The turns are independent per pivot: one task each.
                let turned: Vec<Vec<f32>> = pivots
                    .par_iter()
                    .map(|&pivot| pivot_turn(&pixels, (ch, h, w), pivot, tip, (tip.0 + dx, tip.1 + dy)))
                    .collect();
                for turned in turned {
                    layers.push(Tensor::from_vec(turned, (ch, h, w), frame.device())?.to_dtype(frame.dtype())?);
                }
            }
        }
        let layers = Tensor::stack(&layers, 0)?.reshape((b, s, maps, ch, h, w))?;
        weights.broadcast_mul(&layers)?.sum(2)
    }
}

/// `ComposerConfig::single_pivot`: of the layer weights [b, s, maps, 1, H, W] whose pivot layers
/// start at `first`, each frame's pivot layers collapse onto the one with the largest weight summed
/// over the frame, which takes per pixel the sum of them all; the other layers keep theirs.
fn single_pivot(weights: &Tensor, first: usize) -> Result<Tensor> {
    let (b, s, maps) = (weights.dim(0)?, weights.dim(1)?, weights.dim(2)?);
    let pivots = weights.narrow(2, first, maps - first)?;
    let totals = pivots.flatten_from(3)?.sum(3)?.to_vec3::<f32>()?; // [b, s, P]
    let mut one_hot = vec![0f32; b * s * (maps - first)];
    for (i, frame) in totals.iter().flatten().enumerate() {
        let best = frame
            .iter()
            .enumerate()
            .max_by(|x, y| x.1.total_cmp(y.1))
            .map_or(0, |(k, _)| k);
        one_hot[i * (maps - first) + best] = 1.0;
    }
    let one_hot =
        Tensor::from_vec(one_hot, (b, s, maps - first, 1, 1, 1), weights.device())?.to_dtype(weights.dtype())?;
    let chosen = one_hot.broadcast_mul(&pivots.sum_keepdim(2)?)?;
    Tensor::cat(&[&weights.narrow(2, 0, first)?, &chosen], 2)
}

/// `ComposerConfig::pivot_opacity`: of the layer weights [b, s, maps, 1, H, W] whose pivot layers
/// start at `first`, the pivot layers' summed weight P becomes min(1, P / opacity) per pixel, each
/// pivot layer scaled alike, and the layers before `first` share 1 - that in their proportions (a
/// pixel they hold no weight at keeps theirs at 0).
fn raise_pivot_opacity(weights: &Tensor, first: usize, opacity: f64) -> Result<Tensor> {
    let maps = weights.dim(2)?;
    let (rest, pivots) = (weights.narrow(2, 0, first)?, weights.narrow(2, first, maps - first)?);
    let held = pivots.sum_keepdim(2)?;
    let raised = (&held / opacity)?.clamp(0f32, 1f32)?;
    // P' / P for the pivots and (1 - P') / (1 - P) for the rest, guarded where P is 0 or 1.
    let pivot_scale = raised.broadcast_div(&held.maximum(1e-12)?)?;
    let rest_scale = raised
        .affine(-1.0, 1.0)?
        .broadcast_div(&held.affine(-1.0, 1.0)?.maximum(1e-12)?)?;
    Tensor::cat(
        &[&rest.broadcast_mul(&rest_scale)?, &pivots.broadcast_mul(&pivot_scale)?],
        2,
    )
}

/// Maps (or layers) the composer paints per pixel.
fn map_count(cfg: &ComposerConfig) -> usize {
    match (cfg.motion_layers + cfg.pivot_layers, cfg.moves_tool) {
        (0, true) => 2,
        (0, false) => 1,
        (layers, _) => layers + 2,
    }
}

/// Radius of the circle of candidate pivots, in image sides about the centre: past the
/// endoscope's circular field of view (radius 0.5), where the instruments' ports are.
const PIVOT_RADIUS: f64 = 0.7;
/// Bounds on the pivot transform's scale |z|, so a tip that passes near a candidate cannot blow the
/// frame up or shrink it to a point.
const PIVOT_SCALE: (f64, f64) = (0.5, 2.0);

/// `count` candidate pivots in pixels of a w x h frame, evenly on the circle of `PIVOT_RADIUS`.
fn pivot_candidates(count: usize, w: usize, h: usize) -> Vec<(f64, f64)> {
    (0..count)
        .map(|k| {
            let angle = std::f64::consts::TAU * k as f64 / count as f64;
            (
                (0.5 + PIVOT_RADIUS * angle.cos()) * w as f64,
                (0.5 + PIVOT_RADIUS * angle.sin()) * h as f64,
            )
        })
        .collect()
}

/// The rotation and scaling about `pivot` that carries `from` onto `to` (pixel coordinates):
/// x' = c + z (x - c), z = (to - c) / (from - c) as complex numbers, |z| clamped to `PIVOT_SCALE`
/// (a `from` on the pivot itself moves nothing).
pub(super) struct PivotMap {
    pivot: (f64, f64),
    /// z.
    z: (f64, f64),
    /// 1 / z: the map back, from where a pixel lands to where it was.
    inv: (f64, f64),
}

impl PivotMap {
    pub(super) fn new(pivot: (f64, f64), from: (f64, f64), to: (f64, f64)) -> Self {
        let (ax, ay) = (from.0 - pivot.0, from.1 - pivot.1);
        let (bx, by) = (to.0 - pivot.0, to.1 - pivot.1);
        let norm = ax * ax + ay * ay;
        // z = b / a.
        let (mut zx, mut zy) = if norm > 1e-9 {
            ((bx * ax + by * ay) / norm, (by * ax - bx * ay) / norm)
        } else {
            (1.0, 0.0)
        };
        let scale = (zx * zx + zy * zy).sqrt();
        let clamped = scale.clamp(PIVOT_SCALE.0, PIVOT_SCALE.1);
        if scale > 0.0 {
            zx *= clamped / scale;
            zy *= clamped / scale;
        } else {
            (zx, zy) = (clamped, 0.0);
        }
        let z2 = zx * zx + zy * zy;
        Self {
            pivot,
            z: (zx, zy),
            inv: (zx / z2, -zy / z2),
        }
    }

    /// Where the pixel at `p` lands.
    pub(super) fn forward(&self, p: (f64, f64)) -> (f64, f64) {
        let (rx, ry) = (p.0 - self.pivot.0, p.1 - self.pivot.1);
        let (zx, zy) = self.z;
        (self.pivot.0 + rx * zx - ry * zy, self.pivot.1 + rx * zy + ry * zx)
    }

    /// Where the pixel that lands at `p` was.
    pub(super) fn back(&self, p: (f64, f64)) -> (f64, f64) {
        let (rx, ry) = (p.0 - self.pivot.0, p.1 - self.pivot.1);
        let (ix, iy) = self.inv;
        (self.pivot.0 + rx * ix - ry * iy, self.pivot.1 + rx * iy + ry * ix)
    }
}

/// `pixels` ([c, h, w], row-major) moved by the rotation and scaling about `pivot` that carries
/// `from` onto `to` (`PivotMap`): out(x') = img(c + (x' - c) / z); bilinear, border replicated. The
/// layer is data (the observed frame), so it needs no gradient.
pub(super) fn pivot_turn(
    pixels: &[f32],
    (c, h, w): (usize, usize, usize),
    pivot: (f64, f64),
    from: (f64, f64),
    to: (f64, f64),
) -> Vec<f32> {
    let map = PivotMap::new(pivot, from, to);
    let plane = h * w;
    let mut out = vec![0f32; c * plane];
    for y in 0..h {
        for x in 0..w {
            let (sx, sy) = map.back((x as f64, y as f64));
            let at = BilinearTap::new(sx, sy, w, h);
            for ch in 0..c {
                out[ch * plane + y * w + x] = at.sample(&pixels[ch * plane..(ch + 1) * plane]);
            }
        }
    }
    out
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

/// Where a bilinear sample at (x, y) of a w x h plane reads, the border replicated: the flat
/// indices of its four corners (top left, top right, bottom left, bottom right) and the sample's
/// floor (x0, y0), so its weights are x - x0 and y - y0 (`warp` and `pivot_turn`).
pub(super) struct BilinearTap {
    corners: [usize; 4],
    x: f64,
    y: f64,
    x0: f64,
    y0: f64,
}

impl BilinearTap {
    /// The bilinear sample of `img` (one plane) here.
    pub(super) fn sample(&self, img: &[f32]) -> f32 {
        let [tl, tr, bl, br] = self.corners;
        let (fx, fy) = ((self.x - self.x0) as f32, (self.y - self.y0) as f32);
        let top = img[tl] + fx * (img[tr] - img[tl]);
        let bottom = img[bl] + fx * (img[br] - img[bl]);
        top + fy * (bottom - top)
    }

    pub(super) fn new(x: f64, y: f64, w: usize, h: usize) -> Self {
        let (x0, y0) = (x.floor(), y.floor());
        let clamp = |v: f64, n: usize| (v.max(0.0) as usize).min(n - 1);
        let (xa, xb) = (clamp(x0, w), clamp(x0 + 1.0, w));
        let (ya, yb) = (clamp(y0, h), clamp(y0 + 1.0, h));
        Self {
            corners: [ya * w + xa, ya * w + xb, yb * w + xa, yb * w + xb],
            x,
            y,
            x0,
            y0,
        }
    }
}

/// `frames` [b, c, H, W] warped per pixel: out[i, j](y, x) = frames[i](y - f dy, x - f dx), bilinear,
/// with f = `fraction`[i, j, 0, y, x] ([b, s, 1, H, W]) and (dx, dy) = `shifts`[i s + j], the border
/// replicated. Differentiable with respect to `fraction` (through the bilinear weights), not
/// `frames` (the observed frame is data).
pub(crate) fn warp(frames: &Tensor, fraction: &Tensor, shifts: &[(f64, f64)]) -> Result<Tensor> {
    let (b, c, h, w) = frames.dims4()?;
    let (fb, s, one, fh, fw) = fraction.dims5()?;
    if (fb, one, fh, fw) != (b, 1, h, w) || shifts.len() != b * s {
        candle_core::bail!(
            "warp: fraction {:?} and {} shifts do not fit frames {:?}",
            fraction.dims(),
            shifts.len(),
            frames.dims()
        );
    }
    let img = frames
        .to_dtype(candle_core::DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let f = fraction
        .detach()
        .to_dtype(candle_core::DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let plane = h * w;
    // Per pixel: x - floor(sx) and y - floor(sy) (so the weight is that minus f d), and the four
    // corners' values.
    let (mut base_x, mut base_y) = (vec![0f32; b * s * plane], vec![0f32; b * s * plane]);
    let mut corners: [Vec<f32>; 4] = std::array::from_fn(|_| vec![0f32; b * s * c * plane]);
    for i in 0..b {
        for j in 0..s {
            let (dx, dy) = shifts[i * s + j];
            let frame = i * s + j;
            for y in 0..h {
                for x in 0..w {
                    let p = frame * plane + y * w + x;
                    let at = BilinearTap::new(x as f64 - f[p] as f64 * dx, y as f64 - f[p] as f64 * dy, w, h);
                    base_x[p] = (x as f64 - at.x0) as f32;
                    base_y[p] = (y as f64 - at.y0) as f32;
                    for ch in 0..c {
                        let src = (i * c + ch) * plane;
                        let dst = (frame * c + ch) * plane + y * w + x;
                        for (corner, &at) in corners.iter_mut().zip(&at.corners) {
                            corner[dst] = img[src + at];
                        }
                    }
                }
            }
        }
    }
    let dev = frames.device();
    let dims = (b, s, 1, h, w);
    let (dxs, dys): (Vec<f32>, Vec<f32>) = shifts.iter().map(|&(dx, dy)| (dx as f32, dy as f32)).unzip();
    let dxs = Tensor::from_vec(dxs, (b, s, 1, 1, 1), dev)?;
    let dys = Tensor::from_vec(dys, (b, s, 1, 1, 1), dev)?;
    let fraction = fraction.to_dtype(candle_core::DType::F32)?;
    // wx = sx - floor(sx) = (x - floor(sx)) - f dx, differentiable in f.
    let wx = (Tensor::from_vec(base_x, dims, dev)? - fraction.broadcast_mul(&dxs)?)?;
    let wy = (Tensor::from_vec(base_y, dims, dev)? - fraction.broadcast_mul(&dys)?)?;
    let [c00, c01, c10, c11] = corners.map(|v| Tensor::from_vec(v, (b, s, c, h, w), dev));
    let (c00, c01, c10, c11) = (c00?, c01?, c10?, c11?);
    // Bilinear: the rows' blends along x, then along y.
    let top = (&c00 + wx.broadcast_mul(&(&c01 - &c00)?)?)?;
    let bottom = (&c10 + wx.broadcast_mul(&(&c11 - &c10)?)?)?;
    (&top + wy.broadcast_mul(&(bottom - &top)?)?)?.to_dtype(frames.dtype())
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

    /// One future frame's composer inputs for `cfg`: random grids and decoded frame, the given last
    /// frame (random without one), the last tip and the forecast tip (normalised).
    struct OneStep {
        future: Tensor,
        last: Tensor,
        last_frame: Tensor,
        decoded: Tensor,
        last_tip: Tensor,
        tip: Tensor,
    }

    impl OneStep {
        fn new(cfg: &crate::model::ModelConfig, last_frame: Option<Tensor>, last_tip: [f32; 2], tip: [f32; 2]) -> Self {
            let dev = Device::Cpu;
            let (n, c2, side) = (
                cfg.encoder.tokens_per_grid(),
                2 * cfg.encoder.hidden_size,
                cfg.encoder.image_size,
            );
            Self {
                future: Tensor::randn(0f32, 1.0, (1, 1, n, c2), &dev).unwrap(),
                last: Tensor::randn(0f32, 1.0, (1, n, c2), &dev).unwrap(),
                last_frame: last_frame.unwrap_or_else(|| Tensor::rand(0f32, 1.0, (1, 3, side, side), &dev).unwrap()),
                decoded: Tensor::rand(0f32, 1.0, (1, 1, 3, side, side), &dev).unwrap(),
                last_tip: Tensor::new(&[last_tip], &dev).unwrap(),
                tip: Tensor::new(&[[tip]], &dev).unwrap(),
            }
        }

        /// The last frame turned about each of `pivots` candidates so that its last tip lands on
        /// the forecast one: the pivot layers as `compose_layers` draws them.
        fn turned(&self, pivots: usize) -> Vec<Tensor> {
            let frame = self.last_frame.get(0).unwrap();
            let (c, h, w) = frame.dims3().unwrap();
            let pixels = frame.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let last = self.last_tip.to_vec2::<f32>().unwrap()[0].clone();
            let tip = self.tip.to_vec3::<f32>().unwrap()[0][0].clone();
            let at = |p: &[f32]| (p[0] as f64 * w as f64, p[1] as f64 * h as f64);
            pivot_candidates(pivots, w, h)
                .into_iter()
                .map(|pivot| {
                    let turned = pivot_turn(&pixels, (c, h, w), pivot, at(&last), at(&tip));
                    Tensor::from_vec(turned, (c, h, w), &Device::Cpu).unwrap()
                })
                .collect()
        }

        fn frames(&self, first_step: usize) -> Frames<'_> {
            Frames {
                future: &self.future,
                last: &self.last,
                last_frame: &self.last_frame,
                decoded: &self.decoded,
                future_points: &self.tip,
                last_point: &self.last_tip,
                first_step,
            }
        }
    }

    #[test]
    fn untrained_motion_layers_keep_the_last_frame_and_move_its_layers_by_fractions_of_the_tip() {
        use crate::model::ModelConfig;
        let mut cfg = ModelConfig::tiny();
        let m = 4;
        cfg.decoder.composer.motion_layers = m;
        let vars = candle_nn::VarMap::new();
        let comp = seeded_composer(&cfg, &vars).unwrap();
        let side = cfg.encoder.image_size;
        let step = OneStep::new(&cfg, None, [0.5, 0.5], [0.6, 0.45]);
        let (last_frame, decoded) = (&step.last_frame, &step.decoded);
        let input = step.frames(3);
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

    #[test]
    fn a_layer_temperature_sharpens_the_blend_as_documented_and_bad_ones_are_refused() {
        use crate::model::ModelConfig;
        let mut cfg = ModelConfig::tiny();
        let m = 4;
        cfg.decoder.composer.motion_layers = m;
        let step = OneStep::new(&cfg, None, [0.5, 0.5], [0.6, 0.45]);
        let input = step.frames(3);
        let compose = |cfg: &ModelConfig| {
            let vars = candle_nn::VarMap::new();
            let out = seeded_composer(cfg, &vars).unwrap().forward(&input).unwrap();
            out.get(0).unwrap().get(0).unwrap()
        };
        let soft = compose(&cfg);
        cfg.decoder.composer.layer_temperature = 0.5;
        let sharp = compose(&cfg);
        // Near-zero logits plus the unmoved layer's offset ln(19 (M + 1)), halved in temperature:
        // the unmoved last frame takes a^2 / (a^2 + M + 1) with a = 19 (M + 1), each other layer
        // 1 / (a^2 + M + 1).
        let frame = step.last_frame.get(0).unwrap();
        let a2 = (19.0 * (m + 1) as f64).powi(2);
        let z = a2 + (m + 1) as f64;
        let side = cfg.encoder.image_size as f64;
        let mut want =
            ((&frame * (a2 / z)).unwrap() + (step.decoded.get(0).unwrap().get(0).unwrap() / z).unwrap()).unwrap();
        for k in 1..=m {
            let f = k as f64 / m as f64;
            let moved = translate(&frame, f * 0.1 * side, -f * 0.05 * side).unwrap();
            want = (want + (moved / z).unwrap()).unwrap();
        }
        let err = max_diff(&sharp, &want);
        assert!(err < 0.01, "a temperature of 0.5 is not the documented blend: {err}");
        // Sharper means nearer the most likely layer (here the unmoved frame) than the trained blend.
        assert!(max_diff(&sharp, &frame) < max_diff(&soft, &frame));
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            cfg.decoder.composer.layer_temperature = bad;
            let vars = candle_nn::VarMap::new();
            let err = seeded_composer(&cfg, &vars).expect_err("a bad layer temperature was accepted");
            assert!(err.to_string().contains("layer_temperature"), "{bad}: {err}");
        }
        // Without layers there is no softmax to sharpen.
        cfg.decoder.composer.motion_layers = 0;
        cfg.decoder.composer.layer_temperature = 0.5;
        let vars = candle_nn::VarMap::new();
        let err = seeded_composer(&cfg, &vars).expect_err("a layer temperature without layers was accepted");
        assert!(err.to_string().contains("layer_temperature"), "{err}");
    }

    #[test]
    fn warp_by_a_constant_fraction_is_the_translation_and_its_gradient_follows_the_fraction() {
        let dev = Device::Cpu;
        let (h, w) = (6, 7);
        let frames = Tensor::rand(0f32, 1.0, (2, 3, h, w), &dev).unwrap();
        let shifts = [(3.0, -2.0), (0.0, 0.0), (-1.5, 4.0), (10.0, 1.0)]; // [b = 2, s = 2]
        let f = 0.35f32;
        let fraction = Tensor::full(f, (2, 2, 1, h, w), &dev).unwrap();
        let out = warp(&frames, &fraction, &shifts).unwrap();
        assert_eq!(out.dims(), &[2, 2, 3, h, w]);
        for (k, &(dx, dy)) in shifts.iter().enumerate() {
            let (i, j) = (k / 2, k % 2);
            let want = translate(&frames.get(i).unwrap(), f as f64 * dx, f as f64 * dy).unwrap();
            let err = max_diff(&out.get(i).unwrap().get(j).unwrap(), &want);
            assert!(err < 1e-5, "shift {k}: warp is not the translation: {err}");
        }
        // d out / d f against a central difference, per pixel through a fixed projection.
        let var = candle_core::Var::from_tensor(&fraction).unwrap();
        let proj = Tensor::rand(0f32, 1.0, (2, 2, 3, h, w), &dev).unwrap();
        let loss = |t: &Tensor| (warp(&frames, t, &shifts).unwrap() * &proj).unwrap().sum_all().unwrap();
        let grads = loss(var.as_tensor()).backward().unwrap();
        let g = grads.get(var.as_tensor()).expect("no gradient for the fraction");
        let g = g.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        // A pixel's fraction moves that pixel's output only, so the difference is taken over its three
        // channels: a sum over the whole frame would bury it in f32 rounding (the frames are random).
        // The warp is bilinear in the fraction between integer crossings (none within eps here), so a
        // central difference is exact up to rounding.
        let eps = 1e-2f32;
        let base = fraction.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for at in [0usize, 17, 50, 101, 150] {
            let (i, j, y, x) = (at / (2 * h * w), (at / (h * w)) % 2, (at / w) % h, at % w);
            let bump = |by: f32| {
                let mut v = base.clone();
                v[at] += by;
                let t = Tensor::from_vec(v, (2, 2, 1, h, w), &dev).unwrap();
                let weighted = (warp(&frames, &t, &shifts).unwrap() * &proj).unwrap();
                let pixel = weighted
                    .get(i)
                    .unwrap()
                    .get(j)
                    .unwrap()
                    .narrow(1, y, 1)
                    .unwrap()
                    .narrow(2, x, 1)
                    .unwrap();
                pixel.sum_all().unwrap().to_scalar::<f32>().unwrap()
            };
            let numeric = (bump(eps) - bump(-eps)) / (2.0 * eps);
            assert!(
                (numeric - g[at]).abs() < 1e-3 * (1.0 + numeric.abs()),
                "pixel {at}: gradient {} against the difference {numeric}",
                g[at]
            );
        }
        // A fraction that does not fit the frames is refused.
        assert!(warp(&frames, &fraction.narrow(4, 0, 3).unwrap(), &shifts).is_err());
        assert!(warp(&frames, &fraction, &shifts[..3]).is_err());
    }

    #[test]
    fn untrained_warped_layers_keep_the_last_frame_moved_by_the_mean_fraction() {
        use crate::model::ModelConfig;
        let mut cfg = ModelConfig::tiny();
        let m = 4;
        cfg.decoder.composer.motion_layers = m;
        cfg.decoder.composer.warp_layers = true;
        let dev = Device::Cpu;
        let comp = seeded_composer(&cfg, &candle_nn::VarMap::new()).unwrap();
        let side = cfg.encoder.image_size;
        // A smooth frame (slopes of at most 0.25 a pixel), so the head's small per-pixel departures from
        // the mean fraction (hundredths of a pixel here) stay below the tolerance while moving by no
        // fraction at all (a third of a pixel off) does not.
        let wave: Vec<f32> = (0..3 * side * side)
            .map(|i| {
                let (c, y, x) = (i / (side * side), (i / side) % side, i % side);
                0.5 + 0.5 * (0.3 * x as f32 + 0.2 * y as f32 + c as f32).sin()
            })
            .collect();
        let last_frame = Tensor::from_vec(wave, (1, 3, side, side), &dev).unwrap();
        let step = OneStep::new(&cfg, Some(last_frame), [0.5, 0.5], [0.6, 0.45]);
        let (last_frame, decoded) = (&step.last_frame, &step.decoded);
        let input = step.frames(3);
        let out = comp.forward(&input).unwrap();
        // Near-zero logits: the decoded layer weighs 1 / (20 (M + 1)), and the moved layers' mean
        // fraction is (sum of k / M) / (20 (M + 1)) over their weight, the same at every pixel.
        let rest = 1.0 / (20.0 * (m + 1) as f64);
        let mean_fraction = (1..=m).map(|k| k as f64 / m as f64).sum::<f64>() * rest / (1.0 - rest);
        let moved = translate(
            &last_frame.get(0).unwrap(),
            mean_fraction * 0.1 * side as f64,
            -mean_fraction * 0.05 * side as f64,
        )
        .unwrap();
        let want =
            ((decoded.get(0).unwrap().get(0).unwrap() * rest).unwrap() + (moved * (1.0 - rest)).unwrap()).unwrap();
        let err = max_diff(&out.get(0).unwrap().get(0).unwrap(), &want);
        assert!(
            err < 0.01,
            "untrained warped layers are not the documented blend: {err}"
        );
        let unmoved = ((decoded.get(0).unwrap().get(0).unwrap() * rest).unwrap()
            + (last_frame.get(0).unwrap() * (1.0 - rest)).unwrap())
        .unwrap();
        // The warp moves by a third of a pixel here, about 0.05 on this wave; the blend above is within
        // 0.003 of the moved frame.
        let off = max_diff(&out.get(0).unwrap().get(0).unwrap(), &unmoved);
        assert!(off > 0.03, "the warp did not move: {off}");
        // A warp without layers to weigh, or with the hard choice, is refused by name.
        for (layers, hard) in [(0, false), (m, true)] {
            cfg.decoder.composer.motion_layers = layers;
            cfg.decoder.composer.hard_layers = hard;
            let err = seeded_composer(&cfg, &candle_nn::VarMap::new()).expect_err("a refused warp was built");
            assert!(err.to_string().contains("warp_layers"), "{err}");
        }
    }

    #[test]
    fn a_pivot_turn_carries_the_tip_onto_the_forecast_and_keeps_the_pivot_fixed() {
        let (c, h, w) = (2, 40, 48);
        // A smooth frame, so bilinear samples are close to the function's values.
        let value = |ch: usize, x: f64, y: f64| (0.5 + 0.4 * (0.21 * x - 0.13 * y + ch as f64).sin()) as f32;
        let pixels: Vec<f32> = (0..c * h * w)
            .map(|i| value(i / (h * w), (i % w) as f64, ((i / w) % h) as f64))
            .collect();
        // Unmoved tip: the identity, for any pivot.
        let same = pivot_turn(&pixels, (c, h, w), (-10.0, 60.0), (20.0, 15.0), (20.0, 15.0));
        assert!(same.iter().zip(&pixels).all(|(a, b)| (a - b).abs() < 1e-5));
        // A turn of 30 degrees about (24, 60) (below the frame), the tip at (24, 20): what lay at
        // the tip now lies at the turned tip, and a point halfway down the shaft has turned with it.
        let pivot = (24.0, 60.0);
        let from = (24.0, 20.0);
        let (sin, cos) = 30f64.to_radians().sin_cos();
        let turn = |(x, y): (f64, f64)| {
            let (rx, ry) = (x - pivot.0, y - pivot.1);
            (pivot.0 + rx * cos - ry * sin, pivot.1 + rx * sin + ry * cos)
        };
        let to = turn(from);
        let out = pivot_turn(&pixels, (c, h, w), pivot, from, to);
        let mid = (24.0, 34.0);
        for point in [from, mid] {
            let (x, y) = turn(point);
            let (px, py) = (x.round() as usize, y.round() as usize);
            for ch in 0..c {
                // The output pixel at the turned point's nearest grid position shows what lay at its
                // preimage (a grid position within half a pixel of the point).
                let back = {
                    let (rx, ry) = (px as f64 - pivot.0, py as f64 - pivot.1);
                    (pivot.0 + rx * cos + ry * sin, pivot.1 - rx * sin + ry * cos)
                };
                let got = out[ch * h * w + py * w + px];
                let want = value(ch, back.0, back.1);
                assert!(
                    (got - want).abs() < 0.03,
                    "{point:?} channel {ch}: {got} against {want}"
                );
            }
        }
        // A scaling past the bounds is clamped: a tip moved ten times as far from the pivot moves
        // as if twice as far.
        let far = pivot_turn(&pixels, (c, h, w), pivot, from, (24.0, 60.0 - 400.0));
        let twice = pivot_turn(&pixels, (c, h, w), pivot, from, (24.0, 60.0 - 80.0));
        assert!(far.iter().zip(&twice).all(|(a, b)| (a - b).abs() < 1e-5));
        // The candidates lie on the circle of radius 0.7 sides, the first to the right of centre.
        let pivots = pivot_candidates(4, 100, 100);
        assert_eq!(pivots.len(), 4);
        assert!((pivots[0].0 - 120.0).abs() < 1e-9 && (pivots[0].1 - 50.0).abs() < 1e-9);
        assert!((pivots[1].0 - 50.0).abs() < 1e-9 && (pivots[1].1 - 120.0).abs() < 1e-9);
    }

    #[test]
    fn untrained_pivot_layers_keep_the_last_frame_and_blend_in_the_turned_frames() {
        use crate::model::ModelConfig;
        let mut cfg = ModelConfig::tiny();
        let p = 3;
        cfg.decoder.composer.pivot_layers = p;
        let comp = seeded_composer(&cfg, &candle_nn::VarMap::new()).unwrap();
        let step = OneStep::new(&cfg, None, [0.5, 0.4], [0.58, 0.45]);
        let (last_frame, decoded) = (&step.last_frame, &step.decoded);
        let input = step.frames(0);
        let out = comp.forward(&input).unwrap();
        // 0.95 of the unmoved frame and 1 / (20 (P + 1)) of the decoded frame and of each turned one.
        let rest = 1.0 / (20.0 * (p + 1) as f64);
        let frame = last_frame.get(0).unwrap();
        let mut want = ((&frame * 0.95).unwrap() + (decoded.get(0).unwrap().get(0).unwrap() * rest).unwrap()).unwrap();
        for turned in step.turned(p) {
            want = (want + (turned * rest).unwrap()).unwrap();
        }
        let err = max_diff(&out.get(0).unwrap().get(0).unwrap(), &want);
        assert!(err < 0.01, "untrained pivot layers are not the documented blend: {err}");
        // They cannot be warped (the warp weighs translation fractions).
        cfg.decoder.composer.motion_layers = 2;
        cfg.decoder.composer.warp_layers = true;
        let err = seeded_composer(&cfg, &candle_nn::VarMap::new()).expect_err("a warp of pivot layers was built");
        assert!(err.to_string().contains("pivot_layers"), "{err}");
    }

    #[test]
    fn single_pivot_gives_each_frames_pivot_weight_to_its_most_weighted_candidate() {
        // One clip, two frames, of 1 x 2 pixels; layers [decoded, unmoved, pivot 0, 1, 2].
        let w: Vec<f32> = vec![
            // frame 0: pivot 1 has the most weight over the frame (0.5 against 0.3 and 0.3)
            0.1, 0.2, 0.3, 0.3, 0.3, 0.0, 0.1, 0.4, 0.2, 0.1, //
            // frame 1: pivot 2 (0.8 against 0.2 and 0.2)
            0.2, 0.2, 0.2, 0.2, 0.1, 0.1, 0.1, 0.1, 0.4, 0.4,
        ];
        let weights = Tensor::from_vec(w, (1, 2, 5, 1, 1, 2), &Device::Cpu).unwrap();
        let out = single_pivot(&weights, 2).unwrap();
        let got: Vec<f32> = out.flatten_all().unwrap().to_vec1().unwrap();
        let want = [
            0.1, 0.2, 0.3, 0.3, 0.0, 0.0, 0.6, 0.5, 0.0, 0.0, //
            0.2, 0.2, 0.2, 0.2, 0.0, 0.0, 0.0, 0.0, 0.6, 0.6,
        ];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-6, "{got:?}");
        }
        // Every pixel's weights still sum to one.
        let sums: Vec<f32> = out.sum(2).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert!(sums.iter().all(|s| (s - 1.0).abs() < 1e-6), "{sums:?}");
        // A composer without pivot layers has nothing to choose from.
        let mut cfg = crate::model::ModelConfig::tiny();
        cfg.decoder.composer.motion_layers = 2;
        cfg.decoder.composer.single_pivot = true;
        let err = seeded_composer(&cfg, &candle_nn::VarMap::new()).expect_err("single_pivot without pivots");
        assert!(err.to_string().contains("single_pivot"), "{err}");
    }

    #[test]
    fn pivot_opacity_raises_the_chosen_pivot_and_shares_the_rest_in_proportion() {
        // One frame of four pixels; layers [decoded, unmoved, pivot 0, pivot 1] after single_pivot.
        let w: Vec<f32> = vec![
            0.3, 0.1, 0.0, 0.0, // decoded
            0.3, 0.5, 0.2, 0.0, // unmoved
            0.0, 0.0, 0.0, 0.0, // pivot 0 (not chosen)
            0.4, 0.4, 0.8, 1.0, // pivot 1
        ];
        let weights = Tensor::from_vec(w, (1, 1, 4, 1, 1, 4), &Device::Cpu).unwrap();
        let out = raise_pivot_opacity(&weights, 2, 0.5).unwrap();
        let got: Vec<f32> = out.flatten_all().unwrap().to_vec1().unwrap();
        // P = 0.4 -> 0.8, the rest (0.6) -> 0.2 in proportion; P >= 0.5 -> 1 and the rest 0.
        let want = [
            0.1,
            0.2 / 6.0,
            0.0,
            0.0, //
            0.1,
            1.0 / 6.0,
            0.0,
            0.0, //
            0.0,
            0.0,
            0.0,
            0.0, //
            0.8,
            0.8,
            1.0,
            1.0,
        ];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-6, "{got:?}");
        }
        let sums: Vec<f32> = out.sum(2).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert!(sums.iter().all(|s| (s - 1.0).abs() < 1e-6), "{sums:?}");
        // An opacity of 1 changes nothing.
        let same = raise_pivot_opacity(&weights, 2, 1.0).unwrap();
        assert!(max_diff(&same, &weights) < 1e-7);
        // Refused outside (0, 1] and without single_pivot, by name.
        let mut cfg = crate::model::ModelConfig::tiny();
        cfg.decoder.composer.pivot_layers = 2;
        for (bad, single) in [(0.0, true), (1.5, true), (f64::NAN, true), (0.5, false)] {
            cfg.decoder.composer.single_pivot = single;
            cfg.decoder.composer.pivot_opacity = bad;
            let err = seeded_composer(&cfg, &candle_nn::VarMap::new()).expect_err("a bad pivot_opacity was accepted");
            assert!(err.to_string().contains("pivot_opacity"), "{bad}: {err}");
        }
        // With single_pivot it composes, and moves the frame away from the trained blend.
        cfg.decoder.composer.single_pivot = true;
        let step = OneStep::new(&cfg, None, [0.5, 0.4], [0.58, 0.45]);
        let compose = |cfg: &crate::model::ModelConfig| {
            seeded_composer(cfg, &candle_nn::VarMap::new())
                .unwrap()
                .forward(&step.frames(0))
                .unwrap()
        };
        cfg.decoder.composer.pivot_opacity = 1.0;
        let trained = compose(&cfg);
        cfg.decoder.composer.pivot_opacity = 0.05;
        assert!(
            max_diff(&compose(&cfg), &trained) > 1e-3,
            "pivot_opacity changed nothing"
        );
    }

    #[test]
    fn past_motion_layers_until_a_frame_is_the_blend_without_the_motion_layers() {
        use crate::model::ModelConfig;
        let mut cfg = ModelConfig::tiny();
        let (m, p) = (2, 2);
        cfg.decoder.composer.motion_layers = m;
        cfg.decoder.composer.pivot_layers = p;
        let step = OneStep::new(&cfg, None, [0.5, 0.4], [0.58, 0.45]);
        let compose = |cfg: &ModelConfig, first_step: usize| {
            let comp = seeded_composer(cfg, &candle_nn::VarMap::new()).unwrap();
            comp.forward(&step.frames(first_step))
                .unwrap()
                .get(0)
                .unwrap()
                .get(0)
                .unwrap()
        };
        let (every_step_3, every_step_4) = (compose(&cfg, 2), compose(&cfg, 3));
        cfg.decoder.composer.motion_layers_until = 3;
        // Up to the step named, nothing changes, bit for bit.
        assert_eq!(max_diff(&compose(&cfg, 2), &every_step_3), 0.0);
        // After it, near-zero logits: the unmoved frame takes a / (a + P + 1) with a = 19 (M + P + 1)
        // (its offset is the full composer's), the decoded frame and each turned one 1 / (a + P + 1).
        let handed_over = compose(&cfg, 3);
        let frame = step.last_frame.get(0).unwrap();
        let a = 19.0 * (m + p + 1) as f64;
        let z = a + (p + 1) as f64;
        let mut want =
            ((&frame * (a / z)).unwrap() + (step.decoded.get(0).unwrap().get(0).unwrap() / z).unwrap()).unwrap();
        for turned in step.turned(p) {
            want = (want + (turned / z).unwrap()).unwrap();
        }
        let err = max_diff(&handed_over, &want);
        assert!(err < 0.01, "a handed-over step is not the documented blend: {err}");
        assert!(
            max_diff(&handed_over, &every_step_4) > 0.0,
            "the option changed nothing at step 4"
        );
        // It hands over to pivot layers, so it needs both kinds, and no warp.
        for (motion, pivots) in [(0, 2), (2, 0)] {
            cfg.decoder.composer.motion_layers = motion;
            cfg.decoder.composer.pivot_layers = pivots;
            let err = seeded_composer(&cfg, &candle_nn::VarMap::new()).expect_err("a hand-over without both kinds");
            assert!(err.to_string().contains("motion_layers_until"), "{err}");
        }
    }
}

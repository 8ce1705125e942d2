//! The SurgMotion / V-JEPA 2 ViT encoder.
//!
//! Keys follow the original checkpoint layout (`patch_embed.proj`, `blocks.{i}.attn.qkv`, `norm`, ...);
//! `weights::canonical_encoder_key` maps the Hugging Face layout onto it.

use candle_core::{Device, Result, Tensor};
use candle_nn::{Module, VarBuilder};

use super::config::{CausalRule, EncoderConfig};
use super::layers::{Block, LayerNorm, RopeTables};

/// Mid-layer and final-layer token grids, both through the final LayerNorm.
#[derive(Debug, Clone)]
pub struct EncoderOutput {
    /// [batch, tokens, hidden]
    pub mid: Tensor,
    /// [batch, tokens, hidden]
    pub last: Tensor,
}

/// The frozen SurgMotion / V-JEPA 2 ViT: one clip in, the mid-layer and final token grids out.
#[derive(Debug, Clone)]
pub struct Encoder {
    /// The Conv3d kernel flattened to [hidden, channels * tubelet * patch * patch].
    patch_weight: Tensor,
    patch_bias: Tensor,
    blocks: Vec<Block>,
    norm: LayerNorm,
    cfg: EncoderConfig,
}

impl Encoder {
    /// The device the encoder's weights live on.
    pub(crate) fn device(&self) -> &candle_core::Device {
        self.patch_weight.device()
    }

    /// The dtype the matmul weights are held in (the patch projection's, like every linear layer's).
    pub(crate) fn matmul_dtype(&self) -> candle_core::DType {
        self.patch_weight.dtype()
    }

    /// Builds the encoder from the variables under `vb`.
    pub fn new(cfg: &EncoderConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.hidden_size;
        let pe = vb.pp("patch_embed").pp("proj");
        let w = pe.get_with_hints(
            (d, cfg.in_channels, cfg.tubelet_size, cfg.patch_size, cfg.patch_size),
            "weight",
            candle_nn::Init::Randn {
                mean: 0.0,
                stdev: super::layers::INIT_STD,
            },
        )?;
        let patch_weight = w.reshape((d, cfg.patch_dim()))?;
        let patch_bias = pe.get_with_hints_dtype(d, "bias", candle_nn::Init::Const(0.0), candle_core::DType::F32)?;
        let blocks = (0..cfg.num_layers)
            .map(|i| {
                Block::new(
                    d,
                    cfg.num_heads,
                    cfg.mlp_hidden_size,
                    cfg.qkv_bias,
                    cfg.layer_norm_eps,
                    vb.pp("blocks").pp(i),
                )
            })
            .collect::<Result<Vec<_>>>()?;
        let norm = LayerNorm::new(d, cfg.layer_norm_eps, vb.pp("norm"))?;
        Ok(Self {
            patch_weight,
            patch_bias,
            blocks,
            norm,
            cfg: cfg.clone(),
        })
    }

    pub(crate) fn config(&self) -> &EncoderConfig {
        &self.cfg
    }

    /// The tubelet Conv3d (kernel = stride) as one matmul: cut the clip into
    /// (channels, tubelet, patch, patch) cubes ordered time, row, column, then project.
    /// video: [batch, channels, frames, height, width], already normalised.
    pub(crate) fn patch_embed(&self, video: &Tensor) -> Result<Tensor> {
        let (b, c, t, h, w) = video.dims5()?;
        let (kt, p) = (self.cfg.tubelet_size, self.cfg.patch_size);
        if t % kt != 0 || h % p != 0 || w % p != 0 {
            candle_core::bail!("video of {t} frames x {h} x {w} does not tile into {kt} x {p} x {p} tubelets");
        }
        let (nt, nh, nw) = (t / kt, h / p, w / p);
        let cubes = video
            .reshape(vec![b, c, nt, kt, nh, p, nw, p])?
            .permute(vec![0, 2, 4, 6, 1, 3, 5, 7])?
            .contiguous()?
            .reshape((b * nt * nh * nw, c * kt * p * p))?;
        super::layers::reduced_precision_matmul(&cubes, &self.patch_weight.t()?)?
            .broadcast_add(&self.patch_bias)?
            .reshape((b, nt * nh * nw, self.cfg.hidden_size))
    }

    /// video: [batch, channels, frames, height, width], normalised with the config's mean and std.
    pub fn forward(&self, video: &Tensor) -> Result<EncoderOutput> {
        let (_, _, t, h, w) = video.dims5()?;
        let (nt, nh, nw) = (
            t / self.cfg.tubelet_size,
            h / self.cfg.patch_size,
            w / self.cfg.patch_size,
        );
        let rope = rope_3d_tables(self.cfg.head_dim(), (nt, nh, nw), self.cfg.rope_theta, video.device())?;
        let mut x = self.patch_embed(video)?;
        let mut mid = None;
        for (i, block) in self.blocks.iter().enumerate() {
            x = block.forward(&x, Some(&rope))?;
            if i == self.cfg.mid_layer {
                mid = Some(self.norm.forward(&x)?);
            }
        }
        let last = self.norm.forward(&x)?;
        let mid = match mid {
            Some(m) => m,
            None => candle_core::bail!(
                "mid_layer {} is beyond the {} blocks",
                self.cfg.mid_layer,
                self.blocks.len()
            ),
        };
        Ok(EncoderOutput { mid, last })
    }

    /// Encodes each history step causally into one token grid per step.
    ///
    /// The rule (config `causal_rule`): with `previous_and_current`, the grid of step t is the
    /// encoding of the two-frame clip (frame t-1, frame t), and step 1 uses (frame 1, frame 1). With a
    /// tubelet of 2 that clip is exactly one temporal token position, so each grid depends only on
    /// frames up to its own step. Future steps are never encoded.
    ///
    /// frames: [batch, steps, channels, height, width] in RGB [0, 1].
    /// Returns (mid, last), each [batch, steps, tokens, hidden].
    pub fn encode_steps(&self, frames: &Tensor, rule: CausalRule) -> Result<(Tensor, Tensor)> {
        let (b, k, _, _, _) = frames.dims5()?;
        let all: Vec<usize> = (0..b * k).collect();
        let out = self.forward(&self.step_clips(frames, rule, &all)?)?;
        let n = out.last.dim(1)?;
        let d = self.cfg.hidden_size;
        Ok((out.mid.reshape((b, k, n, d))?, out.last.reshape((b, k, n, d))?))
    }

    /// The normalised clips of the given steps (flat index batch * steps + step), [steps, channels,
    /// tubelet, height, width], ready for `forward`. frames: [batch, steps, channels, height, width]
    /// in RGB [0, 1].
    pub(crate) fn step_clips(&self, frames: &Tensor, rule: CausalRule, steps: &[usize]) -> Result<Tensor> {
        causal_step_clips(&self.normalize(frames)?, rule, self.cfg.tubelet_size, steps)
    }

    /// RGB in [0, 1] -> (x - mean) / std, on the channel dim (dim 2 of [batch, steps, c, h, w]).
    pub(crate) fn normalize(&self, frames: &Tensor) -> Result<Tensor> {
        let dev = frames.device();
        let mean = Tensor::new(&self.cfg.image_mean, dev)?.reshape((1, 1, 3, 1, 1))?;
        let std = Tensor::new(&self.cfg.image_std, dev)?.reshape((1, 1, 3, 1, 1))?;
        frames.broadcast_sub(&mean)?.broadcast_div(&std)
    }
}

/// The clips of the given steps of `frames` [b, k, c, h, w], each step named by its flat index
/// batch * k + t: [steps, c, tubelet, h, w], clip t holding the frames `rule.clip_frames(t)`.
pub(crate) fn causal_step_clips(frames: &Tensor, rule: CausalRule, tubelet: usize, steps: &[usize]) -> Result<Tensor> {
    let (b, k, c, h, w) = frames.dims5()?;
    if let Some(bad) = steps.iter().find(|&&s| s >= b * k) {
        candle_core::bail!("step {bad} is beyond {b} x {k} history steps");
    }
    let flat = frames.reshape((b * k, c, h, w))?;
    let parts = (0..rule.clip_frames(0, tubelet).len())
        .map(|slot| {
            let idx: Vec<u32> = steps
                .iter()
                .map(|&s| ((s / k) * k + rule.clip_frames(s % k, tubelet)[slot]) as u32)
                .collect();
            flat.index_select(&Tensor::new(idx.as_slice(), frames.device())?, 0)
        })
        .collect::<Result<Vec<_>>>()?;
    Tensor::stack(&parts, 2)
}

/// The V-JEPA 2 3D RoPE tables for a (time, rows, columns) token grid, tokens ordered t, row, col.
///
/// Each head dim is split into three sections of `2 * ((head_dim / 3) / 2)` dims (time, row, column);
/// the remaining dims are not rotated. Within a section of s dims the frequencies are
/// omega_i = theta^(-i / (s/2)), i = 0..s/2, and the angle is position * omega_i.
///
/// The quirk the pretrained weights expect: the rotation pairs neighbouring dims (x0, x1) -> (-x1, x0),
/// but the tables are tiled [f0..f(s/2-1), f0..f(s/2-1)] across the section rather than interleaved,
/// so the two dims of a pair generally use different frequencies.
pub fn rope_3d_tables(head_dim: usize, grid: (usize, usize, usize), theta: f64, device: &Device) -> Result<RopeTables> {
    let (nt, nh, nw) = grid;
    let section = 2 * ((head_dim / 3) / 2);
    let half = section / 2;
    let n = nt * nh * nw;
    let mut cos = vec![1f32; n * head_dim];
    let mut sin = vec![0f32; n * head_dim];
    for t in 0..nt {
        for r in 0..nh {
            for c in 0..nw {
                let token = (t * nh + r) * nw + c;
                for (s, pos) in [t, r, c].into_iter().enumerate() {
                    for j in 0..section {
                        let i = j % half;
                        let omega = theta.powf(-(i as f64) / half as f64);
                        let angle = pos as f64 * omega;
                        let idx = token * head_dim + s * section + j;
                        cos[idx] = angle.cos() as f32;
                        sin[idx] = angle.sin() as f32;
                    }
                }
            }
        }
    }
    Ok(RopeTables {
        cos: Tensor::from_vec(cos, (n, head_dim), device)?,
        sin: Tensor::from_vec(sin, (n, head_dim), device)?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Values worked out by hand for head_dim 6: one dim per section pair... sections of
    /// 2 * ((6 / 3) / 2) = 2 dims, one frequency (omega_0 = 1), so the tiling is invisible and each
    /// section is a plain rotation by its position.
    #[test]
    fn rope_small_head_by_hand() {
        let dev = Device::Cpu;
        let tables = rope_3d_tables(6, (2, 2, 3), 10_000.0, &dev).unwrap();
        // token (t=1, r=1, c=2) is index (1*2+1)*3+2 = 11
        let cos: Vec<f32> = tables.cos.get(11).unwrap().to_vec1().unwrap();
        let sin: Vec<f32> = tables.sin.get(11).unwrap().to_vec1().unwrap();
        let expect_cos = [1f32.cos(), 1f32.cos(), 1f32.cos(), 1f32.cos(), 2f32.cos(), 2f32.cos()];
        let expect_sin = [1f32.sin(), 1f32.sin(), 1f32.sin(), 1f32.sin(), 2f32.sin(), 2f32.sin()];
        for j in 0..6 {
            assert!((cos[j] - expect_cos[j]).abs() < 1e-6, "cos[{j}]");
            assert!((sin[j] - expect_sin[j]).abs() < 1e-6, "sin[{j}]");
        }
        // Rotating x = e0 + 2 e1 (the time pair) by angle 1: (cos1 - 2 sin1, 2 cos1 + sin1).
        let x = Tensor::new(&[1f32, 2., 0., 0., 0., 0.], &dev)
            .unwrap()
            .reshape((1, 1, 1, 6))
            .unwrap();
        let one = RopeTables {
            cos: tables.cos.narrow(0, 11, 1).unwrap(),
            sin: tables.sin.narrow(0, 11, 1).unwrap(),
        };
        let y: Vec<f32> = one.apply(&x).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let (c, s) = (1f32.cos(), 1f32.sin());
        assert!((y[0] - (c - 2. * s)).abs() < 1e-6);
        assert!((y[1] - (2. * c + s)).abs() < 1e-6);
    }

    /// head_dim 64 (ViT-L): sections of 20 dims with 10 frequencies tiled twice, 4 dims unrotated.
    #[test]
    fn rope_vitl_layout_tiles_frequencies() {
        let dev = Device::Cpu;
        let tables = rope_3d_tables(64, (1, 1, 4), 10_000.0, &dev).unwrap();
        let sin: Vec<f32> = tables.sin.get(3).unwrap().to_vec1().unwrap(); // token (0, 0, 3)
        let cos: Vec<f32> = tables.cos.get(3).unwrap().to_vec1().unwrap();
        // time and row sections sit at position 0: no rotation.
        for j in 0..40 {
            assert_eq!(sin[j], 0.0);
            assert_eq!(cos[j], 1.0);
        }
        // column section: dim 40 + j uses omega_{j mod 10} = 10000^(-(j mod 10)/10), angle 3 * omega.
        for j in 0..20 {
            let omega = 10_000f64.powf(-((j % 10) as f64) / 10.0);
            assert!(
                (sin[40 + j] as f64 - (3.0 * omega).sin()).abs() < 1e-6,
                "dim {}",
                40 + j
            );
        }
        assert!((sin[40] - sin[50]).abs() < 1e-7, "tiled, not interleaved");
        assert!(
            (sin[40] - sin[41]).abs() > 1e-3,
            "a pair's two dims use different frequencies"
        );
        for j in 60..64 {
            assert_eq!((sin[j], cos[j]), (0.0, 1.0), "dim {j} is not rotated");
        }
    }

    #[test]
    fn causal_clips_pair_previous_and_current_frame() {
        let dev = Device::Cpu;
        // frames [1, 3, 1, 1, 1] holding their own index
        let f = Tensor::new(&[0f32, 1., 2.], &dev)
            .unwrap()
            .reshape((1, 3, 1, 1, 1))
            .unwrap();
        let clips = causal_step_clips(&f, CausalRule::PreviousAndCurrent, 2, &[0, 1, 2]).unwrap();
        let v: Vec<f32> = clips.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(v, vec![0., 0., 0., 1., 1., 2.]);
        let some = causal_step_clips(&f, CausalRule::PreviousAndCurrent, 2, &[2]).unwrap();
        assert_eq!(some.flatten_all().unwrap().to_vec1::<f32>().unwrap(), vec![1., 2.]);
        assert!(causal_step_clips(&f, CausalRule::PreviousAndCurrent, 2, &[3]).is_err());
    }
}

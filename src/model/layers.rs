//! Transformer building blocks shared by the encoder, predictor and decoder.
//!
//! candle's fused LayerNorm and softmax build no backward graph (docs/TRAINING.md, "candle facts"):
//! parameters before them silently get no gradient. Each op here therefore takes the fused kernel only
//! when nothing in its inputs is tracked for autograd, and the differentiable formulation otherwise.
//! Inference stays fast and training stays correct without a mode flag.

use candle_core::{DType, Module, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};

use super::kernels;

/// Standard deviation of weight initialisation for trainable layers (ViT convention).
pub(crate) const INIT_STD: f64 = 0.02;

pub(crate) fn tracked(ts: &[&Tensor]) -> bool {
    ts.iter().any(|t| t.track_op())
}

/// Whether tracked tensors take the differentiable kernels (`kernels::autograd`).
pub(crate) fn autograd_kernels(ts: &[&Tensor]) -> bool {
    kernels::enabled(kernels::Kernel::Backward) && ts.iter().all(|t| kernels::autograd::applies(t))
}

pub(crate) fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if tracked(&[x]) {
        candle_nn::ops::softmax(x, D::Minus1)
    } else {
        candle_nn::ops::softmax_last_dim(x)
    }
}

#[derive(Debug, Clone)]
pub(crate) struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    pub(crate) fn new(size: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        // Norms stay f32 whatever the matmul precision (docs/PERFORMANCE.md, "bf16").
        let weight = vb.get_with_hints_dtype(size, "weight", Init::Const(1.0), DType::F32)?;
        let bias = vb.get_with_hints_dtype(size, "bias", Init::Const(0.0), DType::F32)?;
        Ok(Self { weight, bias, eps })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let args = [x, &self.weight, &self.bias];
        if tracked(&args) && autograd_kernels(&args) {
            kernels::autograd::layer_norm(x, &self.weight, &self.bias, self.eps as f32)
        } else if tracked(&args) {
            candle_nn::ops::layer_norm_slow(x, &self.weight, &self.bias, self.eps as f32)
        } else if kernels::enabled(kernels::Kernel::LayerNorm)
            && kernels::applies(x)
            && kernels::applies(&self.weight)
            && kernels::applies(&self.bias)
        {
            kernels::layer_norm(&x.contiguous()?, &self.weight, &self.bias, self.eps as f32)
        } else {
            candle_nn::ops::layer_norm(&x.contiguous()?, &self.weight, &self.bias, self.eps as f32)
        }
    }
}

/// A linear layer; weights are [out, in] like PyTorch's, so checkpoints load unchanged.
///
/// The weight comes in the VarBuilder's dtype, the matmul precision: f32, or bf16 for the reduced
/// precision inference path, where the input is rounded to bf16 for the product and the result comes
/// back as f32 (the bias, the activations and the residual stream stay f32).
#[derive(Debug, Clone)]
pub(crate) struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
    /// A bf16 weight packed for the AVX-512 BF16 kernel, when that is the bf16 path here
    /// (`kernels::bf16::path`) and the weight is frozen on the CPU.
    packed_bf16: Option<std::sync::Arc<kernels::bf16::PackedBf16>>,
}

impl Linear {
    pub(crate) fn new(in_dim: usize, out_dim: usize, bias: bool, vb: VarBuilder) -> Result<Self> {
        Self::with_std(in_dim, out_dim, bias, INIT_STD, vb)
    }

    /// `std` only matters when the weights are freshly initialised (training from scratch).
    pub(crate) fn with_std(in_dim: usize, out_dim: usize, bias: bool, std: f64, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints((out_dim, in_dim), "weight", Init::Randn { mean: 0.0, stdev: std })?;
        let bias = if bias {
            Some(vb.get_with_hints_dtype(out_dim, "bias", Init::Const(0.0), DType::F32)?)
        } else {
            None
        };
        Self::from_tensors(weight, bias)
    }

    /// Frozen (untracked) f32 CPU weights are stored transposed, [in, out] row-major, and kept as
    /// the [out, in] view of that: the GEMM then reads them without repacking them on every call,
    /// which is most of the cost of the small products (docs/PERFORMANCE.md). Trainable weights stay
    /// as they are.
    pub(crate) fn from_tensors(weight: Tensor, bias: Option<Tensor>) -> Result<Self> {
        // Not for views: the shape probe of `weights::expected_shapes` hands out broadcast zeros.
        let relayout = weight.rank() == 2 && weight.is_contiguous() && kernels::applies(&weight);
        let weight = if relayout && kernels::enabled(kernels::Kernel::WeightLayout) {
            kernels::transpose_2d(&weight)?.t()?
        } else {
            weight
        };
        let packed_bf16 = match weight.dtype() == DType::BF16
            && weight.rank() == 2
            && weight.device().is_cpu()
            && !weight.track_op()
            && weight.is_contiguous()
            && kernels::bf16::path() == kernels::bf16::Bf16Path::Avx512Bf16
        {
            true => Some(std::sync::Arc::new(kernels::bf16::PackedBf16::new(&weight)?)),
            false => None,
        };
        Ok(Self {
            weight,
            bias,
            packed_bf16,
        })
    }
}

impl Linear {
    /// gelu_erf(x W^T + b), the GELU fused into the GEMM's output at inference.
    fn forward_gelu(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_with(x, true, None)
    }

    /// x W^T + b + residual (residual shaped like the output), in one fused GEMM at inference.
    pub(crate) fn forward_residual(&self, x: &Tensor, residual: Option<&Tensor>) -> Result<Tensor> {
        self.forward_with(x, false, residual)
    }

    fn forward_with(&self, x: &Tensor, gelu: bool, residual: Option<&Tensor>) -> Result<Tensor> {
        let mut args = vec![x, &self.weight];
        args.extend(self.bias.as_ref());
        args.extend(residual);
        if tracked(&args) && autograd_kernels(&args) {
            // Training: the differentiable kernels take x as it is shaped, so no reshape nodes.
            let out = match gelu {
                true => kernels::autograd::linear_gelu(x, &self.weight, self.bias.as_ref())?,
                false => kernels::autograd::linear(x, &self.weight, self.bias.as_ref())?,
            };
            return match residual {
                Some(r) => out.add(r),
                None => Ok(out),
            };
        }
        // Flatten leading dims so the product is one large GEMM rather than a batched one.
        let dims = x.dims();
        let in_dim = dims[dims.len() - 1];
        let rows = x.elem_count() / in_dim;
        let out_dim = self.weight.dim(0)?;
        let mut out_dims = dims.to_vec();
        *out_dims.last_mut().unwrap() = out_dim;
        let flat = x.reshape((rows, in_dim))?;
        let bias = self.bias.as_ref();
        let residual = residual.map(|r| r.reshape((rows, out_dim))).transpose()?;
        let fused = kernels::enabled(kernels::Kernel::Linear)
            && kernels::applies(&flat)
            && kernels::applies(&self.weight)
            && bias.is_none_or(kernels::applies)
            && residual.as_ref().is_none_or(kernels::applies);
        let out = match (fused, gelu) {
            (true, true) => kernels::linear_gelu(&flat, &self.weight, bias)?,
            (true, false) => kernels::linear(&flat, &self.weight, bias, residual.as_ref())?,
            (false, _) if self.bf16_kernel_applies(&flat, bias, residual.as_ref()) => {
                let packed = self.packed_bf16.as_ref().expect("checked by bf16_kernel_applies");
                packed.linear(&flat, bias, gelu, residual.as_ref())?
            }
            (false, _) => {
                let mut out = reduced_precision_matmul(&flat, &self.weight.t()?)?;
                if let Some(b) = bias {
                    out = out.broadcast_add(b)?;
                }
                if gelu {
                    out = out.gelu_erf()?;
                }
                if let Some(r) = &residual {
                    out = out.add(r)?;
                }
                out
            }
        };
        out.reshape(out_dims)
    }
}

impl Linear {
    /// Whether this layer's product and epilogue go through the AVX-512 BF16 kernel: a packed bf16
    /// weight and untracked f32 CPU operands.
    fn bf16_kernel_applies(&self, x: &Tensor, bias: Option<&Tensor>, residual: Option<&Tensor>) -> bool {
        self.packed_bf16.is_some()
            && kernels::applies(x)
            && bias.is_none_or(kernels::applies)
            && residual.is_none_or(kernels::applies)
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_residual(x, None)
    }
}

/// fc1 -> exact (erf) GELU -> fc2, as PyTorch's nn.GELU default.
#[derive(Debug, Clone)]
pub(crate) struct Mlp {
    fc1: Linear,
    fc2: Linear,
}

impl Mlp {
    pub(crate) fn new(dim: usize, hidden: usize, out: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            fc1: Linear::new(dim, hidden, true, vb.pp("fc1"))?,
            fc2: Linear::new(hidden, out, true, vb.pp("fc2"))?,
        })
    }

    pub(crate) fn with_out_std(dim: usize, hidden: usize, out: usize, out_std: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            fc1: Linear::new(dim, hidden, true, vb.pp("fc1"))?,
            fc2: Linear::with_std(hidden, out, true, out_std, vb.pp("fc2"))?,
        })
    }
}

impl Mlp {
    /// residual + mlp(x).
    pub(crate) fn forward_residual(&self, x: &Tensor, residual: Option<&Tensor>) -> Result<Tensor> {
        self.fc2.forward_residual(&self.fc1.forward_gelu(x)?, residual)
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_residual(x, None)
    }
}

/// Rotary tables expanded to the full head dim: out = x * cos + pair_swap(x) * sin.
/// Unrotated dims carry cos 1 and sin 0. Built by `encoder::rope_3d_tables`.
#[derive(Debug, Clone)]
pub struct RopeTables {
    /// [tokens, head_dim]
    pub(crate) cos: Tensor,
    /// [tokens, head_dim]
    pub(crate) sin: Tensor,
}

impl RopeTables {
    /// Applies the rotation to [batch, heads, tokens, head_dim]. Pairs (x0, x1) become (-x1, x0),
    /// written with narrow/cat so that it is differentiable.
    pub fn apply(&self, x: &Tensor) -> Result<Tensor> {
        let (b, h, n, d) = x.dims4()?;
        let pairs = x.reshape((b, h, n, d / 2, 2))?;
        let x0 = pairs.narrow(4, 0, 1)?;
        let x1 = pairs.narrow(4, 1, 1)?;
        let swapped = Tensor::cat(&[&x1.neg()?, &x0], 4)?.reshape((b, h, n, d))?;
        x.broadcast_mul(&self.cos)?.add(&swapped.broadcast_mul(&self.sin)?)
    }
}

/// Multi-head self-attention with a fused qkv projection (`qkv`, `proj` as in the V-JEPA 2 keys).
#[derive(Debug, Clone)]
pub(crate) struct Attention {
    qkv: Linear,
    proj: Linear,
    num_heads: usize,
    scale: f64,
}

impl Attention {
    pub(crate) fn new(dim: usize, num_heads: usize, qkv_bias: bool, vb: VarBuilder) -> Result<Self> {
        let head_dim = dim / num_heads;
        Ok(Self {
            qkv: Linear::new(dim, 3 * dim, qkv_bias, vb.pp("qkv"))?,
            proj: Linear::new(dim, dim, true, vb.pp("proj"))?,
            num_heads,
            scale: 1.0 / (head_dim as f64).sqrt(),
        })
    }

    /// x: [batch, tokens, dim]. residual + attention(x), the residual added inside the output projection.
    pub(crate) fn forward_residual(
        &self,
        x: &Tensor,
        rope: Option<&RopeTables>,
        residual: Option<&Tensor>,
    ) -> Result<Tensor> {
        let mut args = vec![x, &self.qkv.weight];
        args.extend(self.qkv.bias.as_ref());
        if rope.is_none() && x.rank() == 3 && tracked(&args) && autograd_kernels(&args) {
            // Training: the qkv product and the attention as one graph node.
            let (weight, bias) = (&self.qkv.weight, self.qkv.bias.as_ref());
            let out = kernels::autograd::linear_attention(x, weight, bias, self.num_heads, self.scale as f32)?;
            return self.proj.forward_residual(&out, residual);
        }
        let qkv = self.qkv.forward(x)?;
        let out = if kernels::enabled(kernels::Kernel::Attention)
            && kernels::applies(&qkv)
            && rope.is_none_or(|r| kernels::applies(&r.cos) && kernels::applies(&r.sin))
        {
            let tables = rope.map(|r| (&r.cos, &r.sin));
            kernels::attention(&qkv, self.num_heads, self.scale as f32, tables)?
        } else if tracked(&[&qkv])
            && autograd_kernels(&[&qkv])
            && rope.is_none_or(|r| autograd_kernels(&[&r.cos, &r.sin]))
        {
            let tables = rope.map(|r| (&r.cos, &r.sin));
            kernels::autograd::attention(&qkv, self.num_heads, self.scale as f32, tables)?
        } else {
            attention_composed(&qkv, self.num_heads, self.scale, rope)?
        };
        self.proj.forward_residual(&out, residual)
    }

    /// The differentiable composition (training, or tensors the fused kernel does not take).
    #[cfg(test)]
    fn forward_composed(&self, qkv: Tensor, rope: Option<&RopeTables>) -> Result<Tensor> {
        self.proj
            .forward(&attention_composed(&qkv, self.num_heads, self.scale, rope)?)
    }
}

/// softmax(scale q k^T) v of every head from a fused qkv [batch, tokens, 3 dim], as [batch, tokens,
/// dim], composed from candle ops (differentiable): what `kernels::attention` replaces at inference.
pub(crate) fn attention_composed(
    qkv: &Tensor,
    num_heads: usize,
    scale: f64,
    rope: Option<&RopeTables>,
) -> Result<Tensor> {
    let (b, n, c3) = qkv.dims3()?;
    let c = c3 / 3;
    let hd = c / num_heads;
    let qkv = qkv.reshape((b, n, 3, num_heads, hd))?.permute((2, 0, 3, 1, 4))?;
    let mut q = qkv.get(0)?.contiguous()?;
    let mut k = qkv.get(1)?.contiguous()?;
    let v = qkv.get(2)?.contiguous()?;
    if let Some(rope) = rope {
        q = rope.apply(&q)?;
        k = rope.apply(&k)?;
    }
    let attn = (q.matmul(&k.t()?)? * scale)?;
    let attn = softmax_last_dim(&attn)?;
    attn.matmul(&v)?.transpose(1, 2)?.reshape((b, n, c))
}

/// Pre-norm transformer block: x + attn(norm1(x)), then x + mlp(norm2(x)).
#[derive(Debug, Clone)]
pub(crate) struct Block {
    norm1: LayerNorm,
    attn: Attention,
    norm2: LayerNorm,
    mlp: Mlp,
}

impl Block {
    pub(crate) fn new(
        dim: usize,
        num_heads: usize,
        mlp_hidden: usize,
        qkv_bias: bool,
        eps: f64,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(Self {
            norm1: LayerNorm::new(dim, eps, vb.pp("norm1"))?,
            attn: Attention::new(dim, num_heads, qkv_bias, vb.pp("attn"))?,
            norm2: LayerNorm::new(dim, eps, vb.pp("norm2"))?,
            mlp: Mlp::new(dim, mlp_hidden, dim, vb.pp("mlp"))?,
        })
    }

    pub(crate) fn forward(&self, x: &Tensor, rope: Option<&RopeTables>) -> Result<Tensor> {
        let x = self.attn.forward_residual(&self.norm1.forward(x)?, rope, Some(x))?;
        self.mlp.forward_residual(&self.norm2.forward(&x)?, Some(&x))
    }
}

/// x @ w, where `w` may be held in a lower precision than `x` (bf16 weights): `x` is rounded to
/// w's dtype for the product, whose result is returned in x's dtype.
pub(crate) fn reduced_precision_matmul(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    if x.dtype() == w.dtype() {
        return x.matmul(w);
    }
    x.to_dtype(w.dtype())?.matmul(w)?.to_dtype(x.dtype())
}

/// A learned tensor parameter (positional or step embeddings); f32 at every matmul precision.
pub(crate) fn embedding_param(shape: &[usize], name: &str, vb: &VarBuilder) -> Result<Tensor> {
    vb.get_with_hints_dtype(
        shape,
        name,
        Init::Randn {
            mean: 0.0,
            stdev: INIT_STD,
        },
        DType::F32,
    )
}

/// Mean squared error, differentiable.
pub fn mse(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    a.sub(b)?.sqr()?.mean_all()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    use crate::model::max_diff;

    /// The fused kernels (attention with and without RoPE, LayerNorm, bias + GELU) against the composition that
    /// training uses, at shapes with several batches and heads and rows that are not multiples of the
    /// SIMD width.
    #[test]
    fn fused_attention_and_mlp_match_the_composition() {
        let dev = Device::Cpu;
        let vars = candle_nn::VarMap::new();
        let vb = crate::model::init::seeded_var_builder(&vars, 3, &dev);
        let (dim, heads, n) = (48, 3, 21);
        Attention::new(dim, heads, true, vb.pp("a")).unwrap();
        Mlp::new(dim, 80, dim, vb.pp("m")).unwrap();
        // Biases and norm gains start constant; redraw them so that the kernels' epilogues matter.
        for (name, var) in vars.data().lock().unwrap().iter() {
            if name.ends_with("bias") || name.ends_with("weight") && var.rank() == 1 {
                var.set(&Tensor::randn(0f32, 0.5, var.shape(), &dev).unwrap()).unwrap();
            }
        }
        let frozen = crate::model::init::frozen_var_builder(&vars, &dev);
        let attn = Attention::new(dim, heads, true, frozen.pp("a")).unwrap();
        let mlp = Mlp::new(dim, 80, dim, frozen.pp("m")).unwrap();
        let x = (Tensor::randn(0f32, 1., (2, n, dim), &dev).unwrap() * 3.0).unwrap();
        let rope = crate::model::encoder::rope_3d_tables(dim / heads, (1, 3, 7), 10_000.0, &dev).unwrap();
        for rope in [None, Some(&rope)] {
            let qkv = attn.qkv.forward(&x).unwrap();
            let fused = attn.forward_residual(&x, rope, None).unwrap();
            let composed = attn.forward_composed(qkv, rope).unwrap();
            assert_eq!(fused.dims(), composed.dims());
            let d = max_diff(&fused, &composed);
            assert!(d < 1e-5, "attention (rope {}) differs by {d}", rope.is_some());
        }
        let (w, b) = (
            Tensor::randn(1f32, 0.3, dim, &dev).unwrap(),
            Tensor::randn(0f32, 0.3, dim, &dev).unwrap(),
        );
        let shifted = (&x + 50.0).unwrap(); // a large mean: the variance must not cancel
        let fused = kernels::layer_norm(&shifted, &w, &b, 1e-6).unwrap();
        let composed = candle_nn::ops::layer_norm_slow(&shifted, &w, &b, 1e-6).unwrap();
        let d = max_diff(&fused, &composed);
        assert!(d < 2e-5, "layer norm differs by {d}");
        // The reference uses candle's matmul, not the linear kernels under test.
        let candle_linear = |l: &Linear, x: &Tensor| {
            x.broadcast_matmul(&l.weight.t().unwrap())
                .unwrap()
                .broadcast_add(l.bias.as_ref().unwrap())
                .unwrap()
        };
        let hidden = candle_linear(&mlp.fc1, &x).gelu_erf().unwrap();
        let fused = mlp.forward(&x).unwrap();
        let composed = candle_linear(&mlp.fc2, &hidden);
        let d = max_diff(&fused, &composed);
        assert!(d < 1e-5, "mlp differs by {d}");
        let fused = mlp.forward_residual(&x, Some(&shifted)).unwrap();
        let d = max_diff(&fused, &(composed + &shifted).unwrap());
        assert!(d < 1e-4, "mlp + residual differs by {d}");
    }

    #[test]
    fn transpose_matches_candle_on_ragged_shapes() {
        let dev = Device::Cpu;
        for (r, c) in [(1, 1), (3, 70), (65, 33), (100, 7)] {
            let t = Tensor::randn(0f32, 1., (r, c), &dev).unwrap();
            let ours = kernels::transpose_2d(&t).unwrap();
            assert_eq!(ours.dims(), &[c, r]);
            assert_eq!(max_diff(&ours, &t.t().unwrap()), 0.0, "{r} x {c}");
        }
    }

    #[test]
    fn fused_attention_refuses_bad_shapes() {
        let dev = Device::Cpu;
        let qkv = Tensor::zeros((1, 4, 10), DType::F32, &dev).unwrap();
        assert!(
            kernels::attention(&qkv, 3, 1.0, None).is_err(),
            "10 is not 3 x 3 heads x head_dim"
        );
        let qkv = Tensor::zeros((1, 4, 18), DType::F32, &dev).unwrap();
        let wrong = Tensor::zeros((5, 6), DType::F32, &dev).unwrap();
        assert!(
            kernels::attention(&qkv, 1, 1.0, Some((&wrong, &wrong))).is_err(),
            "tables for 5 tokens, not 4"
        );
    }
}

//! The kernels with backward passes, for training: linear (with bias, and with an exact GELU on its
//! output as one op), LayerNorm and multi-head attention as candle custom ops whose `bwd` computes
//! the input (and, where tracked, parameter) gradients in one fused pass each.
//!
//! Composed from candle's ops, these layers record a dozen or more graph nodes each (LayerNorm: mean,
//! subtract, square, mean, add, sqrt, divide, multiply, add; attention: copies, a batched matmul that
//! is slow for many small per-head products, scale, a five-op softmax, a second matmul, a transpose),
//! and the backward pass walks every node with a fresh tensor per step. Here each layer is one node:
//! the forward runs the inference kernels' loops, and the backward recomputes what it needs (the
//! normalised rows, the attention probabilities) instead of keeping it alive in the graph.
//!
//! `layers.rs` takes them for tracked f32 CPU tensors unless `SURGWAM_DISABLE_KERNELS` lists
//! `backward`; the tests at the end check every gradient against candle's composition.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};

use super::attention::{gather_head, FusedAttention, HeadRows};
use super::linear::{gemm_onto, weight_view, WeightView};
use super::{contiguous_f32, for_each_chunk_mut, for_each_range, gemm_f32, rows_per_task, simd, with_cpu_f32, MatRef};
use super::{GemmOutput, LayerNormOp, OutPtr};

/// True when `t` can go through these ops: f32 on the CPU (tracked or not).
pub(crate) fn applies(t: &Tensor) -> bool {
    t.device().is_cpu() && t.dtype() == candle_core::DType::F32
}

/// x W^T + bias, differentiable in all three. x: [..., in] (any leading dims: no reshape, which
/// would cost a graph node and two passes over its gradient), weight: [out, in], bias: `[out]`;
/// returns [..., out].
pub(crate) fn linear(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    linear_then(x, weight, bias, Nothing)
}

/// gelu_erf(x W^T + bias), differentiable in all three, as one graph node. `linear` then `gelu`
/// would be two: the GELU's node costs candle's backward a zeroed gradient buffer and an addition
/// over the MLP's widest activation (4 x hidden per token), per block and forward. The op keeps the
/// pre-activation for its backward, as the GELU node's input was kept before: the same memory.
pub(crate) fn linear_gelu(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    linear_then(x, weight, bias, Gelu)
}

/// `attention(linear(x, weight, bias))` without RoPE as one graph node: x [batch, tokens, dim],
/// weight [3 c, dim], c = heads x head dim; returns [batch, tokens, c]. Two nodes would give the
/// fused qkv (3 c per token, the block's widest activation after the MLP's) a gradient buffer that
/// candle's backward zero-fills and adds into; here the op keeps qkv for its backward, as the
/// attention node kept its input before, and hands d qkv straight to the linear's backward.
pub(crate) fn linear_attention(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    heads: usize,
    scale: f32,
) -> Result<Tensor> {
    x.dims3()?;
    let attention = FusedAttention::for_width(weight.dims2()?.0, heads, scale)?;
    linear_then(x, weight, bias, attention)
}

/// `after` applied to x W^T + bias, as one op (`LinearThen`).
fn linear_then<A: AfterLinear + 'static>(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    after: A,
) -> Result<Tensor> {
    let x = x.contiguous()?;
    let op = LinearThen {
        after,
        kept: Default::default(),
    };
    match bias {
        Some(b) => x.apply_op3(weight, b, op),
        None => x.apply_op2(weight, op),
    }
}

/// `x`, whose data is [a, b, c, d] (`dims`), with its two middle axes swapped and shaped `shape` (any
/// shape of a b c d values, such as [a c, b, d]): `transpose(1, 2)` and a reshape as one graph node.
/// Composed they are two, each with a gradient buffer of its own, and the transpose's backward adds
/// a transposed view into x's gradient element by element; this op's backward swaps the gradient
/// back into a contiguous buffer, one pass.
pub(crate) fn swap_middle_axes(x: &Tensor, dims: [usize; 4], shape: impl Into<Shape>) -> Result<Tensor> {
    let shape = shape.into();
    let count: usize = dims.iter().product();
    if x.elem_count() != count || shape.elem_count() != count {
        candle_core::bail!(
            "swap_middle_axes: {:?} and {shape:?} are not {count} values ({dims:?})",
            x.shape()
        );
    }
    x.contiguous()?.apply_op1(SwapMiddleAxes { dims, shape })
}

/// `mix` x_f mix^T for every [q, q] matrix x_f of `x` ([f, q, q]), `mix` a constant [p, q]
/// (row-major): [f, p, p]. The decoder's patch blend (`decoder::blend_patches`), differentiable in
/// x only. Composed from two batched matmuls with the constant broadcast, candle's backward also
/// computes the constant's gradient (two GEMMs of the four, and their buffers) and throws it away.
pub(crate) fn sandwich(x: &Tensor, mix: std::sync::Arc<Vec<f32>>, p: usize) -> Result<Tensor> {
    let (f, q, q2) = x.dims3()?;
    if q != q2 || mix.len() != p * q {
        candle_core::bail!(
            "sandwich: {:?} is not [f, q, q] for a [{p}, {}] mix",
            x.shape(),
            mix.len() / p.max(1)
        );
    }
    x.contiguous()?.apply_op1(Sandwich {
        mix,
        p,
        q,
        transposed: false,
        frames: f,
    })
}

/// The op of `sandwich`: out_f = L x_f L^T, L = mix ([p, q]), or mix^T ([q, p]) when `transposed`
/// (the backward's: d x_f = mix^T g_f mix).
struct Sandwich {
    mix: std::sync::Arc<Vec<f32>>,
    p: usize,
    q: usize,
    transposed: bool,
    frames: usize,
}

impl Sandwich {
    /// (rows, cols) of L, and L as a strided matrix.
    fn left(&self) -> (usize, usize, MatRef) {
        let row_major = MatRef::row_major(&self.mix, self.q);
        match self.transposed {
            false => (self.p, self.q, row_major),
            true => (
                self.q,
                self.p,
                MatRef {
                    ptr: row_major.ptr,
                    rs: row_major.cs,
                    cs: row_major.rs,
                },
            ),
        }
    }
}

impl CustomOp1 for Sandwich {
    fn name(&self) -> &'static str {
        "sandwich"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, "sandwich")?;
        let (rows, cols, left) = self.left();
        if x.len() != self.frames * cols * cols {
            candle_core::bail!(
                "sandwich: {} values are not {} [{cols}, {cols}] matrices",
                x.len(),
                self.frames
            );
        }
        let mut out = GemmOutput::new(self.frames * rows * rows);
        let out_ptr = out.ptr();
        let left_ptr = SendPtr(left.ptr);
        for_each_range(self.frames, |range| {
            let mut t = vec![0f32; rows * cols];
            let left = MatRef {
                ptr: left_ptr.at(0),
                rs: left.rs,
                cs: left.cs,
            };
            let left_t = MatRef {
                ptr: left_ptr.at(0),
                rs: left.cs,
                cs: left.rs,
            };
            for f in range {
                let xf = MatRef::row_major(&x[f * cols * cols..(f + 1) * cols * cols], cols);
                // SAFETY: t is rows x cols, L rows x cols, x_f cols x cols; out_f rows x rows lies
                // inside out and is written by this task alone.
                unsafe {
                    gemm_f32(
                        rows,
                        cols,
                        cols,
                        t.as_mut_ptr(),
                        cols,
                        false,
                        left,
                        xf,
                        gemm::Parallelism::None,
                    );
                    let tf = MatRef::row_major(&t, cols);
                    gemm_f32(
                        rows,
                        rows,
                        cols,
                        out_ptr.at(f * rows * rows),
                        rows,
                        false,
                        tf,
                        left_t,
                        gemm::Parallelism::None,
                    );
                }
            }
        });
        // SAFETY: every frame's GEMM wrote its whole output matrix.
        let out = unsafe { out.assume_init() };
        Ok((CpuStorage::F32(out), Shape::from((self.frames, rows, rows))))
    }

    fn bwd(&self, _x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let op = Sandwich {
            mix: self.mix.clone(),
            transposed: !self.transposed,
            ..*self
        };
        Ok(Some(grad.contiguous()?.apply_op1(op)?))
    }
}

/// LayerNorm over the last dim (biased variance), differentiable in x, weight and bias.
pub(crate) fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f32) -> Result<Tensor> {
    x.contiguous()?.apply_op3(weight, bias, LayerNormOp { eps })
}

/// `kernels::attention`, differentiable in qkv (the RoPE tables are constants).
pub(crate) fn attention(qkv: &Tensor, heads: usize, scale: f32, rope: Option<(&Tensor, &Tensor)>) -> Result<Tensor> {
    let qkv = qkv.contiguous()?;
    let op = FusedAttention::checked(&qkv, heads, scale, rope)?;
    match rope {
        None => qkv.apply_op1(op),
        Some((cos, sin)) => qkv.apply_op3(&cos.contiguous()?, &sin.contiguous()?, op),
    }
}

/// The horizontal and vertical Sobel responses of grey images [n, h, w] (no padding), as
/// [n, 2, h - 2, w - 2]: candle's `conv2d` with the two 3 x 3 kernels, differentiable in the images.
/// A stencil pass each way, where conv2d's backward unfolds the images and computes the (constant)
/// kernels' gradient as well.
pub(crate) fn sobel(grey: &Tensor) -> Result<Tensor> {
    grey.contiguous()?.apply_op1(Sobel)
}

/// a + b with candle's broadcasting (either may be broadcast, ranks padded on the left), when either
/// is tracked and both are f32 on the CPU; otherwise candle's `broadcast_add`. The result is the same
/// sum, element for element. Why: candle records a Broadcast node for a tracked input that is
/// broadcast, and its backward sums the gradient back with two integer divisions per element and
/// reduced dim (its reduction's generic path); the positional, step and point embeddings of the
/// predictor are all such sums, five chunks per step. And candle's backward of a binary op computes
/// both inputs' gradients, tracked or not. Here each tracked input's gradient is one pass of
/// contiguous runs, and an untracked one (a frozen embedding, a constant mask) gets none.
pub(crate) fn broadcast_add(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    broadcast_binary(a, b, BinaryKind::Add)
}

/// a * b with broadcasting, as `broadcast_add` (candle's `broadcast_mul` otherwise).
pub(crate) fn broadcast_mul(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    broadcast_binary(a, b, BinaryKind::Mul)
}

fn broadcast_binary(a: &Tensor, b: &Tensor, kind: BinaryKind) -> Result<Tensor> {
    let fused = applies(a) && applies(b) && (a.track_op() || b.track_op()) && super::enabled(super::Kernel::Backward);
    if !fused {
        return match kind {
            BinaryKind::Add => a.broadcast_add(b),
            BinaryKind::Mul => a.broadcast_mul(b),
        };
    }
    let out = a.shape().broadcast_shape_binary_op(b.shape(), kind.name())?;
    let rank = out.rank();
    // A reshape is a graph node (a zeroed buffer and an addition in the backward) even to the same
    // shape, so only the input of lower rank gets one.
    let pad = |t: &Tensor| -> Result<Tensor> {
        if t.rank() == rank {
            return t.contiguous();
        }
        let mut dims = vec![1; rank - t.rank()];
        dims.extend_from_slice(t.dims());
        t.contiguous()?.reshape(dims)
    };
    pad(a)?.apply_op2(&pad(b)?, BroadcastBinary { out, kind })
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum BinaryKind {
    Add,
    Mul,
}

impl BinaryKind {
    fn name(self) -> &'static str {
        match self {
            BinaryKind::Add => "broadcast-add",
            BinaryKind::Mul => "broadcast-mul",
        }
    }
}

struct BroadcastBinary {
    out: Shape,
    kind: BinaryKind,
}

/// How two same-rank inputs map onto their broadcast output: the output is `outer()` runs of `run`
/// contiguous elements, over the longest suffix of dims on which each input is either whole (a run
/// of its own, step 1) or constant (one element for the whole run, step 0: a per-channel scale over
/// an image's pixels); run `o` starts at `offset(o, dims)` in an input of those dims.
struct Runs {
    run: usize,
    split: usize,
    outer_dims: Vec<usize>,
}

impl Runs {
    fn new(out: &[usize], a: &[usize], b: &[usize]) -> Self {
        let fits = |x: &[usize], from: usize| x[from..] == out[from..] || x[from..].iter().all(|&d| d == 1);
        let mut split = out.len();
        while split > 0 && fits(a, split - 1) && fits(b, split - 1) {
            split -= 1;
        }
        Runs {
            run: out[split..].iter().product(),
            split,
            outer_dims: out[..split].to_vec(),
        }
    }

    fn outer(&self) -> usize {
        self.outer_dims.iter().product()
    }

    /// 1 when an input of `dims` is whole over a run, 0 when it is constant.
    fn step(&self, dims: &[usize]) -> usize {
        usize::from(self.run > 1 && dims[self.split..].iter().product::<usize>() == self.run)
    }

    /// A dim of 1 in the outer dims is broadcast (stride 0).
    fn offset(&self, mut o: usize, dims: &[usize]) -> usize {
        let (mut off, mut stride) = (0, dims[self.split..].iter().product::<usize>());
        for i in (0..self.split).rev() {
            let n = self.outer_dims[i];
            if dims[i] != 1 {
                off += (o % n) * stride;
            }
            o /= n;
            stride *= dims[i];
        }
        off
    }
}

/// Run `o`'s elements of an input: a slice of `run`, or one value repeated.
enum RunOf<'a> {
    Slice(&'a [f32]),
    Value(f32),
}

impl<'a> RunOf<'a> {
    fn of(data: &'a [f32], runs: &Runs, o: usize, dims: &[usize]) -> Self {
        let off = runs.offset(o, dims);
        match runs.step(dims) {
            1 => RunOf::Slice(&data[off..off + runs.run]),
            _ => RunOf::Value(data[off]),
        }
    }
}

impl CustomOp2 for BroadcastBinary {
    fn name(&self) -> &'static str {
        self.kind.name()
    }

    fn cpu_fwd(&self, a: &CpuStorage, al: &Layout, b: &CpuStorage, bl: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, y) = (
            contiguous_f32(a, al, "broadcast lhs")?,
            contiguous_f32(b, bl, "broadcast rhs")?,
        );
        let runs = Runs::new(self.out.dims(), al.dims(), bl.dims());
        let run = runs.run;
        let op = |p: f32, q: f32| match self.kind {
            BinaryKind::Add => p + q,
            BinaryKind::Mul => p * q,
        };
        let mut out = vec![0f32; self.out.elem_count()];
        for o in 0..runs.outer() {
            let dst = &mut out[o * run..(o + 1) * run];
            match (RunOf::of(x, &runs, o, al.dims()), RunOf::of(y, &runs, o, bl.dims())) {
                (RunOf::Slice(p), RunOf::Slice(q)) => {
                    dst.iter_mut().zip(p).zip(q).for_each(|((d, &p), &q)| *d = op(p, q))
                }
                (RunOf::Slice(p), RunOf::Value(q)) => dst.iter_mut().zip(p).for_each(|(d, &p)| *d = op(p, q)),
                (RunOf::Value(p), RunOf::Slice(q)) => dst.iter_mut().zip(q).for_each(|(d, &q)| *d = op(p, q)),
                (RunOf::Value(p), RunOf::Value(q)) => dst.fill(op(p, q)),
            }
        }
        Ok((CpuStorage::F32(out), self.out.clone()))
    }

    /// d a = sum over the broadcast of g (times b for the product), likewise d b.
    fn bwd(&self, a: &Tensor, b: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let runs = Runs::new(self.out.dims(), a.dims(), b.dims());
        let grad = grad.contiguous()?;
        let reduce = |t: &Tensor, other: &Tensor| -> Result<Option<Tensor>> {
            if !t.track_op() {
                return Ok(None);
            }
            if self.kind == BinaryKind::Add && t.dims() == self.out.dims() {
                return Ok(Some(grad.clone()));
            }
            let other_data = match self.kind {
                BinaryKind::Add => None,
                BinaryKind::Mul => Some(grad_vec(other, "broadcast_mul operand")?),
            };
            let mut sum = vec![0f32; t.elem_count()];
            with_cpu_f32(&grad, "broadcast grad", |g| {
                let run = runs.run;
                let mut scaled = vec![0f32; run];
                for o in 0..runs.outer() {
                    let mut src = &g[o * run..(o + 1) * run];
                    if let Some(u) = &other_data {
                        match RunOf::of(u, &runs, o, other.dims()) {
                            RunOf::Slice(u) => scaled.iter_mut().zip(src).zip(u).for_each(|((s, x), y)| *s = x * y),
                            RunOf::Value(u) => scaled.iter_mut().zip(src).for_each(|(s, x)| *s = x * u),
                        }
                        src = &scaled;
                    }
                    let off = runs.offset(o, t.dims());
                    match runs.step(t.dims()) {
                        1 => sum[off..off + run].iter_mut().zip(src).for_each(|(s, x)| *s += x),
                        _ => sum[off] += src.iter().sum::<f32>(),
                    }
                }
                Ok(())
            })?;
            Ok(Some(Tensor::from_vec(sum, t.shape(), t.device())?))
        };
        Ok((reduce(a, b)?, reduce(b, a)?))
    }
}

/// The two latent loss terms per (batch, step) of predicted grids `pred` [b, s, n, c] against
/// constant targets `gt` of the same shape: [b, s, 2] holding the mean over tokens and channels of
/// (pred - gt)^2, and the mean over tokens of 1 - cos(pred, gt) with candle's composition's
/// denominator |pred| |gt| + 1e-8. Differentiable in `pred`. One pass each way where the composed
/// terms record a dozen graph nodes over the whole [b, s, n, c] tensor, each with its own gradient
/// buffers, and compute the (unused) gradient of every product with the targets as well.
pub(crate) fn token_errors(pred: &Tensor, gt: &Tensor) -> Result<Tensor> {
    if pred.dims() != gt.dims() || pred.rank() != 4 {
        candle_core::bail!(
            "token_errors: predictions {:?} and targets {:?}",
            pred.dims(),
            gt.dims()
        );
    }
    pred.contiguous()?.apply_op1(TokenErrors {
        gt: gt.detach().contiguous()?,
    })
}

struct TokenErrors {
    gt: Tensor,
}

/// One token's dot product, |pred|^2 and |gt|^2, in f64.
fn token_dots(p: &[f32], g: &[f32]) -> (f64, f64, f64) {
    p.iter().zip(g).fold((0.0, 0.0, 0.0), |(d, pp, gg), (&x, &y)| {
        let (x, y) = (x as f64, y as f64);
        (d + x * y, pp + x * x, gg + y * y)
    })
}

impl CustomOp1 for TokenErrors {
    fn name(&self) -> &'static str {
        "token-errors"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let p = contiguous_f32(s, l, "token_errors")?;
        let (b, st, n, c) = l.shape().dims4()?;
        let mut out = vec![0f32; b * st * 2];
        with_cpu_f32(&self.gt, "token_errors targets", |g| {
            for_each_chunk_mut(&mut out, 2, |i, o| {
                let (p, g) = (&p[i * n * c..(i + 1) * n * c], &g[i * n * c..(i + 1) * n * c]);
                let (mut sq, mut cos) = (0f64, 0f64);
                for (pt, gt) in p.chunks_exact(c).zip(g.chunks_exact(c)) {
                    sq += pt.iter().zip(gt).map(|(&x, &y)| ((x - y) as f64).powi(2)).sum::<f64>();
                    let (d, pp, gg) = token_dots(pt, gt);
                    cos += 1.0 - d / (pp.sqrt() * gg.sqrt() + 1e-8);
                }
                o[0] = (sq / (n * c) as f64) as f32;
                o[1] = (cos / n as f64) as f32;
            });
            Ok(())
        })?;
        Ok((CpuStorage::F32(out), Shape::from((b, st, 2))))
    }

    /// d pred = g_mse 2 (p - t) / (n c) - (g_cos / n) (t / N - dot |t| p / (|p| N^2)), N = |p| |t| + 1e-8.
    fn bwd(&self, pred: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (_, _, n, c) = pred.dims4()?;
        let gr = grad_vec(grad, "token_errors grad")?;
        let mut dp = vec![0f32; pred.elem_count()];
        with_cpu_f32(pred, "token_errors pred", |p| {
            with_cpu_f32(&self.gt, "token_errors targets", |g| {
                for_each_chunk_mut(&mut dp, n * c, |i, d| {
                    let (p, g) = (&p[i * n * c..(i + 1) * n * c], &g[i * n * c..(i + 1) * n * c]);
                    let (g_sq, g_cos) = (gr[2 * i] as f64 * 2.0 / (n * c) as f64, gr[2 * i + 1] as f64 / n as f64);
                    for ((dt, pt), gt) in d.chunks_exact_mut(c).zip(p.chunks_exact(c)).zip(g.chunks_exact(c)) {
                        let (dot, pp, gg) = token_dots(pt, gt);
                        let (np, ng) = (pp.sqrt(), gg.sqrt());
                        let big_n = np * ng + 1e-8;
                        // An all-zero token: the p / |p| direction is undefined; its term is dropped.
                        let along_p = if np > 0.0 { dot * ng / (np * big_n * big_n) } else { 0.0 };
                        for ((o, &x), &y) in dt.iter_mut().zip(pt).zip(gt) {
                            let (x, y) = (x as f64, y as f64);
                            *o = (g_sq * (x - y) - g_cos * (y / big_n - along_p * x)) as f32;
                        }
                    }
                });
                Ok(())
            })
        })?;
        Ok(Some(Tensor::from_vec(dp, pred.shape(), pred.device())?))
    }
}

/// The three image loss terms per (batch, step) of decoded frames `pred` [b, s, 3, h, w] against
/// constant targets `gt` of the same shape, as [b, s, 3]: the mean of (pred - gt)^2; the mean of
/// |sobel(grey pred) - sobel(grey gt)| over both responses (grey: the channel mean); and, from the
/// second step on, the mean of ((pred_t - pred_{t-1}) - (gt_t - gt_{t-1}))^2 (0 at the first step).
/// Differentiable in `pred`; one pass each way for what the composed terms spend some twenty graph
/// nodes over the frames on. |x| has candle's derivative: +1 at 0.
pub(crate) fn frame_errors(pred: &Tensor, gt: &Tensor) -> Result<Tensor> {
    let (_, _, c, h, w) = pred.dims5()?;
    if pred.dims() != gt.dims() || c != 3 || h < 3 || w < 3 {
        candle_core::bail!(
            "frame_errors: predictions {:?} and targets {:?}",
            pred.dims(),
            gt.dims()
        );
    }
    pred.contiguous()?.apply_op1(FrameErrors {
        gt: gt.detach().contiguous()?,
    })
}

struct FrameErrors {
    gt: Tensor,
}

/// The channel mean of one [3, h * w] image.
fn grey(img: &[f32], hw: usize) -> Vec<f32> {
    (0..hw)
        .map(|i| (img[i] + img[hw + i] + img[2 * hw + i]) / 3.0)
        .collect()
}

/// Sobel x and y of a grey [h, w] image at output pixel (y, x) (no padding).
fn sobel_at(g: &[f32], w: usize, y: usize, x: usize) -> (f32, f32) {
    let (mut gx, mut gy) = (0f32, 0f32);
    for (di, row) in SOBEL_X.iter().enumerate() {
        for (dj, &k) in row.iter().enumerate() {
            let v = g[(y + di) * w + x + dj];
            gx += k * v;
            gy += SOBEL_X[dj][di] * v;
        }
    }
    (gx, gy)
}

/// The transpose of `sobel_at`: adds the gradients (dx, dy) of output pixel (y, x) onto the 3 x 3
/// neighbourhood of a grey [h, w] image's gradient `d`.
fn sobel_transpose_at(d: &mut [f32], w: usize, y: usize, x: usize, dx: f32, dy: f32) {
    for (di, row) in SOBEL_X.iter().enumerate() {
        for (dj, &k) in row.iter().enumerate() {
            d[(y + di) * w + x + dj] += k * dx + SOBEL_X[dj][di] * dy;
        }
    }
}

impl CustomOp1 for FrameErrors {
    fn name(&self) -> &'static str {
        "frame-errors"
    }

    fn cpu_fwd(&self, st: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let p = contiguous_f32(st, l, "frame_errors")?;
        let (b, s, c, h, w) = l.shape().dims5()?;
        let (hw, len) = (h * w, c * h * w);
        let (gh, gw) = (h - 2, w - 2);
        let mut out = vec![0f32; b * s * 3];
        with_cpu_f32(&self.gt, "frame_errors targets", |g| {
            for_each_chunk_mut(&mut out, 3, |i, o| {
                let (pi, ti) = (&p[i * len..(i + 1) * len], &g[i * len..(i + 1) * len]);
                let sq: f64 = pi.iter().zip(ti).map(|(&x, &y)| ((x - y) as f64).powi(2)).sum();
                o[0] = (sq / len as f64) as f32;
                let (gp, gt) = (grey(pi, hw), grey(ti, hw));
                let mut l1 = 0f64;
                for y in 0..gh {
                    for x in 0..gw {
                        let ((px, py), (tx, ty)) = (sobel_at(&gp, w, y, x), sobel_at(&gt, w, y, x));
                        l1 += ((px - tx).abs() + (py - ty).abs()) as f64;
                    }
                }
                o[1] = (l1 / (2 * gh * gw) as f64) as f32;
                if i % s > 0 {
                    let (pp, tp) = (&p[(i - 1) * len..i * len], &g[(i - 1) * len..i * len]);
                    let d: f64 = (0..len)
                        .map(|k| (((pi[k] - pp[k]) - (ti[k] - tp[k])) as f64).powi(2))
                        .sum();
                    o[2] = (d / len as f64) as f32;
                }
            });
            Ok(())
        })?;
        Ok((CpuStorage::F32(out), Shape::from((b, s, 3))))
    }

    fn bwd(&self, pred: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (_, s, c, h, w) = pred.dims5()?;
        let (hw, len) = (h * w, c * h * w);
        let (gh, gw) = (h - 2, w - 2);
        let gr = grad_vec(grad, "frame_errors grad")?;
        let mut dp = vec![0f32; pred.elem_count()];
        with_cpu_f32(pred, "frame_errors pred", |p| {
            with_cpu_f32(&self.gt, "frame_errors targets", |g| {
                for_each_chunk_mut(&mut dp, len, |i, d| {
                    let (pi, ti) = (&p[i * len..(i + 1) * len], &g[i * len..(i + 1) * len]);
                    // (pred - gt)^2, and the temporal term of this step and of the next one.
                    let g_sq = gr[3 * i] * 2.0 / len as f32;
                    let g_here = if i % s > 0 {
                        gr[3 * i + 2] * 2.0 / len as f32
                    } else {
                        0.0
                    };
                    let g_next = if i % s + 1 < s {
                        gr[3 * (i + 1) + 2] * 2.0 / len as f32
                    } else {
                        0.0
                    };
                    for k in 0..len {
                        let mut v = g_sq * (pi[k] - ti[k]);
                        if g_here != 0.0 {
                            let (pp, tp) = (p[(i - 1) * len + k], g[(i - 1) * len + k]);
                            v += g_here * ((pi[k] - pp) - (ti[k] - tp));
                        }
                        if g_next != 0.0 {
                            let (pn, tn) = (p[(i + 1) * len + k], g[(i + 1) * len + k]);
                            v -= g_next * ((pn - pi[k]) - (tn - ti[k]));
                        }
                        d[k] = v;
                    }
                    // |sobel difference|: the sign, through the stencil's transpose onto the grey
                    // image, and a third of that to each channel.
                    let g_l1 = gr[3 * i + 1] / (2 * gh * gw) as f32;
                    let (gp, gt) = (grey(pi, hw), grey(ti, hw));
                    let mut dgrey = vec![0f32; hw];
                    let sign = |v: f32| if v >= 0.0 { g_l1 } else { -g_l1 };
                    for y in 0..gh {
                        for x in 0..gw {
                            let ((px, py), (tx, ty)) = (sobel_at(&gp, w, y, x), sobel_at(&gt, w, y, x));
                            sobel_transpose_at(&mut dgrey, w, y, x, sign(px - tx), sign(py - ty));
                        }
                    }
                    for ch in 0..c {
                        d[ch * hw..(ch + 1) * hw]
                            .iter_mut()
                            .zip(&dgrey)
                            .for_each(|(o, &v)| *o += v / 3.0);
                    }
                });
                Ok(())
            })
        })?;
        Ok(Some(Tensor::from_vec(dp, pred.shape(), pred.device())?))
    }
}

/// Sobel x: `kx[i][j]`, the outer product of `[1, 2, 1]` down and `[-1, 0, 1]` across; Sobel y is its
/// transpose.
const SOBEL_X: [[f32; 3]; 3] = [[-1., 0., 1.], [-2., 0., 2.], [-1., 0., 1.]];

struct Sobel;

impl CustomOp1 for Sobel {
    fn name(&self) -> &'static str {
        "sobel"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, "sobel")?;
        let (n, h, w) = l.shape().dims3()?;
        if h < 3 || w < 3 {
            candle_core::bail!("sobel: images of {h} x {w} are smaller than the 3 x 3 kernel");
        }
        let (gh, gw) = (h - 2, w - 2);
        let mut out = vec![0f32; n * 2 * gh * gw];
        for_each_chunk_mut(&mut out, 2 * gh * gw, |i, o| {
            let img = &x[i * h * w..(i + 1) * h * w];
            let (ox, oy) = o.split_at_mut(gh * gw);
            for y in 0..gh {
                for xx in 0..gw {
                    (ox[y * gw + xx], oy[y * gw + xx]) = sobel_at(img, w, y, xx);
                }
            }
        });
        Ok((CpuStorage::F32(out), Shape::from((n, 2, gh, gw))))
    }

    /// `d image[y + i][x + j] += kx[i][j] d gx[y][x] + ky[i][j] d gy[y][x]`.
    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (n, h, w) = x.dims3()?;
        let (gh, gw) = (h - 2, w - 2);
        let g = grad_vec(grad, "sobel grad")?;
        if g.len() != n * 2 * gh * gw {
            candle_core::bail!("sobel: gradient of {} for {n} images of {h} x {w}", g.len());
        }
        let mut dx = vec![0f32; n * h * w];
        for_each_chunk_mut(&mut dx, h * w, |i, d| {
            let (gx, gy) = g[i * 2 * gh * gw..(i + 1) * 2 * gh * gw].split_at(gh * gw);
            for y in 0..gh {
                for xx in 0..gw {
                    sobel_transpose_at(d, w, y, xx, gx[y * gw + xx], gy[y * gw + xx]);
                }
            }
        });
        Ok(Some(Tensor::from_vec(dx, (n, h, w), x.device())?))
    }
}

/// A gradient, contiguous, as f32 CPU data.
fn grad_vec(t: &Tensor, what: &str) -> Result<Vec<f32>> {
    with_contiguous_f32(t, what, |g| Ok(g.to_vec()))
}

/// `f` on the f32 data of `t`, made contiguous first if it is not (a no-op when it is): a backward
/// that only reads a gradient borrows it instead of copying it (`grad_vec`), which for a linear's
/// output gradient is a pass over megabytes per node.
fn with_contiguous_f32<T>(t: &Tensor, what: &str, f: impl FnOnce(&[f32]) -> Result<T>) -> Result<T> {
    with_cpu_f32(&t.contiguous()?, what, f)
}

/// dst[m, n] = a[m, k] b[k, n] with the m rows split over the threads (one single-threaded GEMM
/// each). SAFETY: as `gemm_f32`; dst is row-major with row stride n.
unsafe fn par_gemm(m: usize, n: usize, k: usize, dst: *mut f32, a: MatRef, b: MatRef) {
    let threads = candle_core::utils::get_num_threads().max(1);
    let dst = OutPtr(dst);
    let (a_ptr, b_ptr) = (SendPtr(a.ptr), SendPtr(b.ptr));
    let share = m.div_ceil(threads).max(1);
    for_each_range(m.div_ceil(share), |ts| {
        for t in ts {
            let r = t * share..((t + 1) * share).min(m);
            let a = MatRef {
                ptr: a_ptr.at(r.start as isize * a.rs),
                rs: a.rs,
                cs: a.cs,
            };
            let b = MatRef {
                ptr: b_ptr.at(0),
                rs: b.rs,
                cs: b.cs,
            };
            gemm_f32(
                r.len(),
                n,
                k,
                dst.at(r.start * n),
                n,
                false,
                a,
                b,
                gemm::Parallelism::None,
            );
        }
    });
}

/// A read-only pointer that parallel tasks share.
#[derive(Clone, Copy)]
struct SendPtr(*const f32);
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

impl SendPtr {
    fn at(self, offset: isize) -> *const f32 {
        unsafe { self.0.offset(offset) }
    }
}

/// x W^T + bias of the training ops (`LinearThen`): the split-row GEMM with the bias as its prefill.
fn linear_forward(
    x: &CpuStorage,
    xl: &Layout,
    w: &CpuStorage,
    wl: &Layout,
    bias: Option<&[f32]>,
) -> Result<(Vec<f32>, Shape)> {
    let (x, w) = (contiguous_f32(x, xl, "linear x")?, weight_view(w, wl)?);
    let k = xl.shape().dims().last().copied().unwrap_or(0);
    let rows = xl.shape().elem_count() / k.max(1);
    let (n, k2) = wl.shape().dims2()?;
    if k != k2 || bias.is_some_and(|b| b.len() != n) {
        candle_core::bail!(
            "linear: x {:?} does not fit weight {:?} and its bias",
            xl.shape(),
            wl.shape()
        );
    }
    let out = gemm_onto(bias.map(|b| b.repeat(rows)), x, &w, rows, k, n)?;
    let mut dims = xl.shape().dims().to_vec();
    *dims.last_mut().expect("k matched the weight") = n;
    Ok((out, Shape::from(dims)))
}

/// The linear's (dx, dW, db) from its output gradient, each only when its input is tracked.
fn linear_backward(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    grad: &Tensor,
) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
    let (n, k) = w.dims2()?;
    let rows = x.elem_count() / k.max(1);
    with_contiguous_f32(grad, "linear grad", |g| {
        let dx = if x.track_op() {
            let (storage, layout) = w.storage_and_layout();
            let candle_core::Storage::Cpu(s) = &*storage else {
                candle_core::bail!("linear: weight not on the CPU")
            };
            let dx = linear_input_grad(g, &weight_view(s, layout)?, rows, n, k);
            Some(Tensor::from_vec(dx, x.shape(), x.device())?)
        } else {
            None
        };
        let dw = if w.track_op() {
            let dw = with_cpu_f32(x, "linear x", |x| Ok(linear_weight_grad(g, x, rows, n, k)))?;
            Some(Tensor::from_vec(dw, (n, k), w.device())?)
        } else {
            None
        };
        let db = match bias {
            Some(b) if b.track_op() => Some(Tensor::from_vec(column_sums(g, n), n, b.device())?),
            _ => None,
        };
        Ok((dx, dw, db))
    })
}

/// The three products of a linear layer's training step, as `linear_forward` and `linear_backward` compute them: the
/// forward x W^T, the input gradient g W and the weight gradient g^T x. `surgwam bench --what gemm`
/// times each at the step's shapes against PyTorch's.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Product {
    /// out[m, n] = a[m, k] b[n, k]^T (b a weight [out, in]).
    XWt,
    /// out[m, n] = a[m, k] b[k, n] (a the output gradient, b the weight [out = k, in = n]).
    GW,
    /// out[m, n] = a[k, m]^T b[k, n] (a the output gradient [rows = k, out = m], b the input).
    GtX,
}

/// dX [rows, k] = g [rows, n] W [n, k], W read through its view (stored [out, in] or transposed).
fn linear_input_grad(g: &[f32], w: &WeightView, rows: usize, n: usize, k: usize) -> Vec<f32> {
    // The view holds the strides of W^T [k, n]; W [n, k] is the same data with them swapped.
    let w_ref = MatRef {
        ptr: w.data.as_ptr(),
        rs: w.cs,
        cs: w.rs,
    };
    let mut dx = GemmOutput::new(rows * k);
    // SAFETY: g is rows x n (the caller's slice), W n x k (its view), dx rows x k.
    unsafe { par_gemm(rows, k, n, dx.ptr().0, MatRef::row_major(g, n), w_ref) };
    // SAFETY: the GEMMs wrote every row.
    unsafe { dx.assume_init() }
}

/// dW [n, k] = g [rows, n]^T x [rows, k], g read by columns.
fn linear_weight_grad(g: &[f32], x: &[f32], rows: usize, n: usize, k: usize) -> Vec<f32> {
    let g_t = MatRef {
        ptr: g.as_ptr(),
        rs: 1,
        cs: n as isize,
    };
    let mut dw = GemmOutput::new(n * k);
    // SAFETY: g^T is n x rows, x rows x k, dW n x k.
    unsafe { par_gemm(n, k, rows, dw.ptr().0, g_t, MatRef::row_major(x, k)) };
    // SAFETY: the GEMMs wrote every row.
    unsafe { dw.assume_init() }
}

/// `product` of row-major `a` and `b` (shapes as `Product` says) through the functions the
/// training step's linear layers call (`gemm_onto` forward, `linear_input_grad` and
/// `linear_weight_grad` backward), on candle's thread count.
pub(crate) fn product(kind: Product, a: &[f32], b: &[f32], m: usize, n: usize, k: usize) -> Result<Vec<f32>> {
    if a.len() != m * k || b.len() != n * k {
        candle_core::bail!(
            "product {kind:?}: operands of {} and {} values do not make [{m}, {k}] x [{k}, {n}]",
            a.len(),
            b.len()
        );
    }
    // A trained weight [out, in], row-major, as `weight_view` sees it: the strides of its transpose.
    let weight = |data, inputs: usize| WeightView {
        data,
        rs: 1,
        cs: inputs as isize,
    };
    match kind {
        Product::XWt => gemm_onto(None, a, &weight(b, k), m, k, n),
        Product::GW => Ok(linear_input_grad(a, &weight(b, n), m, k, n)),
        Product::GtX => Ok(linear_weight_grad(a, b, k, m, n)),
    }
}

/// Sums of the columns of a row-major [rows, n] matrix, by row chunks in parallel.
fn column_sums(g: &[f32], n: usize) -> Vec<f32> {
    let rows = g.len() / n.max(1);
    let per_task = rows_per_task(n);
    let tasks = rows.div_ceil(per_task);
    let mut partial = vec![0f32; tasks * n];
    for_each_chunk_mut(&mut partial, n, |t, acc| {
        for row in g[t * per_task * n..((t + 1) * per_task).min(rows) * n].chunks_exact(n) {
            acc.iter_mut().zip(row).for_each(|(a, v)| *a += v);
        }
    });
    let mut sums = vec![0f32; n];
    for p in partial.chunks_exact(n) {
        sums.iter_mut().zip(p).for_each(|(s, v)| *s += v);
    }
    sums
}

/// The op of `swap_middle_axes`.
struct SwapMiddleAxes {
    dims: [usize; 4],
    shape: Shape,
}

impl CustomOp1 for SwapMiddleAxes {
    fn name(&self) -> &'static str {
        "swap-middle-axes"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l, "swap_middle_axes")?;
        let [_, b, c, d] = self.dims;
        let piece_len = b * d;
        let pieces = x.len().checked_div(piece_len).unwrap_or(0);
        // Every value is written once, so the output is not zero-filled first.
        let mut out = GemmOutput::new(x.len());
        let out_ptr = out.ptr();
        // Output piece (i, j) is [b, d]: row k of it is input row ((i b + k) c + j).
        for_each_range(pieces, |range| {
            for piece in range {
                let (i, j) = (piece / c, piece % c);
                // SAFETY: the pieces are disjoint and inside `out`.
                let o = unsafe { std::slice::from_raw_parts_mut(out_ptr.at(piece * piece_len), piece_len) };
                for (k, row) in o.chunks_exact_mut(d).enumerate() {
                    let from = ((i * b + k) * c + j) * d;
                    row.copy_from_slice(&x[from..from + d]);
                }
            }
        });
        // SAFETY: the pieces cover the output (a c of them, b d values each).
        Ok((CpuStorage::F32(unsafe { out.assume_init() }), self.shape.clone()))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let [a, b, c, d] = self.dims;
        Ok(Some(swap_middle_axes(grad, [a, c, b, d], x.shape())?))
    }
}

/// What a `LinearThen` op does after its linear: the op's output from the linear's output, with
/// what of it the backward needs (kept by the op, so the graph holds no node for it), and the linear
/// output's gradient from the op's.
trait AfterLinear: Send + Sync {
    /// The op's names without and with a bias (`CustomOp2` and `CustomOp3`).
    const NAMES: [&'static str; 2];
    /// The output and, when the backward needs it, the linear's output to keep.
    fn forward(&self, linear: Vec<f32>, shape: &Shape) -> Result<(CpuStorage, Shape, Option<Vec<f32>>)>;
    /// `kept` is what `forward` kept, taken by the first backward (`None` after it, or when nothing
    /// was kept); its buffer may become the gradient.
    fn backward(&self, kept: Option<Vec<f32>>, shape: &Shape, grad: &Tensor) -> Result<Tensor>;
}

/// The kept linear output, or the error of a second backward through one forward.
fn spent(kept: Option<Vec<f32>>, name: &str) -> Result<Vec<f32>> {
    kept.ok_or_else(|| {
        candle_core::Error::msg(format!(
            "{name}: a second backward through one forward (its kept linear output is spent)"
        ))
    })
}

/// The plain linear (`linear`): nothing after it, nothing kept.
struct Nothing;

impl AfterLinear for Nothing {
    const NAMES: [&'static str; 2] = ["linear-train", "linear-bias-train"];

    fn forward(&self, linear: Vec<f32>, shape: &Shape) -> Result<(CpuStorage, Shape, Option<Vec<f32>>)> {
        Ok((CpuStorage::F32(linear), shape.clone(), None))
    }

    fn backward(&self, _kept: Option<Vec<f32>>, _shape: &Shape, grad: &Tensor) -> Result<Tensor> {
        Ok(grad.clone())
    }
}

/// The exact GELU: the backward turns the kept pre-activation in place into its gradient,
/// g Phi'(h), with the same erf as the forward.
struct Gelu;

impl AfterLinear for Gelu {
    const NAMES: [&'static str; 2] = ["linear-gelu-train", "linear-bias-gelu-train"];

    fn forward(&self, linear: Vec<f32>, shape: &Shape) -> Result<(CpuStorage, Shape, Option<Vec<f32>>)> {
        let mut out = linear.clone();
        for_each_chunk_mut(&mut out, 65_536, |_, o| simd::gelu_in_place(o));
        Ok((CpuStorage::F32(out), shape.clone(), Some(linear)))
    }

    fn backward(&self, kept: Option<Vec<f32>>, shape: &Shape, grad: &Tensor) -> Result<Tensor> {
        let mut pre = spent(kept, Self::NAMES[0])?;
        with_contiguous_f32(grad, "linear-gelu grad", |g| {
            if g.len() != pre.len() {
                candle_core::bail!("linear-gelu: gradient of {} for {} outputs", g.len(), pre.len());
            }
            for_each_chunk_mut(&mut pre, 65_536, |i, p| simd::gelu_grad_into_input(p, &g[i * 65_536..]));
            Ok(())
        })?;
        Tensor::from_vec(pre, shape, grad.device())
    }
}

/// The fused attention over the kept qkv (`FusedAttention::backward` recomputes the probabilities).
impl AfterLinear for FusedAttention {
    const NAMES: [&'static str; 2] = ["linear-attention-train", "linear-bias-attention-train"];

    fn forward(&self, qkv: Vec<f32>, shape: &Shape) -> Result<(CpuStorage, Shape, Option<Vec<f32>>)> {
        let qkv = CpuStorage::F32(qkv);
        let (out, out_shape) = self.run(&qkv, &Layout::contiguous(shape), None)?;
        let CpuStorage::F32(qkv) = qkv else {
            unreachable!("made as f32 above")
        };
        Ok((out, out_shape, Some(qkv)))
    }

    fn backward(&self, kept: Option<Vec<f32>>, shape: &Shape, grad: &Tensor) -> Result<Tensor> {
        let qkv = Tensor::from_vec(spent(kept, Self::NAMES[0])?, shape, grad.device())?;
        FusedAttention::backward(self, &qkv, grad, None)
    }
}

/// The training linear op (`linear`, `linear_gelu`, `linear_attention`): the linear, then `after`,
/// with what `after` keeps of the linear's output held until the backward takes it.
struct LinearThen<A> {
    after: A,
    /// The kept linear output and the linear output's shape (set by the forward).
    kept: std::sync::Mutex<(Option<Vec<f32>>, Option<Shape>)>,
}

impl<A: AfterLinear> LinearThen<A> {
    fn forward(
        &self,
        x: &CpuStorage,
        xl: &Layout,
        w: &CpuStorage,
        wl: &Layout,
        bias: Option<&[f32]>,
    ) -> Result<(CpuStorage, Shape)> {
        let (linear, shape) = linear_forward(x, xl, w, wl, bias)?;
        let (out, out_shape, keep) = self.after.forward(linear, &shape)?;
        let mut kept = self
            .kept
            .lock()
            .map_err(|_| candle_core::Error::msg("linear op: poisoned"))?;
        if kept.1.replace(shape).is_some() {
            candle_core::bail!("{}: one op applied twice", A::NAMES[0]);
        }
        kept.0 = keep;
        Ok((out, out_shape))
    }

    fn backward(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: Option<&Tensor>,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (keep, shape) = {
            let mut kept = self
                .kept
                .lock()
                .map_err(|_| candle_core::Error::msg("linear op: poisoned"))?;
            (kept.0.take(), kept.1.clone())
        };
        let shape =
            shape.ok_or_else(|| candle_core::Error::msg(format!("{}: backward before forward", A::NAMES[0])))?;
        let d_linear = self.after.backward(keep, &shape, grad)?;
        linear_backward(x, w, bias, &d_linear)
    }
}

impl<A: AfterLinear> CustomOp2 for LinearThen<A> {
    fn name(&self) -> &'static str {
        A::NAMES[0]
    }

    fn cpu_fwd(&self, x: &CpuStorage, xl: &Layout, w: &CpuStorage, wl: &Layout) -> Result<(CpuStorage, Shape)> {
        self.forward(x, xl, w, wl, None)
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, _) = self.backward(x, w, None, grad)?;
        Ok((dx, dw))
    }
}

impl<A: AfterLinear> CustomOp3 for LinearThen<A> {
    fn name(&self) -> &'static str {
        A::NAMES[1]
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        xl: &Layout,
        w: &CpuStorage,
        wl: &Layout,
        b: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let b = contiguous_f32(b, bl, "linear bias")?;
        self.forward(x, xl, w, wl, Some(b))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        self.backward(x, w, Some(b), grad)
    }
}

impl LayerNormOp {
    /// (dx, dw, db): per row, with xhat = (x - mean) / sigma and gy = g w,
    /// dx = (gy - mean(gy) - xhat mean(gy xhat)) / sigma; dw = sum over rows of g xhat, db of g.
    pub(super) fn backward(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let cols = w.elem_count();
        let rows = x.elem_count() / cols.max(1);
        let per_task = rows_per_task(cols);
        let tasks = rows.div_ceil(per_task);
        let w_data = grad_vec(w, "layer_norm weight")?;
        let mut dx = vec![0f32; rows * cols];
        // Per task: the partial sums of g xhat and g over its rows.
        let mut partial = vec![0f32; tasks * 2 * cols];
        let partial_ptr = OutPtr(partial.as_mut_ptr());
        with_contiguous_f32(grad, "layer_norm grad", |g| {
            with_cpu_f32(x, "layer_norm x", |x| {
                if x.len() != g.len() {
                    candle_core::bail!("layer_norm: gradient of {} for {} inputs", g.len(), x.len());
                }
                for_each_chunk_mut(&mut dx, per_task * cols, |t, dx| {
                    let span = t * per_task * cols..t * per_task * cols + dx.len();
                    // SAFETY: each task owns its 2 cols of partial sums.
                    let acc = unsafe { std::slice::from_raw_parts_mut(partial_ptr.at(t * 2 * cols), 2 * cols) };
                    simd::layer_norm_grad_rows(dx, acc, &x[span.clone()], &g[span], &w_data, self.eps);
                });
                Ok(())
            })
        })?;
        let mut sums = vec![0f32; 2 * cols];
        for p in partial.chunks_exact(2 * cols) {
            sums.iter_mut().zip(p).for_each(|(s, v)| *s += v);
        }
        let dx = x
            .track_op()
            .then(|| Tensor::from_vec(dx, x.shape(), x.device()))
            .transpose()?;
        let dw = w
            .track_op()
            .then(|| Tensor::from_slice(&sums[..cols], cols, w.device()))
            .transpose()?;
        let db = b
            .track_op()
            .then(|| Tensor::from_slice(&sums[cols..], cols, b.device()))
            .transpose()?;
        Ok((
            dx,
            dw.map(|t| t.reshape(w.shape())).transpose()?,
            db.map(|t| t.reshape(b.shape())).transpose()?,
        ))
    }
}

impl FusedAttention {
    /// d qkv from d out: per (batch, head), with P the attention probabilities recomputed,
    /// dV = P^T dO, dP = dO V^T, dS = P (dP - rowsum(dP P)), dQ = scale dS K, dK = scale dS^T Q, and
    /// the RoPE rotation's transpose applied to dQ and dK.
    pub(super) fn backward(&self, qkv: &Tensor, grad: &Tensor, rope: Option<(&Tensor, &Tensor)>) -> Result<Tensor> {
        let (b, n, three_c) = qkv.dims3()?;
        let tables = match rope {
            Some((cos, sin)) => Some((grad_vec(cos, "rope cos")?, grad_vec(sin, "rope sin")?)),
            None => None,
        };
        let tables = tables.as_ref().map(|(c, s)| (c.as_slice(), s.as_slice()));
        let (heads, hd, scale) = (self.heads, self.head_dim, self.scale);
        let mut dqkv = GemmOutput::new(b * n * three_c);
        let dst = dqkv.ptr();
        with_contiguous_f32(grad, "attention grad", |g| {
            with_cpu_f32(qkv, "attention qkv", |qkv| {
                for_each_range(b * heads, |tasks| {
                    BACKWARD_SCRATCH.with_borrow_mut(|s| {
                        s.fit(n, hd);
                        for task in tasks {
                            // SAFETY: each task writes only its head's q, k and v columns.
                            unsafe { one_head_backward(s, qkv, g, dst, task, n, heads, hd, scale, tables) };
                        }
                    })
                });
                Ok(())
            })
        })?;
        // SAFETY: the (batch, head) tasks tile dqkv: every row's q, k and v columns of every head.
        Tensor::from_vec(unsafe { dqkv.assume_init() }, (b, n, three_c), qkv.device())
    }
}

#[derive(Default)]
struct BackwardScratch {
    q: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    d_out: Vec<f32>,
    p: Vec<f32>,
    dp: Vec<f32>,
    dq: Vec<f32>,
    dk: Vec<f32>,
    dv: Vec<f32>,
}

impl BackwardScratch {
    fn fit(&mut self, n: usize, hd: usize) {
        for (v, len) in [
            (&mut self.q, n * hd),
            (&mut self.k, n * hd),
            (&mut self.v, n * hd),
            (&mut self.d_out, n * hd),
            (&mut self.p, n * n),
            (&mut self.dp, n * n),
            (&mut self.dq, n * hd),
            (&mut self.dk, n * hd),
            (&mut self.dv, n * hd),
        ] {
            v.resize(len, 0.0);
        }
    }
}

thread_local! {
    static BACKWARD_SCRATCH: std::cell::RefCell<BackwardScratch> = std::cell::RefCell::new(BackwardScratch::default());
}

#[allow(clippy::too_many_arguments)]
unsafe fn one_head_backward(
    s: &mut BackwardScratch,
    qkv: &[f32],
    g: &[f32],
    dst: OutPtr,
    task: usize,
    n: usize,
    heads: usize,
    hd: usize,
    scale: f32,
    rope: Option<(&[f32], &[f32])>,
) {
    let c = heads * hd;
    let (bi, hi) = (task / heads, task % heads);
    let rows = HeadRows {
        q: &mut s.q,
        k: &mut s.k,
        v: &mut s.v,
    };
    gather_head(rows, qkv, bi * n, n, hi, heads, hd, scale, rope);
    for t in 0..n {
        let go = (bi * n + t) * c + hi * hd;
        s.d_out[t * hd..(t + 1) * hd].copy_from_slice(&g[go..go + hd]);
    }
    let none = gemm::Parallelism::None;
    let t_of = |m: &[f32], cols: usize| MatRef {
        ptr: m.as_ptr(),
        rs: 1,
        cs: cols as isize,
    };
    // P = softmax(q k^T), row by row.
    gemm_f32(
        n,
        n,
        hd,
        s.p.as_mut_ptr(),
        n,
        false,
        MatRef::row_major(&s.q, hd),
        t_of(&s.k, hd),
        none,
    );
    for row in s.p.chunks_exact_mut(n) {
        let inv = 1.0 / simd::softmax_unnormalised(row);
        row.iter_mut().for_each(|p| *p *= inv);
    }
    // dV = P^T dO; dP = dO V^T.
    gemm_f32(
        n,
        hd,
        n,
        s.dv.as_mut_ptr(),
        hd,
        false,
        t_of(&s.p, n),
        MatRef::row_major(&s.d_out, hd),
        none,
    );
    gemm_f32(
        n,
        n,
        hd,
        s.dp.as_mut_ptr(),
        n,
        false,
        MatRef::row_major(&s.d_out, hd),
        t_of(&s.v, hd),
        none,
    );
    // dS = P (dP - rowsum(dP P)), in dp.
    for (dp, p) in s.dp.chunks_exact_mut(n).zip(s.p.chunks_exact(n)) {
        let dot: f32 = dp.iter().zip(p).map(|(a, b)| a * b).sum();
        dp.iter_mut().zip(p).for_each(|(d, p)| *d = p * (*d - dot));
    }
    // d(scaled rotated q) = dS K; d(rotated k) = dS^T (scaled rotated q).
    gemm_f32(
        n,
        hd,
        n,
        s.dq.as_mut_ptr(),
        hd,
        false,
        MatRef::row_major(&s.dp, n),
        MatRef::row_major(&s.k, hd),
        none,
    );
    gemm_f32(
        n,
        hd,
        n,
        s.dk.as_mut_ptr(),
        hd,
        false,
        t_of(&s.dp, n),
        MatRef::row_major(&s.q, hd),
        none,
    );
    for t in 0..n {
        let r = t * hd..(t + 1) * hd;
        let row = (bi * n + t) * 3 * c + hi * hd;
        let out = |off: usize| std::slice::from_raw_parts_mut(dst.at(row + off), hd);
        let (dq, dk) = (out(0), out(c));
        match rope {
            Some((cos, sin)) => {
                rotate_transpose(dq, &s.dq[r.clone()], &cos[r.clone()], &sin[r.clone()], scale);
                rotate_transpose(dk, &s.dk[r.clone()], &cos[r.clone()], &sin[r.clone()], 1.0);
            }
            None => {
                dq.iter_mut().zip(&s.dq[r.clone()]).for_each(|(o, x)| *o = x * scale);
                dk.copy_from_slice(&s.dk[r.clone()]);
            }
        }
        out(2 * c).copy_from_slice(&s.dv[r]);
    }
}

/// The transpose of `attention::rotate`: out0 = (g0 cos0 + g1 sin1) scale, out1 = (g1 cos1 - g0 sin0) scale.
fn rotate_transpose(out: &mut [f32], g: &[f32], cos: &[f32], sin: &[f32], scale: f32) {
    for i in (0..g.len()).step_by(2) {
        out[i] = (g[i] * cos[i] + g[i + 1] * sin[i + 1]) * scale;
        out[i + 1] = (g[i + 1] * cos[i + 1] - g[i] * sin[i]) * scale;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn the_bench_products_are_the_three_matrix_products_they_name() {
        // Shapes past one GEMM block and not multiples of the SIMD width; rows split over threads.
        for (m, n, k) in [(7, 5, 3), (67, 33, 129)] {
            let mut rng = crate::rng::Rng::new(41);
            let mut draw = |len: usize| -> Vec<f32> { (0..len).map(|_| rng.normal() as f32).collect() };
            let (a, b) = (draw(m * k), draw(n * k));
            let naive = |at: &dyn Fn(usize, usize) -> f32, bt: &dyn Fn(usize, usize) -> f32| -> Vec<f32> {
                (0..m * n)
                    .map(|o| (0..k).map(|r| at(o / n, r) * bt(r, o % n)).sum())
                    .collect()
            };
            let cases: [(Product, Vec<f32>); 3] = [
                (Product::XWt, naive(&|i, r| a[i * k + r], &|r, j| b[j * k + r])),
                (Product::GW, naive(&|i, r| a[i * k + r], &|r, j| b[r * n + j])),
                (Product::GtX, naive(&|i, r| a[r * m + i], &|r, j| b[r * n + j])),
            ];
            for (kind, want) in cases {
                let got = product(kind, &a, &b, m, n, k).unwrap();
                let err = got.iter().zip(&want).map(|(g, w)| (g - w).abs()).fold(0f32, f32::max);
                assert!(err < 1e-4, "{kind:?} {m}x{n}x{k}: max error {err}");
            }
        }
        assert!(product(Product::XWt, &[0.0; 5], &[0.0; 6], 2, 2, 3).is_err());
    }

    /// max |a - b| / max |b|.
    fn rel(a: &Tensor, b: &Tensor) -> f32 {
        let d: f32 = a.sub(b).unwrap().abs().unwrap().max_all().unwrap().to_scalar().unwrap();
        let m: f32 = b.abs().unwrap().max_all().unwrap().to_scalar().unwrap();
        d / m.max(1e-30)
    }

    fn var(shape: &[usize], std: f32, seed: u64) -> Var {
        let dev = Device::Cpu;
        let mut rng = crate::rng::Rng::new(seed);
        let data: Vec<f32> = (0..shape.iter().product()).map(|_| rng.normal() as f32 * std).collect();
        Var::from_tensor(&Tensor::from_vec(data, shape, &dev).unwrap()).unwrap()
    }

    /// The gradients of sum(f(inputs) * r), r a fixed random tensor, for each input.
    fn grads(out: &Tensor, inputs: &[&Var]) -> Vec<Tensor> {
        let r = var(out.dims(), 1.0, 99);
        let loss = out.mul(r.as_tensor()).unwrap().sum_all().unwrap();
        let store = loss.backward().unwrap();
        inputs
            .iter()
            .map(|v| store.get(v.as_tensor()).expect("no gradient").clone())
            .collect()
    }

    fn check(name: &str, fused: &Tensor, composed: &Tensor, inputs: &[&Var]) {
        let fwd = rel(fused, composed);
        assert!(fwd < 1e-5, "{name}: forward differs by {fwd} (relative)");
        let (gf, gc) = (grads(fused, inputs), grads(composed, inputs));
        for (i, (f, c)) in gf.iter().zip(&gc).enumerate() {
            assert_eq!(f.dims(), c.dims(), "{name}: gradient {i} shape");
            let e = rel(f, c);
            assert!(e < 1e-4, "{name}: gradient {i} differs by {e} (relative)");
        }
    }

    #[test]
    fn linear_gradients_match_candles() {
        // Rows not a multiple of the thread share; a weight both trainable and as the frozen
        // transposed view the inference path stores.
        let (x, w, b) = (var(&[37, 24], 1.0, 1), var(&[40, 24], 0.2, 2), var(&[40], 0.5, 3));
        let fused = linear(x.as_tensor(), w.as_tensor(), Some(b.as_tensor())).unwrap();
        let composed = x.matmul(&w.t().unwrap()).unwrap().broadcast_add(&b).unwrap();
        check("linear + bias", &fused, &composed, &[&x, &w, &b]);
        let fused = linear(x.as_tensor(), w.as_tensor(), None).unwrap();
        let composed = x.matmul(&w.t().unwrap()).unwrap();
        check("linear", &fused, &composed, &[&x, &w]);
        let frozen = super::super::transpose_2d(&w.as_tensor().detach())
            .unwrap()
            .t()
            .unwrap();
        let fused = linear(x.as_tensor(), &frozen, Some(b.as_tensor())).unwrap();
        let composed = x.matmul(&frozen.t().unwrap()).unwrap().broadcast_add(&b).unwrap();
        check("linear, frozen weight", &fused, &composed, &[&x, &b]);
        let x3 = var(&[3, 5, 24], 1.0, 10);
        let fused = linear(x3.as_tensor(), w.as_tensor(), Some(b.as_tensor())).unwrap();
        let composed = x3.broadcast_matmul(&w.t().unwrap()).unwrap().broadcast_add(&b).unwrap();
        check("linear, 3-D input", &fused, &composed, &[&x3, &w, &b]);
    }

    #[test]
    fn linear_gelu_gradients_match_candles() {
        // Enough outputs for more than one parallel chunk of the GELU passes.
        let (x, w, b) = (var(&[700, 24], 1.0, 21), var(&[200, 24], 0.3, 22), var(&[200], 0.5, 23));
        let composed = |x: &Tensor, w: &Tensor, b: Option<&Var>| {
            let h = x.broadcast_matmul(&w.t().unwrap()).unwrap();
            match b {
                Some(b) => h.broadcast_add(b).unwrap(),
                None => h,
            }
            .gelu_erf()
            .unwrap()
        };
        let fused = linear_gelu(x.as_tensor(), w.as_tensor(), Some(b.as_tensor())).unwrap();
        check(
            "linear + bias + gelu",
            &fused,
            &composed(&x, &w, Some(&b)),
            &[&x, &w, &b],
        );
        let fused = linear_gelu(x.as_tensor(), w.as_tensor(), None).unwrap();
        check("linear + gelu", &fused, &composed(&x, &w, None), &[&x, &w]);
        let frozen = super::super::transpose_2d(&w.as_tensor().detach())
            .unwrap()
            .t()
            .unwrap();
        let fused = linear_gelu(x.as_tensor(), &frozen, Some(b.as_tensor())).unwrap();
        check(
            "linear + gelu, frozen weight",
            &fused,
            &composed(&x, &frozen, Some(&b)),
            &[&x, &b],
        );
        let x3 = var(&[3, 5, 24], 1.0, 24);
        let fused = linear_gelu(x3.as_tensor(), w.as_tensor(), Some(b.as_tensor())).unwrap();
        check(
            "linear + gelu, 3-D input",
            &fused,
            &composed(&x3, &w, Some(&b)),
            &[&x3, &w, &b],
        );
        // One forward, one backward: a second backward through the same graph is refused, not wrong.
        a_second_backward_is_refused(&linear_gelu(x.as_tensor(), w.as_tensor(), Some(b.as_tensor())).unwrap());
    }

    /// An op that keeps a buffer for its backward refuses a second backward through one forward.
    fn a_second_backward_is_refused(out: &Tensor) {
        let loss = out.sum_all().unwrap();
        loss.backward().unwrap();
        let err = loss.backward().unwrap_err().to_string();
        assert!(err.contains("second backward"), "{err}");
    }

    #[test]
    fn swapped_middle_axes_match_candles_transpose_and_their_gradients() {
        let x = var(&[2, 5, 7, 3], 1.0, 31);
        let fused = swap_middle_axes(x.as_tensor(), [2, 5, 7, 3], (14, 5, 3)).unwrap();
        let composed = x.transpose(1, 2).unwrap().reshape((14, 5, 3)).unwrap();
        assert_eq!(rel(&fused, &composed), 0.0, "the same values in the same order");
        // A weighted sum, so a gradient routed to the wrong element shows.
        let w = Tensor::randn(0f32, 1.0, (14, 5, 3), &candle_core::Device::Cpu).unwrap();
        check(
            "swap middle axes",
            &(&fused * &w).unwrap(),
            &(&composed * &w).unwrap(),
            &[&x],
        );
        let err = swap_middle_axes(x.as_tensor(), [2, 5, 7, 4], (14, 5, 3))
            .unwrap_err()
            .to_string();
        assert!(err.contains("not 280 values"), "{err}");
    }

    #[test]
    fn the_sandwich_matches_candles_two_matmuls_and_their_gradient() {
        // Frames not a multiple of the thread share; a mix wider than tall, as the decoder's blend.
        let x = var(&[7, 12, 12], 1.0, 41);
        let mix = var(&[9, 12], 0.5, 42);
        let m = mix.as_tensor().detach();
        let values = std::sync::Arc::new(m.flatten_all().unwrap().to_vec1::<f32>().unwrap());
        let fused = sandwich(x.as_tensor(), values.clone(), 9).unwrap();
        // candle's composition: two batched matmuls with the mix broadcast over the frames.
        let two_matmuls = |m: &Tensor| {
            m.broadcast_left(7)
                .unwrap()
                .matmul(x.as_tensor())
                .unwrap()
                .matmul(&m.t().unwrap().broadcast_left(7).unwrap())
                .unwrap()
        };
        let composed = two_matmuls(&m);
        assert_eq!(fused.dims(), &[7, 9, 9]);
        let w = Tensor::randn(0f32, 1.0, (7, 9, 9), &candle_core::Device::Cpu).unwrap();
        check("sandwich", &(&fused * &w).unwrap(), &(&composed * &w).unwrap(), &[&x]);
        // The work the op spares: candle's two matmuls, given the mix as a tensor, compute its
        // gradient too; the op takes the mix as a constant, so its backward has none to compute.
        let tracked_mix = two_matmuls(mix.as_tensor());
        let g = (&tracked_mix * &w).unwrap().sum_all().unwrap().backward().unwrap();
        assert!(g.get(mix.as_tensor()).is_some());
        let g = (&fused * &w).unwrap().sum_all().unwrap().backward().unwrap();
        assert!(g.get(mix.as_tensor()).is_none());
        let short = std::sync::Arc::new(values[1..].to_vec());
        let err = sandwich(x.as_tensor(), short, 9).unwrap_err().to_string();
        assert!(err.contains("sandwich"), "{err}");
    }

    #[test]
    fn layer_norm_gradients_match_candles() {
        let (x, w, b) = (var(&[2, 150, 48], 1.0, 5), var(&[48], 0.3, 6), var(&[48], 0.3, 7));
        let shifted = (x.as_tensor() + 20.0).unwrap(); // a large mean: the variance must not cancel
        let w1 = (w.as_tensor() + 1.0).unwrap();
        let fused = layer_norm(&shifted, &w1, b.as_tensor(), 1e-6).unwrap();
        let composed = candle_nn::ops::layer_norm_slow(&shifted, &w1, b.as_tensor(), 1e-6).unwrap();
        check("layer norm", &fused, &composed, &[&x, &w, &b]);
    }

    #[test]
    fn broadcast_add_and_mul_gradients_match_candles() {
        // Both inputs broadcast (context + future-step embedding), a rank-padded one, a full one,
        // and an untracked one (no gradient computed, the tracked one still right).
        let cases: [(&[usize], &[usize]); 6] = [
            (&[2, 1, 5, 6], &[3, 1, 6]),
            (&[2, 4, 5, 6], &[5, 6]),
            (&[2, 4, 5, 6], &[2, 1, 5, 6]),
            (&[3, 7], &[3, 7]),
            (&[4, 3, 5, 6], &[1, 3, 1, 1]), // a per-channel scale over the pixels
            (&[3, 1, 1], &[2, 3, 4, 5]),
        ];
        for (i, (da, db)) in cases.into_iter().enumerate() {
            let (a, b) = (var(da, 1.0, 30 + i as u64), var(db, 1.0, 40 + i as u64));
            let fused = broadcast_add(a.as_tensor(), b.as_tensor()).unwrap();
            let composed = a.broadcast_add(b.as_tensor()).unwrap();
            assert_eq!(fused.dims(), composed.dims());
            check(&format!("broadcast add {da:?} + {db:?}"), &fused, &composed, &[&a, &b]);
            let fused = broadcast_mul(a.as_tensor(), b.as_tensor()).unwrap();
            let composed = a.broadcast_mul(b.as_tensor()).unwrap();
            check(&format!("broadcast mul {da:?} * {db:?}"), &fused, &composed, &[&a, &b]);
        }
        let (a, b) = (var(&[2, 4, 5, 6], 1.0, 50), var(&[4, 1, 6], 1.0, 51));
        let frozen = b.as_tensor().detach();
        let fused = broadcast_add(a.as_tensor(), &frozen).unwrap();
        check(
            "broadcast add, frozen rhs",
            &fused,
            &a.broadcast_add(&frozen).unwrap(),
            &[&a],
        );
        let fused = broadcast_mul(&frozen, a.as_tensor()).unwrap();
        check(
            "broadcast mul, frozen lhs",
            &fused,
            &frozen.broadcast_mul(&a).unwrap(),
            &[&a],
        );
        assert!(broadcast_add(a.as_tensor(), &var(&[3, 6], 1.0, 52)).is_err());
    }

    #[test]
    fn token_error_gradients_match_candles() {
        let (p, g) = (var(&[2, 3, 5, 7], 1.0, 60), var(&[2, 3, 5, 7], 1.0, 61));
        let gt = g.as_tensor().detach();
        let fused = token_errors(p.as_tensor(), &gt).unwrap();
        let mse = p
            .sub(&gt)
            .unwrap()
            .sqr()
            .unwrap()
            .reshape((2, 3, ()))
            .unwrap()
            .mean(2)
            .unwrap();
        let dot = p.mul(&gt).unwrap().sum(3).unwrap();
        let norms = p
            .sqr()
            .unwrap()
            .sum(3)
            .unwrap()
            .sqrt()
            .unwrap()
            .mul(&gt.sqr().unwrap().sum(3).unwrap().sqrt().unwrap())
            .unwrap();
        let cos = dot
            .div(&(norms + 1e-8).unwrap())
            .unwrap()
            .affine(-1.0, 1.0)
            .unwrap()
            .mean(2)
            .unwrap();
        let composed = Tensor::stack(&[&mse, &cos], 2).unwrap();
        check("token errors", &fused, &composed, &[&p]);
        assert!(token_errors(p.as_tensor(), &gt.narrow(3, 0, 6).unwrap()).is_err());
    }

    #[test]
    fn frame_error_gradients_match_candles() {
        let (p, g) = (var(&[2, 3, 3, 6, 7], 1.0, 70), var(&[2, 3, 3, 6, 7], 1.0, 71));
        let gt = g.as_tensor().detach();
        let fused = frame_errors(p.as_tensor(), &gt).unwrap();
        let per_step = |e: Tensor| -> Tensor {
            let (b, s) = (e.dim(0).unwrap(), e.dim(1).unwrap());
            e.reshape((b, s, ())).unwrap().mean(2).unwrap()
        };
        let composed_sobel = |x: &Tensor| -> Tensor {
            let (b, s, _, h, w) = x.dims5().unwrap();
            let grey = x.mean_keepdim(2).unwrap().reshape((b * s, 1, h, w)).unwrap();
            let k = Tensor::new(&SOBEL_X, &Device::Cpu).unwrap();
            let kernels = Tensor::stack(&[&k, &k.t().unwrap()], 0).unwrap().unsqueeze(1).unwrap();
            grey.conv2d(&kernels, 0, 1, 1, 1)
                .unwrap()
                .reshape((b, s, 2, h - 2, w - 2))
                .unwrap()
        };
        let rgb = per_step(p.sub(&gt).unwrap().sqr().unwrap());
        let sobel = per_step(composed_sobel(&p).sub(&composed_sobel(&gt)).unwrap().abs().unwrap());
        let d = |x: &Tensor| x.narrow(1, 1, 2).unwrap().sub(&x.narrow(1, 0, 2).unwrap()).unwrap();
        let temporal = per_step(d(&p).sub(&d(&gt)).unwrap().sqr().unwrap());
        let temporal = Tensor::cat(
            &[&temporal.zeros_like().unwrap().narrow(1, 0, 1).unwrap(), &temporal],
            1,
        )
        .unwrap();
        let composed = Tensor::stack(&[&rgb, &sobel, &temporal], 2).unwrap();
        check("frame errors", &fused, &composed, &[&p]);
        assert!(frame_errors(p.as_tensor(), &gt.narrow(4, 0, 6).unwrap()).is_err());
    }

    #[test]
    fn sobel_gradients_match_candles_conv2d() {
        let x = var(&[3, 11, 9], 1.0, 20);
        let k = Tensor::new(&SOBEL_X, &Device::Cpu).unwrap();
        let kernels = Tensor::stack(&[&k, &k.t().unwrap()], 0).unwrap().unsqueeze(1).unwrap();
        let composed = x.unsqueeze(1).unwrap().conv2d(&kernels, 0, 1, 1, 1).unwrap();
        check("sobel", &sobel(x.as_tensor()).unwrap(), &composed, &[&x]);
        assert!(sobel(&Tensor::zeros((1, 2, 9), candle_core::DType::F32, &Device::Cpu).unwrap()).is_err());
    }

    #[test]
    fn linear_attention_gradients_match_candles() {
        let (dim, heads) = (48, 3);
        let scale = 1.0 / ((dim / heads) as f64).sqrt();
        let (w, b) = (var(&[3 * dim, 24], 0.3, 41), var(&[3 * dim], 0.2, 42));
        for n in [21, 5] {
            let x = var(&[2, n, 24], 1.0, 43 + n as u64);
            let composed = |bias: Option<&Var>| {
                let qkv = x.broadcast_matmul(&w.t().unwrap()).unwrap();
                let qkv = match bias {
                    Some(b) => qkv.broadcast_add(b).unwrap(),
                    None => qkv,
                };
                crate::model::layers::attention_composed(&qkv, heads, scale, None).unwrap()
            };
            let fused =
                linear_attention(x.as_tensor(), w.as_tensor(), Some(b.as_tensor()), heads, scale as f32).unwrap();
            check(
                &format!("linear + attention, {n} tokens"),
                &fused,
                &composed(Some(&b)),
                &[&x, &w, &b],
            );
            let fused = linear_attention(x.as_tensor(), w.as_tensor(), None, heads, scale as f32).unwrap();
            check(
                &format!("linear + attention, {n} tokens, no bias"),
                &fused,
                &composed(None),
                &[&x, &w],
            );
        }
        let x = var(&[2, 5, 24], 1.0, 50);
        let err = linear_attention(x.as_tensor(), w.as_tensor(), None, 5, 1.0)
            .unwrap_err()
            .to_string();
        assert!(err.contains("not 3 x 5 heads"), "{err}");
        a_second_backward_is_refused(
            &linear_attention(x.as_tensor(), w.as_tensor(), None, heads, scale as f32).unwrap(),
        );
    }

    #[test]
    fn attention_gradients_match_candles() {
        let dev = Device::Cpu;
        let (dim, heads) = (48, 3);
        let rope = crate::model::encoder::rope_3d_tables(dim / heads, (1, 3, 7), 10_000.0, &dev).unwrap();
        for (n, rope) in [(21, None), (21, Some(&rope)), (5, None)] {
            let qkv = var(&[2, n, 3 * dim], 1.0, 8 + n as u64);
            let scale = 1.0 / ((dim / heads) as f64).sqrt();
            let tables = rope.map(|r| (&r.cos, &r.sin));
            let fused = attention(qkv.as_tensor(), heads, scale as f32, tables).unwrap();
            let composed = crate::model::layers::attention_composed(qkv.as_tensor(), heads, scale, rope).unwrap();
            check(
                &format!("attention, {n} tokens, rope {}", rope.is_some()),
                &fused,
                &composed,
                &[&qkv],
            );
        }
    }
}

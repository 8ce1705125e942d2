//! Multi-head attention as one op: one task per (batch, head) gathers its q/k/v rows with RoPE and
//! the scale applied, runs two single-threaded GEMMs with a softmax in between, and writes straight
//! into the [batch, tokens, dim] output. Tasks run in parallel on the kernels' worker pool
//! (`for_each_range`: candle's spinning barrier pool; rayon when `spin_pool` is switched off).

use candle_core::{CpuStorage, CustomOp1, CustomOp3, Layout, Result, Shape, Tensor};

use super::{contiguous_f32, for_each_range, gemm_f32, simd, GemmOutput, MatRef, OutPtr};

/// qkv: [batch, tokens, 3 * heads * head_dim] as the fused projection lays it out (q, k, v, each
/// heads x head_dim). rope: optional [tokens, head_dim] cos and sin tables, applied to q and k as
/// `layers::RopeTables::apply` does. Returns softmax(scale q k^T) v as [batch, tokens, heads * head_dim].
pub(crate) fn attention(qkv: &Tensor, heads: usize, scale: f32, rope: Option<(&Tensor, &Tensor)>) -> Result<Tensor> {
    let op = FusedAttention::checked(qkv, heads, scale, rope)?;
    match rope {
        None => qkv.apply_op1_no_bwd(&op),
        Some((cos, sin)) => qkv.apply_op3_no_bwd(cos, sin, &op),
    }
}

pub(super) struct FusedAttention {
    pub(super) heads: usize,
    pub(super) head_dim: usize,
    pub(super) scale: f32,
}

impl FusedAttention {
    /// The op for a fused qkv of `three_c` values per token (3 x heads x head dim).
    pub(super) fn for_width(three_c: usize, heads: usize, scale: f32) -> Result<Self> {
        if heads == 0 || !three_c.is_multiple_of(3 * heads) {
            candle_core::bail!("attention: last dim {three_c} is not 3 x {heads} heads");
        }
        Ok(FusedAttention {
            heads,
            head_dim: three_c / (3 * heads),
            scale,
        })
    }

    /// The op for qkv [batch, tokens, 3 * heads * head_dim] and optional [tokens, head_dim] tables.
    pub(super) fn checked(qkv: &Tensor, heads: usize, scale: f32, rope: Option<(&Tensor, &Tensor)>) -> Result<Self> {
        let (_, n, three_c) = qkv.dims3()?;
        let op = Self::for_width(three_c, heads, scale)?;
        if let Some((cos, sin)) = rope {
            if cos.dims() != [n, op.head_dim] || sin.dims() != [n, op.head_dim] || !op.head_dim.is_multiple_of(2) {
                candle_core::bail!(
                    "attention: rope tables {:?} do not fit {n} tokens x {}",
                    cos.dims(),
                    op.head_dim
                );
            }
        }
        Ok(op)
    }

    pub(super) fn run(
        &self,
        qkv: &CpuStorage,
        l: &Layout,
        rope: Option<(&[f32], &[f32])>,
    ) -> Result<(CpuStorage, Shape)> {
        let qkv = contiguous_f32(qkv, l, "attention")?;
        let (b, n, three_c) = l.shape().dims3()?;
        let out = attention_f32(qkv, b, n, self.heads, three_c / 3 / self.heads, self.scale, rope);
        Ok((CpuStorage::F32(out), Shape::from((b, n, three_c / 3))))
    }
}

impl CustomOp1 for FusedAttention {
    fn name(&self) -> &'static str {
        "fused-attention"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        self.run(s, l, None)
    }

    fn bwd(&self, qkv: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(self.backward(qkv, grad, None)?))
    }
}

impl CustomOp3 for FusedAttention {
    fn name(&self) -> &'static str {
        "fused-attention-rope"
    }

    fn cpu_fwd(
        &self,
        s: &CpuStorage,
        l: &Layout,
        cos: &CpuStorage,
        cos_l: &Layout,
        sin: &CpuStorage,
        sin_l: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let cos = contiguous_f32(cos, cos_l, "rope cos")?;
        let sin = contiguous_f32(sin, sin_l, "rope sin")?;
        self.run(s, l, Some((cos, sin)))
    }

    fn bwd(
        &self,
        qkv: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        Ok((Some(self.backward(qkv, grad, Some((cos, sin)))?), None, None))
    }
}

struct Scratch {
    q: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    scores: Vec<f32>,
    inv_sum: Vec<f32>,
}

fn attention_f32(
    qkv: &[f32],
    b: usize,
    n: usize,
    heads: usize,
    hd: usize,
    scale: f32,
    rope: Option<(&[f32], &[f32])>,
) -> Vec<f32> {
    let c = heads * hd;
    let mut out = GemmOutput::new(b * n * c);
    let out_ptr = out.ptr();
    for_each_range(b * heads, |tasks| {
        SCRATCH.with_borrow_mut(|s| {
            s.fit(n, hd);
            for task in tasks {
                one_head(s, qkv, out_ptr, task, n, heads, hd, scale, rope);
            }
        })
    });
    // SAFETY: the (batch, head) blocks tile the output and each task's second GEMM wrote its block.
    unsafe { out.assume_init() }
}

thread_local! {
    /// Per-thread buffers of one (batch, head) task, kept across calls.
    static SCRATCH: std::cell::RefCell<Scratch> = const { std::cell::RefCell::new(Scratch::empty()) };
}

impl Scratch {
    const fn empty() -> Self {
        Self {
            q: Vec::new(),
            k: Vec::new(),
            v: Vec::new(),
            scores: Vec::new(),
            inv_sum: Vec::new(),
        }
    }

    fn fit(&mut self, n: usize, hd: usize) {
        for (v, len) in [
            (&mut self.q, n * hd),
            (&mut self.k, n * hd),
            (&mut self.v, n * hd),
            (&mut self.scores, n * n),
            (&mut self.inv_sum, n),
        ] {
            v.resize(len, 0.0);
        }
    }
}

/// softmax(q k^T) v of one (batch, head) into its block of the output.
#[allow(clippy::too_many_arguments)]
fn one_head(
    s: &mut Scratch,
    qkv: &[f32],
    out_ptr: OutPtr,
    task: usize,
    n: usize,
    heads: usize,
    hd: usize,
    scale: f32,
    rope: Option<(&[f32], &[f32])>,
) {
    let c = heads * hd;
    {
        let (bi, hi) = (task / heads, task % heads);
        gather_head(
            HeadRows {
                q: &mut s.q,
                k: &mut s.k,
                v: &mut s.v,
            },
            qkv,
            bi * n,
            n,
            hi,
            heads,
            hd,
            scale,
            rope,
        );
        // scores = q k^T, [n, n] row-major; k^T is k read with swapped strides.
        let k_t = MatRef {
            ptr: s.k.as_ptr(),
            rs: 1,
            cs: hd as isize,
        };
        let (q, scores) = (MatRef::row_major(&s.q, hd), s.scores.as_mut_ptr());
        // SAFETY: q, k: n x hd and scores: n x n, all task-local.
        unsafe { gemm_f32(n, n, hd, scores, n, false, q, k_t, gemm::Parallelism::None) };
        for (row, inv) in s.scores.chunks_exact_mut(n).zip(s.inv_sum.iter_mut()) {
            *inv = 1.0 / simd::softmax_unnormalised(row);
        }
        // out block = p v, written in place with the row stride of the full output.
        let dst = out_ptr.at(bi * n * c + hi * hd);
        let (p, v) = (MatRef::row_major(&s.scores, n), MatRef::row_major(&s.v, hd));
        // SAFETY: this task's block of the output is rows bi*n.. (n of them) x columns hi*hd.. (hd).
        unsafe {
            gemm_f32(n, hd, n, dst, c, false, p, v, gemm::Parallelism::None);
            for (t, inv) in s.inv_sum.iter().enumerate() {
                std::slice::from_raw_parts_mut(dst.add(t * c), hd)
                    .iter_mut()
                    .for_each(|o| *o *= inv);
            }
        }
    }
}

/// One head's rows, each [n, head_dim] row-major: q (rotated and scaled), k (rotated), v.
pub(super) struct HeadRows<'a> {
    pub(super) q: &'a mut [f32],
    pub(super) k: &'a mut [f32],
    pub(super) v: &'a mut [f32],
}

/// Gathers head `hi` of tokens first..first + n from a fused qkv [.., 3 * heads * hd] into `out`,
/// with RoPE (when given: [n, hd] tables) on q and k and `scale` on q.
#[allow(clippy::too_many_arguments)]
pub(super) fn gather_head(
    out: HeadRows,
    qkv: &[f32],
    first: usize,
    n: usize,
    hi: usize,
    heads: usize,
    hd: usize,
    scale: f32,
    rope: Option<(&[f32], &[f32])>,
) {
    let c = heads * hd;
    for t in 0..n {
        let row = (first + t) * 3 * c + hi * hd;
        let (q, k, v) = (
            &qkv[row..row + hd],
            &qkv[row + c..row + c + hd],
            &qkv[row + 2 * c..row + 2 * c + hd],
        );
        let dst = t * hd..(t + 1) * hd;
        match rope {
            Some((cos, sin)) => {
                let (cos, sin) = (&cos[dst.clone()], &sin[dst.clone()]);
                rotate(&mut out.q[dst.clone()], q, cos, sin, scale);
                rotate(&mut out.k[dst.clone()], k, cos, sin, 1.0);
            }
            None => {
                out.q[dst.clone()].iter_mut().zip(q).for_each(|(o, x)| *o = x * scale);
                out.k[dst.clone()].copy_from_slice(k);
            }
        }
        out.v[dst].copy_from_slice(v);
    }
}

/// out = (x * cos + pair_swap(x) * sin) * scale, pairs (x0, x1) -> (-x1, x0).
fn rotate(out: &mut [f32], x: &[f32], cos: &[f32], sin: &[f32], scale: f32) {
    for i in (0..x.len()).step_by(2) {
        out[i] = (x[i] * cos[i] - x[i + 1] * sin[i]) * scale;
        out[i + 1] = (x[i + 1] * cos[i + 1] + x[i] * sin[i + 1]) * scale;
    }
}

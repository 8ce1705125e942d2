//! Inference-only CPU kernels: linear layers with their bias, residual and GELU fused into the GEMM's
//! output, multi-head attention as one op, and LayerNorm.
//!
//! candle runs each of these as a chain of ops, each a full pass over memory with a freshly zeroed
//! output: a linear layer is a GEMM then a bias pass then a residual pass; attention is a split, three
//! copies, RoPE as cat/neg/mul/add, a batched matmul (slow for many small per-head products), scale,
//! softmax, a second batched matmul and a transpose. docs/PERFORMANCE.md has the figures.
//!
//! These ops have no backward. `layers.rs` calls them only when nothing is tracked for autograd and
//! the tensors are f32 on the CPU, and `layers::tests` checks them against candle's composition.
//! Tracked tensors (training) go through `autograd`: the same loops as custom ops with backward
//! passes, checked gradient by gradient against the composition.

mod attention;
pub(crate) mod autograd;
pub(crate) mod bf16;
mod linear;
pub(crate) mod simd;

pub(crate) use attention::attention;
pub(crate) use linear::{linear, linear_gelu};

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// The kernels that `SURGWAM_DISABLE_KERNELS` (a comma-separated list of these names, or `all`) can
/// switch off, falling back to candle's ops: to rule a kernel out when chasing a numerical
/// difference, and for the before/after figures of docs/PERFORMANCE.md.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Kernel {
    Attention,
    Linear,
    LayerNorm,
    /// Frozen linear weights stored [in, out] (see `layers::Linear::from_tensors`).
    WeightLayout,
    /// The kernels' parallel loops, and every GEMM split by rows, on candle's spinning worker pool;
    /// off: rayon, with the GEMM's own threading for large products.
    SpinPool,
    /// The differentiable forms (`autograd`) for tracked tensors; off: candle's composed ops.
    Backward,
    /// The AVX-512 BF16 matmul of the bf16 path (`bf16`); off: candle's bf16 matmul.
    Bf16Gemm,
}

impl Kernel {
    const ALL: [Kernel; 7] = [
        Kernel::Attention,
        Kernel::Linear,
        Kernel::LayerNorm,
        Kernel::WeightLayout,
        Kernel::SpinPool,
        Kernel::Backward,
        Kernel::Bf16Gemm,
    ];

    /// Whether `all` switches it off: every kernel but the thread pool, which is not a kernel of its
    /// own (`all` meant these before the pool existed, and the figures of docs/PERFORMANCE.md keep it).
    fn in_all(self) -> bool {
        self != Kernel::SpinPool
    }

    pub(crate) fn name(self) -> &'static str {
        match self {
            Kernel::Attention => "attention",
            Kernel::Linear => "linear",
            Kernel::LayerNorm => "layer_norm",
            Kernel::WeightLayout => "weight_layout",
            Kernel::SpinPool => "spin_pool",
            Kernel::Backward => "backward",
            Kernel::Bf16Gemm => "bf16_gemm",
        }
    }
}

/// Whether `kernel` is on (the default) or listed in SURGWAM_DISABLE_KERNELS; read once.
pub(crate) fn enabled(kernel: Kernel) -> bool {
    static DISABLED: std::sync::OnceLock<Vec<Kernel>> = std::sync::OnceLock::new();
    let disabled = DISABLED.get_or_init(|| {
        let list = std::env::var("SURGWAM_DISABLE_KERNELS").unwrap_or_default();
        let names: Vec<&str> = list.split(',').map(str::trim).filter(|s| !s.is_empty()).collect();
        let off: Vec<Kernel> = Kernel::ALL
            .into_iter()
            .filter(|k| names.iter().any(|n| (*n == "all" && k.in_all()) || *n == k.name()))
            .collect();
        for n in &names {
            if *n != "all" && !Kernel::ALL.iter().any(|k| k.name() == *n) {
                tracing::warn!(name = %n, "SURGWAM_DISABLE_KERNELS: unknown kernel, ignored");
            }
        }
        if !off.is_empty() {
            tracing::info!(disabled = ?off, "kernels switched off by SURGWAM_DISABLE_KERNELS");
        }
        off
    });
    !disabled.contains(&kernel)
}

/// True when `t` can go through these kernels: f32 on the CPU and not tracked for autograd.
pub(crate) fn applies(t: &Tensor) -> bool {
    t.device().is_cpu() && t.dtype() == candle_core::DType::F32 && !t.track_op()
}

/// A contiguous copy of the transpose of a 2-D f32 CPU tensor, by cache-sized tiles on all threads
/// (candle's strided copy walks the source column by column: seconds for the ViT-L weights).
pub(crate) fn transpose_2d(t: &Tensor) -> Result<Tensor> {
    const TILE: usize = 32;
    let (r, c) = t.dims2()?;
    let t = t.contiguous()?;
    let out = with_cpu_f32(&t, "transpose", |src| {
        let mut out = vec![0f32; r * c];
        // Each task owns TILE output rows (source columns j0..j0+TILE) and walks the source in tiles.
        for_each_chunk_mut(&mut out, TILE * r, |tile, dst| {
            let j0 = tile * TILE;
            let cols = dst.len() / r;
            for i0 in (0..r).step_by(TILE) {
                for i in i0..(i0 + TILE).min(r) {
                    for dj in 0..cols {
                        dst[dj * r + i] = src[i * c + j0 + dj];
                    }
                }
            }
        });
        Ok(out)
    })?;
    Tensor::from_vec(out, (c, r), t.device())
}

/// LayerNorm over the last dim (biased variance, as PyTorch). x: [..., cols], weight and bias: `[cols]`.
pub(crate) fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f32) -> Result<Tensor> {
    x.apply_op3_no_bwd(weight, bias, &LayerNormOp { eps })
}

fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let data = s.as_slice::<f32>()?;
    match l.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => candle_core::bail!("{what}: input must be contiguous"),
    }
}

/// The f32 CPU data of a contiguous tensor, without a copy (ops that take more inputs than CustomOp3
/// carries; the step cache's hashes).
pub(crate) fn with_cpu_f32<T>(t: &Tensor, what: &str, f: impl FnOnce(&[f32]) -> Result<T>) -> Result<T> {
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        candle_core::Storage::Cpu(s) => f(contiguous_f32(s, layout, what)?),
        _ => candle_core::bail!("{what}: not on the CPU"),
    }
}

/// An output buffer that a GEMM (`read_dst = false`) writes in full, so zeroing it first would be a
/// wasted pass over memory.
struct GemmOutput(Vec<std::mem::MaybeUninit<f32>>);

impl GemmOutput {
    fn new(len: usize) -> Self {
        let mut v = Vec::with_capacity(len);
        // SAFETY: MaybeUninit needs no initialisation.
        unsafe { v.set_len(len) };
        Self(v)
    }

    fn ptr(&mut self) -> OutPtr {
        OutPtr(self.0.as_mut_ptr().cast())
    }

    /// SAFETY: every element must have been written.
    unsafe fn assume_init(self) -> Vec<f32> {
        let mut v = std::mem::ManuallyDrop::new(self.0);
        Vec::from_raw_parts(v.as_mut_ptr().cast(), v.len(), v.capacity())
    }
}

/// A pointer into an output that parallel tasks write disjoint parts of.
#[derive(Clone, Copy)]
struct OutPtr(*mut f32);
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

impl OutPtr {
    /// A method, not a field access, so that closures capture the whole (Sync) wrapper.
    fn at(self, offset: usize) -> *mut f32 {
        unsafe { self.0.add(offset) }
    }
}

/// A matrix operand of `gemm_f32`: where it starts and its row and column strides, in elements.
#[derive(Clone, Copy)]
struct MatRef {
    ptr: *const f32,
    rs: isize,
    cs: isize,
}

impl MatRef {
    fn row_major(data: &[f32], cols: usize) -> Self {
        Self {
            ptr: data.as_ptr(),
            rs: cols as isize,
            cs: 1,
        }
    }
}

/// dst[m, n] = a[m, k] b[k, n], or += with `accumulate`; dst is row-major with row stride `dst_rs`.
///
/// SAFETY: every operand must cover its shape with its strides, and dst must not alias a or b.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_f32(
    m: usize,
    n: usize,
    k: usize,
    dst: *mut f32,
    dst_rs: usize,
    accumulate: bool,
    a: MatRef,
    b: MatRef,
    parallelism: gemm::Parallelism,
) {
    gemm::gemm(
        m,
        n,
        k,
        dst,
        1,
        dst_rs as isize,
        accumulate,
        a.ptr,
        a.cs,
        a.rs,
        b.ptr,
        b.cs,
        b.rs,
        1.0,
        1.0,
        false,
        false,
        false,
        parallelism,
    );
}

/// Runs `f` on the ranges of 0..n split across the threads. On candle's barrier pool, whose workers
/// spin a while before they sleep: the many short parallel regions of a forward pass then start in
/// microseconds, where rayon's sleeping workers take a wake-up each (docs/PERFORMANCE.md: this halved
/// the tiny forecast). The calling thread takes a share, so no thread waits idle.
fn for_each_range(n: usize, f: impl Fn(std::ops::Range<usize>) + Sync + Send) {
    if enabled(Kernel::SpinPool) {
        candle_core::utils::barrier_pool().execute_chunked(n, f);
    } else {
        let chunk = n.div_ceil(candle_core::utils::get_num_threads().max(1) * 8).max(1);
        (0..n.div_ceil(chunk))
            .into_par_iter()
            .for_each(|c| f(c * chunk..((c + 1) * chunk).min(n)));
    }
}

/// Runs `f(i, chunk)` on each `chunk`-element piece of `out` (the last may be shorter), in parallel.
fn for_each_chunk_mut(out: &mut [f32], chunk: usize, f: impl Fn(usize, &mut [f32]) + Sync + Send) {
    let (len, ptr) = (out.len(), OutPtr(out.as_mut_ptr()));
    let chunk = chunk.max(1);
    for_each_range(len.div_ceil(chunk), |range| {
        for i in range {
            let n = chunk.min(len - i * chunk);
            // SAFETY: the pieces are disjoint and inside `out`, which outlives this call.
            f(i, unsafe { std::slice::from_raw_parts_mut(ptr.at(i * chunk), n) });
        }
    });
}

/// Rows per parallel task of the row-wise kernels: about 64k elements, enough work to amortise a
/// task and small enough to balance.
fn rows_per_task(cols: usize) -> usize {
    (65_536 / cols.max(1)).max(1)
}

struct LayerNormOp {
    eps: f32,
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "layer-norm"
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
        let x = contiguous_f32(x, xl, "layer_norm")?;
        let (w, b) = (
            contiguous_f32(w, wl, "layer_norm weight")?,
            contiguous_f32(b, bl, "layer_norm bias")?,
        );
        let cols = w.len();
        if b.len() != cols || xl.shape().dims().last() != Some(&cols) {
            candle_core::bail!(
                "layer_norm: weight {:?} / bias {:?} do not match x {:?}",
                wl.shape(),
                bl.shape(),
                xl.shape()
            );
        }
        let mut out = vec![0f32; x.len()];
        let chunk = rows_per_task(cols) * cols;
        for_each_chunk_mut(&mut out, chunk, |i, o| {
            simd::layer_norm_rows(o, &x[i * chunk..i * chunk + o.len()], w, b, self.eps)
        });
        Ok((CpuStorage::F32(out), xl.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        self.backward(x, w, b, grad)
    }
}

//! Linear layers as one GEMM with their epilogue: the output starts as residual + bias and the
//! product accumulates into it, or (with GELU) the product is written once and bias + GELU applied in
//! place, while it is the most recently written memory.

use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};

use super::{
    contiguous_f32, enabled, for_each_chunk_mut, for_each_range, gemm_f32, rows_per_task, simd, with_cpu_f32,
    GemmOutput, Kernel, MatRef, OutPtr,
};

/// x W^T + bias + residual. x: [rows, in], weight: [out, in] (PyTorch layout), bias: `[out]`,
/// residual: [rows, out].
pub(crate) fn linear(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>, residual: Option<&Tensor>) -> Result<Tensor> {
    let op = LinearOp {
        bias: bias.cloned(),
        residual: residual.map(|r| r.contiguous()).transpose()?,
        gelu: false,
    };
    x.contiguous()?.apply_op2_no_bwd(weight, &op)
}

/// gelu_erf(x W^T + bias), shapes as `linear`.
pub(crate) fn linear_gelu(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let op = LinearOp {
        bias: bias.cloned(),
        residual: None,
        gelu: true,
    };
    x.contiguous()?.apply_op2_no_bwd(weight, &op)
}

/// A [n, k] weight as the GEMM reads it: its data and the (row, column) strides of W^T [k, n].
/// The weight may be row-major [n, k] or the transposed view of a row-major [k, n] (see
/// `layers::Linear`, which stores inference weights that way).
pub(super) struct WeightView<'a> {
    pub(super) data: &'a [f32],
    pub(super) rs: isize,
    pub(super) cs: isize,
}

pub(super) fn weight_view<'a>(s: &'a CpuStorage, l: &Layout) -> Result<WeightView<'a>> {
    let (n, k) = l.shape().dims2()?;
    let data = s.as_slice::<f32>()?;
    let start = l.start_offset();
    let (rs, cs) = match l.stride() {
        [s0, 1] if *s0 == k => (1, k as isize),
        [1, s1] if *s1 == n => (n as isize, 1),
        other => candle_core::bail!("linear: weight strides {other:?} are neither [n, k] nor its transpose"),
    };
    match data.get(start..start + n * k) {
        Some(data) => Ok(WeightView { data, rs, cs }),
        None => candle_core::bail!("linear: weight storage shorter than its shape"),
    }
}

struct LinearOp {
    bias: Option<Tensor>,
    residual: Option<Tensor>,
    gelu: bool,
}

impl LinearOp {
    fn bias_vec(&self, n: usize) -> Result<Option<Vec<f32>>> {
        match &self.bias {
            None => Ok(None),
            Some(b) => with_cpu_f32(b, "linear bias", |b| {
                if b.len() != n {
                    candle_core::bail!("linear: bias of {} for {n} outputs", b.len());
                }
                Ok(Some(b.to_vec()))
            }),
        }
    }

    /// residual + bias, residual, bias broadcast, or None (nothing to start from).
    fn prefill(&self, rows: usize, n: usize, bias: Option<&[f32]>) -> Result<Option<Vec<f32>>> {
        let mut out = match &self.residual {
            Some(r) => {
                if r.dims() != [rows, n] {
                    candle_core::bail!("linear: residual {:?} is not [{rows}, {n}]", r.dims());
                }
                with_cpu_f32(r, "linear residual", |r| Ok(r.to_vec()))?
            }
            None => return Ok(bias.map(|b| b.repeat(rows))),
        };
        if let Some(b) = bias {
            for_each_chunk_mut(&mut out, rows_per_task(n) * n, |_, rows| {
                for row in rows.chunks_exact_mut(n) {
                    row.iter_mut().zip(b).for_each(|(o, b)| *o += b);
                }
            });
        }
        Ok(Some(out))
    }
}

impl CustomOp2 for LinearOp {
    fn name(&self) -> &'static str {
        "linear"
    }

    fn cpu_fwd(&self, x: &CpuStorage, xl: &Layout, w: &CpuStorage, wl: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, w) = (contiguous_f32(x, xl, "linear x")?, weight_view(w, wl)?);
        let (rows, k) = xl.shape().dims2()?;
        let (n, k2) = wl.shape().dims2()?;
        if k != k2 {
            candle_core::bail!("linear: x {:?} does not fit weight {:?}", xl.shape(), wl.shape());
        }
        let bias = self.bias_vec(n)?;
        let out = if self.gelu {
            let mut out = GemmOutput::new(rows * n);
            gemm_into(out.ptr().0, false, x, &w, rows, k, n)?;
            // SAFETY: the GEMM wrote every element.
            let mut out = unsafe { out.assume_init() };
            let bias = bias.unwrap_or_else(|| vec![0.0; n]);
            for_each_chunk_mut(&mut out, rows_per_task(n) * n, |_, rows| {
                simd::bias_gelu_in_place(rows, &bias)
            });
            out
        } else {
            gemm_onto(self.prefill(rows, n, bias.as_deref())?, x, &w, rows, k, n)?
        };
        Ok((CpuStorage::F32(out), Shape::from((rows, n))))
    }
}

/// With the spin pool switched off (`SURGWAM_DISABLE_KERNELS=spin_pool`), products from this many
/// multiply-adds use the GEMM's own rayon threading, smaller ones the row split on rayon.
const RAYON_GEMM_FROM_MACS: usize = 256 << 20;

/// x[rows, k] w[n, k]^T added onto `prefill` ([rows, n]: a bias repeated per row, a residual), or
/// into a fresh buffer that the GEMM writes in full when there is none.
pub(super) fn gemm_onto(
    prefill: Option<Vec<f32>>,
    x: &[f32],
    w: &WeightView,
    rows: usize,
    k: usize,
    n: usize,
) -> Result<Vec<f32>> {
    match prefill {
        Some(mut out) => {
            gemm_into(out.as_mut_ptr(), true, x, w, rows, k, n)?;
            Ok(out)
        }
        None => {
            let mut out = GemmOutput::new(rows * n);
            gemm_into(out.ptr().0, false, x, w, rows, k, n)?;
            // SAFETY: the GEMM wrote every element.
            Ok(unsafe { out.assume_init() })
        }
    }
}

/// dst[rows, n] (+)= x[rows, k] w[n, k]^T on candle's thread count.
pub(super) fn gemm_into(
    dst: *mut f32,
    accumulate: bool,
    x: &[f32],
    w: &WeightView,
    rows: usize,
    k: usize,
    n: usize,
) -> Result<()> {
    if x.len() < rows * k || w.data.len() < n * k {
        candle_core::bail!("linear: inputs shorter than their shapes");
    }
    let threads = candle_core::utils::get_num_threads().max(1);
    let dst = OutPtr(dst);
    let spin_pool = enabled(Kernel::SpinPool);
    let own_threading = !spin_pool && rows * n * k >= RAYON_GEMM_FROM_MACS;
    if threads == 1 || rows < 2 * threads || own_threading {
        let parallelism = if threads > 1 && !spin_pool {
            gemm::Parallelism::Rayon(threads)
        } else {
            gemm::Parallelism::None
        };
        // SAFETY: x covers rows x k and w covers n x k (checked above); dst covers rows x n (callers).
        unsafe { gemm_rows(dst, accumulate, x, w, 0..rows, k, n, parallelism) };
        return Ok(());
    }
    // One single-threaded GEMM per thread on its share of the rows.
    let share = rows.div_ceil(threads);
    for_each_range(threads, |ts| {
        for t in ts {
            let r = (t * share).min(rows)..((t + 1) * share).min(rows);
            // SAFETY: as above; the row ranges are disjoint.
            unsafe { gemm_rows(dst, accumulate, x, w, r, k, n, gemm::Parallelism::None) };
        }
    });
    Ok(())
}

/// The rows `r` of dst (+)= x w^T.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_rows(
    dst: OutPtr,
    accumulate: bool,
    x: &[f32],
    w: &WeightView,
    r: std::ops::Range<usize>,
    k: usize,
    n: usize,
    parallelism: gemm::Parallelism,
) {
    if r.is_empty() {
        return;
    }
    let b = MatRef {
        ptr: w.data.as_ptr(),
        rs: w.rs,
        cs: w.cs,
    };
    let a = MatRef::row_major(&x[r.start * k..], k);
    gemm_f32(r.len(), n, k, dst.at(r.start * n), n, accumulate, a, b, parallelism);
}

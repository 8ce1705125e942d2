//! Inference-only CPU kernels: fused multi-head attention and fused bias + exact GELU.
//!
//! candle composes attention from a dozen ops (split, three copies, RoPE as cat/neg/mul/add, a batched
//! matmul per head, scale, softmax, a second batched matmul, transpose), each a full pass over memory,
//! and its batched matmul is slow for the many small per-head products (docs/PERFORMANCE.md). Here one
//! task per (batch, head) gathers its q/k/v rows with RoPE and the scale applied, runs two
//! single-threaded GEMMs with a softmax in between, and writes straight into the [batch, tokens, dim]
//! output. Tasks run in parallel on rayon.
//!
//! These ops have no backward. `layers.rs` calls them only when nothing is tracked for autograd and
//! the tensors are f32 on the CPU; training keeps the differentiable composition, and
//! `layers::tests` checks that the two agree.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// True when `t` can go through these kernels: f32 on the CPU and not tracked for autograd.
pub fn applies(t: &Tensor) -> bool {
    t.device().is_cpu() && t.dtype() == candle_core::DType::F32 && !t.track_op()
}

/// qkv: [batch, tokens, 3 * heads * head_dim] as the fused projection lays it out (q, k, v, each
/// heads x head_dim). rope: optional [tokens, head_dim] cos and sin tables, applied to q and k as
/// `layers::RopeTables::apply` does. Returns softmax(scale q k^T) v as [batch, tokens, heads * head_dim].
pub fn attention(qkv: &Tensor, heads: usize, scale: f32, rope: Option<(&Tensor, &Tensor)>) -> Result<Tensor> {
    let (_, n, three_c) = qkv.dims3()?;
    if heads == 0 || three_c % (3 * heads) != 0 {
        candle_core::bail!("attention: last dim {three_c} is not 3 x {heads} heads");
    }
    let op = FusedAttention {
        heads,
        head_dim: three_c / (3 * heads),
        scale,
    };
    match rope {
        None => qkv.apply_op1_no_bwd(&op),
        Some((cos, sin)) => {
            if cos.dims() != [n, op.head_dim] || sin.dims() != [n, op.head_dim] || op.head_dim % 2 != 0 {
                candle_core::bail!(
                    "attention: rope tables {:?} do not fit {n} tokens x {}",
                    cos.dims(),
                    op.head_dim
                );
            }
            qkv.apply_op3_no_bwd(cos, sin, &op)
        }
    }
}

/// GELU(x + bias) with the exact (erf) GELU. x: [..., cols], bias: [cols].
pub fn bias_gelu_erf(x: &Tensor, bias: &Tensor) -> Result<Tensor> {
    x.apply_op2_no_bwd(bias, &BiasGelu)
}

struct FusedAttention {
    heads: usize,
    head_dim: usize,
    scale: f32,
}

fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let data = s.as_slice::<f32>()?;
    match l.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => candle_core::bail!("{what}: input must be contiguous"),
    }
}

impl FusedAttention {
    fn run(&self, qkv: &CpuStorage, l: &Layout, rope: Option<(&[f32], &[f32])>) -> Result<(CpuStorage, Shape)> {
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
}

/// A pointer to the output that tasks write disjoint (row, head) blocks of.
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
    let mut out = vec![0f32; b * n * c];
    let out_ptr = OutPtr(out.as_mut_ptr());
    let new_scratch = || Scratch {
        q: vec![0.0; n * hd],
        k: vec![0.0; n * hd],
        v: vec![0.0; n * hd],
        scores: vec![0.0; n * n],
        inv_sum: vec![0.0; n],
    };
    (0..b * heads).into_par_iter().for_each_init(new_scratch, |s, task| {
        let (bi, hi) = (task / heads, task % heads);
        for t in 0..n {
            let row = (bi * n + t) * 3 * c + hi * hd;
            let (q, k, v) = (
                &qkv[row..row + hd],
                &qkv[row + c..row + c + hd],
                &qkv[row + 2 * c..row + 2 * c + hd],
            );
            let dst = t * hd..(t + 1) * hd;
            match rope {
                Some((cos, sin)) => {
                    let (cos, sin) = (&cos[dst.clone()], &sin[dst.clone()]);
                    rotate(&mut s.q[dst.clone()], q, cos, sin, scale);
                    rotate(&mut s.k[dst.clone()], k, cos, sin, 1.0);
                }
                None => {
                    s.q[dst.clone()].iter_mut().zip(q).for_each(|(o, x)| *o = x * scale);
                    s.k[dst.clone()].copy_from_slice(k);
                }
            }
            s.v[dst].copy_from_slice(v);
        }
        // scores = q k^T, [n, n] row-major; k^T is read through strides.
        unsafe {
            gemm::gemm(
                n,
                n,
                hd,
                s.scores.as_mut_ptr(),
                1,
                n as isize,
                false,
                s.q.as_ptr(),
                1,
                hd as isize,
                s.k.as_ptr(),
                hd as isize,
                1,
                0.0,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::None,
            );
        }
        for (row, inv) in s.scores.chunks_exact_mut(n).zip(s.inv_sum.iter_mut()) {
            *inv = 1.0 / simd::softmax_unnormalised(row);
        }
        // out block = p v, written in place with the row stride of the full output.
        let dst = out_ptr.at(bi * n * c + hi * hd);
        unsafe {
            gemm::gemm(
                n,
                hd,
                n,
                dst,
                1,
                c as isize,
                false,
                s.scores.as_ptr(),
                1,
                n as isize,
                s.v.as_ptr(),
                1,
                hd as isize,
                0.0,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::None,
            );
            for (t, inv) in s.inv_sum.iter().enumerate() {
                std::slice::from_raw_parts_mut(dst.add(t * c), hd)
                    .iter_mut()
                    .for_each(|o| *o *= inv);
            }
        }
    });
    out
}

/// out = (x * cos + pair_swap(x) * sin) * scale, pairs (x0, x1) -> (-x1, x0).
fn rotate(out: &mut [f32], x: &[f32], cos: &[f32], sin: &[f32], scale: f32) {
    for i in (0..x.len()).step_by(2) {
        out[i] = (x[i] * cos[i] - x[i + 1] * sin[i]) * scale;
        out[i + 1] = (x[i + 1] * cos[i + 1] + x[i] * sin[i + 1]) * scale;
    }
}

struct BiasGelu;

impl CustomOp2 for BiasGelu {
    fn name(&self) -> &'static str {
        "bias-gelu-erf"
    }

    fn cpu_fwd(&self, x: &CpuStorage, xl: &Layout, bias: &CpuStorage, bl: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(x, xl, "bias_gelu_erf")?;
        let bias = contiguous_f32(bias, bl, "bias_gelu_erf bias")?;
        let cols = bias.len();
        if bl.shape().rank() != 1 || xl.shape().dims().last() != Some(&cols) {
            candle_core::bail!("bias_gelu_erf: bias {:?} does not match x {:?}", bl.shape(), xl.shape());
        }
        let mut out = vec![0f32; x.len()];
        // About 64k elements per task: enough work to amortise the task, small enough to balance.
        let rows = (65_536 / cols.max(1)).max(1);
        out.par_chunks_mut(rows * cols)
            .zip(x.par_chunks(rows * cols))
            .for_each(|(o, x)| simd::bias_gelu_rows(o, x, bias));
        Ok((CpuStorage::F32(out), xl.shape().clone()))
    }
}

/// Element-wise math written so that LLVM vectorises it, compiled once per instruction set and chosen
/// at run time (the binary stays portable: no target-cpu flag).
mod simd {
    /// Defines `pub fn $name` that runs `$body` compiled for AVX-512, else AVX2 + FMA, else the baseline.
    macro_rules! dispatched {
        ($(#[$doc:meta])* $name:ident ( $($arg:ident : $ty:ty),* ) -> $ret:ty = $body:ident) => {
            $(#[$doc])*
            pub fn $name($($arg: $ty),*) -> $ret {
                #[cfg(target_arch = "x86_64")]
                {
                    #[target_feature(enable = "avx512f,avx2,fma")]
                    unsafe fn avx512($($arg: $ty),*) -> $ret {
                        $body($($arg),*)
                    }
                    #[target_feature(enable = "avx2,fma")]
                    unsafe fn avx2($($arg: $ty),*) -> $ret {
                        $body($($arg),*)
                    }
                    if std::arch::is_x86_feature_detected!("avx512f") {
                        return unsafe { avx512($($arg),*) };
                    }
                    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                        return unsafe { avx2($($arg),*) };
                    }
                }
                $body($($arg),*)
            }
        };
    }

    dispatched!(
        /// row <- exp(row - max(row)); returns the sum.
        softmax_unnormalised(row: &mut [f32]) -> f32 = softmax_body
    );
    dispatched!(
        /// out = gelu_erf(x + bias), row by row; bias has the row length.
        bias_gelu_rows(out: &mut [f32], x: &[f32], bias: &[f32]) -> () = bias_gelu_body
    );

    /// Lanes for reductions: floating-point adds are not reassociated by the compiler, so a plain fold
    /// runs one element at a time; sixteen independent accumulators vectorise.
    const LANES: usize = 16;

    #[inline(always)]
    fn softmax_body(row: &mut [f32]) -> f32 {
        let mut lanes = [f32::NEG_INFINITY; LANES];
        let mut chunks = row.chunks_exact(LANES);
        for c in &mut chunks {
            for (m, &x) in lanes.iter_mut().zip(c) {
                *m = if x > *m { x } else { *m };
            }
        }
        let max = chunks
            .remainder()
            .iter()
            .chain(&lanes)
            .fold(f32::NEG_INFINITY, |m, &x| m.max(x));
        for x in row.iter_mut() {
            *x = exp(*x - max);
        }
        let mut lanes = [0f32; LANES];
        let mut chunks = row.chunks_exact(LANES);
        for c in &mut chunks {
            for (s, &x) in lanes.iter_mut().zip(c) {
                *s += x;
            }
        }
        chunks.remainder().iter().chain(&lanes).sum()
    }

    #[inline(always)]
    fn bias_gelu_body(out: &mut [f32], x: &[f32], bias: &[f32]) {
        for (o, x) in out.chunks_exact_mut(bias.len()).zip(x.chunks_exact(bias.len())) {
            for ((o, &x), &b) in o.iter_mut().zip(x).zip(bias) {
                *o = gelu_erf(x + b);
            }
        }
    }

    /// e^x to about 1 ulp (Cephes expf): x = n ln2 + r, 2^n from the exponent bits, e^r by a
    /// degree-7 polynomial. Inputs are clamped to where 2^n is a normal float: below, the result
    /// is 1.2e-38 rather than smaller (nothing here needs less).
    #[inline(always)]
    pub fn exp(x: f32) -> f32 {
        const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding it rounds to an integer
        let x = x.clamp(-87.33, 88.0); // 2^n stays a normal float
        let t = x * std::f32::consts::LOG2_E + ROUND;
        let n = t - ROUND;
        let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
        let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
            + 1.666_666_5e-1)
            * r
            + 5.000_000_1e-1;
        let e = (p * r * r + r) + 1.0;
        let n = t.to_bits().wrapping_sub(ROUND.to_bits()) as i32;
        e * f32::from_bits(((n + 127) << 23) as u32)
    }

    /// 0.5 x (1 + erf(x / sqrt 2)), erf by Abramowitz & Stegun 7.1.26 (absolute error below 1.5e-7),
    /// written so that the negative tail is a product, not a cancellation.
    #[inline(always)]
    pub fn gelu_erf(x: f32) -> f32 {
        let a = x.abs() * std::f32::consts::FRAC_1_SQRT_2;
        let t = 1.0 / (1.0 + 0.327_591_1 * a);
        let poly = ((((1.061_405_4 * t - 1.453_152_1) * t + 1.421_413_8) * t - 0.284_496_74) * t + 0.254_829_6) * t;
        let tail = poly * exp(-a * a); // 1 - erf(|x| / sqrt 2)
        let one_plus_erf = if x >= 0.0 { 2.0 - tail } else { tail };
        0.5 * x * one_plus_erf
    }
}

#[cfg(test)]
mod tests {
    use super::simd::{exp, gelu_erf};

    #[test]
    fn exp_matches_std_to_a_few_ulp() {
        let mut worst = 0f32;
        for i in -87_300..88_000 {
            let x = i as f32 * 1e-3;
            let (a, b) = (exp(x), x.exp());
            worst = worst.max((a - b).abs() / b);
        }
        assert!(worst < 4e-7, "worst relative error {worst}");
        assert_eq!(exp(0.0), 1.0);
        assert!(exp(-1e4) >= 0.0 && exp(-1e4) < 1e-37);
    }

    /// Against candle's own exact GELU (libm erf), an independent implementation.
    #[test]
    fn gelu_matches_candles_exact_gelu() {
        let xs: Vec<f32> = (-12_000..12_000).map(|i| i as f32 * 1e-3).collect();
        let reference: Vec<f32> = candle_core::Tensor::new(xs.as_slice(), &candle_core::Device::Cpu)
            .unwrap()
            .gelu_erf()
            .unwrap()
            .to_vec1()
            .unwrap();
        let worst = xs
            .iter()
            .zip(&reference)
            .map(|(&x, &r)| (gelu_erf(x) - r).abs())
            .fold(0f32, f32::max);
        assert!(worst < 1e-6, "worst absolute error {worst}");
    }
}

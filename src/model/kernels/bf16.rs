//! The bf16 matmul of the reduced-precision path (`--dtype bf16`) on x86-64 CPUs with AVX-512 BF16
//! (`vdpbf16ps`: 32 bf16 products summed pairwise into 16 f32 lanes per instruction, twice the
//! multiply-adds of an f32 FMA).
//!
//! candle's CPU bf16 matmul widens to f32 element by element and is slower than its f32 one
//! (docs/PERFORMANCE.md, "bf16"). Here a linear layer's bf16 weight is packed once, when the layer is
//! built, into panels of 16 output columns whose k-pairs sit side by side as `vdpbf16ps` reads them;
//! each call rounds the f32 input to bf16 pairs once and accumulates in f32. The result is f32,
//! never rounded to bf16 (candle's bf16 product is), so this path is a little closer to f32 than
//! candle's.
//!
//! Which path runs is `path()`. A CPU without bf16 matmul units gets f32: candle's bf16 product there
//! widens every element back to f32 and is slower than f32 itself, so `--dtype bf16` would only cost
//! time (`crate::device::Precision::resolve`; `SURGWAM_BF16=emulate` runs candle's product anyway, for
//! accuracy studies). AMX tiles (`amx_bf16`) would be the next path: `amx()` detects them and asks the
//! kernel for their state, but no kernel for them exists yet, and docs/PERFORMANCE.md says so.

use candle_core::{Result, Tensor};

use super::{for_each_range, OutPtr};

/// Output columns per panel: one 512-bit register of f32.
const PANEL: usize = 16;
/// Rows per register tile; with two panels that is 16 accumulators, plus two panel loads and a
/// broadcast, in the 32 registers of AVX-512.
const ROWS: usize = 8;
/// Rows of one parallel task: a task walks them over the same two panels, which stay in L2.
const TASK_ROWS: usize = 64;

/// The bf16 matmul in use, for logs, `/info` and the bench report.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Bf16Path {
    /// This module's kernel.
    Avx512Bf16,
    /// candle's bf16 matmul, which widens to f32: only when `SURGWAM_BF16=emulate` asks for it on a
    /// CPU without AVX-512 BF16 (or with the kernel switched off).
    Candle,
    /// No bf16 matmul units here: a bf16 request runs in f32 (`Precision::resolve`).
    F32,
}

impl Bf16Path {
    pub(crate) fn name(self) -> &'static str {
        match self {
            Bf16Path::Avx512Bf16 => "avx512_bf16",
            Bf16Path::Candle => "candle (bf16 widened to f32)",
            Bf16Path::F32 => "f32 (no AMX or AVX-512 BF16 here)",
        }
    }
}

/// Detected once: AVX-512 BF16 when the CPU has it and `SURGWAM_DISABLE_KERNELS` leaves `bf16_gemm`
/// on; otherwise candle's widened product if `SURGWAM_BF16=emulate`, and f32 if not.
pub(crate) fn path() -> Bf16Path {
    static PATH: std::sync::OnceLock<Bf16Path> = std::sync::OnceLock::new();
    *PATH.get_or_init(|| {
        let emulate = std::env::var("SURGWAM_BF16").is_ok_and(|v| v.trim() == "emulate");
        let path = choose_path(
            cpu_has_avx512_bf16() && super::enabled(super::Kernel::Bf16Gemm),
            emulate,
        );
        let amx = amx();
        tracing::debug!(path = path.name(), amx = amx.name(), "bf16 matmul");
        if amx == Amx::Granted {
            tracing::warn!(
                path = path.name(),
                "this CPU has AMX tiles (tile state granted), but surgwam has no AMX kernel yet"
            );
        }
        path
    })
}

/// The rule of `path`, apart from the machine: the kernel where it can run, else candle's widened
/// product only when asked for, else f32.
fn choose_path(kernel_runs: bool, emulate: bool) -> Bf16Path {
    match (kernel_runs, emulate) {
        (true, _) => Bf16Path::Avx512Bf16,
        (false, true) => Bf16Path::Candle,
        (false, false) => Bf16Path::F32,
    }
}

fn cpu_has_avx512_bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// AMX on this CPU: absent (CPUID has no AMX-TILE and AMX-BF16), present but its tile state refused
/// by the kernel, or usable.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Amx {
    Absent,
    Denied,
    Granted,
}

impl Amx {
    pub(crate) fn name(self) -> &'static str {
        match self {
            Amx::Absent => "absent",
            Amx::Denied => "present, tile state refused by the kernel",
            Amx::Granted => "present, tile state granted (no AMX kernel yet)",
        }
    }
}

/// Detected once. On Linux a process must ask for the AMX tile state (`XTILEDATA`, 8 KiB a thread)
/// before its first tile instruction: `arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`, then
/// `ARCH_GET_XCOMP_PERM` confirms it.
pub(crate) fn amx() -> Amx {
    static AMX: std::sync::OnceLock<Amx> = std::sync::OnceLock::new();
    *AMX.get_or_init(detect_amx)
}

#[allow(unused_unsafe)] // __cpuid is an unsafe fn in older std and a safe one in newer
fn detect_amx() -> Amx {
    #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
    {
        use std::arch::x86_64::{__cpuid, __cpuid_count};
        // CPUID.(EAX=7, ECX=0):EDX bit 22 is AMX-BF16, bit 24 AMX-TILE.
        let max_leaf = unsafe { __cpuid(0) }.eax;
        if max_leaf < 7 {
            return Amx::Absent;
        }
        let edx = unsafe { __cpuid_count(7, 0) }.edx;
        if edx & (1 << 22) == 0 || edx & (1 << 24) == 0 {
            return Amx::Absent;
        }
        const ARCH_GET_XCOMP_PERM: libc::c_long = 0x1022;
        const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
        const XFEATURE_XTILEDATA: libc::c_long = 18;
        // SAFETY: both calls only read or set this process's permission mask; `mask` outlives them.
        let requested = unsafe { libc::syscall(libc::SYS_arch_prctl, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) };
        let mut mask: u64 = 0;
        let got = unsafe { libc::syscall(libc::SYS_arch_prctl, ARCH_GET_XCOMP_PERM, &mut mask as *mut u64) };
        if requested == 0 && got == 0 && mask & (1 << XFEATURE_XTILEDATA) != 0 {
            Amx::Granted
        } else {
            Amx::Denied
        }
    }
    #[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
    {
        Amx::Absent
    }
}

/// A [n, k] weight rounded to bf16 and packed for the kernel: for each panel of 16 output columns,
/// for each k-pair, the 16 columns' (w[c][2i], w[c][2i + 1]) as one u32 each (low half first, as
/// `vdpbf16ps` pairs them). Columns past n and the k past an odd k are zeros.
#[derive(Debug)]
pub(crate) struct PackedBf16 {
    n: usize,
    k: usize,
    data: Vec<u32>,
}

impl PackedBf16 {
    /// From a 2-D weight [n, k] of any float dtype (rounded to bf16 to nearest even).
    pub(crate) fn new(weight: &Tensor) -> Result<Self> {
        let (n, k) = weight.dims2()?;
        let w: Vec<u16> = weight
            .to_dtype(candle_core::DType::BF16)?
            .flatten_all()?
            .to_vec1::<half::bf16>()?
            .into_iter()
            .map(half::bf16::to_bits)
            .collect();
        let pairs = k.div_ceil(2);
        let mut data = vec![0u32; n.div_ceil(PANEL) * pairs * PANEL];
        for c in 0..n {
            let (panel, lane) = (c / PANEL, c % PANEL);
            let row = &w[c * k..(c + 1) * k];
            for i in 0..pairs {
                let lo = row[2 * i] as u32;
                let hi = row.get(2 * i + 1).map_or(0, |&v| v as u32);
                data[(panel * pairs + i) * PANEL + lane] = lo | hi << 16;
            }
        }
        Ok(Self { n, k, data })
    }

    /// x [rows, k] (f32, on the CPU) times the weight's transpose: [rows, n] f32; `linear` without
    /// an epilogue.
    pub(crate) fn matmul_t(&self, x: &Tensor) -> Result<Tensor> {
        self.linear(x, None, false, None)
    }

    /// `gelu_erf(x W^T + bias)`, or `x W^T + bias + residual`: the linear layer with its epilogue
    /// applied in place on the product while it is the most recently written memory (as the f32
    /// kernels of `linear.rs` do). bias `[n]`, residual `[rows, n]`, both f32.
    pub(crate) fn linear(
        &self,
        x: &Tensor,
        bias: Option<&Tensor>,
        gelu: bool,
        residual: Option<&Tensor>,
    ) -> Result<Tensor> {
        let (rows, k) = x.dims2()?;
        if k != self.k {
            candle_core::bail!("bf16 linear: input width {k}, weight width {}", self.k);
        }
        if path() != Bf16Path::Avx512Bf16 {
            candle_core::bail!(
                "bf16 linear: the AVX-512 BF16 kernel is not available here ({})",
                path().name()
            );
        }
        let n = self.n;
        let bias = match bias {
            Some(b) => super::with_cpu_f32(b, "bf16 linear bias", |b| match b.len() == n {
                true => Ok(Some(b.to_vec())),
                false => candle_core::bail!("bf16 linear: bias of {} for {n} outputs", b.len()),
            })?,
            None => None,
        };
        let x = x.contiguous()?;
        let mut out = super::with_cpu_f32(&x, "bf16 linear", |x| Ok(self.run(x, rows)))?;
        let chunk = super::rows_per_task(n) * n;
        if gelu {
            let zeros = vec![0.0; if bias.is_none() { n } else { 0 }];
            let b = bias.as_deref().unwrap_or(&zeros);
            super::for_each_chunk_mut(&mut out, chunk, |_, o| super::simd::bias_gelu_in_place(o, b));
        }
        let residual = match residual {
            Some(r) if r.dims() == [rows, n] => Some(r.contiguous()?),
            Some(r) => candle_core::bail!("bf16 linear: residual {:?} is not [{rows}, {n}]", r.dims()),
            None => None,
        };
        // GELU has taken the bias already.
        let bias = bias.filter(|_| !gelu);
        let add = |out: &mut [f32], r: Option<&[f32]>| {
            super::for_each_chunk_mut(out, chunk, |i, o| {
                for (row, o) in o.chunks_mut(n).enumerate() {
                    if let Some(b) = &bias {
                        o.iter_mut().zip(b).for_each(|(v, b)| *v += b);
                    }
                    if let Some(r) = r {
                        let at = i * chunk + row * n;
                        o.iter_mut().zip(&r[at..at + n]).for_each(|(v, r)| *v += r);
                    }
                }
            })
        };
        match &residual {
            Some(r) => super::with_cpu_f32(r, "bf16 linear residual", |r| {
                add(&mut out, Some(r));
                Ok(())
            })?,
            None if bias.is_some() => add(&mut out, None),
            None => {}
        }
        Tensor::from_vec(out, (rows, n), &candle_core::Device::Cpu)
    }

    fn run(&self, x: &[f32], rows: usize) -> Vec<f32> {
        let (n, k, pairs) = (self.n, self.k, self.k.div_ceil(2));
        // The input as bf16 pairs, rounded once.
        let mut xb = vec![0u32; rows * pairs];
        for (r, dst) in xb.chunks_mut(pairs).enumerate() {
            let src = &x[r * k..(r + 1) * k];
            // 32 values at a time in the vector unit; in memory order, bf16 pairs are already the
            // (low, high) halves of a u32.
            let whole = k / 32;
            // SAFETY: path() checked the CPU; the loop stays inside `src` and `dst`.
            unsafe { avx512::round_to_bf16(src.as_ptr(), dst.as_mut_ptr(), whole) };
            for (i, d) in dst.iter_mut().enumerate().skip(whole * 16) {
                let lo = half::bf16::from_f32(src[2 * i]).to_bits() as u32;
                let hi = src
                    .get(2 * i + 1)
                    .map_or(0, |&v| half::bf16::from_f32(v).to_bits() as u32);
                *d = lo | hi << 16;
            }
        }
        let mut out = vec![0f32; rows * n];
        let col_blocks = n.div_ceil(2 * PANEL);
        let row_blocks = rows.div_ceil(TASK_ROWS);
        let dst = OutPtr(out.as_mut_ptr());
        let xb = &xb;
        for_each_range(col_blocks * row_blocks, |tasks| {
            for t in tasks {
                let (cb, rb) = (t / row_blocks, t % row_blocks);
                let c0 = cb * 2 * PANEL;
                let r_end = ((rb + 1) * TASK_ROWS).min(rows);
                let mut r0 = rb * TASK_ROWS;
                while r0 < r_end {
                    let r = ROWS.min(r_end - r0);
                    // SAFETY: path() checked the CPU; the tile reads rows r0..r0 + r of xb and the
                    // panels of columns c0.., and writes only its own rows and columns of `out`.
                    unsafe { self.tile(xb.as_ptr().add(r0 * pairs), r, c0, dst.at(r0 * n + c0)) };
                    r0 += r;
                }
            }
        });
        out
    }

    /// One tile: `r` rows from `xb` against the (one or two) panels from column `c0`.
    unsafe fn tile(&self, xb: *const u32, r: usize, c0: usize, out: *mut f32) {
        let cols = (self.n - c0).min(2 * PANEL);
        macro_rules! dispatch {
            ($($r:literal)*) => {
                match (r, cols > PANEL) {
                    $(($r, true) => avx512::tile::<$r, 2>(self, xb, c0, out, cols),
                      ($r, false) => avx512::tile::<$r, 1>(self, xb, c0, out, cols),)*
                    _ => unreachable!("a tile has 1 to {ROWS} rows"),
                }
            };
        }
        dispatch!(1 2 3 4 5 6 7 8)
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{PackedBf16, PANEL};
    use std::arch::x86_64::*;

    /// Rounds `blocks` x 32 f32 from `src` to bf16 (nearest even), written in order to `dst`.
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub(super) unsafe fn round_to_bf16(src: *const f32, dst: *mut u32, blocks: usize) {
        for b in 0..blocks {
            let lo = _mm512_loadu_ps(src.add(32 * b));
            let hi = _mm512_loadu_ps(src.add(32 * b + 16));
            // The second operand fills the low 16 bf16, the first the high 16.
            let v: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(hi, lo));
            _mm512_storeu_si512(dst.add(16 * b).cast(), v);
        }
    }

    /// `R` rows times `P` panels (16 f32 accumulators at most), over every k-pair; stores the
    /// first `cols` columns (the last panel may be partial).
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub(super) unsafe fn tile<const R: usize, const P: usize>(
        w: &PackedBf16,
        xb: *const u32,
        c0: usize,
        out: *mut f32,
        cols: usize,
    ) {
        let pairs = w.k.div_ceil(2);
        let panel0 = w.data.as_ptr().add((c0 / PANEL) * pairs * PANEL);
        let panel_stride = pairs * PANEL;
        let mut acc = [[_mm512_setzero_ps(); P]; R];
        for i in 0..pairs {
            let mut b = [std::mem::transmute::<__m512i, __m512bh>(_mm512_setzero_si512()); P];
            for (p, bp) in b.iter_mut().enumerate() {
                let v = _mm512_loadu_si512(panel0.add(p * panel_stride + i * PANEL).cast());
                *bp = std::mem::transmute::<__m512i, __m512bh>(v);
            }
            for (row, acc_row) in acc.iter_mut().enumerate() {
                let a = std::mem::transmute::<__m512i, __m512bh>(_mm512_set1_epi32(*xb.add(row * pairs + i) as i32));
                for (p, acc_p) in acc_row.iter_mut().enumerate() {
                    *acc_p = _mm512_dpbf16_ps(*acc_p, a, b[p]);
                }
            }
        }
        for (row, acc_row) in acc.iter().enumerate() {
            let dst = out.add(row * w.n);
            for (p, acc_p) in acc_row.iter().enumerate() {
                let left = cols - p * PANEL;
                if left >= PANEL {
                    _mm512_storeu_ps(dst.add(p * PANEL), *acc_p);
                } else {
                    _mm512_mask_storeu_ps(dst.add(p * PANEL), ((1u32 << left) - 1) as u16, *acc_p);
                }
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod avx512 {
    use super::PackedBf16;
    pub(super) unsafe fn round_to_bf16(_src: *const f32, _dst: *mut u32, _blocks: usize) {
        unreachable!("the AVX-512 BF16 path is only chosen on x86-64")
    }
    pub(super) unsafe fn tile<const R: usize, const P: usize>(
        _w: &PackedBf16,
        _xb: *const u32,
        _c0: usize,
        _out: *mut f32,
        _cols: usize,
    ) {
        unreachable!("the AVX-512 BF16 path is only chosen on x86-64")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    /// The fallback order the bf16 path promises: the kernel wherever it runs, candle's widened
    /// product only when asked for, f32 otherwise.
    #[test]
    fn a_cpu_without_bf16_units_runs_f32_unless_emulation_is_asked_for() {
        assert_eq!(choose_path(true, false), Bf16Path::Avx512Bf16);
        assert_eq!(choose_path(true, true), Bf16Path::Avx512Bf16);
        assert_eq!(choose_path(false, true), Bf16Path::Candle);
        assert_eq!(choose_path(false, false), Bf16Path::F32);
    }

    /// AMX detection agrees with what the kernel tells /proc/cpuinfo: no AMX flags, no AMX; flags and
    /// a granted tile state go together with `amx_tile` being listed.
    #[test]
    fn amx_detection_agrees_with_proc_cpuinfo() {
        let Ok(info) = std::fs::read_to_string("/proc/cpuinfo") else {
            eprintln!("skipped: no /proc/cpuinfo");
            return;
        };
        let flags = info.lines().find(|l| l.starts_with("flags")).unwrap_or_default();
        let listed = |f: &str| flags.split_whitespace().any(|w| w == f);
        let has = listed("amx_tile") && listed("amx_bf16");
        match amx() {
            Amx::Absent => assert!(!has, "cpuinfo lists AMX, CPUID did not: {flags}"),
            Amx::Denied | Amx::Granted => assert!(has, "CPUID has AMX, cpuinfo does not list it"),
        }
        // Asking again is answered from the first detection.
        assert_eq!(amx(), amx());
    }

    /// The kernel against the product of the bf16-rounded operands in f64, at shapes with partial
    /// panels, partial tiles, odd k and several tasks.
    #[test]
    fn the_avx512_bf16_product_is_the_product_of_the_rounded_operands() {
        if path() != Bf16Path::Avx512Bf16 {
            eprintln!("skipped: this CPU has no AVX-512 BF16 ({})", path().name());
            return;
        }
        let dev = Device::Cpu;
        for (rows, k, n) in [
            (1, 1, 1),
            (7, 33, 17),
            (70, 192, 200),
            (129, 64, 48),
            (9, 255, 31),
            (3, 97, 16),
        ] {
            let x = Tensor::randn(0f32, 1.0, (rows, k), &dev).unwrap();
            let w = Tensor::randn(0f32, 1.0, (n, k), &dev).unwrap();
            let got: Vec<Vec<f32>> = PackedBf16::new(&w).unwrap().matmul_t(&x).unwrap().to_vec2().unwrap();
            let round = |t: &Tensor| -> Vec<Vec<f64>> {
                t.to_dtype(DType::BF16)
                    .unwrap()
                    .to_dtype(DType::F64)
                    .unwrap()
                    .to_vec2()
                    .unwrap()
            };
            let (xr, wr) = (round(&x), round(&w));
            for r in 0..rows {
                for c in 0..n {
                    let want: f64 = (0..k).map(|i| xr[r][i] * wr[c][i]).sum();
                    let scale: f64 = (0..k).map(|i| (xr[r][i] * wr[c][i]).abs()).sum::<f64>().max(1e-6);
                    let err = (got[r][c] as f64 - want).abs() / scale;
                    assert!(err < 1e-6, "{rows}x{k}x{n} [{r}, {c}]: {} against {want}", got[r][c]);
                }
            }
        }
    }

    #[test]
    fn the_epilogues_are_those_of_candles_ops() {
        if path() != Bf16Path::Avx512Bf16 {
            eprintln!("skipped: this CPU has no AVX-512 BF16 ({})", path().name());
            return;
        }
        let dev = Device::Cpu;
        let (rows, k, n) = (37, 40, 70);
        let x = Tensor::randn(0f32, 1.0, (rows, k), &dev).unwrap();
        let w = Tensor::randn(0f32, 0.3, (n, k), &dev).unwrap();
        let b = Tensor::randn(0f32, 1.0, n, &dev).unwrap();
        let r = Tensor::randn(0f32, 1.0, (rows, n), &dev).unwrap();
        let packed = PackedBf16::new(&w).unwrap();
        let product = packed.matmul_t(&x).unwrap();
        let max_diff = |a: &Tensor, b: &Tensor| -> f32 {
            a.sub(b).unwrap().abs().unwrap().max_all().unwrap().to_scalar().unwrap()
        };
        let gelu = packed.linear(&x, Some(&b), true, None).unwrap();
        assert!(max_diff(&gelu, &product.broadcast_add(&b).unwrap().gelu_erf().unwrap()) < 1e-5);
        let res = packed.linear(&x, Some(&b), false, Some(&r)).unwrap();
        assert!(max_diff(&res, &product.broadcast_add(&b).unwrap().add(&r).unwrap()) < 1e-5);
        let plain = packed.linear(&x, None, false, None).unwrap();
        assert_eq!(max_diff(&plain, &product), 0.0);
        let biased = packed.linear(&x, Some(&b), false, None).unwrap();
        assert!(max_diff(&biased, &product.broadcast_add(&b).unwrap()) < 1e-6);
        assert!(
            packed.linear(&x, Some(&r), false, None).is_err(),
            "a bias of the wrong length"
        );
    }

    #[test]
    fn a_wrong_input_width_is_an_error() {
        let w = Tensor::zeros((4, 6), DType::F32, &Device::Cpu).unwrap();
        let x = Tensor::zeros((2, 5), DType::F32, &Device::Cpu).unwrap();
        assert!(PackedBf16::new(&w).unwrap().matmul_t(&x).is_err());
    }
}

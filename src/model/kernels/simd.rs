//! Element-wise math written so that LLVM vectorises it, compiled once per instruction set and chosen
//! at run time (the binary stays portable: no target-cpu flag).

/// Defines `pub fn $name` that runs `$body` compiled for AVX-512, else AVX2 + FMA, else the baseline.
macro_rules! dispatched {
    ($(#[$doc:meta])* $name:ident ( $($arg:ident : $ty:ty),* ) -> $ret:ty = $body:ident) => {
        $(#[$doc])*
        pub(crate) fn $name($($arg: $ty),*) -> $ret {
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
    lane_sum(row, |v| v)
}

dispatched!(
    /// x = gelu_erf(x + bias), row by row.
    bias_gelu_in_place(x: &mut [f32], bias: &[f32]) -> () = bias_gelu_in_place_body
);

#[inline(always)]
fn bias_gelu_in_place_body(x: &mut [f32], bias: &[f32]) {
    for row in x.chunks_exact_mut(bias.len()) {
        for (x, &b) in row.iter_mut().zip(bias) {
            *x = gelu_erf(*x + b);
        }
    }
}

dispatched!(
    /// LayerNorm of each row of x (row length = weight length) into out.
    layer_norm_rows(out: &mut [f32], x: &[f32], w: &[f32], b: &[f32], eps: f32) -> () = layer_norm_body
);

#[inline(always)]
fn lane_sum(row: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut lanes = [0f32; LANES];
    let mut chunks = row.chunks_exact(LANES);
    for c in &mut chunks {
        for (s, &x) in lanes.iter_mut().zip(c) {
            *s += f(x);
        }
    }
    chunks.remainder().iter().map(|&x| f(x)).sum::<f32>() + lanes.iter().sum::<f32>()
}

/// Two passes over each row (mean, then the variance around it): no cancellation.
#[inline(always)]
fn layer_norm_body(out: &mut [f32], x: &[f32], w: &[f32], b: &[f32], eps: f32) {
    let n = w.len();
    for (o, x) in out.chunks_exact_mut(n).zip(x.chunks_exact(n)) {
        let mean = lane_sum(x, |v| v) / n as f32;
        let var = lane_sum(x, |v| (v - mean) * (v - mean)) / n as f32;
        let inv = 1.0 / (var + eps).sqrt();
        for (((o, &x), &w), &b) in o.iter_mut().zip(x).zip(w).zip(b) {
            *o = (x - mean) * inv * w + b;
        }
    }
}

dispatched!(
    /// x = gelu_erf(x).
    gelu_in_place(x: &mut [f32]) -> () = gelu_in_place_body
);

#[inline(always)]
fn gelu_in_place_body(x: &mut [f32]) {
    x.iter_mut().for_each(|x| *x = gelu_erf(*x));
}

dispatched!(
    /// x = g * gelu_erf'(x), element by element (g at least as long as x): the input's buffer takes
    /// the pre-activation gradient, for a backward that owns the input and needs it no more.
    gelu_grad_into_input(x: &mut [f32], g: &[f32]) -> () = gelu_grad_into_input_body
);

#[inline(always)]
fn gelu_grad_into_input_body(x: &mut [f32], g: &[f32]) {
    for (x, &g) in x.iter_mut().zip(g) {
        *x = g * gelu_erf_grad(*x);
    }
}

dispatched!(
    /// The LayerNorm backward of each row (row length = weight length): dx, and acc[..cols] +=
    /// g xhat, acc[cols..] += g over the rows.
    layer_norm_grad_rows(dx: &mut [f32], acc: &mut [f32], x: &[f32], g: &[f32], w: &[f32], eps: f32) -> () = layer_norm_grad_body
);

#[inline(always)]
fn layer_norm_grad_body(dx: &mut [f32], acc: &mut [f32], x: &[f32], g: &[f32], w: &[f32], eps: f32) {
    let n = w.len();
    let (acc_w, acc_b) = acc.split_at_mut(n);
    for ((dx, x), g) in dx.chunks_exact_mut(n).zip(x.chunks_exact(n)).zip(g.chunks_exact(n)) {
        let mean = lane_sum(x, |v| v) / n as f32;
        let var = lane_sum(x, |v| (v - mean) * (v - mean)) / n as f32;
        let inv = 1.0 / (var + eps).sqrt();
        // dx first holds gy = g w; the two row means follow from it.
        let (mut sum_gy, mut sum_gy_xhat) = (0f32, 0f32);
        let mut lanes = [[0f32; 2]; LANES];
        for (i, ((((d, &x), &g), &w), (aw, ab))) in dx
            .iter_mut()
            .zip(x)
            .zip(g)
            .zip(w)
            .zip(acc_w.iter_mut().zip(acc_b.iter_mut()))
            .enumerate()
        {
            let xhat = (x - mean) * inv;
            let gy = g * w;
            *d = gy;
            *aw += g * xhat;
            *ab += g;
            let l = &mut lanes[i % LANES];
            l[0] += gy;
            l[1] += gy * xhat;
        }
        for l in lanes {
            sum_gy += l[0];
            sum_gy_xhat += l[1];
        }
        let (mean_gy, mean_gy_xhat) = (sum_gy / n as f32, sum_gy_xhat / n as f32);
        for (d, &x) in dx.iter_mut().zip(x) {
            let xhat = (x - mean) * inv;
            *d = (*d - mean_gy - xhat * mean_gy_xhat) * inv;
        }
    }
}

/// e^x to about 1 ulp (Cephes expf): x = n ln2 + r, 2^n from the exponent bits, e^r by a
/// degree-7 polynomial. Inputs are clamped to where 2^n is a normal float: below, the result
/// is 1.2e-38 rather than smaller (nothing here needs less).
#[inline(always)]
pub(crate) fn exp(x: f32) -> f32 {
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding it rounds to an integer
    let x = x.clamp(-87.33, 88.0); // 2^n stays a normal float
    let t = x * std::f32::consts::LOG2_E + ROUND;
    let n = t - ROUND;
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r + 1.666_666_5e-1)
        * r
        + 0.5; // Cephes: 5.0000001201e-1, which is 0.5 in f32
    let e = (p * r * r + r) + 1.0;
    let n = t.to_bits().wrapping_sub(ROUND.to_bits()) as i32;
    e * f32::from_bits(((n + 127) << 23) as u32)
}

/// 0.5 x (1 + erf(x / sqrt 2)), erf by Abramowitz & Stegun 7.1.26 (absolute error below 1.5e-7),
/// written so that the negative tail is a product, not a cancellation.
#[inline(always)]
pub(crate) fn gelu_erf(x: f32) -> f32 {
    let a = x.abs() * std::f32::consts::FRAC_1_SQRT_2;
    let t = 1.0 / (1.0 + 0.327_591_1 * a);
    let poly = ((((1.061_405_4 * t - 1.453_152_1) * t + 1.421_413_8) * t - 0.284_496_74) * t + 0.254_829_6) * t;
    let tail = poly * exp(-a * a); // 1 - erf(|x| / sqrt 2)
    let one_plus_erf = if x >= 0.0 { 2.0 - tail } else { tail };
    0.5 * x * one_plus_erf
}

/// d/dx gelu_erf(x) = Phi(x) + x phi(x), with erf as in `gelu_erf`.
#[inline(always)]
pub(crate) fn gelu_erf_grad(x: f32) -> f32 {
    let a = x.abs() * std::f32::consts::FRAC_1_SQRT_2;
    let t = 1.0 / (1.0 + 0.327_591_1 * a);
    let poly = ((((1.061_405_4 * t - 1.453_152_1) * t + 1.421_413_8) * t - 0.284_496_74) * t + 0.254_829_6) * t;
    let density = exp(-a * a); // e^(-x^2 / 2)
    let tail = poly * density;
    let one_plus_erf = if x >= 0.0 { 2.0 - tail } else { tail };
    0.5 * one_plus_erf + x * density * 0.398_942_3 // 1 / sqrt(2 pi)
}

#[cfg(test)]
mod tests {
    use super::*;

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

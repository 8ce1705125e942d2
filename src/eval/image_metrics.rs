//! PSNR and SSIM on planar RGB images in [0, 1] (definitions: docs/METRICS.md).
//!
//! All arithmetic is `f64`. The windowed SSIM variants use separable 1-D filters (two passes), so an
//! 11x11 Gaussian costs 22 multiply-adds per pixel and filtered quantity rather than 121.

use std::fmt;
use std::str::FromStr;

use anyhow::{bail, ensure, Context, Result};
use candle_core::{DType, Tensor};

/// Stabilising constants of Wang et al. 2004, for data range 1.
pub(crate) const SSIM_K1: f64 = 0.01;
pub(crate) const SSIM_K2: f64 = 0.03;
/// Data range assumed by every metric here: images are in [0, 1].
pub(crate) const DATA_RANGE: f64 = 1.0;

/// The 11-tap Gaussian window of Wang et al. 2004 (sigma 1.5, truncated at 3.5 sigma), shared by
/// the evaluation's SSIM and the training loss that differentiates it.
pub(crate) fn wang_window() -> Vec<f64> {
    gaussian_kernel(1.5, 3.5)
}

/// A borrowed planar (CHW) image, `data.len() == channels * height * width`.
#[derive(Debug, Clone, Copy)]
pub struct ImageView<'a> {
    pub(crate) data: &'a [f32],
    pub(crate) channels: usize,
    pub(crate) height: usize,
    pub(crate) width: usize,
}

impl<'a> ImageView<'a> {
    pub(crate) fn new(data: &'a [f32], channels: usize, height: usize, width: usize) -> Result<Self> {
        ensure!(
            data.len() == channels * height * width,
            "image buffer has {} values, expected {channels}x{height}x{width} = {}",
            data.len(),
            channels * height * width
        );
        ensure!(
            channels > 0 && height > 0 && width > 0,
            "empty image {channels}x{height}x{width}"
        );
        Ok(Self {
            data,
            channels,
            height,
            width,
        })
    }

    /// Channel `c` as a row-major `height x width` plane.
    pub(crate) fn plane(&self, c: usize) -> &'a [f32] {
        let n = self.height * self.width;
        &self.data[c * n..(c + 1) * n]
    }

    pub(crate) fn to_owned(self) -> ImageF32 {
        ImageF32 {
            data: self.data.to_vec(),
            channels: self.channels,
            height: self.height,
            width: self.width,
        }
    }
}

/// An owned planar (CHW) image.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageF32 {
    /// Planar (CHW) samples.
    pub data: Vec<f32>,
    pub(crate) channels: usize,
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
}

impl ImageF32 {
    /// An image from planar samples; fails unless `data` holds `channels x height x width` of them
    /// and no side is zero.
    pub fn new(data: Vec<f32>, channels: usize, height: usize, width: usize) -> Result<Self> {
        ImageView::new(&data, channels, height, width)?;
        Ok(Self {
            data,
            channels,
            height,
            width,
        })
    }

    /// A borrowed view for the metrics.
    pub fn view(&self) -> ImageView<'_> {
        ImageView {
            data: &self.data,
            channels: self.channels,
            height: self.height,
            width: self.width,
        }
    }

    /// From a `[C, H, W]` tensor (any float dtype; converted to f32).
    pub fn from_tensor(t: &Tensor) -> Result<Self> {
        let (c, h, w) = t.dims3().context("expected a [C, H, W] image tensor")?;
        let data = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        Self::new(data, c, h, w)
    }

    /// A `[C, H, W]` f32 tensor on the CPU.
    pub fn to_tensor(&self) -> Result<Tensor> {
        Ok(Tensor::from_vec(
            self.data.clone(),
            (self.channels, self.height, self.width),
            &candle_core::Device::Cpu,
        )?)
    }
}

/// Splits a `[C, H, W]` or `[N, C, H, W]` tensor into images.
pub(crate) fn tensor_to_images(t: &Tensor) -> Result<Vec<ImageF32>> {
    match t.rank() {
        3 => Ok(vec![ImageF32::from_tensor(t)?]),
        4 => (0..t.dim(0)?).map(|i| ImageF32::from_tensor(&t.get(i)?)).collect(),
        r => bail!(
            "expected an image tensor [C, H, W] or [N, C, H, W], got rank {r} {:?}",
            t.dims()
        ),
    }
}

fn check_pair(a: &ImageView, b: &ImageView) -> Result<()> {
    ensure!(
        (a.channels, a.height, a.width) == (b.channels, b.height, b.width),
        "image shapes differ: {}x{}x{} vs {}x{}x{}",
        a.channels,
        a.height,
        a.width,
        b.channels,
        b.height,
        b.width
    );
    Ok(())
}

/// Mean squared error over every channel and pixel.
pub fn mse(a: ImageView, b: ImageView) -> Result<f64> {
    check_pair(&a, &b)?;
    let sum: f64 = a
        .data
        .iter()
        .zip(b.data)
        .map(|(&x, &y)| {
            let d = x as f64 - y as f64;
            d * d
        })
        .sum();
    Ok(sum / a.data.len() as f64)
}

/// `20 log10(1 / sqrt(mse))` (data range 1); `f64::INFINITY` when `mse == 0` (identical images).
pub fn psnr_from_mse(mse: f64) -> f64 {
    if mse == 0.0 {
        f64::INFINITY
    } else {
        20.0 * (DATA_RANGE / mse.sqrt()).log10()
    }
}

/// PSNR in dB with data range 1. Identical images give `f64::INFINITY` (documented; aggregate with care).
pub fn psnr(a: ImageView, b: ImageView) -> Result<f64> {
    Ok(psnr_from_mse(mse(a, b)?))
}

/// Which SSIM. The default is [`SsimVariant::Wang`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SsimVariant {
    /// Wang et al. 2004: 11x11 Gaussian window (sigma 1.5, truncate 3.5), population covariance,
    /// K1 0.01, K2 0.03, data range 1, 'reflect' borders, SSIM map cropped by 5 px on every side before
    /// averaging, per channel then averaged. Equals scikit-image `structural_similarity(...,
    /// gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=1, channel_axis=...)`.
    #[default]
    Wang,
    /// scikit-image's defaults: 7x7 uniform window, sample covariance (N/(N-1), N = 49), 'reflect' borders,
    /// map cropped by 3 px, per channel then averaged (`structural_similarity(..., data_range=1,
    /// channel_axis=...)`).
    SkimageDefault,
    /// One window covering the whole channel: global means, population variances and covariance, per
    /// channel then averaged.
    Global,
    /// One window covering the whole image with all channels pooled together (the `simple_ssim` of one
    /// public SurgWMBench baseline).
    GlobalPooled,
}

impl SsimVariant {
    /// Every variant, in the order the tables list them.
    pub const ALL: [SsimVariant; 4] = [Self::Wang, Self::SkimageDefault, Self::Global, Self::GlobalPooled];

    pub(crate) fn name(self) -> &'static str {
        match self {
            Self::Wang => "wang",
            Self::SkimageDefault => "skimage-default",
            Self::Global => "global",
            Self::GlobalPooled => "global-pooled",
        }
    }

    /// Side of the sliding window (None for the global variants).
    pub(crate) fn window_size(self) -> Option<usize> {
        match self {
            Self::Wang => Some(11),
            Self::SkimageDefault => Some(7),
            Self::Global | Self::GlobalPooled => None,
        }
    }
}

impl fmt::Display for SsimVariant {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for SsimVariant {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        Self::ALL
            .into_iter()
            .find(|v| v.name() == s)
            .with_context(|| format!("unknown SSIM variant {s:?}; known: wang, skimage-default, global, global-pooled"))
    }
}

/// Normalised Gaussian taps as scipy.ndimage builds them: radius `int(truncate * sigma + 0.5)`.
fn gaussian_kernel(sigma: f64, truncate: f64) -> Vec<f64> {
    let radius = (truncate * sigma + 0.5) as i64;
    let taps: Vec<f64> = (-radius..=radius)
        .map(|x| (-0.5 * (x * x) as f64 / (sigma * sigma)).exp())
        .collect();
    let sum: f64 = taps.iter().sum();
    taps.into_iter().map(|t| t / sum).collect()
}

/// scipy.ndimage 'reflect' (half-sample symmetric: d c b a | a b c d | d c b a) for any offset.
#[inline]
fn reflect(i: isize, n: usize) -> usize {
    let n = n as isize;
    let period = 2 * n;
    let m = i.rem_euclid(period);
    (if m < n { m } else { period - 1 - m }) as usize
}

/// Separable correlation of a row-major `h x w` plane with a symmetric odd-length 1-D kernel along both
/// axes, 'reflect' borders.
fn filter2d(src: &[f64], h: usize, w: usize, k: &[f64], tmp: &mut Vec<f64>, out: &mut Vec<f64>) {
    let r = (k.len() / 2) as isize;
    tmp.clear();
    tmp.resize(h * w, 0.0);
    out.clear();
    out.resize(h * w, 0.0);
    // horizontal pass through a padded row buffer
    let mut row = vec![0.0f64; w + 2 * r as usize];
    for y in 0..h {
        let s = &src[y * w..(y + 1) * w];
        for (j, v) in row.iter_mut().enumerate() {
            *v = s[reflect(j as isize - r, w)];
        }
        let t = &mut tmp[y * w..(y + 1) * w];
        for (x, o) in t.iter_mut().enumerate() {
            let win = &row[x..x + k.len()];
            *o = win.iter().zip(k).map(|(a, b)| a * b).sum();
        }
    }
    // vertical pass, row by row (contiguous inner loop)
    for y in 0..h {
        let o = &mut out[y * w..(y + 1) * w];
        for (ki, &kv) in k.iter().enumerate() {
            let sy = reflect(y as isize + ki as isize - r, h);
            let t = &tmp[sy * w..(sy + 1) * w];
            for (ov, tv) in o.iter_mut().zip(t) {
                *ov += kv * tv;
            }
        }
    }
}

/// Mean SSIM of one channel with a sliding window.
fn ssim_plane_windowed(x: &[f32], y: &[f32], h: usize, w: usize, kernel: &[f64], cov_norm: f64) -> f64 {
    let n = h * w;
    let xs: Vec<f64> = x.iter().map(|&v| v as f64).collect();
    let ys: Vec<f64> = y.iter().map(|&v| v as f64).collect();
    let mut tmp = Vec::with_capacity(n);
    let mut filt = |src: &[f64]| {
        let mut out = Vec::with_capacity(n);
        filter2d(src, h, w, kernel, &mut tmp, &mut out);
        out
    };
    let ux = filt(&xs);
    let uy = filt(&ys);
    let prod: Vec<f64> = xs.iter().map(|a| a * a).collect();
    let uxx = filt(&prod);
    let prod: Vec<f64> = ys.iter().map(|a| a * a).collect();
    let uyy = filt(&prod);
    let prod: Vec<f64> = xs.iter().zip(&ys).map(|(a, b)| a * b).collect();
    let uxy = filt(&prod);

    let c1 = (SSIM_K1 * DATA_RANGE).powi(2);
    let c2 = (SSIM_K2 * DATA_RANGE).powi(2);
    let pad = (kernel.len() - 1) / 2;
    let mut sum = 0.0f64;
    for row in pad..h - pad {
        for col in pad..w - pad {
            let i = row * w + col;
            let (mx, my) = (ux[i], uy[i]);
            let vx = cov_norm * (uxx[i] - mx * mx);
            let vy = cov_norm * (uyy[i] - my * my);
            let vxy = cov_norm * (uxy[i] - mx * my);
            let a1 = 2.0 * mx * my + c1;
            let a2 = 2.0 * vxy + c2;
            let b1 = mx * mx + my * my + c1;
            let b2 = vx + vy + c2;
            sum += (a1 * a2) / (b1 * b2);
        }
    }
    sum / ((h - 2 * pad) * (w - 2 * pad)) as f64
}

/// SSIM of one set of values with a single window over all of them (population statistics).
fn ssim_global_values<'a>(x: impl Iterator<Item = &'a f32> + Clone, y: impl Iterator<Item = &'a f32> + Clone) -> f64 {
    let n = x.clone().count() as f64;
    let mx = x.clone().map(|&v| v as f64).sum::<f64>() / n;
    let my = y.clone().map(|&v| v as f64).sum::<f64>() / n;
    let (mut vx, mut vy, mut cxy) = (0.0f64, 0.0f64, 0.0f64);
    for (&a, &b) in x.zip(y) {
        let (da, db) = (a as f64 - mx, b as f64 - my);
        vx += da * da;
        vy += db * db;
        cxy += da * db;
    }
    let (vx, vy, cxy) = (vx / n, vy / n, cxy / n);
    let c1 = (SSIM_K1 * DATA_RANGE).powi(2);
    let c2 = (SSIM_K2 * DATA_RANGE).powi(2);
    ((2.0 * mx * my + c1) * (2.0 * cxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
}

/// Mean SSIM of two images in [0, 1] by `variant` (see [`SsimVariant`]). Identical images give exactly 1
/// for every variant. The windowed variants need `height, width >= window_size`.
pub fn ssim(a: ImageView, b: ImageView, variant: SsimVariant) -> Result<f64> {
    check_pair(&a, &b)?;
    let (h, w) = (a.height, a.width);
    if let Some(win) = variant.window_size() {
        ensure!(
            h >= win && w >= win,
            "SSIM '{variant}' needs images of at least {win}x{win}, got {h}x{w}"
        );
    }
    let per_channel = |f: &dyn Fn(&[f32], &[f32]) -> f64| -> f64 {
        (0..a.channels).map(|c| f(a.plane(c), b.plane(c))).sum::<f64>() / a.channels as f64
    };
    Ok(match variant {
        SsimVariant::Wang => {
            let k = wang_window();
            per_channel(&|x, y| ssim_plane_windowed(x, y, h, w, &k, 1.0))
        }
        SsimVariant::SkimageDefault => {
            let k = vec![1.0 / 7.0; 7];
            let np = 49.0;
            per_channel(&|x, y| ssim_plane_windowed(x, y, h, w, &k, np / (np - 1.0)))
        }
        SsimVariant::Global => per_channel(&|x, y| ssim_global_values(x.iter(), y.iter())),
        SsimVariant::GlobalPooled => ssim_global_values(a.data.iter(), b.data.iter()),
    })
}

fn tensor_pairs(a: &Tensor, b: &Tensor) -> Result<Vec<(ImageF32, ImageF32)>> {
    ensure!(
        a.dims() == b.dims(),
        "tensor shapes differ: {:?} vs {:?}",
        a.dims(),
        b.dims()
    );
    Ok(tensor_to_images(a)?.into_iter().zip(tensor_to_images(b)?).collect())
}

/// PSNR per image of `[C, H, W]` or `[N, C, H, W]` tensors (one value per image).
pub fn psnr_tensor(a: &Tensor, b: &Tensor) -> Result<Vec<f64>> {
    tensor_pairs(a, b)?
        .iter()
        .map(|(x, y)| psnr(x.view(), y.view()))
        .collect()
}

/// SSIM per image of `[C, H, W]` or `[N, C, H, W]` tensors (one value per image).
pub fn ssim_tensor(a: &Tensor, b: &Tensor, variant: SsimVariant) -> Result<Vec<f64>> {
    tensor_pairs(a, b)?
        .iter()
        .map(|(x, y)| ssim(x.view(), y.view(), variant))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reflect_matches_scipy() {
        // scipy 'reflect' on n = 3: ... 2 2 1 0 | 0 1 2 | 2 1 0 | 0 ...
        let got: Vec<usize> = (-4..7).map(|i| reflect(i, 3)).collect();
        assert_eq!(got, vec![2, 2, 1, 0, 0, 1, 2, 2, 1, 0, 0]);
    }

    #[test]
    fn gaussian_kernel_has_eleven_normalised_taps() {
        let k = wang_window();
        assert_eq!(k.len(), 11);
        assert!((k.iter().sum::<f64>() - 1.0).abs() < 1e-15);
        assert!(k[5] > k[4] && (k[4] - k[6]).abs() < 1e-18);
    }

    #[test]
    fn separable_filter_matches_direct_2d() {
        let (h, w) = (9, 13);
        let src: Vec<f64> = (0..h * w).map(|i| ((i * 37) % 11) as f64 / 11.0).collect();
        let k = gaussian_kernel(1.0, 2.0);
        let r = (k.len() / 2) as isize;
        let (mut tmp, mut out) = (Vec::new(), Vec::new());
        filter2d(&src, h, w, &k, &mut tmp, &mut out);
        for y in 0..h {
            for x in 0..w {
                let mut s = 0.0;
                for (i, ki) in k.iter().enumerate() {
                    for (j, kj) in k.iter().enumerate() {
                        let sy = reflect(y as isize + i as isize - r, h);
                        let sx = reflect(x as isize + j as isize - r, w);
                        s += ki * kj * src[sy * w + sx];
                    }
                }
                assert!((s - out[y * w + x]).abs() < 1e-12);
            }
        }
    }
}

//! Bicubic resize for `--score-at original`: a model-resolution frame is brought to the clip's original
//! size before scoring, as the benchmark does (it uses PIL's `Image.resize(..., BICUBIC)`).
//!
//! The filter is Keys' cubic with a = -0.5 (Catmull-Rom; PIL's BICUBIC and the image crate's
//! `FilterType::CatmullRom` use the same kernel), separable, with pixel centres at `(i + 0.5) * scale`,
//! support widened by the scale when downsampling (antialiasing), and the taps that fall outside the
//! image dropped and the rest renormalised. This is PIL's algorithm on float images (mode "F"); the result
//! is clamped to [0, 1] at the end. Computed in `f64`. See docs/METRICS.md for how it differs from
//! PyTorch's `F.interpolate(mode="bicubic")`.

use anyhow::{ensure, Result};
use candle_core::Tensor;

use super::image_metrics::{tensor_to_images, ImageF32, ImageView};

const A: f64 = -0.5;
const SUPPORT: f64 = 2.0;

fn cubic(x: f64) -> f64 {
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// For each output index: first input index and normalised weights (PIL `precompute_coeffs`).
fn coefficients(in_size: usize, out_size: usize) -> Vec<(usize, Vec<f64>)> {
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = SUPPORT * filterscale;
    (0..out_size)
        .map(|o| {
            let center = (o as f64 + 0.5) * scale;
            let xmin = ((center - support + 0.5).floor() as i64).max(0) as usize;
            let xmax = ((center + support + 0.5).floor() as i64).min(in_size as i64) as usize;
            let mut ws: Vec<f64> = (xmin..xmax)
                .map(|x| cubic((x as f64 - center + 0.5) / filterscale))
                .collect();
            let sum: f64 = ws.iter().sum();
            if sum != 0.0 {
                ws.iter_mut().for_each(|w| *w /= sum);
            }
            (xmin, ws)
        })
        .collect()
}

/// Resizes a planar image to `out_height x out_width` (bicubic, see module docs), clamped to [0, 1].
pub fn resize_bicubic(img: ImageView, out_height: usize, out_width: usize) -> Result<ImageF32> {
    ensure!(
        out_height > 0 && out_width > 0,
        "resize target {out_height}x{out_width} is empty"
    );
    let (h, w) = (img.height, img.width);
    if (h, w) == (out_height, out_width) {
        return Ok(img.to_owned());
    }
    let cx = coefficients(w, out_width);
    let cy = coefficients(h, out_height);
    let mut out = Vec::with_capacity(img.channels * out_height * out_width);
    let mut tmp = vec![0.0f64; h * out_width];
    for c in 0..img.channels {
        let plane = img.plane(c);
        // horizontal pass: h x out_width
        for y in 0..h {
            let row = &plane[y * w..(y + 1) * w];
            for (x, (x0, ws)) in cx.iter().enumerate() {
                tmp[y * out_width + x] = ws.iter().enumerate().map(|(i, k)| row[x0 + i] as f64 * k).sum();
            }
        }
        // vertical pass: out_height x out_width
        for (y0, ws) in &cy {
            for x in 0..out_width {
                let v: f64 = ws
                    .iter()
                    .enumerate()
                    .map(|(i, k)| tmp[(y0 + i) * out_width + x] * k)
                    .sum();
                out.push(v.clamp(0.0, 1.0) as f32);
            }
        }
    }
    ImageF32::new(out, img.channels, out_height, out_width)
}

/// [`resize_bicubic`] over a `[C, H, W]` or `[N, C, H, W]` tensor; returns the same rank, f32, CPU.
pub fn resize_bicubic_tensor(t: &Tensor, out_height: usize, out_width: usize) -> Result<Tensor> {
    let imgs = tensor_to_images(t)?;
    let resized: Vec<Tensor> = imgs
        .iter()
        .map(|i| resize_bicubic(i.view(), out_height, out_width)?.to_tensor())
        .collect::<Result<_>>()?;
    if t.rank() == 3 {
        Ok(resized.into_iter().next().expect("one image"))
    } else {
        Ok(Tensor::stack(&resized, 0)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_sum_to_one_and_constant_is_preserved() {
        for (i, o) in [(24, 61), (61, 24), (5, 5), (1, 7)] {
            for (_, ws) in coefficients(i, o) {
                assert!((ws.iter().sum::<f64>() - 1.0).abs() < 1e-12);
            }
        }
        let img = ImageF32::new(vec![0.25; 3 * 4 * 5], 3, 4, 5).unwrap();
        let r = resize_bicubic(img.view(), 9, 7).unwrap();
        assert!(r.data.iter().all(|v| (v - 0.25).abs() < 1e-6));
    }
}

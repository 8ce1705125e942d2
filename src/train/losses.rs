//! The paper's loss terms, each a small pure function of tensors.
//!
//! Every term is a per-step error averaged with normalised step weights `w` (`[steps]`, summing to 1).
//! Latents are [batch, steps, tokens, channels]; frames [batch, steps, 3, H, W] in [0, 1]; points
//! [batch, steps, 2] normalised.

use candle_core::{DType, Device, Result, Tensor, D};

/// Normalised step weights for the given 1-based steps of a horizon.
pub(crate) fn step_weights(steps: &[usize], horizon: usize, first: f64, last: f64, device: &Device) -> Result<Tensor> {
    let w: Vec<f32> = steps
        .iter()
        .map(|&j| super::schedule::step_weight(j, horizon, first, last) as f32)
        .collect();
    let sum: f32 = w.iter().sum();
    Tensor::from_vec(w.iter().map(|x| x / sum).collect::<Vec<_>>(), steps.len(), device)
}

/// Reduces a [batch, steps, ...] error to [steps] by the mean, then to a scalar by the weights.
fn weighted(err: &Tensor, w: &Tensor) -> Result<Tensor> {
    let (b, s) = (err.dim(0)?, err.dim(1)?);
    let per_step = err.reshape((b, s, ()))?.mean(2)?.mean(0)?;
    per_step.mul(w)?.sum_all()
}

/// Whether a loss on `pred` of this rank takes its fused op: f32 on the CPU, tracked (training), and
/// the training kernels not switched off.
fn fused_applies(pred: &Tensor, rank: usize) -> bool {
    use crate::model::kernels::{self, autograd};
    autograd::applies(pred) && pred.track_op() && pred.rank() == rank && kernels::enabled(kernels::Kernel::Backward)
}

/// `token_mse` and `token_cosine` together: on the CPU in f32 with a tracked `pred` from one fused
/// op (`kernels::autograd::token_errors`), otherwise composed.
pub(crate) fn token_terms(pred: &Tensor, gt: &Tensor, w: &Tensor) -> Result<(Tensor, Tensor)> {
    if fused_applies(pred, 4) {
        let errors = crate::model::kernels::autograd::token_errors(pred, gt)?; // [b, s, 2]
        return Ok((
            weighted(&errors.narrow(2, 0, 1)?, w)?,
            weighted(&errors.narrow(2, 1, 1)?, w)?,
        ));
    }
    Ok((token_mse(pred, gt, w)?, token_cosine(pred, gt, w)?))
}

/// `rgb_mse`, `sobel_l1` and (with `w_diff`, one weight per difference) `temporal_difference`
/// together, from one fused op (`kernels::autograd::frame_errors`) when `token_terms` would take
/// its fused op, otherwise composed.
pub(crate) fn frame_terms(
    pred: &Tensor,
    gt: &Tensor,
    w: &Tensor,
    w_diff: Option<&Tensor>,
) -> Result<(Tensor, Tensor, Option<Tensor>)> {
    if fused_applies(pred, 5) {
        let errors = crate::model::kernels::autograd::frame_errors(pred, gt)?; // [b, s, 3]
        let s = errors.dim(1)?;
        let temporal = match w_diff {
            Some(wd) if s >= 2 => Some(weighted(&errors.narrow(1, 1, s - 1)?.narrow(2, 2, 1)?, wd)?),
            _ => None,
        };
        return Ok((
            weighted(&errors.narrow(2, 0, 1)?, w)?,
            weighted(&errors.narrow(2, 1, 1)?, w)?,
            temporal,
        ));
    }
    let temporal = match w_diff {
        Some(wd) if pred.dim(1)? >= 2 => Some(temporal_difference(pred, gt, wd)?),
        _ => None,
    };
    Ok((rgb_mse(pred, gt, w)?, sobel_l1(pred, gt, w)?, temporal))
}

pub(crate) fn token_mse(pred: &Tensor, gt: &Tensor, w: &Tensor) -> Result<Tensor> {
    weighted(&pred.sub(gt)?.sqr()?, w)
}

/// 1 - cosine similarity of each token's channel vector.
pub(crate) fn token_cosine(pred: &Tensor, gt: &Tensor, w: &Tensor) -> Result<Tensor> {
    let dot = pred.mul(gt)?.sum(D::Minus1)?;
    let norms = pred
        .sqr()?
        .sum(D::Minus1)?
        .sqrt()?
        .mul(&gt.sqr()?.sum(D::Minus1)?.sqrt()?)?;
    let cos = dot.div(&(norms + 1e-8)?)?;
    weighted(&cos.affine(-1.0, 1.0)?, w)
}

pub(crate) fn rgb_mse(pred: &Tensor, gt: &Tensor, w: &Tensor) -> Result<Tensor> {
    weighted(&pred.sub(gt)?.sqr()?, w)
}

/// Horizontal and vertical Sobel responses of the grey image: [batch, steps, 2, H-2, W-2].
pub(crate) fn sobel(frames: &Tensor) -> Result<Tensor> {
    let (b, s, _, h, wd) = frames.dims5()?;
    let grey = frames.mean_keepdim(2)?;
    if crate::model::kernels::autograd::applies(&grey)
        && crate::model::kernels::enabled(crate::model::kernels::Kernel::Backward)
    {
        let g = crate::model::kernels::autograd::sobel(&grey.reshape((b * s, h, wd))?)?;
        return g.reshape((b, s, 2, h - 2, wd - 2));
    }
    let grey = grey.reshape((b * s, 1, h, wd))?;
    let k = Tensor::new(&[[-1f32, 0., 1.], [-2., 0., 2.], [-1., 0., 1.]], frames.device())?;
    let kernels = Tensor::stack(&[&k, &k.t()?], 0)?
        .unsqueeze(1)?
        .to_dtype(frames.dtype())?; // [2, 1, 3, 3]
    let g = grey.conv2d(&kernels, 0, 1, 1, 1)?;
    let (_, _, gh, gw) = g.dims4()?;
    g.reshape((b, s, 2, gh, gw))
}

/// L1 between Sobel edge responses.
pub(crate) fn sobel_l1(pred: &Tensor, gt: &Tensor, w: &Tensor) -> Result<Tensor> {
    weighted(&sobel(pred)?.sub(&sobel(gt)?)?.abs()?, w)
}

/// MSE between consecutive-frame differences. `w` has one weight per difference (steps - 1).
pub(crate) fn temporal_difference(pred: &Tensor, gt: &Tensor, w: &Tensor) -> Result<Tensor> {
    let s = pred.dim(1)?;
    let d = |x: &Tensor| -> Result<Tensor> { x.narrow(1, 1, s - 1)?.sub(&x.narrow(1, 0, s - 1)?) };
    weighted(&d(pred)?.sub(&d(gt)?)?.sqr()?, w)
}

/// `1 - SSIM` per pixel of the SSIM map, [batch, steps, 3, H - 10, W - 10]: Wang et al.'s SSIM as the
/// evaluation computes it (`SsimVariant::Wang`: 11-tap Gaussian, sigma 1.5, population statistics,
/// K1 0.01, K2 0.03, data range 1, per channel), differentiable. The evaluation filters with
/// 'reflect' borders and then crops 5 px on every side, so the cropped map only ever reads real
/// pixels: 'valid' filtering gives exactly that map, here as two matrix products per quantity (a
/// banded [n - 10, n] matrix on each side), which candle differentiates.
pub(crate) fn ssim_dissimilarity(pred: &Tensor, gt: &Tensor) -> Result<Tensor> {
    use crate::eval::image_metrics::{wang_window, DATA_RANGE, SSIM_K1, SSIM_K2};
    let (b, s, c, h, wd) = pred.dims5()?;
    let taps = wang_window();
    let k = taps.len();
    if h < k || wd < k {
        candle_core::bail!("ssim loss: frames of {h}x{wd} are smaller than its {k}x{k} window");
    }
    let valid = |n: usize| -> Result<Tensor> {
        // [n, n - k + 1]: column j holds the taps at rows j..j + k (right-multiplied, it filters rows).
        let m = n - k + 1;
        let mut v = vec![0f32; n * m];
        for j in 0..m {
            for (t, &tap) in taps.iter().enumerate() {
                v[(j + t) * m + j] = tap as f32;
            }
        }
        Tensor::from_vec(v, (n, m), pred.device())?.to_dtype(pred.dtype())
    };
    let (gw, gh) = (valid(wd)?, valid(h)?);
    let (mh, mw) = (h - k + 1, wd - k + 1);
    let n = b * s * c;
    // Filters along W, then (transposed) along H: the map comes out transposed, [n, mw, mh], which
    // the pointwise formula and the mean below do not mind.
    let filter = |x: &Tensor| -> Result<Tensor> {
        let along_w = x.reshape((n * h, wd))?.matmul(&gw)?.reshape((n, h, mw))?;
        along_w
            .transpose(1, 2)?
            .contiguous()?
            .reshape((n * mw, h))?
            .matmul(&gh)?
            .reshape((n, mw, mh))
    };
    let (x, y) = (pred.contiguous()?, gt.contiguous()?);
    let (mx, my) = (filter(&x)?, filter(&y)?);
    let (mxx, myy, mxy) = (mx.sqr()?, my.sqr()?, mx.mul(&my)?);
    let vx = filter(&x.sqr()?)?.sub(&mxx)?;
    let vy = filter(&y.sqr()?)?.sub(&myy)?;
    let vxy = filter(&x.mul(&y)?)?.sub(&mxy)?;
    let (c1, c2) = ((SSIM_K1 * DATA_RANGE).powi(2), (SSIM_K2 * DATA_RANGE).powi(2));
    let num = mxy.affine(2.0, c1)?.mul(&vxy.affine(2.0, c2)?)?;
    let den = (mxx + myy)?.affine(1.0, c1)?.mul(&(vx + vy)?.affine(1.0, c2)?)?;
    num.div(&den)?.affine(-1.0, 1.0)?.reshape((b, s, c, mw, mh))
}

/// Beyond the paper: `1 - SSIM` of decoded frames against the truth, per step, weighted like the
/// other image terms. Frames [batch, steps, 3, H, W] in [0, 1].
pub(crate) fn ssim_loss(pred: &Tensor, gt: &Tensor, w: &Tensor) -> Result<Tensor> {
    weighted(&ssim_dissimilarity(pred, gt)?, w)
}

/// L1 on normalised positions.
pub(crate) fn trajectory_position(pred: &Tensor, gt: &Tensor, w: &Tensor) -> Result<Tensor> {
    weighted(&pred.sub(gt)?.abs()?, w)
}

/// L1 on per-step displacements; the step before the first is the last observed point `p_last`
/// ([batch, 1, 2]).
pub(crate) fn velocity(pred: &Tensor, gt: &Tensor, p_last: &Tensor, w: &Tensor) -> Result<Tensor> {
    let s = pred.dim(1)?;
    let disp = |x: &Tensor| -> Result<Tensor> {
        let prev = Tensor::cat(&[p_last, &x.narrow(1, 0, s - 1)?], 1)?;
        x.sub(&prev)
    };
    weighted(&disp(pred)?.sub(&disp(gt)?)?.abs()?, w)
}

/// Euclidean distance at the last step, averaged over the batch.
pub(crate) fn endpoint(pred: &Tensor, gt: &Tensor) -> Result<Tensor> {
    let s = pred.dim(1)?;
    let d = pred.narrow(1, s - 1, 1)?.sub(&gt.narrow(1, s - 1, 1)?)?;
    (d.sqr()?.sum(D::Minus1)? + 1e-12)?.sqrt()?.mean_all()
}

pub(crate) fn scalar(t: &Tensor) -> Result<f64> {
    t.to_dtype(DType::F64)?.to_scalar::<f64>()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dev() -> Device {
        Device::Cpu
    }

    fn t(v: &[f32], shape: &[usize]) -> Tensor {
        Tensor::from_vec(v.to_vec(), shape, &dev()).unwrap()
    }

    #[test]
    fn step_weights_are_normalised_and_rising() {
        let w: Vec<f32> = step_weights(&[1, 15], 15, 1.0, 1.8, &dev()).unwrap().to_vec1().unwrap();
        assert!((w[0] - 1.0 / 2.8).abs() < 1e-6 && (w[1] - 1.8 / 2.8).abs() < 1e-6);
    }

    #[test]
    fn token_losses_on_known_values() {
        // batch 1, 2 steps, 1 token, 2 channels. Step 1 exact, step 2 off by (1, 1).
        let gt = t(&[1., 0., 0., 1.], &[1, 2, 1, 2]);
        let pred = t(&[1., 0., 1., 2.], &[1, 2, 1, 2]);
        let w = t(&[0.25, 0.75], &[2]);
        assert!((scalar(&token_mse(&pred, &gt, &w).unwrap()).unwrap() - 0.75).abs() < 1e-6);
        // step 2: cos((1,2),(0,1)) = 2 / sqrt(5)
        let want = 0.75 * (1.0 - 2.0 / 5f64.sqrt());
        assert!((scalar(&token_cosine(&pred, &gt, &w).unwrap()).unwrap() - want).abs() < 1e-5);
        // A scaled copy has zero cosine loss.
        assert!(
            scalar(&token_cosine(&(gt.clone() * 3.0).unwrap(), &gt, &w).unwrap())
                .unwrap()
                .abs()
                < 1e-6
        );
    }

    #[test]
    fn fused_token_terms_equal_the_composed_ones() {
        let gt = t(&[1., 0., 0., 1., 0.5, -2., 3., 1.], &[1, 2, 2, 2]);
        let pred = candle_core::Var::new(&[1f32, 0.5, 1., 2., -1., 0.25, 2., 2.], &dev()).unwrap();
        let pred = pred.reshape((1, 2, 2, 2)).unwrap();
        let w = t(&[0.25, 0.75], &[2]);
        let (mse, cos) = token_terms(&pred, &gt, &w).unwrap();
        let (want_mse, want_cos) = (
            token_mse(&pred, &gt, &w).unwrap(),
            token_cosine(&pred, &gt, &w).unwrap(),
        );
        assert!((scalar(&mse).unwrap() - scalar(&want_mse).unwrap()).abs() < 1e-6);
        assert!((scalar(&cos).unwrap() - scalar(&want_cos).unwrap()).abs() < 1e-6);
    }

    #[test]
    fn fused_frame_terms_equal_the_composed_ones() {
        let mut rng = crate::rng::Rng::new(5);
        let n = 2 * 3 * 3 * 5 * 6;
        let data = |rng: &mut crate::rng::Rng| (0..n).map(|_| rng.f64() as f32).collect::<Vec<_>>();
        let gt = t(&data(&mut rng), &[2, 3, 3, 5, 6]);
        let pred = candle_core::Var::from_vec(data(&mut rng), (2, 3, 3, 5, 6), &dev()).unwrap();
        let (w, wd) = (t(&[0.2, 0.3, 0.5], &[3]), t(&[0.4, 0.6], &[2]));
        let (rgb, sobel, temporal) = frame_terms(&pred, &gt, &w, Some(&wd)).unwrap();
        let pairs = [
            (rgb, rgb_mse(&pred, &gt, &w).unwrap()),
            (sobel, sobel_l1(&pred, &gt, &w).unwrap()),
            (temporal.unwrap(), temporal_difference(&pred, &gt, &wd).unwrap()),
        ];
        for (fused, composed) in pairs {
            let (f, c) = (scalar(&fused).unwrap(), scalar(&composed).unwrap());
            assert!((f - c).abs() < 1e-6 * c.abs().max(1.0), "{f} against {c}");
        }
    }

    #[test]
    fn ssim_loss_is_one_minus_the_evaluations_ssim_and_has_a_gradient() {
        use crate::eval::image_metrics::{ssim, ImageView, SsimVariant};
        let mut rng = crate::rng::Rng::new(9);
        let (h, wd) = (16, 19);
        let n = 2 * 3 * h * wd;
        let gt: Vec<f32> = (0..n).map(|_| rng.f64() as f32).collect();
        // A noisy, blurred-ish copy so SSIM is neither 0 nor 1.
        let pred: Vec<f32> = gt
            .iter()
            .map(|&v| (0.6 * v + 0.4 * rng.f64() as f32).clamp(0.0, 1.0))
            .collect();
        let w = t(&[0.3, 0.7], &[2]);
        let pv = candle_core::Var::from_vec(pred.clone(), (1, 2, 3, h, wd), &dev()).unwrap();
        let loss = ssim_loss(pv.as_tensor(), &t(&gt, &[1, 2, 3, h, wd]), &w).unwrap();
        let plane = 3 * h * wd;
        let want: f64 = (0..2)
            .map(|st| {
                let a = ImageView::new(&pred[st * plane..(st + 1) * plane], 3, h, wd).unwrap();
                let b = ImageView::new(&gt[st * plane..(st + 1) * plane], 3, h, wd).unwrap();
                [0.3, 0.7][st] * (1.0 - ssim(a, b, SsimVariant::Wang).unwrap())
            })
            .sum();
        let got = scalar(&loss).unwrap();
        assert!((got - want).abs() < 1e-5, "{got} against {want}");
        assert!(want > 0.05 && want < 0.95, "{want}");
        // The identical image costs nothing, and the gradient is finite and not all zero.
        let same = ssim_loss(&t(&gt, &[1, 2, 3, h, wd]), &t(&gt, &[1, 2, 3, h, wd]), &w).unwrap();
        assert!(scalar(&same).unwrap().abs() < 1e-6);
        let grads = loss.backward().unwrap();
        let g: Vec<f32> = grads
            .get(pv.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!(g.iter().all(|v| v.is_finite()) && g.iter().any(|v| v.abs() > 1e-6));
        // One central-difference check of that gradient.
        let i = 3 * wd + 7;
        let at = |delta: f32| {
            let mut p = pred.clone();
            p[i] += delta;
            scalar(&ssim_loss(&t(&p, &[1, 2, 3, h, wd]), &t(&gt, &[1, 2, 3, h, wd]), &w).unwrap()).unwrap()
        };
        let numeric = (at(1e-2) - at(-1e-2)) / 2e-2;
        assert!(
            (numeric - g[i] as f64).abs() < 2e-2 * numeric.abs() + 2e-5,
            "{numeric} against {}",
            g[i]
        );
    }

    #[test]
    fn sobel_of_a_vertical_edge() {
        // 1 x 1 x 3 x 4 x 4 image: left half 0, right half 1.
        let row = [0f32, 0., 1., 1.];
        let img: Vec<f32> = (0..3).flat_map(|_| (0..4).flat_map(|_| row)).collect();
        let f = t(&img, &[1, 1, 3, 4, 4]);
        let g: Vec<f32> = sobel(&f).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        // gx over the 2 x 2 interior: every window straddles the edge: 1 + 2 + 1 = 4; gy = 0.
        assert_eq!(&g[..4], &[4., 4., 4., 4.]);
        assert_eq!(&g[4..], &[0., 0., 0., 0.]);
        let w = t(&[1.0], &[1]);
        assert!(scalar(&sobel_l1(&f, &f, &w).unwrap()).unwrap().abs() < 1e-9);
        let flat = f.zeros_like().unwrap();
        // |4 - 0| averaged with the zero gy half: 2.
        assert!((scalar(&sobel_l1(&f, &flat, &w).unwrap()).unwrap() - 2.0).abs() < 1e-6);
    }

    #[test]
    fn temporal_difference_ignores_constant_offsets() {
        let gt = t(&[0., 1., 2.], &[1, 3, 1, 1, 1]);
        let shifted = (gt.clone() + 5.0).unwrap();
        let w = t(&[0.5, 0.5], &[2]);
        assert!(scalar(&temporal_difference(&shifted, &gt, &w).unwrap()).unwrap().abs() < 1e-9);
        let frozen = t(&[0., 0., 0.], &[1, 3, 1, 1, 1]);
        assert!((scalar(&temporal_difference(&frozen, &gt, &w).unwrap()).unwrap() - 1.0).abs() < 1e-6);
    }

    #[test]
    fn trajectory_losses_on_known_values() {
        let gt = t(&[0.1, 0.1, 0.2, 0.2], &[1, 2, 2]);
        let pred = t(&[0.1, 0.1, 0.5, 0.6], &[1, 2, 2]);
        let p_last = t(&[0.0, 0.0], &[1, 1, 2]);
        let w = t(&[0.5, 0.5], &[2]);
        // position: step 2 errors (0.3, 0.4) -> mean 0.35, weighted 0.175
        assert!((scalar(&trajectory_position(&pred, &gt, &w).unwrap()).unwrap() - 0.175).abs() < 1e-6);
        // velocity: step 1 (0.1,0.1) vs (0.1,0.1); step 2 (0.4,0.5) vs (0.1,0.1) -> mean 0.35, weighted 0.175
        assert!((scalar(&velocity(&pred, &gt, &p_last, &w).unwrap()).unwrap() - 0.175).abs() < 1e-6);
        assert!((scalar(&endpoint(&pred, &gt).unwrap()).unwrap() - 0.5).abs() < 1e-6);
    }
}

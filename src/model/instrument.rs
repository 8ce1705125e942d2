//! The tracked instrument moved as one piece (`[decoder.composer] tracked_instrument`, beyond the
//! paper; a serving-time switch, no weights).
//!
//! The learned composer paints each pixel as a softmax over layers of the last observed frame moved
//! by fractions of the forecast tip displacement. Where the forecast is uncertain the softmax hedges
//! between "the instrument moved" and "the instrument stayed", so by t+15 the tracked instrument is a
//! translucent ghost near its last place (docs/ABLATION.md, stages 8-26). This switch draws it once,
//! opaque, where the forecast tip puts it: the instrument's pixels are found in the last observed
//! frame (the grey region that holds its tip), its port is where that region leaves the field of
//! view, and the region is turned and scaled about the port so that its last tip lands on each
//! forecast tip, as a shaft pivots about its trocar. It is laid over the composer's frame, which
//! keeps everything else (the tissue, the other instrument, whatever the composer drew where the
//! instrument was).
//!
//! Where the instrument cannot be found (no grey pixel near the last tip, or a region too large to
//! be one instrument) the composer's frame is returned unchanged and a count says so
//! (`Placement::Unfound`), so a frame is never drawn from a guess.

use candle_core::{Result, Tensor};

use super::composer::pivot_turn;

/// Largest chroma (max - min of R, G, B in [0, 1]) of an instrument pixel: instruments are grey
/// metal, tissue is red (chroma 0.3 and above on the synthetic clips, as on real endoscopy).
const CHROMA: f32 = 0.12;
/// Smallest brightness (max of R, G, B) of an instrument pixel: darker is the black outside the
/// endoscope's circular field of view, which the region must not run into.
const FLOOR: f32 = 0.035;
/// How far from the last tip (image sides) the region's seed pixel may lie.
const SEED_RADIUS: f64 = 0.04;
/// Largest share of the frame one instrument may cover; a larger grey region is not an instrument
/// (a washed-out or grey frame), and nothing is drawn.
const MAX_SHARE: f64 = 0.25;
/// Smallest region (pixels) worth moving.
const MIN_PIXELS: usize = 4;
/// Radius (image sides about the centre) of the circle the port is put on: just past the field of
/// view (0.5), as the composer's candidate pivots.
const PORT_RADIUS: f64 = 0.7;

/// What `draw` did for one forecast.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Placement {
    /// The instrument (this many pixels) was found, its port put at (x, y) pixels, and it was drawn
    /// moved in every frame.
    Moved { pixels: usize, port: (f64, f64) },
    /// No instrument was found near the last tip; the composer's frames are unchanged.
    Unfound,
}

/// The pixels of the instrument whose tip is at `tip` (pixels) in `frame` ([3, h, w] planes, in
/// [0, 1]): the 4-connected region of grey pixels (chroma below `CHROMA`, brighter than `FLOOR`)
/// that holds the grey pixel nearest the tip within `SEED_RADIUS`. None when there is no such
/// pixel, or the region is smaller than `MIN_PIXELS` or larger than `MAX_SHARE` of the frame.
pub(crate) fn find(frame: &[f32], h: usize, w: usize, tip: (f64, f64)) -> Option<Vec<bool>> {
    let plane = h * w;
    if frame.len() != 3 * plane || plane == 0 {
        return None;
    }
    let grey: Vec<bool> = (0..plane)
        .map(|i| {
            let (r, g, b) = (frame[i], frame[plane + i], frame[2 * plane + i]);
            let (hi, lo) = (r.max(g).max(b), r.min(g).min(b));
            hi - lo < CHROMA && hi > FLOOR
        })
        .collect();
    let reach = SEED_RADIUS * w.max(h) as f64;
    let mut seed = None;
    let mut best = f64::INFINITY;
    let (x0, x1) = ((tip.0 - reach).floor().max(0.0) as usize, ((tip.0 + reach).ceil().max(0.0) as usize).min(w - 1));
    let (y0, y1) = ((tip.1 - reach).floor().max(0.0) as usize, ((tip.1 + reach).ceil().max(0.0) as usize).min(h - 1));
    for y in y0..=y1 {
        for x in x0..=x1 {
            let d = (x as f64 - tip.0).hypot(y as f64 - tip.1);
            if grey[y * w + x] && d <= reach && d < best {
                best = d;
                seed = Some(y * w + x);
            }
        }
    }
    let seed = seed?;
    let mut region = vec![false; plane];
    let mut stack = vec![seed];
    region[seed] = true;
    let mut count = 0usize;
    let limit = (MAX_SHARE * plane as f64) as usize;
    while let Some(i) = stack.pop() {
        count += 1;
        if count > limit {
            return None;
        }
        let (x, y) = (i % w, i / w);
        let mut visit = |j: usize| {
            if grey[j] && !region[j] {
                region[j] = true;
                stack.push(j);
            }
        };
        if x > 0 {
            visit(i - 1);
        }
        if x + 1 < w {
            visit(i + 1);
        }
        if y > 0 {
            visit(i - w);
        }
        if y + 1 < h {
            visit(i + w);
        }
    }
    (count >= MIN_PIXELS).then_some(region)
}

/// The port of the instrument `region` whose tip is at `tip`: along the line from the tip to the
/// region's pixel farthest from it (where the shaft leaves the field of view), at `PORT_RADIUS`
/// about the centre; the far pixel itself when that line misses the circle.
pub(crate) fn port(region: &[bool], h: usize, w: usize, tip: (f64, f64)) -> (f64, f64) {
    let mut far = tip;
    let mut best = -1.0;
    for (i, _) in region.iter().enumerate().filter(|(_, &on)| on) {
        let p = ((i % w) as f64, (i / w) as f64);
        let d = (p.0 - tip.0).hypot(p.1 - tip.1);
        if d > best {
            best = d;
            far = p;
        }
    }
    let (dx, dy) = (far.0 - tip.0, far.1 - tip.1);
    let len = dx.hypot(dy);
    if len < 1e-9 {
        return far;
    }
    let (ux, uy) = (dx / len, dy / len);
    // The circle |c + t u - centre| = R, in units of the frame (an ellipse when h != w).
    let (sx, sy) = (w as f64, h as f64);
    let (ox, oy) = ((tip.0 / sx) - 0.5, (tip.1 / sy) - 0.5);
    let (vx, vy) = (ux / sx, uy / sy);
    let a = vx * vx + vy * vy;
    let b = 2.0 * (ox * vx + oy * vy);
    let c = ox * ox + oy * oy - PORT_RADIUS * PORT_RADIUS;
    let disc = b * b - 4.0 * a * c;
    if disc < 0.0 {
        return far;
    }
    let t = (-b + disc.sqrt()) / (2.0 * a);
    if t <= 0.0 {
        return far;
    }
    (tip.0 + t * ux, tip.1 + t * uy)
}

/// The forecast frames `composed` [b, s, 3, H, W] with, per forecast, the instrument whose tip the
/// last observed point `last_point` [b, 2] marks in `last_frame` [b, 3, H, W] laid over them turned
/// about its port onto each forecast point `future_points` [b, s, 2] (both normalised: x / W, y / H).
/// Returns the frames and what was done per forecast. The frames are data here (served or scored),
/// so nothing is differentiated.
pub(crate) fn draw(
    composed: &Tensor,
    last_frame: &Tensor,
    last_point: &Tensor,
    future_points: &Tensor,
) -> Result<(Tensor, Vec<Placement>)> {
    let (b, s, ch, h, w) = composed.dims5()?;
    if ch != 3 || last_frame.dims4()? != (b, 3, h, w) {
        candle_core::bail!(
            "tracked instrument: frames {:?} and last frame {:?} must be RGB of one size",
            composed.dims(),
            last_frame.dims()
        );
    }
    let dtype = composed.dtype();
    let mut frames = composed.to_dtype(candle_core::DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
    let last = last_frame.to_dtype(candle_core::DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
    let lastp = last_point.to_dtype(candle_core::DType::F32)?.to_vec2::<f32>()?;
    let fut = future_points.to_dtype(candle_core::DType::F32)?.to_vec3::<f32>()?;
    if lastp.len() != b || fut.len() != b || fut.iter().any(|f| f.len() != s) {
        candle_core::bail!(
            "tracked instrument: points {:?} and {:?} do not match {b} forecasts of {s} steps",
            last_point.dims(),
            future_points.dims()
        );
    }
    let plane = h * w;
    let frame_len = 3 * plane;
    let mut placements = Vec::with_capacity(b);
    for i in 0..b {
        let image = &last[i * frame_len..(i + 1) * frame_len];
        let to_px = |p: &[f32]| (p[0] as f64 * w as f64, p[1] as f64 * h as f64);
        let from = to_px(&lastp[i]);
        let Some(region) = find(image, h, w, from) else {
            placements.push(Placement::Unfound);
            continue;
        };
        let pivot = port(&region, h, w, from);
        let alpha: Vec<f32> = region.iter().map(|&on| if on { 1.0 } else { 0.0 }).collect();
        for (j, q) in fut[i].iter().enumerate() {
            let to = to_px(q);
            if !(to.0.is_finite() && to.1.is_finite()) {
                continue;
            }
            let moved = pivot_turn(image, (3, h, w), pivot, from, to);
            let cover = pivot_turn(&alpha, (1, h, w), pivot, from, to);
            let out = &mut frames[(i * s + j) * frame_len..(i * s + j + 1) * frame_len];
            for c in 0..3 {
                for p in 0..plane {
                    let a = cover[p];
                    if a > 0.0 {
                        let v = &mut out[c * plane + p];
                        *v += a * (moved[c * plane + p] - *v);
                    }
                }
            }
        }
        placements.push(Placement::Moved {
            pixels: region.iter().filter(|&&on| on).count(),
            port: pivot,
        });
    }
    let frames = Tensor::from_vec(frames, (b, s, 3, h, w), composed.device())?.to_dtype(dtype)?;
    Ok((frames, placements))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A w x w frame of red tissue inside a circular field of view (black outside) with a grey
    /// shaft from `port` (outside the view) to `tip`, 2 px wide.
    fn scene(w: usize, port: (f64, f64), tip: (f64, f64)) -> Vec<f32> {
        let plane = w * w;
        let mut f = vec![0f32; 3 * plane];
        for y in 0..w {
            for x in 0..w {
                let (cx, cy) = (x as f64 / w as f64 - 0.5, y as f64 / w as f64 - 0.5);
                let i = y * w + x;
                if cx.hypot(cy) > 0.5 {
                    continue;
                }
                let (rx, ry) = (x as f64 - port.0, y as f64 - port.1);
                let (sx, sy) = (tip.0 - port.0, tip.1 - port.1);
                let t = ((rx * sx + ry * sy) / (sx * sx + sy * sy)).clamp(0.0, 1.0);
                let d = (rx - t * sx).hypot(ry - t * sy);
                let (r, g, b) = if d <= 2.0 { (0.12, 0.12, 0.13) } else { (0.75, 0.3, 0.3) };
                f[i] = r;
                f[plane + i] = g;
                f[2 * plane + i] = b;
            }
        }
        f
    }

    #[test]
    fn the_instrument_is_found_from_its_tip_and_its_port_lies_past_the_view() {
        let w = 64;
        let (portp, tip) = ((-6.0, -6.0), (30.0, 34.0));
        let f = scene(w, portp, tip);
        let region = find(&f, w, w, tip).expect("the shaft is found");
        let n = region.iter().filter(|&&on| on).count();
        // A 4-5 px wide shaft from the view's edge to the tip, about 35 px long inside the view.
        assert!((60..300).contains(&n), "{n} pixels");
        // No tissue pixel is in it.
        for (i, &on) in region.iter().enumerate() {
            if on {
                assert!(f[i] < 0.2, "pixel {i} is tissue");
            }
        }
        let p = port(&region, w, w, tip);
        let r = (p.0 / w as f64 - 0.5).hypot(p.1 / w as f64 - 0.5);
        assert!((r - PORT_RADIUS).abs() < 1e-6, "port {p:?} at radius {r}");
        // On the shaft's line, on the port's side.
        let (ux, uy) = ((portp.0 - tip.0), (portp.1 - tip.1));
        let (vx, vy) = (p.0 - tip.0, p.1 - tip.1);
        let cos = (ux * vx + uy * vy) / (ux.hypot(uy) * vx.hypot(vy));
        assert!(cos > 0.99, "port {p:?} off the shaft's line (cos {cos})");
    }

    #[test]
    fn nothing_is_found_away_from_grey_pixels_or_in_a_grey_frame() {
        let w = 64;
        let f = scene(w, (-6.0, -6.0), (30.0, 34.0));
        // A tip far from the shaft: no grey pixel within the seed radius.
        assert!(find(&f, w, w, (52.0, 12.0)).is_none());
        // A frame that is all grey: one region covering it, not an instrument.
        let grey = vec![0.5f32; 3 * w * w];
        assert!(find(&grey, w, w, (32.0, 32.0)).is_none());
        // A frame of the wrong length.
        assert!(find(&f[1..], w, w, (30.0, 34.0)).is_none());
    }

    #[test]
    fn the_drawn_instrument_lands_on_the_forecast_tip_and_the_rest_is_the_composers() {
        let w = 64;
        let portp = (-6.0, -6.0);
        let (tip, next) = ((30.0, 34.0), (40.0, 30.0));
        let last = scene(w, portp, tip);
        let truth = scene(w, portp, next);
        // The composer's frame: the tissue with no instrument at all.
        let tissue = scene(w, (-100.0, -100.0), (-99.0, -99.0));
        let composed = Tensor::from_vec(tissue.clone(), (1, 1, 3, w, w), &candle_core::Device::Cpu).unwrap();
        let last_t = Tensor::from_vec(last, (1, 3, w, w), &candle_core::Device::Cpu).unwrap();
        let norm = |p: (f64, f64)| vec![(p.0 / w as f64) as f32, (p.1 / w as f64) as f32];
        let lp = Tensor::from_vec(norm(tip), (1, 2), &candle_core::Device::Cpu).unwrap();
        let fp = Tensor::from_vec(norm(next), (1, 1, 2), &candle_core::Device::Cpu).unwrap();
        let (out, placed) = draw(&composed, &last_t, &lp, &fp).unwrap();
        assert!(matches!(placed[0], Placement::Moved { .. }), "{placed:?}");
        let out = out.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        // The pixel at the forecast tip is the instrument's grey; at the last tip, tissue again.
        let at = |v: &[f32], p: (f64, f64)| v[p.1.round() as usize * w + p.0.round() as usize];
        assert!(at(&out, next) < 0.2, "forecast tip drawn {}", at(&out, next));
        assert!(at(&out, tip) > 0.6, "last tip {}", at(&out, tip));
        // Most of the true shaft is covered: the drawn frame is closer to the truth than the
        // composer's was.
        let err = |v: &[f32]| v.iter().zip(&truth).map(|(a, b)| (a - b).abs()).sum::<f32>();
        assert!(err(&out) < 0.5 * err(&tissue), "{} against {}", err(&out), err(&tissue));
    }

    #[test]
    fn an_unfound_instrument_leaves_the_composers_frames_as_they_were() {
        let w = 32;
        let tissue = scene(w, (-100.0, -100.0), (-99.0, -99.0));
        let dev = candle_core::Device::Cpu;
        let composed = Tensor::from_vec(tissue.clone(), (1, 1, 3, w, w), &dev).unwrap();
        let last_t = Tensor::from_vec(tissue.clone(), (1, 3, w, w), &dev).unwrap();
        let lp = Tensor::new(&[[0.5f32, 0.5]], &dev).unwrap();
        let fp = Tensor::new(&[[[0.6f32, 0.6]]], &dev).unwrap();
        let (out, placed) = draw(&composed, &last_t, &lp, &fp).unwrap();
        assert_eq!(placed, vec![Placement::Unfound]);
        assert_eq!(out.flatten_all().unwrap().to_vec1::<f32>().unwrap(), tissue);
    }
}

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
//! be one instrument) the composer's frames are kept as they are, so a frame is never drawn from a
//! guess.

use candle_core::{DType, Result, Tensor};

use super::composer::{BilinearTap, PivotMap};

/// Largest chroma (max - min of R, G, B in [0, 1]) of an instrument pixel: instruments are grey
/// metal, tissue is red (chroma 0.3 and above on the synthetic clips; not tried on real footage).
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

/// The pixels of the instrument whose tip is at `tip` (pixels) in `frame` ([3, h, w] planes, in
/// [0, 1]): the 4-connected region of grey pixels (chroma below `CHROMA`, brighter than `FLOOR`)
/// that holds the grey pixel nearest the tip within `SEED_RADIUS`. None when there is no such
/// pixel, or the region is smaller than `MIN_PIXELS` or larger than `MAX_SHARE` of the frame.
fn find(frame: &[f32], h: usize, w: usize, tip: (f64, f64)) -> Option<Vec<bool>> {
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
    let (x0, x1) = (
        (tip.0 - reach).floor().max(0.0) as usize,
        ((tip.0 + reach).ceil().max(0.0) as usize).min(w - 1),
    );
    let (y0, y1) = (
        (tip.1 - reach).floor().max(0.0) as usize,
        ((tip.1 + reach).ceil().max(0.0) as usize).min(h - 1),
    );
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
fn port(region: &[bool], h: usize, w: usize, tip: (f64, f64)) -> (f64, f64) {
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

/// The tracked instrument of one forecast, as `track` found it in the last observed frame.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Tracked {
    /// Its pixels in the last observed frame (row-major h x w).
    region: Vec<bool>,
    /// Where its shaft enters, in pixels (`port`).
    port: (f64, f64),
    /// The last observed point, in pixels: where its tip is.
    tip: (f64, f64),
}

/// Per forecast of a batch, the instrument whose tip the last observed point `last_point` [b, 2]
/// (normalised: x / W, y / H) marks in `last_frame` [b, 3, H, W] (`find`, `port`), or None where
/// there is none to find.
pub(crate) fn track(last_frame: &Tensor, last_point: &Tensor) -> Result<Vec<Option<Tracked>>> {
    let (b, ch, h, w) = last_frame.dims4()?;
    if ch != 3 {
        candle_core::bail!("tracked instrument: last frame {:?} is not RGB", last_frame.dims());
    }
    let last = last_frame.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
    let lastp = last_point.to_dtype(DType::F32)?.to_vec2::<f32>()?;
    if lastp.len() != b || lastp.iter().any(|p| p.len() != 2) {
        candle_core::bail!(
            "tracked instrument: last points {:?} do not match {b} frames",
            last_point.dims()
        );
    }
    let frame_len = 3 * h * w;
    Ok((0..b)
        .map(|i| {
            let image = &last[i * frame_len..(i + 1) * frame_len];
            let tip = (lastp[i][0] as f64 * w as f64, lastp[i][1] as f64 * h as f64);
            find(image, h, w, tip).map(|region| Tracked {
                port: port(&region, h, w, tip),
                region,
                tip,
            })
        })
        .collect())
}

/// The forecast frames `composed` [b, s, 3, H, W] with each forecast's tracked instrument, cut from
/// `last_frame` [b, 3, H, W], laid over them turned and scaled about its port so that its tip lands
/// on each forecast point `future_points` [b, s, 2] (normalised), opaque. Its old place, grown by a
/// pixel for its blended edge, is filled from the tissue around it first (`fill`), so the composer's
/// copy of it there does not stay behind as a ghost. A forecast
/// without a tracked instrument, and a step whose point is not finite, keep the composer's frame.
/// The frames are data here (served or scored), so nothing is differentiated.
pub(crate) fn draw(
    composed: &Tensor,
    last_frame: &Tensor,
    tracked: &[Option<Tracked>],
    future_points: &Tensor,
) -> Result<Tensor> {
    let (b, s, ch, h, w) = composed.dims5()?;
    if ch != 3 || last_frame.dims4()? != (b, 3, h, w) {
        candle_core::bail!(
            "tracked instrument: frames {:?} and last frame {:?} must be RGB of one size",
            composed.dims(),
            last_frame.dims()
        );
    }
    let fut = future_points.to_dtype(DType::F32)?.to_vec3::<f32>()?;
    if tracked.len() != b || fut.len() != b || fut.iter().any(|f| f.len() != s) {
        candle_core::bail!(
            "tracked instrument: {} instruments and points {:?} do not match {b} forecasts of {s} steps",
            tracked.len(),
            future_points.dims()
        );
    }
    if tracked.iter().all(Option::is_none) {
        return Ok(composed.clone());
    }
    let dtype = composed.dtype();
    let mut frames = composed.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
    let last = last_frame.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
    let plane = h * w;
    let frame_len = 3 * plane;
    for (i, t) in tracked.iter().enumerate() {
        let Some(t) = t else { continue };
        if t.region.len() != plane {
            candle_core::bail!(
                "tracked instrument: a region of {} pixels for {h}x{w} frames",
                t.region.len()
            );
        }
        let image = &last[i * frame_len..(i + 1) * frame_len];
        let alpha: Vec<f32> = t.region.iter().map(|&on| if on { 1.0 } else { 0.0 }).collect();
        let dark: Vec<bool> = (0..plane)
            .map(|p| image[p].max(image[plane + p]).max(image[2 * plane + p]) <= FLOOR)
            .collect();
        // The black outside the field of view is neither filled nor filled from.
        let vacated: Vec<bool> = dilate(&t.region, h, w)
            .iter()
            .zip(&dark)
            .map(|(&hole, &black)| hole && !black)
            .collect();
        let bounds = Bounds::of(&t.region, h, w);
        for (j, q) in fut[i].iter().enumerate() {
            let to = (q[0] as f64 * w as f64, q[1] as f64 * h as f64);
            if !(to.0.is_finite() && to.1.is_finite()) {
                continue;
            }
            let map = PivotMap::new(t.port, t.tip, to);
            let out = &mut frames[(i * s + j) * frame_len..(i * s + j + 1) * frame_len];
            fill(out, &vacated, &dark, (3, h, w));
            // Only where the turned region can land is sampled (the whole frame when the region
            // touches its border, whose replicated samples reach past it).
            let (xs, ys) = bounds.landing(&map, h, w);
            for y in ys {
                for x in xs.clone() {
                    let p = y * w + x;
                    // Not over the black outside the field of view, where the shaft is not seen.
                    if dark[p] {
                        continue;
                    }
                    let (sx, sy) = map.back((x as f64, y as f64));
                    let at = BilinearTap::new(sx, sy, w, h);
                    let a = at.sample(&alpha);
                    if a > 0.0 {
                        for c in 0..3 {
                            let v = &mut out[c * plane + p];
                            *v += a * (at.sample(&image[c * plane..(c + 1) * plane]) - *v);
                        }
                    }
                }
            }
        }
    }
    Tensor::from_vec(frames, (b, s, 3, h, w), composed.device())?.to_dtype(dtype)
}

/// The bounding box of an instrument region, in pixels (inclusive).
struct Bounds {
    x: (usize, usize),
    y: (usize, usize),
    /// Whether the region touches the frame's border.
    at_border: bool,
}

impl Bounds {
    fn of(region: &[bool], h: usize, w: usize) -> Self {
        let (mut x, mut y) = ((w, 0), (h, 0));
        for (i, _) in region.iter().enumerate().filter(|(_, &on)| on) {
            let (px, py) = (i % w, i / w);
            x = (x.0.min(px), x.1.max(px));
            y = (y.0.min(py), y.1.max(py));
        }
        let at_border = x.0 == 0 || y.0 == 0 || x.1 + 1 >= w || y.1 + 1 >= h;
        Self { x, y, at_border }
    }

    /// The pixel columns and rows where the region, moved by `map`, can have a bilinear weight:
    /// the image of its box grown by a pixel (the sample's reach), grown by one more for rounding.
    fn landing(&self, map: &PivotMap, h: usize, w: usize) -> (std::ops::Range<usize>, std::ops::Range<usize>) {
        if self.at_border || self.x.0 > self.x.1 {
            return (0..w, 0..h);
        }
        let (x0, x1) = (self.x.0 as f64 - 1.0, self.x.1 as f64 + 1.0);
        let (y0, y1) = (self.y.0 as f64 - 1.0, self.y.1 as f64 + 1.0);
        let corners = [(x0, y0), (x1, y0), (x0, y1), (x1, y1)].map(|p| map.forward(p));
        let lo = |v: f64| (v.floor() - 1.0).max(0.0) as usize;
        let (mut ax, mut bx, mut ay, mut by) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
        for (cx, cy) in corners {
            (ax, bx, ay, by) = (ax.min(cx), bx.max(cx), ay.min(cy), by.max(cy));
        }
        let hi = |v: f64, n: usize| ((v.ceil() + 2.0).max(0.0) as usize).min(n);
        (lo(ax).min(w)..hi(bx, w), lo(ay).min(h)..hi(by, h))
    }
}

/// `region` grown by one pixel (8-connected).
fn dilate(region: &[bool], h: usize, w: usize) -> Vec<bool> {
    let mut out = region.to_vec();
    for y in 0..h {
        for x in 0..w {
            if region[y * w + x] {
                for ny in y.saturating_sub(1)..(y + 2).min(h) {
                    for nx in x.saturating_sub(1)..(x + 2).min(w) {
                        out[ny * w + nx] = true;
                    }
                }
            }
        }
    }
    out
}

/// `pixels` ([c, h, w]) with the pixels of `hole` filled from outside it, ring by ring inwards:
/// each pixel of a ring takes the mean of its 8 neighbours already known, a pixel of `unused` never
/// counting as one. A hole with no known pixel around it (the whole frame) is left as it was.
fn fill(pixels: &mut [f32], hole: &[bool], unused: &[bool], (c, h, w): (usize, usize, usize)) {
    let plane = h * w;
    let mut known: Vec<bool> = hole.iter().zip(unused).map(|(&on, &off)| !on && !off).collect();
    // The pixels still to fill; a ring's values are all read before any is written.
    let mut unknown: Vec<usize> = (0..plane).filter(|&i| hole[i]).collect();
    let mut ring = Vec::new();
    while !unknown.is_empty() {
        ring.clear();
        for &i in &unknown {
            let (x, y) = (i % w, i / w);
            let mut sums = [0f32; 3];
            let mut n = 0;
            for ny in y.saturating_sub(1)..(y + 2).min(h) {
                for nx in x.saturating_sub(1)..(x + 2).min(w) {
                    let j = ny * w + nx;
                    if known[j] {
                        n += 1;
                        for (ch, sum) in sums.iter_mut().enumerate().take(c) {
                            *sum += pixels[ch * plane + j];
                        }
                    }
                }
            }
            if n > 0 {
                ring.push((i, sums.map(|v| v / n as f32)));
            }
        }
        if ring.is_empty() {
            return;
        }
        for &(i, mean) in &ring {
            for (ch, v) in mean.iter().enumerate().take(c) {
                pixels[ch * plane + i] = *v;
            }
            known[i] = true;
        }
        unknown.retain(|&i| !known[i]);
    }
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

    /// One forecast of one step: the instrument tracked from `tip` in the w x w frame `last` and
    /// drawn at `next` (pixels) over the composer's frame `composed`; what was tracked and the frame.
    fn drawn(
        composed: &[f32],
        last: &[f32],
        w: usize,
        tip: (f64, f64),
        next: (f64, f64),
    ) -> (Vec<Option<Tracked>>, Vec<f32>) {
        let dev = candle_core::Device::Cpu;
        let composed = Tensor::from_vec(composed.to_vec(), (1, 1, 3, w, w), &dev).unwrap();
        let last = Tensor::from_vec(last.to_vec(), (1, 3, w, w), &dev).unwrap();
        let norm = |p: (f64, f64)| vec![(p.0 / w as f64) as f32, (p.1 / w as f64) as f32];
        let lp = Tensor::from_vec(norm(tip), (1, 2), &dev).unwrap();
        let fp = Tensor::from_vec(norm(next), (1, 1, 2), &dev).unwrap();
        let tracked = track(&last, &lp).unwrap();
        let out = draw(&composed, &last, &tracked, &fp).unwrap();
        (tracked, out.flatten_all().unwrap().to_vec1::<f32>().unwrap())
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
        let (tracked, out) = drawn(&tissue, &last, w, tip, next);
        assert!(tracked[0].is_some(), "the shaft is tracked");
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
    fn the_composers_copy_at_the_last_place_is_filled_with_the_tissue_around_it() {
        let w = 64;
        let portp = (-6.0, -6.0);
        let (tip, next) = ((30.0, 34.0), (44.0, 24.0));
        let last = scene(w, portp, tip);
        // The composer kept the last frame as it was, instrument and all.
        let (_, out) = drawn(&last, &last, w, tip, next);
        let plane = w * w;
        let at = |v: &[f32], c: usize, p: (f64, f64)| v[c * plane + p.1.round() as usize * w + p.0.round() as usize];
        // The last tip is the tissue's red again (R 0.75, G 0.3), the forecast tip the instrument.
        assert!((at(&out, 0, tip) - 0.75).abs() < 0.02 && (at(&out, 1, tip) - 0.3).abs() < 0.02);
        assert!(at(&out, 0, next) < 0.2, "forecast tip drawn {}", at(&out, 0, next));
        // Outside the instrument's old and new places nothing changed.
        let tissue_far = (50.0, 50.0);
        assert_eq!(at(&out, 0, tissue_far), at(&last, 0, tissue_far));
        // The shaft's old middle is tissue too, and the fill stays within the frame's values.
        let shaft_mid = (12.0, 14.0);
        assert!(at(&last, 0, shaft_mid) < 0.2 && at(&out, 0, shaft_mid) > 0.6);
        assert!(out.iter().all(|v| (0.0..=1.0).contains(v)));
    }

    #[test]
    fn a_hole_is_filled_from_its_border_inwards_and_a_frame_with_no_border_is_kept() {
        let (h, w) = (5, 5);
        // Left half 1.0, right half 0.0 (one channel), the middle 3x3 a hole holding 9.0.
        let mut px: Vec<f32> = (0..h * w).map(|i| if i % w < 2 { 1.0 } else { 0.0 }).collect();
        let hole: Vec<bool> = (0..h * w)
            .map(|i| (1..4).contains(&(i % w)) && (1..4).contains(&(i / w)))
            .collect();
        for (v, &on) in px.iter_mut().zip(&hole) {
            if on {
                *v = 9.0;
            }
        }
        fill(&mut px, &hole, &vec![false; h * w], (1, h, w));
        assert!(px.iter().all(|v| (0.0..=1.0).contains(v)), "{px:?}");
        // The hole's left column leans to the left border's 1, its right one to the right's 0.
        assert!(px[2 * w + 1] > px[2 * w + 3], "{px:?}");
        // Pixels marked unused are not read: a bright column beside the hole leaves it as before.
        let mut px2: Vec<f32> = (0..h * w).map(|i| if i % w < 2 { 1.0 } else { 0.0 }).collect();
        let unused: Vec<bool> = (0..h * w).map(|i| i % w == 4).collect();
        for (i, v) in px2.iter_mut().enumerate() {
            if unused[i] {
                *v = 100.0;
            }
        }
        fill(&mut px2, &hole, &unused, (1, h, w));
        assert!(
            (0..h * w).filter(|&i| hole[i]).all(|i| (0.0..=1.0).contains(&px2[i])),
            "{px2:?}"
        );
        assert!(
            px2.iter().enumerate().all(|(i, &v)| !unused[i] || v == 100.0),
            "unused pixels are not filled"
        );
        let mut all = vec![9.0f32; 4];
        fill(&mut all, &[true; 4], &[false; 4], (1, 2, 2));
        assert_eq!(all, vec![9.0; 4]);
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
        let tracked = track(&last_t, &lp).unwrap();
        assert_eq!(tracked, vec![None]);
        let out = draw(&composed, &last_t, &tracked, &fp).unwrap();
        assert_eq!(out.flatten_all().unwrap().to_vec1::<f32>().unwrap(), tissue);
        // A point that is not a number finds nothing either, and does not panic.
        let nan = Tensor::new(&[[f32::NAN, 0.5]], &dev).unwrap();
        assert_eq!(track(&last_t, &nan).unwrap(), vec![None]);
        // Counts and sizes that do not match are refused.
        let small = Tensor::zeros((1, 3, w / 2, w / 2), candle_core::DType::F32, &dev).unwrap();
        assert!(draw(&composed, &small, &tracked, &fp).is_err());
        assert!(draw(&composed, &last_t, &[None, None], &fp).is_err());
        assert!(track(&last_t, &Tensor::new(&[[0.5f32, 0.5], [0.1, 0.1]], &dev).unwrap()).is_err());
    }
}

//! Figures of `surgwam eval`: the qualitative comparison (like the paper's Figure 2) and one plot per
//! metric against the horizon.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use image::{Rgb, RgbImage};

use super::image_metrics::ImageF32;
use super::results::{to_rgb, Evaluation, FigureClip, RowKind};
use super::table::{self, horizon_span, span_result, Cell, METRICS};
use super::trajectory_metrics::Point;
use crate::data::layout::TARGETS;
use crate::model::RolloutMode;
use crate::viz::{self, draw_text, text_width};

/// Columns of the qualitative figure (steps after the last observed anchor).
pub(crate) const FIGURE_STEPS: [usize; 5] = [3, 6, 9, 12, 15];
const TILE_W: u32 = 256;
const LABEL_W: u32 = 170;
const HEADER_H: u32 = 28;
const GAP: u32 = 4;
const INK: Rgb<u8> = Rgb([20, 20, 20]);
const BACKGROUND: Rgb<u8> = Rgb([255, 255, 255]);

/// A colour per row key, stable across plots.
pub(crate) fn row_color(kind: RowKind) -> Rgb<u8> {
    match kind {
        RowKind::Model(RolloutMode::Chunked) => viz::FORECAST,
        RowKind::Model(RolloutMode::Oneshot) => Rgb([220, 50, 60]),
        RowKind::Feedback(f) => match (f.true_latents, f.true_points) {
            (true, true) => Rgb([240, 150, 30]),
            (false, true) => Rgb([30, 170, 170]),
            (true, false) => Rgb([200, 80, 170]),
            (false, false) => Rgb([110, 70, 30]),
        },
        RowKind::DecoderCeiling => Rgb([0, 0, 0]),
        RowKind::NearestNeighbour { .. } => Rgb([170, 170, 40]),
        RowKind::TrajectoryPrior => Rgb([60, 140, 60]),
        RowKind::ConstantVelocity => Rgb([140, 80, 200]),
        RowKind::CopyLast => Rgb([120, 120, 120]),
        RowKind::LastFrame => viz::TRUTH,
        RowKind::DecodedLast => viz::HISTORY,
    }
}

pub(crate) fn write_figures(eval: &Evaluation, out: &Path) -> Result<Vec<PathBuf>> {
    let mut written = Vec::new();
    if !eval.figures.is_empty() {
        let p = out.join("figure_qualitative.png");
        qualitative(eval)?
            .save(&p)
            .with_context(|| format!("cannot write {}", p.display()))?;
        written.push(p);
    }
    for (name, img) in metric_plots(eval)? {
        let p = out.join(name);
        img.save(&p).with_context(|| format!("cannot write {}", p.display()))?;
        written.push(p);
    }
    Ok(written)
}

/// Rows one-shot, chunked, ground truth; columns t+3 ... t+15; tracks drawn over the frames (history
/// green, forecast in the row's colour, truth blue). Tiles have the clip's original aspect ratio.
pub(crate) fn qualitative(eval: &Evaluation) -> Result<RgbImage> {
    let blocks: Vec<RgbImage> = eval.figures.iter().map(|f| clip_block(eval, f)).collect();
    let w = blocks.iter().map(|b| b.width()).max().unwrap_or(1);
    let h = blocks.iter().map(|b| b.height()).sum::<u32>();
    let mut img = RgbImage::from_pixel(w, h, BACKGROUND);
    let mut y = 0;
    for b in blocks {
        image::imageops::overlay(&mut img, &b, 0, y as i64);
        y += b.height();
    }
    Ok(img)
}

/// A row of the qualitative figure: label, frames (None: not evaluated; Some(None): unavailable),
/// points, colour.
type FigureRow<'a> = (
    &'a str,
    Option<Option<&'a Vec<ImageF32>>>,
    Option<&'a Vec<Point>>,
    Rgb<u8>,
);

fn clip_block(eval: &Evaluation, f: &FigureClip) -> RgbImage {
    let clip = &eval.clips[f.clip];
    let (ow, oh) = clip.original_size;
    let tile_h = ((TILE_W as f64 * oh as f64 / ow as f64).round() as u32).max(8);
    let cols = FIGURE_STEPS.len() as u32;
    let (w, h) = (LABEL_W + cols * (TILE_W + GAP), 2 * HEADER_H + 3 * (tile_h + GAP));
    let mut img = RgbImage::from_pixel(w, h, BACKGROUND);
    let title = format!(
        "clip {} ({} difficulty)",
        clip.clip_id,
        clip.difficulty.as_deref().unwrap_or("unknown")
    );
    draw_text(&mut img, &title, 8, 8, 2, INK);
    for (c, s) in FIGURE_STEPS.iter().enumerate() {
        let label = format!("t+{s}");
        let x = LABEL_W + c as u32 * (TILE_W + GAP) + TILE_W / 2 - text_width(&label, 2) / 2;
        draw_text(&mut img, &label, x as i64, (HEADER_H + 8) as i64, 2, INK);
    }
    let find = |mode| f.preds.iter().find(|(k, _)| *k == RowKind::Model(mode));
    let rows: [FigureRow; 3] = [
        (
            "one-shot",
            find(RolloutMode::Oneshot).map(|p| p.1.as_ref()),
            points(eval, f, RolloutMode::Oneshot),
            row_color(RowKind::Model(RolloutMode::Oneshot)),
        ),
        (
            "chunked",
            find(RolloutMode::Chunked).map(|p| p.1.as_ref()),
            points(eval, f, RolloutMode::Chunked),
            row_color(RowKind::Model(RolloutMode::Chunked)),
        ),
        ("ground truth", Some(Some(&f.truth)), Some(&clip.truth_norm), viz::TRUTH),
    ];
    for (r, (label, frames, pred, color)) in rows.iter().enumerate() {
        let y0 = 2 * HEADER_H + r as u32 * (tile_h + GAP);
        draw_text(&mut img, label, 8, (y0 + tile_h / 2) as i64 - 5, 2, INK);
        for (c, &s) in FIGURE_STEPS.iter().enumerate() {
            let x0 = LABEL_W + c as u32 * (TILE_W + GAP);
            let tile = match (frames, pred) {
                (Some(Some(fr)), Some(p)) => {
                    let is_truth = r == 2;
                    track_tile(
                        &fr[s - 1],
                        tile_h,
                        &clip.history_norm,
                        p,
                        &clip.truth_norm,
                        s,
                        *color,
                        is_truth,
                    )
                }
                _ => {
                    let mut t = RgbImage::from_pixel(TILE_W, tile_h, Rgb([200, 200, 200]));
                    let msg = if frames.is_none() {
                        "not evaluated"
                    } else {
                        "unavailable"
                    };
                    draw_text(&mut t, msg, 8, tile_h as i64 / 2 - 5, 2, INK);
                    t
                }
            };
            image::imageops::overlay(&mut img, &tile, x0 as i64, y0 as i64);
        }
    }
    img
}

fn points<'a>(eval: &'a Evaluation, f: &FigureClip, mode: RolloutMode) -> Option<&'a Vec<Point>> {
    let ri = eval.rows.iter().position(|r| r.kind == RowKind::Model(mode))?;
    eval.clips[f.clip].rows[ri].as_ref()?.points_norm.as_ref()
}

/// One tile: the frame at the clip's aspect, the history, the truth up to `step` (thin on prediction
/// rows) and the forecast up to `step`.
#[allow(clippy::too_many_arguments)]
fn track_tile(
    frame: &ImageF32,
    tile_h: u32,
    history: &[Point],
    pred: &[Point],
    truth: &[Point],
    step: usize,
    color: Rgb<u8>,
    is_truth: bool,
) -> RgbImage {
    let mut t = image::imageops::resize(&to_rgb(frame), TILE_W, tile_h, image::imageops::FilterType::CatmullRom);
    let to_tile = |p: &Point| (p[0] * TILE_W as f64, p[1] * tile_h as f64);
    let hist: Vec<_> = history.iter().map(to_tile).collect();
    let last = *hist.last().expect("history");
    let path = |pts: &[Point]| {
        std::iter::once(last)
            .chain(pts[..step].iter().map(to_tile))
            .collect::<Vec<_>>()
    };
    viz::draw_track(&mut t, &hist, 2.0, viz::HISTORY);
    if !is_truth {
        viz::draw_track(&mut t, &path(truth), 1.0, viz::TRUTH);
    }
    viz::draw_track(&mut t, &path(pred), 2.0, color);
    t
}

/// `plot_<metric>.png`: the metric over t+1:k against k = 1..15, one line per row that has it.
pub(crate) fn metric_plots(eval: &Evaluation) -> Result<Vec<(String, RgbImage)>> {
    let all = table::all_clips(eval);
    let mut curves: Vec<Vec<super::table::SpanResult>> = Vec::new();
    for ri in 0..eval.rows.len() {
        curves.push(
            (1..=TARGETS)
                .map(|k| span_result(eval, ri, &all, horizon_span(k)))
                .collect::<Result<_>>()?,
        );
    }
    let mut out = Vec::new();
    for m in METRICS {
        let series: Vec<(String, Vec<f64>, Rgb<u8>)> = eval
            .rows
            .iter()
            .zip(&curves)
            .filter(|(_, c)| matches!(c[0].get(m), Cell::Value(_)))
            .map(|(r, c)| {
                (
                    r.kind.name(),
                    c.iter().map(|s| s.get(m).value().unwrap_or(f64::NAN)).collect(),
                    row_color(r.kind),
                )
            })
            .collect();
        if series.is_empty() {
            continue; // e.g. LPIPS without weights: no plot rather than an empty one
        }
        let refs: Vec<(&str, &[f64], Rgb<u8>)> =
            series.iter().map(|(n, v, c)| (n.as_str(), v.as_slice(), *c)).collect();
        let plot = viz::line_plot(&refs, 720, 420, "horizon k (metric over t+1:k)", false);
        let mut img = RgbImage::from_pixel(plot.width(), plot.height() + HEADER_H, BACKGROUND);
        let name = m.label().trim_end_matches(['↑', '↓', ' ']);
        let title = format!("{name} ({}) vs horizon, {} clips", m.key(), eval.clips.len());
        draw_text(&mut img, &title, 10, 8, 2, INK);
        image::imageops::overlay(&mut img, &plot, 0, HEADER_H as i64);
        out.push((format!("plot_{}.png", m.key()), img));
    }
    Ok(out)
}

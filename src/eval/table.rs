//! Aggregation (per clip over a span's steps, then over clips) and the printed / Markdown tables.

use anyhow::Result;

use super::results::{ClipResult, ClipRow, Evaluation, RowKind, LPIPS_UNAVAILABLE};
use super::trajectory_metrics::{ade, discrete_frechet, fde, hausdorff, path_length_error, Point, Span};
use super::{HORIZONS, SEGMENTS};
use crate::eval::baselines::NeighbourBaseline;

/// Every metric of the evaluation, in table order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Metric {
    Psnr,
    Ssim,
    Lpips,
    AdePx,
    FdePx,
    AdeNorm,
    FdeNorm,
    FrechetPx,
    HausdorffPx,
    /// The benchmark's `trajectory_length_error`: `|L(pred) - L(truth)|` over the span's points.
    TrajectoryLengthErrorPx,
    /// Our variant: both paths start from the last observed anchor, so the first move counts.
    PathLengthErrorFromP5Px,
}

pub(crate) const METRICS: [Metric; 11] = [
    Metric::Psnr,
    Metric::Ssim,
    Metric::Lpips,
    Metric::AdePx,
    Metric::FdePx,
    Metric::AdeNorm,
    Metric::FdeNorm,
    Metric::FrechetPx,
    Metric::HausdorffPx,
    Metric::TrajectoryLengthErrorPx,
    Metric::PathLengthErrorFromP5Px,
];

/// The columns of the paper's Table 1.
pub(crate) const TABLE1: [Metric; 5] = [Metric::Psnr, Metric::Ssim, Metric::Lpips, Metric::AdePx, Metric::FdePx];

impl Metric {
    pub(crate) fn key(self) -> &'static str {
        match self {
            Metric::Psnr => "psnr",
            Metric::Ssim => "ssim",
            Metric::Lpips => "lpips",
            Metric::AdePx => "ade_px",
            Metric::FdePx => "fde_px",
            Metric::AdeNorm => "ade_norm",
            Metric::FdeNorm => "fde_norm",
            Metric::FrechetPx => "frechet_px",
            Metric::HausdorffPx => "hausdorff_px",
            Metric::TrajectoryLengthErrorPx => "trajectory_length_error_px",
            Metric::PathLengthErrorFromP5Px => "path_length_error_from_p5_px",
        }
    }

    /// Column header, with the better direction.
    pub(crate) fn label(self) -> &'static str {
        match self {
            Metric::Psnr => "PSNR ↑",
            Metric::Ssim => "SSIM ↑",
            Metric::Lpips => "LPIPS ↓",
            Metric::AdePx => "ADE ↓",
            Metric::FdePx => "FDE ↓",
            Metric::AdeNorm => "ADE norm ↓",
            Metric::FdeNorm => "FDE norm ↓",
            Metric::FrechetPx => "Fréchet ↓",
            Metric::HausdorffPx => "Hausdorff ↓",
            Metric::TrajectoryLengthErrorPx => "TLE ↓",
            Metric::PathLengthErrorFromP5Px => "PLE p5 ↓",
        }
    }

    pub(crate) fn is_image(self) -> bool {
        matches!(self, Metric::Psnr | Metric::Ssim | Metric::Lpips)
    }

    fn decimals(self) -> usize {
        match self {
            Metric::Psnr => 3,
            Metric::Ssim | Metric::Lpips | Metric::AdeNorm | Metric::FdeNorm => 4,
            _ => 2,
        }
    }
}

/// One table cell.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Cell {
    Value(f64),
    /// The row does not predict this (trajectory baselines have no images and vice versa): "—".
    NotApplicable,
    /// The row or the metric could not be computed (missing predictor, no LPIPS weights).
    Unavailable,
    /// Every frame of every clip was identical to the truth (PSNR = inf).
    Infinite,
}

impl Cell {
    pub(crate) fn value(self) -> Option<f64> {
        match self {
            Cell::Value(v) => Some(v),
            _ => None,
        }
    }

    pub(crate) fn format(self, m: Metric) -> String {
        match self {
            Cell::Value(v) => format!("{v:.*}", m.decimals()),
            Cell::NotApplicable => "—".into(),
            Cell::Unavailable => "unavailable".into(),
            Cell::Infinite => "inf".into(),
        }
    }
}

/// A row's aggregate over a set of clips for one span.
#[derive(Debug, Clone)]
pub(crate) struct SpanResult {
    pub(crate) cells: Vec<(Metric, Cell)>,
    pub(crate) clips: usize,
    /// Frames with PSNR = inf (identical to the truth), left out of the PSNR mean.
    pub(crate) psnr_inf_frames: usize,
}

impl SpanResult {
    pub(crate) fn get(&self, m: Metric) -> Cell {
        self.cells
            .iter()
            .find(|(k, _)| *k == m)
            .map_or(Cell::NotApplicable, |c| c.1)
    }
}

/// One clip's value of `m` on `span`: image metrics averaged over the span's frames (PSNR over its
/// finite frames; None when all are infinite), trajectory metrics on the span's points.
pub(crate) fn clip_value(clip: &ClipResult, r: &ClipRow, m: Metric, span: Span) -> Result<Option<f64>> {
    let mean = |v: &[f64]| -> Result<Option<f64>> {
        let s: Vec<f64> = span.slice(v)?.iter().copied().filter(|x| x.is_finite()).collect();
        Ok((!s.is_empty()).then(|| s.iter().sum::<f64>() / s.len() as f64))
    };
    let traj = |pred: &Option<Vec<Point>>, truth: &[Point], f: fn(&[Point], &[Point]) -> Result<f64>| {
        pred.as_ref().map(|p| f(span.slice(p)?, span.slice(truth)?)).transpose()
    };
    Ok(match m {
        Metric::Psnr => mean(&r.psnr)?,
        Metric::Ssim => mean(&r.ssim)?,
        Metric::Lpips => r.lpips.as_ref().map(|v| mean(v)).transpose()?.flatten(),
        Metric::AdePx => traj(&r.points_px, &clip.truth_px, ade)?,
        Metric::FdePx => traj(&r.points_px, &clip.truth_px, fde)?,
        Metric::AdeNorm => traj(&r.points_norm, &clip.truth_norm, ade)?,
        Metric::FdeNorm => traj(&r.points_norm, &clip.truth_norm, fde)?,
        Metric::FrechetPx => traj(&r.points_px, &clip.truth_px, discrete_frechet)?,
        Metric::HausdorffPx => traj(&r.points_px, &clip.truth_px, hausdorff)?,
        Metric::TrajectoryLengthErrorPx => traj(&r.points_px, &clip.truth_px, path_length_error)?,
        Metric::PathLengthErrorFromP5Px => match &r.points_px {
            None => None,
            Some(p) => {
                // Both paths start from the last observed anchor (docs/METRICS.md).
                let last = *clip.history_px.last().expect("history");
                let with = |s: &[Point]| std::iter::once(last).chain(s.iter().copied()).collect::<Vec<_>>();
                Some(path_length_error(
                    &with(span.slice(p)?),
                    &with(span.slice(&clip.truth_px)?),
                )?)
            }
        },
    })
}

/// Row `row`'s metrics on `span`, averaged over the clips `clips` (indices into `eval.clips`).
pub(crate) fn span_result(eval: &Evaluation, row: usize, clips: &[usize], span: Span) -> Result<SpanResult> {
    let spec = &eval.rows[row];
    let mut cells = Vec::with_capacity(METRICS.len());
    let mut inf = 0;
    for m in METRICS {
        let applicable = if m.is_image() {
            spec.kind.has_images()
        } else {
            spec.kind.has_trajectory()
        };
        let cell = if !applicable {
            Cell::NotApplicable
        } else if spec.unavailable.is_some() || (m == Metric::Lpips && !eval.lpips_available()) {
            Cell::Unavailable
        } else {
            let (mut sum, mut count) = (0.0, 0usize);
            for &c in clips {
                let clip = &eval.clips[c];
                let r = clip.rows[row].as_ref().expect("available row has results");
                if m == Metric::Psnr {
                    inf += span.slice(&r.psnr)?.iter().filter(|x| x.is_infinite()).count();
                }
                if let Some(v) = clip_value(clip, r, m, span)? {
                    sum += v;
                    count += 1;
                }
            }
            match count {
                0 if m == Metric::Psnr && inf > 0 => Cell::Infinite,
                0 => Cell::Unavailable,
                _ => Cell::Value(sum / count as f64),
            }
        };
        cells.push((m, cell));
    }
    Ok(SpanResult {
        cells,
        clips: clips.len(),
        psnr_inf_frames: inf,
    })
}

/// `t+1:k`, the metric at horizon k (k = 1..=15), as used by the curves.
pub(crate) fn horizon_span(k: usize) -> Span {
    Span {
        label: "",
        first: 1,
        last: k,
    }
}

/// Difficulty groups present among the evaluated clips: low, medium, high, then "unknown" (no label).
pub(crate) fn difficulty_groups(eval: &Evaluation) -> Vec<(String, Vec<usize>)> {
    let label = |c: &ClipResult| c.difficulty.clone().unwrap_or_else(|| "unknown".into());
    let mut names: Vec<String> = ["low", "medium", "high"].map(String::from).to_vec();
    for c in &eval.clips {
        if !names.contains(&label(c)) {
            names.push(label(c));
        }
    }
    names
        .into_iter()
        .map(|d| {
            // Positions in `eval.clips` (a shard's clips do not start at split index 0).
            let idx = (0..eval.clips.len()).filter(|&i| label(&eval.clips[i]) == d).collect();
            (d, idx)
        })
        .filter(|(_, idx): &(String, Vec<usize>)| !idx.is_empty())
        .collect()
}

pub(crate) fn all_clips(eval: &Evaluation) -> Vec<usize> {
    (0..eval.clips.len()).collect()
}

/// Header and body rows of a table in the paper's layout: Setting, Segment, then `metrics`; the
/// setting's name is written on the first line of its group only.
pub(crate) fn layout(
    eval: &Evaluation,
    clips: &[usize],
    span_header: &str,
    spans: &[Span],
    metrics: &[Metric],
) -> Result<Vec<Vec<String>>> {
    let mut out = vec![["Setting", span_header]
        .iter()
        .map(|s| s.to_string())
        .chain(metrics.iter().map(|m| m.label().to_string()))
        .collect()];
    for row in 0..eval.rows.len() {
        for (i, span) in spans.iter().enumerate() {
            let r = span_result(eval, row, clips, *span)?;
            let name = if i == 0 {
                eval.rows[row].kind.name().to_string()
            } else {
                String::new()
            };
            let mut line = vec![name, span.label.to_string()];
            line.extend(metrics.iter().map(|&m| r.get(m).format(m)));
            out.push(line);
        }
    }
    Ok(out)
}

fn width(s: &str) -> usize {
    s.chars().count()
}

/// Plain text with aligned columns, a rule under the header and between settings.
pub(crate) fn to_text(t: &[Vec<String>]) -> String {
    let cols = t[0].len();
    let w: Vec<usize> = (0..cols)
        .map(|c| t.iter().map(|r| width(&r[c])).max().unwrap_or(0))
        .collect();
    let line = |r: &Vec<String>| {
        let cells: Vec<String> = r
            .iter()
            .enumerate()
            .map(|(c, s)| {
                let pad = " ".repeat(w[c] - width(s));
                if c < 2 {
                    format!("{s}{pad}")
                } else {
                    format!("{pad}{s}")
                }
            })
            .collect();
        cells.join("  ").trim_end().to_string() + "\n"
    };
    let rule = "-".repeat(w.iter().sum::<usize>() + 2 * (cols - 1)) + "\n";
    let mut s = line(&t[0]) + &rule;
    for (i, r) in t.iter().enumerate().skip(1) {
        if i > 1 && !r[0].is_empty() {
            s += &rule;
        }
        s += &line(r);
    }
    s
}

pub(crate) fn to_markdown(t: &[Vec<String>]) -> String {
    let row = |r: &Vec<String>| format!("| {} |\n", r.join(" | "));
    let mut s = row(&t[0]);
    s += &format!(
        "|{}\n",
        t[0].iter()
            .enumerate()
            .map(|(c, _)| if c < 2 { "---|" } else { "---:|" })
            .collect::<String>()
    );
    for r in &t[1..] {
        s += &row(r);
    }
    s
}

/// Notes printed under the tables: what is unavailable and why, PSNR = inf counts, conventions.
pub(crate) fn notes(eval: &Evaluation) -> Result<Vec<String>> {
    let mut n = Vec::new();
    if !eval.lpips_available() {
        n.push(format!("LPIPS: {LPIPS_UNAVAILABLE}"));
    }
    for r in &eval.rows {
        if let Some(why) = &r.unavailable {
            n.push(format!("{}: unavailable ({why})", r.kind.name()));
        } else if let (RowKind::NearestNeighbour { k }, Some(train)) = (r.kind, eval.neighbour_train_clips) {
            let (ws, wv, wp) = NeighbourBaseline::WEIGHTS;
            let mut s = format!(
                "{}: fitted on the {train} clips of the train split (k = {k}; feature: history relative to p5 x {ws}, \
                 last velocity x {wv}, p5 x {wp}, normalised coordinates)",
                r.kind.name()
            );
            if eval.neighbour_left_out > 0 {
                s += &format!(
                    "; {} evaluated clips are train clips and were left out of their own neighbours",
                    eval.neighbour_left_out
                );
            }
            n.push(s);
        }
    }
    if eval.settings.precision != crate::device::Precision::F32 {
        n.push(format!(
            "Model rows computed with {} matmul weights and products (--dtype; norms, softmax, points in f32)",
            eval.settings.precision.as_str()
        ));
    }
    let e = &eval.ensemble;
    if e.members > 1 {
        use crate::model::config::{EnsembleMean, EnsembleNoise};
        let averaged = match e.mean {
            EnsembleMean::All => "latents and points",
            EnsembleMean::Points => "points (the frames are the noiseless member's)",
        };
        let noise = match e.noise_at {
            EnsembleNoise::History => "history points (the one-shot row averages the same way)",
            EnsembleNoise::Feedback => "fed-back points (the one-shot row is a single forward)",
        };
        n.push(format!(
            "Model rows: the mean of {} predictions (rollout.ensemble), one noiseless and the others in pairs with \
             opposite Gaussian noise of {} of the frame's side on their {noise}; averaged: {averaged}; the \
             diagnosis rows are single rollouts",
            e.members, e.point_noise
        ));
    }
    if eval.trajectory_prior.starts_with("neighbour") {
        n.push(format!(
            "Model rows: the trajectory residual is added to the {} (predictor.traj_prior), not to constant velocity",
            eval.trajectory_prior
        ));
    }
    n.push(format!(
        "Model's trajectory prior alone: the model rows' {} from the observed history with no learned residual \
         (what the rollouts forecast if their trajectory heads output zero), not clipped",
        eval.trajectory_prior.replace('_', " ")
    ));
    if !eval.skipped.is_empty() {
        let shown: Vec<String> = eval
            .skipped
            .iter()
            .take(5)
            .map(|s| format!("{} ({})", s.clip_id, s.problems.first().map_or("", |p| p.as_str())))
            .collect();
        n.push(format!(
            "SKIPPED {} bad clip(s) (--skip-bad-clips; every one in results.json): {}{}",
            eval.skipped.len(),
            shown.join("; "),
            if eval.skipped.len() > 5 { "; ..." } else { "" }
        ));
    }
    if eval.rows.iter().any(|r| matches!(r.kind, RowKind::Feedback(_))) {
        n.push(
            "Diagnosis rows (--diagnose): after each chunk the chunked window slides with the true latents and/or \
             true points of that chunk's steps instead of its own; every chunk's predictions are scored; the decoder \
             ceiling decodes the encoder's latents of the true frames"
                .to_string(),
        );
    }
    let all = all_clips(eval);
    let mut inf = 0;
    for row in 0..eval.rows.len() {
        inf += span_result(eval, row, &all, horizon_span(crate::data::layout::TARGETS))?.psnr_inf_frames;
    }
    if inf > 0 {
        n.push(format!(
            "PSNR: {inf} predicted frames equal their truth exactly (PSNR = inf); means are over finite frames, \
             counts per cell in results.json"
        ));
    }
    let a = &eval.settings;
    n.push(format!(
        "{} clips of the {} split; images scored per frame at {} resolution, SSIM variant '{}'; ADE/FDE/Fréchet/\
         Hausdorff/PLE in original pixels, 'norm' in [x/W, y/H]; — = not predicted by that row (docs/EVALUATION.md)",
        eval.clips.len(),
        a.split,
        match a.score_at {
            super::settings::ScoreAt::Model => format!("model ({0}x{0})", eval.image_size),
            super::settings::ScoreAt::Original => "original".to_string(),
        },
        a.ssim
    ));
    Ok(n)
}

/// Every table as (title, rows): Table 1, the horizons with every metric, and per difficulty
/// (`detail`: segments and horizons with Table 1's columns; otherwise only the horizons).
pub(crate) fn tables(eval: &Evaluation, detail: bool) -> Result<Vec<(String, Vec<Vec<String>>)>> {
    let all = all_clips(eval);
    let mut out = vec![
        (
            "Table 1: segments".to_string(),
            layout(eval, &all, "Segment", &SEGMENTS, &TABLE1)?,
        ),
        (
            "Horizons (benchmark), every metric".to_string(),
            layout(eval, &all, "Horizon", &HORIZONS, &METRICS)?,
        ),
    ];
    let paired = paired_table(eval, &all)?;
    if paired.len() > 1 {
        out.push((
            "Chunked rollout against the bar's rows, paired over clips: mean of (chunked - row) [95% bootstrap interval]"
                .to_string(),
            paired,
        ));
    }
    for (d, idx) in difficulty_groups(eval) {
        let spans: Vec<_> = if detail {
            SEGMENTS.iter().chain(&HORIZONS).copied().collect()
        } else {
            HORIZONS.to_vec()
        };
        out.push((
            format!("Difficulty {d} ({} clips)", idx.len()),
            layout(eval, &idx, "Span", &spans, &TABLE1)?,
        ));
    }
    Ok(out)
}

/// One line per compared row: its name, the metric, then per segment the mean per-clip difference
/// and its interval, marked `better` or `worse` where the interval excludes zero (`eval::paired`).
fn paired_table(eval: &Evaluation, clips: &[usize]) -> Result<Vec<Vec<String>>> {
    let comparisons = super::paired::against_chunked(eval, clips)?;
    let mut out = vec![["Row", "Metric"]
        .iter()
        .map(|s| s.to_string())
        .chain(SEGMENTS.iter().map(|s| s.label.to_string()))
        .collect::<Vec<_>>()];
    let mut rows: Vec<(usize, Metric)> = comparisons.iter().map(|p| (p.row, p.metric)).collect();
    rows.dedup();
    for (row, metric) in rows {
        let mut line = vec![eval.rows[row].kind.name().to_string(), metric.label().to_string()];
        for span in &SEGMENTS {
            let cell = comparisons
                .iter()
                .find(|p| p.row == row && p.metric == metric && p.span == *span)
                .map_or("unavailable".to_string(), |p| {
                    let d = metric.decimals();
                    let verdict = if p.chunked_surely_better() {
                        " better"
                    } else if p.chunked_surely_worse() {
                        " worse"
                    } else {
                        ""
                    };
                    format!(
                        "{:+.d$} [{:+.d$}, {:+.d$}]{verdict}",
                        p.mean_difference, p.interval.0, p.interval.1
                    )
                });
            line.push(cell);
        }
        out.push(line);
    }
    Ok(out)
}

/// What `surgwam eval` prints.
pub fn render_text(eval: &Evaluation) -> String {
    let mut s = String::new();
    match tables(eval, false) {
        Ok(ts) => {
            for (title, t) in ts {
                s += &format!("\n{title}\n{}", to_text(&t));
            }
        }
        Err(e) => s += &format!("cannot build the tables: {e:#}\n"),
    }
    for n in notes(eval).unwrap_or_default() {
        s += &format!("* {n}\n");
    }
    s
}

/// table.md: every table, with difficulty detail, and the notes.
pub(crate) fn render_markdown(eval: &Evaluation) -> Result<String> {
    let mut s = format!(
        "# Evaluation: {} split of {}\n",
        eval.settings.split,
        eval.settings.data.display()
    );
    for (title, t) in tables(eval, true)? {
        s += &format!("\n## {title}\n\n{}", to_markdown(&t));
    }
    s += "\n";
    for n in notes(eval)? {
        s += &format!("- {n}\n");
    }
    Ok(s)
}

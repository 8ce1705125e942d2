//! The files of `surgwam eval` (schemas in docs/EVALUATION.md): table.md, results.json, results.csv,
//! results_by_difficulty.csv, predictions.json, and the figures.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde_json::{json, Map, Value};

use super::results::{to_rgb, ClipResult, Evaluation, Frames, LpipsRecord};
use super::table::{self, horizon_span, span_result, Cell, METRICS};
use super::trajectory_metrics::{Point, Span};
use super::{HORIZONS, SEGMENTS};
use crate::data::layout::TARGETS;
use crate::eval::baselines::NeighbourBaseline;

pub(crate) const RESULTS_SCHEMA: &str = "surgwam-eval-results/1";
pub(crate) const PREDICTIONS_SCHEMA: &str = "surgwam-eval-predictions/1";

/// Writes every output into `out` and returns the paths written (frames excluded: the loop wrote them).
pub fn write_all(eval: &Evaluation, out: &Path) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let mut written = Vec::new();
    let mut put = |name: &str, text: String| -> Result<()> {
        let p = out.join(name);
        std::fs::write(&p, text).with_context(|| format!("cannot write {}", p.display()))?;
        written.push(p);
        Ok(())
    };
    put("table.md", table::render_markdown(eval)?)?;
    put(
        "results.json",
        serde_json::to_string_pretty(&results_json(eval)?)? + "\n",
    )?;
    put("results.csv", csv(eval, false)?)?;
    put("results_by_difficulty.csv", csv(eval, true)?)?;
    put(
        "predictions.json",
        serde_json::to_string_pretty(&predictions_json(eval))? + "\n",
    )?;
    written.extend(super::figures::write_figures(eval, out)?);
    if eval.settings.shard.is_some() {
        written.push(super::shard::write_record(eval, out)?);
    }
    Ok(written)
}

fn cell_json(c: Cell) -> Option<Value> {
    match c {
        Cell::Value(v) => Some(json!(v)),
        Cell::NotApplicable => None,
        Cell::Unavailable | Cell::Infinite => Some(Value::Null),
    }
}

/// `{row key: {span label: {metric: value | null, clips, psnr_inf_frames}}}` over `clips`.
fn spans_json(eval: &Evaluation, clips: &[usize], spans: &[Span]) -> Result<Value> {
    let mut rows = Map::new();
    for (ri, row) in eval.rows.iter().enumerate() {
        let mut by_span = Map::new();
        for span in spans {
            let r = span_result(eval, ri, clips, *span)?;
            let mut m = Map::new();
            for (metric, cell) in &r.cells {
                if let Some(v) = cell_json(*cell) {
                    m.insert(metric.key().into(), v);
                }
            }
            m.insert("clips".into(), json!(r.clips));
            if row.kind.has_images() && row.unavailable.is_none() {
                m.insert("psnr_inf_frames".into(), json!(r.psnr_inf_frames));
            }
            by_span.insert(span.label.into(), Value::Object(m));
        }
        rows.insert(row.kind.key().into(), Value::Object(by_span));
    }
    Ok(Value::Object(rows))
}

/// The chunked rollout against each row the bar names, per segment (`eval::paired`); the list is
/// empty when there is no chunked row to compare.
fn paired_json(eval: &Evaluation, clips: &[usize]) -> Result<Value> {
    let comparisons = super::paired::against_chunked(eval, clips)?;
    Ok(json!({
        "what": "per clip, chunked minus the row on the bar's metric; the mean over clips, a 95% percentile \
                 bootstrap interval of that mean (resampling clips) and the share of clips where chunked is \
                 strictly better; clips without both values are left out",
        "resamples": super::paired::RESAMPLES,
        "comparisons": comparisons.iter().map(|p| json!({
            "row": eval.rows[p.row].kind.key(),
            "metric": p.metric.key(),
            "segment": p.span.label,
            "clips": p.clips,
            "chunked_minus_row": p.mean_difference,
            "interval95": [p.interval.0, p.interval.1],
            "chunked_better_share": p.chunked_better_share,
            "verdict": if p.chunked_surely_better() { "chunked better" }
                else if p.chunked_surely_worse() { "chunked worse" } else { "not resolved" },
        })).collect::<Vec<_>>(),
    }))
}

/// `{row key: {metric: [value at k = 1..=15]}}`: the metric over t+1:k (the horizon-k value).
fn curves_json(eval: &Evaluation) -> Result<Value> {
    let all = table::all_clips(eval);
    let mut rows = Map::new();
    for (ri, row) in eval.rows.iter().enumerate() {
        let results: Vec<_> = (1..=TARGETS)
            .map(|k| span_result(eval, ri, &all, horizon_span(k)))
            .collect::<Result<_>>()?;
        let mut m = Map::new();
        for metric in METRICS {
            if results[0].get(metric) == Cell::NotApplicable {
                continue;
            }
            let v: Vec<Value> = results
                .iter()
                .map(|r| r.get(metric).value().map_or(Value::Null, |x| json!(x)))
                .collect();
            m.insert(metric.key().into(), Value::Array(v));
        }
        rows.insert(row.kind.key().into(), Value::Object(m));
    }
    Ok(Value::Object(rows))
}

fn results_json(eval: &Evaluation) -> Result<Value> {
    let a = &eval.settings;
    let all = table::all_clips(eval);
    let spans: Vec<Span> = SEGMENTS.iter().chain(&HORIZONS).copied().collect();
    let mut difficulty = Map::new();
    for (d, idx) in table::difficulty_groups(eval) {
        difficulty.insert(
            d,
            json!({
                "clips": idx.len(),
                "clip_ids": idx.iter().map(|&i| eval.clips[i].clip_id.clone()).collect::<Vec<_>>(),
                "spans": spans_json(eval, &idx, &spans)?,
            }),
        );
    }
    let lpips = match &eval.lpips {
        LpipsRecord::Available { path } => json!({"status": "available", "weights": path}),
        LpipsRecord::Unavailable { reason } => json!({"status": "unavailable", "reason": reason}),
    };
    Ok(json!({
        "schema": RESULTS_SCHEMA,
        "command": std::env::args().collect::<Vec<_>>(),
        "wall_time_s": eval.wall_s,
        "seconds_per_clip": eval.wall_s / eval.clips.len().max(1) as f64,
        "model": {
            "bundle": a.weights,
            "preset": eval.preset,
            "image_size": eval.image_size,
            "frame_composition": eval.composition.as_str(),
            "trajectory_prior": eval.trajectory_prior,
            "rollout_ensemble": eval.ensemble,
            "weights_sha256": eval.weights_sha256.iter().cloned().collect::<std::collections::BTreeMap<_, _>>(),
            "device": eval.device,
            "precision": a.precision.as_str(),
        },
        "dataset": {
            "root": a.data,
            "split": a.split.as_str(),
            "clips_in_split": eval.dataset_clips,
            "clips_evaluated": eval.clips.len(),
            "max_clips": a.max_clips,
            "shard": a.shard.map(|s| json!({"index": s.index, "count": s.count, "of_clips": eval.clips_total})),
            "latent_cache": eval.cache_dir,
        },
        "protocol": {
            "track": "sparse_20_anchor",
            "history": "anchors 1-5 (frames and points)",
            "targets": "anchors 6-20 (t+1 .. t+15)",
            "segments": SEGMENTS,
            "horizons": HORIZONS,
        },
        "definitions": {
            "docs": ["docs/EVALUATION.md", "docs/METRICS.md"],
            "score_at": a.score_at.as_str(),
            "ssim_variant": a.ssim.name(),
            "lpips": lpips,
            "psnr": "10 log10(1 / MSE) on [0, 1] images, data range 1; per frame, mean over the span's \
                     finite frames, then mean over clips; frames identical to the truth (inf) are left out \
                     and counted in psnr_inf_frames; a cell whose frames are all inf is null",
            "image_aggregation": "per frame, mean over the span's steps, then mean over clips",
            "trajectory_units": "*_px: original-image pixels (normalised prediction times (W, H) of the clip); \
                                 *_norm: [x/W, y/H]",
            "trajectory_length_error": "the benchmark's: |L(pred) - L(truth)| over the span's points (docs/METRICS.md)",
            "path_length_error_from_p5": "the same with both paths prefixed with the last observed anchor",
            "constant_velocity": "p5 + k (p5 - p4), clipped to [0, W] x [0, H] in pixels",
            "model_points": "the predictor's normalised points, not clipped",
            "trajectory_prior": "the model's trajectory prior (model.trajectory_prior) from the observed history with \
                                 no learned residual: what the rollouts forecast if their trajectory heads output zero; \
                                 normalised, not clipped",
            "last_frame": "anchor 5's frame repeated for the 15 steps",
            "decoded_last_latent": "decoder(step-5 latent state of the history), repeated",
            "nearest_neighbour": {
                "what": "p5 + mean over the k nearest train-split histories of (their future - their own p5), \
                         in normalised coordinates, clipped to [0, 1]; Euclidean distance on the weighted feature; \
                         an evaluated clip that is a train clip is left out of its own neighbours",
                "feature": "w_shape (p_i - p5) for i = 1..4, w_velocity (p5 - p4), w_position p5",
                "weights": {
                    "shape": NeighbourBaseline::WEIGHTS.0,
                    "velocity": NeighbourBaseline::WEIGHTS.1,
                    "position": NeighbourBaseline::WEIGHTS.2,
                },
                "k_requested": a.neighbours,
                "train_clips": eval.neighbour_train_clips,
                "left_out_own_clip": eval.neighbour_left_out,
            },
            "diagnose": a.diagnose,
            "chunked_teacher_forced": "chunked predictor; after each chunk the window slides with the true latents \
                                       and true points of that chunk's steps",
            "chunked_true_points": "chunked predictor; fed back: predicted latents, true points",
            "chunked_true_latents": "chunked predictor; fed back: true latents, predicted points",
            "decoder_ceiling": "decoder(encoder latents of the true frames of anchors 6-20): the upper bound of \
                                the image metrics; no trajectory",
        },
        "skipped_clips": eval.skipped.iter().map(|s| json!({
            "clip_id": s.clip_id,
            "index": s.index,
            "problems": s.problems,
        })).collect::<Vec<_>>(),
        "rows": eval.rows.iter().map(|r| json!({
            "key": r.kind.key(),
            "name": r.kind.name(),
            "status": if r.unavailable.is_some() { "unavailable" } else { "ok" },
            "reason": r.unavailable,
            "images": r.kind.has_images(),
            "trajectory": r.kind.has_trajectory(),
        })).collect::<Vec<_>>(),
        "segments": spans_json(eval, &all, &SEGMENTS)?,
        "horizons": spans_json(eval, &all, &HORIZONS)?,
        "paired_with_chunked": paired_json(eval, &all)?,
        "by_difficulty": difficulty,
        "curves": curves_json(eval)?,
    }))
}

/// Long format: `setting,segment,metric,value` (or `difficulty,...` first when `by_difficulty`).
/// Unavailable values are written as `unavailable`, PSNR cells of only identical frames as `inf`;
/// metrics a row does not predict are omitted.
fn csv(eval: &Evaluation, by_difficulty: bool) -> Result<String> {
    let groups = if by_difficulty {
        table::difficulty_groups(eval)
            .into_iter()
            .map(|(d, i)| (Some(d), i))
            .collect()
    } else {
        vec![(None, table::all_clips(eval))]
    };
    let mut s = if by_difficulty { "difficulty," } else { "" }.to_string() + "setting,segment,metric,value\n";
    for (d, idx) in groups {
        for (ri, row) in eval.rows.iter().enumerate() {
            for span in SEGMENTS.iter().chain(&HORIZONS) {
                let r = span_result(eval, ri, &idx, *span)?;
                let prefix = d.as_ref().map_or(String::new(), |d| format!("{d},"));
                for (m, c) in &r.cells {
                    let v = match c {
                        Cell::Value(v) => format!("{v}"),
                        Cell::NotApplicable => continue,
                        Cell::Unavailable => "unavailable".into(),
                        Cell::Infinite => "inf".into(),
                    };
                    s += &format!("{prefix}{},{},{},{v}\n", row.kind.key(), span.label, m.key());
                }
                s += &format!("{prefix}{},{},clips,{}\n", row.kind.key(), span.label, r.clips);
            }
        }
    }
    Ok(s)
}

fn pts(p: &[Point]) -> Value {
    json!(p.iter().map(|q| [q[0], q[1]]).collect::<Vec<_>>())
}

fn clip_json(eval: &Evaluation, c: &ClipResult) -> Value {
    let mut preds = Map::new();
    for (row, r) in eval.rows.iter().zip(&c.rows) {
        let mut m = Map::new();
        match (r, &row.unavailable) {
            (_, Some(why)) => {
                m.insert("unavailable".into(), json!(why));
            }
            (Some(r), None) => {
                if let (Some(n), Some(p)) = (&r.points_norm, &r.points_px) {
                    m.insert("points_norm".into(), pts(n));
                    m.insert("points_px".into(), pts(p));
                }
                if !r.frames.is_empty() {
                    m.insert("frames".into(), json!(r.frames));
                }
            }
            (None, None) => {}
        }
        preds.insert(row.kind.key().into(), Value::Object(m));
    }
    json!({
        "index": c.index,
        "clip_id": c.clip_id,
        "difficulty": c.difficulty,
        "original_size": [c.original_size.0, c.original_size.1],
        "history": {"points_norm": pts(&c.history_norm), "points_px": pts(&c.history_px),
                    "frames": c.anchor_frames[..c.history_px.len()].iter().map(|p| crate::files::absolute(p)).collect::<Vec<_>>()},
        "truth": {"points_norm": pts(&c.truth_norm), "points_px": pts(&c.truth_px),
                  "frames": c.anchor_frames[c.history_px.len()..].iter().map(|p| crate::files::absolute(p)).collect::<Vec<_>>()},
        "predictions": preds,
    })
}

fn predictions_json(eval: &Evaluation) -> Value {
    json!({
        "schema": PREDICTIONS_SCHEMA,
        "image_size": eval.image_size,
        "frames_note": "predicted frames are PNG at model resolution, paths relative to this file's directory; \
                        last_frame, history and truth frames are the dataset's original files, as absolute paths",
        "clips": eval.clips.iter().map(|c| clip_json(eval, c)).collect::<Vec<_>>(),
    })
}

/// Writes one row's predicted frames of one clip under `clip_dir` (relative to `out`) and returns
/// their paths, one per predicted step: `{key}_t+NN.png` per step, one `{key}.png` for a frame held
/// over every step, and for the last observed frame its own file (`last_observed`, made absolute).
pub(crate) fn write_row_frames(
    out: &Path,
    clip_dir: &str,
    key: &str,
    frames: &Frames,
    last_observed: &Path,
) -> Result<Vec<String>> {
    let write = |rel: String, img: &super::image_metrics::ImageF32| -> Result<String> {
        to_rgb(img)
            .save(out.join(&rel))
            .with_context(|| format!("cannot write {rel}"))?;
        Ok(rel)
    };
    Ok(match frames {
        Frames::None => Vec::new(),
        Frames::Steps(f) => f
            .iter()
            .enumerate()
            .map(|(k, img)| write(format!("{clip_dir}/{key}_t+{:02}.png", k + 1), img))
            .collect::<Result<_>>()?,
        Frames::Held(img) => vec![write(format!("{clip_dir}/{key}.png"), img)?; TARGETS],
        Frames::LastObserved => vec![crate::files::absolute(last_observed); TARGETS],
    })
}

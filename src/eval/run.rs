//! The evaluation loop: every clip of the split through every row (`predict`), its frames written
//! (`outputs`) and scored per predicted step (`Scorer`), into the types of `results`. Aggregation over
//! steps and clips is in `table`.

use std::path::Path;
use std::time::Instant;

use anyhow::{ensure, Context, Result};
use candle_core::{Device, Tensor};

use super::image_metrics::{psnr, ssim, tensor_to_images, ImageF32};
use super::lpips::{LpipsStatus, DEFAULT_WEIGHTS};
use super::resize::resize_bicubic;
use super::results::{
    ClipResult, ClipRow, Evaluation, FigureClip, Frames, LpipsRecord, Row, RowKind, LPIPS_UNAVAILABLE,
};
use super::settings::{EvalSettings, ScoreAt};
use super::trajectory_metrics::Point;
use crate::data::layout::{HISTORY, TARGETS};
use crate::data::{Dataset, LatentCache, Split};
use crate::eval::baselines::{constant_velocity, copy_last, NeighbourBaseline};
use crate::model::rollout::{rollout_with_feedback, Feedback};
use crate::model::{LatentState, RolloutMode, WorldModel};

/// Frames per LPIPS forward pass (bounds memory at original resolution).
const LPIPS_BATCH: usize = 5;

/// Loads the bundle onto `device` and the split, then evaluates every clip (see docs/EVALUATION.md):
/// each row predicts (`predict`), its frames are written (`outputs::write_row_frames`), then scored
/// (`Scorer::score_frames`).
pub fn evaluate(args: &EvalSettings, out_dir: &Path, device: &Device) -> Result<Evaluation> {
    let start = Instant::now();
    // What runs, which results.json and the table report: f32 where a bf16 request cannot run.
    let resolved = EvalSettings {
        precision: args.precision.resolve(device),
        ..args.clone()
    };
    let args = &resolved;
    let model = load_for_eval(args, device)?;
    let cfg = &model.cfg;
    let (ds, mut skipped) = if args.skip_bad_clips {
        Dataset::open_skipping_bad(&args.data, args.split, cfg.encoder.image_size)?
    } else {
        (
            Dataset::open(&args.data, args.split, cfg.encoder.image_size)?,
            Vec::new(),
        )
    };
    for s in &skipped {
        tracing::warn!(clip = %s.clip_id, problems = %s.problems.join("; "), "skipped a bad clip");
    }
    let n = args.max_clips.map_or(ds.len(), |m| m.min(ds.len()));
    ensure!(
        n > 0,
        "the {} split of {} has no clips to evaluate",
        args.split,
        args.data.display()
    );
    let range = args.shard.map_or(0..n, |s| s.range(n));
    if let Some(s) = args.shard {
        ensure!(
            !range.is_empty(),
            "shard {s} of {n} clips is empty: split {n} clips into at most {n} shards"
        );
    }
    let cache = match &args.cache {
        Some(root) => {
            let hash = model
                .encoder_sha256()
                .context("the encoder's weights hash is unknown")?
                .to_string();
            Some(LatentCache::open_or_build(root, &ds, &model, &hash, device)?)
        }
        None => None,
    };
    let lpips = if args.no_lpips {
        LpipsStatus::unavailable(LPIPS_UNAVAILABLE)
    } else {
        match LpipsStatus::resolve_or_default(args.lpips.as_deref(), device)? {
            LpipsStatus::Unavailable { reason } => {
                LpipsStatus::unavailable(format!("{LPIPS_UNAVAILABLE}; default {DEFAULT_WEIGHTS}: {reason}"))
            }
            ok => ok,
        }
    };
    let neighbours = fit_neighbours_with(&args.data, args.neighbours, cfg.encoder.image_size, args.skip_bad_clips);
    let rows = rows(&model, args, &neighbours);
    let diagnosis_rows = rows
        .iter()
        .any(|r| r.unavailable.is_none() && matches!(r.kind, RowKind::Feedback(_) | RowKind::DecoderCeiling));
    let mut neighbour_left_out = 0;
    let figure_set = figure_clips(&ds, n, args.figure_clips);
    std::fs::create_dir_all(out_dir.join("frames")).with_context(|| format!("cannot create {}", out_dir.display()))?;

    let bar = progress_bar(range.len(), args.quiet);
    let mut clips = Vec::with_capacity(range.len());
    let mut figures = Vec::new();
    for i in range {
        let clip = match ClipInputs::load(&model, &ds, cache.as_ref(), i, diagnosis_rows, args.score_at) {
            Ok(clip) => clip,
            Err(e) if args.skip_bad_clips => {
                let clip_id = ds.clips()[i].clip_id.clone();
                tracing::warn!(clip = %clip_id, error = %format!("{e:#}"), "skipped a bad clip");
                skipped.push(crate::data::SkippedClip {
                    clip_id,
                    index: Some(i),
                    problems: vec![format!("{e:#}")],
                });
                continue;
            }
            Err(e) => return Err(e),
        };
        let info = &clip.sample.info;
        let clip_dir = format!("frames/{}", safe_name(&info.clip_id));
        std::fs::create_dir_all(out_dir.join(&clip_dir))?;
        let scorer = Scorer {
            truth: &clip.truth,
            lpips: &lpips,
            variant: args.ssim,
        };
        let want_figure = figure_set.contains(&i);
        let mut fig_preds = Vec::new();
        let mut results = Vec::with_capacity(rows.len());
        for row in &rows {
            if row.unavailable.is_some() {
                results.push(None);
                if want_figure {
                    fig_preds.push((row.kind, None));
                }
                continue;
            }
            let pred = predict(row.kind, &model, &clip, &neighbours)?;
            if let RowKind::NearestNeighbour { .. } = row.kind {
                neighbour_left_out += usize::from(pred.left_out);
            }
            let frames = super::outputs::write_row_frames(
                out_dir,
                &clip_dir,
                row.kind.key(),
                &pred.frames,
                &info.anchor_frames[HISTORY - 1],
            )?;
            let mut r = ClipRow {
                frames,
                ..ClipRow::default()
            };
            if let Some((psnr, ssim, lpips)) = scorer.score_frames(&pred.frames, &clip.last_frame)? {
                (r.psnr, r.ssim, r.lpips) = (psnr, ssim, lpips);
            }
            if let Some((norm, px)) = pred.points {
                (r.points_norm, r.points_px) = (Some(norm), Some(px));
            }
            if want_figure {
                if let (RowKind::Model(_), Frames::Steps(f)) = (row.kind, pred.frames) {
                    fig_preds.push((row.kind, Some(f)));
                }
            }
            results.push(Some(r));
        }
        let (history_px, truth_px) = info.points_px.split_at(HISTORY);
        let norm = info.points_norm();
        let (history_norm, truth_norm) = norm.split_at(HISTORY);
        clips.push(ClipResult {
            index: i,
            clip_id: info.clip_id.clone(),
            difficulty: info.difficulty.clone(),
            original_size: info.original_size,
            history_norm: history_norm.to_vec(),
            history_px: history_px.to_vec(),
            truth_norm: truth_norm.to_vec(),
            truth_px: truth_px.to_vec(),
            anchor_frames: info.anchor_frames.clone(),
            rows: results,
        });
        if want_figure {
            figures.push(FigureClip {
                clip: clips.len() - 1,
                truth: clip.model_res[HISTORY..].to_vec(),
                preds: fig_preds,
            });
        }
        if let Some(b) = &bar {
            b.inc(1);
        }
    }
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    Ok(Evaluation {
        settings: args.clone(),
        rows,
        clips,
        figures,
        lpips: LpipsRecord::of(&lpips),
        image_size: cfg.encoder.image_size,
        preset: cfg.preset.clone(),
        composition: cfg.decoder.composition,
        trajectory_prior: model.trajectory_prior_description(),
        ensemble: super::results::RolloutEnsemble {
            members: cfg.rollout.ensemble,
            point_noise: cfg.rollout.ensemble_point_noise,
            noise_at: cfg.rollout.ensemble_noise_at,
            mean: cfg.rollout.ensemble_mean,
        },
        device: crate::device::describe(device),
        weights_sha256: model.weights_sha256.clone(),
        dataset_clips: ds.len(),
        clips_total: n,
        cache_dir: cache.map(|c| c.dir().to_path_buf()),
        neighbour_train_clips: neighbours.as_ref().ok().map(|f| f.baseline.len()),
        neighbour_left_out,
        skipped,
        wall_s: start.elapsed().as_secs_f64(),
    })
}

/// The bundle with the evaluation's frame-composition overrides, checked against the protocol.
fn load_for_eval(args: &EvalSettings, device: &Device) -> Result<WorldModel> {
    let mut model = WorldModel::load_as(&args.weights, None, device, args.precision.matmul_dtype())
        .with_context(|| format!("cannot load the model bundle {}", args.weights.display()))?;
    if let Some(c) = args.composition {
        ensure!(
            c != crate::model::FrameComposition::Composer || model.composer.is_some(),
            "--composition composer needs a trained composer: {} has no {}",
            args.weights.display(),
            crate::model::bundle::COMPOSER
        );
        model.cfg.decoder.composition = c;
    }
    if let Some(b) = args.composition_deadband {
        ensure!(
            b.is_finite() && b >= 0.0,
            "--composition-deadband must be a finite number >= 0, got {b}"
        );
        model.cfg.decoder.composition_deadband = b;
    }
    if let Some(m) = args.ensemble {
        model.cfg.rollout.ensemble = m;
    }
    if let Some(s) = args.ensemble_noise {
        model.cfg.rollout.ensemble_point_noise = s;
    }
    model
        .cfg
        .validate()
        .context("the bundle's config with the evaluation's overrides")?;
    let r = &model.cfg.rollout;
    ensure!(
        r.history == HISTORY && r.horizon >= TARGETS && TARGETS.is_multiple_of(r.chunk),
        "the protocol needs history {HISTORY} and {TARGETS} predicted steps; the model has history {}, chunk {}, \
         horizon {}",
        r.history,
        r.chunk,
        r.horizon
    );
    Ok(model)
}

/// One clip, ready for every row: its latents, its truth frames at model and scoring resolution.
struct ClipInputs {
    sample: crate::data::ClipSample,
    /// The encoded history (steps 1-5).
    history: LatentState,
    /// Every step's true latents and points (history, then anchors 6-20), for the diagnosis rows.
    truth_state: Option<LatentState>,
    /// All 20 anchor frames at model resolution.
    model_res: Vec<ImageF32>,
    /// [1, 3, size, size]: what a forecast's frames are composed onto (`FrameComposition`).
    last_model_frame: Tensor,
    /// Anchors 6-20 at the scoring resolution.
    truth: Vec<ImageF32>,
    /// Anchor 5 at the scoring resolution.
    last_frame: ImageF32,
}

impl ClipInputs {
    fn load(
        model: &WorldModel,
        ds: &Dataset,
        cache: Option<&LatentCache>,
        i: usize,
        with_truth: bool,
        score_at: ScoreAt,
    ) -> Result<Self> {
        let sample = ds.get(i)?;
        let cached = cache.map(|c| c.get(i)).transpose()?;
        let history = match &cached {
            Some(cc) => LatentState {
                mid: cc.mid.narrow(0, 0, HISTORY)?.unsqueeze(0)?,
                last: cc.last.narrow(0, 0, HISTORY)?.unsqueeze(0)?,
                points: sample.history_points()?.unsqueeze(0)?,
            },
            None => model.encode_history(
                &sample.history_frames()?.unsqueeze(0)?,
                &sample.history_points()?.unsqueeze(0)?,
            )?,
        };
        let truth_state = if with_truth {
            Some(match &cached {
                Some(cc) => LatentState {
                    mid: cc.mid.narrow(0, 0, HISTORY + TARGETS)?.unsqueeze(0)?,
                    last: cc.last.narrow(0, 0, HISTORY + TARGETS)?.unsqueeze(0)?,
                    points: sample.points_norm.narrow(0, 0, HISTORY + TARGETS)?.unsqueeze(0)?,
                },
                None => encode_truth(model, &sample, &history)?,
            })
        } else {
            None
        };
        let model_res = tensor_to_images(&sample.frames)?;
        let last_model_frame = sample.frames.narrow(0, HISTORY - 1, 1)?;
        let info = &sample.info;
        let (truth, last_frame) = match score_at {
            ScoreAt::Model => (model_res[HISTORY..].to_vec(), model_res[HISTORY - 1].clone()),
            ScoreAt::Original => (
                info.anchor_frames[HISTORY..]
                    .iter()
                    .map(|p| load_original(p))
                    .collect::<Result<Vec<_>>>()?,
                load_original(&info.anchor_frames[HISTORY - 1])?,
            ),
        };
        Ok(Self {
            sample,
            history,
            truth_state,
            model_res,
            last_model_frame,
            truth,
            last_frame,
        })
    }

    fn truth_state(&self) -> Result<&LatentState> {
        self.truth_state
            .as_ref()
            .context("the diagnosis rows need the true latents")
    }
}

/// What one row predicts for one clip, before it is written and scored.
struct Prediction {
    /// Normalised points and the same in original pixels, for the trajectory rows.
    points: Option<(Vec<Point>, Vec<Point>)>,
    frames: Frames,
    /// The nearest-neighbour row left the clip's own train entry out of its neighbours.
    left_out: bool,
}

impl Prediction {
    fn new(points: Option<(Vec<Point>, Vec<Point>)>, frames: Frames) -> Self {
        Self {
            points,
            frames,
            left_out: false,
        }
    }
}

/// Row `kind`'s prediction for `clip`.
fn predict(
    kind: RowKind,
    model: &WorldModel,
    clip: &ClipInputs,
    neighbours: &std::result::Result<NeighbourFit, String>,
) -> Result<Prediction> {
    let info = &clip.sample.info;
    let (w, h) = info.original_size;
    let with_px = |norm: Vec<Point>| {
        let px = to_px(&norm, w, h);
        Some((norm, px))
    };
    let model_frames = |pred: &LatentState| -> Result<Frames> {
        let rendered = model.render(pred, &clip.history, &clip.last_model_frame, 0)?;
        Ok(Frames::Steps(tensor_to_images(&rendered.get(0)?)?))
    };
    let history_px = &info.points_px[..HISTORY];
    Ok(match kind {
        RowKind::Model(mode) => {
            let pred = model.rollout(&clip.history, mode, TARGETS)?;
            Prediction::new(with_px(state_points(&pred)?), model_frames(&pred)?)
        }
        RowKind::Feedback(feed) => {
            let pred = rollout_with_feedback(
                model.predictor(RolloutMode::Chunked)?,
                &model.cfg.rollout,
                clip.truth_state()?,
                TARGETS,
                feed,
            )?;
            Prediction::new(with_px(state_points(&pred)?), model_frames(&pred)?)
        }
        RowKind::DecoderCeiling => {
            let decoded = model.decode(&clip.truth_state()?.narrow_steps(HISTORY, TARGETS)?)?;
            Prediction::new(None, Frames::Steps(tensor_to_images(&decoded.get(0)?)?))
        }
        RowKind::NearestNeighbour { .. } => {
            let fit = neighbours.as_ref().map_err(|e| anyhow::anyhow!("{e}"))?;
            let skip = fit.train_index.get(&info.clip_id).copied();
            let history_norm = &info.points_norm()[..HISTORY];
            // Clipped to the image, as the constant-velocity baseline is.
            let pts = fit
                .baseline
                .predict_excluding(history_norm, skip)?
                .into_iter()
                .map(|p| [p[0].clamp(0.0, 1.0), p[1].clamp(0.0, 1.0)])
                .collect();
            Prediction {
                left_out: skip.is_some(),
                ..Prediction::new(with_px(pts), Frames::None)
            }
        }
        RowKind::TrajectoryPrior => {
            // Both predictors carry the same prior (the bundle's bank and config); either gives it.
            let predictor = model
                .predictor(RolloutMode::Chunked)
                .or_else(|_| model.predictor(RolloutMode::Oneshot))?;
            let points = predictor.prior_points(&clip.history.points)?;
            Prediction::new(with_px(first_clip_points(&points)?), Frames::None)
        }
        RowKind::ConstantVelocity | RowKind::CopyLast => {
            // Rules in pixels, as the benchmark states them.
            let px = if kind == RowKind::CopyLast {
                copy_last(history_px, TARGETS)
            } else {
                constant_velocity(history_px, TARGETS, (w, h))
            };
            let norm = px.iter().map(|p| [p[0] / w as f64, p[1] / h as f64]).collect();
            Prediction::new(Some((norm, px)), Frames::None)
        }
        RowKind::LastFrame => Prediction::new(None, Frames::LastObserved),
        RowKind::DecodedLast => {
            let decoded = model.decode(&clip.history.narrow_steps(HISTORY - 1, 1)?)?;
            Prediction::new(None, Frames::Held(ImageF32::from_tensor(&decoded.get(0)?.get(0)?)?))
        }
    })
}

/// The feedback of the diagnosis rows, in table order.
pub(crate) const DIAGNOSIS_FEEDBACK: [Feedback; 3] = [
    Feedback::TEACHER_FORCED,
    Feedback {
        true_latents: false,
        true_points: true,
    },
    Feedback {
        true_latents: true,
        true_points: false,
    },
];

/// The nearest-neighbour baseline fitted on the train split, and which train clip each id is (so an
/// evaluated clip that is itself a train clip is left out of its own neighbours).
pub struct NeighbourFit {
    /// The fitted baseline.
    pub baseline: NeighbourBaseline,
    pub(crate) train_index: std::collections::HashMap<String, usize>,
}

/// Fits the nearest-neighbour baseline on the points of `root`'s train split (annotations only; no
/// frame is decoded). Err is the reason the row is unavailable.
pub fn fit_neighbours(root: &Path, k: usize, image_size: usize) -> std::result::Result<NeighbourFit, String> {
    fit_neighbours_with(root, k, image_size, false)
}

/// [`fit_neighbours`], leaving unusable train clips out when `skip_bad` (`--skip-bad-clips`).
fn fit_neighbours_with(
    root: &Path,
    k: usize,
    image_size: usize,
    skip_bad: bool,
) -> std::result::Result<NeighbourFit, String> {
    let one_line = |e: anyhow::Error| format!("{e:#}").replace('\n', "; ");
    let (hist, fut, ids) = train_trajectories_with(root, image_size, skip_bad).map_err(one_line)?;
    let mut train_index = std::collections::HashMap::new();
    for (i, id) in ids.into_iter().enumerate() {
        train_index.entry(id).or_insert(i);
    }
    let baseline = NeighbourBaseline::fit(&hist, &fut, k).map_err(one_line)?;
    Ok(NeighbourFit { baseline, train_index })
}

/// The normalised history (anchors 1-5) and future (anchors 6-20) of every clip of `root`'s train
/// split (annotations only; no frame is decoded): what a nearest-neighbour bank is fitted on.
pub fn train_trajectories(root: &Path, image_size: usize) -> Result<(Paths, Paths)> {
    let (h, f, _) = train_trajectories_with(root, image_size, false)?;
    Ok((h, f))
}

/// One path of points per clip.
pub type Paths = Vec<Vec<Point>>;
/// Histories, futures and clip ids of a split.
type Trajectories = (Paths, Paths, Vec<String>);

fn train_trajectories_with(root: &Path, image_size: usize, skip_bad: bool) -> Result<Trajectories> {
    let opened = if skip_bad {
        Dataset::open_skipping_bad(root, Split::Train, image_size).map(|(ds, _)| ds)
    } else {
        Dataset::open(root, Split::Train, image_size)
    };
    let ds = opened.with_context(|| format!("cannot read the train split of {}", root.display()))?;
    ensure!(!ds.is_empty(), "the train split of {} has no clips", root.display());
    let (mut hist, mut fut, mut ids) = (Vec::new(), Vec::new(), Vec::new());
    for c in ds.clips() {
        let norm = c.points_norm();
        let (h, f) = norm.split_at(HISTORY);
        hist.push(h.to_vec());
        fut.push(f[..TARGETS].to_vec());
        ids.push(c.clip_id.clone());
    }
    Ok((hist, fut, ids))
}

/// The table's rows in order: requested model modes (unavailable when the bundle lacks the predictor),
/// the diagnosis rows with `--diagnose`, then the trajectory and image baselines.
fn rows(model: &WorldModel, args: &EvalSettings, neighbours: &std::result::Result<NeighbourFit, String>) -> Vec<Row> {
    let no_predictor = |mode| {
        model
            .predictor(mode)
            .is_err()
            .then(|| format!("the bundle has no {}", crate::model::bundle::predictor(mode)))
    };
    let mut out = Vec::new();
    for mode in [RolloutMode::Chunked, RolloutMode::Oneshot] {
        if !args.modes.contains(&mode) {
            continue;
        }
        out.push(Row {
            kind: RowKind::Model(mode),
            unavailable: no_predictor(mode),
        });
    }
    if args.diagnose {
        for feed in DIAGNOSIS_FEEDBACK {
            out.push(Row {
                kind: RowKind::Feedback(feed),
                unavailable: no_predictor(RolloutMode::Chunked),
            });
        }
        // Needs the encoder and the decoder only.
        out.push(Row {
            kind: RowKind::DecoderCeiling,
            unavailable: None,
        });
    }
    for kind in [RowKind::ConstantVelocity, RowKind::CopyLast] {
        out.push(Row {
            kind,
            unavailable: None,
        });
    }
    out.push(Row {
        kind: RowKind::NearestNeighbour {
            k: neighbours.as_ref().map_or(args.neighbours, |f| f.baseline.k()),
        },
        unavailable: neighbours.as_ref().err().cloned(),
    });
    let no_prior = no_predictor(RolloutMode::Chunked).and(no_predictor(RolloutMode::Oneshot));
    out.push(Row {
        kind: RowKind::TrajectoryPrior,
        unavailable: no_prior.map(|_| "the bundle has no predictor to take the trajectory prior from".to_string()),
    });
    for kind in [RowKind::LastFrame, RowKind::DecodedLast] {
        out.push(Row {
            kind,
            unavailable: None,
        });
    }
    out
}

/// The whole clip's latent state without a cache: the history as given, then the encoder's grids of
/// anchors 6-20 by the model's causal rule (step t from frames t-1 and t, as `encode_history` and the
/// latent cache do for the history) and the true points.
fn encode_truth(model: &WorldModel, sample: &crate::data::ClipSample, history: &LatentState) -> Result<LatentState> {
    let frames = sample.frames.unsqueeze(0)?;
    let steps: Vec<usize> = (HISTORY..HISTORY + TARGETS).collect();
    let out = model
        .encoder
        .forward(&model.encoder.step_clips(&frames, model.cfg.causal_rule, &steps)?)?;
    let future = LatentState {
        mid: out.mid.unsqueeze(0)?,
        last: out.last.unsqueeze(0)?,
        points: sample.points_norm.narrow(0, HISTORY, TARGETS)?.unsqueeze(0)?,
    };
    Ok(LatentState::cat_steps(&[history, &future])?)
}

/// The points of a single-clip state as `f64` pairs.
fn state_points(state: &LatentState) -> Result<Vec<Point>> {
    first_clip_points(&state.points)
}

/// The first clip's points of a [b, steps, 2] tensor, whatever its dtype.
fn first_clip_points(points: &candle_core::Tensor) -> Result<Vec<Point>> {
    let pts: Vec<Vec<f32>> = points.get(0)?.to_dtype(candle_core::DType::F32)?.to_vec2()?;
    Ok(pts.iter().map(|p| [p[0] as f64, p[1] as f64]).collect())
}

/// The first `k` of the evaluated clips, high-difficulty clips first, each group in split order.
pub(crate) fn figure_clips(ds: &Dataset, n: usize, k: usize) -> Vec<usize> {
    let high = |i: &usize| ds.clips()[*i].difficulty.as_deref() == Some("high");
    let (mut a, b): (Vec<usize>, Vec<usize>) = (0..n).partition(high);
    a.extend(b);
    a.truncate(k);
    a
}

struct Scorer<'a> {
    truth: &'a [ImageF32],
    lpips: &'a LpipsStatus,
    variant: super::image_metrics::SsimVariant,
}

type Scores = (Vec<f64>, Vec<f64>, Option<Vec<f64>>);

impl Scorer<'_> {
    /// The prediction at the truth's size (bicubic upsample for `--score-at original`).
    fn at_truth_size(&self, img: &ImageF32) -> Result<ImageF32> {
        let t = &self.truth[0];
        if (img.height, img.width) == (t.height, t.width) {
            Ok(img.clone())
        } else {
            resize_bicubic(img.view(), t.height, t.width)
        }
    }

    /// The scores of a row's frames (None for a trajectory-only row); `last_frame` is anchor 5 at the
    /// scoring resolution.
    fn score_frames(&self, frames: &Frames, last_frame: &ImageF32) -> Result<Option<Scores>> {
        Ok(match frames {
            Frames::None => None,
            Frames::Steps(f) => {
                let scored: Vec<ImageF32> = f.iter().map(|x| self.at_truth_size(x)).collect::<Result<_>>()?;
                Some(self.score(&scored.iter().collect::<Vec<_>>())?)
            }
            Frames::Held(img) => {
                let scored = self.at_truth_size(img)?;
                Some(self.score(&[&scored; TARGETS])?)
            }
            Frames::LastObserved => Some(self.score(&[last_frame; TARGETS])?),
        })
    }

    /// PSNR, SSIM and LPIPS of each predicted step against its truth frame.
    fn score(&self, preds: &[&ImageF32]) -> Result<Scores> {
        let mut p = Vec::with_capacity(preds.len());
        let mut s = Vec::with_capacity(preds.len());
        for (a, b) in preds.iter().zip(self.truth) {
            p.push(psnr(a.view(), b.view())?);
            s.push(ssim(a.view(), b.view(), self.variant)?);
        }
        let lpips = match self.lpips.model() {
            None => None,
            Some(m) => {
                let mut v = Vec::with_capacity(preds.len());
                for (pa, tb) in preds.chunks(LPIPS_BATCH).zip(self.truth.chunks(LPIPS_BATCH)) {
                    let a = Tensor::stack(&pa.iter().map(|x| x.to_tensor()).collect::<Result<Vec<_>>>()?, 0)?;
                    let b = Tensor::stack(&tb.iter().map(|x| x.to_tensor()).collect::<Result<Vec<_>>>()?, 0)?;
                    v.extend(m.distance(&a, &b)?.into_iter().map(f64::from));
                }
                Some(v)
            }
        };
        Ok((p, s, lpips))
    }
}

fn to_px(norm: &[Point], w: u32, h: u32) -> Vec<Point> {
    super::trajectory_metrics::to_pixels(norm, w as f64, h as f64)
}

/// Reads an original frame file as a planar RGB image in [0, 1] (no resize).
pub fn load_original(path: &Path) -> Result<ImageF32> {
    let img = crate::data::frame_file::decode(path)?.into_rgb8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    let mut data = vec![0f32; 3 * w * h];
    for (i, px) in img.pixels().enumerate() {
        for c in 0..3 {
            data[c * w * h + i] = px.0[c] as f32 / 255.0;
        }
    }
    ImageF32::new(data, 3, h, w)
}

/// A clip id usable as a directory name ('/' and '\' become '_').
pub(crate) fn safe_name(id: &str) -> String {
    id.chars()
        .map(|c| if matches!(c, '/' | '\\') { '_' } else { c })
        .collect()
}

fn progress_bar(n: usize, quiet: bool) -> Option<indicatif::ProgressBar> {
    if quiet {
        return None;
    }
    let bar = indicatif::ProgressBar::new(n as u64);
    let style = indicatif::ProgressStyle::with_template("eval [{bar:30}] {pos}/{len} clips  {per_sec}  eta {eta}")
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
        .progress_chars("=> ");
    bar.set_style(style);
    Some(bar)
}

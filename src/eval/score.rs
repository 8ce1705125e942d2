//! `surgwam score`: the image metrics of this project for frames that anything made, so that other
//! models' outputs are scored exactly as ours are: one pair of files, two folders matched by file
//! name, or the predictions folder that `surgwam eval` writes (each row's frames against the truth).
//!
//! PSNR (data range 1), SSIM in every variant asked for, LPIPS when weights are given (never shown
//! as 0 when they are not). Definitions: docs/METRICS.md.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::rc::Rc;

use anyhow::{bail, ensure, Context, Result};
use serde_json::{json, Value};

use super::image_metrics::{psnr, ssim, ImageF32, SsimVariant};
use super::lpips::{Lpips, NO_WEIGHTS_GIVEN};
use super::resize::resize_bicubic;
use super::run::load_original;

/// The schema name of the JSON report.
pub const SCORE_SCHEMA: &str = "surgwam-score/1";

/// What to score.
#[derive(Debug, Clone, PartialEq)]
pub enum ScoreInput {
    /// A predicted image file against a truth image file.
    Pair {
        /// The predicted image.
        prediction: PathBuf,
        /// The ground truth.
        truth: PathBuf,
    },
    /// Every image of one folder against the image of the same file name in the other.
    Folders {
        /// Folder of predicted images (PNG or JPEG, not recursive).
        predictions: PathBuf,
        /// Folder of truth images with the same file names.
        truth: PathBuf,
    },
    /// The output folder of `surgwam eval`: every row's frames in its predictions.json against the
    /// clip's truth frames, grouped by row.
    EvalPredictions {
        /// The folder that holds predictions.json.
        dir: PathBuf,
    },
}

/// How to score.
#[derive(Debug, Clone, PartialEq)]
pub struct ScoreSettings {
    /// What to score.
    pub input: ScoreInput,
    /// SSIM variants, in report order.
    pub ssim: Vec<SsimVariant>,
    /// LPIPS weights: one file, or several that together hold the network (for example torchvision's
    /// AlexNet and lpips' linear layers); none makes LPIPS unavailable.
    pub lpips: Vec<PathBuf>,
    /// Resize a prediction to its truth's size (bicubic, as `surgwam eval --score-at original`) when
    /// they differ; without it a size mismatch is an error.
    pub resize: bool,
}

/// The scores of one pair.
#[derive(Debug, Clone, PartialEq)]
pub struct PairScore {
    /// The predicted image.
    pub prediction: PathBuf,
    /// Its truth.
    pub truth: PathBuf,
    /// The group it is averaged in: the row of an eval predictions folder, else "all".
    pub group: String,
    /// PSNR in dB (infinite when the images are equal).
    pub psnr: f64,
    /// One SSIM per asked-for variant, in [`ScoreSettings::ssim`] order.
    pub ssim: Vec<f64>,
    /// LPIPS, when weights were given.
    pub lpips: Option<f64>,
}

/// Every pair's scores and how LPIPS went.
#[derive(Debug, Clone)]
pub struct ScoreReport {
    /// The SSIM variants, in the order of every pair's `ssim`.
    pub ssim_variants: Vec<SsimVariant>,
    /// Every scored pair, in input order.
    pub pairs: Vec<PairScore>,
    /// The LPIPS weights used, or why LPIPS is unavailable.
    pub lpips: Result<Vec<PathBuf>, String>,
    /// Truth images of a folder comparison that no prediction matched (reported, not scored).
    pub unmatched_truth: usize,
}

/// Scores every pair of `settings.input`.
pub fn score(settings: &ScoreSettings, device: &candle_core::Device) -> Result<ScoreReport> {
    ensure!(!settings.ssim.is_empty(), "name at least one SSIM variant");
    let (pairs, unmatched_truth) = pairs_of(&settings.input)?;
    ensure!(!pairs.is_empty(), "nothing to score: no image pairs found");
    let lpips = if settings.lpips.is_empty() {
        None
    } else {
        let files: Vec<&Path> = settings.lpips.iter().map(PathBuf::as_path).collect();
        Some(Lpips::load_files(&files, device)?)
    };
    let mut images = Images::default();
    let mut out = Vec::with_capacity(pairs.len());
    for (prediction, truth, group) in pairs {
        let (p, t) = (images.get(&prediction)?, images.get(&truth)?);
        let resized;
        let p = if (p.height, p.width) == (t.height, t.width) {
            &*p
        } else {
            resized = resize_to_truth(&p, &t, settings.resize)
                .with_context(|| format!("{} against {}", prediction.display(), truth.display()))?;
            &resized
        };
        let ssims = settings
            .ssim
            .iter()
            .map(|&v| ssim(p.view(), t.view(), v))
            .collect::<Result<Vec<_>>>()?;
        let lp = match &lpips {
            Some(m) => Some(m.distance(&p.to_tensor()?.unsqueeze(0)?, &t.to_tensor()?.unsqueeze(0)?)?[0] as f64),
            None => None,
        };
        out.push(PairScore {
            psnr: psnr(p.view(), t.view())?,
            ssim: ssims,
            lpips: lp,
            prediction,
            truth,
            group,
        });
    }
    Ok(ScoreReport {
        ssim_variants: settings.ssim.clone(),
        pairs: out,
        lpips: match lpips {
            Some(_) => Ok(settings.lpips.clone()),
            None => Err(NO_WEIGHTS_GIVEN.to_string()),
        },
        unmatched_truth,
    })
}

/// Decoded images by path. An eval folder pairs every row's frames with the same truth frames, and
/// its last-frame row names one file for all 15 steps, so each file is decoded once. Pairs come clip
/// by clip, so holding the last few dozen files is enough.
#[derive(Default)]
struct Images {
    decoded: HashMap<PathBuf, Rc<ImageF32>>,
}

impl Images {
    const KEEP: usize = 64;

    fn get(&mut self, path: &Path) -> Result<Rc<ImageF32>> {
        if let Some(img) = self.decoded.get(path) {
            return Ok(img.clone());
        }
        if self.decoded.len() >= Self::KEEP {
            self.decoded.clear();
        }
        let img = Rc::new(load_original(path)?);
        self.decoded.insert(path.to_path_buf(), img.clone());
        Ok(img)
    }
}

/// The prediction `p` at the truth's size when `resize`, else the error that names both sizes.
fn resize_to_truth(p: &ImageF32, t: &ImageF32, resize: bool) -> Result<ImageF32> {
    let (ps, ts) = ((p.height, p.width), (t.height, t.width));
    ensure!(
        resize,
        "the prediction is {}x{} but the truth is {}x{} (width x height); pass --resize to resize predictions \
         to the truth's size (bicubic)",
        ps.1,
        ps.0,
        ts.1,
        ts.0
    );
    resize_bicubic(p.view(), ts.0, ts.1)
}

type Pairs = Vec<(PathBuf, PathBuf, String)>;

fn pairs_of(input: &ScoreInput) -> Result<(Pairs, usize)> {
    match input {
        ScoreInput::Pair { prediction, truth } => Ok((vec![(prediction.clone(), truth.clone(), "all".to_string())], 0)),
        ScoreInput::Folders { predictions, truth } => folder_pairs(predictions, truth),
        ScoreInput::EvalPredictions { dir } => Ok((eval_pairs(dir)?, 0)),
    }
}

fn images_in(dir: &Path) -> Result<Vec<String>> {
    let mut names = Vec::new();
    for entry in std::fs::read_dir(dir).with_context(|| format!("cannot read the folder {}", dir.display()))? {
        let entry = entry?;
        let name = entry.file_name().to_string_lossy().into_owned();
        let ext = Path::new(&name)
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        if entry.file_type()?.is_file() && matches!(ext.as_deref(), Some("png" | "jpg" | "jpeg")) {
            names.push(name);
        }
    }
    names.sort();
    Ok(names)
}

fn folder_pairs(pred_dir: &Path, truth_dir: &Path) -> Result<(Pairs, usize)> {
    let preds = images_in(pred_dir)?;
    let truths = images_in(truth_dir)?;
    let truth_names: HashSet<&String> = truths.iter().collect();
    let pred_names: HashSet<&String> = preds.iter().collect();
    let missing: Vec<&String> = preds.iter().filter(|n| !truth_names.contains(n)).collect();
    if !missing.is_empty() {
        let shown: Vec<&str> = missing.iter().take(5).map(|s| s.as_str()).collect();
        bail!(
            "{} of {} predictions have no truth image of the same name in {}: {}{}",
            missing.len(),
            preds.len(),
            truth_dir.display(),
            shown.join(", "),
            if missing.len() > 5 { ", ..." } else { "" }
        );
    }
    let unmatched = truths.iter().filter(|n| !pred_names.contains(n)).count();
    let pairs = preds
        .into_iter()
        .map(|n| (pred_dir.join(&n), truth_dir.join(&n), "all".to_string()))
        .collect();
    Ok((pairs, unmatched))
}

fn eval_pairs(dir: &Path) -> Result<Pairs> {
    let path = dir.join("predictions.json");
    let text = std::fs::read_to_string(&path).with_context(|| format!("cannot read {}", path.display()))?;
    let v: Value = serde_json::from_str(&text).with_context(|| format!("{} is not JSON", path.display()))?;
    ensure!(
        v["schema"].as_str() == Some(super::outputs::PREDICTIONS_SCHEMA),
        "{} is not a surgwam eval predictions file (schema {:?}, expected {})",
        path.display(),
        v["schema"],
        super::outputs::PREDICTIONS_SCHEMA
    );
    let strings = |v: &Value, what: &str| -> Result<Vec<String>> {
        v.as_array()
            .with_context(|| format!("{}: {what} is not a list", path.display()))?
            .iter()
            .map(|s| {
                s.as_str()
                    .map(str::to_string)
                    .with_context(|| format!("{}: {what} holds a non-string", path.display()))
            })
            .collect()
    };
    let mut pairs = Vec::new();
    let clips = v["clips"]
        .as_array()
        .with_context(|| format!("{}: no clips list", path.display()))?;
    for clip in clips {
        let id = clip["clip_id"].as_str().unwrap_or("?");
        let truth = strings(&clip["truth"]["frames"], &format!("clip {id} truth.frames"))?;
        let Some(preds) = clip["predictions"].as_object() else {
            bail!("{}: clip {id} has no predictions object", path.display());
        };
        for (row, p) in preds {
            if p.get("frames").is_none() {
                continue;
            }
            let frames = strings(&p["frames"], &format!("clip {id} {row}.frames"))?;
            ensure!(
                frames.len() == truth.len(),
                "{}: clip {id} row {row} has {} frames for {} truth frames",
                path.display(),
                frames.len(),
                truth.len()
            );
            for (f, t) in frames.iter().zip(&truth) {
                // Predicted frames are relative to the predictions file; dataset files are absolute.
                pairs.push((dir.join(f), PathBuf::from(t), row.clone()));
            }
        }
    }
    Ok(pairs)
}

/// The means over one group's pairs.
#[derive(Debug, Clone, PartialEq)]
pub struct GroupMean {
    /// The group (eval row, or "all").
    pub group: String,
    /// Pairs in it.
    pub pairs: usize,
    /// Mean PSNR in dB (infinite if any pair is equal).
    pub psnr: f64,
    /// Mean SSIM per variant, in report order.
    pub ssim: Vec<f64>,
    /// Mean LPIPS, when available.
    pub lpips: Option<f64>,
}

impl ScoreReport {
    /// Means over the pairs of each group, groups in name order.
    pub fn means(&self) -> Vec<GroupMean> {
        let mut groups: BTreeMap<&str, Vec<&PairScore>> = BTreeMap::new();
        for p in &self.pairs {
            groups.entry(&p.group).or_default().push(p);
        }
        groups
            .into_iter()
            .map(|(g, ps)| -> GroupMean {
                let n = ps.len() as f64;
                let psnr = ps.iter().map(|p| p.psnr).sum::<f64>() / n;
                let ssim = (0..self.ssim_variants.len())
                    .map(|i| ps.iter().map(|p| p.ssim[i]).sum::<f64>() / n)
                    .collect();
                let lpips = ps.iter().map(|p| p.lpips).sum::<Option<f64>>().map(|s| s / n);
                GroupMean {
                    group: g.to_string(),
                    pairs: ps.len(),
                    psnr,
                    ssim,
                    lpips,
                }
            })
            .collect()
    }

    /// The report as JSON (schema [`SCORE_SCHEMA`]); infinite PSNR is written as "inf".
    pub fn to_json(&self) -> Value {
        let num = |x: f64| if x.is_finite() { json!(x) } else { json!(format!("{x}")) };
        let variants: Vec<String> = self.ssim_variants.iter().map(|v| v.to_string()).collect();
        let ssim_obj =
            |s: &[f64]| -> Value { Value::Object(variants.iter().cloned().zip(s.iter().map(|&x| num(x))).collect()) };
        json!({
            "schema": SCORE_SCHEMA,
            "psnr_data_range": 1.0,
            "ssim_variants": variants,
            "lpips": match &self.lpips {
                Ok(files) => json!({"available": true, "weights": files}),
                Err(reason) => json!({"available": false, "reason": reason}),
            },
            "unmatched_truth_images": self.unmatched_truth,
            "pairs": self.pairs.iter().map(|p| json!({
                "prediction": p.prediction,
                "truth": p.truth,
                "group": p.group,
                "psnr": num(p.psnr),
                "ssim": ssim_obj(&p.ssim),
                "lpips": p.lpips,
            })).collect::<Vec<_>>(),
            "means": self.means().into_iter().map(|m| json!({
                "group": m.group, "pairs": m.pairs, "psnr": num(m.psnr), "ssim": ssim_obj(&m.ssim), "lpips": m.lpips,
            })).collect::<Vec<_>>(),
        })
    }

    /// Writes [`Self::to_json`] to `path` (atomically: a reader never sees half a file).
    pub fn write_json(&self, path: &Path) -> Result<()> {
        crate::files::write_atomic(path, serde_json::to_string_pretty(&self.to_json())?.as_bytes())
    }

    /// The means per group as a text table, then how LPIPS went.
    pub fn render_text(&self) -> String {
        let mut s = format!("{:<28} {:>6} {:>9}", "group", "pairs", "PSNR dB");
        for v in &self.ssim_variants {
            s += &format!(" {:>16}", format!("SSIM {v}"));
        }
        s += &format!(" {:>8}\n", "LPIPS");
        for m in self.means() {
            s += &format!("{:<28} {:>6} {:>9.3}", m.group, m.pairs, m.psnr);
            for x in &m.ssim {
                s += &format!(" {x:>16.4}");
            }
            s += &match m.lpips {
                Some(l) => format!(" {l:>8.4}\n"),
                None => format!(" {:>8}\n", "n/a"),
            };
        }
        match &self.lpips {
            Ok(files) => {
                let shown: Vec<String> = files.iter().map(|f| f.display().to_string()).collect();
                s += &format!("LPIPS: weights {}\n", shown.join(" + "));
            }
            Err(reason) => s += &format!("LPIPS: unavailable ({reason})\n"),
        }
        if self.unmatched_truth > 0 {
            s += &format!(
                "{} truth images had no prediction of the same name (not scored)\n",
                self.unmatched_truth
            );
        }
        s
    }
}

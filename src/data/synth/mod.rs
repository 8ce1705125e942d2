//! `surgwam synth`: a synthetic suturing benchmark written in the SurgWMBench final layout.
//!
//! What it writes (everything the real benchmark has except `videos/`, whose source videos do not
//! exist here; `source_video_path` still names where they would be, and
//! `metadata/source_videos.json` says they are absent):
//!
//! - `clips/<patient>/<trajectory>/frames/<j:06>.png` for every dense frame, `annotation.json`;
//! - `interpolations/<patient>/<trajectory>.linear.json` (linear between the 20 anchors);
//! - `manifests/{train,val,test,all}.jsonl`, `metadata/*.json`.
//!
//! Dense frames: a clip has `num_frames = 19 * step + 1` frames with `step` drawn per clip from
//! `--frame-steps`, and the anchors sit every `step` frames (first 0, last num_frames - 1, as in the
//! real data). Every dense frame is rendered, so the layout is complete. The default step is 1
//! (20 frames, all anchors) because a 480x270 PNG of textured tissue is ~110 KB and the protocol
//! only reads anchors; `--frame-steps 1,2` gives clips of 20 or 39 frames with unlabelled frames
//! between the anchors, as the real benchmark has.
//!
//! Patients (scene families) stand for source videos: each has its own tissue, incision and
//! instrument port, and all its clips are throws along its incision. Splits are made over patients
//! (about 70 / 15 / 15 %, at least one patient each), so a source video is never in two splits.
//! About one trajectory id in twenty carries a `*`, spelt U+F021 in the ids (manifest and annotation
//! `trajectory_id`) as in the real data, so every tool meets that quirk; the paths in the files are
//! spelt as on disk, with the `*`, which is what the benchmark's reference validator requires.
//!
//! Determinism: every random choice comes from `Rng::derive(seed, [stream, index])`, so a clip does
//! not depend on the thread that made it or on the clips before it; JSON is written from structs
//! (fixed field order) and PNGs with fixed encoder settings. The same seed gives the same bytes.

pub(crate) mod motion;
pub(crate) mod raster;
pub(crate) mod render;
pub(crate) mod writer;

use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use anyhow::Context;
use serde_json::json;

use super::layout::{ManifestRow, Split, STAR_ALIAS};
use crate::rng::Rng;
use motion::ClipPlan;
use render::PatientScene;

const PATIENT_STREAM: u64 = 1;
const CLIP_STREAM: u64 = 2;
const SPLIT_STREAM: u64 = 3;
/// Average clips per patient, about the real benchmark's 1,637 segments over 50 videos.
const CLIPS_PER_PATIENT: usize = 25;

/// Settings of the synthetic benchmark; the output is a pure function of them (not of `threads`).
#[derive(Debug, Clone)]
pub struct SynthConfig {
    /// Number of clips over all splits.
    pub clips: usize,
    /// Seed of every random stream.
    pub seed: u64,
    /// Original frame width in pixels.
    pub width: usize,
    /// Original frame height in pixels.
    pub height: usize,
    /// Dense frames per anchor interval, one drawn per clip: num_frames = 19 * step + 1.
    pub frame_steps: Vec<usize>,
    /// Worker threads; the output does not depend on it.
    pub threads: usize,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            clips: 1000,
            seed: 0,
            width: 480,
            height: 270,
            frame_steps: vec![1],
            threads: std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        }
    }
}

/// Where a clip sits in the dataset.
#[derive(Debug, Clone)]
pub struct ClipSpec {
    pub(crate) index: usize,
    /// 0-based patient index.
    pub patient: usize,
    /// The patient's id as the files spell it (`video_01`, ...), also the source video id.
    pub patient_id: String,
    /// As the files spell it (U+F021 where the directory has '*').
    pub trajectory_id: String,
    /// The split the clip's patient belongs to (patients never span splits).
    pub split: Split,
    pub(crate) source_frame_start: i64,
}

/// Number of patients for `clips` clips: about 25 clips each, and at least three (one per split)
/// where there are that many clips.
pub fn num_patients(clips: usize) -> usize {
    clips.div_ceil(CLIPS_PER_PATIENT).max(3).min(clips.max(1))
}

/// The split of every patient: shuffled, then test and val take about 15 % each.
pub(crate) fn patient_splits(cfg: &SynthConfig) -> Vec<Split> {
    let p = num_patients(cfg.clips);
    let mut order: Vec<usize> = (0..p).collect();
    Rng::derive(cfg.seed, &[SPLIT_STREAM]).shuffle(&mut order);
    let held = if p >= 3 {
        ((p as f64 * 0.15).round() as usize).max(1)
    } else {
        0
    };
    let mut splits = vec![Split::Train; p];
    for (rank, &patient) in order.iter().enumerate() {
        if rank < held {
            splits[patient] = Split::Test;
        } else if rank < 2 * held {
            splits[patient] = Split::Val;
        }
    }
    splits
}

pub(crate) fn patient_id(patient: usize) -> String {
    format!("video_{:02}", patient + 1)
}

/// Where each clip of the dataset sits: patient, ids and split, in generation order.
pub fn clip_specs(cfg: &SynthConfig) -> Vec<ClipSpec> {
    let p = num_patients(cfg.clips);
    let splits = patient_splits(cfg);
    (0..cfg.clips)
        .map(|i| {
            let patient = i % p;
            let n = i / p;
            let star = if i % 20 == 7 {
                format!("{STAR_ALIAS}b")
            } else {
                String::new()
            };
            ClipSpec {
                index: i,
                patient,
                patient_id: patient_id(patient),
                trajectory_id: format!("{}_seg{n:03}{star}", patient_id(patient)),
                split: splits[patient],
                source_frame_start: 600 * n as i64 + 6 * (i % 37) as i64,
            }
        })
        .collect()
}

/// The scene of one patient, drawn from its own random stream.
pub fn patient_scene(cfg: &SynthConfig, patient: usize) -> PatientScene {
    PatientScene::sample(
        &mut Rng::derive(cfg.seed, &[PATIENT_STREAM, patient as u64]),
        cfg.width as f64,
        cfg.height as f64,
    )
}

/// The scene and motion of a clip, exactly as `generate` renders it.
pub fn clip_plan(cfg: &SynthConfig, spec: &ClipSpec, scene: &PatientScene) -> ClipPlan {
    let mut rng = Rng::derive(cfg.seed, &[CLIP_STREAM, spec.index as u64]);
    ClipPlan::sample(
        &mut rng,
        cfg.width as f64,
        cfg.height as f64,
        scene.port,
        &|s| scene.incision_at(s),
        &cfg.frame_steps,
    )
}

/// Writes the dataset into `out`, which must not exist or be empty.
pub fn generate(cfg: &SynthConfig, out: &Path) -> anyhow::Result<()> {
    anyhow::ensure!(cfg.clips > 0, "--clips must be positive");
    anyhow::ensure!(
        cfg.width >= 16 && cfg.height >= 9,
        "image size {}x{} is too small",
        cfg.width,
        cfg.height
    );
    anyhow::ensure!(
        !cfg.frame_steps.is_empty() && cfg.frame_steps.iter().all(|&s| s >= 1),
        "--frame-steps must list positive integers"
    );
    if out.exists() && std::fs::read_dir(out)?.next().is_some() {
        anyhow::bail!("{} exists and is not empty; choose a new directory", out.display());
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;

    let specs = clip_specs(cfg);
    let scenes: Vec<PatientScene> = (0..num_patients(cfg.clips)).map(|p| patient_scene(cfg, p)).collect();
    let rows: Mutex<Vec<Option<ManifestRow>>> = Mutex::new(vec![None; specs.len()]);
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let failure: Mutex<Option<anyhow::Error>> = Mutex::new(None);
    let start = Instant::now();
    let every = (cfg.clips / 20).max(1);
    std::thread::scope(|s| {
        for _ in 0..cfg.threads.max(1) {
            s.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= specs.len() || failure.lock().unwrap().is_some() {
                    break;
                }
                let spec = &specs[i];
                let scene = &scenes[spec.patient];
                let plan = clip_plan(cfg, spec, scene);
                match writer::write_clip(out, spec, scene, &plan, cfg.width, cfg.height) {
                    Ok(row) => rows.lock().unwrap()[i] = Some(row),
                    Err(e) => {
                        *failure.lock().unwrap() = Some(e);
                        break;
                    }
                }
                let n = done.fetch_add(1, Ordering::Relaxed) + 1;
                if n.is_multiple_of(every) || n == specs.len() {
                    let el = start.elapsed().as_secs_f64();
                    let rate = n as f64 / el.max(1e-9);
                    eprintln!(
                        "synth: {n}/{} clips, {rate:.1} clips/s, {el:.0} s elapsed, ETA {:.0} s",
                        specs.len(),
                        (specs.len() - n) as f64 / rate
                    );
                }
            });
        }
    });
    if let Some(e) = failure.into_inner().unwrap() {
        return Err(e);
    }
    let rows: Vec<ManifestRow> = rows
        .into_inner()
        .unwrap()
        .into_iter()
        .map(|r| r.expect("every clip written"))
        .collect();
    write_manifests(out, &specs, &rows)?;
    write_metadata(cfg, out, &specs, &rows)
}

fn write_manifests(out: &Path, specs: &[ClipSpec], rows: &[ManifestRow]) -> anyhow::Result<()> {
    let dir = out.join("manifests");
    std::fs::create_dir_all(&dir)?;
    for split in [Split::Train, Split::Val, Split::Test, Split::All] {
        let mut text = String::new();
        for (spec, row) in specs.iter().zip(rows) {
            if split == Split::All || spec.split == split {
                text += &serde_json::to_string(row)?;
                text.push('\n');
            }
        }
        let path = split.manifest_path(out);
        std::fs::write(&path, text).with_context(|| format!("cannot write {}", path.display()))?;
    }
    Ok(())
}

fn write_metadata(cfg: &SynthConfig, out: &Path, specs: &[ClipSpec], rows: &[ManifestRow]) -> anyhow::Result<()> {
    let meta = out.join("metadata");
    let mut per_split = serde_json::Map::new();
    for split in Split::DISJOINT {
        let in_split: Vec<&ManifestRow> = specs
            .iter()
            .zip(rows)
            .filter(|(s, _)| s.split == split)
            .map(|(_, r)| r)
            .collect();
        let count = |d: &str| in_split.iter().filter(|r| r.difficulty.as_deref() == Some(d)).count();
        let mut patients: Vec<&str> = in_split.iter().map(|r| r.patient_id.as_str()).collect();
        patients.dedup();
        patients.sort();
        patients.dedup();
        per_split.insert(
            split.as_str().into(),
            json!({
                "num_clips": in_split.len(),
                "num_patients": patients.len(),
                "patients": patients,
                "difficulty": {"low": count("low"), "medium": count("medium"), "high": count("high")},
                "num_dense_frames": in_split.iter().map(|r| r.num_frames).sum::<usize>(),
            }),
        );
    }
    writer::write_json(
        &meta.join("dataset_stats.json"),
        &json!({
            "dataset_version": "SurgWMBench",
            "generator": "surgwam synth (synthetic suturing benchmark; not clinical data)",
            "seed": cfg.seed,
            "num_clips": specs.len(),
            "num_patients": num_patients(cfg.clips),
            "image_size": {"width": cfg.width, "height": cfg.height},
            "frame_steps": cfg.frame_steps,
            "num_human_anchors": 20,
            "splits": per_split,
        }),
        true,
    )?;
    writer::write_json(
        &meta.join("difficulty_rubric.json"),
        &json!({
            "low": "needle driver only; camera almost still; no occlusion",
            "medium": "an assistant grasper in view; moderate camera sway",
            "high": "assistant grasper; strong camera sway; faster insertion; a bolder approach curve; the tip is occluded for a few anchors by smoke or by the grasper passing in front",
        }),
        true,
    )?;
    writer::write_json(
        &meta.join("interpolation_config.json"),
        &json!({"methods": ["linear"], "default_method": "linear",
                "note": "linear between consecutive human anchors; anchors themselves are exact"}),
        true,
    )?;
    let splits = patient_splits(cfg);
    let videos: Vec<_> = (0..num_patients(cfg.clips))
        .map(|p| {
            json!({
                "source_video_id": patient_id(p),
                "patient_id": patient_id(p),
                "source_video_path": format!("videos/{}/video_left.avi", patient_id(p)),
                "split": splits[p].as_str(),
                "num_clips": specs.iter().filter(|s| s.patient == p).count(),
                "present_on_disk": false,
            })
        })
        .collect();
    writer::write_json(&meta.join("source_videos.json"), &videos, true)?;
    let report = super::check::check_dataset(out, super::check::FrameCheck::Header);
    let problems: Vec<String> = report
        .problems
        .iter()
        .map(|p| p.to_string().replace(&format!("{}/", out.display()), ""))
        .collect();
    writer::write_json(
        &meta.join("validation_report.json"),
        &json!({"checked_rows": report.rows, "good_rows": report.good_rows, "problems": problems}),
        true,
    )?;
    anyhow::ensure!(
        problems.is_empty(),
        "the generated set fails its own check:\n  {}",
        problems.join("\n  ")
    );
    Ok(())
}

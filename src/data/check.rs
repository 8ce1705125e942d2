//! `surgwam data check`: walks a dataset and reports every problem with its file and field.

use std::collections::{BTreeMap, BTreeSet, HashSet};
use std::path::{Path, PathBuf};

use super::layout::{self, Split};
use super::validate::{self, Problem};

/// What `surgwam data check` found in a dataset.
#[derive(Debug, Default)]
pub struct Report {
    /// Manifest rows seen, over all manifests (a clip in `all.jsonl` and `train.jsonl` counts twice).
    pub rows: usize,
    /// Rows whose clip passed every check.
    pub good_rows: usize,
    /// Every failed check, with its file and field.
    pub problems: Vec<Problem>,
    /// Worth a loud warning, not a failed check (`--strict` makes them problems): a source video in
    /// more than one split (patient leakage; the benchmark's own toy generator does this), and an
    /// empty manifest.
    pub warnings: Vec<Problem>,
}

impl Report {
    fn push(&mut self, seen: &mut HashSet<String>, p: Problem) {
        // all.jsonl repeats every clip of the splits; report each problem in a clip once.
        if seen.insert(p.to_string()) {
            self.problems.push(p);
        }
    }
}

/// How much of each anchor frame `check_dataset` reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameCheck {
    /// Every anchor frame read whole and decoded (`frame_file`): a file cut short is a problem.
    Decode,
    /// Only each frame's header (its size): the quick pass.
    Header,
}

/// Checks every manifest, every clip it lists, every anchor frame of those clips, and that no
/// source video is in two of train / val / test.
pub fn check_dataset(root: &Path, frames: FrameCheck) -> Report {
    let mut report = Report::default();
    let mut seen = HashSet::new();
    let mut video_splits: BTreeMap<String, BTreeSet<Split>> = BTreeMap::new();
    for split in [Split::Train, Split::Val, Split::Test, Split::All] {
        let manifest = split.manifest_path(root);
        if !manifest.exists() {
            // A dataset may ship only some splits (the reference code's test datasets have train only);
            // eval and training refuse a missing split when asked for it, by name.
            report.warnings.push(Problem::new(
                &manifest,
                "",
                "the manifest is missing: nothing can run on this split",
            ));
            continue;
        }
        let rows = match layout::read_manifest(&manifest) {
            Ok(r) => r,
            Err(e) => {
                report.push(&mut seen, Problem::new(&manifest, "", format!("{e:#}")));
                continue;
            }
        };
        if rows.is_empty() {
            // A dataset may leave a split empty, but nothing can run on it.
            report.warnings.push(Problem::new(
                &manifest,
                "",
                "the manifest is empty (no rows, or only whitespace): eval and the benchmark's loader refuse this split",
            ));
            continue;
        }
        for (line, row) in rows {
            report.rows += 1;
            let row = match row {
                Ok(r) => r,
                Err(e) => {
                    let file = format!("{} line {line}", manifest.display());
                    let msg = format!("{e:#}");
                    let reason = msg.rsplit(": invalid manifest row: ").next().unwrap_or(&msg);
                    report.push(
                        &mut seen,
                        Problem::new(Path::new(&file), "", format!("unreadable JSON: {reason}")),
                    );
                    continue;
                }
            };
            if split != Split::All {
                video_splits
                    .entry(row.source_video_id.clone())
                    .or_default()
                    .insert(split);
            }
            let (clip, problems) = validate::check_clip(root, &manifest, line, &row);
            let mut ok = problems.is_empty();
            for p in problems {
                report.push(&mut seen, p);
            }
            if let Some(clip) = clip {
                for (k, f) in clip.anchor_frames.iter().enumerate() {
                    let dims = match frames {
                        FrameCheck::Header => image::image_dimensions(f).map_err(|e| format!("unreadable frame: {e}")),
                        FrameCheck::Decode => super::frame_file::decode(f)
                            .map(|img| (img.width(), img.height()))
                            .map_err(|e| format!("unreadable frame: {e:#}")),
                    };
                    match dims {
                        Ok(dims) if dims == clip.original_size => {}
                        Ok((w, h)) => {
                            ok = false;
                            let (ew, eh) = clip.original_size;
                            report.push(
                                &mut seen,
                                Problem::new(
                                    f,
                                    "",
                                    format!("anchor {k} frame is {w}x{h} but the annotation's image_size is {ew}x{eh}"),
                                ),
                            );
                        }
                        Err(e) => {
                            ok = false;
                            report.push(&mut seen, Problem::new(f, "", e));
                        }
                    }
                }
            }
            for p in check_interpolations(root, &manifest, line, &row) {
                ok = false;
                report.push(&mut seen, p);
            }
            report.good_rows += ok as usize;
        }
    }
    for (video, splits) in video_splits {
        if splits.len() > 1 {
            let names: Vec<&str> = splits.iter().map(|s| s.as_str()).collect();
            report.warnings.push(Problem::new(
                &root.join("manifests"),
                "source_video_id",
                format!(
                    "source video '{video}' is in more than one split: {} (patient leakage: test numbers \
                     from such splits overstate generalisation)",
                    names.join(", ")
                ),
            ));
        }
    }
    report
}

/// Every interpolation file a manifest row lists must exist and read as one: the benchmark's loader
/// opens them for dense-frame training, and its validator requires them. (The evaluation itself reads
/// only the anchors, so it runs without them.)
fn check_interpolations(root: &Path, manifest: &Path, line: usize, row: &layout::ManifestRow) -> Vec<Problem> {
    let mut out = Vec::new();
    let at = PathBuf::from(format!("{} line {line}", manifest.display()));
    if let Some(default) = &row.default_interpolation_method {
        // With no interpolation files listed there is nothing to be the default of.
        if !row.interpolation_files.is_empty() && !row.interpolation_files.contains_key(default) {
            out.push(Problem::new(
                &at,
                "default_interpolation_method",
                format!("'{default}' is not among interpolation_files"),
            ));
        }
    }
    for (method, rel) in &row.interpolation_files {
        let field = format!("interpolation_files.{method}");
        let Some(path) = layout::resolve(root, rel) else {
            out.push(Problem::new(
                &at,
                field,
                format!(
                    "{rel} does not exist (the benchmark's loader and validator open every listed interpolation file)"
                ),
            ));
            continue;
        };
        let parsed = std::fs::read_to_string(&path)
            .map_err(|e| format!("unreadable: {e}"))
            .and_then(|t| {
                serde_json::from_str::<layout::InterpolationFile>(&t)
                    .map_err(|e| format!("not an interpolation file: {e}"))
            });
        match parsed {
            Err(e) => out.push(Problem::new(&path, "", e)),
            Ok(f) => {
                if f.interpolation_method != *method {
                    out.push(Problem::new(
                        &path,
                        "interpolation_method",
                        format!(
                            "is '{}' but the manifest lists the file as '{method}'",
                            f.interpolation_method
                        ),
                    ));
                }
                if f.num_frames != row.num_frames {
                    out.push(Problem::new(
                        &path,
                        "num_frames",
                        format!("is {} but the manifest row says {}", f.num_frames, row.num_frames),
                    ));
                }
            }
        }
    }
    out
}

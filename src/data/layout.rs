//! The SurgWMBench final layout: file names, the manifest row and annotation.json as serde structs,
//! and path resolution with the benchmark's two path quirks.
//!
//! Field names and order follow the public benchmark exactly. Readers ignore unknown fields, so a
//! later benchmark version that adds fields still loads; a missing or mistyped field is an error that
//! names the file and the field.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub(crate) const DATASET_VERSION: &str = "SurgWMBench";
/// Human anchors per clip in the `sparse_20_anchor` protocol.
pub(crate) const NUM_ANCHORS: usize = 20;
/// Anchors 1-5 are the observed history.
pub const HISTORY: usize = 5;
/// Anchors 6-20 are the targets.
pub const TARGETS: usize = NUM_ANCHORS - HISTORY;
/// The character a manifest may hold where the path on disk has a literal `*`.
pub const STAR_ALIAS: char = '\u{f021}';
pub(crate) const FRAME_EXTENSIONS: [&str; 3] = ["png", "jpg", "jpeg"];

/// The official splits; `All` is the benchmark's `all.jsonl`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    /// `manifests/train.jsonl`.
    Train,
    /// `manifests/val.jsonl`.
    Val,
    /// `manifests/test.jsonl`.
    Test,
    /// `manifests/all.jsonl`: every clip of the three splits.
    All,
}

impl Split {
    /// The three splits that share no clip.
    pub const DISJOINT: [Split; 3] = [Split::Train, Split::Val, Split::Test];

    pub(crate) fn as_str(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
            Split::All => "all",
        }
    }

    /// `<root>/manifests/<split>.jsonl`.
    pub fn manifest_path(self, root: &Path) -> PathBuf {
        root.join("manifests").join(format!("{}.jsonl", self.as_str()))
    }
}

impl std::str::FromStr for Split {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> anyhow::Result<Self> {
        match s {
            "train" => Ok(Split::Train),
            "val" => Ok(Split::Val),
            "test" => Ok(Split::Test),
            "all" => Ok(Split::All),
            _ => anyhow::bail!("unknown split '{s}': expected train, val, test or all"),
        }
    }
}

impl std::fmt::Display for Split {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// One line of `manifests/<split>.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ManifestRow {
    pub(crate) dataset_version: String,
    pub(crate) patient_id: String,
    /// Id of the source video (one patient's procedure); a video in two splits leaks a patient.
    pub source_video_id: String,
    pub(crate) source_video_path: String,
    /// Id of the trajectory within its video, as the files spell it.
    pub trajectory_id: String,
    pub(crate) difficulty: Option<String>,
    pub(crate) num_frames: usize,
    pub(crate) annotation_path: String,
    pub(crate) frames_dir: String,
    #[serde(default)]
    pub(crate) interpolation_files: BTreeMap<String, String>,
    #[serde(default)]
    pub(crate) default_interpolation_method: Option<String>,
    pub(crate) num_human_anchors: usize,
    /// Signed so that a negative index is reported as out of range instead of as a parse error.
    pub(crate) sampled_indices: Vec<i64>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub(crate) struct ImageSize {
    pub(crate) width: u32,
    pub(crate) height: u32,
}

/// `frames[i]` of annotation.json: one per dense clip frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct FrameEntry {
    pub(crate) local_frame_idx: i64,
    pub(crate) source_frame_idx: i64,
    pub(crate) frame_path: String,
    pub(crate) is_human_labeled: bool,
    pub(crate) anchor_idx: Option<i64>,
    pub(crate) human_coord_px: Option<[f64; 2]>,
    pub(crate) human_coord_norm: Option<[f64; 2]>,
    pub(crate) coord_source: String,
}

/// `human_anchors[k]` of annotation.json.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct HumanAnchor {
    pub(crate) anchor_idx: i64,
    /// Legacy labelling-tool index; NOT a frame index, kept only to round-trip the file.
    #[serde(default)]
    pub(crate) old_frame_idx: serde_json::Value,
    pub(crate) local_frame_idx: i64,
    pub(crate) source_frame_idx: i64,
    #[serde(default)]
    pub(crate) label_name: String,
    #[serde(default)]
    pub(crate) value: serde_json::Value,
    pub(crate) coord_px: [f64; 2],
    pub(crate) coord_norm: [f64; 2],
}

/// `clips/<patient>/<trajectory>/annotation.json`: the manifest fields plus the labels.
fn pixel_xy() -> String {
    "pixel_xy".into()
}

fn top_left() -> String {
    "top_left".into()
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct Annotation {
    pub(crate) dataset_version: String,
    pub(crate) patient_id: String,
    pub(crate) source_video_id: String,
    /// Nothing reads it; some files (the reference code's test datasets) leave it out.
    #[serde(default)]
    pub(crate) source_video_path: String,
    pub(crate) trajectory_id: String,
    pub(crate) difficulty: Option<String>,
    pub(crate) num_frames: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub(crate) annotation_path: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub(crate) frames_dir: Option<String>,
    pub(crate) image_size: ImageSize,
    /// The benchmark's convention when absent (files written by the reference code's tests omit it).
    #[serde(default = "pixel_xy")]
    pub(crate) coordinate_format: String,
    /// The benchmark's convention when absent.
    #[serde(default = "top_left")]
    pub(crate) coordinate_origin: String,
    pub(crate) num_human_anchors: usize,
    pub(crate) sampled_indices: Vec<i64>,
    #[serde(default)]
    pub(crate) available_interpolation_methods: Vec<String>,
    #[serde(default)]
    pub(crate) default_interpolation_method: Option<String>,
    #[serde(default)]
    pub(crate) interpolation_files: BTreeMap<String, String>,
    pub(crate) frames: Vec<FrameEntry>,
    pub(crate) human_anchors: Vec<HumanAnchor>,
}

/// One entry of an interpolation file's `coordinates[]` (auxiliary dense pseudo-labels).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct InterpolatedCoord {
    pub(crate) local_frame_idx: i64,
    pub(crate) coord_px: [f64; 2],
    pub(crate) coord_norm: [f64; 2],
    pub(crate) source: String,
    pub(crate) confidence: f64,
    pub(crate) label_weight: f64,
    pub(crate) is_out_of_bounds: bool,
}

/// A clip's `interpolation.json`: how the dense per-frame track was filled in between anchors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InterpolationFile {
    /// Written by the benchmark's own files; older synthetic sets lack it.
    #[serde(default)]
    pub(crate) dataset_version: String,
    pub(crate) patient_id: String,
    pub(crate) trajectory_id: String,
    /// The benchmark's field name; `method` (what earlier synthetic sets wrote) is read too.
    #[serde(alias = "method")]
    pub interpolation_method: String,
    pub(crate) num_frames: usize,
    pub(crate) coordinates: Vec<InterpolatedCoord>,
}

/// The benchmark's clip id with the U+F021 quirk undone, so the same clip has one id whichever
/// spelling a file used.
pub(crate) fn canonical_id(id: &str) -> String {
    id.replace(STAR_ALIAS, "*")
}

/// Resolves a dataset-relative path on disk. Tries the path as written, then with U+F021 and `*`
/// swapped (some public loaders do; the benchmark's reference loader does not, so a dataset should
/// spell the path as it is on disk), and for frames the other image extensions, because the
/// benchmark's loaders accept .png, .jpg and .jpeg for the same frame. Returns None if nothing exists.
pub(crate) fn resolve(root: &Path, rel: &str) -> Option<PathBuf> {
    let mut spellings = vec![rel.to_string()];
    for alt in [rel.replace(STAR_ALIAS, "*"), rel.replace('*', &STAR_ALIAS.to_string())] {
        if !spellings.contains(&alt) {
            spellings.push(alt);
        }
    }
    for s in &spellings {
        let p = root.join(s);
        if p.exists() {
            return Some(p);
        }
    }
    for s in &spellings {
        let p = root.join(s);
        let is_image = p
            .extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| FRAME_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()));
        if !is_image {
            continue;
        }
        for ext in FRAME_EXTENSIONS {
            let q = p.with_extension(ext);
            if q.exists() {
                return Some(q);
            }
        }
    }
    None
}

/// Parses a JSON file into `T`; the error is the reason alone (serde's, which names the field), for
/// callers that name the file themselves.
pub(crate) fn read_json_reason<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("cannot read: {e}"))?;
    serde_json::from_str(&text).map_err(|e| json_reason(&text, &e))
}

/// serde's reason, with the two causes it does not name: a UTF-8 byte-order mark in front, and
/// `NaN` / `Infinity` (which Python's json module writes, and JSON does not allow).
pub(crate) fn json_reason(text: &str, e: &serde_json::Error) -> String {
    if text.starts_with('\u{feff}') {
        return "the file starts with a UTF-8 byte-order mark (BOM), which JSON does not allow; save it without one"
            .into();
    }
    if e.is_syntax() && e.line() > 0 {
        let at = text
            .lines()
            .nth(e.line() - 1)
            .and_then(|l| l.get(e.column().saturating_sub(1)..))
            .unwrap_or("");
        let at = at.trim_start_matches('-');
        if let Some(token) = ["NaN", "Infinity"].into_iter().find(|t| at.starts_with(t)) {
            return format!(
                "{token} at line {} column {} is not a JSON number (a value was not finite when \
                 the file was written)",
                e.line(),
                e.column()
            );
        }
    }
    e.to_string()
}

/// Reads a manifest: one result per non-empty line, with its 1-based line number. A line that does
/// not parse is an Err naming the file, the line and the field.
pub fn read_manifest(path: &Path) -> anyhow::Result<Vec<(usize, anyhow::Result<ManifestRow>)>> {
    let text = std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("{}: cannot read: {e}", path.display()))?;
    Ok(text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            let row = serde_json::from_str::<ManifestRow>(l).map_err(|e| {
                let reason = json_reason(l, &e);
                anyhow::anyhow!("{} line {}: invalid manifest row: {reason}", path.display(), i + 1)
            });
            (i + 1, row)
        })
        .collect())
}

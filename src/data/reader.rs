//! Reads a SurgWMBench-layout dataset for the `sparse_20_anchor` protocol.
//!
//! Only the official manifests are used (`manifests/{train,val,test,all}.jsonl`); the reader never
//! makes its own split. Every row is checked when the dataset is opened (see `validate`), so a bad
//! file fails at `Dataset::open` with its path and field rather than in the middle of training.
//!
//! Frames go to the model by the resize rule in the module docs of `data` (plain resize of the whole
//! frame to `image_size` x `image_size`, triangle filter, aspect not preserved).

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use image::imageops::FilterType;

use super::layout::{self, Split, HISTORY, NUM_ANCHORS};
use super::validate::{self, ClipInfo};

/// The filter of the resize rule. Triangle (bilinear, widened when shrinking) averages over the
/// source footprint, so 1920x1080 -> 256x256 does not alias the way nearest or plain bilinear would.
pub(crate) const RESIZE_FILTER: FilterType = FilterType::Triangle;
/// Named in cache keys: change it when the resize rule changes, so old latents are not reused.
pub(crate) const RESIZE_RULE: &str = "whole-frame-square-triangle-v1";

/// A clip left out of a run, with why (`Dataset::open_skipping_bad`, `surgwam eval --skip-bad-clips`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SkippedClip {
    /// The clip's trajectory id (the manifest and line, when the row itself is unreadable).
    pub clip_id: String,
    /// The clip's position in the split as it was opened, when it was left out only while running (a
    /// frame that does not decode); None when the manifest or annotation check left it out.
    pub index: Option<usize>,
    /// What is wrong, one problem per entry.
    pub problems: Vec<String>,
}

/// One clip ready for the model.
#[derive(Debug, Clone)]
pub struct ClipSample {
    /// The clip's manifest row and files.
    pub info: ClipInfo,
    /// [20, 3, S, S], RGB in [0, 1].
    pub frames: Tensor,
    /// [20, 2], (x / W, y / H) in the original image.
    pub points_norm: Tensor,
    /// Anchor coordinates in original pixels.
    pub(crate) points_px: Vec<[f64; 2]>,
}

impl ClipSample {
    /// Anchors 1-5: [5, 3, S, S].
    pub fn history_frames(&self) -> candle_core::Result<Tensor> {
        self.frames.narrow(0, 0, HISTORY)
    }
    pub(crate) fn history_points(&self) -> candle_core::Result<Tensor> {
        self.points_norm.narrow(0, 0, HISTORY)
    }
    /// Anchors 6-20: [15, 2], normalised.
    pub fn target_points(&self) -> candle_core::Result<Tensor> {
        self.points_norm.narrow(0, HISTORY, NUM_ANCHORS - HISTORY)
    }
}

/// The clips of one official split.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub(crate) root: PathBuf,
    pub(crate) split: Split,
    /// Square side frames are resized to.
    pub image_size: usize,
    clips: Vec<ClipInfo>,
}

impl Dataset {
    /// Opens `root/manifests/<split>.jsonl` and checks every clip it lists.
    pub fn open(root: &Path, split: Split, image_size: usize) -> anyhow::Result<Self> {
        Ok(Self::open_with(root, split, image_size, false)?.0)
    }

    /// As [`Dataset::open`], but a clip whose manifest row or annotations are unusable is left out
    /// and reported instead of failing the split (`--skip-bad-clips`). A missing or unreadable manifest
    /// is still an error.
    pub fn open_skipping_bad(root: &Path, split: Split, image_size: usize) -> anyhow::Result<(Self, Vec<SkippedClip>)> {
        Self::open_with(root, split, image_size, true)
    }

    fn open_with(root: &Path, split: Split, image_size: usize, skip: bool) -> anyhow::Result<(Self, Vec<SkippedClip>)> {
        anyhow::ensure!(image_size > 0, "image_size must be positive");
        let manifest = split.manifest_path(root);
        let mut clips = Vec::new();
        let mut skipped = Vec::new();
        for (line, row) in layout::read_manifest(&manifest)? {
            let row = match row {
                Ok(row) => row,
                Err(e) if skip => {
                    skipped.push(SkippedClip {
                        clip_id: format!("{} line {line}", manifest.display()),
                        index: None,
                        problems: vec![format!("{e:#}")],
                    });
                    continue;
                }
                Err(e) => return Err(e),
            };
            let (clip, problems) = validate::check_clip(root, &manifest, line, &row);
            if !problems.is_empty() {
                if skip {
                    skipped.push(SkippedClip {
                        clip_id: row.trajectory_id.clone(),
                        index: None,
                        problems: problems.iter().map(|p| p.to_string()).collect(),
                    });
                    continue;
                }
                let shown: Vec<String> = problems.iter().take(8).map(|p| p.to_string()).collect();
                let more = problems.len().saturating_sub(shown.len());
                anyhow::bail!(
                    "clip '{}' is not usable:\n  {}{}",
                    row.trajectory_id,
                    shown.join("\n  "),
                    if more > 0 {
                        format!("\n  ... and {more} more")
                    } else {
                        String::new()
                    }
                );
            }
            clips.extend(clip);
        }
        let ds = Self {
            root: root.to_path_buf(),
            split,
            image_size,
            clips,
        };
        Ok((ds, skipped))
    }

    /// Number of clips in the split.
    pub fn len(&self) -> usize {
        self.clips.len()
    }

    /// Whether the split has no clips.
    pub fn is_empty(&self) -> bool {
        self.clips.is_empty()
    }

    /// Every clip of the split, in manifest order.
    pub fn clips(&self) -> &[ClipInfo] {
        &self.clips
    }

    /// Clip `i` of the split; an error names the split's size when `i` is out of range.
    pub fn clip(&self, i: usize) -> anyhow::Result<&ClipInfo> {
        self.clips
            .get(i)
            .ok_or_else(|| anyhow::anyhow!("clip {i} is out of range: the {} split has {}", self.split, self.len()))
    }

    /// Loads clip `i`'s 20 anchor frames (on the CPU) and points.
    pub fn get(&self, i: usize) -> anyhow::Result<ClipSample> {
        let info = self.clip(i)?.clone();
        let frames = load_frames(
            &info.anchor_frames,
            self.image_size,
            Some(info.original_size),
            &Device::Cpu,
        )?;
        let norm: Vec<f32> = info
            .points_norm()
            .iter()
            .flat_map(|p| [p[0] as f32, p[1] as f32])
            .collect();
        let points_norm = Tensor::from_vec(norm, (info.points_px.len(), 2), &Device::Cpu)?;
        Ok(ClipSample {
            points_px: info.points_px.clone(),
            info,
            frames,
            points_norm,
        })
    }
}

/// Decodes one frame and resizes it to `size` x `size`: RGB u8, row-major HWC.
pub fn load_frame_rgb(path: &Path, size: usize, expect: Option<(u32, u32)>) -> anyhow::Result<Vec<u8>> {
    let img = super::frame_file::decode(path)?;
    if let Some((w, h)) = expect {
        if (img.width(), img.height()) != (w, h) {
            anyhow::bail!(
                "{}: frame is {}x{} but the annotation's image_size is {w}x{h}",
                path.display(),
                img.width(),
                img.height()
            );
        }
    }
    Ok(resize_to_model(img.into_rgb8(), size).into_raw())
}

/// The documented resize rule (module doc): the whole frame to `size` x `size` with `RESIZE_FILTER`.
/// Training, evaluation and the service all go through it.
pub(crate) fn resize_to_model(rgb: image::RgbImage, size: usize) -> image::RgbImage {
    let s = size as u32;
    if rgb.dimensions() == (s, s) {
        rgb
    } else {
        image::imageops::resize(&rgb, s, s, RESIZE_FILTER)
    }
}

/// Row-major RGB u8 (HWC) into channel-major f32 in [0, 1]; `out` holds 3 planes of `rgb.len() / 3`.
pub(crate) fn hwc_to_chw(rgb: &[u8], out: &mut [f32]) {
    let plane = rgb.len() / 3;
    for (i, px) in rgb.chunks_exact(3).enumerate() {
        for c in 0..3 {
            out[c * plane + i] = px[c] as f32 / 255.0;
        }
    }
}

/// Loads frames as a [n, 3, size, size] f32 tensor in [0, 1], by the documented resize rule.
/// `expect` is the (width, height) every frame must have, when known.
pub fn load_frames(
    paths: &[PathBuf],
    size: usize,
    expect: Option<(u32, u32)>,
    device: &Device,
) -> anyhow::Result<Tensor> {
    let plane = size * size;
    let mut data = vec![0f32; paths.len() * 3 * plane];
    for (n, p) in paths.iter().enumerate() {
        let rgb = load_frame_rgb(p, size, expect)?;
        hwc_to_chw(&rgb, &mut data[n * 3 * plane..(n + 1) * 3 * plane]);
    }
    Ok(Tensor::from_vec(data, (paths.len(), 3, size, size), device)?)
}

//! SurgWMBench-layout data: reader, checker, synthetic benchmark, latent cache, frame cache.
//!
//! # Protocol
//!
//! `sparse_20_anchor`, the benchmark's main track: each clip has 20 human anchors (the frames at
//! `sampled_indices` and one instrument point each). History = anchors 1-5 (frames and points),
//! targets = anchors 6-20; the benchmark reports horizons 5, 10 and 15 and the paper five segments
//! of three steps. Only the official manifests are used.
//!
//! # Resize rule and coordinates
//!
//! A frame goes to the model as the whole frame resized to `image_size` x `image_size` with the
//! triangle (bilinear, area-widened when shrinking) filter of the `image` crate. The aspect ratio is
//! NOT preserved (16:9 becomes square; no crop, no letterbox), so every pixel of the original is
//! seen and the mapping is a pure per-axis scale. Points are normalised as (x / W, y / H) with W, H
//! the clip's original `image_size`, so they are invariant under that resize: a normalised point is
//! the same place in the original and in the model's square frame. Pixel-space ADE / FDE multiply
//! normalised points by (W, H) of each clip's own original size.
//!
//! Pixel coordinates have their origin at the top-left corner of the image, x to the right; the
//! centre of pixel (i, j) is (i + 0.5, j + 0.5).

pub mod cache;
pub mod check;
pub mod frame_cache;
pub(crate) mod frame_file;
pub mod layout;
pub mod montage;
pub mod reader;
pub mod synth;
pub(crate) mod validate;

pub use cache::LatentCache;
pub(crate) use frame_cache::FrameCache;
pub use layout::Split;
pub use reader::{load_frames, ClipSample, Dataset, SkippedClip};

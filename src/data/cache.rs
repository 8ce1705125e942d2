//! Latent cache: a split's anchor frames encoded once with the frozen encoder.
//!
//! Each clip's 20 anchors are encoded causally as the model does (`Encoder::encode_steps` with the
//! config's causal rule: with `previous_and_current`, step t is the clip (frame t-1, frame t) and
//! step 1 is (frame 1, frame 1)), giving mid and last grids of [20, tokens, hidden] per clip, saved
//! as `clip_<i:06>.safetensors` with the points.
//!
//! Staleness: the entry directory is named by a hash of the `CacheKey` (encoder weights sha256,
//! encoder config, causal rule, resize rule, and the dataset: split, manifest sha256 and every
//! annotation's sha256), and `key.json` inside it holds the full key, written last as the
//! completion mark and compared field by field on every open. New weights, a new config or an edited
//! annotation therefore never meet old latents. Frame pixels edited in place without touching any
//! annotation are not detected (hashing every frame would cost as much as encoding).
//!
//! Damage: `crc32.json` holds each clip file's CRC-32, written at build before key.json, and `get`
//! checks it on every read (about a millisecond per clip), so a flipped bit in cached latents stops the
//! run with the file named instead of training or scoring on it. An entry built before checksums
//! existed still opens, with a warning that it is not verified.

use std::path::{Path, PathBuf};

use anyhow::Context;
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::reader::{Dataset, RESIZE_RULE};
use super::validate::ClipInfo;
use crate::model::config::{CausalRule, EncoderConfig};
use crate::model::{sha256_file, WorldModel};

/// Bump when the files of an entry change meaning.
const FORMAT: u32 = 1;
const KEY_FILE: &str = "key.json";
const CHECKSUM_FILE: &str = "crc32.json";

/// Each clip file's CRC-32, in clip order.
#[derive(Serialize, Deserialize)]
struct Checksums {
    clips: Vec<u32>,
}
/// Clips encoded per forward pass.
const BATCH: usize = 4;

/// What a latent cache entry was built from; an entry is reused only when every field matches.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CacheKey {
    pub(crate) format: u32,
    /// sha256 of the encoder weights file that encoded the clips.
    pub encoder_sha256: String,
    pub(crate) encoder: EncoderConfig,
    pub(crate) causal_rule: CausalRule,
    pub(crate) resize_rule: String,
    pub(crate) split: String,
    pub(crate) manifest_sha256: String,
    /// sha256 over every clip's id and annotation sha256, in manifest order.
    pub(crate) clips_sha256: String,
    pub(crate) num_clips: usize,
    /// The encoder's matmul precision, `f32` or `bf16` (`--dtype`). Left out of f32 keys, so that
    /// the entries made before there was a choice keep their names.
    #[serde(default = "f32_name", skip_serializing_if = "is_f32_name")]
    pub(crate) matmul_precision: String,
}

fn f32_name() -> String {
    "f32".to_string()
}

fn is_f32_name(s: &str) -> bool {
    s == "f32"
}

impl CacheKey {
    pub(crate) fn new(dataset: &Dataset, model: &WorldModel, weights_sha256: &str) -> anyhow::Result<Self> {
        Ok(Self {
            format: FORMAT,
            encoder_sha256: weights_sha256.to_string(),
            encoder: model.cfg.encoder.clone(),
            causal_rule: model.cfg.causal_rule,
            resize_rule: RESIZE_RULE.to_string(),
            split: dataset.split.as_str().to_string(),
            manifest_sha256: sha256_file(&dataset.split.manifest_path(&dataset.root))?,
            clips_sha256: clips_sha256(dataset.clips())?,
            num_clips: dataset.len(),
            matmul_precision: format!("{:?}", model.matmul_dtype()).to_lowercase(),
        })
    }

    /// The entry directory's name: the split and 16 hex digits of the key's hash.
    pub(crate) fn dir_name(&self) -> anyhow::Result<String> {
        let digest = Sha256::digest(serde_json::to_vec(self)?);
        Ok(format!("{}-{}", self.split, &format!("{digest:x}")[..16]))
    }
}

/// sha256 over every clip's id and annotation sha256, in order (the caches' `clips_sha256`).
pub(crate) fn clips_sha256(clips: &[ClipInfo]) -> anyhow::Result<String> {
    let mut h = Sha256::new();
    for c in clips {
        h.update(c.clip_id.as_bytes());
        h.update([0]);
        h.update(sha256_file(&c.annotation_path)?.as_bytes());
    }
    Ok(format!("{:x}", h.finalize()))
}

/// One clip read back from the cache.
#[derive(Debug, Clone)]
pub struct CachedClip {
    /// [20, tokens, hidden]
    pub mid: Tensor,
    /// [20, tokens, hidden]
    pub last: Tensor,
    /// [20, 2], (x / W, y / H)
    pub(crate) points_norm: Tensor,
    /// The 20 anchor points in original pixels.
    pub points_px: Vec<[f64; 2]>,
    /// (width, height) of the clip's original frames.
    pub original_size: (u32, u32),
}

/// Encoder latents of a split's anchor frames on disk, so training and evaluation encode each clip once.
pub struct LatentCache {
    dir: PathBuf,
    key: CacheKey,
    device: Device,
    /// Per-clip CRC-32 (None for an entry written before checksums existed).
    crc32: Option<Vec<u32>>,
}

impl LatentCache {
    /// Opens the entry for this dataset, encoder and hash, encoding it first if it is missing,
    /// incomplete or its key.json does not match.
    /// `device` is the one the model's weights live on; `get` returns tensors there too.
    pub fn open_or_build(
        root: &Path,
        dataset: &Dataset,
        model: &WorldModel,
        weights_sha256: &str,
        device: &Device,
    ) -> anyhow::Result<Self> {
        match Self::open(root, dataset, model, weights_sha256, device) {
            Ok(c) => Ok(c),
            Err(why) => {
                tracing::info!(split = %dataset.split, "encoding the latent cache: {why:#}");
                Self::build(root, dataset, model, weights_sha256, device)
            }
        }
    }

    /// Opens an existing entry; refuses (Err) when it is missing, incomplete or stale.
    pub fn open(
        root: &Path,
        dataset: &Dataset,
        model: &WorldModel,
        weights_sha256: &str,
        device: &Device,
    ) -> anyhow::Result<Self> {
        anyhow::ensure!(
            dataset.image_size == model.cfg.encoder.image_size,
            "dataset frames are resized to {} but the encoder takes {}",
            dataset.image_size,
            model.cfg.encoder.image_size
        );
        let key = CacheKey::new(dataset, model, weights_sha256)?;
        let dir = root.join(key.dir_name()?);
        let key_path = dir.join(KEY_FILE);
        let text = std::fs::read_to_string(&key_path)
            .with_context(|| format!("no complete latent cache at {}", dir.display()))?;
        let stored: CacheKey =
            serde_json::from_str(&text).with_context(|| format!("{}: invalid cache key", key_path.display()))?;
        if stored != key {
            anyhow::bail!(
                "{}: stale latent cache (stored key {} differs from the expected {})",
                key_path.display(),
                serde_json::to_string(&stored)?,
                serde_json::to_string(&key)?
            );
        }
        // key.json marks a complete entry, but a clip file may have been deleted or emptied since.
        for i in 0..key.num_clips {
            let path = dir.join(clip_file(i));
            let len = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
            anyhow::ensure!(len > 0, "{}: latent cache file missing or empty", path.display());
        }
        let sums_path = dir.join(CHECKSUM_FILE);
        let crc32 = match std::fs::read_to_string(&sums_path) {
            Ok(text) => {
                let sums: Checksums = serde_json::from_str(&text)
                    .with_context(|| format!("{}: unreadable checksums", sums_path.display()))?;
                anyhow::ensure!(
                    sums.clips.len() == key.num_clips,
                    "{}: {} checksums for {} clips",
                    sums_path.display(),
                    sums.clips.len(),
                    key.num_clips
                );
                Some(sums.clips)
            }
            Err(_) => {
                tracing::warn!(
                    dir = %dir.display(),
                    "this latent cache has no checksums (built by an older surgwam): its files are not \
                     verified against damage; delete the directory to rebuild it"
                );
                None
            }
        };
        Ok(Self {
            dir,
            key,
            device: device.clone(),
            crc32,
        })
    }

    fn build(
        root: &Path,
        dataset: &Dataset,
        model: &WorldModel,
        weights_sha256: &str,
        device: &Device,
    ) -> anyhow::Result<Self> {
        let key = CacheKey::new(dataset, model, weights_sha256)?;
        let dir = root.join(key.dir_name()?);
        if dir.exists() {
            std::fs::remove_dir_all(&dir).with_context(|| format!("cannot clear {}", dir.display()))?;
        }
        std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let n = dataset.len();
        let start = std::time::Instant::now();
        let every = (n / 20).max(1);
        let mut done = 0;
        let mut crc32 = Vec::with_capacity(n);
        for first in (0..n).step_by(BATCH) {
            let idx: Vec<usize> = (first..(first + BATCH).min(n)).collect();
            let samples = idx
                .iter()
                .map(|&i| dataset.get(i))
                .collect::<anyhow::Result<Vec<_>>>()?;
            let frames: Vec<Tensor> = samples
                .iter()
                .map(|s| s.frames.to_device(device))
                .collect::<Result<_, _>>()?;
            let frames = Tensor::stack(&frames, 0)?;
            let (mid, last) = model.encoder.encode_steps(&frames, model.cfg.causal_rule)?;
            for (b, (&i, s)) in idx.iter().zip(&samples).enumerate() {
                let px: Vec<f32> = s.points_px.iter().flat_map(|p| [p[0] as f32, p[1] as f32]).collect();
                let (w, h) = s.info.original_size;
                let tensors = [
                    ("mid", mid.get(b)?.to_device(&Device::Cpu)?),
                    ("last", last.get(b)?.to_device(&Device::Cpu)?),
                    ("points_norm", s.points_norm.clone()),
                    ("points_px", Tensor::from_vec(px, (s.points_px.len(), 2), &Device::Cpu)?),
                    ("original_size", Tensor::new(&[w, h], &Device::Cpu)?),
                ];
                let path = dir.join(clip_file(i));
                let bytes = safetensors::serialize(tensors.iter().map(|(k, v)| (*k, v)), None)?;
                std::fs::write(&path, &bytes).with_context(|| format!("cannot write {}", path.display()))?;
                crc32.push(crc32fast::hash(&bytes));
            }
            done += idx.len();
            if done % every < idx.len() || done == n {
                let el = start.elapsed().as_secs_f64();
                let rate = done as f64 / el.max(1e-9);
                eprintln!(
                    "cache: {done}/{n} clips encoded, {rate:.2} clips/s, ETA {:.0} s",
                    (n - done) as f64 / rate
                );
            }
        }
        let sums_path = dir.join(CHECKSUM_FILE);
        std::fs::write(&sums_path, serde_json::to_string(&Checksums { clips: crc32.clone() })?)
            .with_context(|| format!("cannot write {}", sums_path.display()))?;
        let key_path = dir.join(KEY_FILE);
        std::fs::write(&key_path, serde_json::to_string_pretty(&key)?)
            .with_context(|| format!("cannot write {}", key_path.display()))?;
        Ok(Self {
            dir,
            key,
            device: device.clone(),
            crc32: Some(crc32),
        })
    }

    /// Directory of this entry (named by its key).
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// What the entry was built from.
    pub fn key(&self) -> &CacheKey {
        &self.key
    }

    /// Number of clips in the entry.
    pub fn len(&self) -> usize {
        self.key.num_clips
    }

    /// Whether the cache holds no clips.
    pub fn is_empty(&self) -> bool {
        self.key.num_clips == 0
    }

    /// Clip `i`'s latents and points, on the encoder's device.
    pub fn get(&self, i: usize) -> anyhow::Result<CachedClip> {
        anyhow::ensure!(i < self.len(), "clip {i} is out of range: the cache has {}", self.len());
        let path = self.dir.join(clip_file(i));
        let bytes = std::fs::read(&path).with_context(|| format!("{}: cannot read cached latents", path.display()))?;
        if let Some(sums) = &self.crc32 {
            let got = crc32fast::hash(&bytes);
            anyhow::ensure!(
                got == sums[i],
                "{}: the cached latents are damaged (CRC-32 {got:08x}, written as {:08x}); delete {} to rebuild \
                 the cache",
                path.display(),
                sums[i],
                self.dir.display()
            );
        }
        let mut t = candle_core::safetensors::load_buffer(&bytes, &self.device)
            .with_context(|| format!("{}: cannot read cached latents", path.display()))?;
        let mut take = |name: &str| {
            t.remove(name)
                .ok_or_else(|| anyhow::anyhow!("{}: tensor '{name}' is missing", path.display()))
        };
        let (mid, last, points_norm, px, size) = (
            take("mid")?,
            take("last")?,
            take("points_norm")?,
            take("points_px")?,
            take("original_size")?,
        );
        let e = &self.key.encoder;
        let want = [crate::data::layout::NUM_ANCHORS, e.tokens_per_grid(), e.hidden_size];
        for (name, t) in [("mid", &mid), ("last", &last)] {
            anyhow::ensure!(
                t.dims() == want,
                "{}: '{name}' has shape {:?}, expected {want:?}",
                path.display(),
                t.dims()
            );
        }
        let px: Vec<Vec<f32>> = px.to_vec2()?;
        let size: Vec<u32> = size.to_vec1()?;
        Ok(CachedClip {
            mid,
            last,
            points_norm,
            points_px: px.iter().map(|p| [p[0] as f64, p[1] as f64]).collect(),
            original_size: (size[0], size[1]),
        })
    }
}

fn clip_file(i: usize) -> String {
    format!("clip_{i:06}.safetensors")
}

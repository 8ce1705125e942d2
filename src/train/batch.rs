//! Training data held in memory: per clip, the 20 anchor frames at model resolution (u8) and points;
//! latents come from the latent cache. Batches are assembled from these as tensors.

use candle_core::{Device, Tensor};

use crate::data::{Dataset, LatentCache};

pub struct FrameBank {
    /// Per clip: [20, 3, S, S] RGB u8, channel-major.
    frames: Vec<Vec<u8>>,
    /// Per clip: [20] normalised points.
    points: Vec<Vec<[f32; 2]>>,
    /// Per clip: original (width, height).
    pub sizes: Vec<(u32, u32)>,
    side: usize,
    steps: usize,
}

impl FrameBank {
    /// Decodes every anchor frame of the first `limit` clips (0: all) once.
    pub fn load(ds: &Dataset, limit: usize) -> anyhow::Result<Self> {
        let n = if limit == 0 { ds.len() } else { limit.min(ds.len()) };
        let side = ds.image_size;
        let (mut frames, mut points, mut sizes) = (Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n));
        let started = std::time::Instant::now();
        for i in 0..n {
            let clip = ds.get(i)?;
            let rgb = (clip.frames * 255.0)?
                .round()?
                .clamp(0f32, 255f32)?
                .to_dtype(candle_core::DType::U8)?;
            frames.push(rgb.flatten_all()?.to_vec1::<u8>()?);
            points.push(
                clip.info
                    .points_norm()
                    .iter()
                    .map(|p| [p[0] as f32, p[1] as f32])
                    .collect(),
            );
            sizes.push(clip.info.original_size);
            if (i + 1) % 100 == 0 || i + 1 == n {
                eprintln!(
                    "loaded {}/{n} {} clips ({:.0} s)",
                    i + 1,
                    ds.split,
                    started.elapsed().as_secs_f64()
                );
            }
        }
        let steps = points.first().map(Vec::len).unwrap_or(20);
        Ok(Self {
            frames,
            points,
            sizes,
            side,
            steps,
        })
    }

    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// Frames of the given clips: [batch, 20, 3, S, S] f32 in [0, 1].
    pub fn frames(&self, clips: &[usize], device: &Device) -> candle_core::Result<Tensor> {
        let s = self.side;
        let data: Vec<f32> = clips
            .iter()
            .flat_map(|&c| self.frames[c].iter().map(|&v| v as f32 / 255.0))
            .collect();
        Tensor::from_vec(data, (clips.len(), self.steps, 3, s, s), device)
    }

    /// Points of the given clips: [batch, 20, 2].
    pub fn points(&self, clips: &[usize], device: &Device) -> candle_core::Result<Tensor> {
        let data: Vec<f32> = clips
            .iter()
            .flat_map(|&c| self.points[c].iter().flat_map(|p| *p))
            .collect();
        Tensor::from_vec(data, (clips.len(), self.steps, 2), device)
    }
}

/// Cached latents of the given clips: (mid, last), each [batch, 20, tokens, hidden].
pub fn latents(cache: &LatentCache, clips: &[usize]) -> anyhow::Result<(Tensor, Tensor)> {
    let mut mids = Vec::with_capacity(clips.len());
    let mut lasts = Vec::with_capacity(clips.len());
    for &c in clips {
        let clip = cache.get(c)?;
        mids.push(clip.mid);
        lasts.push(clip.last);
    }
    Ok((Tensor::stack(&mids, 0)?, Tensor::stack(&lasts, 0)?))
}

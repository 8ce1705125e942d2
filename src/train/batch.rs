//! Batches of training data. Frames and points stream from the frame cache
//! (`data::FrameCache`: positioned reads of only the batch's clips, so memory does not grow with
//! the dataset); latents come from the latent cache. Batches are assembled from these as tensors.

use candle_core::Tensor;

use crate::data::LatentCache;

/// What the latent cache holds for a batch of clips, read once per clip.
pub(crate) struct CachedBatch {
    /// [batch, 20, tokens, hidden] each.
    pub(crate) mid: Tensor,
    pub(crate) last: Tensor,
    /// Normalised points, [batch, 20, 2].
    pub(crate) points: Tensor,
    /// Each clip's original (width, height).
    pub(crate) sizes: Vec<(u32, u32)>,
}

/// The given clips' cached latents, points and sizes, one file read per clip.
pub(crate) fn cached(cache: &LatentCache, clips: &[usize]) -> anyhow::Result<CachedBatch> {
    let (mut mids, mut lasts, mut points) = (Vec::new(), Vec::new(), Vec::new());
    let mut sizes = Vec::with_capacity(clips.len());
    for &c in clips {
        let clip = cache.get(c)?;
        mids.push(clip.mid);
        lasts.push(clip.last);
        points.push(clip.points_norm);
        sizes.push(clip.original_size);
    }
    Ok(CachedBatch {
        mid: Tensor::stack(&mids, 0)?,
        last: Tensor::stack(&lasts, 0)?,
        points: Tensor::stack(&points, 0)?,
        sizes,
    })
}

/// Cached latents of the given clips: (mid, last), each [batch, 20, tokens, hidden].
pub(crate) fn latents(cache: &LatentCache, clips: &[usize]) -> anyhow::Result<(Tensor, Tensor)> {
    cached(cache, clips).map(|b| (b.mid, b.last))
}

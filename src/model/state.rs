//! The latent state that the rollout carries: per step, the mid-layer and final-layer token grids and
//! the normalised instrument point. The predictor takes this as history and predicts the same thing,
//! so the state is closed under the rollout.

use candle_core::{Result, Tensor};

/// The rollout's state: each step's two latent grids and its instrument point.
#[derive(Debug, Clone)]
pub struct LatentState {
    /// [batch, steps, tokens, encoder hidden]
    pub mid: Tensor,
    /// [batch, steps, tokens, encoder hidden]
    pub last: Tensor,
    /// [batch, steps, 2], (x / width, y / height)
    pub points: Tensor,
}

impl LatentState {
    /// Number of steps.
    pub fn steps(&self) -> Result<usize> {
        self.points.dim(1)
    }

    pub(crate) fn batch(&self) -> Result<usize> {
        self.points.dim(0)
    }

    pub(crate) fn narrow(&self, dim: usize, start: usize, len: usize) -> Result<Self> {
        Ok(Self {
            mid: self.mid.narrow(dim, start, len)?,
            last: self.last.narrow(dim, start, len)?,
            points: self.points.narrow(dim, start, len)?,
        })
    }

    fn cat(parts: &[&LatentState], dim: usize) -> Result<Self> {
        let field = |f: fn(&LatentState) -> &Tensor| parts.iter().map(|p| f(p)).collect::<Vec<_>>();
        Ok(Self {
            mid: Tensor::cat(&field(|p| &p.mid), dim)?,
            last: Tensor::cat(&field(|p| &p.last), dim)?,
            points: Tensor::cat(&field(|p| &p.points), dim)?,
        })
    }

    /// Steps `start .. start + len`.
    pub fn narrow_steps(&self, start: usize, len: usize) -> Result<Self> {
        self.narrow(1, start, len)
    }

    /// The states joined along the step dim.
    pub fn cat_steps(parts: &[&LatentState]) -> Result<Self> {
        Self::cat(parts, 1)
    }

    /// The states joined along the batch dim.
    pub(crate) fn cat_batch(parts: &[&LatentState]) -> Result<Self> {
        Self::cat(parts, 0)
    }

    /// The two grids side by side on the channel dim, [batch, steps, tokens, 2 * hidden]: what the
    /// decoder reads and what the visual head's residual applies to.
    pub fn grids(&self) -> Result<Tensor> {
        Tensor::cat(&[&self.mid, &self.last], 3)
    }

    /// Inverse of `grids`.
    pub(crate) fn from_grids(grids: &Tensor, points: Tensor) -> Result<Self> {
        let d = grids.dim(3)? / 2;
        Ok(Self {
            mid: grids.narrow(3, 0, d)?,
            last: grids.narrow(3, d, d)?,
            points,
        })
    }

    /// Cuts the autograd graph: predictions fed back into the rollout keep no history alive.
    pub fn detach(&self) -> Self {
        Self {
            mid: self.mid.detach(),
            last: self.last.detach(),
            points: self.points.detach(),
        }
    }
}

/// The chunked rollout's window rule: drop the oldest `new.steps()` states of the window and append
/// the new ones, so the window keeps its length.
pub fn slide_window(window: &LatentState, new: &LatentState) -> Result<LatentState> {
    let k = window.steps()?;
    let c = new.steps()?;
    if c > k {
        candle_core::bail!("cannot slide {c} new steps into a window of {k}");
    }
    let kept = window.narrow_steps(c, k - c)?;
    LatentState::cat_steps(&[&kept, new])
}

//! The chunked rollout against each row the world-model bar names, paired over clips.
//!
//! A segment's table cell is a mean over clips, so two rows a fraction of a pixel apart may differ by
//! chance: which clips the split happens to hold. Both rows are scored on the same clips, so the
//! question is asked of the per-clip differences: their mean (which equals the difference of the two
//! cells when both rows have a value on every clip), a 95% percentile bootstrap interval of that mean
//! over clips, and the share of clips on which the chunked rollout is the better of the two.
//!
//! The comparisons are the bar's (docs/EVALUATION.md): ADE against one-shot, constant velocity,
//! copy-last and the nearest-neighbour baseline; SSIM against the last observed frame; PSNR against the
//! decoded last latent. The resamples come from a fixed seed, so the same evaluation gives the same
//! interval on every machine and thread count.

use anyhow::Result;

use super::results::{Evaluation, RowKind};
use super::table::{clip_value, Metric};
use super::trajectory_metrics::Span;
use super::SEGMENTS;
use crate::model::RolloutMode;
use crate::rng::Rng;

/// Bootstrap resamples of the clips per interval.
pub(crate) const RESAMPLES: usize = 2000;
/// The resamples' seed (each comparison and segment draws its own stream from it).
const SEED: u64 = 0xb007_57a9;

/// One comparison on one segment.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Paired {
    /// The row the chunked rollout is compared with (an index into `Evaluation::rows`).
    pub(crate) row: usize,
    pub(crate) metric: Metric,
    pub(crate) span: Span,
    /// Clips where both rows have a value (PSNR: a finite frame in the segment).
    pub(crate) clips: usize,
    /// Mean over those clips of (chunked - row).
    pub(crate) mean_difference: f64,
    /// 95% percentile bootstrap interval of that mean.
    pub(crate) interval: (f64, f64),
    /// Share of those clips on which the chunked rollout is strictly better.
    pub(crate) chunked_better_share: f64,
}

impl Paired {
    /// Whether the interval lies wholly on the chunked rollout's better side of zero.
    pub(crate) fn chunked_surely_better(&self) -> bool {
        if lower_is_better(self.metric) {
            self.interval.1 < 0.0
        } else {
            self.interval.0 > 0.0
        }
    }

    /// Whether the interval lies wholly on its worse side.
    pub(crate) fn chunked_surely_worse(&self) -> bool {
        if lower_is_better(self.metric) {
            self.interval.0 > 0.0
        } else {
            self.interval.1 < 0.0
        }
    }
}

fn lower_is_better(m: Metric) -> bool {
    !matches!(m, Metric::Psnr | Metric::Ssim)
}

/// The metric the bar compares the chunked rollout with `kind` on, if it compares them at all.
fn bar_metric(kind: RowKind) -> Option<Metric> {
    match kind {
        RowKind::Model(RolloutMode::Oneshot)
        | RowKind::ConstantVelocity
        | RowKind::CopyLast
        | RowKind::NearestNeighbour { .. } => Some(Metric::AdePx),
        RowKind::LastFrame => Some(Metric::Ssim),
        RowKind::DecodedLast => Some(Metric::Psnr),
        _ => None,
    }
}

/// Every bar comparison on every segment, over the clips `clips`. Empty when the chunked row is
/// missing or unavailable; a compared row that is unavailable, or a segment where no clip has both
/// values, is left out.
pub(crate) fn against_chunked(eval: &Evaluation, clips: &[usize]) -> Result<Vec<Paired>> {
    let available = |i: usize| eval.rows[i].unavailable.is_none();
    let Some(chunked) =
        (0..eval.rows.len()).find(|&i| eval.rows[i].kind == RowKind::Model(RolloutMode::Chunked) && available(i))
    else {
        return Ok(Vec::new());
    };
    let mut out = Vec::new();
    for row in (0..eval.rows.len()).filter(|&i| available(i)) {
        let Some(metric) = bar_metric(eval.rows[row].kind) else {
            continue;
        };
        for (si, span) in SEGMENTS.iter().enumerate() {
            let mut diffs = Vec::with_capacity(clips.len());
            for &c in clips {
                let clip = &eval.clips[c];
                let (Some(a), Some(b)) = (clip.rows[chunked].as_ref(), clip.rows[row].as_ref()) else {
                    continue;
                };
                if let (Some(a), Some(b)) = (clip_value(clip, a, metric, *span)?, clip_value(clip, b, metric, *span)?) {
                    diffs.push(a - b);
                }
            }
            if diffs.is_empty() {
                continue;
            }
            let better = diffs
                .iter()
                .filter(|&&d| if lower_is_better(metric) { d < 0.0 } else { d > 0.0 })
                .count();
            let mut rng = Rng::derive(SEED, &[row as u64, si as u64]);
            out.push(Paired {
                row,
                metric,
                span: *span,
                clips: diffs.len(),
                mean_difference: mean(&diffs),
                interval: bootstrap_interval(&diffs, RESAMPLES, &mut rng),
                chunked_better_share: better as f64 / diffs.len() as f64,
            });
        }
    }
    Ok(out)
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

/// The 2.5th and 97.5th percentiles of the mean of `values` over `resamples` resamples with
/// replacement (nearest rank). `values` must not be empty.
pub(crate) fn bootstrap_interval(values: &[f64], resamples: usize, rng: &mut Rng) -> (f64, f64) {
    let n = values.len();
    let mut means: Vec<f64> = (0..resamples)
        .map(|_| (0..n).map(|_| values[rng.below(n)]).sum::<f64>() / n as f64)
        .collect();
    means.sort_by(f64::total_cmp);
    let at = |q: f64| means[((q * (resamples - 1) as f64).round() as usize).min(resamples - 1)];
    (at(0.025), at(0.975))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_interval_holds_the_mean_narrows_with_more_clips_and_is_a_point_without_spread() {
        let mut rng = Rng::new(3);
        // Differences centred on -1 with unit spread: the interval holds the mean and excludes 0.
        let few: Vec<f64> = (0..30).map(|_| -1.0 + rng.normal()).collect();
        let many: Vec<f64> = (0..600).map(|_| -1.0 + rng.normal()).collect();
        let (lo, hi) = bootstrap_interval(&few, RESAMPLES, &mut Rng::new(1));
        let m = mean(&few);
        assert!(lo < m && m < hi, "{lo} {m} {hi}");
        // About 2 x 1.96 / sqrt(30) = 0.72 wide.
        assert!((hi - lo - 0.72).abs() < 0.2, "width {}", hi - lo);
        let (lo2, hi2) = bootstrap_interval(&many, RESAMPLES, &mut Rng::new(1));
        assert!(hi2 - lo2 < (hi - lo) / 3.0, "{} against {}", hi2 - lo2, hi - lo);
        assert!(hi2 < 0.0);
        // No spread: the interval is the value itself.
        assert_eq!(bootstrap_interval(&[2.5; 7], 100, &mut Rng::new(1)), (2.5, 2.5));
        // The same seed gives the same interval.
        assert_eq!(
            bootstrap_interval(&few, RESAMPLES, &mut Rng::new(1)),
            bootstrap_interval(&few, RESAMPLES, &mut Rng::new(1))
        );
    }

    #[test]
    fn the_direction_follows_the_metric() {
        let p = |metric, interval| Paired {
            row: 0,
            metric,
            span: SEGMENTS[0],
            clips: 1,
            mean_difference: 0.0,
            interval,
            chunked_better_share: 0.0,
        };
        assert!(p(Metric::AdePx, (-2.0, -1.0)).chunked_surely_better());
        assert!(p(Metric::AdePx, (1.0, 2.0)).chunked_surely_worse());
        assert!(p(Metric::Ssim, (0.01, 0.02)).chunked_surely_better());
        assert!(p(Metric::Psnr, (-1.0, -0.5)).chunked_surely_worse());
        let level = p(Metric::AdePx, (-1.0, 1.0));
        assert!(!level.chunked_surely_better() && !level.chunked_surely_worse());
    }
}

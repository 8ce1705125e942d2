//! Trajectory baselines of the benchmark (constant velocity, copy-last), the nearest-neighbour
//! baseline fitted on training trajectories (`model::neighbours`, which the model's neighbour prior
//! also uses), and the paper's per-segment ADE / FDE in original pixels.

use super::trajectory_metrics::{ade, fde, SEGMENTS};
use crate::data::layout::{HISTORY, TARGETS};
pub use crate::model::neighbours::NeighbourBaseline;

/// `p[-1] + k (p[-1] - p[-2])` for k = 1..=steps, clipped to the image, as the benchmark does.
pub fn constant_velocity(history: &[[f64; 2]], steps: usize, size: (u32, u32)) -> Vec<[f64; 2]> {
    let n = history.len();
    let last = history[n - 1];
    let v = if n >= 2 {
        [last[0] - history[n - 2][0], last[1] - history[n - 2][1]]
    } else {
        [0.0, 0.0]
    };
    (1..=steps)
        .map(|k| {
            let k = k as f64;
            [
                (last[0] + k * v[0]).clamp(0.0, size.0 as f64),
                (last[1] + k * v[1]).clamp(0.0, size.1 as f64),
            ]
        })
        .collect()
}

/// The benchmark's copy-last baseline: the last history point for every future step.
pub fn copy_last(history: &[[f64; 2]], steps: usize) -> Vec<[f64; 2]> {
    vec![history[history.len() - 1]; steps]
}

/// Mean over clips of per-segment ADE and FDE, in the units of the points given.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SegmentErrors {
    /// Mean ADE in each of the paper's five segments.
    pub ade: [f64; 5],
    pub(crate) fde: [f64; 5],
    /// Number of clips averaged.
    pub clips: usize,
}

impl SegmentErrors {
    /// Adds one clip: `pred` and `truth` are the 15 future points (the eval metrics' ADE and FDE).
    pub fn add(&mut self, pred: &[[f64; 2]], truth: &[[f64; 2]]) -> anyhow::Result<()> {
        for (s, span) in SEGMENTS.iter().enumerate() {
            let (p, t) = (span.slice(pred)?, span.slice(truth)?);
            self.ade[s] += ade(p, t)?;
            self.fde[s] += fde(p, t)?;
        }
        self.clips += 1;
        Ok(())
    }

    /// The means (the sums divided by the clip count).
    pub fn mean(&self) -> SegmentErrors {
        let n = self.clips.max(1) as f64;
        SegmentErrors {
            ade: self.ade.map(|x| x / n),
            fde: self.fde.map(|x| x / n),
            clips: self.clips,
        }
    }
}

/// Constant-velocity and copy-last errors of a set of clips' 20 anchors in pixels.
pub fn baseline_errors<'a>(
    clips: impl IntoIterator<Item = (&'a [[f64; 2]], (u32, u32))>,
) -> anyhow::Result<(SegmentErrors, SegmentErrors)> {
    let (mut cv, mut last) = (SegmentErrors::default(), SegmentErrors::default());
    for (pts, size) in clips {
        anyhow::ensure!(
            pts.len() == HISTORY + TARGETS,
            "a clip has {} anchors, expected {}",
            pts.len(),
            HISTORY + TARGETS
        );
        let (hist, truth) = pts.split_at(HISTORY);
        cv.add(&constant_velocity(hist, TARGETS, size), truth)?;
        last.add(&copy_last(hist, TARGETS), truth)?;
    }
    Ok((cv.mean(), last.mean()))
}

/// A table of ADE / FDE per segment, one row per method.
pub fn format_table(rows: &[(&str, &SegmentErrors)]) -> String {
    let mut s = format!("{:<18}", "method");
    for span in SEGMENTS {
        s += &format!(" {:>17}", format!("{} ADE/FDE", span.label));
    }
    s.push('\n');
    for (name, e) in rows {
        s += &format!("{name:<18}");
        for i in 0..SEGMENTS.len() {
            s += &format!(" {:>17}", format!("{:.2}/{:.2}", e.ade[i], e.fde[i]));
        }
        s.push('\n');
    }
    s
}

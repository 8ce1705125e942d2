//! Nearest-neighbour trajectory forecasts over a bank of training trajectories: the eval's
//! nearest-neighbour baseline row, and the prior the trajectory head's residual is added to when
//! `predictor.traj_prior = "neighbour"` (an option beyond the paper; docs/ABLATION.md).

use std::collections::HashMap;

use anyhow::Context;
use candle_core::{DType, Device, Tensor};

/// Nearest-neighbour trajectory baseline: the future of the `k` training histories most like the
/// query's, each taken relative to its own last point and added to the query's last point.
///
/// Works on normalised points (x / W, y / H). The feature of a history p_1 .. p_n (n >= 2, the same
/// n for every clip; the protocol's n = 5) is, with the weights of `NeighbourBaseline::WEIGHTS`:
///
/// - `W_SHAPE * (p_i - p_n)` for i = 1 .. n-1: the shape of the recent path, translation removed;
/// - `W_VELOCITY * (p_n - p_{n-1})`: the last step, which the shape also holds, counted again
///   because the next steps depend on it most;
/// - `W_POSITION * p_n`: where in the image the instrument is (near a border or the wound the
///   motion differs), weighted down so that a similar motion elsewhere still matches.
///
/// Distances are Euclidean on that feature; ties go to the earlier training clip, so the result does
/// not depend on anything but the order of the training set. The prediction for step j is
/// `q_n + mean over the k nearest clips c of (f_c[j] - p_n of c)`: a pure function of the fitted
/// set, no clipping (the caller clips to the image if it wants).
#[derive(Debug, Clone)]
pub struct NeighbourBaseline {
    k: usize,
    history_len: usize,
    /// The weight of the vertical components of the feature (`with_y_scale`; 1 by default).
    y_scale: f64,
    /// Per training clip: its history as fitted (what the bank file stores).
    histories: Vec<Vec<[f64; 2]>>,
    features: Vec<Vec<f64>>,
    /// Per training clip: its future relative to its own last history point.
    futures_rel: Vec<Vec<[f64; 2]>>,
}

impl NeighbourBaseline {
    /// (W_SHAPE, W_VELOCITY, W_POSITION) of the feature (see the type's docs).
    pub(crate) const WEIGHTS: (f64, f64, f64) = (1.0, 2.0, 0.5);
    /// Default k (`surgwam eval --neighbours`).
    pub const DEFAULT_K: usize = 8;

    /// Fits on `histories[i]` (n points each) and their `futures[i]` (the same number of points each).
    /// `k` is clamped to the number of training clips when it asks for more.
    pub fn fit(histories: &[Vec<[f64; 2]>], futures: &[Vec<[f64; 2]>], k: usize) -> anyhow::Result<Self> {
        Self::from_relative(histories.to_vec(), relative_futures(histories, futures)?, k)
    }

    /// The bank from histories and futures already relative to each history's last point (what
    /// `fit` makes and the bundle's file stores), checked for equal lengths.
    fn from_relative(histories: Vec<Vec<[f64; 2]>>, futures_rel: Vec<Vec<[f64; 2]>>, k: usize) -> anyhow::Result<Self> {
        anyhow::ensure!(k >= 1, "k must be at least 1");
        anyhow::ensure!(!histories.is_empty(), "no training trajectories to fit on");
        anyhow::ensure!(
            histories.len() == futures_rel.len(),
            "{} histories but {} futures",
            histories.len(),
            futures_rel.len()
        );
        let history_len = histories[0].len();
        anyhow::ensure!(history_len >= 2, "a history needs at least 2 points, got {history_len}");
        let steps = futures_rel[0].len();
        for (i, (h, f)) in histories.iter().zip(&futures_rel).enumerate() {
            anyhow::ensure!(
                h.len() == history_len && f.len() == steps,
                "training clip {i} has {} history and {} future points, expected {history_len} and {steps}",
                h.len(),
                f.len()
            );
        }
        Ok(Self {
            k: k.min(histories.len()),
            history_len,
            y_scale: 1.0,
            features: histories.iter().map(|h| Self::feature(h, 1.0)).collect(),
            histories,
            futures_rel,
        })
    }

    /// This bank with `histories[i]` and their `futures[i]` appended (as `fit` takes them), searched
    /// with the same k and vertical weight: a bank grown with more training clips.
    pub fn extended(&self, histories: &[Vec<[f64; 2]>], futures: &[Vec<[f64; 2]>]) -> anyhow::Result<Self> {
        let more = relative_futures(histories, futures)?;
        let all_h = self.histories.iter().chain(histories).cloned().collect();
        let all_f = self.futures_rel.iter().cloned().chain(more).collect();
        Self::from_relative(all_h, all_f, self.k)?.with_y_scale(self.y_scale)
    }

    /// The neighbour bank of the bundle in `dir` (its `trajectory_prior.safetensors`, searched as its
    /// config says), as the bundle's loader reads it.
    pub fn of_bundle(dir: &std::path::Path) -> anyhow::Result<Self> {
        let cfg = super::bundle::read_config(dir)?;
        anyhow::ensure!(
            cfg.predictor.traj_prior == super::config::TrajPrior::Neighbour,
            "{} has no neighbour trajectory prior",
            dir.display()
        );
        Self::of_bundle_file(dir, &cfg)
    }

    /// The bank file of the bundle in `dir`, searched with `cfg`'s `traj_prior_k` and
    /// `traj_prior_y_scale`, its futures at least the rollout's horizon long.
    pub(crate) fn of_bundle_file(dir: &std::path::Path, cfg: &super::config::ModelConfig) -> anyhow::Result<Self> {
        let path = dir.join(super::bundle::TRAJECTORY_PRIOR);
        let tensors = candle_core::safetensors::load(&path, &Device::Cpu).with_context(|| {
            format!(
                "the config asks for the neighbour trajectory prior; cannot read its bank {}",
                path.display()
            )
        })?;
        let bank = Self::from_tensors(&tensors, cfg.predictor.traj_prior_k)
            .and_then(|b| b.with_y_scale(cfg.predictor.traj_prior_y_scale))
            .with_context(|| format!("in {}", path.display()))?;
        anyhow::ensure!(
            bank.steps() >= cfg.rollout.horizon,
            "{} holds {}-step futures; the rollout's horizon is {}",
            path.display(),
            bank.steps(),
            cfg.rollout.horizon
        );
        Ok(bank)
    }

    /// The same bank with the vertical components of every feature weighted by `y_scale`
    /// (`predictor.traj_prior_y_scale`): height / width makes a pixel of difference count the same
    /// in x and y. Must be positive and finite.
    pub(crate) fn with_y_scale(mut self, y_scale: f64) -> anyhow::Result<Self> {
        anyhow::ensure!(
            y_scale.is_finite() && y_scale > 0.0,
            "the vertical weight must be a positive number, got {y_scale}"
        );
        self.y_scale = y_scale;
        self.features = self.histories.iter().map(|h| Self::feature(h, y_scale)).collect();
        Ok(self)
    }

    /// The weighted feature of a history (the type's docs): 2 (n - 1) shape values, 2 velocity, 2
    /// position; every y component also times `y_scale`.
    pub(crate) fn feature(history: &[[f64; 2]], y_scale: f64) -> Vec<f64> {
        let (ws, wv, wp) = Self::WEIGHTS;
        let n = history.len();
        let last = history[n - 1];
        let mut f = Vec::with_capacity(2 * n + 2);
        for p in &history[..n - 1] {
            f.extend([ws * (p[0] - last[0]), ws * y_scale * (p[1] - last[1])]);
        }
        let prev = history[n - 2];
        f.extend([wv * (last[0] - prev[0]), wv * y_scale * (last[1] - prev[1])]);
        f.extend([wp * last[0], wp * y_scale * last[1]]);
        f
    }

    /// The weight of the vertical components of the search's feature (`with_y_scale`).
    pub(crate) fn y_scale(&self) -> f64 {
        self.y_scale
    }

    /// The k actually used (the requested k, at most the number of training clips).
    pub(crate) fn k(&self) -> usize {
        self.k
    }

    /// Number of training clips.
    pub fn len(&self) -> usize {
        self.features.len()
    }

    /// Whether there are no training clips to search.
    pub fn is_empty(&self) -> bool {
        self.features.is_empty()
    }

    /// Indices of the k nearest training clips, nearest first, leaving out `skip` (e.g. the query's own
    /// clip when the evaluated split overlaps the training split).
    pub(crate) fn neighbours(&self, history: &[[f64; 2]], skip: Option<usize>) -> anyhow::Result<Vec<usize>> {
        self.nearest(history, |i, _| Some(i) == skip)
    }

    /// The k nearest training clips of `history` among those `left_out(index, squared distance)`
    /// does not drop, nearest first; ties go to the earlier clip. The one search every prediction
    /// goes through.
    fn nearest(&self, history: &[[f64; 2]], left_out: impl Fn(usize, f64) -> bool) -> anyhow::Result<Vec<usize>> {
        anyhow::ensure!(
            history.len() == self.history_len,
            "the query has {} history points, the baseline was fitted on {}",
            history.len(),
            self.history_len
        );
        let q = Self::feature(history, self.y_scale);
        let mut d: Vec<(f64, usize)> = self
            .features
            .iter()
            .enumerate()
            .map(|(i, f)| (f.iter().zip(&q).map(|(a, b)| (a - b).powi(2)).sum::<f64>(), i))
            .filter(|&(dist, i)| !left_out(i, dist))
            .collect();
        anyhow::ensure!(!d.is_empty(), "no training clip is left to take neighbours from");
        // (distance, index) order: ties go to the earlier clip.
        d.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        Ok(d.into_iter().take(self.k).map(|(_, i)| i).collect())
    }

    /// The query's last point plus the mean relative future of the clips `nn`.
    fn mean_future(&self, history: &[[f64; 2]], nn: &[usize]) -> Vec<[f64; 2]> {
        let last = history[history.len() - 1];
        let n = nn.len() as f64;
        (0..self.steps())
            .map(|j| {
                let (sx, sy) = nn.iter().fold((0.0, 0.0), |(x, y), &i| {
                    (x + self.futures_rel[i][j][0], y + self.futures_rel[i][j][1])
                });
                [last[0] + sx / n, last[1] + sy / n]
            })
            .collect()
    }

    /// The forecast for `history`: its last point plus the mean relative future of its neighbours.
    pub fn predict(&self, history: &[[f64; 2]]) -> anyhow::Result<Vec<[f64; 2]>> {
        self.predict_excluding(history, None)
    }

    /// `predict` with training clip `skip` left out of the neighbours (leave-one-out).
    pub fn predict_excluding(&self, history: &[[f64; 2]], skip: Option<usize>) -> anyhow::Result<Vec<[f64; 2]>> {
        Ok(self.mean_future(history, &self.neighbours(history, skip)?))
    }

    /// `predict`, leaving out every training clip whose history is the query's own (squared feature
    /// distance under 1e-18). Training with the neighbour prior asks this of its own clips, which are
    /// in the bank: the prior then holds no copy of the future being learned, as at inference.
    pub(crate) fn predict_leaving_out_exact(&self, history: &[[f64; 2]]) -> anyhow::Result<Vec<[f64; 2]>> {
        Ok(self.mean_future(history, &self.nearest(history, |_, dist| dist < 1e-18)?))
    }

    /// Future steps of each training clip.
    pub(crate) fn steps(&self) -> usize {
        self.futures_rel.first().map_or(0, Vec::len)
    }

    /// The bank as tensors: `histories` [n, history, 2] and `futures_rel` [n, steps, 2] (each future
    /// relative to its clip's last history point), f32, the layout of the bundle's
    /// `trajectory_prior.safetensors`.
    pub(crate) fn to_tensors(&self) -> candle_core::Result<HashMap<String, Tensor>> {
        let n = self.len();
        let flat = |rows: &[Vec<[f64; 2]>]| -> Vec<f32> {
            rows.iter().flatten().flat_map(|p| [p[0] as f32, p[1] as f32]).collect()
        };
        let dev = Device::Cpu;
        Ok(HashMap::from([
            (
                "histories".to_string(),
                Tensor::from_vec(flat(&self.histories), (n, self.history_len, 2), &dev)?,
            ),
            (
                "futures_rel".to_string(),
                Tensor::from_vec(flat(&self.futures_rel), (n, self.steps(), 2), &dev)?,
            ),
        ]))
    }

    /// The bank of `to_tensors`, searched with `k` neighbours; every value must be finite.
    pub(crate) fn from_tensors(tensors: &HashMap<String, Tensor>, k: usize) -> anyhow::Result<Self> {
        let get = |name: &str| -> anyhow::Result<Vec<Vec<[f64; 2]>>> {
            let t = tensors
                .get(name)
                .with_context(|| format!("the trajectory prior has no tensor {name:?}"))?;
            let (n, s, two) = t.dims3().with_context(|| format!("{name} must be [clips, steps, 2]"))?;
            anyhow::ensure!(
                two == 2 && n > 0 && s > 0,
                "{name} is {:?}, expected [clips, steps, 2]",
                t.dims()
            );
            let v = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
            anyhow::ensure!(v.iter().all(|x| x.is_finite()), "{name} holds a non-finite value");
            Ok(v.chunks(2 * s)
                .map(|c| c.chunks(2).map(|p| [p[0] as f64, p[1] as f64]).collect())
                .collect())
        };
        Self::from_relative(get("histories")?, get("futures_rel")?, k)
    }
}

/// Each of `futures` relative to the last point of its history in `histories`.
fn relative_futures(histories: &[Vec<[f64; 2]>], futures: &[Vec<[f64; 2]>]) -> anyhow::Result<Vec<Vec<[f64; 2]>>> {
    anyhow::ensure!(
        histories.len() == futures.len(),
        "{} histories but {} futures",
        histories.len(),
        futures.len()
    );
    Ok(histories
        .iter()
        .zip(futures)
        .map(|(h, f)| {
            let last = h.last().copied().unwrap_or_default();
            f.iter().map(|p| [p[0] - last[0], p[1] - last[1]]).collect()
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A straight history ending at `end` with per-step velocity `v`.
    fn line(end: [f64; 2], v: [f64; 2], n: usize) -> Vec<[f64; 2]> {
        (0..n)
            .map(|i| {
                let back = (n - 1 - i) as f64;
                [end[0] - back * v[0], end[1] - back * v[1]]
            })
            .collect()
    }

    fn future(end: [f64; 2], step: [f64; 2], n: usize) -> Vec<[f64; 2]> {
        (1..=n)
            .map(|j| [end[0] + j as f64 * step[0], end[1] + j as f64 * step[1]])
            .collect()
    }

    /// Four training clips: two moving right (near the query), one moving down, one far away.
    type Paths = Vec<Vec<[f64; 2]>>;

    fn training() -> (Paths, Paths) {
        let ends = [[0.5, 0.5], [0.52, 0.5], [0.5, 0.5], [0.9, 0.1]];
        let vels = [[0.02, 0.0], [0.021, 0.0], [0.0, 0.03], [-0.05, 0.05]];
        let steps = [[0.01, 0.0], [0.03, 0.01], [0.0, 0.02], [0.1, 0.1]];
        let h = ends.iter().zip(&vels).map(|(e, v)| line(*e, *v, 5)).collect();
        let f = ends.iter().zip(&steps).map(|(e, s)| future(*e, *s, 4)).collect();
        (h, f)
    }

    #[test]
    fn neighbour_feature_has_the_documented_layout() {
        let h = [[0.1, 0.2], [0.2, 0.2], [0.3, 0.25], [0.35, 0.3], [0.4, 0.4]];
        let f = NeighbourBaseline::feature(&h, 1.0);
        let (ws, wv, wp) = NeighbourBaseline::WEIGHTS;
        let want = [
            ws * -0.3,
            ws * -0.2,
            ws * -0.2,
            ws * -0.2,
            ws * -0.1,
            ws * -0.15,
            ws * -0.05,
            ws * -0.1,
            wv * 0.05,
            wv * 0.1,
            wp * 0.4,
            wp * 0.4,
        ];
        assert_eq!(f.len(), want.len());
        for (a, b) in f.iter().zip(want) {
            assert!((a - b).abs() < 1e-12, "{f:?}");
        }
    }

    #[test]
    fn neighbour_prediction_is_the_mean_relative_future_of_the_nearest_clips() {
        let (h, f) = training();
        let nb = NeighbourBaseline::fit(&h, &f, 2).unwrap();
        // Moving right at 0.0205 per step, ending elsewhere: clips 0 and 1 are nearest.
        let q = line([0.3, 0.7], [0.0205, 0.0], 5);
        assert_eq!(nb.neighbours(&q, None).unwrap(), vec![0, 1]);
        let p = nb.predict(&q).unwrap();
        assert_eq!(p.len(), 4);
        for (j, pj) in p.iter().enumerate() {
            let k = (j + 1) as f64;
            // Relative futures: clip 0 k (0.01, 0), clip 1 k (0.03, 0.01); mean k (0.02, 0.005).
            let want = [0.3 + k * 0.02, 0.7 + k * 0.005];
            assert!(
                (pj[0] - want[0]).abs() < 1e-12 && (pj[1] - want[1]).abs() < 1e-12,
                "{j}: {pj:?}"
            );
        }
        // Leaving clip 0 out brings in the next nearest (clip 2, moving down), not clip 3.
        assert_eq!(nb.neighbours(&q, Some(0)).unwrap(), vec![1, 2]);
        let p = nb.predict_excluding(&q, Some(0)).unwrap();
        let want = [0.3 + 0.015, 0.7 + 0.015];
        assert!(
            (p[0][0] - want[0]).abs() < 1e-12 && (p[0][1] - want[1]).abs() < 1e-12,
            "{p:?}"
        );
    }

    #[test]
    fn neighbour_with_k_1_returns_the_future_of_an_identical_training_history() {
        let (h, f) = training();
        let nb = NeighbourBaseline::fit(&h, &f, 1).unwrap();
        for (i, (hi, fi)) in h.iter().zip(&f).enumerate() {
            assert_eq!(nb.neighbours(hi, None).unwrap(), vec![i]);
            let p = nb.predict(hi).unwrap();
            for (a, b) in p.iter().zip(fi) {
                assert!((a[0] - b[0]).abs() < 1e-12 && (a[1] - b[1]).abs() < 1e-12, "clip {i}");
            }
        }
    }

    #[test]
    fn the_vertical_weight_changes_which_history_is_nearest() {
        // The query rests at (0.5, 0.5); clip 0 rests 0.10 below it, clip 1 0.08 to its right.
        let still = |x: f64, y: f64| vec![[x, y]; 5];
        let histories = vec![still(0.5, 0.6), still(0.58, 0.5)];
        let futures = vec![vec![[0.5, 0.7]; 3], vec![[0.68, 0.5]; 3]];
        let bank = NeighbourBaseline::fit(&histories, &futures, 1).unwrap();
        let query = still(0.5, 0.5);
        // Both axes alike: clip 1 is nearer (0.08 against 0.10), and its future moves right.
        assert_eq!(bank.neighbours(&query, None).unwrap(), vec![1]);
        assert!(bank.predict(&query).unwrap()[0][0] > 0.55);
        // Vertical differences at half weight: clip 0 is nearer (0.05 against 0.08).
        let bank = bank.with_y_scale(0.5).unwrap();
        assert_eq!(bank.neighbours(&query, None).unwrap(), vec![0]);
        assert!(bank.predict(&query).unwrap()[0][1] > 0.55);
        assert!(bank.clone().with_y_scale(0.0).is_err());
        assert!(bank.with_y_scale(f64::NAN).is_err());
    }

    #[test]
    fn neighbour_k_is_clamped_and_bad_input_is_an_error() {
        let (h, f) = training();
        let nb = NeighbourBaseline::fit(&h, &f, 50).unwrap();
        assert_eq!((nb.k(), nb.len()), (4, 4));
        // k = all clips: the mean relative future of all four.
        let q = line([0.2, 0.2], [0.0, 0.0], 5);
        let p = nb.predict(&q).unwrap();
        let want = [
            0.2 + (0.01 + 0.03 + 0.0 + 0.1) / 4.0,
            0.2 + (0.0 + 0.01 + 0.02 + 0.1) / 4.0,
        ];
        assert!((p[0][0] - want[0]).abs() < 1e-12 && (p[0][1] - want[1]).abs() < 1e-12);
        assert!(NeighbourBaseline::fit(&h, &f, 0).is_err());
        assert!(NeighbourBaseline::fit(&[], &[], 8).is_err());
        assert!(NeighbourBaseline::fit(&h, &f[..3], 8).is_err());
        assert!(nb.predict(&q[..4]).is_err());
        let one = NeighbourBaseline::fit(&h[..1], &f[..1], 1).unwrap();
        assert!(one.predict_excluding(&q, Some(0)).is_err());
    }

    #[test]
    fn the_bank_survives_its_tensors_and_leaves_out_a_query_that_is_its_own_entry() {
        let (h, f) = training();
        let nb = NeighbourBaseline::fit(&h, &f, 2).unwrap();
        let back = NeighbourBaseline::from_tensors(&nb.to_tensors().unwrap(), 2).unwrap();
        let q = line([0.3, 0.7], [0.0205, 0.0], 5);
        let (a, b) = (nb.predict(&q).unwrap(), back.predict(&q).unwrap());
        for (x, y) in a.iter().zip(&b) {
            // f32 storage: equal to the stored precision.
            assert!((x[0] - y[0]).abs() < 1e-6 && (x[1] - y[1]).abs() < 1e-6, "{a:?} {b:?}");
        }
        assert_eq!((back.k(), back.len(), back.steps()), (2, 4, 4));
        // Clip 0's own history: leaving it out is leaving out index 0.
        let own = nb.predict_leaving_out_exact(&h[0]).unwrap();
        assert_eq!(own, nb.predict_excluding(&h[0], Some(0)).unwrap());
        assert_ne!(own, nb.predict(&h[0]).unwrap());
        // A history that is no entry's: nothing is left out.
        assert_eq!(nb.predict_leaving_out_exact(&q).unwrap(), nb.predict(&q).unwrap());
        // Damaged banks are refused.
        let mut t = nb.to_tensors().unwrap();
        t.insert("futures_rel".into(), (t["futures_rel"].clone() * f64::NAN).unwrap());
        assert!(NeighbourBaseline::from_tensors(&t, 2).is_err());
        t.remove("futures_rel");
        assert!(NeighbourBaseline::from_tensors(&t, 2).is_err());
    }
}

//! The `gemm` item: the matrix products of one predictor training step, one shape at a time,
//! through the kernels' own GEMM calls (`kernels::autograd::product`), and, with `--torch`, the
//! same products in PyTorch (tools/torch_gemm_reference.py) on the same inputs in the same run. The
//! step is mostly GEMM (docs/PERFORMANCE.md), so this says whether the step's ratio is decided by
//! the GEMMs or by everything around them.

use std::path::Path;

use anyhow::Context;
use candle_core::{Device, Tensor};
use serde_json::{json, Value};

use super::harness::median;
use super::torch::{candle_goes_first, read_peer_report, Peer, ScratchDir, ServedPeer};
use crate::model::kernels::autograd::{product, Product};
use crate::model::ModelConfig;

/// Untimed runs of every shape on each side before any is timed.
const WARM_UP_RUNS: usize = 3;

/// One product of the step: its label, kind and [m, k] x [k, n] shape.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct Shape {
    pub(crate) name: String,
    pub(crate) kind: Product,
    pub(crate) m: usize,
    pub(crate) n: usize,
    pub(crate) k: usize,
}

impl Shape {
    fn flops(&self) -> f64 {
        2.0 * (self.m * self.n * self.k) as f64
    }

    fn kind_name(&self) -> &'static str {
        match self.kind {
            Product::XWt => "x_wt",
            Product::GW => "g_w",
            Product::GtX => "gt_x",
        }
    }
}

/// The predictor step's largest products for `cfg` with `batch` clips: the visual input layer, the
/// block's qkv and MLP layers forward, and the MLP's input and weight gradients. Rows are every
/// token of the history window (batch x history x grid tokens), as in the step.
pub(crate) fn step_shapes(cfg: &ModelConfig, batch: usize) -> Vec<Shape> {
    let rows = batch * cfg.rollout.history * cfg.encoder.tokens_per_grid();
    let (de, d, f) = (
        cfg.encoder.hidden_size,
        cfg.predictor.hidden_size,
        cfg.predictor.mlp_hidden_size,
    );
    let shape = |name: &str, kind, m, n, k| Shape {
        name: name.to_string(),
        kind,
        m,
        n,
        k,
    };
    vec![
        shape("phi x W^T", Product::XWt, rows, d, de),
        shape("qkv x W^T", Product::XWt, rows, 3 * d, d),
        shape("fc1 x W^T", Product::XWt, rows, f, d),
        shape("fc2 x W^T", Product::XWt, rows, d, f),
        shape("fc1 dx g W", Product::GW, rows, d, f),
        shape("fc2 dx g W", Product::GW, rows, f, d),
        shape("fc1 dW g^T x", Product::GtX, f, d, rows),
        shape("fc2 dW g^T x", Product::GtX, d, f, rows),
    ]
}

/// The operands of every product: value i of operand `which` (0 or 1) is
/// ((i + 7 which) 2654435761 mod 1009) / 1009 - 1/2, which tools/torch_gemm_reference.py makes the
/// same way, so no operand has to be written out.
pub(crate) fn operand(len: usize, which: u64) -> Vec<f32> {
    (0..len as u64)
        .map(|i| (((i + 7 * which) * 2_654_435_761) % 1009) as f32 / 1009.0 - 0.5)
        .collect()
}

/// Times every shape (best of `runs`, at least 5, after `WARM_UP_RUNS` of every shape) and, with
/// `peer`, the PyTorch products of the same operands, once they are checked against
/// candle's. The two sides take turns run by run (`candle_goes_first`, as in the train item), so a
/// slow spell of the machine falls on both.
pub(crate) fn bench(
    cfg: &ModelConfig,
    batch: usize,
    runs: usize,
    peer: Option<Peer>,
    dev: &Device,
) -> anyhow::Result<Value> {
    anyhow::ensure!(
        dev.is_cpu(),
        "the gemm item times the CPU kernels; run it without --device cuda"
    );
    let shapes = step_shapes(cfg, batch);
    let operands: Vec<(Vec<f32>, Vec<f32>)> = shapes
        .iter()
        .map(|s| (operand(s.m * s.k, 0), operand(s.n * s.k, 1)))
        .collect();
    let run = |i: usize| {
        let (s, (a, b)) = (&shapes[i], &operands[i]);
        product(s.kind, a, b, s.m, s.n, s.k)
    };
    let dir = std::env::temp_dir().join(format!("surgwam-bench-gemm-{}", std::process::id()));
    // Removed however the item ends, an error mid-run included.
    let _scratch = peer.is_some().then(|| ScratchDir(dir.clone()));
    let mut session = match peer {
        Some(peer) => {
            // candle's products (also its warm-up) for the peer's parity check.
            let outputs = (0..shapes.len())
                .map(|i| {
                    Ok((
                        format!("out{i}"),
                        Tensor::from_vec(run(i)?, (shapes[i].m, shapes[i].n), dev)?,
                    ))
                })
                .collect::<anyhow::Result<Vec<_>>>()?;
            Some(start_peer(&peer, &dir, &shapes, &outputs)?)
        }
        None => None,
    };
    // Warm-up, both sides, every shape: a first product of a fraction of a millisecond, timed cold,
    // ran at two thirds of its later speed (the allocator's and the caches' first touches).
    for i in 0..shapes.len() {
        for _ in 0..WARM_UP_RUNS {
            run(i)?;
            if let Some(p) = session.as_mut() {
                ask_time(p, i)?;
            }
        }
    }
    let mut items = Vec::new();
    let (mut candle_sum, mut torch_sum) = (0.0, 0.0);
    for (i, s) in shapes.iter().enumerate() {
        let (mut candle, mut torch, mut paired) = (Vec::new(), Vec::new(), Vec::new());
        for r in 0..runs.max(5) {
            let candle_first = candle_goes_first(r);
            let mut torch_s = None;
            if let (Some(p), false) = (session.as_mut(), candle_first) {
                torch_s = Some(ask_time(p, i)?);
            }
            let t = std::time::Instant::now();
            run(i)?;
            let candle_s = t.elapsed().as_secs_f64();
            if let (Some(p), true) = (session.as_mut(), candle_first) {
                torch_s = Some(ask_time(p, i)?);
            }
            candle.push(candle_s);
            if let Some(t) = torch_s {
                torch.push(t);
                paired.push(candle_s / t);
            }
        }
        let best = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
        let best_candle = best(&candle);
        let mut item = json!({
            "name": s.name, "kind": s.kind_name(), "m": s.m, "n": s.n, "k": s.k,
            "best_s": best_candle, "gflops": s.flops() / best_candle / 1e9, "runs_s": candle,
        });
        if !torch.is_empty() {
            let best_torch = best(&torch);
            item["torch_runs_s"] = json!(torch);
            item["torch_best_s"] = json!(best_torch);
            item["torch_gflops"] = json!(s.flops() / best_torch / 1e9);
            item["ratio"] = json!(best_candle / best_torch);
            item["paired_ratio_median"] = json!(median(&paired));
            candle_sum += best_candle;
            torch_sum += best_torch;
        }
        items.push(item);
    }
    let mut report = json!({ "batch": batch, "runs": runs.max(5), "items": items });
    if let Some(p) = session {
        report["torch"] = p.finish()?;
        // The summed best times of all shapes, candle over PyTorch.
        report["ratio_of_sums"] = json!(candle_sum / torch_sum);
    }
    Ok(report)
}

/// Starts tools/torch_gemm_reference.py in `--serve` mode on the shapes and candle's products in
/// `dir`; an error, with the peer's measured difference, when its parity check fails.
fn start_peer(peer: &Peer, dir: &Path, shapes: &[Shape], outputs: &[(String, Tensor)]) -> anyhow::Result<ServedPeer> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let listed: Vec<Value> = shapes
        .iter()
        .map(|s| json!({ "name": s.name, "kind": s.kind_name(), "m": s.m, "n": s.n, "k": s.k }))
        .collect();
    let shapes_file = dir.join("shapes.json");
    std::fs::write(&shapes_file, serde_json::to_string_pretty(&listed)?)?;
    let expected = dir.join("candle_products.safetensors");
    super::reference::save_tensors(&expected, outputs)?;
    let report = dir.join("torch_gemm.json");
    eprintln!(
        "running {} {} --serve ...",
        peer.python.display(),
        peer.script.display()
    );
    let mut cmd = peer.command();
    cmd.arg("--shapes")
        .arg(&shapes_file)
        .arg("--check")
        .arg(&expected)
        .arg("--serve")
        .arg("--json")
        .arg(&report);
    match ServedPeer::start(cmd, report.clone())? {
        Ok(peer) => Ok(peer),
        Err((status, first)) => {
            let v = read_peer_report(&report, status)?;
            anyhow::bail!(
                "the PyTorch products differ from candle's (max relative {}, at most {} allowed; said \
                 {first:?}): nothing timed compares",
                v["parity"]["max_relative"],
                v["parity"]["tolerance"]
            )
        }
    }
}

/// One timed PyTorch product of shape `i`, in seconds.
fn ask_time(peer: &mut ServedPeer, i: usize) -> anyhow::Result<f64> {
    let v = peer.ask(&format!("time {i}"))?;
    v["s"].as_f64().with_context(|| format!("the PyTorch peer said {v}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_vitl_shapes_are_the_step_products_the_performance_doc_lists() {
        let cfg = ModelConfig::preset("surgmotion-vitl").unwrap();
        let s = step_shapes(&cfg, 1);
        let dims: Vec<(usize, usize, usize)> = s.iter().map(|s| (s.m, s.n, s.k)).collect();
        // rows = 5 steps x 256 tokens; encoder width 1024, predictor 512, MLP 2048.
        assert_eq!(
            dims,
            [
                (1280, 512, 1024),
                (1280, 1536, 512),
                (1280, 2048, 512),
                (1280, 512, 2048),
                (1280, 512, 2048),
                (1280, 2048, 512),
                (2048, 512, 1280),
                (512, 2048, 1280),
            ]
        );
    }

    #[test]
    fn the_item_times_every_shape_and_the_table_shows_them() {
        let cfg = ModelConfig::preset("tiny").unwrap();
        let v = bench(&cfg, 1, 1, None, &Device::Cpu).unwrap();
        let items = v["items"].as_array().unwrap();
        assert_eq!(items.len(), 8);
        for it in items {
            let g = it["gflops"].as_f64().unwrap();
            assert!(g.is_finite() && g > 0.0, "{it}");
            // No peer: no PyTorch figure, and no ratio claimed.
            assert!(it["ratio"].is_null() && it["torch_gflops"].is_null());
        }
        assert!(v["ratio_of_sums"].is_null());
        let table = super::super::table(&json!({ "candle": { "gemm": v } }));
        assert!(table.contains("gemm: fc2 dW g^T x [128x320x512], GFLOP/s"), "{table}");
    }

    #[test]
    fn the_operands_are_the_documented_formula() {
        let a = operand(3, 0);
        assert_eq!(a[0], -0.5);
        assert_eq!(a[1], (2_654_435_761u64 % 1009) as f32 / 1009.0 - 0.5);
        let b = operand(1, 1);
        assert_eq!(b[0], ((7 * 2_654_435_761u64) % 1009) as f32 / 1009.0 - 0.5);
        assert!(a.iter().chain(&b).all(|v| (-0.5..0.5).contains(v)));
        // The same values as tools/torch_gemm_reference.py's numpy makes them (printed from it once,
        // float32 `repr`), up to the largest ViT-L operand's length: the two sides agree on every
        // operand without one being written out.
        let long = operand(2_000_001, 0);
        let want = [
            (0, -0.5),
            (1, 0.430_624_365_806_579_6),
            (2, 0.361_248_731_613_159_2),
            (1_999_999, 0.330_525_279_045_105),
            (2_000_000, 0.261_149_644_851_684_57),
        ];
        for (i, v) in want {
            assert_eq!(long[i], v as f32, "value {i} of operand 0");
        }
        let peer_b = [
            0.014_370_679_855_346_68,
            -0.055_004_954_338_073_73,
            -0.124_380_588_531_494_14,
        ];
        assert_eq!(operand(3, 1), peer_b.map(|v: f64| v as f32));
    }
}

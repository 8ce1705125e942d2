//! The `gemm` item: the matrix products of one predictor training step, one shape at a time,
//! through the kernels' own GEMM calls (`kernels::autograd::product`), and, with `--torch`, the
//! same products in PyTorch (tools/torch_gemm_reference.py) on the same inputs in the same run. The
//! step is mostly GEMM (docs/PERFORMANCE.md), so this says whether the step's ratio is decided by
//! the GEMMs or by everything around them.

use std::path::Path;
use std::process::Command;

use anyhow::Context;
use candle_core::{Device, Tensor};
use serde_json::{json, Value};

use super::harness::time_runs;
use crate::model::kernels::autograd::{product, Product};
use crate::model::ModelConfig;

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

/// Times every shape (best of `runs`, after a warm-up) and, with `peer` (python, script, threads),
/// the PyTorch products of the same operands after checking that they agree with candle's.
pub(crate) fn bench(
    cfg: &ModelConfig,
    batch: usize,
    runs: usize,
    peer: Option<(&Path, &Path, usize)>,
    dev: &Device,
) -> anyhow::Result<Value> {
    anyhow::ensure!(
        dev.is_cpu(),
        "the gemm item times the CPU kernels; run it without --device cuda"
    );
    let shapes = step_shapes(cfg, batch);
    let mut items = Vec::new();
    let mut outputs = Vec::new();
    for (i, s) in shapes.iter().enumerate() {
        let a = operand(s.m * s.k, 0);
        let b = operand(s.n * s.k, 1);
        let times = time_runs(dev, runs.max(5), || {
            Ok(product(s.kind, &a, &b, s.m, s.n, s.k).map(|_| ())?)
        })?;
        let best = times.iter().copied().fold(f64::INFINITY, f64::min);
        let out = product(s.kind, &a, &b, s.m, s.n, s.k)?;
        outputs.push((format!("out{i}"), Tensor::from_vec(out, (s.m, s.n), dev)?));
        items.push(json!({
            "name": s.name, "kind": s.kind_name(), "m": s.m, "n": s.n, "k": s.k,
            "best_s": best, "gflops": s.flops() / best / 1e9,
        }));
    }
    let mut report = json!({ "batch": batch, "items": items });
    if let Some((python, script, threads)) = peer {
        let t = run_peer(python, script, &report, &outputs, runs, threads)?;
        if let (Some(cs), Some(ts)) = (report["items"].as_array_mut(), t["items"].as_array()) {
            for (c, tt) in cs.iter_mut().zip(ts) {
                if let (Some(cb), Some(tb)) = (c["best_s"].as_f64(), tt["best_s"].as_f64()) {
                    c["torch_gflops"] = tt["gflops"].clone();
                    c["ratio"] = json!(cb / tb);
                }
            }
        }
        // Over all shapes: the summed candle times over the summed PyTorch times, where both timed all.
        let pairs: Vec<(f64, f64)> = report["items"]
            .as_array()
            .into_iter()
            .flatten()
            .zip(t["items"].as_array().into_iter().flatten())
            .filter_map(|(c, tt)| Some((c["best_s"].as_f64()?, tt["best_s"].as_f64()?)))
            .collect();
        if pairs.len() == shapes.len() {
            let (ct, tt): (f64, f64) = pairs.iter().fold((0.0, 0.0), |(a, b), (c, t)| (a + c, b + t));
            report["ratio_of_sums"] = json!(ct / tt);
        }
        report["torch"] = t;
    }
    Ok(report)
}

fn run_peer(
    python: &Path,
    script: &Path,
    report: &Value,
    outputs: &[(String, Tensor)],
    runs: usize,
    threads: usize,
) -> anyhow::Result<Value> {
    let dir = std::env::temp_dir().join(format!("surgwam-bench-gemm-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let shapes = dir.join("shapes.json");
    std::fs::write(&shapes, serde_json::to_string_pretty(&report["items"])?)?;
    let expected = dir.join("candle_products.safetensors");
    super::reference::save_tensors(&expected, outputs)?;
    let out = dir.join("torch_gemm.json");
    eprintln!("running {} {} ...", python.display(), script.display());
    let status = Command::new(python)
        .arg(script)
        .arg("--shapes")
        .arg(&shapes)
        .arg("--check")
        .arg(&expected)
        .args(["--runs", &runs.max(5).to_string(), "--threads", &threads.to_string()])
        .arg("--json")
        .arg(&out)
        .stdout(std::process::Stdio::null())
        .status()
        .with_context(|| format!("cannot run {}", python.display()));
    let v = status.and_then(|status| super::torch::read_peer_report(&out, status));
    std::fs::remove_dir_all(&dir).ok();
    let v = v?;
    anyhow::ensure!(
        v["parity"]["ok"].as_bool() == Some(true),
        "the PyTorch products differ from candle's (max relative {}): nothing timed compares",
        v["parity"]["max_relative"]
    );
    Ok(v)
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
    }
}

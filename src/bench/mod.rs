//! `surgwam bench`: the performance harness, `surgwam bench export-reference`, the bundle and input
//! that tools/torch_reference.py checks and times, and `surgwam bench export-train`, the training
//! step that tools/torch_train_reference.py checks. See docs/PERFORMANCE.md.

pub mod encoder_block;
pub(crate) mod gemm;
pub(crate) mod harness;
pub(crate) mod ops;
pub(crate) mod peak;
pub mod reference;
pub(crate) mod serve;
mod torch;
pub mod train;

use std::path::PathBuf;

use anyhow::Context;
use candle_core::Device;
use serde_json::{json, Value};

use crate::model::ModelConfig;

pub(crate) const ITEMS: [&str; 11] = [
    "ops",
    "gemm",
    "ensemble",
    "encoder",
    "predictor",
    "decoder",
    "forecast",
    "stream",
    "matmul",
    "serve",
    "train",
];

/// Settings of the `surgwam bench` report (its flags live in the binary).
#[derive(Debug, Clone)]
pub struct BenchSettings {
    /// Model preset (random seeded weights): tiny or surgmotion-vitl.
    pub preset: String,
    /// Timed runs per item (after one warm-up run); the forecast p50/p95 are over these.
    pub runs: usize,
    /// Comma-separated items: encoder, predictor, decoder, forecast, stream, matmul, serve, train, and,
    /// not in the default, ops (the pieces of one encoder block, candle's ops against the kernels),
    /// gemm (the training step's matrix products, shape by shape) and ensemble (a forecast with one
    /// rollout against one with a 9-member rollout ensemble, in turn).
    pub what: Vec<String>,
    /// Seed of the weights and of the input.
    pub seed: u64,
    /// Compute threads for candle (sets RAYON_NUM_THREADS) and PyTorch; default: candle's default.
    pub threads: Option<usize>,
    /// Python with torch: also run tools/torch_reference.py on the same bundle and input (and, for
    /// the train item, tools/torch_train_reference.py on the same training step), check parity
    /// first, and print candle / PyTorch ratios.
    pub torch: Option<PathBuf>,
    /// The PyTorch reference script.
    pub torch_script: PathBuf,
    /// The PyTorch peer of the training step (the `train` item).
    pub torch_train_script: PathBuf,
    /// The PyTorch peer of the step's matrix products (the `gemm` item).
    pub torch_gemm_script: PathBuf,
    /// Batch size of the `train` item (default: configs/tiny-predictor.toml's for tiny, 1, the
    /// paper's, for other presets).
    pub train_batch: Option<usize>,
    /// Client concurrencies of the service throughput item.
    pub concurrency: Vec<usize>,
    /// Requests each client sends, per (concurrency, batching) setting.
    pub serve_requests: usize,
    /// frame_1.png .. frame_K.png and points.json: the service payload.
    pub examples: PathBuf,
    /// JSON report; default `runs/bench/bench-<preset>.json`.
    pub json: Option<PathBuf>,
    /// Matmul precision of the model items (`--dtype`).
    pub precision: crate::device::Precision,
}

/// `surgwam bench export-reference`: a seeded bundle, a fixed input and candle's outputs in `out`
/// for tools/torch_reference.py.
pub fn export_reference(out: &std::path::Path, preset: &str, seed: u64, device: &Device) -> anyhow::Result<()> {
    let cfg = ModelConfig::preset(preset)?;
    let bundle = reference::export(out, &cfg, seed, device)?;
    println!(
        "wrote {} (bundle), {} and {}",
        bundle.display(),
        out.join(reference::INPUT).display(),
        out.join(reference::CANDLE_OUTPUTS).display()
    );
    Ok(())
}

/// `surgwam bench export-train`: one seeded training step of the chunked predictor stage and
/// candle's result of it in `out`, for tools/torch_train_reference.py.
pub fn export_train(
    out: &std::path::Path,
    preset: &str,
    seed: u64,
    batch: Option<usize>,
    device: &Device,
) -> anyhow::Result<()> {
    let cfg = ModelConfig::preset(preset)?;
    let (tc, source) = train::recipe(&cfg.preset, batch)?;
    train::export_all(out, &cfg, &tc, seed, device)?;
    println!("wrote the {} training step ({source}) to {}", cfg.preset, out.display());
    Ok(())
}

/// `surgwam bench`: times the items of `o` and writes the JSON report.
pub fn bench(mut o: BenchSettings, device: &Device) -> anyhow::Result<()> {
    if let Some(n) = o.threads {
        // Before the first candle op: rayon reads it when its pool starts.
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    }
    for w in &o.what {
        anyhow::ensure!(
            ITEMS.contains(&w.as_str()),
            "unknown item '{w}'; known: {}",
            ITEMS.join(", ")
        );
    }
    let on = |item: &str| o.what.iter().any(|w| w == item);
    anyhow::ensure!(
        o.precision == crate::device::Precision::F32 || (!on("train") && !on("serve")),
        "--dtype {}: the train item and the serve item are f32 only; time them without --dtype",
        o.precision.as_str()
    );
    let requested = o.precision;
    o.precision = o.precision.resolve(device);
    let threads = candle_core::utils::get_num_threads();
    let cfg = ModelConfig::preset(&o.preset)?;
    let (cpu, cpus) = peak::machine();
    // One thread a side against PyTorch: both on one CPU (before candle starts any thread, which
    // then inherits it), so the alternating sides see the same core.
    let pinned = match (threads, &o.torch) {
        (1, Some(_)) if device.is_cpu() => peak::pin_to_current_cpu(),
        _ => None,
    };
    if let Some(c) = pinned {
        eprintln!("pinned to CPU {c}, with the PyTorch peers of the train and gemm items");
    }
    let mut report = json!({
        "preset": cfg.preset, "runs": o.runs, "threads": threads, "seed": o.seed,
        "device": crate::device::describe(device), "precision": o.precision.as_str(),
        "precision_requested": requested.as_str(),
        "bf16_matmul": match requested {
            crate::device::Precision::Bf16 if device.is_cpu() => crate::model::kernels::bf16::path().name(),
            _ => "-",
        },
        "amx": if device.is_cpu() { crate::model::kernels::bf16::amx().name() } else { "-" },
        "machine": {"cpu": cpu, "cpus": cpus}, "pinned_cpu": pinned,
        "candle": {}, "memory": {},
    });
    let dev = device.clone();
    // The model items and the PyTorch inference peer need the seeded model; the train item builds
    // its own predictor and decoder, so `--what train` alone skips the (ViT-L: 1.2 GB) encoder.
    let model_items = ["encoder", "predictor", "decoder", "forecast", "stream", "matmul"];
    let inference_peer = o.torch.is_some() && model_items.iter().any(|i| on(i));
    let need_model = inference_peer || model_items[..5].iter().chain(&["serve"]).any(|i| on(i));
    let put = |report: &mut Value, key: &str, v: Value| {
        eprintln!("  {key}: {v}");
        report["candle"][key] = v;
    };
    let mut built = if need_model || on("ensemble") {
        eprintln!("building a seeded {} model ...", cfg.preset);
        let (model, vars) = reference::seeded_model(&cfg, o.seed, &dev)?;
        let model = match o.precision {
            crate::device::Precision::F32 => model,
            p => reference::reload_as(&cfg, &vars, p.matmul_dtype(), &dev)?,
        };
        let (frames, points) = reference::reference_input(&cfg, o.seed, &dev)?;
        report["memory"]["rss_model_mb"] = json!(peak::rss_mb());
        let x = harness::inputs(&model, frames, points)?;
        Some((model, vars, x))
    } else {
        None
    };
    let mut peak_gflops = None;
    if on("matmul") {
        let m = harness::matmul_peak(o.runs, &dev, o.precision)?;
        peak_gflops = m["gflops"].as_f64();
        put(&mut report, "matmul", m);
    }
    if let Some((model, _, x)) = &built {
        if on("encoder") {
            let v = harness::encoder(model, x, o.runs, peak_gflops)?;
            put(&mut report, "encoder", v);
        }
        if on("predictor") {
            put(&mut report, "predictor", harness::predictor(model, x, o.runs)?);
        }
        if on("decoder") {
            put(&mut report, "decoder", harness::decoder(model, x, o.runs)?);
        }
        if on("forecast") {
            put(&mut report, "forecast", harness::forecast(model, x, o.runs)?);
        }
    }
    if let (true, Some((model, _, x))) = (on("ensemble"), &mut built) {
        put(&mut report, "ensemble", harness::ensemble(model, x, o.runs)?);
    }
    if on("ops") {
        let v = ops::block_ops(&cfg.encoder, cfg.rollout.history, o.runs, &dev)?;
        put(&mut report, "ops", v);
    }
    if let Some((model, _, _)) = &built {
        if on("stream") {
            put(&mut report, "stream", harness::stream(model, o.seed, o.runs)?);
        }
        report["memory"]["peak_rss_after_forecast_mb"] = json!(peak::peak_rss_mb());
        if on("serve") {
            let v = serve::run(model, &o.examples, &o.concurrency, o.serve_requests)?;
            report["candle"]["serve"] = v;
        }
    }
    if on("gemm") {
        let batch = train::recipe(&cfg.preset, o.train_batch)?.0.batch_size;
        eprintln!(
            "matrix products of the {} training step (batch {batch}) ...",
            cfg.preset
        );
        let peer = o.torch.as_deref().map(|python| torch::Peer {
            python,
            script: &o.torch_gemm_script,
            threads,
            cpu: pinned,
        });
        put(&mut report, "gemm", gemm::bench(&cfg, batch, o.runs, peer, &dev)?);
    }
    if on("train") {
        eprintln!("training step of the chunked predictor ({}) ...", cfg.preset);
        let peer = o.torch.as_deref().map(|python| torch::Peer {
            python,
            script: &o.torch_train_script,
            threads,
            cpu: pinned,
        });
        let mut v = train::bench(&cfg, o.seed, o.runs, o.train_batch, peer, &dev)?;
        if let Some(t) = v.get_mut("torch").map(Value::take) {
            report["ratios"]["train"] = train::ratios(&v, &t);
            report["torch_train"] = t;
        }
        v.as_object_mut().map(|m| m.remove("torch"));
        eprintln!("  train: {v}");
        report["candle"]["train"] = v;
    }
    report["memory"]["peak_rss_mb"] = json!(peak::peak_rss_mb());
    if let (true, Some(python), Some((model, vars, x))) = (inference_peer, &o.torch, &built) {
        let t = torch::run(
            python,
            &o.torch_script,
            &cfg,
            vars,
            model,
            x,
            o.runs,
            threads,
            o.precision,
        )?;
        let train_ratios = report["ratios"]["train"].take();
        report["ratios"] = torch::ratios(&report["candle"], &t["bench"]);
        if !train_ratios.is_null() {
            report["ratios"]["train"] = train_ratios;
        }
        report["torch"] = t;
    }
    let path = o
        .json
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("runs/bench/bench-{}.json", cfg.preset)));
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    std::fs::write(&path, serde_json::to_string_pretty(&report)?)?;
    println!("{}", table(&report));
    println!("JSON report: {}", path.display());
    Ok(())
}

fn f(v: &Value) -> String {
    match v.as_f64() {
        Some(x) if x.abs() >= 100.0 => format!("{x:.0}"),
        Some(x) if x.abs() >= 1.0 => format!("{x:.3}"),
        Some(x) if x == 0.0 || x.abs() >= 1e-3 => format!("{x:.4}"),
        Some(x) => format!("{x:.2e}"),
        None => "-".into(),
    }
}

/// (label, path in the candle report, key in the PyTorch report, key in the ratios); "train" and
/// "serve" stand for their groups of rows.
const ROWS: [(&str, &str, &str, &str); 16] = [
    (
        "matmul 1024^3 peak at --dtype, GFLOP/s",
        "candle.matmul.gflops",
        "matmul_gflops",
        "",
    ),
    (
        "encoder per history step, s",
        "candle.encoder.per_step_s",
        "encoder_per_step_s",
        "encoder_per_step",
    ),
    (
        "encoder achieved GFLOP/s",
        "candle.encoder.gflops",
        "encoder_gflops",
        "",
    ),
    (
        "encoder fraction of matmul peak",
        "candle.encoder.fraction_of_matmul_peak",
        "",
        "",
    ),
    (
        "predictor per chunk, s",
        "candle.predictor.per_chunk_s",
        "predictor_per_chunk_s",
        "predictor_per_chunk",
    ),
    (
        "decoder per frame, s",
        "candle.decoder.per_frame_s",
        "decoder_per_frame_s",
        "decoder_per_frame",
    ),
    (
        "forecast p50, s",
        "candle.forecast.p50_s",
        "forecast_p50_s",
        "forecast_p50",
    ),
    (
        "forecast p95, s",
        "candle.forecast.p95_s",
        "forecast_p95_s",
        "forecast_p95",
    ),
    (
        "forecast, sliding window (step cache) p50, s",
        "candle.stream.p50_s",
        "forecast_p50_s",
        "stream_p50_vs_forecast_p50",
    ),
    (
        "forecast, sliding window p95, s",
        "candle.stream.p95_s",
        "forecast_p95_s",
        "stream_p95_vs_forecast_p95",
    ),
    (
        "sliding window vs cold forecast, max abs",
        "candle.stream.max_abs_vs_cold_forecast",
        "",
        "",
    ),
    ("train", "", "", ""),
    ("serve", "", "", ""),
    ("RSS with the model built, MiB", "memory.rss_model_mb", "", ""),
    (
        "peak RSS after model + forecast, MiB",
        "memory.peak_rss_after_forecast_mb",
        "",
        "",
    ),
    ("peak RSS of the whole run (VmHWM), MiB", "memory.peak_rss_mb", "", ""),
];

static NONE: Value = Value::Null;

/// The value at a dotted path; an empty path is no value.
fn at<'a>(v: &'a Value, path: &str) -> &'a Value {
    if path.is_empty() {
        return &NONE;
    }
    path.split('.').fold(v, |v, k| &v[k])
}

/// The human table: one row per number, with PyTorch and the ratio where measured.
pub(crate) fn table(r: &Value) -> String {
    let (t, q) = (&r["torch"]["bench"], &r["ratios"]);
    let mut out = format!(
        "surgwam bench: preset {}, {} threads, {} runs, {} ({} CPUs)\n{:<44} {:>12} {:>12} {:>14}\n",
        r["preset"].as_str().unwrap_or("?"),
        r["threads"],
        r["runs"],
        r["machine"]["cpu"].as_str().unwrap_or("?"),
        r["machine"]["cpus"],
        "item",
        "candle",
        "pytorch",
        "candle/pytorch"
    );
    if let Some(c) = r["pinned_cpu"].as_u64() {
        out.push_str(&format!(
            "pinned to CPU {c} (and the train and gemm items' PyTorch peers)\n"
        ));
    }
    let (ran, asked) = (r["precision"].as_str(), r["precision_requested"].as_str());
    if let (Some(ran), Some(asked)) = (ran, asked) {
        if ran != "f32" || asked != "f32" {
            let how = r["bf16_matmul"].as_str().unwrap_or("-");
            out.push_str(&format!("precision {ran} (--dtype {asked}; bf16 matmul: {how})\n"));
        }
    }
    let mut line = |name: &str, c: &Value, t: &Value, q: &Value| {
        if !c.is_null() || !t.is_null() || !q.is_null() {
            out.push_str(&format!("{name:<44} {:>12} {:>12} {:>14}\n", f(c), f(t), f(q)));
        }
    };
    let train = [
        ("train step (chunked predictor), s", "step_s"),
        ("  train: rollout (forward), s", "rollout_s"),
        ("  train: loss + decode, s", "loss_and_decode_s"),
        ("  train: backward, s", "backward_s"),
        ("  train: optimiser (clip + AdamW), s", "optimiser_s"),
        ("  train: peak RSS of the process so far, MiB", "peak_rss_mb"),
    ];
    for (label, c, tk, qk) in ROWS {
        if label == "train" {
            for (name, k) in train {
                let (c, t) = (&r["candle"]["train"][k], &r["torch_train"]["bench"][k]);
                let ratio = if k.ends_with("_s") {
                    &q["train"][k.trim_end_matches("_s")]
                } else {
                    &NONE
                };
                line(name, c, t, ratio);
            }
            // The two sides' steps alternate; each candle step over the PyTorch step beside it.
            let paired = &r["torch_train"]["paired_step_ratio_median"];
            line("  train: median of the paired step ratios", &NONE, &NONE, paired);
            continue;
        }
        if label != "serve" {
            line(label, at(r, c), at(t, tk), at(q, qk));
            continue;
        }
        for s in r["candle"]["serve"].as_array().into_iter().flatten() {
            let on = if s["batching"].as_bool() == Some(true) {
                "on"
            } else {
                "off"
            };
            let name = format!("serve req/s, batching {on}, concurrency {}", s["concurrency"]);
            line(&name, &s["throughput_rps"], &NONE, &NONE);
        }
    }
    for g in r["candle"]["gemm"]["items"].as_array().into_iter().flatten() {
        let name = format!(
            "gemm: {} [{}x{}x{}], GFLOP/s",
            g["name"].as_str().unwrap_or("?"),
            g["m"],
            g["k"],
            g["n"]
        );
        // The ratio is of times (candle / PyTorch), so below 1 candle is faster, as in every row.
        line(&name, &g["gflops"], &g["torch_gflops"], &g["ratio"]);
    }
    line(
        "gemm: all shapes, time candle / pytorch",
        &NONE,
        &NONE,
        &r["candle"]["gemm"]["ratio_of_sums"],
    );
    if let Some(worst) = r["candle"]["gemm"]["torch"]["parity"]["max_relative"].as_f64() {
        // The item refuses to report timings whose products differ, so this is always within it.
        out.push_str(&format!(
            "gemm parity candle vs PyTorch: max relative {} (L2 norm; within 1e-4)\n",
            f(&json!(worst))
        ));
    }
    for op in r["candle"]["ops"]["items"].as_array().into_iter().flatten() {
        let name = format!("ops: {}, s", op["op"].as_str().unwrap_or("?"));
        out.push_str(&format!(
            "{name:<44} {:>12} {:>12} {:>14}\n",
            f(&op["candle_s"]),
            "kernel",
            f(&op["kernel_s"])
        ));
    }
    if !r["candle"]["ops"].is_null() {
        out.push_str(&format!(
            "{:<44} {:>12} {:>12} {:>14}\n",
            "ops: one block (sum of the pieces), s",
            f(&r["candle"]["ops"]["block_candle_s"]),
            "kernel",
            f(&r["candle"]["ops"]["block_kernels_s"])
        ));
    }
    if let Some(ok) = r["torch"]["parity"]["ok"].as_bool() {
        let p = &r["torch"]["parity"];
        // bf16: the peer reports a bound relative to each output's largest magnitude.
        let (measured, bound) = match p["max_relative"].is_null() {
            true => (format!("max abs {}", f(&p["max_abs"])), f(&p["tolerance"]).to_string()),
            false => (
                format!("max relative {} (max abs {})", f(&p["max_relative"]), f(&p["max_abs"])),
                format!("{} relative", f(&p["tolerance"])),
            ),
        };
        out.push_str(&format!(
            "parity candle vs PyTorch: {measured} ({})\n",
            if ok {
                format!("within {bound}")
            } else {
                format!("NOT within {bound}: ratios compare different computations")
            }
        ));
    }
    if let Some(ok) = r["torch_train"]["parity"]["ok"].as_bool() {
        let p = &r["torch_train"]["parity"];
        out.push_str(&format!(
            "training step parity candle vs PyTorch (relative; tensors in the L2 norm): loss terms {}, \
             updated weights {}, gradients (AdamW m) {} ({})\n",
            f(&p["max_rel_terms"]),
            f(&p["max_rel_weights"]),
            f(&p["max_rel_moments"]),
            if ok { "within 1e-4" } else { "NOT within 1e-4" }
        ));
    }
    out
}

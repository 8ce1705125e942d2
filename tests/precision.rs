//! The bf16 matmul path (`WorldModel::load_as(.., DType::BF16)`, `--dtype bf16`) against f32: on the
//! seeded bench bundle (every output of both rollouts) and on the shipped model's example forecast.
//!
//! The bounds and why they are what they are: docs/PERFORMANCE.md, "bf16". bf16 keeps 8 significant
//! bits, so each product's inputs are rounded by up to 2^-9 (0.2 %) of their size; what reaches an
//! output is that rounding carried through the encoder, the predictor and the decoder.

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use surgwam::bench::reference;
use surgwam::model::{ModelConfig, WorldModel};

/// (max abs error, max abs error / max abs of the f32 value).
fn errors(f32_out: &Tensor, bf16_out: &Tensor) -> (f32, f32) {
    let a: Vec<f32> = f32_out.flatten_all().unwrap().to_vec1().unwrap();
    let b: Vec<f32> = bf16_out.flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(a.len(), b.len());
    let err = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
    let scale = a.iter().map(|x| x.abs()).fold(0f32, f32::max);
    (err, err / scale.max(f32::MIN_POSITIVE))
}

/// Bounds per output kind: relative to the largest f32 magnitude for latents; absolute for frames
/// (RGB in [0, 1]) and points (normalised coordinates). Measured on this bundle: latents 0.27-0.40 %,
/// frames 1.6e-3 to 1.8e-3, points 3.7e-5 to 1.1e-4; the bounds leave about five times that for other
/// machines' summation orders (a GPU's included).
fn bound(name: &str) -> (&'static str, f32) {
    if name.ends_with(".frames") {
        ("abs", 0.01)
    } else if name.ends_with(".points") {
        ("abs", 5e-4)
    } else {
        ("rel", 0.02)
    }
}

#[test]
fn bf16_matmuls_stay_near_f32_on_the_seeded_bundle() {
    let dir = std::env::temp_dir().join(format!("surgwam-precision-{}", std::process::id()));
    let cfg = ModelConfig::preset("tiny").unwrap();
    let bundle_dir = reference::export(&dir, &cfg, 0, &Device::Cpu).unwrap();
    let input = candle_core::safetensors::load(dir.join(reference::INPUT), &Device::Cpu).unwrap();
    let run = |dtype| {
        let model = WorldModel::load_as(&bundle_dir, None, &Device::Cpu, dtype).unwrap();
        reference::outputs(&model, &input["frames"], &input["points"]).unwrap()
    };
    let (full, reduced) = (run(DType::F32), run(DType::BF16));
    std::fs::remove_dir_all(&dir).ok();
    assert_eq!(full.len(), 10);
    let mut report = Vec::new();
    let mut failed = Vec::new();
    let mut any_change = false;
    for ((name, a), (_, b)) in full.iter().zip(&reduced) {
        assert_eq!(b.dtype(), DType::F32, "{name}: outputs stay f32");
        let (abs, rel) = errors(a, b);
        any_change |= abs > 0.0;
        let (kind, limit) = bound(name);
        let measured = if kind == "abs" { abs } else { rel };
        report.push(format!(
            "{name}: max abs {abs:.3e}, relative {rel:.3e} (bound: {kind} {limit})"
        ));
        if !measured.is_finite() || measured > limit {
            failed.push(name.clone());
        }
    }
    eprintln!("{}", report.join("\n"));
    assert!(
        any_change,
        "bf16 changed nothing: the reduced-precision path did not run"
    );
    assert!(
        failed.is_empty(),
        "beyond their bounds: {failed:?}\n{}",
        report.join("\n")
    );
}

/// The shipped model's chunked and one-shot forecast of examples/, f32 against bf16: points within
/// 0.25 px of the 480 x 270 frame, frames within 0.03 of the RGB range (measured: 0.03-0.04 px and
/// 0.005-0.006).
#[test]
fn bf16_forecast_of_the_shipped_model_stays_near_f32() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let frames: Vec<Tensor> = (1..=5)
        .map(|i| {
            let img = image::open(root.join(format!("examples/frame_{i}.png"))).unwrap();
            let img = img
                .resize_exact(128, 128, image::imageops::FilterType::Triangle)
                .to_rgb8();
            let v: Vec<f32> = img.into_raw().iter().map(|&b| b as f32 / 255.0).collect();
            Tensor::from_vec(v, (128, 128, 3), &Device::Cpu)
                .unwrap()
                .permute((2, 0, 1))
                .unwrap()
        })
        .collect();
    let frames = Tensor::stack(&frames, 0)
        .unwrap()
        .unsqueeze(0)
        .unwrap()
        .contiguous()
        .unwrap();
    let points: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("examples/points.json")).unwrap()).unwrap();
    let pts: Vec<f32> = points
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|p| {
            [
                p[0].as_f64().unwrap() as f32 / 480.0,
                p[1].as_f64().unwrap() as f32 / 270.0,
            ]
        })
        .collect();
    let points = Tensor::from_vec(pts, (1, 5, 2), &Device::Cpu).unwrap();
    let forecast = |dtype, mode| {
        let model = WorldModel::load_as(&root.join("weights"), None, &Device::Cpu, dtype).unwrap();
        model.forecast(&frames, &points, mode, 15, true).unwrap()
    };
    for mode in [
        surgwam::model::RolloutMode::Chunked,
        surgwam::model::RolloutMode::Oneshot,
    ] {
        let (a, b) = (forecast(DType::F32, mode), forecast(DType::BF16, mode));
        let pa: Vec<Vec<f32>> = a.points().squeeze(0).unwrap().to_vec2().unwrap();
        let pb: Vec<Vec<f32>> = b.points().squeeze(0).unwrap().to_vec2().unwrap();
        let px = pa
            .iter()
            .zip(&pb)
            .map(|(p, q)| ((p[0] - q[0]).abs() * 480.0).max((p[1] - q[1]).abs() * 270.0))
            .fold(0f32, f32::max);
        let (frame_abs, _) = errors(a.frames.as_ref().unwrap(), b.frames.as_ref().unwrap());
        eprintln!("{}: points {px:.3} px, frames max abs {frame_abs:.4}", mode.as_str());
        assert!(px <= 0.25, "{}: bf16 points {px} px from f32", mode.as_str());
        assert!(frame_abs <= 0.03, "{}: bf16 frames {frame_abs} from f32", mode.as_str());
    }
}

/// `surgwam forecast --dtype bf16` runs the bf16 path end to end and lands near `--dtype f32`; on a
/// CPU without bf16 matmul units, where it says that f32 runs, it gives the f32 trajectory exactly,
/// and `SURGWAM_BF16=emulate` runs bf16 there anyway.
#[test]
fn forecast_flag_selects_the_precision() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let run = |dtype: &str, emulate: bool| -> (Vec<[f64; 2]>, String) {
        let out = std::env::temp_dir().join(format!(
            "surgwam-precision-cli-{}-{dtype}-{emulate}",
            std::process::id()
        ));
        let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_surgwam"));
        if emulate {
            cmd.env("SURGWAM_BF16", "emulate");
        } else {
            cmd.env_remove("SURGWAM_BF16");
        }
        let status = cmd
            .args(["forecast", "--dtype", dtype, "--weights"])
            .arg(root.join("weights"))
            .arg("--points")
            .arg(root.join("examples/points.json"))
            .arg("--out")
            .arg(&out)
            .arg("--frames")
            .args((1..=5).map(|i| root.join(format!("examples/frame_{i}.png"))))
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&status.stderr).into_owned();
        assert!(status.status.success(), "{stderr}");
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("trajectory.json")).unwrap()).unwrap();
        std::fs::remove_dir_all(&out).ok();
        let points = json["trajectory"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| [p["x"].as_f64().unwrap(), p["y"].as_f64().unwrap()])
            .collect();
        (points, stderr)
    };
    let worst = |a: &[[f64; 2]], b: &[[f64; 2]]| {
        a.iter()
            .zip(b)
            .map(|(a, b)| (a[0] - b[0]).abs().max((a[1] - b[1]).abs()))
            .fold(0f64, f64::max)
    };
    let (full, _) = run("f32", false);
    assert_eq!(full.len(), 15);
    // Emulated or on the kernel, bf16 really runs: near f32, not equal to it.
    let (reduced, _) = run("bf16", true);
    let off = worst(&full, &reduced);
    assert!(
        off > 0.0,
        "--dtype bf16 gave the f32 trajectory bit for bit: the flag did nothing"
    );
    assert!(off <= 0.25, "--dtype bf16 trajectory {off} px from f32");
    // Without emulation: f32 exactly where the binary says it fell back, bf16 where it did not.
    let (plain, stderr) = run("bf16", false);
    if stderr.contains("so f32 runs") {
        assert_eq!(plain, full, "said f32 runs, but the trajectory is not f32's");
    } else {
        assert_eq!(plain, reduced, "no fallback announced, yet not the bf16 trajectory");
    }
}

/// The latent cache keeps bf16 and f32 encodings apart, and an f32 key is written as before there
/// was a choice (so existing f32 entries keep their names).
#[test]
fn latent_cache_entries_are_keyed_by_precision() {
    use surgwam::data::synth::{self, SynthConfig};
    use surgwam::data::{Dataset, LatentCache, Split};
    let base = std::env::temp_dir().join(format!("surgwam-precision-cache-{}", std::process::id()));
    let data = base.join("data");
    let cfg = SynthConfig {
        clips: 3,
        seed: 5,
        width: 64,
        height: 36,
        frame_steps: vec![1],
        threads: 2,
    };
    synth::generate(&cfg, &data).unwrap();
    let mcfg = ModelConfig::preset("tiny").unwrap();
    let bundle_dir = reference::export(&base.join("bundle"), &mcfg, 0, &Device::Cpu).unwrap();
    let ds = Dataset::open(&data, Split::All, mcfg.encoder.image_size).unwrap();
    let root = base.join("cache");
    let open = |dtype| {
        let model = WorldModel::load_as(&bundle_dir, None, &Device::Cpu, dtype).unwrap();
        LatentCache::open_or_build(&root, &ds, &model, "hash-a", &Device::Cpu).unwrap()
    };
    let (full, reduced) = (open(DType::F32), open(DType::BF16));
    assert_ne!(
        full.dir(),
        reduced.dir(),
        "bf16 latents must not be served for f32 and back"
    );
    let key = |c: &LatentCache| std::fs::read_to_string(c.dir().join("key.json")).unwrap();
    assert!(!key(&full).contains("matmul_precision"), "{}", key(&full));
    assert!(
        key(&reduced).contains("\"matmul_precision\":\"bf16\"")
            || key(&reduced).contains("\"matmul_precision\": \"bf16\""),
        "{}",
        key(&reduced)
    );
    let a = full.get(0).unwrap().mid;
    let b = reduced.get(0).unwrap().mid;
    assert!(
        a.sub(&b)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
            > 0.0
    );
    std::fs::remove_dir_all(&base).ok();
}

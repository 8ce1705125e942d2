//! `surgwam eval` end to end: a tiny random model on a small synthetic set. Evaluations are shared
//! between tests (one per configuration) and run one at a time.

use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use clap::Parser;
use serde_json::Value;
use surgwam::data::layout::{HISTORY, TARGETS};
use surgwam::data::synth::{self, SynthConfig};
use surgwam::data::{Dataset, Split};
use surgwam::eval::cli::EvalArgs;
use surgwam::eval::run::{evaluate, load_original, LPIPS_UNAVAILABLE};
use surgwam::eval::{outputs, table, ImageF32, SEGMENTS};
use surgwam::model::{ModelConfig, WorldModel};

const LPIPS_FIXTURE: &str = "tests/fixtures/metrics/lpips_alex_random.safetensors";

struct Fixture {
    root: PathBuf,
    data: PathBuf,
    /// Both predictors.
    full: PathBuf,
    /// No predictor_oneshot.safetensors.
    chunked_only: PathBuf,
}

static HEAVY: Mutex<()> = Mutex::new(());

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let _g = HEAVY.lock().unwrap_or_else(|e| e.into_inner());
        // Under target/: replaced by the next run, kept for inspection until then.
        let root = Path::new(env!("CARGO_TARGET_TMPDIR")).join("eval-pipeline");
        std::fs::remove_dir_all(&root).ok();
        std::fs::create_dir_all(&root).unwrap();
        let data = root.join("data");
        let cfg = SynthConfig {
            clips: 12,
            seed: 1,
            width: 160,
            height: 90,
            threads: 1,
            ..Default::default()
        };
        synth::generate(&cfg, &data).unwrap();
        let mcfg = ModelConfig::tiny();
        let (_, vars) = WorldModel::random(&mcfg, &candle_core::Device::Cpu).unwrap();
        let (full, chunked_only) = (root.join("bundle"), root.join("bundle-chunked"));
        for (dir, oneshot) in [(&full, true), (&chunked_only, false)] {
            std::fs::create_dir_all(dir).unwrap();
            std::fs::write(dir.join("config.toml"), mcfg.to_toml_string().unwrap()).unwrap();
            vars.encoder.save(dir.join("encoder.safetensors")).unwrap();
            vars.decoder.save(dir.join("decoder.safetensors")).unwrap();
            vars.chunked.save(dir.join("predictor_chunked.safetensors")).unwrap();
            if oneshot {
                vars.oneshot.save(dir.join("predictor_oneshot.safetensors")).unwrap();
            }
        }
        Fixture {
            root,
            data,
            full,
            chunked_only,
        }
    })
}

struct Run {
    out: PathBuf,
    text: String,
    results: Value,
}

fn eval_run(name: &str, bundle: &Path, extra: &[&str]) -> Run {
    let _g = HEAVY.lock().unwrap_or_else(|e| e.into_inner());
    let f = fixture();
    let out = f.root.join(name);
    let mut argv: Vec<String> = ["eval", "--data", f.data.to_str().unwrap(), "--split", "test", "--quiet"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    argv.extend(["--weights".into(), bundle.display().to_string()]);
    argv.extend(["--out".into(), out.display().to_string()]);
    argv.extend(extra.iter().map(|s| s.to_string()));
    let args = EvalArgs::try_parse_from(&argv).unwrap();
    let eval = evaluate(&args, &out).unwrap();
    outputs::write_all(&eval, &out).unwrap();
    let text = table::render_text(&eval);
    println!("{text}\nwall time {:.2} s for {} clips", eval.wall_s, eval.clips.len());
    let results = serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    Run { out, text, results }
}

/// Full bundle, no LPIPS weights, model resolution.
fn default_run() -> &'static Run {
    static R: OnceLock<Run> = OnceLock::new();
    R.get_or_init(|| {
        // Without --lpips the default weights file would be used if someone made it; keep LPIPS off then.
        let default_exists = Path::new(surgwam::eval::lpips::DEFAULT_WEIGHTS).exists();
        eval_run(
            "default",
            &fixture().full,
            if default_exists { &["--no-lpips"] } else { &[] },
        )
    })
}

/// Chunked-only bundle, fixture LPIPS weights, original resolution, two clips.
fn lpips_run() -> &'static Run {
    static R: OnceLock<Run> = OnceLock::new();
    R.get_or_init(|| {
        eval_run(
            "lpips-original",
            &fixture().chunked_only,
            &[
                "--lpips",
                LPIPS_FIXTURE,
                "--score-at",
                "original",
                "--max-clips",
                "2",
                "--figure-clips",
                "2",
            ],
        )
    })
}

fn test_split() -> Dataset {
    Dataset::open(&fixture().data, Split::Test, ModelConfig::tiny().encoder.image_size).unwrap()
}

fn num(v: &Value, path: &[&str]) -> f64 {
    let mut x = v;
    for p in path {
        x = &x[*p];
    }
    x.as_f64().unwrap_or_else(|| panic!("{path:?} is not a number: {x}"))
}

const ROWS: [&str; 6] = [
    "Chunked rollout",
    "Direct one-shot prediction",
    "Constant velocity (clipped)",
    "Copy last point",
    "Last observed frame",
    "Decoded last latent",
];

/// The lines of the printed Table 1 (between its title and the next blank line), rules removed.
fn table1_lines(text: &str) -> Vec<&str> {
    let start = text.find("Table 1: segments\n").expect("Table 1 is printed") + "Table 1: segments\n".len();
    text[start..]
        .lines()
        .take_while(|l| !l.is_empty())
        .filter(|l| !l.starts_with("---"))
        .collect()
}

#[test]
fn end_to_end_writes_every_output_file() {
    let r = default_run();
    let ds = test_split();
    assert!(ds.len() >= 2, "the synthetic test split is too small: {}", ds.len());
    for name in [
        "table.md",
        "results.json",
        "results.csv",
        "results_by_difficulty.csv",
        "predictions.json",
        "figure_qualitative.png",
    ] {
        assert!(r.out.join(name).is_file(), "{name} is missing");
    }
    for m in [
        "psnr",
        "ssim",
        "ade_px",
        "fde_px",
        "ade_norm",
        "fde_norm",
        "frechet_px",
        "hausdorff_px",
        "path_length_error_px",
    ] {
        assert!(r.out.join(format!("plot_{m}.png")).is_file(), "plot_{m}.png is missing");
    }
    assert!(
        !r.out.join("plot_lpips.png").exists(),
        "an LPIPS plot without LPIPS weights"
    );
    let preds: Value = serde_json::from_str(&std::fs::read_to_string(r.out.join("predictions.json")).unwrap()).unwrap();
    let clips = preds["clips"].as_array().unwrap();
    assert_eq!(clips.len(), ds.len());
    for c in clips {
        for mode in ["chunked", "oneshot"] {
            let p = &c["predictions"][mode];
            assert_eq!(p["points_norm"].as_array().unwrap().len(), TARGETS);
            assert_eq!(p["points_px"].as_array().unwrap().len(), TARGETS);
            let frames = p["frames"].as_array().unwrap();
            assert_eq!(frames.len(), TARGETS);
            for (k, f) in frames.iter().enumerate() {
                let f = f.as_str().unwrap();
                assert!(f.ends_with(&format!("{mode}_t+{:02}.png", k + 1)), "{f}");
                let img = image::open(r.out.join(f)).unwrap();
                assert_eq!(img.width() as usize, ModelConfig::tiny().encoder.image_size);
            }
        }
        assert!(r
            .out
            .join(c["predictions"]["decoded_last_latent"]["frames"][0].as_str().unwrap())
            .is_file());
        assert_eq!(c["truth"]["points_px"].as_array().unwrap().len(), TARGETS);
    }
    let fig = image::open(r.out.join("figure_qualitative.png")).unwrap();
    assert!(
        fig.width() > 5 * 256 && fig.height() > 3 * 100,
        "{}x{}",
        fig.width(),
        fig.height()
    );
    let csv = std::fs::read_to_string(r.out.join("results.csv")).unwrap();
    assert!(csv.starts_with("setting,segment,metric,value\n"));
    assert!(csv.contains("\nchunked,t+1:3,psnr,") && csv.contains("\ncopy_last,h15,ade_px,"));
    assert!(csv.contains("\nchunked,t+1:3,lpips,unavailable\n"));
    assert!(
        !csv.contains("copy_last,t+1:3,psnr"),
        "a trajectory baseline has an image metric"
    );
    assert_eq!(num(&r.results, &["dataset", "clips_evaluated"]) as usize, ds.len());
    assert!(
        r.results["model"]["weights_sha256"]["predictor_oneshot.safetensors"]
            .as_str()
            .unwrap()
            .len()
            == 64
    );
    for row in ["chunked", "oneshot"] {
        assert_eq!(r.results["curves"][row]["ade_px"].as_array().unwrap().len(), TARGETS);
        // The horizon-15 curve point is the h15 cell.
        let c15 = r.results["curves"][row]["ade_px"][TARGETS - 1].as_f64().unwrap();
        assert!((c15 - num(&r.results, &["horizons", row, "h15", "ade_px"])).abs() < 1e-12);
    }
    let diff = r.results["by_difficulty"].as_object().unwrap();
    let n: u64 = diff.values().map(|d| d["clips"].as_u64().unwrap()).sum();
    assert_eq!(n as usize, ds.len());
}

#[test]
fn table_has_the_rows_and_segments_of_table_1() {
    let r = default_run();
    let lines = table1_lines(&r.text);
    let header: Vec<&str> = lines[0].split("  ").map(str::trim).filter(|s| !s.is_empty()).collect();
    assert_eq!(
        header,
        ["Setting", "Segment", "PSNR ↑", "SSIM ↑", "LPIPS ↓", "ADE ↓", "FDE ↓"]
    );
    let body = &lines[1..];
    assert_eq!(body.len(), ROWS.len() * SEGMENTS.len(), "{}", r.text);
    for (i, line) in body.iter().enumerate() {
        let (row, seg) = (i / SEGMENTS.len(), i % SEGMENTS.len());
        if seg == 0 {
            assert!(line.starts_with(ROWS[row]), "row {i}: {line}");
        }
        let cells: Vec<&str> = line.split_whitespace().collect();
        let n = cells.len();
        assert!(cells.contains(&SEGMENTS[seg].label), "row {i}: {line}");
        let (images, traj) = (row != 2 && row != 3, row < 4);
        let lpips = if images { "unavailable" } else { "—" };
        assert_eq!(cells[n - 3], lpips, "LPIPS without weights: {line}");
        for (c, has) in [(n - 5, images), (n - 4, images), (n - 2, traj), (n - 1, traj)] {
            if has {
                assert!(cells[c].parse::<f64>().unwrap().is_finite(), "row {i} col {c}: {line}");
            } else {
                assert_eq!(cells[c], "—", "row {i} col {c}: {line}");
            }
        }
    }
    assert!(r.text.contains(&format!("LPIPS: {LPIPS_UNAVAILABLE}")), "{}", r.text);
    assert!(r.text.contains("Horizons") && r.text.contains("h10") && r.text.contains("Difficulty"));
    let md = std::fs::read_to_string(r.out.join("table.md")).unwrap();
    assert!(md.contains("| Setting | Segment | PSNR ↑ | SSIM ↑ | LPIPS ↓ | ADE ↓ | FDE ↓ |"));
    assert!(md.contains(LPIPS_UNAVAILABLE));
    assert_eq!(r.results["definitions"]["lpips"]["status"], "unavailable");
    assert!(r.results["segments"]["chunked"]["t+1:3"]["lpips"].is_null());
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

fn image_of(t: &candle_core::Tensor) -> ImageF32 {
    ImageF32::from_tensor(t).unwrap()
}

fn psnr_f64(a: &ImageF32, b: &ImageF32) -> f64 {
    let mse = a
        .data
        .iter()
        .zip(&b.data)
        .map(|(&x, &y)| (x as f64 - y as f64).powi(2))
        .sum::<f64>()
        / a.data.len() as f64;
    10.0 * (1.0 / mse).log10()
}

/// Mean over clips of `per_clip` for a segment.
fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let v: Vec<f64> = v.collect();
    v.iter().sum::<f64>() / v.len() as f64
}

#[test]
fn baselines_equal_their_formulas() {
    let r = default_run();
    let ds = test_split();
    for seg in [SEGMENTS[1], SEGMENTS[4]] {
        let (mut cv_ade, mut cv_fde, mut last_ade) = (vec![], vec![], vec![]);
        for c in ds.clips() {
            let p = &c.points_px;
            let (w, h) = (c.original_size.0 as f64, c.original_size.1 as f64);
            let (p4, p5) = (p[HISTORY - 2], p[HISTORY - 1]);
            let steps: Vec<usize> = (seg.first..=seg.last).collect();
            let cv = |k: usize| {
                [
                    (p5[0] + k as f64 * (p5[0] - p4[0])).clamp(0.0, w),
                    (p5[1] + k as f64 * (p5[1] - p4[1])).clamp(0.0, h),
                ]
            };
            let truth = |k: usize| p[HISTORY - 1 + k];
            cv_ade.push(mean(steps.iter().map(|&k| dist(cv(k), truth(k)))));
            cv_fde.push(dist(cv(seg.last), truth(seg.last)));
            last_ade.push(mean(steps.iter().map(|&k| dist(p5, truth(k)))));
        }
        let got = |row: &str, m: &str| num(&r.results, &["segments", row, seg.label, m]);
        let want = [
            ("constant_velocity", "ade_px", mean(cv_ade.into_iter())),
            ("constant_velocity", "fde_px", mean(cv_fde.into_iter())),
            ("copy_last", "ade_px", mean(last_ade.into_iter())),
        ];
        for (row, m, want) in want {
            let g = got(row, m);
            assert!(
                (g - want).abs() <= 1e-9 * want.abs().max(1.0),
                "{row} {m} {}: {g} vs {want}",
                seg.label
            );
        }
    }
    // Last observed frame, at model resolution: anchor 5 against anchors 6..20.
    for seg in [SEGMENTS[0], SEGMENTS[3]] {
        let per_clip = (0..ds.len()).map(|i| {
            let s = ds.get(i).unwrap();
            let last = image_of(&s.frames.get(HISTORY - 1).unwrap());
            mean((seg.first..=seg.last).map(|k| psnr_f64(&last, &image_of(&s.frames.get(HISTORY - 1 + k).unwrap()))))
        });
        let want = mean(per_clip);
        let g = num(&r.results, &["segments", "last_frame", seg.label, "psnr"]);
        assert!((g - want).abs() < 1e-6, "last-frame PSNR {}: {g} vs {want}", seg.label);
    }
}

#[test]
fn lpips_is_a_number_with_fixture_weights_and_missing_predictor_is_reported() {
    let r = lpips_run();
    let lines = table1_lines(&r.text);
    assert_eq!(lines.len() - 1, ROWS.len() * SEGMENTS.len(), "{}", r.text);
    for (i, line) in lines[1..].iter().enumerate() {
        let cells: Vec<&str> = line.split_whitespace().collect();
        let lpips = cells[cells.len() - 3];
        match i / SEGMENTS.len() {
            0 | 4 | 5 => assert!(lpips.parse::<f64>().unwrap() > 0.0, "{line}"),
            1 => assert!(cells[cells.len() - 5..].iter().all(|c| *c == "unavailable"), "{line}"),
            _ => assert_eq!(lpips, "—", "{line}"),
        }
    }
    assert!(!r.text.contains(LPIPS_UNAVAILABLE));
    assert!(
        r.text
            .contains("Direct one-shot prediction: unavailable (the bundle has no predictor_oneshot.safetensors)"),
        "{}",
        r.text
    );
    assert_eq!(r.results["rows"][1]["status"], "unavailable");
    assert!(r.results["segments"]["oneshot"]["t+1:3"]["ade_px"].is_null());
    let l = num(&r.results, &["segments", "chunked", "t+1:3", "lpips"]);
    assert!(l.is_finite() && l > 0.0);
    assert!(r.out.join("plot_lpips.png").is_file());
    // --score-at original: the last-frame baseline scored against the original frame files.
    let ds = test_split();
    let seg = SEGMENTS[2];
    let want = mean((0..2).map(|i| {
        let f = &ds.clips()[i].anchor_frames;
        let last = load_original(&f[HISTORY - 1]).unwrap();
        assert_eq!((last.width, last.height), (160, 90));
        mean((seg.first..=seg.last).map(|k| psnr_f64(&last, &load_original(&f[HISTORY - 1 + k]).unwrap())))
    }));
    let g = num(&r.results, &["segments", "last_frame", seg.label, "psnr"]);
    assert!((g - want).abs() < 1e-6, "{g} vs {want}");
    assert_eq!(r.results["definitions"]["score_at"], "original");
}

#[test]
fn cached_latents_give_the_same_forecasts() {
    let base = default_run();
    let cache = fixture().root.join("cache");
    let r = eval_run(
        "cached",
        &fixture().full,
        &[
            "--cache",
            cache.to_str().unwrap(),
            "--max-clips",
            "2",
            "--modes",
            "chunked",
            "--figure-clips",
            "0",
        ],
    );
    assert!(r.results["dataset"]["latent_cache"]
        .as_str()
        .unwrap()
        .starts_with(cache.to_str().unwrap()));
    assert_eq!(
        r.results["rows"].as_array().unwrap().len(),
        5,
        "oneshot was not requested"
    );
    assert!(!r.out.join("figure_qualitative.png").exists());
    let read = |run: &Run| -> Value {
        serde_json::from_str(&std::fs::read_to_string(run.out.join("predictions.json")).unwrap()).unwrap()
    };
    let (a, b) = (read(base), read(&r));
    for i in 0..2 {
        let pa = a["clips"][i]["predictions"]["chunked"]["points_norm"]
            .as_array()
            .unwrap();
        let pb = b["clips"][i]["predictions"]["chunked"]["points_norm"]
            .as_array()
            .unwrap();
        for (x, y) in pa.iter().zip(pb) {
            for c in 0..2 {
                let (x, y) = (x[c].as_f64().unwrap(), y[c].as_f64().unwrap());
                assert!((x - y).abs() < 1e-5, "clip {i}: {x} vs {y}");
            }
        }
    }
}

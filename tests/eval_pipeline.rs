//! `surgwam eval` end to end: a tiny random model on a small synthetic set. Evaluations are shared
//! between tests (one per configuration) and run one at a time.

mod common;

use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use serde_json::Value;
use surgwam::data::layout::{HISTORY, TARGETS};
use surgwam::data::synth::{self, SynthConfig};
use surgwam::data::{Dataset, Split};
use surgwam::eval::baselines::NeighbourBaseline;
use surgwam::eval::results::LPIPS_UNAVAILABLE;
use surgwam::eval::run::{fit_neighbours, load_original};
use surgwam::eval::{outputs, ImageF32, SEGMENTS};
use surgwam::model::{ModelConfig, RolloutMode, WorldModel};

const LPIPS_FIXTURE: &str = "tests/fixtures/metrics/lpips_alex_random.safetensors";

struct Fixture {
    root: PathBuf,
    data: PathBuf,
    /// Both predictors.
    full: PathBuf,
    /// No predictor_oneshot.safetensors.
    chunked_only: PathBuf,
    /// No predictor_chunked.safetensors.
    oneshot_only: PathBuf,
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
        let (full, chunked_only, oneshot_only) = (
            root.join("bundle"),
            root.join("bundle-chunked"),
            root.join("bundle-oneshot"),
        );
        for (dir, chunked, oneshot) in [
            (&full, true, true),
            (&chunked_only, true, false),
            (&oneshot_only, false, true),
        ] {
            std::fs::create_dir_all(dir).unwrap();
            std::fs::write(dir.join("config.toml"), mcfg.to_toml_string().unwrap()).unwrap();
            vars.encoder.save(dir.join("encoder.safetensors")).unwrap();
            vars.decoder.save(dir.join("decoder.safetensors")).unwrap();
            if chunked {
                vars.chunked.save(dir.join("predictor_chunked.safetensors")).unwrap();
            }
            if oneshot {
                vars.oneshot.save(dir.join("predictor_oneshot.safetensors")).unwrap();
            }
        }
        Fixture {
            root,
            data,
            full,
            chunked_only,
            oneshot_only,
        }
    })
}

struct Run {
    out: PathBuf,
    text: String,
    results: Value,
}

fn eval_run(name: &str, bundle: &Path, extra: &[&str]) -> Run {
    eval_run_on(name, &fixture().data, bundle, extra)
}

/// `eval_run` on another dataset root; `--split test` unless `extra` names a split.
fn eval_run_on(name: &str, data: &Path, bundle: &Path, extra: &[&str]) -> Run {
    let _g = HEAVY.lock().unwrap_or_else(|e| e.into_inner());
    let f = fixture();
    let out = f.root.join(name);
    let mut argv: Vec<String> = ["eval", "--data", data.to_str().unwrap(), "--quiet"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    if !extra.contains(&"--split") {
        argv.extend(["--split".into(), "test".into()]);
    }
    argv.extend(["--weights".into(), bundle.display().to_string()]);
    argv.extend(["--out".into(), out.display().to_string()]);
    argv.extend(extra.iter().map(|s| s.to_string()));
    let o = surgwam_cli(&argv);
    assert!(
        o.status.success(),
        "surgwam {argv:?} failed:\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let text = String::from_utf8(o.stdout).unwrap();
    println!("{text}\n{}", String::from_utf8_lossy(&o.stderr));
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

const ROWS: [&str; 8] = [
    "Chunked rollout",
    "Direct one-shot prediction",
    "Constant velocity (clipped)",
    "Copy last point",
    "Nearest neighbour (k=",
    "Model's trajectory prior alone",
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
        "trajectory_length_error_px",
        "path_length_error_from_p5_px",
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
        // Dataset files are absolute paths: predictions.json reads the same from any directory.
        for part in ["history", "truth"] {
            for f in c[part]["frames"].as_array().unwrap() {
                let p = Path::new(f.as_str().unwrap());
                assert!(p.is_absolute() && p.is_file(), "{part} frame {}", p.display());
            }
        }
        let last = c["predictions"]["last_frame"]["frames"][0].as_str().unwrap();
        assert!(Path::new(last).is_absolute(), "{last}");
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
        let (images, traj) = (!(2..=5).contains(&row), row < 6);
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
        // Copy-last does not move: the benchmark's trajectory length error is the true path's length
        // over the span, and the from-p5 variant adds the move from anchor 5 into the span.
        let (mut last_tle, mut last_ple) = (vec![], vec![]);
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
            let length = |pts: &[[f64; 2]]| pts.windows(2).map(|w| dist(w[0], w[1])).sum::<f64>();
            let span: Vec<[f64; 2]> = steps.iter().map(|&k| truth(k)).collect();
            last_tle.push(length(&span));
            last_ple.push(length(&[&[p5][..], &span[..]].concat()));
        }
        let got = |row: &str, m: &str| num(&r.results, &["segments", row, seg.label, m]);
        let want = [
            ("constant_velocity", "ade_px", mean(cv_ade.into_iter())),
            ("constant_velocity", "fde_px", mean(cv_fde.into_iter())),
            ("copy_last", "ade_px", mean(last_ade.into_iter())),
            ("copy_last", "trajectory_length_error_px", mean(last_tle.into_iter())),
            ("copy_last", "path_length_error_from_p5_px", mean(last_ple.into_iter())),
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
            0 | 6 | 7 => assert!(lpips.parse::<f64>().unwrap() > 0.0, "{line}"),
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
        7,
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

fn predictions(run: &Run) -> Value {
    serde_json::from_str(&std::fs::read_to_string(run.out.join("predictions.json")).unwrap()).unwrap()
}

fn points_of(v: &Value) -> Vec<[f64; 2]> {
    v.as_array()
        .unwrap_or_else(|| panic!("not a point list: {v}"))
        .iter()
        .map(|p| [p[0].as_f64().unwrap(), p[1].as_f64().unwrap()])
        .collect()
}

fn row_keys(results: &Value) -> Vec<String> {
    results["rows"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["key"].as_str().unwrap().to_string())
        .collect()
}

fn row_entry<'a>(results: &'a Value, key: &str) -> &'a Value {
    results["rows"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["key"] == key)
        .unwrap_or_else(|| panic!("no row {key}"))
}

/// The train split's normalised histories and futures, from the annotations.
type Paths = Vec<Vec<[f64; 2]>>;

fn train_points() -> (Paths, Paths) {
    let train = Dataset::open(&fixture().data, Split::Train, ModelConfig::tiny().encoder.image_size).unwrap();
    assert!(!train.is_empty(), "the synthetic train split is empty");
    train
        .clips()
        .iter()
        .map(|c| {
            let n = c.points_norm();
            (n[..HISTORY].to_vec(), n[HISTORY..].to_vec())
        })
        .unzip()
}

fn clip01(p: [f64; 2]) -> [f64; 2] {
    [p[0].clamp(0.0, 1.0), p[1].clamp(0.0, 1.0)]
}

#[test]
fn trajectory_prior_row_is_the_models_prior_without_its_residual() {
    // The fixture's tiny config keeps the paper's prior, constant velocity: p5 + j (p5 - p4) in
    // normalised coordinates, not clipped (the model rows' points are not clipped either).
    let r = default_run();
    let ds = test_split();
    let preds = predictions(r);
    let row = row_entry(&r.results, "trajectory_prior");
    assert_eq!(row["status"], "ok", "{row}");
    assert_eq!(
        (row["images"].as_bool(), row["trajectory"].as_bool()),
        (Some(false), Some(true))
    );
    assert_eq!(r.results["model"]["trajectory_prior"], "constant_velocity");
    for (i, clip) in ds.clips().iter().enumerate() {
        let n = clip.points_norm();
        let (p4, p5) = (n[HISTORY - 2], n[HISTORY - 1]);
        let got = points_of(&preds["clips"][i]["predictions"]["trajectory_prior"]["points_norm"]);
        assert_eq!(got.len(), TARGETS);
        for (j, g) in got.iter().enumerate() {
            let k = (j + 1) as f64;
            let want = [p5[0] + k * (p5[0] - p4[0]), p5[1] + k * (p5[1] - p4[1])];
            assert!(dist(*g, want) < 1e-5, "clip {i} step {j}: {g:?} vs {want:?}");
        }
        // It is a baseline, not a copy of the model: the random model's residuals are not zero.
        let chunked = points_of(&preds["clips"][i]["predictions"]["chunked"]["points_norm"]);
        assert!(chunked.iter().zip(&got).any(|(a, b)| dist(*a, *b) > 1e-6), "clip {i}");
    }
    assert!(
        r.text
            .contains("Model's trajectory prior alone: the model rows' constant velocity"),
        "{}",
        r.text
    );
}

#[test]
fn nearest_neighbour_row_is_the_train_split_fit() {
    let r = default_run();
    let ds = test_split();
    let (hist, fut) = train_points();
    let nb = NeighbourBaseline::fit(&hist, &fut, 8).unwrap();
    let k = 8.min(hist.len());
    let key = "nearest_neighbour";
    assert!(key.contains("neighbour"));
    let row = row_entry(&r.results, key);
    assert_eq!(row["status"], "ok", "{row}");
    assert_eq!(row["name"], format!("Nearest neighbour (k={k}, train split)"));
    assert_eq!(
        (row["images"].as_bool(), row["trajectory"].as_bool()),
        (Some(false), Some(true))
    );
    assert_eq!(
        num(&r.results, &["definitions", "nearest_neighbour", "train_clips"]) as usize,
        hist.len()
    );
    let preds = predictions(r);
    let mut moved = 0.0f64;
    let mut ade = Vec::new();
    for (i, c) in ds.clips().iter().enumerate() {
        let p = &preds["clips"][i]["predictions"][key];
        let got = points_of(&p["points_norm"]);
        let norm = c.points_norm();
        let want: Vec<[f64; 2]> = nb.predict(&norm[..HISTORY]).unwrap().into_iter().map(clip01).collect();
        assert_eq!(got.len(), TARGETS);
        for (g, w) in got.iter().zip(&want) {
            assert!(dist(*g, *w) < 1e-12, "clip {i}: {g:?} vs {w:?}");
            moved = moved.max(dist(*g, norm[HISTORY - 1]));
        }
        let px = points_of(&p["points_px"]);
        let (w, h) = (c.original_size.0 as f64, c.original_size.1 as f64);
        for (a, b) in px.iter().zip(&got) {
            assert!(dist(*a, [b[0] * w, b[1] * h]) < 1e-9);
        }
        let seg = SEGMENTS[4];
        ade.push(mean(
            (seg.first..=seg.last).map(|s| dist(px[s - 1], c.points_px[HISTORY - 1 + s])),
        ));
    }
    assert!(moved > 1e-4, "the neighbour forecast is copy-last");
    let g = num(&r.results, &["segments", key, SEGMENTS[4].label, "ade_px"]);
    let want = mean(ade.into_iter());
    assert!((g - want).abs() <= 1e-9 * want.max(1.0), "{g} vs {want}");
    assert!(
        r.results["segments"][key]["t+1:3"].get("psnr").is_none(),
        "an image metric on a trajectory row"
    );
    assert!(r.text.contains("fitted on the"), "{}", r.text);
}

/// A dataset root with the fixture's clips and only the test manifest (and `train.jsonl` if given).
fn root_without_train(name: &str, train: Option<&str>) -> PathBuf {
    let f = fixture();
    let root = f.root.join(name);
    std::fs::remove_dir_all(&root).ok();
    std::fs::create_dir_all(root.join("manifests")).unwrap();
    for e in std::fs::read_dir(&f.data).unwrap() {
        let e = e.unwrap();
        if e.file_name() != "manifests" {
            std::os::unix::fs::symlink(e.path(), root.join(e.file_name())).unwrap();
        }
    }
    std::fs::copy(f.data.join("manifests/test.jsonl"), root.join("manifests/test.jsonl")).unwrap();
    if let Some(text) = train {
        std::fs::write(root.join("manifests/train.jsonl"), text).unwrap();
    }
    root
}

#[test]
fn neighbour_row_is_unavailable_without_train_clips() {
    let size = ModelConfig::tiny().encoder.image_size;
    let missing = root_without_train("data-no-train", None);
    let err = fit_neighbours(&missing, 8, size).err().expect("no train manifest");
    assert!(
        err.contains("cannot read the train split") && err.contains("train.jsonl"),
        "{err}"
    );
    let empty = root_without_train("data-empty-train", Some(""));
    let err = fit_neighbours(&empty, 8, size).err().expect("empty train manifest");
    assert!(err.contains("has no clips"), "{err}");
    assert_eq!(
        fit_neighbours(&fixture().data, 8, size).unwrap().baseline.len(),
        train_points().0.len()
    );

    let r = eval_run_on(
        "no-train",
        &missing,
        &fixture().full,
        &[
            "--max-clips",
            "1",
            "--modes",
            "chunked",
            "--figure-clips",
            "0",
            "--no-lpips",
        ],
    );
    let row = row_entry(&r.results, "nearest_neighbour");
    assert_eq!(row["status"], "unavailable");
    assert!(row["reason"].as_str().unwrap().contains("train.jsonl"), "{row}");
    assert!(r.results["segments"]["nearest_neighbour"]["t+1:3"]["ade_px"].is_null());
    assert!(
        r.text
            .contains("Nearest neighbour (k=8, train split): unavailable (cannot read the train split"),
        "{}",
        r.text
    );
    let preds = predictions(&r);
    assert!(preds["clips"][0]["predictions"]["nearest_neighbour"]["unavailable"].is_string());
    // The other rows are unaffected.
    assert!(num(&r.results, &["segments", "copy_last", "t+1:3", "ade_px"]).is_finite());
}

#[test]
fn neighbour_leaves_an_evaluated_train_clip_out_of_its_own_neighbours() {
    let r = eval_run(
        "train-split",
        &fixture().full,
        &[
            "--split",
            "train",
            "--max-clips",
            "1",
            "--modes",
            "chunked",
            "--figure-clips",
            "0",
            "--no-lpips",
            "--neighbours",
            "1",
        ],
    );
    let (hist, fut) = train_points();
    assert!(hist.len() >= 2, "need two train clips");
    let nb = NeighbourBaseline::fit(&hist, &fut, 1).unwrap();
    let got = points_of(&predictions(&r)["clips"][0]["predictions"]["nearest_neighbour"]["points_norm"]);
    let want: Vec<_> = nb
        .predict_excluding(&hist[0], Some(0))
        .unwrap()
        .into_iter()
        .map(clip01)
        .collect();
    for (g, w) in got.iter().zip(&want) {
        assert!(dist(*g, *w) < 1e-12, "{g:?} vs {w:?}");
    }
    // With itself among the candidates, k = 1 would return the clip's own future.
    let own = nb.predict(&hist[0]).unwrap();
    assert!(own.iter().zip(&fut[0]).all(|(a, b)| dist(*a, *b) < 1e-12));
    assert!(
        got.iter().zip(&fut[0]).any(|(a, b)| dist(*a, *b) > 1e-6),
        "the clip was its own neighbour"
    );
    assert_eq!(
        num(&r.results, &["definitions", "nearest_neighbour", "left_out_own_clip"]),
        1.0
    );
    assert!(r.text.contains("left out of their own neighbours"), "{}", r.text);
}

const DIAGNOSIS_KEYS: [&str; 11] = [
    "chunked",
    "chunked_teacher_forced",
    "chunked_true_points",
    "chunked_true_latents",
    "decoder_ceiling",
    "constant_velocity",
    "copy_last",
    "nearest_neighbour",
    "trajectory_prior",
    "last_frame",
    "decoded_last_latent",
];

const DIAGNOSE_ARGS: [&str; 9] = [
    "--diagnose",
    "--max-clips",
    "2",
    "--modes",
    "chunked",
    "--figure-clips",
    "0",
    "--neighbours",
    "3",
];

fn diagnose_run() -> &'static Run {
    static R: OnceLock<Run> = OnceLock::new();
    R.get_or_init(|| {
        let mut a = DIAGNOSE_ARGS.to_vec();
        a.push("--no-lpips");
        eval_run("diagnose", &fixture().full, &a)
    })
}

#[test]
fn diagnosis_rows_are_listed_and_teacher_forcing_is_forwards_on_true_windows() {
    let r = diagnose_run();
    assert_eq!(row_keys(&r.results), DIAGNOSIS_KEYS);
    assert_eq!(r.results["definitions"]["diagnose"], true);
    let k = 3.min(train_points().0.len());
    for name in [
        "Chunked, teacher forced",
        "Chunked, true points fed back",
        "Chunked, true latents fed back",
        "Decoder ceiling",
        &format!("Nearest neighbour (k={k}, train split)"),
    ] {
        assert!(
            table1_lines(&r.text).iter().any(|l| l.starts_with(name)),
            "{name}:\n{}",
            r.text
        );
    }
    let md = std::fs::read_to_string(r.out.join("table.md")).unwrap();
    assert!(md.contains("| Chunked, teacher forced | t+1:3 |") && md.contains("| Decoder ceiling | t+1:3 |"));
    let ceiling = row_entry(&r.results, "decoder_ceiling");
    assert_eq!(
        (ceiling["images"].as_bool(), ceiling["trajectory"].as_bool()),
        (Some(true), Some(false))
    );
    assert!(r.results["segments"]["decoder_ceiling"]["t+1:3"]
        .get("ade_px")
        .is_none());
    for key in ["chunked_teacher_forced", "chunked_true_points", "chunked_true_latents"] {
        assert_eq!(row_entry(&r.results, key)["status"], "ok");
        assert!(num(&r.results, &["horizons", key, "h15", "ade_px"]).is_finite());
        assert!(num(&r.results, &["horizons", key, "h15", "psnr"]).is_finite());
    }
    let csv = std::fs::read_to_string(r.out.join("results.csv")).unwrap();
    assert!(csv.contains("\nchunked_true_latents,h5,fde_px,") && csv.contains("\ndecoder_ceiling,h15,ssim,"));

    // Independently: the model, the clips' 20 steps encoded by the causal rule (as the latent cache does).
    let dev = candle_core::Device::Cpu;
    let model = WorldModel::load(&fixture().full, None, &dev).unwrap();
    let p = model.predictor(RolloutMode::Chunked).unwrap();
    let ds = test_split();
    let preds = predictions(r);
    let c = model.cfg.rollout.chunk;
    let mut ceiling_psnr = [vec![], vec![]];
    for i in 0..2 {
        let s = ds.get(i).unwrap();
        let truth = model
            .encode_history(&s.frames.unsqueeze(0).unwrap(), &s.points_norm.unsqueeze(0).unwrap())
            .unwrap();
        let pr = &preds["clips"][i]["predictions"];
        let tf = points_of(&pr["chunked_teacher_forced"]["points_norm"]);
        for j in 0..TARGETS / c {
            let want: Vec<Vec<f32>> = p
                .forward(&truth.narrow_steps(j * c, HISTORY).unwrap())
                .unwrap()
                .points
                .get(0)
                .unwrap()
                .to_vec2()
                .unwrap();
            for (s, w) in want.iter().enumerate() {
                let g = tf[j * c + s];
                assert!(
                    dist(g, [w[0] as f64, w[1] as f64]) < 1e-4,
                    "clip {i} chunk {j}: {g:?} vs {w:?}"
                );
            }
        }
        // The first chunk sees only the history: every feedback row starts as the chunked rollout does.
        let closed = points_of(&pr["chunked"]["points_norm"]);
        for key in ["chunked_teacher_forced", "chunked_true_points", "chunked_true_latents"] {
            let got = points_of(&pr[key]["points_norm"]);
            assert!(got[..c].iter().zip(&closed).all(|(a, b)| dist(*a, *b) < 1e-12), "{key}");
            assert!(
                got[c..].iter().zip(&closed[c..]).any(|(a, b)| dist(*a, *b) > 1e-6),
                "{key} equals the closed loop after the first chunk"
            );
            assert_eq!(pr[key]["frames"].as_array().unwrap().len(), TARGETS);
        }
        let frames = pr["decoder_ceiling"]["frames"].as_array().unwrap();
        assert_eq!(frames.len(), TARGETS);
        assert!(r.out.join(frames[0].as_str().unwrap()).is_file());
        assert!(pr["decoder_ceiling"].get("points_norm").is_none());
        // Decoder ceiling: decode of the true future latents against the true frames.
        let dec = model
            .decode(&truth.narrow_steps(HISTORY, TARGETS).unwrap())
            .unwrap()
            .get(0)
            .unwrap();
        for (n, seg) in [SEGMENTS[0], SEGMENTS[4]].iter().enumerate() {
            ceiling_psnr[n].push(mean((seg.first..=seg.last).map(|k| {
                psnr_f64(
                    &image_of(&dec.get(k - 1).unwrap()),
                    &image_of(&s.frames.get(HISTORY - 1 + k).unwrap()),
                )
            })));
        }
    }
    for (n, seg) in [SEGMENTS[0], SEGMENTS[4]].iter().enumerate() {
        let want = mean(ceiling_psnr[n].iter().copied());
        let g = num(&r.results, &["segments", "decoder_ceiling", seg.label, "psnr"]);
        assert!(
            (g - want).abs() < 1e-3,
            "decoder ceiling PSNR {}: {g} vs {want}",
            seg.label
        );
    }
}

#[test]
fn diagnosis_rows_from_the_cache_match_the_encoded_ones() {
    let base = diagnose_run();
    let cache = fixture().root.join("cache");
    let mut a = DIAGNOSE_ARGS.to_vec();
    a.extend(["--no-lpips", "--cache", cache.to_str().unwrap()]);
    let r = eval_run("diagnose-cached", &fixture().full, &a);
    assert_eq!(row_keys(&r.results), DIAGNOSIS_KEYS);
    let (pa, pb) = (predictions(base), predictions(&r));
    for i in 0..2 {
        for key in ["chunked_teacher_forced", "chunked_true_points", "chunked_true_latents"] {
            let a = points_of(&pa["clips"][i]["predictions"][key]["points_norm"]);
            let b = points_of(&pb["clips"][i]["predictions"][key]["points_norm"]);
            assert!(a.iter().zip(&b).all(|(x, y)| dist(*x, *y) < 1e-4), "clip {i} {key}");
        }
    }
    for seg in ["t+1:3", "t+13:15"] {
        let (x, y) = (
            num(&base.results, &["segments", "decoder_ceiling", seg, "psnr"]),
            num(&r.results, &["segments", "decoder_ceiling", seg, "psnr"]),
        );
        assert!((x - y).abs() < 1e-3, "{seg}: {x} vs {y}");
    }
}

#[test]
fn diagnosis_rows_are_unavailable_without_a_chunked_predictor() {
    let r = eval_run(
        "diagnose-oneshot",
        &fixture().oneshot_only,
        &[
            "--diagnose",
            "--max-clips",
            "1",
            "--modes",
            "oneshot",
            "--figure-clips",
            "0",
            "--no-lpips",
        ],
    );
    let why = "the bundle has no predictor_chunked.safetensors";
    for (key, name) in [
        ("chunked_teacher_forced", "Chunked, teacher forced"),
        ("chunked_true_points", "Chunked, true points fed back"),
        ("chunked_true_latents", "Chunked, true latents fed back"),
    ] {
        let row = row_entry(&r.results, key);
        assert_eq!(
            (row["status"].as_str(), row["reason"].as_str()),
            (Some("unavailable"), Some(why))
        );
        assert!(r.text.contains(&format!("{name}: unavailable ({why})")), "{}", r.text);
        assert!(r.results["segments"][key]["t+1:3"]["psnr"].is_null());
    }
    // The ceiling needs only the encoder and the decoder.
    assert_eq!(row_entry(&r.results, "decoder_ceiling")["status"], "ok");
    assert!(num(&r.results, &["segments", "decoder_ceiling", "t+1:3", "psnr"]).is_finite());
    assert!(num(&r.results, &["segments", "oneshot", "t+1:3", "psnr"]).is_finite());
}

#[test]
fn a_frame_cut_short_is_refused_by_data_check_and_eval() {
    use surgwam::data::check::{check_dataset, FrameCheck};
    let f = fixture();
    let anchor = test_split().clips()[0].anchor_frames[HISTORY - 1].clone();
    let rel = anchor.strip_prefix(&f.data).unwrap().to_path_buf();
    for (name, format) in [
        ("data-cut-png", image::ImageFormat::Png),
        ("data-cut-jpeg", image::ImageFormat::Jpeg),
    ] {
        let root = f.root.join(name);
        std::fs::remove_dir_all(&root).ok();
        common::copy_dir(&f.data, &root);
        // The last history frame, re-encoded (the decoder guesses the format from the bytes) and
        // cut to half its bytes.
        let img = image::open(&anchor).unwrap();
        let mut bytes = std::io::Cursor::new(Vec::new());
        img.write_to(&mut bytes, format).unwrap();
        let bytes = bytes.into_inner();
        std::fs::write(root.join(&rel), &bytes[..bytes.len() / 2]).unwrap();

        let report = check_dataset(&root, FrameCheck::Decode);
        let hit = report
            .problems
            .iter()
            .find(|p| p.file.ends_with(&rel))
            .unwrap_or_else(|| panic!("{name}: data check passed a cut frame: {:?}", report.problems));
        assert!(hit.message.contains("cut short"), "{name}: {hit}");

        let _g = HEAVY.lock().unwrap_or_else(|e| e.into_inner());
        let out = f.root.join(format!("{name}-eval"));
        let argv = [
            "eval",
            "--data",
            root.to_str().unwrap(),
            "--split",
            "test",
            "--weights",
            f.full.to_str().unwrap(),
            "--no-lpips",
            "--quiet",
            "--max-clips",
            "1",
            "--out",
            out.to_str().unwrap(),
        ];
        let o = surgwam_cli(&argv);
        assert!(!o.status.success(), "{name}: eval ran on a cut frame");
        let msg = String::from_utf8_lossy(&o.stderr);
        assert!(
            msg.contains(rel.to_str().unwrap()) && msg.contains("cut short"),
            "{name}: {msg}"
        );
    }
}

#[test]
fn predictions_name_dataset_files_by_absolute_path_even_for_a_relative_data_root() {
    let f = fixture();
    let cwd = std::env::current_dir().unwrap();
    let Ok(relative) = f.data.strip_prefix(&cwd) else {
        eprintln!("skipped: the fixture is not below the working directory");
        return;
    };
    let r = eval_run_on(
        "relative-root",
        relative,
        &f.full,
        &[
            "--max-clips",
            "1",
            "--modes",
            "chunked",
            "--figure-clips",
            "0",
            "--no-lpips",
        ],
    );
    let c = &predictions(&r)["clips"][0];
    for part in ["history", "truth"] {
        for p in c[part]["frames"].as_array().unwrap() {
            let p = Path::new(p.as_str().unwrap());
            assert!(p.is_absolute() && p.is_file(), "{part} frame {}", p.display());
        }
    }
}

/// `--shard I/N` and `eval merge`: three shards, merged, give the files of one run, exactly; a missing,
/// doubled or foreign shard is refused with a message that says which.
#[test]
fn three_merged_shards_equal_a_single_run() {
    use surgwam::eval::shard::merge;
    let f = fixture();
    let common = ["--split", "all", "--max-clips", "7", "--no-lpips", "--diagnose"];
    let single = eval_run("shard-single", &f.full, &common);
    let mut dirs = Vec::new();
    let mut held = 0;
    for i in [2, 0, 1] {
        let shard = format!("{i}/3");
        let mut argv = common.to_vec();
        argv.extend(["--shard", shard.as_str()]);
        let r = eval_run(&format!("shard-{i}"), &f.full, &argv);
        assert!(r.out.join("shard.json").is_file());
        assert_eq!(r.results["dataset"]["shard"]["of_clips"], 7);
        held += r.results["dataset"]["clips_evaluated"].as_u64().unwrap();
        dirs.push(r.out);
    }
    assert_eq!(held, 7, "the shards hold every clip once");

    let out = f.root.join("shard-merged");
    let merged = merge(&dirs).unwrap();
    outputs::write_all(&merged, &out).unwrap();
    for file in ["table.md", "results.csv", "results_by_difficulty.csv"] {
        let a = std::fs::read_to_string(single.out.join(file)).unwrap();
        let b = std::fs::read_to_string(out.join(file)).unwrap();
        assert_eq!(a, b, "{file} of the merged run differs from the single run's");
    }
    let results: Value = serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    for key in [
        "segments",
        "horizons",
        "by_difficulty",
        "curves",
        "rows",
        "definitions",
        "model",
    ] {
        assert_eq!(results[key], single.results[key], "results.json {key}");
    }
    assert_eq!(results["dataset"]["clips_evaluated"], 7);
    assert!(!out.join("shard.json").exists(), "a merged run is not a shard");

    let err = |dirs: &[PathBuf]| format!("{:#}", merge(dirs).err().expect("merge must fail"));
    assert!(err(&dirs[..2]).contains("missing shard(s) 1/3"), "{}", err(&dirs[..2]));
    let doubled = [dirs[0].clone(), dirs[1].clone(), dirs[1].clone(), dirs[2].clone()];
    assert!(err(&doubled).contains("appears twice"), "{}", err(&doubled));
    let mut argv = common.to_vec();
    argv.extend(["--shard", "1/3", "--neighbours", "3"]);
    let foreign = eval_run("shard-foreign", &f.full, &argv).out;
    let mixed = [dirs[0].clone(), foreign, dirs[1].clone()];
    assert!(err(&mixed).contains("arguments differ"), "{}", err(&mixed));
    assert!(err(std::slice::from_ref(&single.out)).contains("surgwam eval --shard"));
}

#[test]
fn an_empty_shard_is_refused() {
    let f = fixture();
    let out = f.root.join("shard-empty");
    let o = surgwam_cli(&[
        "eval",
        "--data",
        f.data.to_str().unwrap(),
        "--weights",
        f.full.to_str().unwrap(),
        "--split",
        "all",
        "--max-clips",
        "2",
        "--shard",
        "0/3",
        "--quiet",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success(), "an empty shard must fail");
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("shard 0/3 of 2 clips is empty"), "{e}");
    let o = surgwam_cli(&["eval", "--data", "x", "--shard", "3/3"]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("--shard"), "{e}");
}

/// Runs the `surgwam` binary with `argv` (its first item the subcommand), as a user does.
fn surgwam_cli<S: AsRef<std::ffi::OsStr>>(argv: &[S]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_surgwam"))
        .args(argv)
        .env_remove("SURGWAM_WEIGHTS")
        .output()
        .expect("the surgwam binary runs")
}

#[test]
fn score_gives_back_the_evaluation_s_own_image_scores_from_its_predictions_folder() {
    let f = fixture();
    let r = eval_run(
        "score-at-original",
        &f.full,
        &[
            "--score-at",
            "original",
            "--no-lpips",
            "--max-clips",
            "2",
            "--modes",
            "chunked",
        ],
    );
    let json = r.out.join("score.json");
    let o = surgwam_cli(&[
        "score",
        "--predictions",
        r.out.to_str().unwrap(),
        "--ssim",
        "wang",
        "--resize",
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(report["schema"], "surgwam-score/1");
    assert_eq!(report["lpips"]["available"], false, "LPIPS must say unavailable, not 0");
    let means = report["means"].as_array().unwrap();
    // A curve's point k is the mean over steps 1..=k (a horizon), so its last point is over all 15.
    let all_steps = |values: &serde_json::Value| values[14].as_f64().unwrap();
    // The eval scores float frames; score reads the PNGs it wrote (8-bit), so the predicted rows agree
    // to rounding, and the last-frame row (the dataset's own files) exactly.
    for (row, tol_db, tol_ssim) in [
        ("chunked", 0.05, 2e-3),
        ("decoded_last_latent", 0.05, 2e-3),
        ("last_frame", 1e-9, 1e-12),
    ] {
        let m = means
            .iter()
            .find(|m| m["group"] == row)
            .unwrap_or_else(|| panic!("no {row} group in {means:?}"));
        assert_eq!(m["pairs"], 2 * 15, "{row}");
        let curve = &r.results["curves"][row];
        let (psnr, ssim) = (all_steps(&curve["psnr"]), all_steps(&curve["ssim"]));
        let (got_psnr, got_ssim) = (m["psnr"].as_f64().unwrap(), m["ssim"]["wang"].as_f64().unwrap());
        assert!(
            (got_psnr - psnr).abs() < tol_db,
            "{row}: PSNR {got_psnr} against the eval's {psnr}"
        );
        assert!(
            (got_ssim - ssim).abs() < tol_ssim,
            "{row}: SSIM {got_ssim} against the eval's {ssim}"
        );
    }
    // Without --resize the model-resolution PNGs do not match the original truth, and that is said.
    let o = surgwam_cli(&["score", "--predictions", r.out.to_str().unwrap(), "--ssim", "wang"]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && e.contains("--resize") && e.contains("chunked_t+01.png"),
        "{e}"
    );
}

#[test]
fn score_refuses_a_cut_image_and_a_prediction_without_a_truth_and_names_the_file() {
    let f = fixture();
    let dir = f.root.join("score-bad");
    let (pred, truth) = (dir.join("pred"), dir.join("truth"));
    std::fs::create_dir_all(&pred).unwrap();
    std::fs::create_dir_all(&truth).unwrap();
    let frame = test_split().clips()[0].anchor_frames[0].clone();
    let bytes = std::fs::read(&frame).unwrap();
    std::fs::write(truth.join("a.png"), &bytes).unwrap();
    std::fs::write(pred.join("a.png"), &bytes[..bytes.len() / 2]).unwrap();
    let o = surgwam_cli(&["score", pred.to_str().unwrap(), truth.to_str().unwrap()]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("a.png"), "a cut PNG was scored: {e}");
    std::fs::write(pred.join("a.png"), &bytes).unwrap();
    std::fs::write(pred.join("b.png"), &bytes).unwrap();
    let o = surgwam_cli(&["score", pred.to_str().unwrap(), truth.to_str().unwrap()]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("b.png"), "{e}");
    std::fs::remove_file(pred.join("b.png")).unwrap();
    let o = surgwam_cli(&["score", pred.to_str().unwrap(), truth.to_str().unwrap()]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success() && out.contains("inf"),
        "equal images: PSNR inf\n{out}"
    );
}

#[test]
fn skip_bad_clips_leaves_out_a_clip_without_annotation_and_one_with_a_cut_frame_and_lists_them() {
    let f = fixture();
    let clips = test_split().clips().to_vec();
    assert!(
        clips.len() >= 3,
        "the fixture's test split needs 3 clips, has {}",
        clips.len()
    );
    let root = f.root.join("data-bad-clips");
    std::fs::remove_dir_all(&root).ok();
    common::copy_dir(&f.data, &root);
    let rel = |p: &Path| p.strip_prefix(&f.data).unwrap().to_path_buf();
    // Clip 0 loses its annotation file; clip 1's first history frame is cut to half its bytes.
    let annotation = clips[0].anchor_frames[0]
        .ancestors()
        .find(|d| d.join("annotation.json").is_file())
        .map(|d| d.join("annotation.json"))
        .expect("clip 0's annotation.json");
    std::fs::remove_file(root.join(rel(&annotation))).unwrap();
    let frame = root.join(rel(&clips[1].anchor_frames[0]));
    let bytes = std::fs::read(&frame).unwrap();
    std::fs::write(&frame, &bytes[..bytes.len() / 2]).unwrap();

    let argv = ["--no-lpips", "--modes", "chunked"];
    let mut with_flag = argv.to_vec();
    with_flag.push("--skip-bad-clips");
    let r = eval_run_on("bad-clips-skipped", &root, &f.full, &with_flag);
    let skipped = r.results["skipped_clips"].as_array().unwrap();
    let ids: Vec<&str> = skipped.iter().map(|s| s["clip_id"].as_str().unwrap()).collect();
    assert_eq!(
        ids,
        [clips[0].clip_id.as_str(), clips[1].clip_id.as_str()],
        "{skipped:?}"
    );
    assert!(skipped[0]["index"].is_null(), "left out when the split was opened");
    // Left out while running, at its place in the split as opened (without clip 0).
    assert_eq!(skipped[1]["index"], 0, "{skipped:?}");
    assert!(
        skipped[1]["problems"][0].as_str().unwrap().contains("cut short"),
        "{skipped:?}"
    );
    assert_eq!(
        r.results["segments"]["chunked"]["t+1:3"]["clips"],
        clips.len() - 2,
        "the other clips are evaluated"
    );
    assert!(r.text.contains("SKIPPED 2 bad clip(s)"), "{}", r.text);
    // Two shards of the same run merge into the same list.
    let dirs: Vec<PathBuf> = ["0/2", "1/2"]
        .iter()
        .map(|sh| {
            let mut a = with_flag.clone();
            a.extend(["--shard", sh]);
            eval_run_on(&format!("bad-clips-shard-{}", &sh[..1]), &root, &f.full, &a).out
        })
        .collect();
    let merged = surgwam::eval::shard::merge(&dirs).unwrap();
    let merged_ids: Vec<&str> = merged.skipped.iter().map(|s| s.clip_id.as_str()).collect();
    assert_eq!(merged_ids, ids);
    assert_eq!(merged.clips.len(), clips.len() - 2);

    // Without the flag the same data fails the run, naming the clip.
    let mut argv_cli: Vec<String> = ["eval", "--data", root.to_str().unwrap(), "--split", "test", "--quiet"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    argv_cli.extend(["--weights".into(), f.full.display().to_string()]);
    argv_cli.extend(["--out".into(), f.root.join("bad-clips-refused").display().to_string()]);
    argv_cli.extend(argv.iter().map(|s| s.to_string()));
    let o = surgwam_cli(&argv_cli);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains(&clips[0].clip_id), "{e}");
}

#[test]
fn a_rollout_ensemble_is_recorded_noted_and_moves_the_forecast() {
    let base = default_run();
    let args = [
        "--max-clips",
        "2",
        "--figure-clips",
        "0",
        "--no-lpips",
        "--ensemble",
        "3",
        "--ensemble-noise",
        "0.1",
    ];
    let r = eval_run("ensemble", &fixture().full, &args);
    let e = &r.results["model"]["rollout_ensemble"];
    assert_eq!(e["members"], 3, "{e}");
    assert_eq!(e["noise_at"], "history", "{e}");
    assert!(
        r.text.contains("the mean of 3 predictions (rollout.ensemble)"),
        "{}",
        r.text
    );
    let (a, b) = (predictions(base), predictions(&r));
    let mut moved = 0.0f64;
    for i in 0..2 {
        for mode in ["chunked", "oneshot"] {
            let pa = points_of(&a["clips"][i]["predictions"][mode]["points_norm"]);
            let pb = points_of(&b["clips"][i]["predictions"][mode]["points_norm"]);
            moved = pa.iter().zip(&pb).map(|(x, y)| dist(*x, *y)).fold(moved, f64::max);
        }
    }
    assert!(moved > 1e-6, "the ensemble left every forecast point where it was");
    // An even ensemble cannot pair its noisy members: refused, by name, before anything runs.
    let out = fixture().root.join("ensemble-even");
    let o = surgwam_cli(&[
        "eval",
        "--data",
        fixture().data.to_str().unwrap(),
        "--weights",
        fixture().full.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--ensemble",
        "2",
        "--quiet",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("rollout.ensemble 2 must be odd"),
        "{err}"
    );
    assert!(!out.join("results.json").exists());
}

#[test]
fn the_paired_comparisons_are_the_cell_differences_with_intervals_around_them() {
    let run = default_run();
    let paired = &run.results["paired_with_chunked"];
    assert_eq!(paired["resamples"].as_u64(), Some(2000));
    let comparisons = paired["comparisons"].as_array().expect("a list of comparisons");
    let segments = ["t+1:3", "t+4:6", "t+7:9", "t+10:12", "t+13:15"];
    // The bar's six rows on the bar's metrics, every segment.
    let want = [
        ("oneshot", "ade_px"),
        ("constant_velocity", "ade_px"),
        ("copy_last", "ade_px"),
        ("nearest_neighbour", "ade_px"),
        ("last_frame", "ssim"),
        ("decoded_last_latent", "psnr"),
    ];
    assert_eq!(comparisons.len(), want.len() * segments.len(), "{comparisons:?}");
    for (row, metric) in want {
        for seg in segments {
            let c = comparisons
                .iter()
                .find(|c| c["row"] == row && c["segment"] == seg)
                .unwrap_or_else(|| panic!("no comparison with {row} at {seg}"));
            assert_eq!(c["metric"], metric);
            let clips = c["clips"].as_u64().unwrap();
            assert!(clips >= 1);
            // Every clip has both values here, so the mean difference is the difference of the cells.
            let cells = num(&run.results, &["segments", "chunked", seg, metric])
                - num(&run.results, &["segments", row, seg, metric]);
            let d = num(c, &["chunked_minus_row"]);
            assert!((d - cells).abs() < 1e-9, "{row} {seg}: {d} against the cells' {cells}");
            let (lo, hi) = (
                c["interval95"][0].as_f64().unwrap(),
                c["interval95"][1].as_f64().unwrap(),
            );
            assert!(
                lo <= d + 1e-12 && d <= hi + 1e-12,
                "{row} {seg}: {d} outside [{lo}, {hi}]"
            );
            let share = num(c, &["chunked_better_share"]);
            assert!((0.0..=1.0).contains(&share));
            let lower_better = metric == "ade_px";
            let verdict = c["verdict"].as_str().unwrap();
            let better = if lower_better { hi < 0.0 } else { lo > 0.0 };
            let worse = if lower_better { lo > 0.0 } else { hi < 0.0 };
            let expect = if better {
                "chunked better"
            } else if worse {
                "chunked worse"
            } else {
                "not resolved"
            };
            assert_eq!(verdict, expect, "{row} {seg}");
        }
    }
    // And the table says the same.
    let table = std::fs::read_to_string(run.out.join("table.md")).unwrap();
    assert!(
        table.contains("## Chunked rollout against the bar's rows, paired over clips"),
        "{table}"
    );
}

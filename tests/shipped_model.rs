//! The shipped default model: its files match the model card's sha256 values, and a deterministic
//! forecast on the example input matches the stored expected trajectory.

use std::path::Path;

use surgwam::model::{sha256_file, WorldModel};
use surgwam::server::input::{self, ForecastOptions, InputSpec, OutputSize, RawRequest};

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// (file, sha256) pairs from the card's table rows: a `.safetensors` or `config.toml` name and a
/// 64-hex-digit value on one line.
fn card_hashes() -> Vec<(String, String)> {
    let card = std::fs::read_to_string(root().join("weights/README.md")).unwrap();
    card.lines()
        .filter_map(|line| {
            let cells: Vec<&str> = line.split('|').map(|c| c.trim().trim_matches('`')).collect();
            let file = cells
                .iter()
                .find(|c| c.ends_with(".safetensors") || **c == "config.toml")?;
            let hash = cells
                .iter()
                .find(|c| c.len() == 64 && c.chars().all(|ch| ch.is_ascii_hexdigit()))?;
            Some((file.to_string(), hash.to_string()))
        })
        .collect()
}

#[test]
fn shipped_weights_match_the_model_card() {
    let hashes = card_hashes();
    for required in [
        "config.toml",
        "encoder.safetensors",
        "decoder.safetensors",
        "predictor_chunked.safetensors",
        "predictor_oneshot.safetensors",
    ] {
        assert!(
            hashes.iter().any(|(f, _)| f == required),
            "the card lists no sha256 for {required}"
        );
    }
    let mut total = 0;
    for (file, want) in &hashes {
        let path = root().join("weights").join(file);
        assert!(path.exists(), "weights/{file} is listed in the card but missing");
        assert_eq!(
            &sha256_file(&path).unwrap(),
            want,
            "weights/{file} does not match the card"
        );
        total += std::fs::metadata(&path).unwrap().len();
    }
    assert!(
        total < 20 * 1024 * 1024,
        "the shipped weights take {total} bytes, over 20 MB"
    );
}

/// The shipped model's deterministic forecast of examples/ in both modes (normalised points).
fn example_forecast() -> Vec<(surgwam::model::RolloutMode, Vec<[f32; 2]>)> {
    let model = WorldModel::load(&root().join("weights"), None, &candle_core::Device::Cpu).unwrap();
    let points: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root().join("examples/points.json")).unwrap()).unwrap();
    let frames: Vec<Vec<u8>> = (1..=5)
        .map(|i| std::fs::read(root().join(format!("examples/frame_{i}.png"))).unwrap())
        .collect();
    let spec = InputSpec::for_model(&model);
    [
        surgwam::model::RolloutMode::Chunked,
        surgwam::model::RolloutMode::Oneshot,
    ]
    .into_iter()
    .map(|mode| {
        let options = ForecastOptions {
            mode,
            horizon: 15,
            return_frames: false,
            output_size: OutputSize::Model,
        };
        let raw = RawRequest {
            frames: frames.clone(),
            points: points.clone(),
            options,
        };
        let input = input::build(&spec, raw).unwrap();
        let out = surgwam::server::worker::run_batch(&model, &[&input], None)
            .unwrap()
            .pop()
            .unwrap();
        (mode, out.points.iter().map(|p| [p[0], p[1]]).collect())
    })
    .collect()
}

#[test]
fn example_forecast_matches_the_stored_trajectory() {
    let expected: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root().join("tests/fixtures/shipped_forecast.json")).unwrap())
            .unwrap();
    for (mode, points) in example_forecast() {
        let want = expected[mode.as_str()]
            .as_array()
            .unwrap_or_else(|| panic!("no expected {}", mode.as_str()));
        assert_eq!(want.len(), points.len());
        for (j, (p, w)) in points.iter().zip(want).enumerate() {
            let (wx, wy) = (w[0].as_f64().unwrap(), w[1].as_f64().unwrap());
            assert!(
                (p[0] as f64 - wx).abs() < 1e-4 && (p[1] as f64 - wy).abs() < 1e-4,
                "{} step {}: {p:?} vs [{wx}, {wy}]",
                mode.as_str(),
                j + 1
            );
        }
    }
}

/// Rewrites tests/fixtures/shipped_forecast.json from the weights now in weights/ (run it after
/// shipping new weights: `cargo test --release --test shipped_model -- --ignored`).
#[test]
#[ignore]
fn regenerate_the_stored_trajectory() {
    let mut doc = serde_json::json!({
        "note": "expected normalised points of the shipped weights on examples/ (surgwam forecast --mode chunked|oneshot); \
                 tests/shipped_model.rs compares within 1e-4; regenerate with `cargo test --release --test shipped_model -- --ignored`",
    });
    for (mode, points) in example_forecast() {
        doc[mode.as_str()] = serde_json::json!(points);
    }
    std::fs::write(
        root().join("tests/fixtures/shipped_forecast.json"),
        serde_json::to_string_pretty(&doc).unwrap() + "\n",
    )
    .unwrap();
}

/// The shipped bundle draws the tracked instrument (`[decoder.composer] tracked_instrument`): the
/// same forecast as the bundle without the switch, and frames that differ from that bundle's only in
/// part of each frame, with the instrument's grey at the forecast tip.
#[test]
fn the_shipped_bundle_draws_the_tracked_instrument_where_the_forecast_puts_its_tip() {
    let dev = candle_core::Device::Cpu;
    let weights = root().join("weights");
    let config = std::fs::read_to_string(weights.join("config.toml")).unwrap();
    assert!(
        config.contains("tracked_instrument = true"),
        "the shipped config turns the switch on"
    );
    // The same bundle with the switch off.
    let off = Path::new(env!("CARGO_TARGET_TMPDIR")).join("shipped-without-tracked-instrument");
    std::fs::remove_dir_all(&off).ok();
    std::fs::create_dir_all(&off).unwrap();
    for entry in std::fs::read_dir(&weights).unwrap() {
        let path = entry.unwrap().path();
        std::fs::copy(&path, off.join(path.file_name().unwrap())).unwrap();
    }
    std::fs::write(
        off.join("config.toml"),
        config.replace("tracked_instrument = true\n", ""),
    )
    .unwrap();
    surgwam::model::bundle::write_checksums(&off).unwrap();

    // examples/ at model resolution, and its points normalised.
    let side = 128u32;
    let mut pixels = Vec::new();
    for i in 1..=5 {
        let img = image::open(root().join(format!("examples/frame_{i}.png")))
            .unwrap()
            .to_rgb8();
        let small = image::imageops::resize(&img, side, side, image::imageops::FilterType::Triangle);
        for c in 0..3 {
            pixels.extend(small.pixels().map(|p| p[c] as f32 / 255.0));
        }
    }
    let s = side as usize;
    let frames = candle_core::Tensor::from_vec(pixels, (1, 5, 3, s, s), &dev).unwrap();
    let px: Vec<[f32; 2]> =
        serde_json::from_str(&std::fs::read_to_string(root().join("examples/points.json")).unwrap()).unwrap();
    let norm: Vec<f32> = px.iter().flat_map(|p| [p[0] / 480.0, p[1] / 270.0]).collect();
    let points = candle_core::Tensor::from_vec(norm, (1, 5, 2), &dev).unwrap();

    let forecast = |dir: &Path| {
        let model = WorldModel::load(dir, None, &dev).unwrap();
        let f = model
            .forecast(&frames, &points, surgwam::model::RolloutMode::Chunked, 15, true)
            .unwrap();
        let pts = f.points().squeeze(0).unwrap().to_vec2::<f32>().unwrap();
        let rgb = f
            .frames
            .unwrap()
            .squeeze(0)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        (pts, rgb)
    };
    let (pts_on, rgb_on) = forecast(&weights);
    let (pts_off, rgb_off) = forecast(&off);
    assert_eq!(pts_on, pts_off, "the switch draws; it does not forecast");
    let (plane, frame) = (s * s, 3 * s * s);
    for step in [2, 8, 14] {
        let (on, off) = (
            &rgb_on[step * frame..(step + 1) * frame],
            &rgb_off[step * frame..(step + 1) * frame],
        );
        let changed = (0..plane)
            .filter(|&p| (0..3).any(|c| (on[c * plane + p] - off[c * plane + p]).abs() > 1e-3))
            .count();
        assert!(
            changed > 0 && changed < plane / 4,
            "t+{}: {changed} of {plane} pixels changed",
            step + 1
        );
        // A grey pixel (the instrument's) within 3 px (of 128) of the forecast tip: the instrument
        // is turned so that its pixel at the last observed point lands there, and the annotated point
        // lies a little off its jaws.
        let (tx, ty) = (
            (pts_on[step][0] * s as f32) as usize,
            (pts_on[step][1] * s as f32) as usize,
        );
        let grey = (ty.saturating_sub(3)..(ty + 4).min(s)).any(|y| {
            (tx.saturating_sub(3)..(tx + 4).min(s)).any(|x| {
                let v: Vec<f32> = (0..3).map(|c| on[c * plane + y * s + x]).collect();
                let (hi, lo) = (
                    v.iter().cloned().fold(0.0, f32::max),
                    v.iter().cloned().fold(1.0, f32::min),
                );
                hi - lo < 0.12
            })
        });
        assert!(
            grey,
            "t+{}: no instrument pixel at the forecast tip ({tx}, {ty})",
            step + 1
        );
    }
}

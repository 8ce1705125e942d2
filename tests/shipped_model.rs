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

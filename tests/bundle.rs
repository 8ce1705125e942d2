//! A model bundle is verified when it loads: its SHA256SUMS, and finite weights.

use std::path::{Path, PathBuf};

use candle_core::Device;
use surgwam::model::weights::ConvertOptions;
use surgwam::model::{bundle, ModelConfig, RolloutMode, WorldModel};

fn random_bundle(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
    std::fs::remove_dir_all(&dir).ok();
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = ModelConfig::tiny();
    let (_, vars) = WorldModel::random(&cfg, &Device::Cpu).unwrap();
    std::fs::write(dir.join(bundle::CONFIG), cfg.to_toml_string().unwrap()).unwrap();
    vars.encoder.save(dir.join(bundle::ENCODER)).unwrap();
    vars.decoder.save(dir.join(bundle::DECODER)).unwrap();
    vars.chunked.save(dir.join("predictor_chunked.safetensors")).unwrap();
    dir
}

/// `random_bundle` with a one-shot predictor too (of another seed), for conversions that touch both.
fn random_bundle_with_oneshot(name: &str) -> PathBuf {
    let dir = random_bundle(name);
    let (_, vars) = WorldModel::random_seeded(&ModelConfig::tiny(), 3, &Device::Cpu).unwrap();
    vars.oneshot.save(dir.join("predictor_oneshot.safetensors")).unwrap();
    dir
}

fn load(dir: &Path) -> anyhow::Result<WorldModel> {
    WorldModel::load(dir, None, &Device::Cpu)
}

/// `src` converted with `opts` into a fresh directory `name` under the tests' scratch directory.
fn converted(src: &Path, name: &str, opts: &ConvertOptions) -> PathBuf {
    let dst = Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
    std::fs::remove_dir_all(&dst).ok();
    surgwam::model::weights::convert_bundle(src, &dst, opts).unwrap();
    dst
}

/// Five random frames and a tip moving right and up: (frames [1, 5, 3, 128, 128], points [1, 5, 2]).
fn example_inputs() -> (candle_core::Tensor, candle_core::Tensor) {
    let points: Vec<f32> = (0..5)
        .flat_map(|t| [0.3 + 0.02 * t as f32, 0.6 - 0.01 * t as f32])
        .collect();
    let points = candle_core::Tensor::from_vec(points, (1, 5, 2), &Device::Cpu).unwrap();
    let frames = candle_core::Tensor::rand(0f32, 1.0, (1, 5, 3, 128, 128), &Device::Cpu).unwrap();
    (frames, points)
}

/// The largest difference between two bundles' 15-step forecasts of `example_inputs` in `mode`
/// (points, and frames when `frames`), to tell a conversion that changes nothing until trained.
fn forecast_gap(a: &WorldModel, b: &WorldModel, mode: RolloutMode, frames: bool) -> f32 {
    let (x, points) = example_inputs();
    let (fa, fb) = (
        a.forecast(&x, &points, mode, 15, frames).unwrap(),
        b.forecast(&x, &points, mode, 15, frames).unwrap(),
    );
    let max_abs = |p: &candle_core::Tensor, q: &candle_core::Tensor| -> f32 {
        p.sub(q).unwrap().abs().unwrap().max_all().unwrap().to_scalar().unwrap()
    };
    let mut gap = max_abs(fa.points(), fb.points());
    if frames {
        gap = gap.max(max_abs(fa.frames.as_ref().unwrap(), fb.frames.as_ref().unwrap()));
    }
    gap
}

#[test]
fn a_flipped_bit_an_unlisted_file_or_a_missing_file_is_refused() {
    let dir = random_bundle("bundle-checksums");
    // Without a list the bundle loads, unverified.
    assert!(load(&dir).unwrap().verified.is_none());
    bundle::write_checksums(&dir).unwrap();
    let model = load(&dir).unwrap();
    let verified = model.verified.as_ref().expect("verified against SHA256SUMS");
    assert_eq!(verified.len(), 4, "{verified:?}");
    // The reported hashes are the verified ones.
    for (file, hash) in &model.weights_sha256 {
        assert_eq!(verified.get(file), Some(hash), "{file}");
    }

    // One bit flipped inside the decoder's tensor data (not its header).
    let dec = dir.join(bundle::DECODER);
    let good = std::fs::read(&dec).unwrap();
    let mut bad = good.clone();
    let i = bad.len() - 1000;
    bad[i] ^= 0x04;
    std::fs::write(&dec, &bad).unwrap();
    let err = format!("{:#}", load(&dir).err().expect("a flipped bit must be refused"));
    assert!(err.contains("decoder.safetensors") && err.contains("damaged"), "{err}");
    std::fs::write(&dec, &good).unwrap();
    load(&dir).unwrap();

    // A weights file the list does not cover.
    std::fs::copy(
        dir.join("predictor_chunked.safetensors"),
        dir.join("predictor_oneshot.safetensors"),
    )
    .unwrap();
    let err = format!("{:#}", load(&dir).err().expect("an unlisted file must be refused"));
    assert!(
        err.contains("predictor_oneshot.safetensors") && err.contains("not listed"),
        "{err}"
    );
    std::fs::remove_file(dir.join("predictor_oneshot.safetensors")).unwrap();

    // A listed file that is gone.
    std::fs::remove_file(dir.join("predictor_chunked.safetensors")).unwrap();
    let err = format!("{:#}", load(&dir).err().expect("a missing listed file must be refused"));
    assert!(
        err.contains("predictor_chunked.safetensors") && err.contains("missing"),
        "{err}"
    );

    // A malformed list.
    std::fs::write(dir.join(bundle::CHECKSUMS), "not a checksum line\n").unwrap();
    let err = format!("{:#}", load(&dir).err().expect("a malformed list must be refused"));
    assert!(err.contains("SHA256SUMS line 1"), "{err}");
}

#[test]
fn non_finite_weights_are_refused_naming_the_tensor() {
    let dir = random_bundle("bundle-nan");
    let path = dir.join("predictor_chunked.safetensors");
    let mut tensors = candle_core::safetensors::load(&path, &Device::Cpu).unwrap();
    let name = tensors.keys().find(|k| k.starts_with("traj_head")).unwrap().clone();
    let t = &tensors[&name];
    let nan = t.affine(0.0, f64::NAN).unwrap();
    tensors.insert(name.clone(), nan);
    candle_core::safetensors::save(&tensors, &path).unwrap();
    let err = format!("{:#}", load(&dir).err().expect("NaN weights must be refused"));
    assert!(err.contains(&name) && err.contains("non-finite"), "{err}");
}

#[test]
fn the_shipped_bundle_carries_a_checksum_list_that_verifies() {
    let weights = Path::new(env!("CARGO_MANIFEST_DIR")).join("weights");
    let model = load(&weights).unwrap();
    let verified = model.verified.expect("weights/ must ship a SHA256SUMS");
    assert!(verified.contains_key(bundle::ENCODER) && verified.contains_key(bundle::CONFIG));
}

/// A synthetic bank: 40 clips on curving paths, 5 history and 15 future points each.
fn bank() -> surgwam::model::neighbours::NeighbourBaseline {
    let (mut h, mut f) = (Vec::new(), Vec::new());
    for c in 0..40 {
        let (x0, y0, vx, bend) = (
            0.2 + 0.01 * c as f64,
            0.3 + 0.007 * c as f64,
            0.004 + 0.0003 * c as f64,
            (c % 5) as f64 * 0.0004,
        );
        let p = |t: f64| [x0 + vx * t, y0 + bend * t * t];
        h.push((0..5).map(|t| p(t as f64)).collect());
        f.push((5..20).map(|t| p(t as f64)).collect());
    }
    surgwam::model::neighbours::NeighbourBaseline::fit(&h, &f, 4).unwrap()
}

#[test]
fn a_bundle_converted_to_the_neighbour_prior_forecasts_its_bank_until_trained() {
    let dir = random_bundle("bundle-prior-src");
    let cfg = ModelConfig::tiny();
    let (_, vars) = WorldModel::random_seeded(&cfg, 3, &Device::Cpu).unwrap();
    vars.oneshot.save(dir.join("predictor_oneshot.safetensors")).unwrap();
    let dst = Path::new(env!("CARGO_TARGET_TMPDIR")).join("bundle-prior-dst");
    std::fs::remove_dir_all(&dst).ok();
    let bank = bank();
    let opts = ConvertOptions {
        prior: Some(&bank),
        ..ConvertOptions::default()
    };
    surgwam::model::weights::convert_bundle(&dir, &dst, &opts).unwrap();
    let model = load(&dst).unwrap();
    assert!(
        model.verified.is_some(),
        "the converted bundle lists its files, the bank included"
    );
    let text = std::fs::read_to_string(dst.join(bundle::CONFIG)).unwrap();
    assert!(
        text.contains("traj_prior = \"neighbour\"") && text.contains("traj_prior_k = 4"),
        "{text}"
    );

    // A query near clip 7's path, but no clip's own.
    let hist: Vec<[f64; 2]> = (0..5)
        .map(|t| [0.27 + 0.006 * t as f64, 0.35 + 0.0008 * (t * t) as f64])
        .collect();
    let want = bank.predict(&hist).unwrap();
    let points: Vec<f32> = hist.iter().flat_map(|p| [p[0] as f32, p[1] as f32]).collect();
    let points = candle_core::Tensor::from_vec(points, (1, 5, 2), &Device::Cpu).unwrap();
    let frames = candle_core::Tensor::rand(0f32, 1.0, (1, 5, 3, 128, 128), &Device::Cpu).unwrap();
    for mode in [RolloutMode::Chunked, RolloutMode::Oneshot] {
        let got = model.forecast(&frames, &points, mode, 15, false).unwrap();
        let got = got.points().squeeze(0).unwrap().to_vec2::<f32>().unwrap();
        for (j, (g, w)) in got.iter().zip(&want).enumerate() {
            assert!(
                (g[0] as f64 - w[0]).abs() < 1e-5 && (g[1] as f64 - w[1]).abs() < 1e-5,
                "{mode:?} step {j}: {g:?} vs the bank's {w:?}"
            );
        }
    }
    // The source's residual was not zero: its forecast is not the bank's.
    let src = load(&dir).unwrap();
    let got = src.forecast(&frames, &points, RolloutMode::Chunked, 15, false).unwrap();
    let got = got.points().squeeze(0).unwrap().to_vec2::<f32>().unwrap();
    assert!(got.iter().zip(&want).any(|(g, w)| (g[0] as f64 - w[0]).abs() > 1e-4));

    // Without its bank the bundle does not load, and says why.
    std::fs::remove_file(dst.join(bundle::TRAJECTORY_PRIOR)).unwrap();
    std::fs::remove_file(dst.join(bundle::CHECKSUMS)).unwrap();
    let err = format!(
        "{:#}",
        load(&dst)
            .err()
            .expect("a neighbour bundle without its bank must not load")
    );
    assert!(err.contains("trajectory prior"), "{err}");
}

#[test]
fn a_grown_bank_replaces_the_old_one_and_keeps_every_weight() {
    // A bundle with the neighbour prior (the heads zeroed by the conversion, then trained: here,
    // random weights written over them stand for the training).
    let dir = random_bundle("bundle-grow-src");
    let bank = bank();
    let opts = ConvertOptions {
        prior: Some(&bank),
        ..ConvertOptions::default()
    };
    let with_prior = converted(&dir, "bundle-grow-prior", &opts);
    let (_, vars) = WorldModel::random_seeded(&ModelConfig::tiny(), 5, &Device::Cpu).unwrap();
    vars.chunked
        .save(with_prior.join("predictor_chunked.safetensors"))
        .unwrap();
    surgwam::model::bundle::write_checksums(&with_prior).unwrap();

    let loaded = surgwam::model::neighbours::NeighbourBaseline::of_bundle(&with_prior).unwrap();
    assert_eq!(loaded.len(), bank.len());
    // Ten more clips on a steeper path, so some queries find them.
    let (mut h, mut f) = (Vec::new(), Vec::new());
    for c in 0..10 {
        let p = |t: f64| [0.3 + 0.002 * c as f64 + 0.01 * t, 0.4 + 0.006 * t];
        h.push((0..5).map(|t| p(t as f64)).collect::<Vec<_>>());
        f.push((5..20).map(|t| p(t as f64)).collect::<Vec<_>>());
    }
    let grown = loaded.extended(&h, &f).unwrap();
    assert_eq!(grown.len(), bank.len() + 10);
    let query = &h[3];
    assert_ne!(grown.predict(query).unwrap(), bank.predict(query).unwrap());

    let opts = ConvertOptions {
        replace_bank: Some(&grown),
        ..ConvertOptions::default()
    };
    let dst = converted(&with_prior, "bundle-grow-dst", &opts);
    // Every weights file and the config are the source's, the bank is the grown one.
    for name in ["predictor_chunked.safetensors", bundle::ENCODER, bundle::CONFIG] {
        assert_eq!(
            std::fs::read(with_prior.join(name)).unwrap(),
            std::fs::read(dst.join(name)).unwrap(),
            "{name} changed"
        );
    }
    let reloaded = surgwam::model::neighbours::NeighbourBaseline::of_bundle(&dst).unwrap();
    assert_eq!(reloaded.len(), grown.len());
    // The file holds f32: the same forecast to f32's precision.
    for (a, b) in reloaded
        .predict(query)
        .unwrap()
        .iter()
        .zip(grown.predict(query).unwrap())
    {
        assert!(
            (a[0] - b[0]).abs() < 1e-6 && (a[1] - b[1]).abs() < 1e-6,
            "{a:?} vs {b:?}"
        );
    }
    load(&dst).unwrap();

    // A bundle without the neighbour prior has no bank to replace; a bank of another k does not fit.
    let err = format!(
        "{:#}",
        surgwam::model::weights::convert_bundle(&dir, &dst.with_extension("x"), &opts).unwrap_err()
    );
    assert!(err.contains("no neighbour prior"), "{err}");
    let other_k = surgwam::model::neighbours::NeighbourBaseline::fit(&h, &f, 2).unwrap();
    let opts = ConvertOptions {
        replace_bank: Some(&other_k),
        ..ConvertOptions::default()
    };
    let err = format!(
        "{:#}",
        surgwam::model::weights::convert_bundle(&with_prior, &dst.with_extension("y"), &opts).unwrap_err()
    );
    assert!(err.contains("does not fit"), "{err}");
}

#[test]
fn a_bundle_converted_to_read_the_tip_forecasts_the_same_until_trained() {
    let dir = random_bundle("bundle-tip-src");
    let opts = ConvertOptions {
        tip_action: true,
        ..ConvertOptions::default()
    };
    let dst = converted(&dir, "bundle-tip-dst", &opts);
    let text = std::fs::read_to_string(dst.join(bundle::CONFIG)).unwrap();
    assert!(text.contains("visual_head_action = \"tip\""), "{text}");
    let (src, tip) = (load(&dir).unwrap(), load(&dst).unwrap());
    assert!(tip.verified.is_some());
    assert!(forecast_gap(&src, &tip, RolloutMode::Chunked, true) < 1e-6);

    // A source whose files no longer match its list is refused, not converted and vouched for.
    let damaged = random_bundle("bundle-tip-damaged");
    bundle::write_checksums(&damaged).unwrap();
    let (_, other) = WorldModel::random_seeded(&ModelConfig::tiny(), 9, &Device::Cpu).unwrap();
    other
        .chunked
        .save(damaged.join("predictor_chunked.safetensors"))
        .unwrap();
    let out = Path::new(env!("CARGO_TARGET_TMPDIR")).join("bundle-tip-damaged-out");
    let err = surgwam::model::weights::convert_bundle(&damaged, &out, &opts).unwrap_err();
    assert!(format!("{err:#}").contains("refusing to convert"), "{err:#}");

    // Converting it again is refused rather than silently zeroing a trained layer.
    let again = Path::new(env!("CARGO_TARGET_TMPDIR")).join("bundle-tip-again");
    let err = surgwam::model::weights::convert_bundle(&dst, &again, &opts).unwrap_err();
    assert!(format!("{err:#}").contains("already reads the tip"), "{err:#}");
}

#[test]
fn a_bundle_given_a_depth_embedding_forecasts_the_same_until_trained() {
    let dir = random_bundle_with_oneshot("bundle-depth-src");
    let opts = ConvertOptions {
        depth_embedding: true,
        ..ConvertOptions::default()
    };
    let dst = converted(&dir, "bundle-depth-dst", &opts);
    let text = std::fs::read_to_string(dst.join(bundle::CONFIG)).unwrap();
    assert!(text.contains("depth_embedding = true"), "{text}");
    for (file, chunks) in [
        ("predictor_chunked.safetensors", 5),
        ("predictor_oneshot.safetensors", 1),
    ] {
        let t = candle_core::safetensors::load(dst.join(file), &Device::Cpu).unwrap();
        assert_eq!(
            t["depth_embed"].dims(),
            [chunks, ModelConfig::tiny().predictor.hidden_size],
            "{file}"
        );
    }
    let (src, deep) = (load(&dir).unwrap(), load(&dst).unwrap());
    assert!(deep.verified.is_some());
    for mode in [RolloutMode::Chunked, RolloutMode::Oneshot] {
        assert_eq!(forecast_gap(&src, &deep, mode, false), 0.0, "{mode:?}");
    }
    let again = Path::new(env!("CARGO_TARGET_TMPDIR")).join("bundle-depth-again");
    let err = surgwam::model::weights::convert_bundle(&dst, &again, &opts).unwrap_err();
    assert!(format!("{err:#}").contains("already have a depth embedding"), "{err:#}");
}

#[test]
fn a_bundle_given_the_observed_context_forecasts_the_same_until_trained() {
    let dir = random_bundle_with_oneshot("bundle-observed-src");
    let opts = ConvertOptions {
        observed_context: true,
        ..ConvertOptions::default()
    };
    let dst = converted(&dir, "bundle-observed-dst", &opts);
    let text = std::fs::read_to_string(dst.join(bundle::CONFIG)).unwrap();
    assert!(text.contains("observed_context = true"), "{text}");
    // The chunked predictor gets the layer, as zeros; one-shot has one forward and none.
    let d = ModelConfig::tiny().predictor.hidden_size;
    let chunked = candle_core::safetensors::load(dst.join("predictor_chunked.safetensors"), &Device::Cpu).unwrap();
    let layer = &chunked["observed_context.weight"];
    assert_eq!(layer.dims(), [d, d]);
    assert_eq!(layer.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap(), 0.0);
    let oneshot = candle_core::safetensors::load(dst.join("predictor_oneshot.safetensors"), &Device::Cpu).unwrap();
    assert!(!oneshot.contains_key("observed_context.weight"));
    let (src, anchored) = (load(&dir).unwrap(), load(&dst).unwrap());
    assert!(anchored.verified.is_some());
    for mode in [RolloutMode::Chunked, RolloutMode::Oneshot] {
        assert_eq!(forecast_gap(&src, &anchored, mode, false), 0.0, "{mode:?}");
    }
    let again = Path::new(env!("CARGO_TARGET_TMPDIR")).join("bundle-observed-again");
    let err = surgwam::model::weights::convert_bundle(&dst, &again, &opts).unwrap_err();
    assert!(
        format!("{err:#}").contains("already reads the observed context"),
        "{err:#}"
    );
}

//! A model bundle is verified when it loads: its SHA256SUMS, and finite weights.

use std::path::{Path, PathBuf};

use candle_core::Device;
use surgwam::model::{bundle, ModelConfig, WorldModel};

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

fn load(dir: &Path) -> anyhow::Result<WorldModel> {
    WorldModel::load(dir, None, &Device::Cpu)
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

//! Encoder parity with the Hugging Face `transformers` V-JEPA 2 implementation, and weight loading in
//! every supported layout. Fixture: tests/fixtures/encoder_parity (made by tools/make_encoder_fixture.py).

mod common;
use common::max_abs_diff;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use surgwam::model::config::EncoderConfig;
use surgwam::model::encoder::{rope_3d_tables, Encoder};
use surgwam::model::weights::{load_component, read_encoder_tensors};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/encoder_parity")
        .join(name)
}

/// The fixture's random V-JEPA 2 configuration (see its README).
fn fixture_config() -> EncoderConfig {
    EncoderConfig {
        image_size: 64,
        patch_size: 16,
        tubelet_size: 2,
        in_channels: 3,
        hidden_size: 96,
        num_layers: 3,
        num_heads: 3,
        mlp_hidden_size: 384,
        qkv_bias: true,
        layer_norm_eps: 1e-6,
        rope_theta: 10_000.0,
        mid_layer: 1,
        image_mean: [0.485, 0.456, 0.406],
        image_std: [0.229, 0.224, 0.225],
    }
}

fn load_encoder(file: &str) -> anyhow::Result<Encoder> {
    let path = fixture(file);
    let cfg = fixture_config();
    load_component(
        "encoder",
        &path,
        read_encoder_tensors(&path)?,
        &Device::Cpu,
        candle_core::DType::F32,
        |vb| Encoder::new(&cfg, vb),
    )
}

fn check_parity(file: &str) {
    let encoder = load_encoder(file).unwrap_or_else(|e| panic!("{file}: {e:#}"));
    let input = candle_core::safetensors::load(fixture("input.safetensors"), &Device::Cpu).unwrap();
    let expected = candle_core::safetensors::load(fixture("expected.safetensors"), &Device::Cpu).unwrap();
    let out = encoder.forward(&input["video_bcthw"]).unwrap();
    let final_err = max_abs_diff(&out.last, &expected["final"]);
    let mid_err = max_abs_diff(&out.mid, &expected["mid"]);
    println!("{file}: max abs error final {final_err:.3e}, mid {mid_err:.3e}");
    assert!(final_err < 1e-4, "{file}: final-layer max abs error {final_err}");
    assert!(mid_err < 1e-4, "{file}: mid-layer max abs error {mid_err}");
}

#[test]
fn parity_with_original_layout_safetensors() {
    check_parity("weights_original.safetensors");
}

#[test]
fn parity_with_hugging_face_layout() {
    check_parity("weights_hf.safetensors");
}

#[test]
fn parity_with_surgmotion_style_pytorch_checkpoint() {
    check_parity("checkpoint.pt");
}

#[test]
fn rope_matches_hugging_face_rotary() {
    let r = candle_core::safetensors::load(fixture("rope_reference.safetensors"), &Device::Cpu).unwrap();
    let q = r["q"].unsqueeze(0).unwrap(); // [1, 1, 8, 32]
    let tables = rope_3d_tables(32, (2, 2, 2), 10_000.0, &Device::Cpu).unwrap();
    let ours = tables.apply(&q).unwrap().squeeze(0).unwrap();
    let err = max_abs_diff(&ours, &r["q_rotated"]);
    assert!(err < 1e-5, "rope max abs error {err}");
}

fn write_variant(name: &str, edit: impl FnOnce(&mut HashMap<String, Tensor>)) -> PathBuf {
    let mut tensors = candle_core::safetensors::load(fixture("weights_original.safetensors"), &Device::Cpu).unwrap();
    edit(&mut tensors);
    let dir = std::env::temp_dir().join(format!("surgwam-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    candle_core::safetensors::save(&tensors, &path).unwrap();
    path
}

fn load_error(path: &Path) -> String {
    let cfg = fixture_config();
    let tensors = read_encoder_tensors(path).unwrap();
    match load_component("encoder", path, tensors, &Device::Cpu, candle_core::DType::F32, |vb| {
        Encoder::new(&cfg, vb)
    }) {
        Ok(_) => panic!("loading {} should fail", path.display()),
        Err(e) => format!("{e:#}"),
    }
}

#[test]
fn missing_keys_are_all_named() {
    let path = write_variant("missing.safetensors", |t| {
        t.remove("blocks.1.attn.qkv.weight");
        t.remove("norm.bias");
    });
    let msg = load_error(&path);
    assert!(msg.contains("missing keys (2)"), "{msg}");
    assert!(msg.contains("blocks.1.attn.qkv.weight"), "{msg}");
    assert!(msg.contains("norm.bias"), "{msg}");
}

#[test]
fn misshaped_key_is_named_with_both_shapes() {
    let path = write_variant("misshaped.safetensors", |t| {
        t.insert(
            "blocks.2.mlp.fc1.weight".into(),
            Tensor::zeros((100, 96), candle_core::DType::F32, &Device::Cpu).unwrap(),
        );
    });
    let msg = load_error(&path);
    assert!(
        msg.contains("blocks.2.mlp.fc1.weight: file has [100, 96], config expects [384, 96]"),
        "{msg}"
    );
}

#[test]
fn wrong_config_against_real_checkpoint_lists_the_keys() {
    let mut cfg = fixture_config();
    cfg.num_layers = 4;
    let path = fixture("checkpoint.pt");
    let err = load_component(
        "encoder",
        &path,
        read_encoder_tensors(&path).unwrap(),
        &Device::Cpu,
        candle_core::DType::F32,
        |vb| Encoder::new(&cfg, vb),
    )
    .expect_err("a 4-block config cannot load a 3-block checkpoint");
    let msg = format!("{err:#}");
    assert!(msg.contains("blocks.3.attn.qkv.weight"), "{msg}");
}

#[test]
fn garbage_file_is_refused_with_its_name() {
    let dir = std::env::temp_dir().join(format!("surgwam-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("garbage.safetensors");
    std::fs::write(&path, b"this is not a weights file").unwrap();
    let msg = format!("{:#}", read_encoder_tensors(&path).unwrap_err());
    assert!(msg.contains("garbage.safetensors"), "{msg}");
}

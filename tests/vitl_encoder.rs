//! The paper's SurgMotion ViT-L/16 encoder, built with random weights on this machine.

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use surgwam::model::{Encoder, ModelConfig};

#[test]
fn vitl_encoder_has_vit_l16_tubelet_parameter_count_and_runs() {
    let cfg = ModelConfig::surgmotion_vitl();
    let vars = VarMap::new();
    let encoder = Encoder::new(&cfg.encoder, VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu)).unwrap();
    let count: usize = vars.all_vars().iter().map(|v| v.elem_count()).sum();
    // ViT-L/16 with a (2, 16, 16) tubelet: patch embedding 1024 * 3*2*16*16 + 1024; 24 blocks of
    // 4*1024 (norms) + 3*1024*1024 + 3*1024 (qkv) + 1024*1024 + 1024 (proj)
    // + 1024*4096 + 4096 (fc1) + 4096*1024 + 1024 (fc2); final norm 2 * 1024.
    let patch = 1024 * 1536 + 1024;
    let block = 4 * 1024 + 3 * 1024 * 1024 + 3 * 1024 + 1024 * 1024 + 1024 + 1024 * 4096 + 4096 + 4096 * 1024 + 1024;
    let expected = patch + 24 * block + 2048;
    assert_eq!(count, expected);
    assert!((303_000_000..305_000_000).contains(&count), "about 304M, got {count}");
    assert_eq!(vars.all_vars().len(), 2 + 24 * 12 + 2);

    // One causal history step (a two-frame clip) gives a 16 x 16 grid of 1024-dim tokens.
    let clip = Tensor::randn(0f32, 1f32, (1, 3, 2, 256, 256), &Device::Cpu).unwrap();
    let out = encoder.forward(&clip).unwrap();
    assert_eq!(out.mid.dims(), &[1, 256, 1024]);
    assert_eq!(out.last.dims(), &[1, 256, 1024]);
    let finite = out.last.sum_all().unwrap().to_scalar::<f32>().unwrap().is_finite();
    assert!(finite);
}

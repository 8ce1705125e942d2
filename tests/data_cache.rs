//! The latent cache: built once, read back equal to direct encoding, never used when stale.

mod common;
use common::max_abs_diff;
use std::path::PathBuf;

use candle_core::Device;
use surgwam::data::cache::LatentCache;
use surgwam::data::layout::Split;
use surgwam::data::synth::{self, SynthConfig};
use surgwam::data::Dataset;
use surgwam::model::{ModelConfig, WorldModel};

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("surgwam-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn cache_matches_direct_encoding_and_is_never_stale() {
    let data = temp_dir("cache-data");
    let cfg = SynthConfig {
        clips: 5,
        seed: 4,
        width: 64,
        height: 36,
        frame_steps: vec![1],
        threads: 2,
    };
    synth::generate(&cfg, &data).unwrap();
    let dev = Device::Cpu;
    let mcfg = ModelConfig::tiny();
    let (model, _vars) = WorldModel::random(&mcfg, &dev).unwrap();
    let ds = Dataset::open(&data, Split::All, mcfg.encoder.image_size).unwrap();
    let root = temp_dir("cache-root");

    let cache = LatentCache::open_or_build(&root, &ds, &model, "hash-a", &dev).unwrap();
    assert_eq!(cache.len(), ds.len());
    let tokens = mcfg.encoder.tokens_per_grid();
    for i in 0..ds.len() {
        let got = cache.get(i).unwrap();
        let frames = ds.get(i).unwrap().frames.unsqueeze(0).unwrap();
        let (mid, last) = model.encoder.encode_steps(&frames, mcfg.causal_rule).unwrap();
        assert_eq!(got.mid.dims(), [20, tokens, mcfg.encoder.hidden_size]);
        assert!(max_abs_diff(&got.mid, &mid.squeeze(0).unwrap()) < 1e-4);
        assert!(max_abs_diff(&got.last, &last.squeeze(0).unwrap()) < 1e-4);
        assert_eq!(
            got.points_px,
            ds.clip(i)
                .unwrap()
                .points_px
                .iter()
                .map(|p| [p[0] as f32 as f64, p[1] as f32 as f64])
                .collect::<Vec<_>>()
        );
        assert_eq!(got.original_size, (64, 36));
    }

    // A second open reuses the entry: a file we drop into it survives.
    let marker = cache.dir().join("marker");
    std::fs::write(&marker, "x").unwrap();
    let again = LatentCache::open_or_build(&root, &ds, &model, "hash-a", &dev).unwrap();
    assert_eq!(again.dir(), cache.dir());
    assert!(marker.exists(), "an up-to-date cache must not be rebuilt");

    // Other weights: refused by open, a separate entry from open_or_build.
    let err = LatentCache::open(&root, &ds, &model, "hash-b", &dev)
        .err()
        .expect("stale cache used");
    assert!(format!("{err:#}").contains("no complete latent cache"), "{err:#}");
    let other = LatentCache::open_or_build(&root, &ds, &model, "hash-b", &dev).unwrap();
    assert_ne!(other.dir(), cache.dir());
    assert_eq!(other.key().encoder_sha256, "hash-b");

    // Another encoder config (mid-layer tap): refused.
    let mut cfg2 = mcfg.clone();
    cfg2.encoder.mid_layer = 0;
    let (model2, _v2) = WorldModel::random(&cfg2, &dev).unwrap();
    assert!(LatentCache::open(&root, &ds, &model2, "hash-a", &dev).is_err());

    // A key.json that does not match its entry (edited, or a hash collision): refused, then rebuilt.
    let key_path = cache.dir().join("key.json");
    let text = std::fs::read_to_string(&key_path).unwrap().replace("hash-a", "hash-z");
    std::fs::write(&key_path, text).unwrap();
    let err = LatentCache::open(&root, &ds, &model, "hash-a", &dev)
        .err()
        .expect("mismatched key used");
    assert!(format!("{err:#}").contains("stale latent cache"), "{err:#}");
    let rebuilt = LatentCache::open_or_build(&root, &ds, &model, "hash-a", &dev).unwrap();
    assert!(!marker.exists(), "a mismatched entry must be rebuilt from scratch");
    assert_eq!(rebuilt.key().encoder_sha256, "hash-a");
    assert!(max_abs_diff(&rebuilt.get(0).unwrap().mid, &cache.get(0).unwrap().mid) < 1e-6);

    // A clip file deleted from a complete entry: refused, then rebuilt.
    let clip0 = std::fs::read_dir(rebuilt.dir())
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .find(|p| p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("clip_")))
        .expect("a clip file");
    std::fs::remove_file(&clip0).unwrap();
    let err = LatentCache::open(&root, &ds, &model, "hash-a", &dev)
        .err()
        .expect("a cache missing a clip file was used");
    assert!(format!("{err:#}").contains("missing or empty"), "{err:#}");
    let rebuilt = LatentCache::open_or_build(&root, &ds, &model, "hash-a", &dev).unwrap();
    assert!(clip0.exists(), "the deleted file was not rebuilt");
    assert!(max_abs_diff(&rebuilt.get(0).unwrap().mid, &cache.get(0).unwrap().mid) < 1e-6);

    // An edited annotation changes the key too.
    let ann = &ds.clip(0).unwrap().annotation_path;
    let text = std::fs::read_to_string(ann).unwrap();
    std::fs::write(ann, text.replacen("\"Label 1\"", "\"Label one\"", 1)).unwrap();
    let ds2 = Dataset::open(&data, Split::All, mcfg.encoder.image_size).unwrap();
    assert!(LatentCache::open(&root, &ds2, &model, "hash-a", &dev).is_err());

    let _ = std::fs::remove_dir_all(&root);
    let _ = std::fs::remove_dir_all(&data);
}

#[test]
fn a_flipped_bit_in_cached_latents_is_refused_with_the_file_named() {
    let data = temp_dir("cache-crc-data");
    let cfg = SynthConfig {
        clips: 3,
        seed: 5,
        width: 64,
        height: 36,
        frame_steps: vec![1],
        threads: 1,
    };
    synth::generate(&cfg, &data).unwrap();
    let dev = Device::Cpu;
    let mcfg = ModelConfig::tiny();
    let (model, _vars) = WorldModel::random(&mcfg, &dev).unwrap();
    let ds = Dataset::open(&data, Split::All, mcfg.encoder.image_size).unwrap();
    let root = temp_dir("cache-crc-root");
    let cache = LatentCache::open_or_build(&root, &ds, &model, "hash-crc", &dev).unwrap();
    let good = cache.get(1).unwrap();
    // One bit inside the tensor data (past the header) of clip 1.
    let file = cache.dir().join("clip_000001.safetensors");
    let mut bytes = std::fs::read(&file).unwrap();
    let at = bytes.len() - 1000;
    bytes[at] ^= 0x10;
    std::fs::write(&file, &bytes).unwrap();
    let reopened = LatentCache::open(&root, &ds, &model, "hash-crc", &dev).unwrap();
    let Err(err) = reopened.get(1) else {
        panic!("damaged latents were read")
    };
    let err = format!("{err:#}");
    assert!(
        err.contains("clip_000001.safetensors") && err.contains("damaged"),
        "{err}"
    );
    assert!(reopened.get(0).is_ok(), "the other clips stay readable");
    // Repaired, it reads as before.
    bytes[at] ^= 0x10;
    std::fs::write(&file, &bytes).unwrap();
    assert_eq!(max_abs_diff(&reopened.get(1).unwrap().mid, &good.mid), 0.0);
    // An entry without checksums (built by an older version) still opens, unverified.
    std::fs::remove_file(cache.dir().join("crc32.json")).unwrap();
    let old = LatentCache::open(&root, &ds, &model, "hash-crc", &dev).unwrap();
    assert!(old.get(1).is_ok());
    std::fs::remove_dir_all(&data).ok();
    std::fs::remove_dir_all(&root).ok();
}

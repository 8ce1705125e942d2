//! Training: loss falls, resume is exact, a killed run loses nothing, corrupt checkpoints are refused.
//! All on a micro model and a small generated set, so each test takes seconds.

mod common;
use common::max_abs_diff;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use surgwam::data::synth::{generate, SynthConfig};
use surgwam::model::ModelConfig;
use surgwam::train::{checkpoint, RunArgs, Stage, TrainConfig};

/// A micro model: 64 x 64 input, width 64, one head of 64 (the RoPE layout of the real ones).
fn micro_model_config() -> ModelConfig {
    let mut c = ModelConfig::tiny();
    c.preset = "micro".into();
    c.encoder.image_size = 64;
    c.encoder.hidden_size = 64;
    c.encoder.num_heads = 1;
    c.encoder.num_layers = 2;
    c.encoder.mlp_hidden_size = 128;
    c.encoder.mid_layer = 0;
    c.predictor.hidden_size = 64;
    c.predictor.num_heads = 1;
    c.predictor.num_layers = 1;
    c.predictor.mlp_hidden_size = 128;
    c.predictor.traj_embed_hidden = 32;
    c.predictor.traj_head_hidden = 64;
    c.decoder.hidden_size = 64;
    c.decoder.num_heads = 1;
    c.decoder.num_layers = 1;
    c.decoder.mlp_hidden_size = 128;
    c
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("surgwam-train-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// One generated set shared by the tests of this binary.
fn dataset() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("surgwam-train-{}-data", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let cfg = SynthConfig {
            clips: 12,
            seed: 3,
            width: 160,
            height: 90,
            ..SynthConfig::default()
        };
        generate(&cfg, &dir).unwrap();
        dir
    })
}

fn config(stage: Stage, dir: &Path, epochs: usize) -> TrainConfig {
    let model_cfg = dir.join("model.toml");
    std::fs::write(&model_cfg, micro_model_config().to_toml_string().unwrap()).unwrap();
    let mut c = TrainConfig {
        stage,
        batch_size: 2,
        seed: 11,
        model_config: Some(model_cfg),
        ..TrainConfig::default()
    };
    c.optim.lr = 2e-3;
    c.schedule.warmup_epochs = 0.5;
    c.schedule.max_epochs = epochs;
    c.schedule.patience = 100;
    c.sampling.start_epoch = 0.0;
    c.sampling.full_epoch = 2.0;
    c.loss.rgb_steps_per_sample = 4;
    c.data.root = dataset().to_path_buf();
    c.data.cache = dir.join("cache");
    c
}

fn args(out: &Path, bundle: &Path) -> RunArgs {
    RunArgs {
        out: out.into(),
        bundle: bundle.into(),
        encoder_weights: None,
        resume: false,
        progress: false,
        device: candle_core::Device::Cpu,
        stop_after_epochs: None,
        interrupt: None,
    }
}

fn train_losses(run: &Path) -> Vec<f64> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["train"]["total"]
                .as_f64()
                .unwrap()
        })
        .collect()
}

/// An autoencoder bundle to train predictors on.
fn autoencoder_bundle(dir: &Path) -> PathBuf {
    let bundle = dir.join("bundle");
    surgwam::train::run(&config(Stage::Autoencoder, dir, 1), &args(&dir.join("ae"), &bundle)).unwrap();
    bundle
}

#[test]
fn loss_falls_for_the_autoencoder_and_the_predictor() {
    let dir = tmp("falls");
    let bundle = dir.join("bundle");
    let ae = dir.join("ae");
    surgwam::train::run(&config(Stage::Autoencoder, &dir, 4), &args(&ae, &bundle)).unwrap();
    let l = train_losses(&ae);
    assert!(l[3] < l[0], "autoencoder loss did not fall: {l:?}");
    for f in ["encoder.safetensors", "decoder.safetensors", "config.toml"] {
        assert!(bundle.join(f).exists(), "{f} not exported");
    }
    assert!(ae.join("loss_curve.png").exists());

    let pred = dir.join("pred");
    let mut c = config(Stage::Predictor, &dir, 20);
    c.batch_size = 1;
    c.schedule.warmup_epochs = 0.0;
    c.schedule.final_lr_fraction = 1.0;
    c.sampling.start_epoch = 100.0; // teacher forcing: the comparison is between like epochs
    c.sampling.full_epoch = 101.0;
    surgwam::train::run(&c, &args(&pred, &bundle)).unwrap();
    let l = train_losses(&pred);
    let late = l[17..].iter().cloned().fold(f64::INFINITY, f64::min);
    assert!(late < 0.93 * l[0], "predictor loss did not fall: {l:?}");
    assert!(bundle.join("predictor_chunked.safetensors").exists());
    // The exported bundle serves forecasts.
    let model = surgwam::model::WorldModel::load(&bundle, None, &candle_core::Device::Cpu).unwrap();
    assert!(model.chunked.is_some() && model.oneshot.is_none());
}

#[test]
fn resume_after_a_stop_equals_an_uninterrupted_run() {
    let dir = tmp("resume");
    let bundle = autoencoder_bundle(&dir);
    let mut c = config(Stage::Predictor, &dir, 3);
    c.sampling.start_epoch = 0.0; // scheduled sampling on: the RNG state must carry over too
    c.sampling.full_epoch = 1.0;
    let (whole, split) = (dir.join("whole"), dir.join("split"));
    let (b1, b2) = (dir.join("b1"), dir.join("b2"));
    for b in [&b1, &b2] {
        std::fs::create_dir_all(b).unwrap();
        for f in ["config.toml", "encoder.safetensors", "decoder.safetensors"] {
            std::fs::copy(bundle.join(f), b.join(f)).unwrap();
        }
    }
    surgwam::train::run(&c, &args(&whole, &b1)).unwrap();
    let mut first = args(&split, &b2);
    first.stop_after_epochs = Some(1);
    surgwam::train::run(&c, &first).unwrap();
    assert_eq!(train_losses(&split).len(), 1);
    let mut rest = args(&split, &b2);
    rest.resume = true;
    surgwam::train::run(&c, &rest).unwrap();

    let (a, b) = (train_losses(&whole), train_losses(&split));
    assert_eq!(a.len(), 3);
    assert_eq!(b.len(), 3);
    for (x, y) in a.iter().zip(&b) {
        assert!(
            (x - y).abs() <= 1e-5 * x.abs().max(1.0),
            "losses differ: {a:?} vs {b:?}"
        );
    }
    let wa =
        candle_core::safetensors::load(b1.join("predictor_chunked.safetensors"), &candle_core::Device::Cpu).unwrap();
    let wb =
        candle_core::safetensors::load(b2.join("predictor_chunked.safetensors"), &candle_core::Device::Cpu).unwrap();
    for (k, t) in &wa {
        let d = max_abs_diff(t, &wb[k]);
        assert!(d < 1e-4, "{k} differs by {d}");
    }
}

#[test]
fn corrupt_or_truncated_checkpoints_are_refused_whole() {
    let dir = tmp("corrupt");
    let bundle = dir.join("bundle");
    let run = dir.join("ae");
    let c = config(Stage::Autoencoder, &dir, 1);
    surgwam::train::run(&c, &args(&run, &bundle)).unwrap();
    let latest = run.join("latest.ckpt.safetensors");
    let good = std::fs::read(&latest).unwrap();
    assert!(checkpoint::load(&latest).is_ok());

    std::fs::write(&latest, &good[..good.len() / 2]).unwrap();
    let msg = format!(
        "{:#}",
        checkpoint::load(&latest)
            .err()
            .expect("a truncated checkpoint must be refused")
    );
    assert!(msg.contains("corrupt or truncated"), "{msg}");
    let mut resumed = args(&run, &bundle);
    resumed.resume = true;
    let msg = format!(
        "{:#}",
        surgwam::train::run(&c, &resumed).err().expect("resume must refuse it")
    );
    assert!(msg.contains("latest.ckpt.safetensors"), "{msg}");

    let mut flipped = good.clone();
    flipped[8..16].copy_from_slice(b"garbage!");
    std::fs::write(&latest, &flipped).unwrap();
    assert!(checkpoint::load(&latest).is_err(), "a damaged header must be refused");

    // One bit flipped inside the tensor data (a weight or an Adam moment): the checksum refuses it.
    for at in [good.len() - 17, good.len() / 2 + 3] {
        let mut bit = good.clone();
        bit[at] ^= 0x01;
        std::fs::write(&latest, &bit).unwrap();
        let msg = format!(
            "{:#}",
            checkpoint::load(&latest).err().expect("a flipped bit must be refused")
        );
        assert!(msg.contains("damaged") && msg.contains("sha256"), "{msg}");
    }

    // Written with another config: refused rather than silently mixed.
    std::fs::write(&latest, &good).unwrap();
    let mut other = c.clone();
    other.optim.lr *= 2.0;
    let msg = format!(
        "{:#}",
        surgwam::train::run(&other, &resumed)
            .err()
            .expect("a config change must be refused")
    );
    assert!(msg.contains("another training config"), "{msg}");

    // A longer run is the same run: resuming with more epochs continues it.
    let mut longer = c.clone();
    longer.schedule.max_epochs = 2;
    surgwam::train::run(&longer, &resumed).unwrap();
    assert_eq!(checkpoint::load(&latest).unwrap().state.epoch, 2);
    assert_eq!(train_losses(&run).len(), 2);
}

#[test]
fn a_killed_training_process_leaves_a_loadable_checkpoint_and_resumes() {
    let dir = tmp("kill");
    let bundle = dir.join("bundle");
    let run = dir.join("ae");
    let c = config(Stage::Autoencoder, &dir, 40);
    let cfg_path = dir.join("train.toml");
    std::fs::write(&cfg_path, toml::to_string(&c).unwrap()).unwrap();
    let bin = env!("CARGO_BIN_EXE_surgwam-train");
    let mut child = std::process::Command::new(bin)
        .args([
            "--config",
            cfg_path.to_str().unwrap(),
            "--out",
            run.to_str().unwrap(),
            "--bundle",
            bundle.to_str().unwrap(),
            "--no-progress",
        ])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let latest = run.join("latest.ckpt.safetensors");
    let t0 = std::time::Instant::now();
    while !latest.exists() && t0.elapsed().as_secs() < 120 {
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    // Kill it at some moment after the first checkpoint, likely mid-write of a later one.
    std::thread::sleep(std::time::Duration::from_millis(700));
    child.kill().unwrap();
    child.wait().unwrap();
    let ckpt = checkpoint::load(&latest).expect("the last checkpoint is whole after a kill");
    let done = ckpt.state.epoch;
    assert!(done >= 1);

    let out = std::process::Command::new(bin)
        .args([
            "--config",
            cfg_path.to_str().unwrap(),
            "--out",
            run.to_str().unwrap(),
            "--bundle",
            bundle.to_str().unwrap(),
            "--no-progress",
            "--resume",
            "--stop-after",
            "1",
        ])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains(&format!("resumed from {} after epoch {done}", latest.display()))
    );
    assert_eq!(checkpoint::load(&latest).unwrap().state.epoch, done + 1);
}

#[test]
fn the_decoder_stage_can_start_from_the_bundles_decoder() {
    let dir = tmp("decoder-init");
    let bundle = autoencoder_bundle(&dir);
    let original =
        candle_core::safetensors::load(bundle.join("decoder.safetensors"), &candle_core::Device::Cpu).unwrap();
    // With a zero learning rate the exported decoder is the one the run started from.
    let exported = |init_from_bundle: bool, name: &str| {
        let copy = dir.join(format!("bundle-{name}"));
        std::fs::create_dir_all(&copy).unwrap();
        for f in ["config.toml", "encoder.safetensors", "decoder.safetensors"] {
            std::fs::copy(bundle.join(f), copy.join(f)).unwrap();
        }
        let mut c = config(Stage::Decoder, &dir, 1);
        c.optim.lr = 0.0;
        c.init_from_bundle = init_from_bundle;
        surgwam::train::run(&c, &args(&dir.join(name), &copy)).unwrap();
        candle_core::safetensors::load(copy.join("decoder.safetensors"), &candle_core::Device::Cpu).unwrap()
    };
    let same = |a: &std::collections::HashMap<String, candle_core::Tensor>| {
        original.iter().all(|(k, t)| {
            let u = &a[k];
            t.flatten_all().unwrap().to_vec1::<f32>().unwrap() == u.flatten_all().unwrap().to_vec1::<f32>().unwrap()
        })
    };
    assert!(
        same(&exported(true, "from-bundle")),
        "fine-tuning did not start from the bundle's decoder"
    );
    assert!(
        !same(&exported(false, "seeded")),
        "a seeded decoder equals the bundle's"
    );
}

/// Per-epoch losses and validation scores of a run, without its timings.
fn scores(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            serde_json::json!({"train": v["train"], "val": v["val"], "lr_end": v["lr_end"]})
        })
        .collect()
}

fn frame_cache_files(cache: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(cache)
        .map(|d| d.map(|e| e.unwrap().path()).collect())
        .unwrap_or_default();
    v.retain(|p| p.file_name().unwrap().to_string_lossy().contains("frames-"));
    v.sort();
    v
}

#[test]
fn without_image_terms_the_predictor_stage_takes_points_and_sizes_from_the_latent_cache() {
    // With no image term the stage opens no train frame cache: every batch's points and clip sizes
    // come from its latent cache files (one read per clip), and pixel trajectory units use them.
    let dir = tmp("no-image-terms");
    let bundle = autoencoder_bundle(&dir);
    let run = |units: &str| {
        let mut c = config(Stage::Predictor, &dir, 1);
        c.data.cache = dir.join("cache-predictor");
        let text = format!("[loss]\nrgb = 0.0\nsobel = 0.0\ntemporal_diff = 0.0\ntraj_units = \"{units}\"\n");
        c.loss = TrainConfig::from_toml_str(&text).unwrap().loss;
        let out = dir.join(format!("pred-{units}"));
        surgwam::train::run(&c, &args(&out, &bundle)).unwrap();
        (c.data.cache, scores(&out))
    };
    let (cache, normalised) = run("normalised");
    let (_, pixels) = run("pixels");
    let files = frame_cache_files(&cache);
    assert!(
        files
            .iter()
            .all(|p| !p.file_name().unwrap().to_string_lossy().starts_with("frames-train-")),
        "{files:?}"
    );
    let position = |s: &[serde_json::Value]| s[0]["train"]["traj_position"].as_f64().unwrap();
    assert!(position(&normalised).is_finite() && position(&pixels).is_finite());
    // The 160 x 90 clips' sizes reached the loss: their vertical errors are weighed 90 / 160.
    assert_ne!(position(&normalised), position(&pixels));
}

#[test]
fn frames_stream_from_a_cache_built_once_and_rebuilt_when_truncated() {
    let dir = tmp("frames");
    let c = config(Stage::Autoencoder, &dir, 2);
    let first = dir.join("first");
    surgwam::train::run(&c, &args(&first, &dir.join("b1"))).unwrap();
    // One file per split beside the latent cache, at the model's 64 x 64.
    let files = frame_cache_files(&c.data.cache);
    let names: Vec<String> = files
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names.len(), 2, "{names:?}");
    assert!(
        names[0].starts_with("frames-train-64-") && names[1].starts_with("frames-val-64-"),
        "{names:?}"
    );
    let train_file = &files[0];
    let stamp = std::fs::metadata(train_file).unwrap().modified().unwrap();

    // A second run reuses the files and trains on the same values: same losses, bit for bit.
    let second = dir.join("second");
    surgwam::train::run(&c, &args(&second, &dir.join("b2"))).unwrap();
    assert_eq!(
        std::fs::metadata(train_file).unwrap().modified().unwrap(),
        stamp,
        "rebuilt needlessly"
    );
    assert_eq!(scores(&first), scores(&second));

    // A truncated file is rebuilt, and the run is still the same run.
    let len = std::fs::metadata(train_file).unwrap().len();
    let f = std::fs::OpenOptions::new().write(true).open(train_file).unwrap();
    f.set_len(len / 3).unwrap();
    drop(f);
    let third = dir.join("third");
    surgwam::train::run(&c, &args(&third, &dir.join("b3"))).unwrap();
    assert_eq!(std::fs::metadata(train_file).unwrap().len(), len);
    assert_eq!(scores(&first), scores(&third));
    assert_eq!(frame_cache_files(&c.data.cache), files, "no temporary files are left");
}

#[test]
fn a_signal_stops_the_run_keeping_the_last_epoch_and_exporting_the_best() {
    use std::sync::atomic::AtomicBool;
    use std::sync::Arc;
    let dir = tmp("interrupt");
    let bundle = autoencoder_bundle(&dir);
    let c = config(Stage::Predictor, &dir, 3);
    let run = dir.join("run");
    let mut first = args(&run, &bundle);
    first.stop_after_epochs = Some(1);
    let o = surgwam::train::run(&c, &first).unwrap();
    assert!(o.paused && !o.interrupted && o.epochs_completed == 1);
    // Remove the export, to see the interrupted run write it again.
    let exported = bundle.join("predictor_chunked.safetensors");
    std::fs::remove_file(&exported).unwrap();
    std::fs::remove_file(bundle.join(surgwam::model::bundle::CHECKSUMS)).unwrap();
    // The signal arrives before the first step of epoch 2.
    let mut second = args(&run, &bundle);
    second.resume = true;
    second.interrupt = Some(Arc::new(AtomicBool::new(true)));
    let o = surgwam::train::run(&c, &second).unwrap();
    assert!(o.interrupted && !o.paused, "not reported as interrupted");
    assert_eq!(o.epochs_completed, 1, "the unfinished epoch must not count");
    assert!(exported.exists(), "the best weights were not exported");
    assert!(run.join("loss_curve.png").exists());
    assert_eq!(train_losses(&run).len(), 1);
    // And the run goes on from the last finished epoch.
    let mut third = args(&run, &bundle);
    third.resume = true;
    let o = surgwam::train::run(&c, &third).unwrap();
    assert_eq!(o.epochs_completed, 3);
    assert_eq!(train_losses(&run).len(), 3);
}

#[test]
fn a_diverging_run_stops_without_writing_a_checkpoint_it_cannot_resume_from() {
    let dir = tmp("diverge");
    let mut c = config(Stage::Autoencoder, &dir, 2);
    c.optim.lr = 1e30;
    let run = dir.join("run");
    let err = surgwam::train::run(&c, &args(&run, &dir.join("bundle")))
        .err()
        .expect("a diverging run must stop");
    let msg = format!("{err:#}");
    assert!(msg.contains("stopping"), "{msg}");
    // Nothing non-finite or diverged was saved: the first epoch never finished.
    for f in ["latest.ckpt.safetensors", "best.safetensors"] {
        assert!(!run.join(f).exists(), "{f} was written by a diverged run: {msg}");
    }
}

#[test]
fn a_second_run_on_the_same_directory_is_refused_naming_the_holder() {
    let dir = tmp("lock");
    let run = dir.join("ae");
    std::fs::create_dir_all(&run).unwrap();
    // Another process holds the run: simulated by holding the lock file here.
    let held = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(run.join(".lock"))
        .unwrap();
    held.try_lock().unwrap();
    std::fs::write(run.join(".lock"), "4242").unwrap();
    let c = config(Stage::Autoencoder, &dir, 1);
    let msg = format!(
        "{:#}",
        surgwam::train::run(&c, &args(&run, &dir.join("bundle")))
            .err()
            .expect("a second run must be refused")
    );
    assert!(msg.contains("in use by another training process (pid 4242)"), "{msg}");
    assert!(
        !run.join("metrics.jsonl").exists(),
        "the refused run wrote into the directory"
    );
    drop(held);
    // Another test of this process may start a child process while `held` is open: the child's copy
    // of the descriptor holds the lock until it execs, so the lock can outlive `drop` by a moment.
    let mut tries = 0;
    while let Err(e) = surgwam::train::run(&c, &args(&run, &dir.join("bundle"))) {
        let msg = format!("{e:#}");
        assert!(
            tries < 50 && msg.contains("in use by another training process"),
            "the run after the lock was released: {msg}"
        );
        tries += 1;
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
}

#[test]
fn a_predictor_resume_against_other_frozen_weights_is_refused() {
    let dir = tmp("frozen");
    let bundle = autoencoder_bundle(&dir);
    let c = config(Stage::Predictor, &dir, 2);
    let run = dir.join("run");
    let mut first = args(&run, &bundle);
    first.stop_after_epochs = Some(1);
    surgwam::train::run(&c, &first).unwrap();
    // The bundle's decoder is replaced by another one (a retrained autoencoder's).
    let other = dir.join("other");
    let mut c2 = config(Stage::Autoencoder, &dir, 1);
    c2.seed = 99;
    surgwam::train::run(&c2, &args(&dir.join("ae2"), &other)).unwrap();
    resume_is_refused_after_replacing(&c, &run, &bundle, &other, "decoder.safetensors");
}

/// Copies `file` from the bundle `from` into `bundle` (with fresh checksums) and checks that
/// resuming `run` with `cfg` is then refused, naming the file.
fn resume_is_refused_after_replacing(cfg: &TrainConfig, run: &Path, bundle: &Path, from: &Path, file: &str) {
    std::fs::copy(from.join(file), bundle.join(file)).unwrap();
    surgwam::model::bundle::write_checksums(bundle).unwrap();
    let mut resumed = args(run, bundle);
    resumed.resume = true;
    let msg = format!(
        "{:#}",
        surgwam::train::run(cfg, &resumed)
            .err()
            .expect("other frozen weights must be refused")
    );
    assert!(msg.contains("other frozen weights") && msg.contains(file), "{msg}");
}

#[test]
fn the_predictor_stage_can_start_from_the_bundles_predictor() {
    let dir = tmp("predictor-init");
    let bundle = autoencoder_bundle(&dir);
    let c = config(Stage::Predictor, &dir, 1);
    surgwam::train::run(&c, &args(&dir.join("first"), &bundle)).unwrap();
    let file = bundle.join("predictor_chunked.safetensors");
    let trained = candle_core::safetensors::load(&file, &candle_core::Device::Cpu).unwrap();
    // A second stage at learning rate 0 from the bundle exports what it started from.
    let mut again = c.clone();
    again.optim.lr = 0.0;
    again.init_from_bundle = true;
    surgwam::train::run(&again, &args(&dir.join("second"), &bundle)).unwrap();
    let exported = candle_core::safetensors::load(&file, &candle_core::Device::Cpu).unwrap();
    assert_eq!(trained.len(), exported.len());
    for (k, t) in &trained {
        assert_eq!(max_abs_diff(t, &exported[k]), 0.0, "{k} changed");
    }
    // Without it the run starts from a seeded draw, not the bundle's weights.
    let mut seeded = again.clone();
    seeded.init_from_bundle = false;
    surgwam::train::run(&seeded, &args(&dir.join("third"), &bundle)).unwrap();
    let fresh = candle_core::safetensors::load(&file, &candle_core::Device::Cpu).unwrap();
    assert!(trained.iter().any(|(k, t)| max_abs_diff(t, &fresh[k]) > 0.0));
}

#[test]
fn metrics_lost_after_the_checkpoint_are_rebuilt_from_it_on_resume() {
    let dir = tmp("metrics");
    let c = config(Stage::Autoencoder, &dir, 2);
    let run = dir.join("ae");
    let mut first = args(&run, &dir.join("bundle"));
    first.stop_after_epochs = Some(1);
    surgwam::train::run(&c, &first).unwrap();
    let metrics = run.join("metrics.jsonl");
    let line = std::fs::read_to_string(&metrics).unwrap();
    assert_eq!(line.lines().count(), 1);
    // A kill right after the checkpoint's rename, before the line reached the file: 0 bytes.
    std::fs::write(&metrics, "").unwrap();
    let mut resumed = args(&run, &dir.join("bundle"));
    resumed.resume = true;
    surgwam::train::run(&c, &resumed).unwrap();
    let text = std::fs::read_to_string(&metrics).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 2, "{text}");
    assert_eq!(
        format!("{}\n", lines[0]),
        line,
        "epoch 1's line was not restored as written"
    );
}

#[test]
fn a_real_sigterm_stops_the_training_binary_with_its_checkpoint_and_export() {
    let dir = tmp("sigterm");
    let bundle = autoencoder_bundle(&dir);
    // The decoder stage trains a freshly seeded decoder: its export replaces the autoencoder's.
    let decoder = bundle.join(surgwam::model::bundle::DECODER);
    let before = std::fs::read(&decoder).unwrap();
    let mut c = config(Stage::Decoder, &dir, 500);
    c.schedule.patience = 500;
    let toml_path = dir.join("decoder.toml");
    std::fs::write(&toml_path, toml::to_string_pretty(&c).unwrap()).unwrap();
    let run = dir.join("run");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_surgwam-train"))
        .arg("--config")
        .arg(&toml_path)
        .arg("--out")
        .arg(&run)
        .arg("--bundle")
        .arg(&bundle)
        .arg("--no-progress")
        .stderr(std::process::Stdio::piped())
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Once an epoch is finished, SIGTERM it.
    let started = std::time::Instant::now();
    while std::fs::read_to_string(run.join("metrics.jsonl")).map_or(0, |t| t.lines().count()) < 1 {
        assert!(started.elapsed().as_secs() < 300, "no epoch finished in 5 minutes");
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run ended before it was signalled"
        );
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    let killed = std::process::Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success(),
        "an interrupted run must exit non-zero:\n{stderr}"
    );
    assert!(stderr.contains("SIGTERM") && stderr.contains("--resume"), "{stderr}");
    // Exported, and a checkpoint of a finished epoch to resume from.
    assert_ne!(std::fs::read(&decoder).unwrap(), before, "no export:\n{stderr}");
    assert!(bundle.join(surgwam::model::bundle::CHECKSUMS).exists());
    let state = checkpoint::load(&run.join("latest.ckpt.safetensors")).unwrap().state;
    assert!(state.epoch >= 1);
    assert_eq!(train_losses(&run).len(), state.epoch);
}

#[test]
fn the_composer_stage_learns_on_the_predictors_forecasts_and_its_bundle_composes_frames() {
    use surgwam::model::{bundle, RolloutMode, WorldModel};
    let dir = tmp("composer");
    let bundle_dir = autoencoder_bundle(&dir);
    surgwam::train::run(
        &config(Stage::Predictor, &dir, 1),
        &args(&dir.join("pred"), &bundle_dir),
    )
    .unwrap();
    // A bundle that asks for the composer but lacks its file is refused by name.
    let cfg_path = bundle_dir.join(bundle::CONFIG);
    let direct_toml = std::fs::read_to_string(&cfg_path).unwrap();
    assert!(direct_toml.contains("composition = \"direct\""), "{direct_toml}");
    let composer_toml = direct_toml.replace("composition = \"direct\"", "composition = \"composer\"");
    std::fs::write(&cfg_path, &composer_toml).unwrap();
    bundle::write_checksums(&bundle_dir).unwrap();
    let err = WorldModel::load(&bundle_dir, None, &candle_core::Device::Cpu)
        .err()
        .expect("a composer bundle without composer.safetensors loaded");
    assert!(format!("{err:#}").contains(bundle::COMPOSER), "{err:#}");
    std::fs::write(&cfg_path, &direct_toml).unwrap();
    bundle::write_checksums(&bundle_dir).unwrap();

    let run = dir.join("composer");
    let c = config(Stage::Composer, &dir, 4);
    surgwam::train::run(&c, &args(&run, &bundle_dir)).unwrap();
    let l = train_losses(&run);
    assert!(l[3] < l[0], "composer loss did not fall: {l:?}");
    assert!(bundle_dir.join(bundle::COMPOSER).exists(), "composer not exported");

    // With the composer switched on, the bundle composes frames that differ from direct decoding.
    let direct = WorldModel::load(&bundle_dir, None, &candle_core::Device::Cpu).unwrap();
    std::fs::write(&cfg_path, &composer_toml).unwrap();
    bundle::write_checksums(&bundle_dir).unwrap();
    let composed = WorldModel::load(&bundle_dir, None, &candle_core::Device::Cpu).unwrap();
    let dev = candle_core::Device::Cpu;
    let side = composed.cfg.encoder.image_size;
    let frames = candle_core::Tensor::rand(0f32, 1.0, (1, 5, 3, side, side), &dev).unwrap();
    let points = candle_core::Tensor::rand(0.3f32, 0.7, (1, 5, 2), &dev).unwrap();
    let a = composed
        .forecast(&frames, &points, RolloutMode::Chunked, 15, true)
        .unwrap()
        .frames
        .unwrap();
    let b = direct
        .forecast(&frames, &points, RolloutMode::Chunked, 15, true)
        .unwrap()
        .frames
        .unwrap();
    assert_eq!(a.dims(), &[1, 15, 3, side, side]);
    assert!(max_abs_diff(&a, &b) > 1e-3, "the composer changed nothing");
    let (lo, hi) = (
        a.min_all().unwrap().to_scalar::<f32>().unwrap(),
        a.max_all().unwrap().to_scalar::<f32>().unwrap(),
    );
    assert!((0.0..=1.0).contains(&lo) && (0.0..=1.0).contains(&hi), "{lo} {hi}");

    // Trained with the tool layer moved by the true tip instead: the same seed and draws give a
    // different loss from the first step on (the option reaches the loss), it still falls, and
    // validation scores the forecast motion, as served.
    let truth_run = dir.join("composer-truth");
    let mut t = config(Stage::Composer, &dir, 4);
    t.composer.tool_motion = surgwam::train::ToolMotion::Truth;
    surgwam::train::run(&t, &args(&truth_run, &bundle_dir)).unwrap();
    let lt = train_losses(&truth_run);
    assert!(
        lt[3] < lt[0],
        "composer loss with the true tool motion did not fall: {lt:?}"
    );
    assert!(
        (lt[0] - l[0]).abs() > 1e-9,
        "the true tool motion changed nothing: {lt:?} {l:?}"
    );

    // The shipped kind: motion layers (the bundle's [decoder.composer] says so), trained the same
    // way, exported, loaded and composing frames in [0, 1] that differ from direct decoding.
    // (Trained on the bundle decoding directly, its old composer file gone: that file has the two
    // maps' shape, and a bundle whose composer file does not fit its config does not load.)
    assert!(direct_toml.contains("motion_layers = 0"), "{direct_toml}");
    let layered_toml = direct_toml.replace("motion_layers = 0", "motion_layers = 2");
    std::fs::write(&cfg_path, &layered_toml).unwrap();
    std::fs::remove_file(bundle_dir.join(bundle::COMPOSER)).unwrap();
    bundle::write_checksums(&bundle_dir).unwrap();
    // (With the moving-pixel term on as well, so the stage runs it.)
    let layered_run = dir.join("composer-layers");
    let mut tl = t.clone();
    tl.composer.motion_weight = 1.0;
    surgwam::train::run(&tl, &args(&layered_run, &bundle_dir)).unwrap();
    let ll = train_losses(&layered_run);
    assert!(ll[3] < ll[0], "motion-layer composer loss did not fall: {ll:?}");
    let layered_toml = layered_toml.replace("composition = \"direct\"", "composition = \"composer\"");
    std::fs::write(&cfg_path, &layered_toml).unwrap();
    bundle::write_checksums(&bundle_dir).unwrap();
    let layered = WorldModel::load(&bundle_dir, None, &dev).unwrap();
    let c = layered
        .forecast(&frames, &points, RolloutMode::Chunked, 15, true)
        .unwrap()
        .frames
        .unwrap();
    assert!(max_abs_diff(&c, &b) > 1e-3, "the motion layers changed nothing");
    assert!(
        max_abs_diff(&c, &a) > 1e-3,
        "the motion layers composed what the two maps did"
    );
    let (lo, hi) = (
        c.min_all().unwrap().to_scalar::<f32>().unwrap(),
        c.max_all().unwrap().to_scalar::<f32>().unwrap(),
    );
    assert!((0.0..=1.0).contains(&lo) && (0.0..=1.0).contains(&hi), "{lo} {hi}");
}

/// `loss.oneshot_teacher` on a config of this file (TOML, since the field is the crate's).
fn with_teacher(c: &TrainConfig, weight: f64) -> TrainConfig {
    let text = toml::to_string(c)
        .unwrap()
        .replace("oneshot_teacher = 0.0\n", &format!("oneshot_teacher = {weight:?}\n"));
    assert!(text.contains(&format!("oneshot_teacher = {weight:?}")));
    TrainConfig::from_toml_str(&text).unwrap()
}

#[test]
fn the_chunked_stage_trains_towards_the_bundles_oneshot_forecast_and_keeps_its_teacher() {
    let dir = tmp("teacher");
    let bundle = autoencoder_bundle(&dir);
    let chunked = config(Stage::Predictor, &dir, 2);
    let taught = with_teacher(&chunked, 5.0);
    // No one-shot predictor in the bundle: refused before a step, naming the file.
    let msg = format!(
        "{:#}",
        surgwam::train::run(&taught, &args(&dir.join("none"), &bundle))
            .err()
            .expect("a teacher the bundle lacks must be refused")
    );
    assert!(msg.contains("predictor_oneshot.safetensors"), "{msg}");
    // Two epochs, so the config's ramp (0 to 1 over epochs 0-2) would be 0.5 in the second: a
    // one-shot run feeds nothing back, and its log says so.
    let mut oneshot = config(Stage::Predictor, &dir, 2);
    oneshot.mode = surgwam::model::RolloutMode::Oneshot;
    surgwam::train::run(&oneshot, &args(&dir.join("oneshot"), &bundle)).unwrap();
    let rhos: Vec<f64> = std::fs::read_to_string(dir.join("oneshot").join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["sampling_probability"]
                .as_f64()
                .unwrap()
        })
        .collect();
    assert_eq!(rhos, [0.0, 0.0], "a one-shot run logs no scheduled sampling");

    let run = dir.join("run");
    let mut first = args(&run, &bundle);
    first.stop_after_epochs = Some(1);
    surgwam::train::run(&taught, &first).unwrap();
    let line: serde_json::Value = serde_json::from_str(
        std::fs::read_to_string(run.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .next()
            .unwrap(),
    )
    .unwrap();
    assert!(line["train"]["teacher"].as_f64().unwrap() > 0.0, "{line}");
    assert_eq!(
        line["val"]["terms"]["teacher"].as_f64().unwrap(),
        0.0,
        "validation scores leave it out"
    );
    // Without the teacher the same run trains another predictor: its training totals differ (they
    // hold the term), and so does its validation, which leaves the term out and sees only weights.
    let plain = dir.join("plain");
    let mut plain_args = args(&plain, &bundle);
    plain_args.stop_after_epochs = Some(1);
    surgwam::train::run(&chunked, &plain_args).unwrap();
    assert_ne!(train_losses(&plain), train_losses(&run));
    let val = |run: &Path| scores(run)[0]["val"]["score"].as_f64().unwrap();
    assert_ne!(val(&plain), val(&run), "the teacher's gradient moved the weights");

    // Another one-shot predictor in the bundle: the resume is refused, naming the teacher's file.
    let mut other = oneshot.clone();
    other.seed = 99;
    let elsewhere = dir.join("elsewhere");
    std::fs::create_dir_all(&elsewhere).unwrap();
    for f in ["config.toml", "encoder.safetensors", "decoder.safetensors"] {
        std::fs::copy(bundle.join(f), elsewhere.join(f)).unwrap();
    }
    surgwam::model::bundle::write_checksums(&elsewhere).unwrap();
    surgwam::train::run(&other, &args(&dir.join("oneshot2"), &elsewhere)).unwrap();
    resume_is_refused_after_replacing(&taught, &run, &bundle, &elsewhere, "predictor_oneshot.safetensors");
}

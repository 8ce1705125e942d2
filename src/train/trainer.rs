//! The training loop, one readable function from top to bottom (nanoGPT style), for every stage.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use serde::Serialize;

use super::adamw::AdamW;
use super::checkpoint::{self, TrainState};
use super::config::{Stage, TrainConfig};
use super::objective::LossTerms;
use super::schedule;
use super::task::{ComposerTask, PredictorTask, ReconstructionTask, StageTask};
use super::validate::Validation;
use crate::data::{Dataset, Split};
use crate::files::write_atomic;
use crate::model::composer::Composer;
use crate::model::init::seeded_var_builder;
use crate::model::weights::first_non_finite;
use crate::model::{bundle, Decoder, ModelConfig, Predictor, RolloutMode, WorldModel};
use crate::rng::Rng;

/// Where a run writes and what it starts from, besides its config.
pub struct RunArgs {
    /// Run directory: checkpoints, metrics.jsonl, loss_curve.png.
    pub out: PathBuf,
    /// Model bundle: read for frozen parts, written with the trained component at the end.
    pub bundle: PathBuf,
    /// Encoder weights instead of the bundle's (decoder stage on real SurgMotion weights).
    pub encoder_weights: Option<PathBuf>,
    /// Continue from the run directory's last checkpoint.
    pub resume: bool,
    /// Draw a progress bar (otherwise one line per epoch).
    pub progress: bool,
    /// The device to train on (the binary's `--device`).
    pub device: Device,
    /// Stop after this many epochs in this invocation, as if the process were killed at an epoch
    /// boundary (the run continues with `resume`); the best weights so far are still exported.
    pub stop_after_epochs: Option<usize>,
    /// Set (by SIGTERM / SIGINT, `interrupt::on_signal`) to stop at the next step: the unfinished
    /// epoch is dropped, the last finished one stays the checkpoint, and the best weights so far
    /// are exported.
    pub interrupt: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
}

#[derive(Debug, Clone, Serialize)]
struct EpochLog<'a> {
    epoch: usize,
    stage: Stage,
    mode: &'a str,
    lr_end: f64,
    sampling_probability: f64,
    seconds: f64,
    val_seconds: f64,
    train: LossTerms,
    val: &'a Validation,
    best_epoch: Option<usize>,
}

/// How a run ended.
pub struct Outcome {
    /// Epochs completed, resumed ones included.
    pub epochs_completed: usize,
    /// Epoch of the best validation score.
    pub best_epoch: Option<usize>,
    /// The best validation score (lower is better).
    pub best_score: Option<f64>,
    /// Stopped by early stopping (the score stopped improving).
    pub stopped_early: bool,
    /// Stopped by `stop_after_epochs` before the epoch limit.
    pub paused: bool,
    /// Stopped by `RunArgs::interrupt` (a signal) in the middle of an epoch.
    pub interrupted: bool,
    /// Wall time of each epoch run in this process.
    pub seconds_per_epoch: Vec<f64>,
    /// Peak resident memory of the process in MB, where the platform reports it.
    pub peak_rss_mb: Option<f64>,
}

/// What the stage trains, and the model around it.
struct Setup {
    model: WorldModel,
    predictor: Option<Predictor>,
    /// The predictor stage's frozen one-shot teacher (`loss.oneshot_teacher`).
    teacher: Option<Predictor>,
    composer: Option<Composer>,
    vars: VarMap,
}

fn setup(cfg: &TrainConfig, args: &RunArgs, device: &Device) -> anyhow::Result<Setup> {
    let vars = VarMap::new();
    let vb = seeded_var_builder(&vars, cfg.seed, device);
    match cfg.stage {
        Stage::Autoencoder => {
            let mcfg = match &cfg.model_config {
                Some(p) => ModelConfig::from_toml_str(
                    &std::fs::read_to_string(p).with_context(|| format!("cannot read {}", p.display()))?,
                )?,
                None => ModelConfig::preset(&cfg.preset)?,
            };
            let model = WorldModel::build(&mcfg, vb.pp("encoder"), vb.pp("decoder"), None, None)?;
            Ok(Setup {
                model,
                predictor: None,
                teacher: None,
                composer: None,
                vars,
            })
        }
        Stage::Decoder => {
            let mut model = WorldModel::load_frozen(&args.bundle, args.encoder_weights.as_deref(), device)?;
            model.decoder = Decoder::new(&model.cfg.decoder, &model.cfg.encoder, vb.pp("decoder"))?;
            if cfg.init_from_bundle {
                init_from_bundle(
                    &vars,
                    &args.bundle.join(bundle::DECODER),
                    "decoder.",
                    &cfg.init_fresh,
                    device,
                )?;
            }
            Ok(Setup {
                model,
                predictor: None,
                teacher: None,
                composer: None,
                vars,
            })
        }
        Stage::Predictor => {
            let mut model = WorldModel::load_frozen(&args.bundle, args.encoder_weights.as_deref(), device)?;
            let teacher = match cfg.loss.oneshot_teacher != 0.0 {
                true => {
                    let loaded = model.attach_predictor(&args.bundle, RolloutMode::Oneshot, device, DType::F32)?;
                    anyhow::ensure!(
                        loaded,
                        "loss.oneshot_teacher: the bundle {} has no {}",
                        args.bundle.display(),
                        bundle::predictor(RolloutMode::Oneshot)
                    );
                    model.oneshot.take()
                }
                false => None,
            };
            let c = &model.cfg;
            let predictor = Predictor::new(&c.predictor, &c.encoder, &c.rollout, cfg.mode, vb)?
                .with_prior(model.trajectory_prior.clone())?;
            if cfg.init_from_bundle {
                init_from_bundle(
                    &vars,
                    &args.bundle.join(bundle::predictor(cfg.mode)),
                    "",
                    &cfg.init_fresh,
                    device,
                )?;
            }
            Ok(Setup {
                model,
                predictor: Some(predictor),
                teacher,
                composer: None,
                vars,
            })
        }
        Stage::Composer => {
            let model = WorldModel::load(&args.bundle, args.encoder_weights.as_deref(), device)?;
            model.predictor(cfg.mode).with_context(|| {
                format!(
                    "the composer stage learns on the {} predictor's forecasts",
                    cfg.mode.as_str()
                )
            })?;
            let c = &model.cfg.decoder;
            let composer = Composer::new(&c.composer, c, &model.cfg.encoder, model.cfg.rollout.horizon, vb)?;
            if cfg.init_from_bundle {
                init_from_bundle(&vars, &args.bundle.join(bundle::COMPOSER), "", &cfg.init_fresh, device)?;
            }
            Ok(Setup {
                model,
                predictor: None,
                teacher: None,
                composer: Some(composer),
                vars,
            })
        }
    }
}

/// Writes the trained component(s) into the bundle (atomically), as the files `WorldModel::load` reads.
pub(crate) fn export(
    cfg: &TrainConfig,
    vars_tensors: &std::collections::HashMap<String, Tensor>,
    model_cfg: &ModelConfig,
    bundle_dir: &Path,
) -> anyhow::Result<Vec<PathBuf>> {
    let mut written = Vec::new();
    let mut write = |file: String, prefix: &str| -> anyhow::Result<()> {
        let part: Vec<(String, &Tensor)> = vars_tensors
            .iter()
            .filter_map(|(k, t)| {
                if prefix.is_empty() {
                    Some((k.clone(), t))
                } else {
                    k.strip_prefix(prefix).map(|s| (s.to_string(), t))
                }
            })
            .collect();
        anyhow::ensure!(!part.is_empty(), "nothing to export for {file}");
        let mut part = part;
        part.sort_by(|a, b| a.0.cmp(&b.0));
        let bytes = safetensors::serialize(part.iter().map(|(k, t)| (k.as_str(), *t)), None)?;
        let path = bundle_dir.join(file);
        write_atomic(&path, &bytes)?;
        written.push(path);
        Ok(())
    };
    match cfg.stage {
        Stage::Autoencoder => {
            write(bundle::ENCODER.into(), "encoder.")?;
            write(bundle::DECODER.into(), "decoder.")?;
            write_atomic(&bundle_dir.join(bundle::CONFIG), model_cfg.to_toml_string()?.as_bytes())?;
            written.push(bundle_dir.join(bundle::CONFIG));
        }
        Stage::Decoder => write(bundle::DECODER.into(), "decoder.")?,
        Stage::Predictor => write(bundle::predictor(cfg.mode), "")?,
        Stage::Composer => write(bundle::COMPOSER.into(), "")?,
    }
    written.push(bundle::write_checksums(bundle_dir)?);
    Ok(written)
}

/// Takes the exclusive lock of a run directory (`<out>/.lock`, holding the owner's PID), or says which
/// process holds it.
fn lock_run_dir(out: &Path) -> anyhow::Result<std::fs::File> {
    let path = out.join(".lock");
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .read(true)
        .write(true)
        .open(&path)
        .with_context(|| format!("cannot open the run lock {}", path.display()))?;
    match f.try_lock() {
        Ok(()) => {}
        Err(std::fs::TryLockError::WouldBlock) => {
            let holder = std::fs::read_to_string(&path).unwrap_or_default();
            bail!(
                "the run directory {} is in use by another training process (pid {}); two runs must not share \
                 an --out directory. Wait for it, stop it, or choose another --out",
                out.display(),
                holder.trim()
            );
        }
        Err(std::fs::TryLockError::Error(e)) => {
            return Err(e).with_context(|| format!("cannot lock {}", path.display()));
        }
    }
    use std::io::Seek;
    f.set_len(0)?;
    f.seek(std::io::SeekFrom::Start(0))?;
    write!(f, "{}", std::process::id())?;
    f.flush()?;
    Ok(f)
}

/// The frozen weights a stage trains on, by file name and sha256 (the checkpoint keeps them):
/// `load_frozen` lists the encoder first and the decoder second; a predictor stage's one-shot
/// teacher (`attach_predictor`) follows them.
fn frozen_sha256(cfg: &TrainConfig, model: &WorldModel) -> Vec<(String, String)> {
    let frozen = match cfg.stage {
        Stage::Autoencoder => 0,
        Stage::Decoder => 1,
        Stage::Predictor => {
            let teacher = bundle::predictor(RolloutMode::Oneshot);
            let mut v: Vec<_> = model.weights_sha256.iter().take(2).cloned().collect();
            v.extend(model.weights_sha256.iter().filter(|(f, _)| *f == teacher).cloned());
            return v;
        }
        // Everything it was loaded with but its own file.
        Stage::Composer => {
            return model
                .weights_sha256
                .iter()
                .filter(|(f, _)| f != bundle::COMPOSER)
                .cloned()
                .collect()
        }
    };
    model.weights_sha256.iter().take(frozen).cloned().collect()
}

/// The first (by name) variable holding NaN or infinity.
fn first_non_finite_var(vars: &VarMap) -> anyhow::Result<Option<String>> {
    let data = vars.data().lock().unwrap();
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        if first_non_finite(data[name].as_tensor())?.is_some() {
            return Ok(Some(name.clone()));
        }
    }
    Ok(None)
}

fn var_tensors(vars: &VarMap) -> std::collections::HashMap<String, Tensor> {
    vars.data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
        .collect()
}

/// `init_from_bundle`: the stage's variables from the bundle's file of the component it trains
/// (`prefix`: the variables' name prefix the file's keys lack; `fresh`: `TrainConfig::init_fresh`).
fn init_from_bundle(vars: &VarMap, path: &Path, prefix: &str, fresh: &[String], device: &Device) -> anyhow::Result<()> {
    let tensors = candle_core::safetensors::load(path, device)
        .with_context(|| format!("init_from_bundle: cannot read {}", path.display()))?;
    let left_fresh = set_vars_except(vars, &tensors, prefix, fresh)
        .with_context(|| format!("init_from_bundle: {}", path.display()))?;
    for name in left_fresh {
        tracing::warn!(
            "init_from_bundle: {name} is not in {}; left at its fresh initialisation",
            path.display()
        );
    }
    Ok(())
}

/// Sets every variable of `vars` from `tensors`, whose keys are the variable names without `prefix`
/// (cast to the variable's dtype). A variable the file lacks, or holds with another shape, is an error.
fn set_vars(vars: &VarMap, tensors: &std::collections::HashMap<String, Tensor>, prefix: &str) -> anyhow::Result<()> {
    set_vars_except(vars, tensors, prefix, &[]).map(|_| ())
}

/// `set_vars`, except that a variable the file lacks whose key starts with one of `fresh` is left as it
/// is; returns those keys, sorted.
fn set_vars_except(
    vars: &VarMap,
    tensors: &std::collections::HashMap<String, Tensor>,
    prefix: &str,
    fresh: &[String],
) -> anyhow::Result<Vec<String>> {
    let mut left = Vec::new();
    for (name, var) in vars.data().lock().unwrap().iter() {
        let key = name.strip_prefix(prefix).unwrap_or(name);
        let Some(t) = tensors.get(key) else {
            if fresh.iter().any(|f| key.starts_with(f.as_str())) {
                left.push(key.to_string());
                continue;
            }
            anyhow::bail!("no tensor {key}");
        };
        var.set(&t.to_dtype(var.dtype())?)
            .with_context(|| format!("{key} has shape {:?}, the variable {:?}", t.dims(), var.dims()))?;
    }
    left.sort();
    Ok(left)
}

fn peak_rss_mb() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

fn limit(n: usize, max: usize) -> usize {
    if max == 0 {
        n
    } else {
        n.min(max)
    }
}

/// Trains one stage: resumes or starts, runs the epochs, and writes the trained component to the bundle.
pub fn run(cfg: &TrainConfig, args: &RunArgs) -> anyhow::Result<Outcome> {
    let device = args.device.clone();
    let config_toml = toml::to_string_pretty(cfg)?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    // One run per directory: held until this function returns (the OS drops it if the process dies).
    let _lock = lock_run_dir(&args.out)?;
    let latest = args.out.join("latest.ckpt.safetensors");
    let best = args.out.join("best.safetensors");
    let metrics_path = args.out.join("metrics.jsonl");

    // Model and what this stage trains.
    let Setup {
        model,
        predictor,
        teacher,
        composer,
        vars,
    } = setup(cfg, args, &device)?;
    let mcfg = model.cfg.clone();
    let mut opt = AdamW::new(&vars, cfg.optim.clone())?;
    let mut state = TrainState {
        epoch: 0,
        rng_state: Rng::new(cfg.seed).state(),
        best_score: None,
        best_epoch: None,
        bad_epochs: 0,
        config_toml: config_toml.clone(),
        frozen_sha256: frozen_sha256(cfg, &model),
        log: Vec::new(),
    };
    if args.resume && latest.exists() {
        let ckpt = checkpoint::load(&latest)?;
        let saved = TrainConfig::from_toml_str(&ckpt.state.config_toml)
            .with_context(|| format!("{} holds an unreadable training config", latest.display()))?;
        if !same_run(&saved, cfg) {
            bail!(
                "{} was written with another training config; resume with the same config (only \
                 schedule.max_epochs and schedule.patience may change) or start a new run directory",
                latest.display()
            );
        }
        if saved.schedule.max_epochs != cfg.schedule.max_epochs || saved.schedule.patience != cfg.schedule.patience {
            eprintln!(
                "resuming with max_epochs {} (was {}) and patience {} (was {}): the learning-rate schedule follows the new length",
                cfg.schedule.max_epochs, saved.schedule.max_epochs, cfg.schedule.patience, saved.schedule.patience
            );
        }
        let frozen = frozen_sha256(cfg, &model);
        if !ckpt.state.frozen_sha256.is_empty() && ckpt.state.frozen_sha256 != frozen {
            let show =
                |v: &[(String, String)]| v.iter().map(|(f, h)| format!("{f} {h}")).collect::<Vec<_>>().join(", ");
            bail!(
                "{} was trained on other frozen weights than the bundle {} holds now:\n  checkpoint: {}\n  bundle:     {}\n\
                 resume against the bundle the run started with, or start a new run directory",
                latest.display(),
                args.bundle.display(),
                show(&ckpt.state.frozen_sha256),
                show(&frozen)
            );
        }
        ckpt.restore(&vars, &mut opt)?;
        state = TrainState {
            config_toml: config_toml.clone(),
            ..ckpt.state.clone()
        };
        eprintln!("resumed from {} after epoch {}", latest.display(), state.epoch);
    } else if args.resume {
        eprintln!("no checkpoint at {}: starting from scratch", latest.display());
    }
    // metrics.jsonl holds exactly the completed epochs: rebuilt (atomically) from the checkpoint,
    // which carries every epoch's line; a checkpoint written before it did keeps the file's lines of
    // the epochs it completed.
    let kept: Vec<String> = if !state.log.is_empty() || state.epoch == 0 {
        state.log.clone()
    } else {
        std::fs::read_to_string(&metrics_path)
            .unwrap_or_default()
            .lines()
            .filter(|l| {
                serde_json::from_str::<serde_json::Value>(l)
                    .ok()
                    .and_then(|v| v["epoch"].as_u64())
                    .is_some_and(|e| (e as usize) <= state.epoch)
            })
            .map(str::to_string)
            .collect()
    };
    write_atomic(
        &metrics_path,
        kept.iter().map(|l| format!("{l}\n")).collect::<String>().as_bytes(),
    )?;
    write_atomic(&args.out.join("train.toml"), config_toml.as_bytes())?;

    // Data.
    let root = &cfg.data.root;
    let train_ds = Dataset::open(root, Split::Train, mcfg.encoder.image_size)
        .with_context(|| format!("opening the train split of {}", root.display()))?;
    let val_ds = Dataset::open(root, Split::Val, mcfg.encoder.image_size)
        .with_context(|| format!("opening the val split of {}", root.display()))?;
    let n_train = limit(train_ds.len(), cfg.data.max_train_clips);
    let n_val = limit(val_ds.len(), cfg.data.max_val_clips);
    anyhow::ensure!(
        n_train > 0 && n_val > 0,
        "the train and val splits of {} must hold clips",
        root.display()
    );
    // What the stage computes, over its data (caches opened or built here).
    let task: Box<dyn StageTask + '_> = match cfg.stage {
        Stage::Predictor => {
            let predictor = predictor.context("the predictor stage builds a predictor")?;
            Box::new(PredictorTask::open(
                model, predictor, teacher, cfg, &train_ds, n_train, &val_ds, n_val, &device,
            )?)
        }
        Stage::Autoencoder | Stage::Decoder => Box::new(ReconstructionTask::open(
            model, cfg, &train_ds, n_train, &val_ds, n_val, &device,
        )?),
        Stage::Composer => {
            let composer = composer.context("the composer stage builds a composer")?;
            Box::new(ComposerTask::open(
                model, composer, cfg, &train_ds, n_train, &val_ds, n_val, &device,
            )?)
        }
    };

    let steps_per_epoch = n_train.div_ceil(cfg.batch_size);
    let mut outcome = Outcome {
        epochs_completed: state.epoch,
        best_epoch: state.best_epoch,
        best_score: state.best_score,
        stopped_early: false,
        paused: false,
        interrupted: false,
        seconds_per_epoch: Vec::new(),
        peak_rss_mb: None,
    };
    let first_epoch = state.epoch;
    for epoch in state.epoch..cfg.schedule.max_epochs {
        if args.stop_after_epochs.is_some_and(|n| epoch - first_epoch >= n) {
            eprintln!(
                "stopping after {} epochs as asked; continue with --resume",
                epoch - first_epoch
            );
            outcome.paused = true;
            break;
        }
        let started = Instant::now();
        let mut rng = Rng::from_state(state.rng_state);
        let mut order: Vec<usize> = (0..n_train).collect();
        rng.shuffle(&mut order);
        // Scheduled sampling exists only where predictions are fed back, in the chunked predictor
        // stage; elsewhere nothing reads it, and the log says 0 rather than an unused schedule's value.
        let rho = if cfg.stage == Stage::Predictor && cfg.mode == RolloutMode::Chunked {
            schedule::sampling_probability(epoch as f64, &cfg.sampling)
        } else {
            0.0
        };
        let bar = progress_bar(args.progress, steps_per_epoch, epoch, cfg.schedule.max_epochs);
        let mut sum = LossTerms::default();
        let mut lr = 0.0;
        for (step, clips) in order.chunks(cfg.batch_size).enumerate() {
            if args
                .interrupt
                .as_ref()
                .is_some_and(|f| f.load(std::sync::atomic::Ordering::SeqCst))
            {
                outcome.interrupted = true;
                eprintln!(
                    "interrupted at epoch {} step {}: that epoch is dropped, {} holds epoch {}",
                    epoch + 1,
                    step + 1,
                    latest.display(),
                    state.epoch
                );
                break;
            }
            lr = schedule::learning_rate_at_step(cfg.optim.lr, epoch, step, steps_per_epoch, &cfg.schedule);
            let (loss, terms) = task.loss(clips, rho, &mut rng)?;
            if !terms.total.is_finite() {
                bail!(
                    "the loss became {} at epoch {} step {}; stopping. The last good checkpoint is {}",
                    terms.total,
                    epoch + 1,
                    step + 1,
                    latest.display()
                );
            }
            let grads = loss.backward()?;
            opt.step(&grads, lr).with_context(|| {
                format!(
                    "at epoch {} step {}; the last good checkpoint is {}",
                    epoch + 1,
                    step + 1,
                    latest.display()
                )
            })?;
            sum.add(&terms);
            if let Some(bar) = &bar {
                bar.set_message(format!("loss {:.4} lr {:.2e}", sum.total / (step + 1) as f64, lr));
                bar.inc(1);
            }
        }
        if let Some(bar) = &bar {
            bar.finish_and_clear();
        }
        if outcome.interrupted {
            break;
        }
        sum.scale(1.0 / steps_per_epoch as f64);
        state.rng_state = rng.state();

        let val_started = Instant::now();
        let val = task.validate()?;
        // Never save what diverged: a NaN score would be stored as "best" null, and NaN or huge
        // weights would be resumed from.
        if !val.score.is_finite() {
            bail!(
                "the validation score became {} at epoch {}; stopping without saving it. The last good \
                 checkpoint is {} (epoch {})",
                val.score,
                epoch + 1,
                latest.display(),
                state.epoch
            );
        }
        if let Some(name) = first_non_finite_var(&vars)? {
            bail!(
                "variable {name} became non-finite at epoch {}; stopping without saving it. The last good \
                 checkpoint is {} (epoch {})",
                epoch + 1,
                latest.display(),
                state.epoch
            );
        }
        let improved = state.best_score.is_none_or(|b| val.score < b);
        if improved {
            state.best_score = Some(val.score);
            state.best_epoch = Some(epoch + 1);
            state.bad_epochs = 0;
            let tensors = var_tensors(&vars);
            let bytes = safetensors::serialize(tensors.iter().map(|(k, t)| (k.as_str(), t)), None)?;
            write_atomic(&best, &bytes)?;
        } else {
            state.bad_epochs += 1;
        }
        state.epoch = epoch + 1;
        let seconds = started.elapsed().as_secs_f64();
        outcome.seconds_per_epoch.push(seconds);
        let val_seconds = val_started.elapsed().as_secs_f64();
        let log = EpochLog {
            epoch: epoch + 1,
            stage: cfg.stage,
            mode: cfg.mode.as_str(),
            lr_end: lr,
            sampling_probability: rho,
            seconds,
            val_seconds,
            train: sum.clone(),
            val: &val,
            best_epoch: state.best_epoch,
        };
        // The line goes into the checkpoint first, so a kill between the two writes loses nothing: a
        // resume rebuilds metrics.jsonl from the checkpoint.
        let line = serde_json::to_string(&log)?;
        state.log.push(line.clone());
        checkpoint::save(&latest, &vars, &opt, &state)?;
        let mut f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&metrics_path)
            .with_context(|| format!("cannot append to {}", metrics_path.display()))?;
        writeln!(f, "{line}").with_context(|| format!("cannot append to {}", metrics_path.display()))?;
        f.sync_all()?;
        eprintln!(
            "epoch {:>3}/{}  train {:.4}  val {:.4}{}{}  lr {:.2e}  rho {:.2}  {:.1} s{}",
            epoch + 1,
            cfg.schedule.max_epochs,
            sum.total,
            val.score,
            val.ade_px.map(|a| format!("  ADE {a:.2}px")).unwrap_or_default(),
            val.psnr.map(|p| format!("  PSNR {p:.2}dB")).unwrap_or_default(),
            lr,
            rho,
            seconds,
            if improved { "  *best" } else { "" }
        );
        outcome.epochs_completed = state.epoch;
        if state.bad_epochs >= cfg.schedule.patience {
            eprintln!(
                "early stop: no better validation score for {} epochs",
                cfg.schedule.patience
            );
            outcome.stopped_early = true;
            break;
        }
    }
    outcome.best_epoch = state.best_epoch;
    outcome.best_score = state.best_score;
    outcome.peak_rss_mb = peak_rss_mb();
    super::curve::write_loss_curve(&metrics_path, &args.out.join("loss_curve.png"))?;

    // The bundle gets the best weights, not the last.
    if best.exists() {
        let tensors = candle_core::safetensors::load(&best, &device)?;
        set_vars(&vars, &tensors, "").with_context(|| format!("restoring {}", best.display()))?;
        std::fs::create_dir_all(&args.bundle)?;
        for p in export(cfg, &var_tensors(&vars), &mcfg, &args.bundle)? {
            eprintln!("wrote {}", p.display());
        }
    }
    Ok(outcome)
}

/// Whether `b` continues the run `a` started: everything equal but the run length.
fn same_run(a: &TrainConfig, b: &TrainConfig) -> bool {
    let mut a = a.clone();
    a.schedule.max_epochs = b.schedule.max_epochs;
    a.schedule.patience = b.schedule.patience;
    &a == b
}

fn progress_bar(enabled: bool, len: usize, epoch: usize, epochs: usize) -> Option<indicatif::ProgressBar> {
    if !enabled {
        return None;
    }
    let bar = indicatif::ProgressBar::new(len as u64);
    let style =
        indicatif::ProgressStyle::with_template("epoch {prefix} [{bar:30}] {pos}/{len} {msg}  {per_sec}  eta {eta}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
            .progress_chars("=> ");
    bar.set_style(style);
    bar.set_prefix(format!("{}/{epochs}", epoch + 1));
    Some(bar)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;
    use candle_nn::VarBuilder;

    #[test]
    fn only_variables_under_an_init_fresh_prefix_may_be_missing() {
        let dev = Device::Cpu;
        let vars = VarMap::new();
        let vb = VarBuilder::from_varmap(&vars, DType::F32, &dev);
        let fresh = Tensor::full(0.5f32, 3, &dev).unwrap();
        vb.pp("traj_head.pool.key")
            .get_with_hints(3, "bias", candle_nn::Init::Const(0.5))
            .unwrap();
        vb.pp("traj_head.mlp")
            .get_with_hints(3, "bias", candle_nn::Init::Const(0.0))
            .unwrap();
        let mut file = std::collections::HashMap::new();
        file.insert(
            "traj_head.mlp.bias".to_string(),
            Tensor::ones(3, DType::F32, &dev).unwrap(),
        );

        let left = set_vars_except(&vars, &file, "", &["traj_head.pool.".to_string()]).unwrap();
        assert_eq!(left, ["traj_head.pool.key.bias"]);
        let data = vars.data().lock().unwrap();
        let get = |k: &str| data[k].as_tensor().to_vec1::<f32>().unwrap();
        assert_eq!(get("traj_head.mlp.bias"), [1.0; 3], "the file's tensor is loaded");
        assert_eq!(
            get("traj_head.pool.key.bias"),
            fresh.to_vec1::<f32>().unwrap(),
            "the fresh one is kept"
        );
        drop(data);

        let e = set_vars_except(&vars, &file, "", &[]).unwrap_err().to_string();
        assert!(e.contains("no tensor traj_head.pool.key.bias"), "{e}");
        let e = set_vars_except(&vars, &file, "", &["traj_head.mlp.".to_string()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("no tensor traj_head.pool.key.bias"), "{e}");
    }
}

//! `surgwam-train`: offline training of the surgwam model (autoencoder, decoder, predictor stages).
//!
//!     surgwam-train --config configs/tiny-predictor.toml --mode chunked --out runs/tiny-chunked

use std::path::PathBuf;

use clap::Parser;
use surgwam::device::DeviceChoice;
use surgwam::model::RolloutMode;
use surgwam::train::{RunArgs, Stage, TrainConfig};

#[derive(Parser)]
#[command(name = "surgwam-train", version, about = "Train surgwam with the paper's recipe")]
struct Cli {
    /// Training config TOML (configs/*.toml); values it omits take the paper's defaults.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Overrides the config's stage.
    #[arg(long, value_enum)]
    stage: Option<Stage>,
    /// Overrides the config's rollout mode (predictor stage): chunked or oneshot.
    #[arg(long)]
    mode: Option<RolloutMode>,
    /// Overrides the config's dataset root.
    #[arg(long)]
    data: Option<PathBuf>,
    /// Overrides the config's maximum epochs.
    #[arg(long)]
    epochs: Option<usize>,
    /// Run directory (checkpoints, metrics.jsonl, loss_curve.png).
    #[arg(long)]
    out: PathBuf,
    /// Model bundle: frozen parts are read from it and the trained component is written into it.
    #[arg(long, default_value = "weights")]
    bundle: PathBuf,
    /// Encoder weights instead of the bundle's (e.g. SurgMotion-vitl.pt for the decoder stage).
    #[arg(long)]
    encoder_weights: Option<PathBuf>,
    /// Continue from the run directory's last checkpoint.
    #[arg(long)]
    resume: bool,
    /// One line per epoch instead of a progress bar.
    #[arg(long)]
    no_progress: bool,
    /// Device to train on: cpu, cuda, cuda:N or auto (docs/GPU.md).
    #[arg(long, env = "SURGWAM_DEVICE", default_value_t = DeviceChoice::Cpu)]
    device: DeviceChoice,
    /// Stop after this many epochs of this invocation, exporting the best so far (continue with --resume).
    #[arg(long)]
    stop_after: Option<usize>,
}

fn main() {
    surgwam::alloc::tune_for_tensors();
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .init();
    if let Err(err) = run(Cli::parse()) {
        eprintln!("error: {err:#}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    let mut cfg = match &cli.config {
        Some(p) => TrainConfig::from_toml_str(
            &std::fs::read_to_string(p).map_err(|e| anyhow::anyhow!("cannot read {}: {e}", p.display()))?,
        )
        .map_err(|e| anyhow::anyhow!("{}: {e:#}", p.display()))?,
        None => TrainConfig::default(),
    };
    if let Some(s) = cli.stage {
        cfg.stage = s;
    }
    if let Some(m) = cli.mode {
        cfg.mode = m;
    }
    if let Some(d) = cli.data {
        cfg.data.root = d;
    }
    if let Some(e) = cli.epochs {
        cfg.schedule.max_epochs = e;
    }
    let args = RunArgs {
        out: cli.out,
        bundle: cli.bundle,
        encoder_weights: cli.encoder_weights,
        resume: cli.resume,
        progress: !cli.no_progress,
        device: cli.device.device()?,
        stop_after_epochs: cli.stop_after,
        interrupt: Some(surgwam::train::interrupt::on_signal()?),
    };
    let started = std::time::Instant::now();
    let outcome = surgwam::train::run(&cfg, &args)?;
    let mean = outcome.seconds_per_epoch.iter().sum::<f64>() / outcome.seconds_per_epoch.len().max(1) as f64;
    println!(
        "done: {} epochs ({}), best epoch {:?} score {:?}, {:.1} s per epoch, {:.0} s in all, peak RSS {:.0} MB",
        outcome.epochs_completed,
        if outcome.interrupted {
            "interrupted by a signal"
        } else if outcome.stopped_early {
            "early stop"
        } else if outcome.paused {
            "paused as asked"
        } else {
            "epoch limit"
        },
        outcome.best_epoch,
        outcome.best_score,
        mean,
        started.elapsed().as_secs_f64(),
        outcome.peak_rss_mb.unwrap_or(f64::NAN)
    );
    if outcome.interrupted {
        anyhow::bail!(
            "interrupted: the best weights so far are exported to {}; continue the run with --resume",
            args.bundle.display()
        );
    }
    Ok(())
}

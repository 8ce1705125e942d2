//! `surgwam`: the forecast service and its offline tools.

use std::path::PathBuf;

use clap::{Parser, Subcommand};
use surgwam::model::ModelConfig;

#[derive(Parser)]
#[command(
    name = "surgwam",
    version,
    about = "Surgical world-action model: joint visual and trajectory forecasting"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Serve the model over HTTP (the HTTP layer is not built yet: prints the model summary).
    Serve {
        /// Model bundle directory: config.toml plus safetensors weights.
        #[arg(long, env = "SURGWAM_WEIGHTS", default_value = "weights")]
        weights: PathBuf,
    },
    /// Print a model configuration, its parameter counts and, with --time, forward timings.
    Summary {
        /// Preset name (tiny, surgmotion-vitl).
        #[arg(long, default_value = "tiny", conflicts_with = "config")]
        preset: String,
        /// A model config TOML file instead of a preset.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Time forward passes of a randomly initialised model.
        #[arg(long)]
        time: bool,
        #[arg(long, default_value_t = 5)]
        runs: usize,
        /// Print the config as TOML (the format of a bundle's config.toml) instead of the summary.
        #[arg(long)]
        toml: bool,
    },
    /// Write a synthetic surgical benchmark in the SurgWMBench layout.
    Synth(surgwam::data::cli::SynthArgs),
    /// Dataset tools (check, ...).
    Data {
        #[command(subcommand)]
        command: surgwam::data::cli::DataCommand,
    },
}

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .init();
    if let Err(err) = run(Cli::parse()) {
        eprintln!("error: {err:#}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Serve { weights } => {
            let cfg_path = weights.join(surgwam::model::bundle::CONFIG);
            let cfg = ModelConfig::from_toml_str(
                &std::fs::read_to_string(&cfg_path)
                    .map_err(|e| anyhow::anyhow!("cannot read {}: {e}", cfg_path.display()))?,
            )?;
            println!("{}", surgwam::summary::describe(&cfg)?);
            match surgwam::model::WorldModel::load(&weights, None, &candle_core::Device::Cpu) {
                Ok(model) => {
                    for (file, hash) in &model.weights_sha256 {
                        println!("weights {file} sha256 {hash}");
                    }
                }
                Err(err) => println!("\nno trained weights loaded from {}: {err:#}", weights.display()),
            }
            println!("\nThe HTTP service is not implemented yet; this command prints the model summary until it is.");
            Ok(())
        }
        Command::Summary {
            preset,
            config,
            time,
            toml: print_toml,
            runs,
        } => {
            let cfg = match config {
                Some(p) => ModelConfig::from_toml_str(&std::fs::read_to_string(&p)?)?,
                None => ModelConfig::preset(&preset)?,
            };
            if print_toml {
                print!("{}", cfg.to_toml_string()?);
                return Ok(());
            }
            println!("{}", surgwam::summary::describe(&cfg)?);
            if time {
                println!("{}", surgwam::summary::time_forward(&cfg, runs.max(1))?);
            }
            Ok(())
        }
        Command::Synth(args) => surgwam::data::cli::run_synth(args),
        Command::Data { command } => surgwam::data::cli::run_data(command),
    }
}

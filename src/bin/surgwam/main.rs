//! `surgwam`: the forecast service and its offline tools.

mod args;
mod data;
mod eval;
mod score;

use std::path::PathBuf;

use args::{LogFormat, ServeArgs};
use clap::{Parser, Subcommand};
use surgwam::device::DeviceChoice;
use surgwam::model::ModelConfig;

#[derive(Parser)]
#[command(
    name = "surgwam",
    version,
    about = "Surgical world-action model: joint visual and trajectory forecasting"
)]
struct Cli {
    /// Log format: text for people, json for log collectors.
    #[arg(long, global = true, env = "SURGWAM_LOG_FORMAT", value_enum, default_value_t = LogFormat::Text)]
    log_format: LogFormat,
    /// Device to run the model on: cpu, cuda, cuda:N or auto (cuda needs a build with the `cuda`
    /// feature, docs/GPU.md); chosen here once and passed to every command.
    #[arg(long, global = true, env = "SURGWAM_DEVICE", default_value_t = DeviceChoice::Cpu)]
    device: DeviceChoice,
    #[command(subcommand)]
    command: Command,
}

/// `surgwam eval ARGS` evaluates; `surgwam eval merge DIR...` merges shards. The arguments go to
/// `EvalArgs` or `MergeArgs` as they are: parsed as one clap command with an optional subcommand, the
/// environment defaults of `EvalArgs` (SURGWAM_WEIGHTS, set in the container image) would make clap
/// take `eval merge` for an evaluation missing its --data.
#[derive(clap::Args)]
#[command(disable_help_flag = true)]
struct EvalCommand {
    #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
    args: Vec<std::ffi::OsString>,
}

impl EvalCommand {
    /// Takes the global option `--NAME` (`--NAME V` or `--NAME=V`) out of the arguments, where clap
    /// left it among them, parsed by `parse`; the last one wins.
    fn take_global<T>(&mut self, name: &str, parse: impl Fn(&str) -> Result<T, String>) -> Option<T> {
        let flag = format!("--{name}");
        let mut found = None;
        let mut kept = Vec::with_capacity(self.args.len());
        let mut args = std::mem::take(&mut self.args).into_iter();
        while let Some(a) = args.next() {
            let text = a.to_string_lossy().into_owned();
            let value = if text == flag {
                args.next().map(|v| v.to_string_lossy().into_owned())
            } else if let Some(v) = text.strip_prefix(&format!("{flag}=")) {
                Some(v.to_string())
            } else {
                kept.push(a);
                continue;
            };
            match value.as_deref().map(&parse) {
                Some(Ok(v)) => found = Some(v),
                Some(Err(why)) => {
                    clap::Error::raw(clap::error::ErrorKind::InvalidValue, format!("{flag}: {why}\n")).exit()
                }
                None => {
                    clap::Error::raw(clap::error::ErrorKind::InvalidValue, format!("{flag} takes a value\n")).exit()
                }
            }
        }
        self.args = kept;
        found
    }

    fn run(self, device: &candle_core::Device) -> anyhow::Result<()> {
        use eval::{EvalArgs, MergeArgs};
        let parse_error = |e: clap::Error| -> ! { e.exit() };
        if self.args.first().is_some_and(|a| a == "merge") {
            let argv = std::iter::once("surgwam eval merge".into()).chain(self.args.into_iter().skip(1));
            let args = MergeArgs::try_parse_from(argv).unwrap_or_else(|e| parse_error(e));
            surgwam::eval::report::merge(&args.shards, &args.out)
        } else {
            let argv = std::iter::once("surgwam eval".into()).chain(self.args);
            let args = EvalArgs::try_parse_from(argv).unwrap_or_else(|e| parse_error(e));
            let out = args.out_dir();
            surgwam::eval::report::run(&args.into(), &out, device)
        }
    }
}

#[derive(Subcommand)]
enum Command {
    /// Serve the model over HTTP: POST /forecast, GET /health, /info, /metrics, /openapi.yaml.
    Serve(ServeArgs),
    /// Forecast offline from image files: writes the PNGs, trajectory.json and overlay.png.
    Forecast(args::ForecastArgs),
    /// Print a model configuration, its parameter counts and, with --time, one encoder block's timing.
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
    /// Copy a model bundle with its weights cast to another dtype (f16 halves the size).
    Convert {
        #[arg(long)]
        weights: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value = "f16", value_parser = ["f16", "bf16", "f32"])]
        dtype: String,
        /// Rewrite the predictors' trajectory heads from `scaled` to `history` point features (every
        /// velocity of the window), computing the same function, to train on from there.
        #[arg(long)]
        widen_traj_head: bool,
        /// Give the bundle the `neighbour` trajectory prior (an option beyond the paper), its bank made
        /// of the train split of each dataset named (repeat the flag for several); the trajectory
        /// heads' output layers start at zero, so the result forecasts the prior until trained.
        #[arg(long, value_name = "DATA")]
        neighbour_prior: Vec<PathBuf>,
        /// Neighbours the prior averages (with --neighbour-prior).
        #[arg(long, default_value_t = 8, requires = "neighbour_prior")]
        prior_k: usize,
        /// Grow the bundle's neighbour trajectory prior with the train split of each dataset named
        /// (repeat the flag for several), keeping every weight, k and the rest of the config: the
        /// trained heads stay as they are, unlike with --neighbour-prior.
        #[arg(long, value_name = "DATA", conflicts_with = "neighbour_prior")]
        extend_prior: Vec<PathBuf>,
        /// Tell the predictors' visual heads where the forecast tip is (`visual_head_action = "tip"`, an
        /// option beyond the paper), through a layer that starts at zero, to train on from there.
        #[arg(long)]
        tip_action: bool,
        /// Tell the predictors which chunk of a rollout a forward is (`depth_embedding = true`, an
        /// option beyond the paper), through a depth embedding that starts at zero, to train on from there.
        #[arg(long)]
        depth_embedding: bool,
        /// Let the chunked predictor's later forwards read the first forward's context
        /// (`observed_context = true`, an option beyond the paper), through a layer that starts at zero.
        #[arg(long)]
        observed_context: bool,
    },
    /// Write a synthetic surgical benchmark in the SurgWMBench layout.
    Synth(data::SynthArgs),
    /// Evaluate a model bundle on a split: the paper's Table 1 with baselines, files and figures
    /// (`eval --help`; `eval merge DIR...` combines the outputs of `eval --shard I/N`).
    Eval(EvalCommand),
    /// Score predicted images against the truth (PSNR, SSIM variants, LPIPS): a pair, two folders, or
    /// the predictions folder of `surgwam eval`.
    Score(score::ScoreArgs),
    /// Dataset tools (check, ...).
    Data {
        #[command(subcommand)]
        command: data::DataCommand,
    },
    /// Benchmark harness (timings, GFLOP/s, throughput, memory; PyTorch side by side with --torch).
    Bench(args::BenchArgs),
}

fn main() {
    surgwam::alloc::tune_for_tensors();
    let mut cli = Cli::parse();
    if let Command::Eval(eval) = &mut cli.command {
        let log_format = |v: &str| {
            <LogFormat as clap::ValueEnum>::from_str(v, false).map_err(|_| format!("takes text or json, got {v:?}"))
        };
        if let Some(f) = eval.take_global("log-format", log_format) {
            cli.log_format = f;
        }
        if let Some(d) = eval.take_global("device", str::parse::<DeviceChoice>) {
            cli.device = d;
        }
    }
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    let logs = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    match cli.log_format {
        LogFormat::Text => logs.init(),
        LogFormat::Json => logs.json().init(),
    }
    if let Err(err) = run(cli) {
        eprintln!("error: {err:#}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    let device = cli.device.device()?;
    if !device.is_cpu() {
        tracing::info!("computing on {}", surgwam::device::describe(&device));
    }
    match cli.command {
        Command::Serve(args) => surgwam::server::run(args.into(), &device),
        Command::Forecast(args) => surgwam::server::offline::run(args.into(), &device),
        Command::Score(args) => {
            let report = surgwam::eval::score::score(&args.settings()?, &device)?;
            print!("{}", report.render_text());
            if let Some(path) = &args.json {
                report.write_json(path)?;
                eprintln!("wrote {}", path.display());
            }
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
            println!("{}", surgwam::model::summary::describe(&cfg)?);
            if time {
                println!(
                    "{}",
                    surgwam::bench::encoder_block::time_encoder_block(&cfg, runs.max(1), &device)?
                );
            }
            Ok(())
        }
        Command::Convert {
            weights,
            out,
            dtype,
            widen_traj_head,
            neighbour_prior,
            prior_k,
            extend_prior,
            tip_action,
            depth_embedding,
            observed_context,
        } => {
            let dtype = match dtype.as_str() {
                "f16" => candle_core::DType::F16,
                "bf16" => candle_core::DType::BF16,
                _ => candle_core::DType::F32,
            };
            let bank = if neighbour_prior.is_empty() {
                None
            } else {
                let image_size = surgwam::model::bundle::read_config(&weights)?.encoder.image_size;
                let (mut hist, mut fut) = (Vec::new(), Vec::new());
                for root in &neighbour_prior {
                    let (h, f) = surgwam::eval::run::train_trajectories(root, image_size)?;
                    eprintln!("trajectory prior: {} train clips of {}", h.len(), root.display());
                    hist.extend(h);
                    fut.extend(f);
                }
                Some(surgwam::model::neighbours::NeighbourBaseline::fit(
                    &hist, &fut, prior_k,
                )?)
            };
            let grown = if extend_prior.is_empty() {
                None
            } else {
                let image_size = surgwam::model::bundle::read_config(&weights)?.encoder.image_size;
                let mut grown = surgwam::model::neighbours::NeighbourBaseline::of_bundle(&weights)?;
                for root in &extend_prior {
                    let (h, f) = surgwam::eval::run::train_trajectories(root, image_size)?;
                    eprintln!(
                        "trajectory prior: {} + {} train clips of {}",
                        grown.len(),
                        h.len(),
                        root.display()
                    );
                    grown = grown.extended(&h, &f)?;
                }
                Some(grown)
            };
            let opts = surgwam::model::weights::ConvertOptions {
                dtype,
                widen_traj_head,
                prior: bank.as_ref(),
                replace_bank: grown.as_ref(),
                tip_action,
                depth_embedding,
                observed_context,
            };
            for p in surgwam::model::weights::convert_bundle(&weights, &out, &opts)? {
                println!("wrote {} (sha256 {})", p.display(), surgwam::model::sha256_file(&p)?);
            }
            Ok(())
        }
        Command::Synth(args) => data::run_synth(args),
        Command::Data { command } => data::run_data(command, &device),
        Command::Eval(eval) => eval.run(&device),
        Command::Bench(args) => args.run(&device),
    }
}

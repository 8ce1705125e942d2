//! The flags of `surgwam serve`, `forecast` and `bench`, and the log format; the library takes the
//! plain settings they turn into.

use std::path::PathBuf;

use candle_core::Device;
use clap::{Args, Subcommand, ValueEnum};
use surgwam::bench::{self, BenchSettings};
use surgwam::device::Precision;
use surgwam::model::RolloutMode;
use surgwam::server::offline::ForecastSettings;
use surgwam::server::ServeSettings;

/// How the binaries write their logs: `Text`, human-readable lines, or `Json`, one JSON object per
/// line.
// The variants carry no doc comments: clap would turn them into per-value help and change the
// layout of every subcommand's --help.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    Text,
    Json,
}

/// `surgwam serve`.
#[derive(Debug, Clone, Args)]
pub struct ServeArgs {
    /// Model bundle directory: config.toml plus safetensors weights.
    #[arg(long, env = "SURGWAM_WEIGHTS", default_value_os_t = ServeSettings::default().weights)]
    weights: PathBuf,
    /// Encoder weights to use instead of the bundle's (e.g. SurgMotion-vitl.pt).
    #[arg(long, env = "SURGWAM_ENCODER_WEIGHTS")]
    encoder_weights: Option<PathBuf>,
    /// Matmul precision: f32, or bf16 weights and products (norms, softmax and points stay f32;
    /// docs/PERFORMANCE.md, "bf16").
    #[arg(long, env = "SURGWAM_DTYPE", value_enum, default_value_t = Precision::F32)]
    dtype: Precision,
    /// Address to listen on.
    #[arg(long, env = "SURGWAM_HOST", default_value_t = ServeSettings::default().host)]
    host: String,
    /// 0 picks a free port (it is logged).
    #[arg(long, env = "SURGWAM_PORT", default_value_t = ServeSettings::default().port)]
    port: u16,
    /// Largest number of requests run through the model together.
    #[arg(long, env = "SURGWAM_MAX_BATCH_SIZE", default_value_t = ServeSettings::default().max_batch_size)]
    max_batch_size: usize,
    /// How long the batcher waits for more requests after the first, in milliseconds.
    #[arg(long, env = "SURGWAM_MAX_BATCH_WAIT_MS", default_value_t = ServeSettings::default().max_batch_wait_ms)]
    max_batch_wait_ms: u64,
    /// Requests that may wait for the model; beyond this the server answers 429 at once.
    #[arg(long, env = "SURGWAM_QUEUE_CAPACITY", default_value_t = ServeSettings::default().queue_capacity)]
    queue_capacity: usize,
    /// Per-request limit, in seconds, from arrival to answer.
    #[arg(long, env = "SURGWAM_REQUEST_TIMEOUT_S", default_value_t = ServeSettings::default().request_timeout_s)]
    request_timeout_s: f64,
    /// Largest accepted request body, in bytes.
    #[arg(long, env = "SURGWAM_MAX_BODY_BYTES", default_value_t = ServeSettings::default().max_body_bytes)]
    max_body_bytes: usize,
    /// History clips whose encodings are kept across requests, so that a client sending a sliding
    /// window pays for its new frames only (ViT-L: 2 MB per clip). 0 turns the cache off.
    #[arg(long, env = "SURGWAM_STEP_CACHE", default_value_t = ServeSettings::default().step_cache)]
    step_cache: usize,
    /// Largest frame accepted, in pixels (width x height, read from the header before any decoding);
    /// larger frames get 413.
    #[arg(long, env = "SURGWAM_MAX_FRAME_PIXELS", default_value_t = ServeSettings::default().max_frame_pixels)]
    max_frame_pixels: u64,
    /// Largest frame returned with `output_size=input`, in pixels; larger inputs get 422 for it
    /// (`output_size=model` always works).
    #[arg(long, env = "SURGWAM_MAX_OUTPUT_PIXELS", default_value_t = ServeSettings::default().max_output_pixels)]
    max_output_pixels: u64,
    /// Open connections at most. At the bound the oldest connection running no request is closed to
    /// make room; only when all are running one do new connections wait in the kernel's backlog.
    #[arg(long, env = "SURGWAM_MAX_CONNECTIONS", default_value_t = ServeSettings::default().max_connections)]
    max_connections: usize,
    /// A client must send a request's headers within this many seconds, or its connection closes.
    #[arg(long, env = "SURGWAM_HEADER_READ_TIMEOUT_S", default_value_t = ServeSettings::default().header_read_timeout_s)]
    header_read_timeout_s: f64,
    /// After SIGTERM / ctrl-c, how long in-flight requests may take to finish before open connections
    /// are dropped and the process exits.
    #[arg(long, env = "SURGWAM_SHUTDOWN_TIMEOUT_S", default_value_t = ServeSettings::default().shutdown_timeout_s)]
    shutdown_timeout_s: f64,
    /// Live sessions (`GET /live`, WebSocket) open at once; beyond it the upgrade gets 429.
    #[arg(long, env = "SURGWAM_MAX_LIVE_SESSIONS", default_value_t = ServeSettings::default().max_live_sessions)]
    max_live_sessions: usize,
    /// A live session with no message for this many seconds is closed (code 1001).
    #[arg(long, env = "SURGWAM_LIVE_IDLE_TIMEOUT_S", default_value_t = ServeSettings::default().live_idle_timeout_s)]
    live_idle_timeout_s: f64,
    /// Require `Authorization: Bearer <key>` on every route but /health.
    #[arg(long, env = "SURGWAM_API_KEY", hide_env_values = true)]
    api_key: Option<String>,
}

impl From<ServeArgs> for ServeSettings {
    fn from(a: ServeArgs) -> Self {
        ServeSettings {
            weights: a.weights,
            encoder_weights: a.encoder_weights,
            precision: a.dtype,
            host: a.host,
            port: a.port,
            max_batch_size: a.max_batch_size,
            max_batch_wait_ms: a.max_batch_wait_ms,
            queue_capacity: a.queue_capacity,
            request_timeout_s: a.request_timeout_s,
            max_body_bytes: a.max_body_bytes,
            step_cache: a.step_cache,
            max_frame_pixels: a.max_frame_pixels,
            max_output_pixels: a.max_output_pixels,
            max_connections: a.max_connections,
            header_read_timeout_s: a.header_read_timeout_s,
            shutdown_timeout_s: a.shutdown_timeout_s,
            max_live_sessions: a.max_live_sessions,
            live_idle_timeout_s: a.live_idle_timeout_s,
            api_key: a.api_key,
        }
    }
}

/// `surgwam forecast`.
#[derive(Debug, Args)]
pub struct ForecastArgs {
    /// The five history frames, oldest first (PNG or JPEG).
    #[arg(long, num_args = 1.., required = true)]
    frames: Vec<PathBuf>,
    /// The five instrument points as JSON, `[[x,y],...]` in frame pixels, or a path to a JSON file.
    #[arg(long)]
    points: String,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
    #[arg(long, env = "SURGWAM_WEIGHTS", default_value = "weights")]
    weights: PathBuf,
    #[arg(long, env = "SURGWAM_ENCODER_WEIGHTS")]
    encoder_weights: Option<PathBuf>,
    /// Matmul precision: f32, or bf16 weights and products (docs/PERFORMANCE.md, "bf16").
    #[arg(long, value_enum, default_value_t = Precision::F32)]
    dtype: Precision,
    #[arg(long, default_value = "chunked")]
    mode: RolloutMode,
    #[arg(long)]
    horizon: Option<usize>,
    /// Write frames at the input size (bicubic) instead of the model's.
    #[arg(long)]
    input_size: bool,
}

impl From<ForecastArgs> for ForecastSettings {
    fn from(a: ForecastArgs) -> Self {
        ForecastSettings {
            frames: a.frames,
            points: a.points,
            out: a.out,
            weights: a.weights,
            encoder_weights: a.encoder_weights,
            precision: a.dtype,
            mode: a.mode,
            horizon: a.horizon,
            input_size: a.input_size,
        }
    }
}

/// Options of `surgwam bench`: what to time, on which preset, and against which peer.
#[derive(Debug, Clone, Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct BenchArgs {
    #[command(subcommand)]
    command: Option<BenchCommand>,
    #[command(flatten)]
    opts: BenchOptions,
}

#[derive(Debug, Clone, Subcommand)]
enum BenchCommand {
    /// Write a seeded bundle, a fixed input and candle's outputs for tools/torch_reference.py.
    ExportReference {
        /// Directory for bundle/, input.safetensors and candle_outputs.safetensors.
        #[arg(long)]
        out: PathBuf,
        /// Model preset: tiny or surgmotion-vitl.
        #[arg(long, default_value = "tiny")]
        preset: String,
        /// Seed of the weights and of the input.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Write one seeded training step of the chunked predictor stage (weights, batch, draws, recipe)
    /// and candle's result of it, for tools/torch_train_reference.py.
    ExportTrain {
        /// Directory for the step's files (bench::train).
        #[arg(long)]
        out: PathBuf,
        /// Model preset: tiny or surgmotion-vitl.
        #[arg(long, default_value = "tiny")]
        preset: String,
        /// Seed of the weights, the batch and the draws.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Batch size (default: configs/tiny-predictor.toml's for tiny, 1 otherwise).
        #[arg(long)]
        batch: Option<usize>,
    },
}

#[derive(Debug, Clone, Args)]
struct BenchOptions {
    /// Model preset (random seeded weights): tiny or surgmotion-vitl.
    #[arg(long, default_value = "tiny")]
    preset: String,
    /// Timed runs per item (after one warm-up run); the forecast p50/p95 are over these.
    #[arg(long, default_value_t = 5)]
    runs: usize,
    /// Comma-separated items: encoder, predictor, decoder, forecast, stream, matmul, serve, train, and,
    /// not in the default, ops (the pieces of one encoder block, candle's ops against the kernels),
    /// gemm (the training step's matrix products, shape by shape) and ensemble (a forecast with one
    /// rollout against one with a 9-member rollout ensemble, in turn).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "encoder,predictor,decoder,forecast,stream,matmul,serve,train"
    )]
    what: Vec<String>,
    /// Seed of the weights and of the input.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Compute threads for candle (sets RAYON_NUM_THREADS) and PyTorch; default: candle's default.
    #[arg(long)]
    threads: Option<usize>,
    /// Python with torch: also run tools/torch_reference.py on the same bundle and input (and, for
    /// the train item, tools/torch_train_reference.py on the same training step), check parity
    /// first, and print candle / PyTorch ratios.
    #[arg(long)]
    torch: Option<PathBuf>,
    /// The PyTorch reference script.
    #[arg(long, default_value = "tools/torch_reference.py")]
    torch_script: PathBuf,
    /// The PyTorch peer of the training step (the `train` item).
    #[arg(long, default_value = "tools/torch_train_reference.py")]
    torch_train_script: PathBuf,
    /// The PyTorch peer of the training step's matrix products (the `gemm` item).
    #[arg(long, default_value = "tools/torch_gemm_reference.py")]
    torch_gemm_script: PathBuf,
    /// Batch size of the `train` item (default: configs/tiny-predictor.toml's for tiny, 1, the
    /// paper's, for other presets).
    #[arg(long)]
    train_batch: Option<usize>,
    /// Client concurrencies of the service throughput item.
    #[arg(long, value_delimiter = ',', default_value = "1,4,16")]
    concurrency: Vec<usize>,
    /// Requests each client sends, per (concurrency, batching) setting.
    #[arg(long, default_value_t = 2)]
    serve_requests: usize,
    /// frame_1.png .. frame_K.png and points.json: the service payload.
    #[arg(long, default_value = "examples")]
    examples: PathBuf,
    /// JSON report; default `runs/bench/bench-<preset>.json`.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Matmul precision of the model items: f32, or bf16 weights and products (the PyTorch peer and
    /// the train item are f32 only; docs/PERFORMANCE.md, "bf16").
    #[arg(long, value_enum, default_value_t = Precision::F32)]
    dtype: Precision,
}

impl From<BenchOptions> for BenchSettings {
    fn from(o: BenchOptions) -> Self {
        BenchSettings {
            preset: o.preset,
            runs: o.runs,
            what: o.what,
            seed: o.seed,
            threads: o.threads,
            torch: o.torch,
            torch_script: o.torch_script,
            torch_train_script: o.torch_train_script,
            torch_gemm_script: o.torch_gemm_script,
            train_batch: o.train_batch,
            concurrency: o.concurrency,
            serve_requests: o.serve_requests,
            examples: o.examples,
            json: o.json,
            precision: o.dtype,
        }
    }
}

impl BenchArgs {
    /// Runs `surgwam bench`: one of its subcommands, or the timed report.
    pub fn run(self, device: &Device) -> anyhow::Result<()> {
        match self.command {
            Some(BenchCommand::ExportReference { out, preset, seed }) => {
                bench::export_reference(&out, &preset, seed, device)
            }
            Some(BenchCommand::ExportTrain {
                out,
                preset,
                seed,
                batch,
            }) => bench::export_train(&out, &preset, seed, batch, device),
            None => bench::bench(self.opts.into(), device),
        }
    }
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    /// The flags take their defaults from `ServeSettings::default`, and the conversion maps every field.
    #[test]
    fn serve_flag_defaults_are_the_settings_defaults() {
        #[derive(Parser)]
        struct Wrapper {
            #[command(flatten)]
            args: ServeArgs,
        }
        let parsed: ServeSettings = Wrapper::parse_from(["surgwam"]).args.into();
        assert_eq!(format!("{parsed:?}"), format!("{:?}", ServeSettings::default()));
    }
}

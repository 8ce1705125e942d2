//! The forecast service: HTTP layer (`http`), request parsing (`input`, `output`), the bounded queue
//! and dynamic batcher (`queue`), and the model worker thread (`worker`).

pub(crate) mod error;
pub mod http;
pub mod input;
mod listen;
pub mod offline;
pub(crate) mod output;
pub(crate) mod queue;
pub(crate) mod settings;
pub mod worker;

use std::net::SocketAddr;
use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use anyhow::Context;
use candle_core::Device;
use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle};
use sha2::Digest;

pub use settings::ServeSettings;

use crate::model::WorldModel;
use output::{ModelIdentity, WeightsFile};

/// The process-wide Prometheus recorder (metrics allows one per process).
pub(crate) fn metrics_handle() -> PrometheusHandle {
    static HANDLE: OnceLock<PrometheusHandle> = OnceLock::new();
    HANDLE
        .get_or_init(|| {
            let buckets = [0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0];
            let recorder = PrometheusBuilder::new()
                .set_buckets_for_metric(Matcher::Suffix("seconds".into()), &buckets)
                .and_then(|b| {
                    b.set_buckets_for_metric(
                        Matcher::Full("surgwam_batch_size".into()),
                        &[1.0, 2.0, 4.0, 8.0, 16.0, 32.0],
                    )
                })
                .expect("static bucket lists are not empty")
                .build_recorder();
            let handle = recorder.handle();
            let _ = metrics::set_global_recorder(recorder);
            handle
        })
        .clone()
}

/// Loads the bundle `weights` (with `encoder_weights` instead of its encoder, when given), or falls
/// back to a randomly initialised model of the bundle's config when the directory holds no trained
/// weights yet, saying so in the log and in every response. The service and the offline forecast
/// both load through here; the flag is whether the weights are trained.
pub(crate) fn load_model(
    weights: &Path,
    encoder_weights: Option<&Path>,
    device: &Device,
    precision: crate::device::Precision,
) -> anyhow::Result<(WorldModel, bool)> {
    let has_weights = weights.join(crate::model::bundle::ENCODER).exists() || encoder_weights.is_some();
    let precision = precision.resolve(device);
    if has_weights {
        let model = WorldModel::load_as(weights, encoder_weights, device, precision.matmul_dtype())?;
        if precision == crate::device::Precision::Bf16 && device.is_cpu() {
            // Which bf16 matmul runs depends on the CPU (docs/PERFORMANCE.md, "bf16").
            tracing::info!(matmul = crate::model::kernels::bf16::path().name(), "bf16 products");
        }
        return Ok((model, true));
    }
    anyhow::ensure!(
        precision == crate::device::Precision::F32,
        "--dtype {} needs trained weights in {}; the random fallback model is f32 only",
        precision.as_str(),
        weights.display()
    );
    let cfg = crate::model::bundle::read_config(weights)?;
    tracing::warn!(
        dir = %weights.display(),
        "no trained weights found: serving a RANDOMLY INITIALISED {} model; its forecasts are meaningless",
        cfg.preset
    );
    Ok((WorldModel::random_frozen(&cfg, 0, device)?, false))
}

pub(crate) fn identity(model: &WorldModel, trained: bool) -> ModelIdentity {
    let mut files: Vec<WeightsFile> = model
        .weights_sha256
        .iter()
        .map(|(file, sha256)| WeightsFile {
            file: file.clone(),
            sha256: sha256.clone(),
        })
        .collect();
    files.sort_by(|a, b| a.file.cmp(&b.file));
    let weights_sha256 = (!files.is_empty()).then(|| {
        let mut h = sha2::Sha256::new();
        for f in &files {
            h.update(f.sha256.as_bytes());
        }
        format!("{:x}", h.finalize())
    });
    ModelIdentity {
        preset: model.cfg.preset.clone(),
        weights_sha256,
        files,
        trained,
    }
}

/// A running server: its address and a handle to stop it gracefully.
pub struct RunningServer {
    /// The address the server listens on (with the port it picked for port 0).
    pub addr: SocketAddr,
    shutdown: tokio::sync::oneshot::Sender<()>,
    task: tokio::task::JoinHandle<std::io::Result<()>>,
}

impl RunningServer {
    /// Stops accepting connections, lets in-flight requests finish, and waits.
    pub async fn stop(self) -> anyhow::Result<()> {
        let _ = self.shutdown.send(());
        self.task.await??;
        Ok(())
    }
}

/// Starts the service on `args.host:args.port` with a loaded model (tests call this directly).
pub async fn start(args: &ServeSettings, model: WorldModel, trained: bool) -> anyhow::Result<RunningServer> {
    if args.api_key.as_deref().is_some_and(|k| k.trim().is_empty()) {
        anyhow::bail!(
            "the API key (--api-key / SURGWAM_API_KEY) is set but empty: refusing to start, because an \
             empty key would silently turn authentication off. Unset it to serve without authentication, \
             or set a non-empty key"
        );
    }
    let cfg = model.cfg.clone();
    let spec = input::InputSpec {
        max_frame_pixels: args.max_frame_pixels,
        max_output_pixels: args.max_output_pixels,
        ..input::InputSpec::for_model(&model)
    };
    let modes = spec.modes.iter().map(|m| m.as_str().to_string()).collect();
    let info = http::ModelInfo {
        model: identity(&model, trained),
        input_size: cfg.encoder.image_size,
        history: cfg.rollout.history,
        chunk: cfg.rollout.chunk,
        horizon: cfg.rollout.horizon,
        modes,
        max_batch_size: args.max_batch_size,
        device: crate::device::describe(model.device()),
        precision: crate::device::Precision::of_matmul_dtype(model.matmul_dtype()),
        frame_composition: cfg.decoder.composition.as_str(),
    };
    let (queue, batches) = queue::Queue::start(
        args.queue_capacity,
        args.max_batch_size,
        Duration::from_millis(args.max_batch_wait_ms),
    );
    let worker_alive = Arc::new(AtomicBool::new(true));
    worker::spawn(model, batches, worker_alive.clone(), args.step_cache)?;
    let admission_capacity = args.queue_capacity.max(1) + args.max_batch_size.max(1);
    let state = Arc::new(http::AppState {
        queue,
        spec,
        info,
        api_key: args.api_key.clone(),
        request_timeout: Duration::from_secs_f64(args.request_timeout_s.max(0.001)),
        max_body_bytes: args.max_body_bytes,
        worker_alive,
        metrics: metrics_handle(),
        admission: Arc::new(tokio::sync::Semaphore::new(admission_capacity)),
        decode_slots: Arc::new(tokio::sync::Semaphore::new(
            std::thread::available_parallelism().map_or(2, |n| n.get()),
        )),
        admitted: Default::default(),
        live_sessions: Arc::new(tokio::sync::Semaphore::new(args.max_live_sessions)),
        live_idle_timeout: Duration::from_secs_f64(args.live_idle_timeout_s.max(0.001)),
    });
    tokio::spawn(http::release_memory_when_idle(
        Arc::downgrade(&state),
        admission_capacity,
    ));
    let app = http::router(state);
    let listener = tokio::net::TcpListener::bind((args.host.as_str(), args.port))
        .await
        .with_context(|| format!("cannot listen on {}:{}", args.host, args.port))?;
    let addr = listener.local_addr()?;
    let limits = listen::ConnectionLimits {
        max_connections: connection_bound(args.max_connections),
        header_read_timeout: Duration::from_secs_f64(args.header_read_timeout_s.max(0.001)),
    };
    let (shutdown, stop) = tokio::sync::oneshot::channel::<()>();
    let deadline = Duration::from_secs_f64(args.shutdown_timeout_s.max(0.0));
    let task = tokio::spawn(async move {
        let (stopping, stopped) = tokio::sync::oneshot::channel::<()>();
        let serve = listen::serve(listener, app, limits, async move {
            tokio::select! {
                _ = stop => {},
                signal = crate::signals::termination() => tracing::info!(signal, "termination signal"),
            }
            tracing::info!(
                deadline_s = deadline.as_secs_f64(),
                "shutting down: finishing in-flight requests"
            );
            let _ = stopping.send(());
        });
        // A client that never finishes its request must not keep the process alive.
        tokio::select! {
            done = serve => done,
            _ = async {
                if stopped.await.is_ok() {
                    tokio::time::sleep(deadline).await;
                } else {
                    std::future::pending::<()>().await;
                }
            } => {
                tracing::warn!("shutdown deadline passed: dropping the connections still open");
                Ok(())
            }
        }
    });
    Ok(RunningServer { addr, shutdown, task })
}

/// `max_connections`, lowered where the process's file-descriptor limit (raised to its hard limit
/// first) could not hold that many sockets beside the model's own files; said in the log.
fn connection_bound(max_connections: usize) -> usize {
    const RESERVED_FDS: u64 = 64;
    let Some(fds) = listen::raise_fd_limit() else {
        return max_connections;
    };
    let room = fds.saturating_sub(RESERVED_FDS).max(1);
    if max_connections as u64 > room {
        tracing::warn!(
            max_connections,
            fd_limit = fds,
            using = room,
            "--max-connections is above what the file-descriptor limit allows: lowered"
        );
        return room as usize;
    }
    max_connections
}

/// `surgwam serve`: load onto `device`, start, and run until SIGTERM or ctrl-c.
pub fn run(args: ServeSettings, device: &Device) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    runtime.block_on(async {
        let (model, trained) = load_model(&args.weights, args.encoder_weights.as_deref(), device, args.precision)?;
        println!("{}", crate::model::summary::describe(&model.cfg)?);
        let RunningServer {
            addr,
            shutdown: _keep_open,
            task,
        } = start(&args, model, trained).await?;
        tracing::info!(%addr, trained, "surgwam listening on http://{addr}");
        task.await??;
        tracing::info!("stopped");
        Ok(())
    })
}

//! Service throughput: the real server (`server::start`, port 0) in this process, driven by tokio
//! tasks over a minimal HTTP/1.1 client (one connection per request, `Connection: close`).

use std::net::SocketAddr;
use std::path::Path;
use std::time::Instant;

use anyhow::Context;
use base64::Engine;
use serde_json::{json, Value};
use tokio::net::TcpStream;

use super::harness::percentile;
use crate::model::WorldModel;
use crate::server::{self, ServeSettings};

/// A second handle on the same weights (tensors are reference counted: no copy).
pub(crate) fn share(m: &WorldModel) -> WorldModel {
    WorldModel {
        cfg: m.cfg.clone(),
        encoder: m.encoder.clone(),
        decoder: m.decoder.clone(),
        chunked: m.chunked.clone(),
        oneshot: m.oneshot.clone(),
        trajectory_prior: m.trajectory_prior.clone(),
        composer: m.composer.clone(),
        weights_sha256: m.weights_sha256.clone(),
        verified: m.verified.clone(),
    }
}

/// The JSON request body from an examples/ directory: frame_1.png .. frame_K.png and points.json.
pub(crate) fn request_body(examples: &Path, history: usize) -> anyhow::Result<Vec<u8>> {
    let b64 = base64::engine::general_purpose::STANDARD;
    let frames = (1..=history)
        .map(|i| {
            let p = examples.join(format!("frame_{i}.png"));
            std::fs::read(&p)
                .map(|bytes| b64.encode(bytes))
                .with_context(|| format!("cannot read {}", p.display()))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let p = examples.join("points.json");
    let points: Value =
        serde_json::from_str(&std::fs::read_to_string(&p).with_context(|| format!("{}", p.display()))?)?;
    Ok(serde_json::to_vec(
        &json!({"frames": frames, "points": points, "mode": "chunked", "return_frames": true}),
    )?)
}

async fn write_all(s: &TcpStream, mut buf: &[u8]) -> std::io::Result<()> {
    while !buf.is_empty() {
        s.writable().await?;
        match s.try_write(buf) {
            Ok(n) => buf = &buf[n..],
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => continue,
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

/// POST /forecast; returns the HTTP status code. Reads the response until the server closes.
pub(crate) async fn post_forecast(addr: SocketAddr, body: &[u8]) -> anyhow::Result<u16> {
    let s = TcpStream::connect(addr).await?;
    let head = format!(
        "POST /forecast HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\n\
         Content-Length: {}\r\nConnection: close\r\n\r\n",
        body.len()
    );
    write_all(&s, head.as_bytes()).await?;
    write_all(&s, body).await?;
    let mut response = Vec::new();
    let mut chunk = vec![0u8; 64 * 1024];
    loop {
        s.readable().await?;
        match s.try_read(&mut chunk) {
            Ok(0) => break,
            Ok(n) => response.extend_from_slice(&chunk[..n]),
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => continue,
            Err(e) => return Err(e.into()),
        }
    }
    let status = std::str::from_utf8(&response[..response.len().min(64)])
        .ok()
        .and_then(|t| t.split_whitespace().nth(1))
        .and_then(|c| c.parse::<u16>().ok())
        .context("the server sent no HTTP status line")?;
    Ok(status)
}

/// One setting: `clients` tasks, each sending `per_client` requests back to back.
async fn drive(addr: SocketAddr, body: std::sync::Arc<Vec<u8>>, clients: usize, per_client: usize) -> Value {
    let start = Instant::now();
    let tasks: Vec<_> = (0..clients)
        .map(|_| {
            let body = body.clone();
            tokio::spawn(async move {
                let mut out = Vec::new();
                for _ in 0..per_client {
                    let t = Instant::now();
                    let ok = matches!(post_forecast(addr, &body).await, Ok(200));
                    out.push((ok, t.elapsed().as_secs_f64()));
                }
                out
            })
        })
        .collect();
    let mut results = Vec::new();
    for t in tasks {
        results.extend(t.await.unwrap_or_default());
    }
    let wall = start.elapsed().as_secs_f64();
    let lat: Vec<f64> = results.iter().filter(|r| r.0).map(|r| r.1).collect();
    let ok = lat.len();
    json!({
        "concurrency": clients,
        "requests": clients * per_client,
        "ok": ok,
        "errors": clients * per_client - ok,
        "wall_s": wall,
        "throughput_rps": ok as f64 / wall,
        "latency_p50_s": (!lat.is_empty()).then(|| percentile(&lat, 0.5)),
        "latency_p95_s": (!lat.is_empty()).then(|| percentile(&lat, 0.95)),
    })
}

/// Throughput at each concurrency, batching off (max batch 1) then on (max batch = the largest
/// concurrency, default wait 5 ms), one fresh server per setting after one warm-up request.
pub(crate) fn run(
    model: &WorldModel,
    examples: &Path,
    concurrency: &[usize],
    per_client: usize,
) -> anyhow::Result<Value> {
    let body = std::sync::Arc::new(request_body(examples, model.cfg.rollout.history)?);
    let max_c = concurrency.iter().copied().max().unwrap_or(1);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    let mut rows = Vec::new();
    for batching in [false, true] {
        for &c in concurrency {
            let args = ServeSettings {
                host: "127.0.0.1".into(),
                port: 0,
                max_batch_size: if batching { max_c.max(2) } else { 1 },
                queue_capacity: 2 * max_c.max(16),
                request_timeout_s: 3600.0,
                ..ServeSettings::default()
            };
            let row = rt.block_on(async {
                let s = server::start(&args, share(model), false).await?;
                let warm = post_forecast(s.addr, &body).await?;
                anyhow::ensure!(warm == 200, "warm-up request answered HTTP {warm}");
                let mut row = drive(s.addr, body.clone(), c, per_client).await;
                row["batching"] = json!(batching);
                row["max_batch_size"] = json!(args.max_batch_size);
                s.stop().await?;
                Ok(row)
            })?;
            rows.push(row);
        }
    }
    Ok(Value::Array(rows))
}

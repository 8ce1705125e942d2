//! The PyTorch peer: tools/torch_reference.py on the same bundle and input, in the same run. It
//! checks parity with candle's outputs first, then times the same items.

use std::path::Path;
use std::process::Command;

use anyhow::Context;
use serde_json::{json, Value};

use super::harness::Inputs;
use super::reference;
use crate::model::{ModelConfig, ModelVars, WorldModel};

#[allow(clippy::too_many_arguments)]
pub(crate) fn run(
    python: &Path,
    script: &Path,
    cfg: &ModelConfig,
    vars: &ModelVars,
    model: &WorldModel,
    x: &Inputs,
    runs: usize,
    threads: usize,
    precision: crate::device::Precision,
) -> anyhow::Result<Value> {
    let dir = std::env::temp_dir().join(format!("surgwam-bench-{}", std::process::id()));
    let bundle = dir.join(reference::BUNDLE_DIR);
    eprintln!(
        "writing the bundle, input and candle outputs for PyTorch to {} ...",
        dir.display()
    );
    reference::write_bundle(&bundle, cfg, vars)?;
    let input = dir.join(reference::INPUT);
    reference::save_tensors(
        &input,
        &[("frames".into(), x.frames.clone()), ("points".into(), x.points.clone())],
    )?;
    let expected = dir.join(reference::CANDLE_OUTPUTS);
    reference::save_tensors(&expected, &reference::outputs(model, &x.frames, &x.points)?)?;
    let report = dir.join("torch.json");
    eprintln!("running {} {} --bench ...", python.display(), script.display());
    let status = Command::new(python)
        .arg(script)
        .arg("--bundle")
        .arg(&bundle)
        .arg("--check")
        .arg(&input)
        .arg(&expected)
        .arg("--bench")
        .args(["--runs", &runs.to_string(), "--threads", &threads.to_string()])
        // The peer computes where candle does: the same GPU, or the CPU.
        .args(["--device", &crate::device::describe(model.device())])
        // bf16: the peer runs under torch.autocast (oneDNN's bf16 kernels on the CPU).
        .args(["--dtype", precision.as_str()])
        .arg("--json")
        .arg(&report)
        .stdout(std::process::Stdio::null())
        .status()
        .with_context(|| format!("cannot run {}", python.display()))?;
    let v = read_peer_report(&report, status);
    std::fs::remove_dir_all(&dir).ok();
    v
}

/// A PyTorch peer's JSON report, once it has exited with `status` (this item's and the training
/// item's peers).
pub(super) fn read_peer_report(report: &std::path::Path, status: std::process::ExitStatus) -> anyhow::Result<Value> {
    let text =
        std::fs::read_to_string(report).with_context(|| format!("the PyTorch peer wrote no report ({status})"))?;
    serde_json::from_str(&text).with_context(|| format!("the PyTorch peer's report {}", report.display()))
}

/// A PyTorch peer of the train or gemm item: a Python with torch, its script, and where it runs.
pub(crate) struct Peer<'a> {
    pub(crate) python: &'a Path,
    pub(crate) script: &'a Path,
    pub(crate) threads: usize,
    /// The CPU the bench pinned itself to, where the peer pins itself too.
    pub(crate) cpu: Option<usize>,
}

impl Peer<'_> {
    /// `python script --threads N [--cpu C]`; each item adds its own arguments.
    pub(super) fn command(&self) -> Command {
        let mut cmd = Command::new(self.python);
        cmd.arg(self.script).args(["--threads", &self.threads.to_string()]);
        if let Some(cpu) = self.cpu {
            cmd.args(["--cpu", &cpu.to_string()]);
        }
        cmd
    }
}

/// Whether candle times its side first in run `i` when the sides alternate: runs 0 and 3 of every
/// 4 (candle, PyTorch, PyTorch, candle, ...), so neither side always follows the other.
pub(super) fn candle_goes_first(i: usize) -> bool {
    matches!(i % 4, 0 | 3)
}

/// A directory the peer reads its inputs from, removed however the bench ends.
pub(super) struct ScratchDir(pub(super) std::path::PathBuf);

impl Drop for ScratchDir {
    fn drop(&mut self) {
        std::fs::remove_dir_all(&self.0).ok();
    }
}

/// A PyTorch peer in `--serve` mode, so that the two sides can take turns: after its parity check
/// it prints `ready`, then answers each request line with one JSON line, until `done`; its report
/// goes to the file `report` (the train and gemm items' peers).
pub(super) struct ServedPeer {
    child: std::process::Child,
    to: std::process::ChildStdin,
    from: std::io::Lines<std::io::BufReader<std::process::ChildStdout>>,
    report: std::path::PathBuf,
}

/// How a peer that never said `ready` ended, and the first line it printed, if any.
pub(super) type Stopped = (std::process::ExitStatus, Option<String>);

impl ServedPeer {
    /// Runs `cmd` (the script and its arguments) and waits for `ready`; `Ok(Err(..))` when the peer
    /// exits first (a failed parity check, which its report says), `Err` when it cannot be run.
    pub(super) fn start(mut cmd: Command, report: std::path::PathBuf) -> anyhow::Result<Result<Self, Stopped>> {
        use std::io::BufRead;
        use std::process::Stdio;
        let mut child = cmd
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .with_context(|| format!("cannot run {:?}", cmd.get_program()))?;
        let to = child.stdin.take().context("the peer's stdin")?;
        let mut from = std::io::BufReader::new(child.stdout.take().context("the peer's stdout")?).lines();
        let first = from.next().transpose()?;
        if first.as_deref() == Some("ready") {
            return Ok(Ok(Self {
                child,
                to,
                from,
                report,
            }));
        }
        drop(to);
        Ok(Err((child.wait()?, first)))
    }

    /// Sends one request line and returns the peer's JSON answer.
    pub(super) fn ask(&mut self, request: &str) -> anyhow::Result<Value> {
        use std::io::Write;
        writeln!(self.to, "{request}")?;
        self.to.flush()?;
        let line = self
            .from
            .next()
            .transpose()?
            .context("the PyTorch peer stopped mid-run")?;
        serde_json::from_str(&line).with_context(|| format!("the PyTorch peer said {line:?}"))
    }

    /// Ends the peer and returns its report.
    pub(super) fn finish(mut self) -> anyhow::Result<Value> {
        use std::io::Write;
        writeln!(self.to, "done")?;
        drop(self.to);
        let status = self.child.wait()?;
        read_peer_report(&self.report, status)
    }
}

/// candle / PyTorch for each timing both sides measured (below 1: candle is faster).
pub(crate) fn ratios(candle: &Value, torch: &Value) -> Value {
    let pairs = [
        (
            "encoder_per_step",
            &candle["encoder"]["per_step_s"],
            "encoder_per_step_s",
        ),
        (
            "predictor_per_chunk",
            &candle["predictor"]["per_chunk_s"],
            "predictor_per_chunk_s",
        ),
        (
            "decoder_per_frame",
            &candle["decoder"]["per_frame_s"],
            "decoder_per_frame_s",
        ),
        ("forecast_p50", &candle["forecast"]["p50_s"], "forecast_p50_s"),
        ("forecast_p95", &candle["forecast"]["p95_s"], "forecast_p95_s"),
        // PyTorch has no step cache: its full forecast is what a streaming client of it pays.
        (
            "stream_p50_vs_forecast_p50",
            &candle["stream"]["p50_s"],
            "forecast_p50_s",
        ),
        (
            "stream_p95_vs_forecast_p95",
            &candle["stream"]["p95_s"],
            "forecast_p95_s",
        ),
    ];
    let mut out = json!({});
    for (name, c, t) in pairs {
        if let (Some(c), Some(t)) = (c.as_f64(), torch[t].as_f64()) {
            out[name] = json!(c / t);
        }
    }
    out
}

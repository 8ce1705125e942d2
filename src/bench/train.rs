//! The training-step item of `surgwam bench` (`--what train`) and what its PyTorch peer,
//! tools/torch_train_reference.py, reads.
//!
//! One optimiser step of the chunked predictor stage, as `train::trainer` runs it: the scheduled-
//! sampling rollout (`objective::training_rollout`), the paper's weighted loss with the decoded-frame
//! terms through the frozen decoder (`objective::predictor_loss`), backward, and AdamW with global-
//! norm clipping (`train::adamw`). Everything is drawn from the seed, so any process (the bench, the
//! fixture test tests/bench_train.rs) rebuilds the same step bit for bit:
//!
//! - the trainable predictor is the bench's seeded chunked predictor (`reference::seeded_model`'s
//!   weights: component seed 4 seed + 2, biases and LayerNorm gains redrawn), as `Var`s;
//! - the frozen decoder is the seeded model's decoder (component 4 seed + 1, constants redrawn);
//! - the batch is random latents of the preset's width, [b, 20, n, d], a jittered straight track per
//!   sample and uniform noise frames [b, 20, 3, s, s] (the predictor stage never runs the encoder: its
//!   latents come from the cache, so the model here holds a small all-zero placeholder encoder);
//! - the scheduled-sampling draws (Bernoulli mask per batch element and step, the point noise, the
//!   start of the decoded run) come from the crate's own `Rng`, as in training. `replay_draws`
//!   replays them from a copy of the generator, the bench checks that the replay consumed exactly
//!   what the step did (the generator states agree afterwards), and exports them so that PyTorch
//!   feeds back the same states and decodes the same run.

use std::path::Path;
use std::time::Instant;

use anyhow::Context;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use serde_json::{json, Value};

use super::harness::median;
use super::reference::{randomise_constants, save_tensors};
use super::torch::{candle_goes_first, read_peer_report, Peer, ScratchDir, ServedPeer};
use crate::model::init::{frozen_var_builder, seeded_var_builder};
use crate::model::{bundle, Decoder, Encoder, LatentState, ModelConfig, Predictor, RolloutMode, WorldModel};
use crate::rng::Rng;
use crate::train::adamw::AdamW;
use crate::train::objective::{predictor_loss, training_rollout, LossTerms, TrainFeedback, Truth};
use crate::train::TrainConfig;

/// The recipe file of the tiny predictor stage; its batch size, sampling, loss and optimiser settings.
pub(crate) const RECIPE: &str = "configs/tiny-predictor.toml";

/// Files of an exported training step (`export` and `export_step`), read by
/// tools/torch_train_reference.py.
pub(crate) const TRAIN_CONFIG: &str = "train_config.toml";
pub(crate) const BATCH: &str = "train_batch.safetensors";
pub(crate) const DRAWS: &str = "train_draws.json";
pub(crate) const CANDLE_WEIGHTS: &str = "candle_step.safetensors";
pub(crate) const CANDLE_STEP: &str = "candle_step.json";
pub(crate) const SETUP: &str = "train_setup.json";
/// Prefix of the AdamW first moments in CANDLE_WEIGHTS: after one step m = (1 - beta1) c g, the
/// clipped gradient, so they compare the backward pass itself.
pub const MOMENT_PREFIX: &str = "adam_m.";

/// The original (width, height) of the step's clips: the synthetic benchmark's.
const BENCH_FRAME_SIZE: (u32, u32) = (480, 270);

/// Relative tolerance of the loss terms and the updated weights (tools/torch_train_reference.py).
pub const TOL: f64 = 1e-4;

/// The recipe of the bench's step: configs/tiny-predictor.toml when it exists (else the paper's
/// defaults), with the batch size `batch` when given, else the recipe's for `tiny` and 1 (the
/// paper's) for any other preset. Returns the config and where it came from.
pub(crate) fn recipe(preset: &str, batch: Option<usize>) -> anyhow::Result<(TrainConfig, String)> {
    let (mut tc, mut source) = match std::fs::read_to_string(RECIPE) {
        Ok(text) => (TrainConfig::from_toml_str(&text)?, RECIPE.to_string()),
        Err(e) => {
            // Said aloud: from another directory the bench would otherwise time a different step
            // (batch 1, no image-term subsampling) with only the JSON's `recipe` to show it.
            eprintln!(
                "note: {RECIPE} not readable from {} ({e}); the train item times the paper's defaults \
                 (TrainConfig::default()); run from the repository root for the recipe's step",
                std::env::current_dir().map_or_else(|_| "here".to_string(), |d| d.display().to_string())
            );
            (TrainConfig::default(), "TrainConfig::default()".to_string())
        }
    };
    let b = batch.unwrap_or(if preset == "tiny" { tc.batch_size } else { 1 });
    if b != tc.batch_size {
        source.push_str(&format!(" with batch_size {b}"));
        tc.batch_size = b;
    }
    Ok((tc, source))
}

/// Everything one training step reads.
pub struct TrainSetup {
    pub(crate) cfg: ModelConfig,
    pub(crate) tc: TrainConfig,
    pub(crate) seed: u64,
    /// The frozen decoder (and a placeholder encoder): what `predictor_loss` reads.
    pub(crate) model: WorldModel,
    pub(crate) decoder_vars: VarMap,
    pub(crate) predictor: Predictor,
    /// The predictor's trainable variables.
    pub(crate) vars: VarMap,
    pub(crate) truth: Truth,
}

/// A jittered straight track per sample, [b, steps, 2]: start in [0.25, 0.75]^2, a per-step motion
/// of about 0.01, jitter 0.003.
fn track(rng: &mut Rng, b: usize, steps: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(b * steps * 2);
    for _ in 0..b {
        let (x0, y0) = (rng.range(0.25, 0.75), rng.range(0.25, 0.75));
        let (vx, vy) = (0.01 * rng.normal(), 0.01 * rng.normal());
        for t in 0..steps {
            out.push((x0 + vx * t as f64 + 0.003 * rng.normal()) as f32);
            out.push((y0 + vy * t as f64 + 0.003 * rng.normal()) as f32);
        }
    }
    out
}

impl TrainSetup {
    /// Builds the model and the predictor to train, every variable drawn from streams seeded by `seed`.
    pub fn new(cfg: &ModelConfig, tc: &TrainConfig, seed: u64, dev: &Device) -> anyhow::Result<Self> {
        cfg.validate()?;
        let component = |c: u64| seed.wrapping_mul(4).wrapping_add(c);
        let decoder_vars = VarMap::new();
        Decoder::new(
            &cfg.decoder,
            &cfg.encoder,
            seeded_var_builder(&decoder_vars, component(1), dev),
        )?;
        randomise_constants(&decoder_vars, seed, 1)?;
        let placeholder = Encoder::new(&ModelConfig::tiny().encoder, VarBuilder::zeros(DType::F32, dev))?;
        let model = WorldModel {
            cfg: cfg.clone(),
            encoder: placeholder,
            decoder: Decoder::new(&cfg.decoder, &cfg.encoder, frozen_var_builder(&decoder_vars, dev))?,
            chunked: None,
            oneshot: None,
            trajectory_prior: None,
            composer: None,
            weights_sha256: Vec::new(),
            verified: None,
        };
        let vars = VarMap::new();
        // Built over the variables it creates; the redraw updates them in place.
        let predictor = Predictor::new(
            &cfg.predictor,
            &cfg.encoder,
            &cfg.rollout,
            RolloutMode::Chunked,
            seeded_var_builder(&vars, component(2), dev),
        )?;
        randomise_constants(&vars, seed, 2)?;
        let (b, total) = (tc.batch_size, cfg.rollout.history + cfg.rollout.horizon);
        let (n, d, s) = (
            cfg.encoder.tokens_per_grid(),
            cfg.encoder.hidden_size,
            cfg.encoder.image_size,
        );
        let mut rng = Rng::derive(seed, &[0x7a1b, b as u64]);
        let mut normal = |len: usize| -> Vec<f32> { (0..len).map(|_| rng.normal() as f32).collect() };
        let mid = Tensor::from_vec(normal(b * total * n * d), (b, total, n, d), dev)?;
        let last = Tensor::from_vec(normal(b * total * n * d), (b, total, n, d), dev)?;
        let points = Tensor::from_vec(track(&mut rng, b, total), (b, total, 2), dev)?;
        let pixels: Vec<f32> = (0..b * total * 3 * s * s).map(|_| rng.f64() as f32).collect();
        let frames = Tensor::from_vec(pixels, (b, total, 3, s, s), dev)?;
        Ok(Self {
            cfg: cfg.clone(),
            tc: tc.clone(),
            seed,
            model,
            decoder_vars,
            predictor,
            vars,
            truth: Truth {
                state: LatentState { mid, last, points },
                frames: Some(frames),
                // The synthetic benchmark's frame size; only `loss.traj_units = "pixels"` reads it.
                sizes: vec![BENCH_FRAME_SIZE; b],
            },
        })
    }

    pub(crate) fn feedback(&self) -> TrainFeedback {
        TrainFeedback::at(self.tc.sampling.max_prob, &self.tc.sampling)
    }

    /// The generator of the scheduled-sampling draws, fresh for the first step.
    pub fn rng(&self) -> Rng {
        Rng::derive(self.seed, &[0x5a3d])
    }

    /// A fresh AdamW over the predictor's variables, with the config's optimiser settings.
    pub fn optimiser(&self) -> candle_core::Result<AdamW> {
        AdamW::new(&self.vars, self.tc.optim.clone())
    }

    /// Deep copies of the predictor's variables, by name (a `Var`'s storage is updated in place).
    pub fn weights(&self) -> candle_core::Result<Vec<(String, Tensor)>> {
        let data = self.vars.data().lock().unwrap();
        let mut out = data
            .iter()
            .map(|(k, v)| Ok((k.clone(), v.as_tensor().copy()?)))
            .collect::<candle_core::Result<Vec<_>>>()?;
        out.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(out)
    }
}

/// What one step measured: its loss terms, the gradient norm before clipping, and the seconds of
/// its four phases.
pub struct StepOut {
    /// The loss terms of the step.
    pub terms: LossTerms,
    /// Global L2 norm of the gradients before clipping.
    pub grad_norm: f64,
    /// rollout (forward), loss and decode, backward, optimiser (norm, clipping, AdamW).
    pub(crate) phases: [f64; 4],
}

/// One optimiser step at the recipe's base rate, as `harness` has always timed it.
pub(crate) fn step(s: &TrainSetup, opt: &mut AdamW, rng: &mut Rng) -> anyhow::Result<StepOut> {
    let k = s.cfg.rollout.history;
    let t0 = Instant::now();
    let pred = training_rollout(&s.predictor, k, &s.truth.state, &s.feedback(), rng)?;
    let t1 = Instant::now();
    let loss = predictor_loss(&s.model, &pred, &s.truth, k, &s.tc.loss, None, rng)?;
    let t2 = Instant::now();
    let grads = loss.total.backward()?;
    let t3 = Instant::now();
    let stats = opt.step(&grads, s.tc.optim.lr)?;
    let t4 = Instant::now();
    let d = |a: Instant, b: Instant| (b - a).as_secs_f64();
    Ok(StepOut {
        terms: loss.terms,
        grad_norm: stats.grad_norm,
        phases: [d(t0, t1), d(t1, t2), d(t2, t3), d(t3, t4)],
    })
}

/// The random draws of one step, in the order `objective` makes them.
#[derive(Debug, Clone, PartialEq)]
pub struct Draws {
    pub(crate) chunks: usize,
    pub(crate) batch: usize,
    pub(crate) chunk: usize,
    /// Per chunk, batch element and predicted step: 1 feeds the prediction back, 0 the truth
    /// ([chunks, b, chunk]); None when rho is 0 (no draws, the truth is fed back).
    pub(crate) mask: Option<Vec<f32>>,
    /// Per chunk the noise added to the points slid into the window ([chunks, b, chunk, 2]); None
    /// when point_noise is 0.
    pub(crate) noise: Option<Vec<f32>>,
    /// The first future step (0-based) of the decoded run; None when no image term is computed.
    pub(crate) start: Option<usize>,
    /// Its length.
    pub(crate) run: usize,
}

/// Replays, from `rng`, the draws that `training_rollout` and `predictor_loss` make for this setup:
/// per chunk (including the last, whose window is slid but not used) `mix_states` draws b * chunk
/// Bernoulli(rho) values when rho > 0, then b * chunk * 2 normals for the point noise when it is on;
/// then `predictor_loss` draws the start of the decoded run when the run is shorter than the
/// horizon. `bench` checks the replay against the real step by the generator's state.
pub(crate) fn replay_draws(s: &TrainSetup, rng: &mut Rng) -> Draws {
    let feed = s.feedback();
    let r = &s.cfg.rollout;
    let (b, chunk, h) = (s.tc.batch_size, r.chunk, r.horizon);
    let chunks = h.div_ceil(chunk);
    let (mut mask, mut noise) = (Vec::new(), Vec::new());
    for _ in 0..chunks {
        if feed.rho > 0.0 {
            mask.extend((0..b * chunk).map(|_| if rng.chance(feed.rho) { 1f32 } else { 0.0 }));
        }
        if feed.point_noise > 0.0 {
            noise.extend((0..b * chunk * 2).map(|_| (feed.point_noise * rng.normal()) as f32));
        }
    }
    let l = &s.tc.loss;
    let image = l.has_image_terms();
    let run = if l.rgb_steps_per_sample == 0 {
        h
    } else {
        l.rgb_steps_per_sample.min(h)
    };
    let start = (image && s.truth.frames.is_some()).then(|| if run < h { rng.below(h - run + 1) } else { 0 });
    Draws {
        chunks,
        batch: b,
        chunk,
        mask: (feed.rho > 0.0).then_some(mask),
        noise: (feed.point_noise > 0.0).then_some(noise),
        start,
        run,
    }
}

impl Draws {
    pub(crate) fn to_json(&self) -> Value {
        json!({
            "chunks": self.chunks, "batch": self.batch, "chunk": self.chunk,
            "mask": self.mask, "noise": self.noise, "start": self.start, "run": self.run,
        })
    }
}

/// Writes what PyTorch needs besides the draws and candle's results: config.toml (the model),
/// decoder.safetensors, predictor_chunked.safetensors (the predictor before the step; call this
/// before stepping), train_config.toml, train_batch.safetensors (mid, last, points, frames) and
/// train_setup.json (preset, seed, batch size).
pub fn export(dir: &Path, s: &TrainSetup) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    std::fs::write(dir.join(bundle::CONFIG), s.cfg.to_toml_string()?)?;
    std::fs::write(dir.join(TRAIN_CONFIG), toml::to_string(&s.tc)?)?;
    let setup = json!({"preset": s.cfg.preset, "seed": s.seed, "batch_size": s.tc.batch_size});
    std::fs::write(dir.join(SETUP), serde_json::to_string_pretty(&setup)?)?;
    s.decoder_vars.save(dir.join(bundle::DECODER))?;
    save_tensors(&dir.join(bundle::predictor(RolloutMode::Chunked)), &s.weights()?)?;
    let t = &s.truth;
    let frames = t.frames.clone().context("the bench's batch has frames")?;
    save_tensors(
        &dir.join(BATCH),
        &[
            ("mid".into(), t.state.mid.clone()),
            ("last".into(), t.state.last.clone()),
            ("points".into(), t.state.points.clone()),
            ("frames".into(), frames),
        ],
    )
}

/// Writes the draws and candle's result of the first step: the loss terms, the gradient norm, the
/// updated weights and AdamW's first moments (`MOMENT_PREFIX`).
pub fn export_step(dir: &Path, s: &TrainSetup, draws: &Draws, out: &StepOut, opt: &AdamW) -> anyhow::Result<()> {
    std::fs::write(dir.join(DRAWS), serde_json::to_string(&draws.to_json())?)?;
    let step = json!({"terms": out.terms, "grad_norm": out.grad_norm});
    std::fs::write(dir.join(CANDLE_STEP), serde_json::to_string_pretty(&step)?)?;
    let mut tensors = s.weights()?;
    tensors.extend(first_moments(opt)?);
    save_tensors(&dir.join(CANDLE_WEIGHTS), &tensors)
}

/// AdamW's first moments, named `MOMENT_PREFIX` + variable, sorted (deep copies).
pub fn first_moments(opt: &AdamW) -> candle_core::Result<Vec<(String, Tensor)>> {
    let (m, _, _) = opt.state();
    let mut out = m
        .iter()
        .map(|(k, t)| Ok((format!("{MOMENT_PREFIX}{k}"), t.copy()?)))
        .collect::<candle_core::Result<Vec<_>>>()?;
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(out)
}

/// The first step of a fresh setup: replays its draws from a copy of `rng`, takes the step, checks
/// that the replay drew what the step did, and returns the draws with the step.
pub fn first_step(s: &TrainSetup, opt: &mut AdamW, rng: &mut Rng) -> anyhow::Result<(Draws, StepOut)> {
    let mut replayed = rng.clone();
    let draws = replay_draws(s, &mut replayed);
    let out = step(s, opt, rng)?;
    anyhow::ensure!(
        rng.state() == replayed.state(),
        "bench::train::replay_draws no longer draws what train::objective draws (generator state \
         {:#x} after the step, {:#x} after the replay): update it",
        rng.state(),
        replayed.state()
    );
    Ok((draws, out))
}

/// `surgwam bench export-train`: the exported step of `export` and `export_step` in `dir`.
pub(crate) fn export_all(
    dir: &Path,
    cfg: &ModelConfig,
    tc: &TrainConfig,
    seed: u64,
    dev: &Device,
) -> anyhow::Result<()> {
    let s = TrainSetup::new(cfg, tc, seed, dev)?;
    export(dir, &s)?;
    let mut opt = s.optimiser()?;
    let (draws, out) = first_step(&s, &mut opt, &mut s.rng())?;
    export_step(dir, &s, &draws, &out, &opt)
}

/// The bench item: the first step (warm-up, and the one PyTorch must reproduce), then `runs` timed
/// steps; per phase the median. With a peer, PyTorch runs the same first step and checks it against
/// candle's (failing the bench when it disagrees, before anything is timed); then the two sides'
/// timed steps alternate, one of each in turn (candle, PyTorch, PyTorch, candle, ...), so that a
/// change in the machine's load during the run falls on both sides alike instead of on whichever
/// ran second.
pub(crate) fn bench(
    cfg: &ModelConfig,
    seed: u64,
    runs: usize,
    batch: Option<usize>,
    peer: Option<Peer>,
    dev: &Device,
) -> anyhow::Result<Value> {
    let (tc, source) = recipe(&cfg.preset, batch)?;
    let s = TrainSetup::new(cfg, &tc, seed, dev)?;
    let dir = std::env::temp_dir().join(format!("surgwam-bench-train-{}", std::process::id()));
    let _scratch = match peer {
        Some(_) => {
            let scratch = ScratchDir(dir.clone());
            export(&dir, &s)?;
            Some(scratch)
        }
        None => None,
    };
    let mut opt = s.optimiser()?;
    let mut rng = s.rng();
    let (draws, first) = first_step(&s, &mut opt, &mut rng)?;
    let mut session = match &peer {
        Some(p) => {
            export_step(&dir, &s, &draws, &first, &opt)?;
            Some(PeerSession::start(p, &dir)?)
        }
        None => None,
    };
    let mut phases = [Vec::new(), Vec::new(), Vec::new(), Vec::new()];
    let mut steps = Vec::new();
    let mut paired = Vec::new();
    for i in 0..runs.max(1) {
        let candle_first = candle_goes_first(i);
        let mut torch_step = None;
        if let (Some(p), false) = (session.as_mut(), candle_first) {
            torch_step = Some(p.step()?);
        }
        let out = step(&s, &mut opt, &mut rng)?;
        if let (Some(p), true) = (session.as_mut(), candle_first) {
            torch_step = Some(p.step()?);
        }
        let total = out.phases.iter().sum::<f64>();
        if let Some(t) = torch_step {
            paired.push(total / t);
        }
        steps.push(total);
        for (slot, t) in phases.iter_mut().zip(out.phases) {
            slot.push(t);
        }
    }
    let [rollout_s, loss_s, backward_s, optimiser_s] = phases.map(|t| median(&t));
    let feed = s.feedback();
    let mut v = json!({
        "step_s": median(&steps), "rollout_s": rollout_s, "loss_and_decode_s": loss_s,
        "backward_s": backward_s, "optimiser_s": optimiser_s, "runs": steps.len(),
        "batch_size": tc.batch_size, "recipe": source, "rho": feed.rho,
        "backprop_through_rollout": feed.backprop, "point_noise": feed.point_noise,
        "decoded_steps": draws.run, "first_step": {"terms": first.terms, "grad_norm": first.grad_norm},
        "trainable_parameters": s.vars.all_vars().iter().map(|v| v.elem_count()).sum::<usize>(),
        "peak_rss_mb": super::peak::peak_rss_mb(),
    });
    if let Some(p) = session {
        let mut t = p.finish()?;
        t["paired_step_ratios"] = json!(paired);
        t["paired_step_ratio_median"] = json!(median(&paired));
        v["torch"] = t;
    }
    Ok(v)
}

/// The PyTorch peer as a child process in `--serve` mode: it takes the exported first step, checks
/// it, and then times one step per `step` line it reads, answering each with that step's phases.
struct PeerSession(ServedPeer);

impl PeerSession {
    /// Starts the peer and waits for its parity check: an error (the peer's own words) when the
    /// check fails or the peer does not start.
    fn start(p: &Peer, dir: &Path) -> anyhow::Result<Self> {
        let report = dir.join("torch_train.json");
        eprintln!(
            "running {} {} --dir {} --check --serve ...",
            p.python.display(),
            p.script.display(),
            dir.display()
        );
        let mut cmd = p.command();
        cmd.arg("--dir")
            .arg(dir)
            .arg("--check")
            .arg("--serve")
            .arg("--json")
            .arg(&report);
        let (status, first) = match ServedPeer::start(cmd, report.clone())? {
            Ok(peer) => return Ok(Self(peer)),
            Err(stopped) => stopped,
        };
        let parity = read_peer_report(&report, status).map(|t| t["parity"].clone());
        match parity {
            Ok(parity) if parity["ok"].as_bool() == Some(false) => anyhow::bail!(
                "the PyTorch training step disagrees with candle's beyond {TOL} relative: loss terms \
                 and gradient norm {}, updated weights {}, first moments {}, missing {}; nothing \
                 timed. Per term: {}",
                parity["max_rel_terms"],
                parity["max_rel_weights"],
                parity["max_rel_moments"],
                parity["missing"],
                parity["terms"]
            ),
            Ok(_) => anyhow::bail!("the PyTorch peer stopped before timing ({status}, said {first:?})"),
            Err(e) => Err(e),
        }
    }

    /// One timed PyTorch step; its whole time in seconds.
    fn step(&mut self) -> anyhow::Result<f64> {
        let v = self.0.ask("step")?;
        v["step_s"]
            .as_f64()
            .with_context(|| format!("the PyTorch peer said {v}"))
    }

    /// Ends the peer and returns its report (parity, and the medians of the steps it timed).
    fn finish(self) -> anyhow::Result<Value> {
        self.0.finish()
    }
}

/// candle / PyTorch per phase and for the whole step; `torch` is the peer's report.
pub(crate) fn ratios(candle: &Value, torch: &Value) -> Value {
    let mut out = json!({});
    for k in ["step_s", "rollout_s", "loss_and_decode_s", "backward_s", "optimiser_s"] {
        if let (Some(c), Some(t)) = (candle[k].as_f64(), torch["bench"][k].as_f64()) {
            out[k.trim_end_matches("_s")] = json!(c / t);
        }
    }
    out
}

/// ||a - b||_2 / ||b||_2 over two equally long slices, in f64: how the training parity compares a
/// tensor (tools/torch_train_reference.py; see docs/PERFORMANCE.md for why not element by element).
pub fn rel_l2(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len(), "length mismatch");
    let (mut d, mut n) = (0f64, 0f64);
    for (&x, &y) in a.iter().zip(b) {
        d += (x as f64 - y as f64).powi(2);
        n += (y as f64).powi(2);
    }
    if n == 0.0 {
        if d == 0.0 {
            0.0
        } else {
            f64::INFINITY
        }
    } else {
        (d / n).sqrt()
    }
}

/// The file names the fixture's manifest hashes: what PyTorch read to compute it.
pub const INPUT_FILES: [&str; 7] = [
    bundle::CONFIG,
    TRAIN_CONFIG,
    SETUP,
    bundle::DECODER,
    "predictor_chunked.safetensors",
    BATCH,
    DRAWS,
];

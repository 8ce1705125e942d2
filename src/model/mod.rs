//! The surgical world-action model: frozen encoder, joint predictor, frozen decoder, rollout.

pub(crate) mod composer;
pub mod config;
pub(crate) mod decoder;
pub mod encoder;
pub mod init;
pub(crate) mod instrument;
pub(crate) mod kernels;
pub mod layers;
pub mod neighbours;
pub(crate) mod predictor;
pub mod rollout;
pub mod state;
pub mod step_cache;
pub mod summary;
pub mod weights;

use std::path::{Path, PathBuf};

use anyhow::Context;
use candle_core::{Device, Tensor};
use candle_nn::{VarBuilder, VarMap};

pub use config::{FrameComposition, ModelConfig, RolloutMode};
pub(crate) use decoder::Decoder;
pub use encoder::Encoder;
pub(crate) use predictor::Predictor;
pub(crate) use state::LatentState;

/// File names inside a model bundle directory (e.g. `weights/`), and its checksum list.
pub mod bundle {
    use std::collections::BTreeMap;
    use std::path::{Path, PathBuf};

    use anyhow::Context;

    /// The model config.
    pub const CONFIG: &str = "config.toml";
    /// Frozen encoder weights.
    pub const ENCODER: &str = "encoder.safetensors";
    /// Frozen decoder weights.
    pub const DECODER: &str = "decoder.safetensors";
    /// sha256 of every file of the bundle, in `sha256sum` format (`sha256sum -c SHA256SUMS` checks it).
    pub const CHECKSUMS: &str = "SHA256SUMS";
    /// The learned frame composer (`decoder.composition = "composer"`), when the bundle has one.
    pub const COMPOSER: &str = "composer.safetensors";
    /// The bank of the `neighbour` trajectory prior (`predictor.traj_prior`), kept in f32.
    pub const TRAJECTORY_PRIOR: &str = "trajectory_prior.safetensors";
    /// The predictor weights of `mode`.
    pub fn predictor(mode: super::RolloutMode) -> String {
        format!("predictor_{}.safetensors", mode.as_str())
    }

    /// The bundle's model config (`dir/config.toml`).
    pub fn read_config(dir: &Path) -> anyhow::Result<super::ModelConfig> {
        let path = dir.join(CONFIG);
        let text =
            std::fs::read_to_string(&path).with_context(|| format!("cannot read model config {}", path.display()))?;
        super::ModelConfig::from_toml_str(&text).with_context(|| format!("in {}", path.display()))
    }

    /// The files a bundle's checksum list covers: config.toml and every `.safetensors` file.
    fn bundle_files(dir: &Path) -> anyhow::Result<Vec<String>> {
        let mut names: Vec<String> = std::fs::read_dir(dir)
            .with_context(|| format!("cannot read {}", dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.file_name().to_string_lossy().into_owned()))
            .filter(|n| n == CONFIG || n.ends_with(".safetensors"))
            .collect();
        names.sort();
        Ok(names)
    }

    /// (Re)writes `dir/SHA256SUMS` over config.toml and every `.safetensors` file there.
    pub fn write_checksums(dir: &Path) -> anyhow::Result<PathBuf> {
        let mut text = String::new();
        for name in bundle_files(dir)? {
            text.push_str(&format!("{}  {name}\n", super::sha256_file(&dir.join(&name))?));
        }
        let path = dir.join(CHECKSUMS);
        crate::files::write_atomic(&path, text.as_bytes())?;
        Ok(path)
    }

    /// Checks a bundle against its `SHA256SUMS`: every listed file must exist and match, and every
    /// weights file or config must be listed. Returns the verified hashes by file name, or `None`
    /// when the bundle has no checksum list (nothing to verify against).
    pub(crate) fn verify_checksums(dir: &Path) -> anyhow::Result<Option<BTreeMap<String, String>>> {
        let list = dir.join(CHECKSUMS);
        let text = match std::fs::read_to_string(&list) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(e).with_context(|| format!("cannot read {}", list.display())),
        };
        let mut want = BTreeMap::new();
        for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
            let (hash, name) = line
                .split_once("  ")
                .or_else(|| line.split_once(" *"))
                .filter(|(h, n)| h.len() == 64 && h.bytes().all(|b| b.is_ascii_hexdigit()) && !n.is_empty())
                .with_context(|| {
                    format!(
                        "{} line {}: expected '<sha256>  <file>', got {line:?}",
                        list.display(),
                        i + 1
                    )
                })?;
            anyhow::ensure!(
                !name.contains('/') && !name.contains(".."),
                "{} line {}: {name:?} is not a file of the bundle",
                list.display(),
                i + 1
            );
            want.insert(name.to_string(), hash.to_ascii_lowercase());
        }
        let mut got = BTreeMap::new();
        for (name, hash) in &want {
            let path = dir.join(name);
            anyhow::ensure!(
                path.exists(),
                "{} lists {name}, which is missing from the bundle",
                list.display()
            );
            let actual = super::sha256_file(&path)?;
            anyhow::ensure!(
                &actual == hash,
                "{}: sha256 is {actual} but {} says {hash}: the file is damaged or was replaced. Restore it, \
                 or if the change is intended, regenerate the list (sha256sum config.toml *.safetensors > {CHECKSUMS})",
                path.display(),
                list.display()
            );
            got.insert(name.clone(), actual);
        }
        for name in bundle_files(dir)? {
            anyhow::ensure!(
                want.contains_key(&name),
                "{} is not listed in {}: an unverified file in a checksummed bundle. Regenerate the list \
                 (sha256sum config.toml *.safetensors > {CHECKSUMS}) if it belongs there",
                dir.join(&name).display(),
                list.display()
            );
        }
        Ok(Some(got))
    }
}

/// A forecast: latents and points for every future step, and the decoded frames when asked for.
#[derive(Debug, Clone)]
pub struct Forecast {
    /// Predicted latent grids and points, [batch, horizon, ...].
    pub latents: LatentState,
    /// [batch, horizon, 3, size, size], RGB clamped to [0, 1].
    pub frames: Option<Tensor>,
}

impl Forecast {
    /// [batch, horizon, 2], normalised (x / width, y / height).
    pub fn points(&self) -> &Tensor {
        &self.latents.points
    }
}

/// The whole model: frozen encoder and decoder and the predictors the bundle has.
pub struct WorldModel {
    /// The config it was built from.
    pub cfg: ModelConfig,
    /// The frozen encoder.
    pub encoder: Encoder,
    /// The frozen decoder.
    pub decoder: Decoder,
    /// The chunked predictor, when the bundle has one.
    pub chunked: Option<Predictor>,
    /// The one-shot predictor, when the bundle has one.
    pub oneshot: Option<Predictor>,
    /// The bank of the `neighbour` trajectory prior, when the config asks for it.
    pub(crate) trajectory_prior: Option<std::sync::Arc<neighbours::NeighbourBaseline>>,
    /// The learned frame composer, when the bundle has `composer.safetensors`.
    pub(crate) composer: Option<composer::Composer>,
    /// sha256 of each weights file the model was loaded from, by file name.
    pub weights_sha256: Vec<(String, String)>,
    /// The bundle's files as verified against its `SHA256SUMS` at load; `None`: not verified (no
    /// list, or not loaded from a bundle).
    pub verified: Option<std::collections::BTreeMap<String, String>>,
}

/// Trainable variables of a freshly initialised model, one map per component so each saves to its
/// own bundle file.
pub struct ModelVars {
    /// Encoder variables.
    pub encoder: VarMap,
    /// Decoder variables.
    pub decoder: VarMap,
    /// Chunked predictor variables.
    pub chunked: VarMap,
    /// One-shot predictor variables.
    pub oneshot: VarMap,
}

impl WorldModel {
    /// Builds the model from one variable source per component; a predictor without one is left out.
    pub fn build(
        cfg: &ModelConfig,
        encoder: VarBuilder,
        decoder: VarBuilder,
        chunked: Option<VarBuilder>,
        oneshot: Option<VarBuilder>,
    ) -> candle_core::Result<Self> {
        let predictor = |vb: VarBuilder, mode| Predictor::new(&cfg.predictor, &cfg.encoder, &cfg.rollout, mode, vb);
        Ok(Self {
            cfg: cfg.clone(),
            encoder: Encoder::new(&cfg.encoder, encoder)?,
            decoder: Decoder::new(&cfg.decoder, &cfg.encoder, decoder)?,
            chunked: chunked.map(|vb| predictor(vb, RolloutMode::Chunked)).transpose()?,
            oneshot: oneshot.map(|vb| predictor(vb, RolloutMode::Oneshot)).transpose()?,
            trajectory_prior: None,
            composer: None,
            weights_sha256: Vec::new(),
            verified: None,
        })
    }

    /// A randomly initialised model with trainable variables (tests, training from scratch).
    pub fn random(cfg: &ModelConfig, device: &Device) -> anyhow::Result<(Self, ModelVars)> {
        Self::random_seeded(cfg, 0, device)
    }

    /// A randomly initialised model with trainable variables drawn from `seed` (the same weights in
    /// every process; candle's own CPU generator cannot be seeded).
    pub fn random_seeded(cfg: &ModelConfig, seed: u64, device: &Device) -> anyhow::Result<(Self, ModelVars)> {
        cfg.validate()?;
        let vars = ModelVars {
            encoder: VarMap::new(),
            decoder: VarMap::new(),
            chunked: VarMap::new(),
            oneshot: VarMap::new(),
        };
        // One stream per component, so same-named layers of different components differ.
        let vb = |m: &VarMap, component: u64| {
            init::seeded_var_builder(m, seed.wrapping_mul(4).wrapping_add(component), device)
        };
        let model = Self::build(
            cfg,
            vb(&vars.encoder, 0),
            vb(&vars.decoder, 1),
            Some(vb(&vars.chunked, 2)),
            Some(vb(&vars.oneshot, 3)),
        )?;
        Ok((model, vars))
    }

    /// A seeded random model whose weights are plain tensors, as a loaded bundle's are: inference takes
    /// the fused kernels (the untrained fallback of the service, timings).
    pub fn random_frozen(cfg: &ModelConfig, seed: u64, device: &Device) -> anyhow::Result<Self> {
        let (_, vars) = Self::random_seeded(cfg, seed, device)?;
        let plain = |m: &VarMap| init::frozen_var_builder(m, device);
        Ok(Self::build(
            cfg,
            plain(&vars.encoder),
            plain(&vars.decoder),
            Some(plain(&vars.chunked)),
            Some(plain(&vars.oneshot)),
        )?)
    }

    /// Loads a bundle directory: config.toml, encoder, decoder, and whichever predictors exist
    /// (at least one must). `encoder_override` points at another encoder file (e.g. the SurgMotion
    /// `.pt` checkpoint).
    pub fn load(dir: &Path, encoder_override: Option<&Path>, device: &Device) -> anyhow::Result<Self> {
        Self::load_as(dir, encoder_override, device, candle_core::DType::F32)
    }

    /// `load` with the matmul weights held in `matmul_dtype`: f32 (what `load` does), or bf16, the
    /// reduced-precision inference path. There every linear layer's product runs on bf16-rounded
    /// inputs and weights; norms, softmax, the residual stream, the points and the trajectory prior
    /// stay f32 (docs/PERFORMANCE.md, "bf16"). Training always loads f32.
    pub fn load_as(
        dir: &Path,
        encoder_override: Option<&Path>,
        device: &Device,
        matmul_dtype: candle_core::DType,
    ) -> anyhow::Result<Self> {
        anyhow::ensure!(
            matches!(matmul_dtype, candle_core::DType::F32 | candle_core::DType::BF16),
            "matmul precision {matmul_dtype:?}: f32 or bf16"
        );
        let mut model = Self::load_frozen_as(dir, encoder_override, device, matmul_dtype)?;
        for mode in [RolloutMode::Chunked, RolloutMode::Oneshot] {
            model.attach_predictor(dir, mode, device, matmul_dtype)?;
        }
        if model.chunked.is_none() && model.oneshot.is_none() {
            anyhow::bail!(
                "model bundle {} has no predictor ({} or {})",
                dir.display(),
                bundle::predictor(RolloutMode::Chunked),
                bundle::predictor(RolloutMode::Oneshot)
            );
        }
        Ok(model)
    }

    /// Loads the bundle's predictor of `mode`, when its file exists, into `chunked` or `oneshot`
    /// (replacing one there), with the model's trajectory prior, and lists its file's sha256 in
    /// `weights_sha256`; whether the file was there. A model from `load_frozen` gains a frozen
    /// predictor this way (the chunked stage's one-shot teacher).
    pub(crate) fn attach_predictor(
        &mut self,
        dir: &Path,
        mode: RolloutMode,
        device: &Device,
        matmul_dtype: candle_core::DType,
    ) -> anyhow::Result<bool> {
        let p = dir.join(bundle::predictor(mode));
        if !p.exists() {
            return Ok(false);
        }
        let cfg = &self.cfg;
        let predictor = weights::load_component(
            &format!("{} predictor", mode.as_str()),
            &p,
            weights::read_tensors(&p, None)?,
            device,
            matmul_dtype,
            |vb| Predictor::new(&cfg.predictor, &cfg.encoder, &cfg.rollout, mode, vb),
        )?
        .with_prior(self.trajectory_prior.clone())
        .with_context(|| format!("in {}", p.display()))?;
        let hash = loaded_sha256(dir, &p, self.verified.as_ref())?;
        self.weights_sha256.retain(|(f, _)| *f != bundle::predictor(mode));
        self.weights_sha256.push((bundle::predictor(mode), hash));
        match mode {
            RolloutMode::Chunked => self.chunked = Some(predictor),
            RolloutMode::Oneshot => self.oneshot = Some(predictor),
        }
        Ok(true)
    }

    /// Loads the frozen parts of a bundle (config, encoder, decoder) without predictors: what the
    /// predictor stage of training and the latent cache need.
    pub fn load_frozen(dir: &Path, encoder_override: Option<&Path>, device: &Device) -> anyhow::Result<Self> {
        Self::load_frozen_as(dir, encoder_override, device, candle_core::DType::F32)
    }

    fn load_frozen_as(
        dir: &Path,
        encoder_override: Option<&Path>,
        device: &Device,
        matmul_dtype: candle_core::DType,
    ) -> anyhow::Result<Self> {
        let verified = bundle::verify_checksums(dir)?;
        if verified.is_none() {
            tracing::warn!(
                dir = %dir.display(),
                "the bundle has no {}: its files are not verified against damage",
                bundle::CHECKSUMS
            );
        }
        let cfg = bundle::read_config(dir)?;
        let enc_path: PathBuf = encoder_override
            .map(Path::to_path_buf)
            .unwrap_or_else(|| dir.join(bundle::ENCODER));
        let encoder = weights::load_component(
            "encoder",
            &enc_path,
            weights::read_encoder_tensors(&enc_path)?,
            device,
            matmul_dtype,
            |vb| Encoder::new(&cfg.encoder, vb),
        )?;
        let dec_path = dir.join(bundle::DECODER);
        let decoder = weights::load_component(
            "decoder",
            &dec_path,
            weights::read_tensors(&dec_path, None)?,
            device,
            matmul_dtype,
            |vb| Decoder::new(&cfg.decoder, &cfg.encoder, vb),
        )?;
        let mut weights_sha256 = vec![
            (file_name(&enc_path), loaded_sha256(dir, &enc_path, verified.as_ref())?),
            (file_name(&dec_path), loaded_sha256(dir, &dec_path, verified.as_ref())?),
        ];
        let trajectory_prior = match cfg.predictor.traj_prior {
            config::TrajPrior::ConstantVelocity => None,
            config::TrajPrior::Neighbour => {
                let bank = neighbours::NeighbourBaseline::of_bundle_file(dir, &cfg)?;
                let path = dir.join(bundle::TRAJECTORY_PRIOR);
                weights_sha256.push((
                    bundle::TRAJECTORY_PRIOR.to_string(),
                    loaded_sha256(dir, &path, verified.as_ref())?,
                ));
                Some(std::sync::Arc::new(bank))
            }
        };
        let composer_path = dir.join(bundle::COMPOSER);
        let composer = if composer_path.exists() {
            let c = weights::load_component(
                "composer",
                &composer_path,
                weights::read_tensors(&composer_path, None)?,
                device,
                matmul_dtype,
                |vb| {
                    composer::Composer::new(
                        &cfg.decoder.composer,
                        &cfg.decoder,
                        &cfg.encoder,
                        cfg.rollout.horizon,
                        vb,
                    )
                },
            )?;
            weights_sha256.push((
                bundle::COMPOSER.to_string(),
                loaded_sha256(dir, &composer_path, verified.as_ref())?,
            ));
            Some(c)
        } else {
            anyhow::ensure!(
                cfg.decoder.composition != FrameComposition::Composer,
                "{} says decoder.composition = \"composer\", but the bundle has no {}",
                dir.join(bundle::CONFIG).display(),
                bundle::COMPOSER
            );
            None
        };
        Ok(Self {
            cfg,
            encoder,
            decoder,
            chunked: None,
            oneshot: None,
            trajectory_prior,
            composer,
            weights_sha256,
            verified,
        })
    }

    /// sha256 of the encoder file this model was loaded from (the latent cache's key).
    pub(crate) fn encoder_sha256(&self) -> Option<&str> {
        self.weights_sha256.first().map(|(_, h)| h.as_str())
    }

    /// What the predictors' trajectory residual is added to, in words: `constant_velocity`, or
    /// `neighbour prior (k = 16, 4200 training trajectories, vertical weight 1.778)`.
    pub fn trajectory_prior_description(&self) -> String {
        match &self.trajectory_prior {
            None => "constant_velocity".to_string(),
            Some(bank) => format!(
                "neighbour prior (k = {}, {} training trajectories, vertical weight {})",
                bank.k(),
                bank.len(),
                bank.y_scale()
            ),
        }
    }

    /// The device the model runs on (its weights' device); inputs are built there.
    pub fn device(&self) -> &Device {
        self.encoder.device()
    }

    /// The dtype of the matmul weights (`load_as`): F32, or BF16 for the reduced-precision path.
    pub fn matmul_dtype(&self) -> candle_core::DType {
        self.encoder.matmul_dtype()
    }

    /// The predictor of `mode`; an error when the bundle has none.
    pub fn predictor(&self, mode: RolloutMode) -> anyhow::Result<&Predictor> {
        match mode {
            RolloutMode::Chunked => self.chunked.as_ref(),
            RolloutMode::Oneshot => self.oneshot.as_ref(),
        }
        .ok_or_else(|| anyhow::anyhow!("this model has no {} predictor", mode.as_str()))
    }

    /// Encodes the history: frames [batch, K, 3, size, size] RGB in [0, 1], points [batch, K, 2]
    /// normalised. Each step's grid depends only on frames up to that step.
    pub fn encode_history(&self, frames: &Tensor, points: &Tensor) -> candle_core::Result<LatentState> {
        let (mid, last) = self.encoder.encode_steps(frames, self.cfg.causal_rule)?;
        Ok(LatentState {
            mid,
            last,
            points: points.clone(),
        })
    }

    /// Encodes `frames` [batch, K, 3, size, size] and `points` [batch, K, 2] and rolls out `horizon`
    /// steps; with `decode`, also the frames, composed as the config says.
    pub fn forecast(
        &self,
        frames: &Tensor,
        points: &Tensor,
        mode: RolloutMode,
        horizon: usize,
        decode: bool,
    ) -> anyhow::Result<Forecast> {
        let last_frame = if decode {
            let k = frames.dim(1)?;
            Some(frames.narrow(1, k - 1, 1)?.squeeze(1)?)
        } else {
            None
        };
        self.forecast_from(
            &self.encode_history(frames, points)?,
            mode,
            horizon,
            last_frame.as_ref(),
        )
    }

    /// The one way to run the model's predictor: `horizon` future states from an encoded `history`
    /// window, with the predictor of `mode`, by the config's rollout rule ([`rollout::rollout`]).
    pub fn rollout(&self, history: &LatentState, mode: RolloutMode, horizon: usize) -> anyhow::Result<LatentState> {
        Ok(rollout::rollout(
            self.predictor(mode)?,
            &self.cfg.rollout,
            history,
            horizon,
        )?)
    }

    /// `rollout`, handing each forward's prediction to `on_predicted` as it is made
    /// (`rollout::rollout_each`).
    pub fn rollout_each(
        &self,
        history: &LatentState,
        mode: RolloutMode,
        horizon: usize,
        on_predicted: &mut dyn FnMut(&LatentState) -> candle_core::Result<()>,
    ) -> anyhow::Result<LatentState> {
        Ok(rollout::rollout_each(
            self.predictor(mode)?,
            &self.cfg.rollout,
            history,
            horizon,
            on_predicted,
        )?)
    }

    /// `forecast` from an already encoded history (e.g. `encode_history_cached`). Frames are decoded
    /// when `last_frame`, the history's latest frame [batch, 3, size, size], is given.
    pub(crate) fn forecast_from(
        &self,
        history: &LatentState,
        mode: RolloutMode,
        horizon: usize,
        last_frame: Option<&Tensor>,
    ) -> anyhow::Result<Forecast> {
        let latents = self.rollout(history, mode, horizon)?;
        let frames = match last_frame {
            Some(last) => Some(self.render(&latents, history, last, 0)?),
            None => None,
        };
        Ok(Forecast { latents, frames })
    }

    /// Decodes every step of a state into RGB [batch, steps, 3, size, size], clamped to [0, 1].
    pub fn decode(&self, state: &LatentState) -> candle_core::Result<Tensor> {
        self.decoder.decode_steps(&state.grids()?)?.clamp(0f32, 1f32)
    }

    /// The frames of a forecast `future` made from the window `history`, whose latest observed frame
    /// is `last_frame` [batch, 3, size, size]: [batch, steps, 3, size, size] in [0, 1], composed as
    /// `DecoderConfig::composition` says. `first_step` is the 0-based future step of `future`'s first
    /// step (the composer reads how far ahead a frame lies).
    pub(crate) fn render(
        &self,
        future: &LatentState,
        history: &LatentState,
        last_frame: &Tensor,
        first_step: usize,
    ) -> candle_core::Result<Tensor> {
        match self.cfg.decoder.composition {
            FrameComposition::Direct => self.decode(future),
            FrameComposition::LastFrameResidual => {
                let k = history.steps()?;
                let decoded = self.decoder.decode_steps(&future.grids()?)?;
                let anchor = self.decoder.decode_steps(&history.narrow_steps(k - 1, 1)?.grids()?)?;
                let mut change = decoded.broadcast_sub(&anchor)?;
                let band = self.cfg.decoder.composition_deadband;
                if band > 0.0 {
                    // Soft threshold: sign(d) max(|d| - band, 0).
                    let shrunk = change.abs()?.affine(1.0, -(band as f64))?.relu()?;
                    change = change.sign()?.mul(&shrunk)?;
                }
                change.broadcast_add(&last_frame.unsqueeze(1)?)?.clamp(0f32, 1f32)
            }
            FrameComposition::Composer => {
                let composer = self.composer.as_ref().ok_or_else(|| {
                    candle_core::Error::Msg(format!(
                        "decoder.composition = \"composer\" needs the bundle's {}",
                        bundle::COMPOSER
                    ))
                })?;
                let composed = self
                    .compose(composer, future, history, last_frame, first_step)?
                    .clamp(0f32, 1f32)?;
                if !self.cfg.decoder.composer.tracked_instrument {
                    return Ok(composed);
                }
                // The tracked instrument laid over the composer's frames where the forecast puts
                // its tip (`model::instrument`).
                let last_point = history.points.narrow(1, history.steps()? - 1, 1)?.squeeze(1)?;
                let tracked = instrument::track(last_frame, &last_point)?;
                let unfound = tracked.iter().filter(|t| t.is_none()).count();
                if unfound > 0 {
                    tracing::debug!(
                        unfound,
                        forecasts = tracked.len(),
                        "tracked_instrument: no instrument near the last point; those frames are the composer's"
                    );
                }
                instrument::draw(&composed, last_frame, &tracked, &future.points)
            }
        }
    }
}

impl WorldModel {
    /// The frames `composer` makes of a forecast `future` from the window `history` whose latest
    /// frame is `last_frame`: the decoder's frames composed onto it, unclamped (the composer stage's
    /// losses read them raw; `render` clamps). `first_step` as in `render`.
    pub(crate) fn compose(
        &self,
        composer: &composer::Composer,
        future: &LatentState,
        history: &LatentState,
        last_frame: &Tensor,
        first_step: usize,
    ) -> candle_core::Result<Tensor> {
        let grids = future.grids()?;
        let decoded = self.decoder.decode_steps(&grids)?;
        let last = history.narrow_steps(history.steps()? - 1, 1)?;
        let (last_grid, last_point) = (last.grids()?.squeeze(1)?, last.points.squeeze(1)?);
        composer.forward(&composer::Frames {
            future: &grids,
            last: &last_grid,
            last_frame,
            decoded: &decoded,
            future_points: &future.points,
            last_point: &last_point,
            first_step,
        })
    }
}

/// Largest absolute difference of two tensors of one shape (the unit tests' comparison).
#[cfg(test)]
pub(crate) fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    a.sub(b).unwrap().abs().unwrap().max_all().unwrap().to_scalar().unwrap()
}

fn file_name(p: &Path) -> String {
    p.file_name().unwrap_or_default().to_string_lossy().into_owned()
}

/// sha256 of a weights file being loaded: the one `SHA256SUMS` already verified when the file is the
/// bundle's own (a ViT-L is 1.2 GB: it is not hashed twice), computed otherwise.
fn loaded_sha256(
    dir: &Path,
    path: &Path,
    verified: Option<&std::collections::BTreeMap<String, String>>,
) -> anyhow::Result<String> {
    match verified
        .filter(|_| path.parent() == Some(dir))
        .and_then(|v| v.get(&file_name(path)))
    {
        Some(h) => Ok(h.clone()),
        None => sha256_file(path),
    }
}

/// sha256 of a file, as lowercase hex.
pub fn sha256_file(path: &Path) -> anyhow::Result<String> {
    use sha2::Digest;
    let mut f = std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let mut h = sha2::Sha256::new();
    std::io::copy(&mut f, &mut h)?;
    Ok(format!("{:x}", h.finalize()))
}

/// Total element count of a component, by the shapes it requests.
pub(crate) fn param_count<T>(build: impl FnOnce(VarBuilder) -> candle_core::Result<T>) -> anyhow::Result<usize> {
    Ok(weights::expected_shapes(build)?
        .iter()
        .map(|(_, s)| s.iter().product::<usize>())
        .sum())
}

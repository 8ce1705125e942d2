//! The surgical world-action model: frozen encoder, joint predictor, frozen decoder, rollout.

pub mod config;
pub mod decoder;
pub mod encoder;
pub mod init;
pub mod kernels;
pub mod layers;
pub mod predictor;
pub mod rollout;
pub mod state;
pub mod step_cache;
pub mod weights;

use std::path::{Path, PathBuf};

use anyhow::Context;
use candle_core::{Device, Tensor};
use candle_nn::{VarBuilder, VarMap};

pub use config::{ModelConfig, RolloutMode};
pub use decoder::Decoder;
pub use encoder::Encoder;
pub use predictor::Predictor;
pub use state::LatentState;

/// File names inside a model bundle directory (e.g. `weights/`).
pub mod bundle {
    pub const CONFIG: &str = "config.toml";
    pub const ENCODER: &str = "encoder.safetensors";
    pub const DECODER: &str = "decoder.safetensors";
    pub fn predictor(mode: super::RolloutMode) -> String {
        format!("predictor_{}.safetensors", mode.as_str())
    }
}

/// A forecast: latents and points for every future step, and the decoded frames when asked for.
#[derive(Debug, Clone)]
pub struct Forecast {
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

pub struct WorldModel {
    pub cfg: ModelConfig,
    pub encoder: Encoder,
    pub decoder: Decoder,
    pub chunked: Option<Predictor>,
    pub oneshot: Option<Predictor>,
    /// sha256 of each weights file the model was loaded from, by file name.
    pub weights_sha256: Vec<(String, String)>,
}

/// Trainable variables of a freshly initialised model, one map per component so each saves to its
/// own bundle file.
pub struct ModelVars {
    pub encoder: VarMap,
    pub decoder: VarMap,
    pub chunked: VarMap,
    pub oneshot: VarMap,
}

impl WorldModel {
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
            weights_sha256: Vec::new(),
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
        let mut model = Self::load_frozen(dir, encoder_override, device)?;
        for mode in [RolloutMode::Chunked, RolloutMode::Oneshot] {
            let p = dir.join(bundle::predictor(mode));
            if !p.exists() {
                continue;
            }
            let cfg = &model.cfg;
            let predictor = weights::load_component(
                &format!("{} predictor", mode.as_str()),
                &p,
                weights::read_tensors(&p, None)?,
                device,
                |vb| Predictor::new(&cfg.predictor, &cfg.encoder, &cfg.rollout, mode, vb),
            )?;
            model.weights_sha256.push((bundle::predictor(mode), sha256_file(&p)?));
            match mode {
                RolloutMode::Chunked => model.chunked = Some(predictor),
                RolloutMode::Oneshot => model.oneshot = Some(predictor),
            }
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

    /// Loads the frozen parts of a bundle (config, encoder, decoder) without predictors: what the
    /// predictor stage of training and the latent cache need.
    pub fn load_frozen(dir: &Path, encoder_override: Option<&Path>, device: &Device) -> anyhow::Result<Self> {
        let cfg_path = dir.join(bundle::CONFIG);
        let text = std::fs::read_to_string(&cfg_path)
            .with_context(|| format!("cannot read model config {}", cfg_path.display()))?;
        let cfg = ModelConfig::from_toml_str(&text).with_context(|| format!("in {}", cfg_path.display()))?;
        let enc_path: PathBuf = encoder_override
            .map(Path::to_path_buf)
            .unwrap_or_else(|| dir.join(bundle::ENCODER));
        let encoder = weights::load_component(
            "encoder",
            &enc_path,
            weights::read_encoder_tensors(&enc_path)?,
            device,
            |vb| Encoder::new(&cfg.encoder, vb),
        )?;
        let dec_path = dir.join(bundle::DECODER);
        let decoder = weights::load_component(
            "decoder",
            &dec_path,
            weights::read_tensors(&dec_path, None)?,
            device,
            |vb| Decoder::new(&cfg.decoder, &cfg.encoder, vb),
        )?;
        let file_name = |p: &Path| p.file_name().unwrap_or_default().to_string_lossy().into_owned();
        let weights_sha256 = vec![
            (file_name(&enc_path), sha256_file(&enc_path)?),
            (file_name(&dec_path), sha256_file(&dec_path)?),
        ];
        Ok(Self {
            cfg,
            encoder,
            decoder,
            chunked: None,
            oneshot: None,
            weights_sha256,
        })
    }

    /// sha256 of the encoder file this model was loaded from (the latent cache's key).
    pub fn encoder_sha256(&self) -> Option<&str> {
        self.weights_sha256.first().map(|(_, h)| h.as_str())
    }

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

    pub fn forecast(
        &self,
        frames: &Tensor,
        points: &Tensor,
        mode: RolloutMode,
        horizon: usize,
        decode: bool,
    ) -> anyhow::Result<Forecast> {
        self.forecast_from(&self.encode_history(frames, points)?, mode, horizon, decode)
    }

    /// `forecast` from an already encoded history (e.g. `encode_history_cached`).
    pub fn forecast_from(
        &self,
        history: &LatentState,
        mode: RolloutMode,
        horizon: usize,
        decode: bool,
    ) -> anyhow::Result<Forecast> {
        let latents = rollout::rollout(self.predictor(mode)?, &self.cfg.rollout, history, horizon)?;
        let frames = if decode { Some(self.decode(&latents)?) } else { None };
        Ok(Forecast { latents, frames })
    }

    /// Decodes every step of a state into RGB [batch, steps, 3, size, size], clamped to [0, 1].
    pub fn decode(&self, state: &LatentState) -> candle_core::Result<Tensor> {
        self.decoder.decode_steps(&state.grids()?)?.clamp(0f32, 1f32)
    }
}

pub fn sha256_file(path: &Path) -> anyhow::Result<String> {
    use sha2::Digest;
    let mut f = std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let mut h = sha2::Sha256::new();
    std::io::copy(&mut f, &mut h)?;
    Ok(format!("{:x}", h.finalize()))
}

/// Total element count of a component, by the shapes it requests.
pub fn param_count<T>(build: impl FnOnce(VarBuilder) -> candle_core::Result<T>) -> anyhow::Result<usize> {
    Ok(weights::expected_shapes(build)?
        .iter()
        .map(|(_, s)| s.iter().product::<usize>())
        .sum())
}

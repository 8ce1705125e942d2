//! Reading weights: safetensors or PyTorch checkpoints, key canonicalisation, and shape checks that
//! list every problem at once.
//!
//! The one documented key map (Hugging Face `transformers` V-JEPA 2 layout -> original layout):
//!
//! | Hugging Face                                          | original (what the modules use)   |
//! |-------------------------------------------------------|-----------------------------------|
//! | `encoder.embeddings.patch_embeddings.proj.*`          | `patch_embed.proj.*`              |
//! | `encoder.layer.{i}.norm1.*` / `norm2.*`               | `blocks.{i}.norm1.*` / `norm2.*`  |
//! | `encoder.layer.{i}.attention.{query,key,value}.*`     | `blocks.{i}.attn.qkv.*` (q;k;v)   |
//! | `encoder.layer.{i}.attention.proj.*`                  | `blocks.{i}.attn.proj.*`          |
//! | `encoder.layer.{i}.mlp.fc1.*` / `fc2.*`               | `blocks.{i}.mlp.fc1.*` / `fc2.*`  |
//! | `encoder.layernorm.*`                                 | `norm.*`                          |
//!
//! Prefixes `module.`, `backbone.` and `vjepa2.` are stripped first. `pos_embed` is known and unused
//! (V-JEPA 2 uses RoPE), and `predictor.*` belongs to V-JEPA 2's own predictor: both are skipped with a
//! log line.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::Mutex;

use anyhow::{bail, Context};
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder};

/// Reads every tensor of a safetensors file or a PyTorch (zip) checkpoint.
///
/// For a PyTorch checkpoint whose top level is a dict of state dicts (as SurgMotion's, with the
/// encoder under `encoder`), `pth_key` selects one; without it, or if the key is absent, the top
/// level is read as the state dict.
pub(crate) fn read_tensors(path: &Path, pth_key: Option<&str>) -> anyhow::Result<HashMap<String, Tensor>> {
    let mut magic = [0u8; 4];
    {
        use std::io::Read;
        let mut f =
            std::fs::File::open(path).with_context(|| format!("cannot open weights file {}", path.display()))?;
        f.read_exact(&mut magic)
            .with_context(|| format!("weights file {} is too short", path.display()))?;
    }
    if &magic == b"PK\x03\x04" {
        let read = |key: Option<&str>| candle_core::pickle::read_all_with_key(path, key);
        let tensors = match pth_key {
            Some(key) => match read(Some(key)) {
                Ok(t) if !t.is_empty() => t,
                _ => read(None)?,
            },
            None => read(None)?,
        };
        if tensors.is_empty() {
            bail!(
                "PyTorch checkpoint {} holds no tensors (key {:?})",
                path.display(),
                pth_key
            );
        }
        Ok(tensors.into_iter().collect())
    } else {
        candle_core::safetensors::load(path, &Device::Cpu).with_context(|| {
            format!(
                "{} is neither a readable safetensors file nor a PyTorch zip checkpoint",
                path.display()
            )
        })
    }
}

/// What to do with one checkpoint key of an encoder.
enum EncoderKey {
    Use(String),
    /// q, k or v of the split Hugging Face attention: (block, slot 0/1/2, "weight" | "bias").
    SplitQkv(usize, usize, String),
    KnownUnused,
    Unknown,
}

fn classify_encoder_key(raw: &str) -> EncoderKey {
    let mut k = raw;
    loop {
        let before = k;
        for prefix in ["module.", "backbone.", "vjepa2."] {
            k = k.strip_prefix(prefix).unwrap_or(k);
        }
        if k == before {
            break;
        }
    }
    if k == "pos_embed" || k.starts_with("predictor.") || k.starts_with("mask_token") {
        return EncoderKey::KnownUnused;
    }
    if let Some(rest) = k.strip_prefix("encoder.") {
        if let Some(rest) = rest.strip_prefix("embeddings.patch_embeddings.") {
            return EncoderKey::Use(format!("patch_embed.{rest}"));
        }
        if let Some(rest) = rest.strip_prefix("layernorm.") {
            return EncoderKey::Use(format!("norm.{rest}"));
        }
        if let Some(rest) = rest.strip_prefix("layer.") {
            let Some((idx, tail)) = rest.split_once('.') else {
                return EncoderKey::Unknown;
            };
            let Ok(i) = idx.parse::<usize>() else {
                return EncoderKey::Unknown;
            };
            if let Some(t) = tail.strip_prefix("attention.") {
                for (slot, name) in ["query.", "key.", "value."].into_iter().enumerate() {
                    if let Some(param) = t.strip_prefix(name) {
                        return EncoderKey::SplitQkv(i, slot, param.to_string());
                    }
                }
                if let Some(param) = t.strip_prefix("proj.") {
                    return EncoderKey::Use(format!("blocks.{i}.attn.proj.{param}"));
                }
                return EncoderKey::Unknown;
            }
            return EncoderKey::Use(format!("blocks.{i}.{tail}"));
        }
        return EncoderKey::Unknown;
    }
    if k.starts_with("patch_embed.") || k.starts_with("blocks.") || k.starts_with("norm.") {
        return EncoderKey::Use(k.to_string());
    }
    EncoderKey::Unknown
}

/// Tensors by the original key layout, the keys skipped as known-unused, and the unknown keys.
pub(crate) type CanonicalEncoder = (HashMap<String, Tensor>, Vec<String>, Vec<String>);

/// Maps an encoder checkpoint in either layout onto the original key layout. Returns the tensors
/// and the keys that were skipped as known-unused or unknown.
pub(crate) fn canonicalize_encoder(tensors: HashMap<String, Tensor>) -> anyhow::Result<CanonicalEncoder> {
    let mut out = HashMap::new();
    let mut split: BTreeMap<(usize, String), [Option<Tensor>; 3]> = BTreeMap::new();
    let (mut unused, mut unknown) = (Vec::new(), Vec::new());
    for (name, t) in tensors {
        match classify_encoder_key(&name) {
            EncoderKey::Use(k) => {
                out.insert(k, t);
            }
            EncoderKey::SplitQkv(i, slot, param) => {
                split.entry((i, param)).or_default()[slot] = Some(t);
            }
            EncoderKey::KnownUnused => unused.push(name),
            EncoderKey::Unknown => unknown.push(name),
        }
    }
    for ((i, param), parts) in split {
        let key = format!("blocks.{i}.attn.qkv.{param}");
        match parts {
            [Some(q), Some(k), Some(v)] => {
                out.insert(key, Tensor::cat(&[&q, &k, &v], 0)?);
            }
            _ => bail!("checkpoint has only part of query/key/value for {key}"),
        }
    }
    unused.sort();
    unknown.sort();
    Ok((out, unused, unknown))
}

/// A VarBuilder backend that records which tensors a module asks for, at no memory cost.
#[derive(Default)]
struct ShapeProbe {
    seen: Mutex<Vec<(String, Vec<usize>)>>,
}

impl SimpleBackend for ShapeProbe {
    fn get(&self, s: Shape, name: &str, _h: Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.seen.lock().unwrap().push((name.to_string(), s.dims().to_vec()));
        Tensor::zeros((), dtype, dev)?.broadcast_as(s)
    }
    fn get_unchecked(&self, name: &str, _dtype: DType, _dev: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("shape probe cannot serve unshaped tensor {name}")
    }
    fn contains_tensor(&self, _name: &str) -> bool {
        true
    }
}

/// The (name, shape) of every tensor that `build` requests, in request order.
pub(crate) fn expected_shapes<T>(
    build: impl FnOnce(VarBuilder) -> candle_core::Result<T>,
) -> anyhow::Result<Vec<(String, Vec<usize>)>> {
    let probe = std::sync::Arc::new(ShapeProbe::default());
    struct Shared(std::sync::Arc<ShapeProbe>);
    impl SimpleBackend for Shared {
        fn get(&self, s: Shape, name: &str, h: Init, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
            self.0.get(s, name, h, dtype, dev)
        }
        fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
            self.0.get_unchecked(name, dtype, dev)
        }
        fn contains_tensor(&self, name: &str) -> bool {
            self.0.contains_tensor(name)
        }
    }
    let backend: Box<dyn SimpleBackend> = Box::new(Shared(probe.clone()));
    let vb = VarBuilder::from_backend(backend, DType::F32, Device::Cpu);
    build(vb)?;
    let seen = probe.seen.lock().unwrap().clone();
    Ok(seen)
}

/// Fails, listing every missing and every mis-shaped key, unless `tensors` holds all of `expected`.
pub(crate) fn check_tensors(
    component: &str,
    source: &Path,
    expected: &[(String, Vec<usize>)],
    tensors: &HashMap<String, Tensor>,
) -> anyhow::Result<()> {
    let mut missing = Vec::new();
    let mut misshaped = Vec::new();
    for (name, shape) in expected {
        match tensors.get(name) {
            None => missing.push(name.clone()),
            Some(t) if t.dims() != shape.as_slice() => {
                misshaped.push(format!("{name}: file has {:?}, config expects {:?}", t.dims(), shape))
            }
            Some(_) => {}
        }
    }
    if missing.is_empty() && misshaped.is_empty() {
        return Ok(());
    }
    let mut msg = format!(
        "{component} weights in {} do not match the model config",
        source.display()
    );
    if !missing.is_empty() {
        msg.push_str(&format!("\n  missing keys ({}): {}", missing.len(), missing.join(", ")));
    }
    if !misshaped.is_empty() {
        msg.push_str(&format!(
            "\n  mis-shaped keys ({}):\n    {}",
            misshaped.len(),
            misshaped.join("\n    ")
        ));
    }
    bail!(msg)
}

/// Loads a component's tensors from `path`, checks them against what `build` requests, and builds it
/// from plain (frozen) tensors, its matmul weights in `matmul_dtype` (f32, or bf16 for reduced
/// precision inference; everything else stays f32). Keys that the module does not use are logged.
pub fn load_component<T>(
    component: &str,
    path: &Path,
    tensors: HashMap<String, Tensor>,
    device: &Device,
    matmul_dtype: DType,
    build: impl Fn(VarBuilder) -> candle_core::Result<T>,
) -> anyhow::Result<T> {
    let expected = expected_shapes(&build)?;
    check_tensors(component, path, &expected, &tensors)?;
    for (name, _) in &expected {
        if let Some((at, value)) = first_non_finite(&tensors[name.as_str()])? {
            bail!(
                "{component} weights {}: tensor {name} holds a non-finite value ({value} at element {at}); \
                 the file is damaged or the run that wrote it diverged",
                path.display(),
            );
        }
    }
    let wanted: std::collections::HashSet<&str> = expected.iter().map(|(n, _)| n.as_str()).collect();
    let mut extra: Vec<&String> = tensors.keys().filter(|k| !wanted.contains(k.as_str())).collect();
    if !extra.is_empty() {
        extra.sort();
        tracing::warn!(component, file = %path.display(), "ignoring {} keys the model does not use: {:?}", extra.len(), extra);
    }
    let vb = VarBuilder::from_tensors(tensors, matmul_dtype, device);
    build(vb).with_context(|| format!("building {component} from {}", path.display()))
}

/// The first element of `t` that is NaN or infinite, as (flat index, value). Loading, training and
/// the service all refuse to go on with such a tensor.
pub(crate) fn first_non_finite(t: &Tensor) -> candle_core::Result<Option<(usize, f32)>> {
    let values = t.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()?;
    Ok(values.iter().position(|v| !v.is_finite()).map(|i| (i, values[i])))
}

/// Reads an encoder checkpoint in any supported layout and returns tensors in the original layout.
pub fn read_encoder_tensors(path: &Path) -> anyhow::Result<HashMap<String, Tensor>> {
    let raw = read_tensors(path, Some("encoder"))?;
    let (tensors, unused, unknown) = canonicalize_encoder(raw)?;
    if !unused.is_empty() {
        tracing::info!(file = %path.display(), "skipping known unused encoder keys: {:?}", unused);
    }
    if !unknown.is_empty() {
        tracing::warn!(file = %path.display(), "ignoring {} unrecognised encoder keys: {:?}", unknown.len(), unknown);
    }
    Ok(tensors)
}

/// What `convert_bundle` changes besides the dtype.
#[derive(Debug, Clone, Copy)]
pub struct ConvertOptions<'a> {
    /// The dtype of every weights file written (the prior's bank stays f32).
    pub dtype: DType,
    /// Rewrite the trajectory heads from `scaled` to `history` point features.
    pub widen_traj_head: bool,
    /// Give the bundle this bank as its `neighbour` trajectory prior.
    pub prior: Option<&'a super::neighbours::NeighbourBaseline>,
    /// Replace the bank of a bundle that already has the `neighbour` prior with this one (the old
    /// bank grown with more training clips, `NeighbourBaseline::extended`), every weight and the
    /// config as they are: unlike `prior`, the trajectory heads keep their training.
    pub replace_bank: Option<&'a super::neighbours::NeighbourBaseline>,
    /// Give the visual heads the tip features, starting at zero.
    pub tip_action: bool,
    /// Tell the predictors which chunk of a rollout a forward is (`predictor.depth_embedding`),
    /// starting at zero.
    pub depth_embedding: bool,
    /// Let a chunked rollout's later forwards read the first forward's context
    /// (`predictor.observed_context`), through a layer starting at zero.
    pub observed_context: bool,
}

impl Default for ConvertOptions<'_> {
    /// An f32 copy that changes nothing else.
    fn default() -> Self {
        Self {
            dtype: DType::F32,
            widen_traj_head: false,
            prior: None,
            replace_bank: None,
            tip_action: false,
            depth_embedding: false,
            observed_context: false,
        }
    }
}

/// Copies a model bundle with every weights file cast to `dtype` (e.g. F16 to halve the shipped size;
/// loading casts back to F32); the trajectory prior's bank stays f32. With `widen_traj_head`, the
/// predictors' trajectory heads are rewritten from `scaled` to `history` point features as the same
/// function (`widen_traj_head_to_history`), and the config says so. With `prior`, the bundle gets
/// that bank as its `neighbour` trajectory prior (`predictor.traj_prior`, `traj_prior_k` = the
/// bank's k) and the trajectory heads' output layers are set to zero, since their residual was
/// learned on another prior: the converted model forecasts the prior itself until it is trained.
/// With `tip_action`, the predictors' visual heads get the tip features
/// (`predictor.visual_head_action = "tip"`) through a layer of zeros, so the forecast is unchanged
/// until the predictor is trained. With `depth_embedding`, the predictors get a depth embedding of
/// zeros (`predictor.depth_embedding`), the same forecast until trained. With `observed_context`, the
/// chunked predictor gets its observed-context layer as zeros (`predictor.observed_context`), the
/// same forecast until trained. Returns the files written.
pub fn convert_bundle(src: &Path, dst: &Path, opts: &ConvertOptions) -> anyhow::Result<Vec<std::path::PathBuf>> {
    let ConvertOptions {
        dtype,
        widen_traj_head,
        prior,
        replace_bank,
        tip_action,
        depth_embedding,
        observed_context,
    } = *opts;
    // A damaged source must not be converted into a bundle whose fresh list vouches for it.
    super::bundle::verify_checksums(src).with_context(|| format!("refusing to convert {}", src.display()))?;
    if let Some(bank) = replace_bank {
        anyhow::ensure!(
            prior.is_none(),
            "a new neighbour prior and a replaced bank exclude each other"
        );
        let c = super::bundle::read_config(src)?;
        anyhow::ensure!(
            c.predictor.traj_prior == super::config::TrajPrior::Neighbour,
            "{} has no neighbour prior whose bank could be replaced (give it one with a new prior instead)",
            src.display()
        );
        anyhow::ensure!(
            bank.steps() >= c.rollout.horizon && bank.k() == c.predictor.traj_prior_k,
            "the replacing bank ({} steps, k {}) does not fit {} (horizon {}, traj_prior_k {})",
            bank.steps(),
            bank.k(),
            src.display(),
            c.rollout.horizon,
            c.predictor.traj_prior_k
        );
    }
    let new_bank = prior.or(replace_bank);
    let cfg = if widen_traj_head || prior.is_some() || tip_action || depth_embedding || observed_context {
        let mut c = super::bundle::read_config(src)?;
        if widen_traj_head && c.predictor.traj_head_features != super::config::PointFeatures::Scaled {
            bail!(
                "{}'s config reads {:?} point features; only a `scaled` head can be widened to `history`",
                src.display(),
                c.predictor.traj_head_features
            );
        }
        if widen_traj_head {
            c.predictor.traj_head_features = super::config::PointFeatures::History;
        }
        if let Some(bank) = prior {
            anyhow::ensure!(
                bank.steps() >= c.rollout.horizon,
                "the trajectory prior's bank holds {}-step futures; the rollout's horizon is {}",
                bank.steps(),
                c.rollout.horizon
            );
            c.predictor.traj_prior = super::config::TrajPrior::Neighbour;
            c.predictor.traj_prior_k = bank.k();
        }
        if tip_action {
            anyhow::ensure!(
                c.predictor.visual_head_action == super::config::VisualAction::None,
                "{}'s visual head already reads the tip",
                src.display()
            );
            c.predictor.visual_head_action = super::config::VisualAction::Tip;
        }
        if depth_embedding {
            anyhow::ensure!(
                !c.predictor.depth_embedding,
                "{}'s predictors already have a depth embedding",
                src.display()
            );
            c.predictor.depth_embedding = true;
        }
        if observed_context {
            anyhow::ensure!(
                !c.predictor.observed_context,
                "{}'s chunked predictor already reads the observed context",
                src.display()
            );
            c.predictor.observed_context = true;
        }
        Some(c)
    } else {
        None
    };
    // Which predictor (if any) a weights file of the bundle holds.
    let predictor_mode = |name: &str| {
        [super::RolloutMode::Chunked, super::RolloutMode::Oneshot]
            .into_iter()
            .find(|m| super::bundle::predictor(*m) == name)
    };
    std::fs::create_dir_all(dst).with_context(|| format!("cannot create {}", dst.display()))?;
    let mut written = Vec::new();
    let mut names: Vec<_> = std::fs::read_dir(src)
        .with_context(|| format!("cannot read {}", src.display()))?
        .filter_map(|e| e.ok().map(|e| e.file_name().to_string_lossy().into_owned()))
        .collect();
    names.sort();
    for name in names {
        let (from, to) = (src.join(&name), dst.join(&name));
        if name == super::bundle::TRAJECTORY_PRIOR {
            if new_bank.is_none() {
                std::fs::copy(&from, &to)?;
                written.push(to);
            }
            continue;
        }
        if name.ends_with(".safetensors") {
            let mut tensors = candle_core::safetensors::load(&from, &Device::Cpu)?;
            let mode = predictor_mode(&name);
            if prior.is_some() && mode.is_some() {
                for key in super::predictor::TRAJ_HEAD_OUTPUT {
                    let t = tensors
                        .get(key)
                        .with_context(|| format!("{} has no {key}", from.display()))?;
                    let zero = t.zeros_like()?;
                    tensors.insert(key.to_string(), zero);
                }
            }
            if let (Some(c), true) = (cfg.as_ref().filter(|_| widen_traj_head), mode.is_some()) {
                let key = super::predictor::TRAJ_HEAD_FIRST_WEIGHT;
                let w = tensors
                    .get(key)
                    .with_context(|| format!("{} has no {key}", from.display()))?;
                let wide = super::predictor::widen_traj_head_to_history(w, c.predictor.hidden_size, c.rollout.history)
                    .with_context(|| format!("in {}", from.display()))?;
                tensors.insert(key.to_string(), wide);
            }
            if let (Some(c), true) = (cfg.as_ref().filter(|_| tip_action), mode.is_some()) {
                // Zero: the tip features change nothing until the predictor is trained with them.
                let d = c.predictor.hidden_size;
                let [weight, bias] = super::predictor::VISUAL_ACTION;
                let zeros = |shape: &[usize]| Tensor::zeros(shape, DType::F32, &Device::Cpu);
                tensors.insert(weight.to_string(), zeros(&[d, super::predictor::TIP_FEATURES])?);
                tensors.insert(bias.to_string(), zeros(&[d])?);
            }
            if let (Some(c), Some(mode)) = (cfg.as_ref().filter(|_| depth_embedding), mode) {
                // Zero: every chunk runs the function it ran before until the predictor is trained.
                let chunks = c.rollout.horizon.div_ceil(mode.steps_per_forward(&c.rollout));
                tensors.insert(
                    super::predictor::DEPTH_EMBED.to_string(),
                    Tensor::zeros(&[chunks, c.predictor.hidden_size], DType::F32, &Device::Cpu)?,
                );
            }
            if let (Some(c), Some(super::RolloutMode::Chunked)) = (cfg.as_ref().filter(|_| observed_context), mode) {
                // Zero: every later chunk runs the function it ran before until the predictor is trained.
                let d = c.predictor.hidden_size;
                tensors.insert(
                    format!("{}.weight", super::predictor::OBSERVED_CONTEXT),
                    Tensor::zeros(&[d, d], DType::F32, &Device::Cpu)?,
                );
            }
            let cast: HashMap<String, Tensor> = tensors
                .into_iter()
                .map(|(k, t)| Ok((k, t.to_dtype(dtype)?)))
                .collect::<candle_core::Result<_>>()?;
            candle_core::safetensors::save(&cast, &to)?;
        } else if name == super::bundle::CONFIG {
            match &cfg {
                Some(c) => {
                    std::fs::write(&to, c.to_toml_string()?)
                        .with_context(|| format!("cannot write {}", to.display()))?;
                }
                None => {
                    std::fs::copy(&from, &to)?;
                }
            }
        } else {
            continue;
        }
        written.push(to);
    }
    if let Some(bank) = new_bank {
        let to = dst.join(super::bundle::TRAJECTORY_PRIOR);
        candle_core::safetensors::save(&bank.to_tensors()?, &to)?;
        written.push(to);
    }
    written.push(super::bundle::write_checksums(dst)?);
    Ok(written)
}

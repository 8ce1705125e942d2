//! Training checkpoints: weights, optimiser moments, epoch, RNG state and the best metric, in one
//! safetensors file written atomically (temporary file, fsync, rename), so a kill at any moment
//! leaves the previous checkpoint whole. Loading validates everything before touching the model.

use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

use anyhow::{bail, Context};
use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use super::adamw::AdamW;

const FORMAT: &str = "surgwam-checkpoint-v1";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    /// Epochs completed.
    pub epoch: usize,
    /// State of the training RNG after `epoch` epochs.
    pub rng_state: u64,
    /// Best validation score so far (lower is better) and its epoch.
    pub best_score: Option<f64>,
    pub best_epoch: Option<usize>,
    /// Epochs since the best score improved.
    pub bad_epochs: usize,
    /// The training config the run was started with, as TOML.
    pub config_toml: String,
}

pub struct Checkpoint {
    pub state: TrainState,
    params: HashMap<String, Tensor>,
    adam_m: HashMap<String, Tensor>,
    adam_v: HashMap<String, Tensor>,
    adam_step: u64,
}

#[derive(Serialize, Deserialize)]
struct Meta {
    format: String,
    adam_step: u64,
    state: TrainState,
}

/// Writes `bytes` to `path` atomically.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let tmp = dir.join(format!(
        ".{}.tmp",
        path.file_name().unwrap_or_default().to_string_lossy()
    ));
    {
        let mut f = std::fs::File::create(&tmp).with_context(|| format!("cannot write {}", tmp.display()))?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path).with_context(|| format!("cannot move {} to {}", tmp.display(), path.display()))?;
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

pub fn save(path: &Path, vars: &VarMap, opt: &AdamW, state: &TrainState) -> anyhow::Result<()> {
    let (m, v, adam_step) = opt.state();
    let mut tensors: Vec<(String, Tensor)> = Vec::new();
    for (name, var) in vars.data().lock().unwrap().iter() {
        tensors.push((format!("param/{name}"), var.as_tensor().clone()));
    }
    tensors.extend(m.into_iter().map(|(k, t)| (format!("adam_m/{k}"), t)));
    tensors.extend(v.into_iter().map(|(k, t)| (format!("adam_v/{k}"), t)));
    tensors.sort_by(|a, b| a.0.cmp(&b.0));
    let meta = Meta {
        format: FORMAT.into(),
        adam_step,
        state: state.clone(),
    };
    let info = HashMap::from([("surgwam".to_string(), serde_json::to_string(&meta)?)]);
    let bytes = safetensors::serialize(tensors.iter().map(|(k, t)| (k.as_str(), t)), Some(info))?;
    write_atomic(path, &bytes)
}

pub fn load(path: &Path) -> anyhow::Result<Checkpoint> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read checkpoint {}", path.display()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes).with_context(|| {
        format!(
            "checkpoint {} is corrupt or truncated (not a readable safetensors file)",
            path.display()
        )
    })?;
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes)?;
    let meta_text = header
        .metadata()
        .as_ref()
        .and_then(|m| m.get("surgwam"))
        .with_context(|| format!("{} is a safetensors file but not a surgwam checkpoint", path.display()))?;
    let meta: Meta = serde_json::from_str(meta_text)
        .with_context(|| format!("checkpoint {} has unreadable metadata", path.display()))?;
    if meta.format != FORMAT {
        bail!(
            "checkpoint {} has format {}, expected {FORMAT}",
            path.display(),
            meta.format
        );
    }
    let (mut params, mut adam_m, mut adam_v) = (HashMap::new(), HashMap::new(), HashMap::new());
    for (name, view) in st.tensors() {
        let t = candle_core::safetensors::Load::load(&view, &Device::Cpu)
            .with_context(|| format!("checkpoint {}: tensor {name} is unreadable", path.display()))?;
        let map = if let Some(n) = name.strip_prefix("param/") {
            params.insert(n.to_string(), t);
            continue;
        } else if let Some(n) = name.strip_prefix("adam_m/") {
            (&mut adam_m, n)
        } else if let Some(n) = name.strip_prefix("adam_v/") {
            (&mut adam_v, n)
        } else {
            bail!("checkpoint {}: unexpected tensor {name}", path.display())
        };
        map.0.insert(map.1.to_string(), t);
    }
    Ok(Checkpoint {
        state: meta.state,
        params,
        adam_m,
        adam_v,
        adam_step: meta.adam_step,
    })
}

impl Checkpoint {
    /// Puts the weights and optimiser state in place, after checking that all of them are there with
    /// the right shapes (nothing is changed when a check fails).
    pub fn restore(&self, vars: &VarMap, opt: &mut AdamW) -> anyhow::Result<()> {
        let data = vars.data().lock().unwrap();
        let mut problems = Vec::new();
        for (name, var) in data.iter() {
            for (kind, map) in [
                ("weights", &self.params),
                ("first moment", &self.adam_m),
                ("second moment", &self.adam_v),
            ] {
                match map.get(name) {
                    None => problems.push(format!("{kind} of {name} missing")),
                    Some(t) if t.dims() != var.dims() => {
                        problems.push(format!("{kind} of {name}: {:?} vs model {:?}", t.dims(), var.dims()))
                    }
                    Some(_) => {}
                }
            }
        }
        if let Some(extra) = self.params.keys().find(|k| !data.contains_key(*k)) {
            problems.push(format!("checkpoint has {extra}, which the model lacks"));
        }
        if !problems.is_empty() {
            bail!("checkpoint does not fit this model:\n  {}", problems.join("\n  "));
        }
        for (name, var) in data.iter() {
            var.set(&self.params[name])?;
        }
        drop(data);
        opt.set_state(&self.adam_m, &self.adam_v, self.adam_step)
    }

    pub fn params(&self) -> &HashMap<String, Tensor> {
        &self.params
    }
}

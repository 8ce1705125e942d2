//! LPIPS v0.1 (Zhang et al. 2018) with the AlexNet trunk, inference only, in candle.
//!
//! Matches the `lpips` package's `LPIPS(net='alex', version='0.1', lpips=True, spatial=False)`:
//! inputs in [0, 1] are mapped to [-1, 1] (`2x - 1`), shifted and scaled per channel
//! (shift [-0.030, -0.088, -0.188], scale [0.458, 0.448, 0.450]), passed through torchvision AlexNet
//! `features[0..12]`, tapped after relu1..relu5 (features.1, .4, .7, .9, .11); each tap is unit-normalised
//! over channels (`f / (sqrt(sum f^2) + 1e-10)`), the squared difference is weighted by the layer's 1x1
//! linear layer (no bias), averaged over space, and the five layers are summed.
//!
//! The weights come from a safetensors file (key layout in docs/METRICS.md, made by
//! tools/make_metric_fixtures.py from torchvision's AlexNet and lpips' `alex.pth`). Without one,
//! [`LpipsStatus::Unavailable`] says so: the metric is never reported as zero.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context, Result};
use candle_core::{DType, Device, Tensor, D};

/// Where the eval looks for LPIPS weights when none are named (relative to the working directory).
pub const DEFAULT_WEIGHTS: &str = "weights/lpips_alex.safetensors";

/// ScalingLayer constants of the lpips package (applied to inputs in [-1, 1]).
pub(crate) const SHIFT: [f32; 3] = [-0.030, -0.088, -0.188];
pub(crate) const SCALE: [f32; 3] = [0.458, 0.448, 0.450];
/// `normalize_tensor` epsilon of the lpips package.
pub(crate) const NORM_EPS: f64 = 1e-10;

/// (torchvision `features` index, [out, in, k, k], stride, padding) of the five AlexNet convolutions.
pub(crate) const ALEX_CONVS: [(usize, [usize; 4], usize, usize); 5] = [
    (0, [64, 3, 11, 11], 4, 2),
    (3, [192, 64, 5, 5], 1, 2),
    (6, [384, 192, 3, 3], 1, 1),
    (8, [256, 384, 3, 3], 1, 1),
    (10, [256, 256, 3, 3], 1, 1),
];

/// Every key an LPIPS weights file must hold, with its shape.
pub fn required_keys() -> Vec<(String, Vec<usize>)> {
    let mut keys = Vec::new();
    for (i, shape, _, _) in ALEX_CONVS {
        keys.push((format!("features.{i}.weight"), shape.to_vec()));
        keys.push((format!("features.{i}.bias"), vec![shape[0]]));
    }
    for (k, (_, shape, _, _)) in ALEX_CONVS.iter().enumerate() {
        keys.push((format!("lin{k}.model.1.weight"), vec![1, shape[0], 1, 1]));
    }
    keys
}

/// The key [`required_keys`] names for a key of the layouts that exist in the wild:
/// - torchvision AlexNet (`features.N.*`, also `alexnet-owt-*.pth`; `classifier.*` is ignored);
/// - the lpips package's own `LPIPS(net='alex').state_dict()`: `net.sliceK.N.*` for the trunk, whose
///   slices keep torchvision's layer index N, and `linK.model.1.weight`;
/// - any of these under a `module.` prefix (a model saved from `DataParallel`).
pub fn canonical_key(key: &str) -> String {
    let key = key.strip_prefix("module.").unwrap_or(key);
    if let Some(rest) = key.strip_prefix("net.slice") {
        // "3.7.weight" -> "features.7.weight"
        if let Some((slice, layer)) = rest.split_once('.') {
            if slice.chars().all(|c| c.is_ascii_digit()) && !slice.is_empty() {
                return format!("features.{layer}");
            }
        }
    }
    key.to_string()
}

/// Every tensor of a safetensors or PyTorch pickle file, by its key in the file.
fn read_weights(path: &Path) -> Result<Vec<(String, Tensor)>> {
    ensure!(path.is_file(), "LPIPS weights file {} does not exist", path.display());
    let pickled = path
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "pth" | "pt" | "bin"));
    if pickled {
        candle_core::pickle::read_all(path)
            .with_context(|| format!("reading LPIPS weights {} (a PyTorch pickle)", path.display()))
    } else {
        Ok(candle_core::safetensors::load(path, &Device::Cpu)
            .with_context(|| format!("reading LPIPS weights {}", path.display()))?
            .into_iter()
            .collect())
    }
}

#[derive(Debug, Clone)]
struct Conv {
    weight: Tensor,
    bias: Tensor,
    stride: usize,
    padding: usize,
}

/// A loaded LPIPS (AlexNet, v0.1) network.
#[derive(Debug, Clone)]
pub struct Lpips {
    convs: Vec<Conv>,
    /// lin weights reshaped to [1, C, 1, 1]
    lins: Vec<Tensor>,
    shift: Tensor,
    scale: Tensor,
    device: Device,
}

impl Lpips {
    /// Loads a weights file (see [`required_keys`]); any float dtype, converted to f32. Errors name the
    /// missing or misshapen keys. Safetensors, or a PyTorch `.pth` / `.pt` file as `torch.save` writes it;
    /// the key layouts of [`canonical_key`] load as they are.
    pub fn load(path: &Path, device: &Device) -> Result<Self> {
        Self::load_files(&[path], device)
    }

    /// Loads the network from several files together, e.g. torchvision's `alexnet-owt-*.pth` for the
    /// trunk and lpips' `alex.pth` for the linear layers. A key that two files both hold is an error.
    pub fn load_files(paths: &[&Path], device: &Device) -> Result<Self> {
        let mut tensors = HashMap::new();
        let mut from: HashMap<String, &Path> = HashMap::new();
        for &path in paths {
            for (key, t) in read_weights(path)? {
                let key = canonical_key(&key);
                if let Some(first) = from.insert(key.clone(), path) {
                    bail!(
                        "LPIPS weights: {key} is in both {} and {}",
                        first.display(),
                        path.display()
                    );
                }
                tensors.insert(key, t);
            }
        }
        let shown = paths
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(" + ");
        Self::from_tensors(&tensors, device).with_context(|| format!("LPIPS weights {shown}"))
    }

    pub(crate) fn from_tensors(tensors: &HashMap<String, Tensor>, device: &Device) -> Result<Self> {
        let missing: Vec<String> = required_keys()
            .iter()
            .filter(|(k, _)| !tensors.contains_key(k))
            .map(|(k, _)| k.clone())
            .collect();
        if !missing.is_empty() {
            bail!(
                "missing key(s) {} (expected torchvision AlexNet `features.*` and lpips `lin*.model.1.weight`; \
                 see docs/METRICS.md)",
                missing.join(", ")
            );
        }
        let get = |key: &str, shape: &[usize]| -> Result<Tensor> {
            let t = &tensors[key];
            ensure!(
                t.dims() == shape,
                "{key} has shape {:?}, expected {:?}",
                t.dims(),
                shape
            );
            Ok(t.to_dtype(DType::F32)?.to_device(device)?)
        };
        let mut convs = Vec::new();
        let mut lins = Vec::new();
        for (k, (i, shape, stride, padding)) in ALEX_CONVS.into_iter().enumerate() {
            convs.push(Conv {
                weight: get(&format!("features.{i}.weight"), &shape)?,
                bias: get(&format!("features.{i}.bias"), &[shape[0]])?.reshape((1, shape[0], 1, 1))?,
                stride,
                padding,
            });
            lins.push(get(&format!("lin{k}.model.1.weight"), &[1, shape[0], 1, 1])?);
        }
        Ok(Self {
            convs,
            lins,
            shift: Tensor::new(&SHIFT, device)?.reshape((1, 3, 1, 1))?,
            scale: Tensor::new(&SCALE, device)?.reshape((1, 3, 1, 1))?,
            device: device.clone(),
        })
    }

    fn conv_relu(&self, x: &Tensor, i: usize) -> Result<Tensor> {
        let c = &self.convs[i];
        Ok(x.conv2d(&c.weight, c.padding, c.stride, 1, 1)?
            .broadcast_add(&c.bias)?
            .relu()?)
    }

    /// relu1..relu5 of AlexNet for a [B, 3, H, W] batch already in LPIPS input space.
    fn taps(&self, x: &Tensor) -> Result<Vec<Tensor>> {
        let r1 = self.conv_relu(x, 0)?;
        let r2 = self.conv_relu(&r1.max_pool2d_with_stride(3, 2)?, 1)?;
        let r3 = self.conv_relu(&r2.max_pool2d_with_stride(3, 2)?, 2)?;
        let r4 = self.conv_relu(&r3, 3)?;
        let r5 = self.conv_relu(&r4, 4)?;
        Ok(vec![r1, r2, r3, r4, r5])
    }

    fn as_batch(&self, t: &Tensor) -> Result<Tensor> {
        let t = match t.rank() {
            3 => t.unsqueeze(0)?,
            4 => t.clone(),
            r => bail!("LPIPS expects [3, H, W] or [N, 3, H, W], got rank {r} {:?}", t.dims()),
        };
        let (_, c, h, w) = t.dims4()?;
        ensure!(c == 3, "LPIPS expects RGB (3 channels), got {c}");
        // conv1 (k11 s4 p2) then two 3x3/2 pools must leave at least one pixel: H, W >= 31
        ensure!(
            h >= 31 && w >= 31,
            "LPIPS (AlexNet) needs images of at least 31x31, got {h}x{w}"
        );
        Ok(t.to_dtype(DType::F32)?.to_device(&self.device)?)
    }

    /// Per-image, per-layer LPIPS terms for images in [0, 1] (`[3, H, W]` or `[N, 3, H, W]`).
    pub fn distance_per_layer(&self, a: &Tensor, b: &Tensor) -> Result<Vec<[f32; 5]>> {
        ensure!(
            a.dims() == b.dims(),
            "LPIPS inputs differ in shape: {:?} vs {:?}",
            a.dims(),
            b.dims()
        );
        let a = self.as_batch(a)?;
        let b = self.as_batch(b)?;
        let n = a.dim(0)?;
        let x = Tensor::cat(&[a, b], 0)?;
        let x = x.affine(2.0, -1.0)?; // [0, 1] -> [-1, 1]
        let x = x.broadcast_sub(&self.shift)?.broadcast_div(&self.scale)?;
        let mut out = vec![[0f32; 5]; n];
        for (l, f) in self.taps(&x)?.into_iter().enumerate() {
            let norm = f.sqr()?.sum_keepdim(1)?.sqrt()?.affine(1.0, NORM_EPS)?;
            let f = f.broadcast_div(&norm)?;
            let d = (f.narrow(0, 0, n)? - f.narrow(0, n, n)?)?.sqr()?;
            let v = d.broadcast_mul(&self.lins[l])?.sum(1)?; // [n, h, w]
            let v = v.mean(D::Minus1)?.mean(D::Minus1)?.to_vec1::<f32>()?;
            for (o, x) in out.iter_mut().zip(v) {
                o[l] = x;
            }
        }
        Ok(out)
    }

    /// LPIPS per image for images in [0, 1] (`[3, H, W]` or `[N, 3, H, W]`); lower is more similar.
    pub fn distance(&self, a: &Tensor, b: &Tensor) -> Result<Vec<f32>> {
        Ok(self
            .distance_per_layer(a, b)?
            .into_iter()
            .map(|l| l.iter().sum())
            .collect())
    }
}

/// Why LPIPS is unavailable when no weights file was given.
pub(crate) const NO_WEIGHTS_GIVEN: &str = "no LPIPS weights file given (docs/METRICS.md says how to make one)";

/// Whether LPIPS can be computed, and why not.
#[derive(Debug, Clone)]
pub enum LpipsStatus {
    /// The weights loaded.
    Available {
        /// The metric's network.
        model: Box<Lpips>,
        /// The weights file it was loaded from.
        path: PathBuf,
    },
    /// No weights file given (nor at the default path): the metric is reported as unavailable, never
    /// as zero.
    Unavailable {
        /// What went wrong, for the report.
        reason: String,
    },
}

impl LpipsStatus {
    /// `Some(path)`: that file must load; a missing, unreadable or incomplete file is an error, never a
    /// silent "unavailable". `None`: `Unavailable`.
    pub fn resolve(path: Option<&Path>, device: &Device) -> Result<Self> {
        match path {
            Some(p) => Ok(Self::Available {
                model: Box::new(Lpips::load(p, device)?),
                path: p.to_path_buf(),
            }),
            None => Ok(Self::unavailable(NO_WEIGHTS_GIVEN)),
        }
    }

    /// For a CLI default: `path` if given, else [`DEFAULT_WEIGHTS`] when that file exists, else
    /// `Unavailable` naming the default path.
    pub(crate) fn resolve_or_default(path: Option<&Path>, device: &Device) -> Result<Self> {
        match path {
            Some(p) => Self::resolve(Some(p), device),
            None if Path::new(DEFAULT_WEIGHTS).is_file() => Self::resolve(Some(Path::new(DEFAULT_WEIGHTS)), device),
            None => Ok(Self::unavailable(format!(
                "no LPIPS weights: none given and {DEFAULT_WEIGHTS} does not exist (docs/METRICS.md says how to make it)"
            ))),
        }
    }

    pub(crate) fn unavailable(reason: impl Into<String>) -> Self {
        Self::Unavailable { reason: reason.into() }
    }

    pub(crate) fn model(&self) -> Option<&Lpips> {
        match self {
            Self::Available { model, .. } => Some(model),
            Self::Unavailable { .. } => None,
        }
    }

    /// Whether LPIPS can be computed.
    pub fn is_available(&self) -> bool {
        self.model().is_some()
    }

    /// Why LPIPS cannot be computed, when it cannot.
    pub fn unavailable_reason(&self) -> Option<&str> {
        match self {
            Self::Available { .. } => None,
            Self::Unavailable { reason } => Some(reason),
        }
    }

    /// `Ok(None)` when unavailable, else one LPIPS value per image.
    pub fn distance(&self, a: &Tensor, b: &Tensor) -> Result<Option<Vec<f32>>> {
        self.model().map(|m| m.distance(a, b)).transpose()
    }
}

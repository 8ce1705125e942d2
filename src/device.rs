//! The compute device, chosen once by the binaries (`--device`) and passed down from there.

use std::fmt;
use std::str::FromStr;

use candle_core::Device;

/// A device the binaries can run on, as `--device` names it: `cpu`, `cuda` (GPU 0), `cuda:N`, or
/// `auto` (the first GPU when this build has the `cuda` feature and one answers, else the CPU).
///
/// The hand-written kernels (src/model/kernels) run only on the CPU in f32; on a GPU every op is
/// candle's own.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DeviceChoice {
    /// The host CPU.
    #[default]
    Cpu,
    /// The NVIDIA GPU with this ordinal (needs a build with the `cuda` feature).
    Cuda(usize),
    /// The first GPU if one is usable, otherwise the CPU.
    Auto,
}

impl FromStr for DeviceChoice {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = || format!("device {s:?}: expected cpu, cuda, cuda:N (N a GPU ordinal) or auto");
        match s.trim().to_ascii_lowercase().as_str() {
            "cpu" => Ok(DeviceChoice::Cpu),
            "auto" => Ok(DeviceChoice::Auto),
            "cuda" | "gpu" => Ok(DeviceChoice::Cuda(0)),
            other => match other.strip_prefix("cuda:") {
                Some(n) => n.parse().map(DeviceChoice::Cuda).map_err(|_| bad()),
                None => Err(bad()),
            },
        }
    }
}

impl fmt::Display for DeviceChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DeviceChoice::Cpu => f.write_str("cpu"),
            DeviceChoice::Cuda(n) => write!(f, "cuda:{n}"),
            DeviceChoice::Auto => f.write_str("auto"),
        }
    }
}

/// The precision of the model's matrix products at inference (`--dtype`): `f32`, or `bf16`, where
/// every linear layer's weights are held in bf16 and its product runs on bf16-rounded inputs with the
/// result returned in f32; norms, softmax, the residual stream and the points stay f32. Training is
/// always f32. On a CPU without bf16 matmul units a bf16 request runs in f32 ([`Precision::resolve`];
/// docs/PERFORMANCE.md, "bf16").
// No doc comments on the variants: clap would print them as per-value help.
#[allow(missing_docs)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    #[default]
    F32,
    Bf16,
}

impl Precision {
    /// The dtype the model's matmul weights are loaded in.
    pub fn matmul_dtype(self) -> candle_core::DType {
        match self {
            Precision::F32 => candle_core::DType::F32,
            Precision::Bf16 => candle_core::DType::BF16,
        }
    }

    /// The precision that runs when `self` is asked for on `device`. bf16 on a CPU runs only where
    /// the CPU has bf16 matmul units (AVX-512 BF16; `model::kernels::bf16`): elsewhere candle's bf16
    /// product widens every element back to f32 and is slower than f32, so f32 runs, with a warning
    /// that says so. `SURGWAM_BF16=emulate` keeps bf16 there anyway (its accuracy, at a cost in time).
    /// On a GPU the request stands.
    pub fn resolve(self, device: &Device) -> Precision {
        use crate::model::kernels::bf16::{path, Bf16Path};
        if self == Precision::Bf16 && device.is_cpu() && path() == Bf16Path::F32 {
            tracing::warn!(
                "--dtype bf16: this CPU has no bf16 matmul units (AMX or AVX-512 BF16), where bf16 is slower \
                 than f32, so f32 runs (SURGWAM_BF16=emulate runs bf16 anyway)"
            );
            return Precision::F32;
        }
        self
    }

    /// The precision of a model loaded with `dtype` matmul weights (`WorldModel::matmul_dtype`).
    pub fn of_matmul_dtype(dtype: candle_core::DType) -> Precision {
        match dtype {
            candle_core::DType::BF16 => Precision::Bf16,
            _ => Precision::F32,
        }
    }

    /// `f32` or `bf16`.
    pub fn as_str(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
        }
    }
}

/// Whether this build has candle's CUDA backend (the `cuda` cargo feature).
pub const CUDA_BUILT: bool = cfg!(feature = "cuda");

impl DeviceChoice {
    /// The candle device to build tensors on. Fails with a message that says why when a GPU was
    /// asked for and none can be used (a build without the `cuda` feature, no driver, no GPU, or no
    /// GPU of that ordinal). `auto` never fails: it logs which device it picked.
    pub fn device(self) -> anyhow::Result<Device> {
        match self {
            DeviceChoice::Cpu => Ok(Device::Cpu),
            DeviceChoice::Cuda(ordinal) => cuda(ordinal),
            DeviceChoice::Auto => match cuda(0) {
                Ok(device) => {
                    tracing::info!("--device auto: using GPU 0");
                    Ok(device)
                }
                Err(why) => {
                    tracing::info!("--device auto: using the CPU ({why:#})");
                    Ok(Device::Cpu)
                }
            },
        }
    }
}

/// A short name of where `device` computes, for logs, bench reports and `/info`.
pub fn describe(device: &Device) -> String {
    match device.location() {
        candle_core::DeviceLocation::Cpu => "cpu".to_string(),
        candle_core::DeviceLocation::Cuda { gpu_id } => format!("cuda:{gpu_id}"),
        candle_core::DeviceLocation::Metal { gpu_id } => format!("metal:{gpu_id}"),
    }
}

/// Opens the CUDA driver and libraries (tools/build-cuda.sh's run-time loader, linked by build.rs):
/// until then every CUDA entry point of the binary answers "not loaded".
#[cfg(surgwam_cuda_lazy)]
fn load_cuda_libraries() -> anyhow::Result<()> {
    extern "C" {
        fn surgwam_cuda_load(err: *mut std::ffi::c_char, len: std::ffi::c_ulong) -> std::ffi::c_int;
    }
    let mut err = vec![0u8; 1024];
    // SAFETY: the loader writes at most `len` bytes, NUL-terminated, into `err`.
    let failed = unsafe { surgwam_cuda_load(err.as_mut_ptr().cast(), err.len() as std::ffi::c_ulong) } != 0;
    if !failed {
        return Ok(());
    }
    let why = std::ffi::CStr::from_bytes_until_nul(&err)
        .map(|c| c.to_string_lossy().into_owned())
        .unwrap_or_default();
    let hint = if why.starts_with("libcuda.so") {
        "no NVIDIA driver is installed"
    } else {
        "put the CUDA 13 libraries on LD_LIBRARY_PATH (docs/GPU.md)"
    };
    anyhow::bail!("{why} ({hint})")
}

#[cfg(all(feature = "cuda", not(surgwam_cuda_lazy)))]
fn load_cuda_libraries() -> anyhow::Result<()> {
    Ok(()) // linked at build time: the loader ran before main
}

#[cfg(feature = "cuda")]
fn cuda(ordinal: usize) -> anyhow::Result<Device> {
    load_cuda_libraries().map_err(|e| anyhow::anyhow!("no usable GPU cuda:{ordinal}: {e:#}"))?;
    // cudarc panics, rather than returning an error, on some driver failures; the binaries must say
    // what happened instead.
    let opened = std::panic::catch_unwind(|| Device::new_cuda(ordinal));
    let why = match opened {
        Ok(Ok(device)) => return Ok(device),
        Ok(Err(err)) => without_backtrace(err).to_string(),
        Err(panic) => panic
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_else(|| "the CUDA driver failed".to_string()),
    };
    Err(anyhow::anyhow!(
        "no usable GPU cuda:{ordinal}: {}{}",
        why,
        cuda_hint(&why)
    ))
}

/// candle's error without the backtrace it carries when RUST_BACKTRACE is set (a user asked for a
/// GPU; the stack of `Device::new_cuda` tells them nothing).
#[cfg(feature = "cuda")]
fn without_backtrace(err: candle_core::Error) -> candle_core::Error {
    match err {
        candle_core::Error::WithBacktrace { inner, .. } => without_backtrace(*inner),
        other => other,
    }
}

/// What the common driver errors mean for someone who asked for `--device cuda`.
#[cfg(feature = "cuda")]
fn cuda_hint(why: &str) -> &'static str {
    if why.contains("CUDA_ERROR_STUB_LIBRARY") {
        " (the CUDA driver library found is a stand-in: no NVIDIA driver is installed; docs/GPU.md)"
    } else if why.contains("CUDA_ERROR_NO_DEVICE") {
        " (the NVIDIA driver found no GPU)"
    } else if why.contains("CUDA_ERROR_INVALID_DEVICE") {
        " (no GPU of that ordinal)"
    } else if why.contains("CUDA_ERROR_INSUFFICIENT_DRIVER") || why.contains("CUDA_ERROR_COMPAT") {
        " (the NVIDIA driver is older than this build's CUDA 13 needs: 580 or newer)"
    } else {
        ""
    }
}

#[cfg(not(feature = "cuda"))]
fn cuda(ordinal: usize) -> anyhow::Result<Device> {
    Err(anyhow::anyhow!(
        "--device cuda:{ordinal}: this binary was built without the `cuda` feature \
         (build one with tools/build-cuda.sh; docs/GPU.md)"
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A bf16 request on the CPU runs bf16 exactly where a bf16 matmul path exists, f32 stays f32,
    /// and the precision read back from a model's dtype is the one it was loaded with.
    #[test]
    fn a_bf16_request_runs_bf16_only_where_the_cpu_has_a_bf16_path() {
        use crate::model::kernels::bf16::{path, Bf16Path};
        let cpu = Device::Cpu;
        assert_eq!(Precision::F32.resolve(&cpu), Precision::F32);
        let want = if path() == Bf16Path::F32 {
            Precision::F32
        } else {
            Precision::Bf16
        };
        assert_eq!(Precision::Bf16.resolve(&cpu), want, "{}", path().name());
        for p in [Precision::F32, Precision::Bf16] {
            assert_eq!(Precision::of_matmul_dtype(p.matmul_dtype()), p);
        }
    }

    #[test]
    fn names_parse_and_print_back() {
        for (text, want) in [
            ("cpu", DeviceChoice::Cpu),
            ("CPU", DeviceChoice::Cpu),
            ("auto", DeviceChoice::Auto),
            ("cuda", DeviceChoice::Cuda(0)),
            ("cuda:3", DeviceChoice::Cuda(3)),
        ] {
            assert_eq!(text.parse::<DeviceChoice>().unwrap(), want, "{text}");
        }
        assert_eq!(DeviceChoice::Cuda(2).to_string(), "cuda:2");
        assert_eq!("cuda:2".parse::<DeviceChoice>().unwrap().to_string(), "cuda:2");
        for bad in ["", "tpu", "cuda:", "cuda:-1", "cuda:x", "cuda 1"] {
            let err = bad.parse::<DeviceChoice>().unwrap_err();
            assert!(err.contains("expected cpu, cuda"), "{bad}: {err}");
        }
    }

    #[test]
    fn cpu_and_auto_always_give_a_device() {
        assert!(DeviceChoice::Cpu.device().unwrap().is_cpu());
        let auto = DeviceChoice::Auto.device().unwrap();
        if !CUDA_BUILT {
            assert!(auto.is_cpu());
        }
    }

    #[cfg(not(feature = "cuda"))]
    #[test]
    fn cuda_without_the_feature_says_how_to_get_it() {
        let err = DeviceChoice::Cuda(0).device().unwrap_err().to_string();
        assert!(
            err.contains("without the `cuda` feature") && err.contains("build-cuda.sh"),
            "{err}"
        );
    }
}

//! `--device`: the binaries say clearly when a GPU is asked for and cannot be used, and, on a GPU
//! machine with a `cuda` build (tools/build-cuda.sh), forecast what the CPU forecasts.
//!
//! The GPU tests are `#[ignore]`d: they need a GPU and fail without one, so they run where one is
//! (tools/device-check.sh): `cargo test --release --features cuda --test device -- --ignored`.

use std::path::{Path, PathBuf};
use std::process::Command;

/// The repository root: `SURGWAM_REPO` where the test binary runs away from the tree it was built
/// in (a GPU machine the binaries are carried to), else the build's own.
fn root() -> PathBuf {
    std::env::var_os("SURGWAM_REPO")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")))
}

fn surgwam() -> PathBuf {
    std::env::var_os("SURGWAM_BIN")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_BIN_EXE_surgwam")))
}

/// `surgwam --device DEVICE forecast` of examples/ in `mode` into `out`: (exit ok, stderr).
fn forecast(device: &str, mode: &str, out: &Path) -> (bool, String) {
    forecast_with(device, mode, out, &[])
}

/// `forecast` with environment variables removed.
fn forecast_with(device: &str, mode: &str, out: &Path, remove: &[&str]) -> (bool, String) {
    let root = root();
    let frames: Vec<PathBuf> = (1..=5).map(|i| root.join(format!("examples/frame_{i}.png"))).collect();
    let mut cmd = Command::new(surgwam());
    cmd.arg("--device")
        .arg(device)
        .arg("forecast")
        .arg("--weights")
        .arg(root.join("weights"))
        .arg("--points")
        .arg(root.join("examples/points.json"))
        .arg("--mode")
        .arg(mode)
        .arg("--out")
        .arg(out)
        .arg("--frames")
        .args(&frames)
        .env_remove("SURGWAM_DEVICE")
        .env("RUST_BACKTRACE", "1");
    for name in remove {
        cmd.env_remove(name);
    }
    let output = cmd.output().expect("surgwam runs");
    (
        output.status.success(),
        String::from_utf8_lossy(&output.stderr).into_owned(),
    )
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("surgwam-device-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// Without a usable GPU, `--device cuda` stops before any work with a message that says why, and
/// `--device auto` falls back to the CPU and forecasts. Skipped (with a line saying so) where a GPU
/// does answer: the ignored tests below cover that machine.
#[test]
fn cuda_without_a_gpu_fails_clearly_and_auto_falls_back() {
    if surgwam::device::CUDA_BUILT && surgwam::device::DeviceChoice::Cuda(0).device().is_ok() {
        eprintln!("a GPU answers here: the no-GPU messages are not checked (see the ignored GPU tests)");
        return;
    }
    let out = scratch("nogpu");
    let (ok, stderr) = forecast("cuda", "chunked", &out);
    assert!(!ok, "--device cuda succeeded without a GPU:\n{stderr}");
    let why = if surgwam::device::CUDA_BUILT {
        // No driver: "libcuda.so.1 could not be loaded"; tools/build-cuda.sh's stand-in driver:
        // CUDA_ERROR_STUB_LIBRARY. Both start with this.
        "no usable GPU cuda:0"
    } else {
        "built without the `cuda` feature"
    };
    assert!(stderr.contains(why), "expected {why:?} in:\n{stderr}");
    assert!(stderr.lines().count() <= 3, "a short message, no backtrace:\n{stderr}");
    assert!(!out.join("trajectory.json").exists(), "nothing is written on failure");

    let (ok, stderr) = forecast("auto", "chunked", &out);
    assert!(ok, "--device auto did not fall back to the CPU:\n{stderr}");
    assert!(out.join("trajectory.json").exists());

    // With no library path at all (not even tools/build-cuda.sh's stand-in driver), a cuda build still
    // starts: it opens the CUDA libraries only when a GPU is asked for.
    let (ok, stderr) = forecast_with("cuda", "chunked", &out, &["LD_LIBRARY_PATH"]);
    assert!(!ok);
    assert!(!stderr.contains("error while loading shared libraries"), "{stderr}");
    assert!(stderr.contains(why), "expected {why:?} in:\n{stderr}");
    let _ = std::fs::remove_dir_all(&out);
}

/// The GPU checks: only in a cuda build.
#[cfg(feature = "cuda")]
mod gpu {
    use super::*;

    /// The points of a forecast's trajectory.json, in frame pixels.
    fn trajectory(dir: &Path) -> Vec<[f64; 2]> {
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("trajectory.json")).unwrap()).unwrap();
        let points = json
            .get("trajectory")
            .or_else(|| json.get("points"))
            .and_then(|v| v.as_array())
            .unwrap_or_else(|| panic!("no trajectory in {json}"));
        points
            .iter()
            .map(|p| {
                let xy = p.get("xy").unwrap_or(p);
                [xy[0].as_f64().unwrap(), xy[1].as_f64().unwrap()]
            })
            .collect()
    }

    /// The decoded frames of a forecast, as RGB8.
    fn frames(dir: &Path) -> Vec<Vec<u8>> {
        let mut names: Vec<PathBuf> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| {
                let name = p.file_name().unwrap().to_string_lossy().into_owned();
                name.ends_with(".png") && name != "overlay.png"
            })
            .collect();
        names.sort();
        names
            .iter()
            .map(|p| image::open(p).unwrap().to_rgb8().into_raw())
            .collect()
    }

    /// The shipped model's forecast of examples/ on GPU 0 equals the CPU's: points within 1e-4 of the
    /// frame size, and frames within one 8-bit level at all but 0.1 % of their values (f32 on both; the
    /// GPU's reductions are summed in another order, so an exact 8-bit match cannot be asked for).
    #[test]
    #[ignore = "needs a cuda build and a GPU (tools/device-check.sh)"]
    fn gpu_forecast_matches_the_cpu() {
        for mode in ["chunked", "oneshot"] {
            let (cpu, gpu) = (scratch(&format!("cpu-{mode}")), scratch(&format!("gpu-{mode}")));
            let (ok, stderr) = forecast("cpu", mode, &cpu);
            assert!(ok, "{stderr}");
            let (ok, stderr) = forecast("cuda", mode, &gpu);
            assert!(ok, "{stderr}");
            let (a, b) = (trajectory(&cpu), trajectory(&gpu));
            assert_eq!(a.len(), b.len());
            let size = 1024.0; // examples/ frames are at most this wide; 1e-4 of it in pixels
            let worst = a
                .iter()
                .zip(&b)
                .map(|(p, q)| (p[0] - q[0]).abs().max((p[1] - q[1]).abs()))
                .fold(0f64, f64::max);
            eprintln!("{mode}: largest point difference {worst:.3e} px");
            assert!(worst <= 1e-4 * size, "{mode}: points differ by {worst} px");
            let (fa, fb) = (frames(&cpu), frames(&gpu));
            assert_eq!(fa.len(), fb.len());
            let (mut off, mut total, mut largest) = (0usize, 0usize, 0u8);
            for (x, y) in fa.iter().zip(&fb) {
                for (u, v) in x.iter().zip(y) {
                    let d = u.abs_diff(*v);
                    largest = largest.max(d);
                    off += usize::from(d > 1);
                    total += 1;
                }
            }
            eprintln!("{mode}: frames: {off} of {total} values differ by more than one level (largest {largest})");
            assert!(
                off * 1000 <= total,
                "{mode}: {off} of {total} frame values differ by more than one level"
            );
            let _ = std::fs::remove_dir_all(&cpu);
            let _ = std::fs::remove_dir_all(&gpu);
        }
    }
}

//! Evaluation metrics: parity with reference implementations (fixtures made by
//! tools/make_metric_fixtures.py: scikit-image, the lpips package, PIL, numpy/scipy formulas) and small
//! hand-checkable cases.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use serde_json::Value;
use surgwam::eval::image_metrics::{mse, psnr, psnr_from_mse, psnr_tensor, ssim, ssim_tensor, ImageF32, SsimVariant};
use surgwam::eval::lpips::{required_keys, Lpips, LpipsStatus};
use surgwam::eval::resize::{resize_bicubic, resize_bicubic_tensor};
use surgwam::eval::trajectory_metrics::{
    ade, directed_hausdorff, discrete_frechet, endpoint_error, fde, hausdorff, path_length, path_length_error,
    to_pixels, trajectory_metrics, Point, HORIZONS, SEGMENTS,
};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/metrics")
        .join(name)
}

fn references() -> Value {
    let text = std::fs::read_to_string(fixture("references.json")).expect("references.json");
    serde_json::from_str(&text).expect("valid JSON")
}

fn images() -> HashMap<String, Tensor> {
    candle_core::safetensors::load(fixture("images.safetensors"), &Device::Cpu).expect("images.safetensors")
}

fn image(tensors: &HashMap<String, Tensor>, key: &str) -> ImageF32 {
    ImageF32::from_tensor(&tensors[key]).unwrap()
}

fn num(v: &Value, key: &str) -> f64 {
    v[key].as_f64().unwrap_or_else(|| panic!("{key} missing in {v}"))
}

fn points(v: &Value) -> Vec<Point> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|p| [p[0].as_f64().unwrap(), p[1].as_f64().unwrap()])
        .collect()
}

fn image_cases() -> Vec<(Value, ImageF32, ImageF32)> {
    let refs = references();
    let imgs = images();
    let cases: Vec<_> = refs["images"]
        .as_array()
        .unwrap()
        .iter()
        .enumerate()
        .map(|(i, r)| {
            (
                r.clone(),
                image(&imgs, &format!("pair{i}.a")),
                image(&imgs, &format!("pair{i}.b")),
            )
        })
        .collect();
    assert!(cases.len() >= 4, "fixture holds {} image pairs", cases.len());
    cases
}

// ---------------------------------------------------------------------------------------------------
// parity with the fixtures
// ---------------------------------------------------------------------------------------------------

#[test]
fn psnr_matches_skimage() {
    let mut worst = 0.0f64;
    for (r, a, b) in image_cases() {
        assert_eq!(
            (a.height, a.width),
            (num(&r, "height") as usize, num(&r, "width") as usize)
        );
        let m = mse(a.view(), b.view()).unwrap();
        assert!(
            (m - num(&r, "mse")).abs() <= 1e-12,
            "{}: mse {m} vs {}",
            r["name"],
            num(&r, "mse")
        );
        let p = psnr(a.view(), b.view()).unwrap();
        let err = (p - num(&r, "psnr")).abs();
        assert!(err <= 1e-5, "{}: psnr {p} vs {}", r["name"], num(&r, "psnr"));
        worst = worst.max(err);
    }
    eprintln!("PSNR max |rust - skimage| = {worst:.3e} dB");
}

#[test]
fn ssim_variants_match_references() {
    let keys = [
        (SsimVariant::Wang, "ssim_wang"),
        (SsimVariant::SkimageDefault, "ssim_skimage_default"),
        (SsimVariant::Global, "ssim_global"),
        (SsimVariant::GlobalPooled, "ssim_global_pooled"),
    ];
    let cases = image_cases();
    for (variant, key) in keys {
        let mut worst = 0.0f64;
        for (r, a, b) in &cases {
            let s = ssim(a.view(), b.view(), variant).unwrap();
            let err = (s - num(r, key)).abs();
            assert!(err <= 1e-5, "{} {variant}: {s} vs {}", r["name"], num(r, key));
            worst = worst.max(err);
        }
        eprintln!("SSIM {variant}: max |rust - reference| = {worst:.3e}");
    }
}

#[test]
fn ssim_variants_are_distinct_on_fixtures() {
    // guards against a variant silently aliasing another one
    for (r, _, _) in image_cases() {
        let v = [
            num(&r, "ssim_wang"),
            num(&r, "ssim_skimage_default"),
            num(&r, "ssim_global"),
            num(&r, "ssim_global_pooled"),
        ];
        for i in 0..4 {
            for j in i + 1..4 {
                assert!(
                    (v[i] - v[j]).abs() > 1e-4,
                    "{}: variants {i} and {j} coincide",
                    r["name"]
                );
            }
        }
    }
}

#[test]
fn tensor_api_matches_slice_api() {
    let cases = image_cases();
    let (_, a, b) = &cases[0];
    let ta = Tensor::stack(&[a.to_tensor().unwrap(), b.to_tensor().unwrap()], 0).unwrap();
    let tb = Tensor::stack(&[b.to_tensor().unwrap(), b.to_tensor().unwrap()], 0).unwrap();
    let p = psnr_tensor(&ta, &tb).unwrap();
    assert_eq!(p[0], psnr(a.view(), b.view()).unwrap());
    assert_eq!(p[1], f64::INFINITY);
    let s = ssim_tensor(&ta, &tb, SsimVariant::Wang).unwrap();
    assert_eq!(s[0], ssim(a.view(), b.view(), SsimVariant::Wang).unwrap());
    assert_eq!(s[1], 1.0);
    let single = psnr_tensor(&a.to_tensor().unwrap(), &b.to_tensor().unwrap()).unwrap();
    assert_eq!(single, vec![p[0]]);
}

fn fixture_lpips() -> Lpips {
    Lpips::load(&fixture("lpips_alex_random.safetensors"), &Device::Cpu).unwrap()
}

#[test]
fn lpips_matches_lpips_package() {
    let model = fixture_lpips();
    let mut worst = 0.0f64;
    let mut worst_rel = 0.0f64;
    let mut worst_layer = 0.0f64;
    for (r, a, b) in image_cases() {
        let ta = a.to_tensor().unwrap();
        let tb = b.to_tensor().unwrap();
        let layers = model.distance_per_layer(&ta, &tb).unwrap()[0];
        let total = model.distance(&ta, &tb).unwrap()[0] as f64;
        let want = num(&r, "lpips");
        let err = (total - want).abs();
        assert!(err <= 1e-4, "{}: lpips {total} vs {want}", r["name"]);
        // the random trunk gives small distances, so also bound the relative error
        assert!(err <= 1e-3 * want, "{}: lpips {total} vs {want} (relative)", r["name"]);
        for (l, (got, want)) in layers.iter().zip(r["lpips_per_layer"].as_array().unwrap()).enumerate() {
            let want = want.as_f64().unwrap();
            let e = (*got as f64 - want).abs();
            assert!(e <= 1e-5 + 1e-3 * want, "{} layer {l}: {got} vs {want}", r["name"]);
            worst_layer = worst_layer.max(e);
        }
        worst = worst.max(err);
        worst_rel = worst_rel.max(err / want);
    }
    eprintln!("LPIPS max |rust - lpips| = {worst:.3e} (relative {worst_rel:.3e}); per layer {worst_layer:.3e}");
}

#[test]
fn lpips_batches_and_identical_images() {
    let model = fixture_lpips();
    let cases = image_cases();
    let (r, a, b) = &cases[0];
    let ta = a.to_tensor().unwrap();
    let tb = b.to_tensor().unwrap();
    let batch_a = Tensor::stack(&[&ta, &ta], 0).unwrap();
    let batch_b = Tensor::stack(&[&tb, &ta], 0).unwrap();
    let d = model.distance(&batch_a, &batch_b).unwrap();
    assert_eq!(d.len(), 2);
    assert!((d[0] as f64 - num(r, "lpips")).abs() <= 1e-4);
    assert_eq!(d[1], 0.0, "identical images must give LPIPS 0");
    // too small for AlexNet: a clear error, not a panic
    let tiny = Tensor::zeros((3, 16, 16), DType::F32, &Device::Cpu).unwrap();
    assert!(model.distance(&tiny, &tiny).is_err());
}

#[test]
fn resize_matches_pil_bicubic() {
    let refs = references();
    let imgs = images();
    let src = image(&imgs, "resize.src");
    let want = image(&imgs, "resize.ref");
    assert_eq!(vec![src.height, src.width], vec![18, 24]);
    let got = resize_bicubic(src.view(), want.height, want.width).unwrap();
    let worst = got
        .data
        .iter()
        .zip(&want.data)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    eprintln!(
        "resize max |rust - PIL bicubic F| = {worst:.3e} ({})",
        refs["resize"]["method"]
    );
    assert!(worst <= 1e-5, "bicubic resize differs from PIL by {worst}");
    // the tensor wrapper gives the same
    let t = resize_bicubic_tensor(&src.to_tensor().unwrap(), want.height, want.width).unwrap();
    assert_eq!(ImageF32::from_tensor(&t).unwrap(), got);
}

#[test]
fn resize_agrees_with_image_crate_catmullrom() {
    let imgs = images();
    let src = image(&imgs, "resize.src");
    let (oh, ow) = (43u32, 61u32);
    let mut buf = image::Rgb32FImage::new(src.width as u32, src.height as u32);
    for (x, y, p) in buf.enumerate_pixels_mut() {
        for c in 0..3 {
            p.0[c] = src.data[c * src.height * src.width + y as usize * src.width + x as usize];
        }
    }
    let theirs = image::imageops::resize(&buf, ow, oh, image::imageops::FilterType::CatmullRom);
    let ours = resize_bicubic(src.view(), oh as usize, ow as usize).unwrap();
    let mut worst = 0.0f32;
    for (x, y, p) in theirs.enumerate_pixels() {
        for c in 0..3 {
            let o = ours.data[c * (oh * ow) as usize + (y * ow + x) as usize];
            worst = worst.max((o - p.0[c].clamp(0.0, 1.0)).abs());
        }
    }
    eprintln!("resize max |rust - image::CatmullRom| = {worst:.3e}");
    assert!(worst <= 1e-4, "differs from image's CatmullRom by {worst}");
}

#[test]
fn trajectory_metrics_match_formulas() {
    let refs = references();
    let cases = refs["trajectories"].as_array().unwrap();
    assert!(cases.len() >= 4);
    let mut worst = [0.0f64; 4];
    for (k, c) in cases.iter().enumerate() {
        let pred = points(&c["pred"]);
        let gt = points(&c["gt"]);
        // relative tolerance: some cases are in 1920-pixel units
        let close = |got: f64, want: f64| (got - want).abs() <= 1e-9 * want.abs().max(1.0);
        let fr = discrete_frechet(&pred, &gt).unwrap();
        let ha = hausdorff(&pred, &gt).unwrap();
        assert!(
            close(fr, num(c, "frechet")),
            "case {k}: frechet {fr} vs {}",
            c["frechet"]
        );
        assert!(
            close(ha, num(c, "hausdorff")),
            "case {k}: hausdorff {ha} vs {}",
            c["hausdorff"]
        );
        assert!(close(path_length(&pred), num(c, "path_length_pred")));
        assert!(close(path_length(&gt), num(c, "path_length_gt")));
        worst[2] = worst[2].max((fr - num(c, "frechet")).abs());
        worst[3] = worst[3].max((ha - num(c, "hausdorff")).abs());
        if pred.len() != gt.len() {
            assert!(ade(&pred, &gt).is_err(), "ADE of unequal lengths must be an error");
            continue;
        }
        let m = trajectory_metrics(&pred, &gt).unwrap();
        assert!(close(m.ade, num(c, "ade")), "case {k}: ade {} vs {}", m.ade, c["ade"]);
        assert!(close(m.fde, num(c, "fde")), "case {k}: fde {} vs {}", m.fde, c["fde"]);
        assert!(close(m.path_length_error, num(c, "path_length_error")));
        assert_eq!((m.frechet, m.hausdorff), (fr, ha));
        worst[0] = worst[0].max((m.ade - num(c, "ade")).abs());
        worst[1] = worst[1].max((m.fde - num(c, "fde")).abs());
        for span in SEGMENTS.iter().chain(&HORIZONS) {
            let want = &c["spans"][span.label];
            let (p, g) = (span.slice(&pred).unwrap(), span.slice(&gt).unwrap());
            assert!(close(ade(p, g).unwrap(), num(want, "ade")), "case {k} {}", span.label);
            assert!(close(fde(p, g).unwrap(), num(want, "fde")), "case {k} {}", span.label);
        }
    }
    eprintln!(
        "trajectory max abs error: ade {:.1e} fde {:.1e} frechet {:.1e} hausdorff {:.1e}",
        worst[0], worst[1], worst[2], worst[3]
    );
}

// ---------------------------------------------------------------------------------------------------
// hand-checkable cases
// ---------------------------------------------------------------------------------------------------

fn constant(v: f32, h: usize, w: usize) -> ImageF32 {
    ImageF32::new(vec![v; 3 * h * w], 3, h, w).unwrap()
}

#[test]
fn identical_images_give_infinite_psnr_and_unit_ssim() {
    let cases = image_cases();
    let (_, a, _) = &cases[1];
    assert_eq!(psnr(a.view(), a.view()).unwrap(), f64::INFINITY);
    assert_eq!(psnr_from_mse(0.0), f64::INFINITY);
    for v in SsimVariant::ALL {
        let s = ssim(a.view(), a.view(), v).unwrap();
        assert!((s - 1.0).abs() < 1e-12, "{v}: {s}");
    }
}

#[test]
fn known_mse_pairs() {
    // every value off by 0.1: MSE 0.01, PSNR 20 dB
    let a = constant(0.5, 12, 12);
    let b = constant(0.6, 12, 12);
    assert!((mse(a.view(), b.view()).unwrap() - 0.01).abs() < 1e-8);
    assert!((psnr(a.view(), b.view()).unwrap() - 20.0).abs() < 1e-5);
    // only the first channel off by 0.3: MSE 0.09 / 3 = 0.03
    let mut c = a.clone();
    for v in &mut c.data[..144] {
        *v = 0.8;
    }
    let m = mse(a.view(), c.view()).unwrap();
    assert!((m - 0.03).abs() < 1e-8, "{m}");
    assert!((psnr(a.view(), c.view()).unwrap() - 10.0 * (1.0f64 / 0.03).log10()).abs() < 1e-5);
    // constant images: every SSIM reduces to the luminance term (2 mx my + C1) / (mx^2 + my^2 + C1)
    let c1 = 0.01f64.powi(2);
    let lum = (2.0 * 0.5 * 0.6 + c1) / (0.25 + 0.36 + c1);
    for v in SsimVariant::ALL {
        let s = ssim(a.view(), b.view(), v).unwrap();
        assert!((s - lum).abs() < 1e-6, "{v}: {s} vs {lum}");
    }
    // mismatched shapes are errors
    assert!(psnr(a.view(), constant(0.5, 12, 11).view()).is_err());
}

#[test]
fn ssim_window_needs_large_enough_images() {
    let a = constant(0.5, 10, 40);
    assert!(
        ssim(a.view(), a.view(), SsimVariant::Wang).is_err(),
        "11x11 window on 10 rows"
    );
    assert!(ssim(a.view(), a.view(), SsimVariant::SkimageDefault).is_ok());
    assert!(ssim(a.view(), a.view(), SsimVariant::Global).is_ok());
    assert_eq!("wang".parse::<SsimVariant>().unwrap(), SsimVariant::default());
    assert_eq!(
        "skimage-default".parse::<SsimVariant>().unwrap(),
        SsimVariant::SkimageDefault
    );
    assert!("gaussian".parse::<SsimVariant>().is_err());
}

#[test]
fn frechet_and_hausdorff_on_tiny_curves() {
    let p: Vec<Point> = vec![[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]];
    let above: Vec<Point> = p.iter().map(|q| [q[0], q[1] + 1.0]).collect();
    assert_eq!(discrete_frechet(&p, &above).unwrap(), 1.0);
    assert_eq!(hausdorff(&p, &above).unwrap(), 1.0);
    // same point set walked backwards: Hausdorff ignores order, Fréchet does not
    let reversed: Vec<Point> = p.iter().rev().copied().collect();
    assert_eq!(hausdorff(&p, &reversed).unwrap(), 0.0);
    assert_eq!(discrete_frechet(&p, &reversed).unwrap(), 2.0);
    // unequal lengths; directed Hausdorff is asymmetric
    let ends: Vec<Point> = vec![[0.0, 0.0], [2.0, 0.0]];
    assert_eq!(directed_hausdorff(&ends, &p).unwrap(), 0.0);
    assert_eq!(directed_hausdorff(&p, &ends).unwrap(), 1.0);
    assert_eq!(hausdorff(&ends, &p).unwrap(), 1.0);
    assert_eq!(discrete_frechet(&p, &ends).unwrap(), 1.0);
    // 3-4-5 triangle: ADE, FDE, endpoint and path-length errors
    let gt: Vec<Point> = vec![[0.0, 0.0], [3.0, 0.0]];
    let pred: Vec<Point> = vec![[0.0, 4.0], [3.0, 4.0]];
    assert_eq!(ade(&pred, &gt).unwrap(), 4.0);
    assert_eq!(fde(&pred, &gt).unwrap(), 4.0);
    assert_eq!(endpoint_error(&[[3.0, 4.0]], &[[0.0, 0.0]]).unwrap(), 5.0);
    assert_eq!(path_length(&[[0.0, 0.0], [3.0, 4.0], [3.0, 0.0]]), 9.0);
    assert_eq!(path_length_error(&[[0.0, 0.0], [3.0, 4.0]], &gt).unwrap(), 2.0);
    assert!(discrete_frechet(&[], &p).is_err());
    assert!(ade(&[], &[]).is_err());
    // pixels from normalised coordinates
    assert_eq!(to_pixels(&[[0.5, 0.25]], 1920.0, 1080.0), vec![[960.0, 270.0]]);
}

#[test]
fn segments_and_horizons() {
    let labels: Vec<&str> = SEGMENTS.iter().map(|s| s.label).collect();
    assert_eq!(labels, ["t+1:3", "t+4:6", "t+7:9", "t+10:12", "t+13:15"]);
    let ranges: Vec<_> = SEGMENTS.iter().map(|s| s.range()).collect();
    assert_eq!(ranges, [0..3, 3..6, 6..9, 9..12, 12..15]);
    assert_eq!(HORIZONS.map(|h| h.range()), [0..5, 0..10, 0..15]);
    let steps: Vec<usize> = (1..=15).collect();
    assert_eq!(SEGMENTS[3].slice(&steps).unwrap(), &[10, 11, 12]);
    assert_eq!(HORIZONS[0].slice(&steps).unwrap(), &[1, 2, 3, 4, 5]);
    assert!(HORIZONS[2].slice(&steps[..14]).is_err());
}

#[test]
fn lpips_unavailable_without_weights() {
    let status = LpipsStatus::resolve(None, &Device::Cpu).unwrap();
    assert!(!status.is_available());
    assert!(status.unavailable_reason().unwrap().contains("no LPIPS weights"));
    let x = Tensor::zeros((3, 64, 64), DType::F32, &Device::Cpu).unwrap();
    assert_eq!(status.distance(&x, &x).unwrap(), None, "unavailable is None, never 0");
    // a named file that does not exist is an error, not "unavailable"
    let err = LpipsStatus::resolve(Some(Path::new("/nonexistent/lpips.safetensors")), &Device::Cpu).unwrap_err();
    assert!(format!("{err:#}").contains("does not exist"), "{err:#}");
    let ok = LpipsStatus::resolve(Some(&fixture("lpips_alex_random.safetensors")), &Device::Cpu).unwrap();
    assert!(ok.is_available() && ok.distance(&x, &x).unwrap() == Some(vec![0.0]));
}

fn write_weights(name: &str, edit: impl FnOnce(&mut HashMap<String, Tensor>)) -> PathBuf {
    let mut t = candle_core::safetensors::load(fixture("lpips_alex_random.safetensors"), &Device::Cpu).unwrap();
    assert_eq!(t.len(), required_keys().len());
    edit(&mut t);
    let path = std::env::temp_dir().join(format!("surgwam-eval-{}-{name}.safetensors", std::process::id()));
    candle_core::safetensors::save(&t, &path).unwrap();
    path
}

#[test]
fn lpips_weights_with_missing_or_misshapen_key_are_clear_errors() {
    let path = write_weights("missing", |t| {
        t.remove("features.6.weight");
    });
    let err = Lpips::load(&path, &Device::Cpu).unwrap_err();
    let msg = format!("{err:#}");
    assert!(
        msg.contains("missing key") && msg.contains("features.6.weight"),
        "{msg}"
    );
    std::fs::remove_file(&path).ok();

    let path = write_weights("shape", |t| {
        t.insert(
            "lin2.model.1.weight".into(),
            Tensor::zeros((1, 10, 1, 1), DType::F32, &Device::Cpu).unwrap(),
        );
    });
    let err = LpipsStatus::resolve(Some(&path), &Device::Cpu).unwrap_err();
    let msg = format!("{err:#}");
    assert!(msg.contains("lin2.model.1.weight") && msg.contains("shape"), "{msg}");
    std::fs::remove_file(&path).ok();
}

#[test]
fn ssim_full_hd_is_fast_enough() {
    // 1920x1080 RGB, 11x11 Gaussian: separable filtering keeps this well under a second per frame
    let (h, w) = (1080, 1920);
    let a: Vec<f32> = (0..3 * h * w).map(|i| ((i * 7919) % 1000) as f32 / 1000.0).collect();
    let b: Vec<f32> = a.iter().map(|v| (v * 0.9 + 0.05).min(1.0)).collect();
    let a = ImageF32::new(a, 3, h, w).unwrap();
    let b = ImageF32::new(b, 3, h, w).unwrap();
    let t = std::time::Instant::now();
    let s = ssim(a.view(), b.view(), SsimVariant::Wang).unwrap();
    let secs = t.elapsed().as_secs_f64();
    eprintln!("SSIM wang 1920x1080: {secs:.2} s (value {s:.4})");
    assert!(s > 0.0 && s < 1.0);
    assert!(secs < 30.0, "SSIM on a full-HD frame took {secs} s");
}

/// Optional: a real (or converted) weights file named by SURGWAM_LPIPS_WEIGHTS loads and behaves; skipped
/// (with a note) when the variable is unset, since no real weights ship with the repository.
#[test]
fn lpips_user_weights_file_if_given() {
    let Some(path) = std::env::var_os("SURGWAM_LPIPS_WEIGHTS") else {
        eprintln!("SURGWAM_LPIPS_WEIGHTS unset: skipping the user-weights check");
        return;
    };
    let model = Lpips::load(Path::new(&path), &Device::Cpu).unwrap();
    for (r, a, b) in image_cases() {
        let (ta, tb) = (a.to_tensor().unwrap(), b.to_tensor().unwrap());
        let d = model.distance(&ta, &tb).unwrap()[0];
        eprintln!("{}: LPIPS {d:.6}", r["name"].as_str().unwrap());
        assert!(d.is_finite() && d > 0.0);
        assert_eq!(model.distance(&ta, &ta).unwrap()[0], 0.0);
    }
}

/// The lpips package's slices keep torchvision's layer index: slice1 = features[0:2], slice2 = [2:5],
/// slice3 = [5:8], slice4 = [8:10], slice5 = [10:12].
fn lpips_slice(layer: usize) -> usize {
    match layer {
        0..=1 => 1,
        2..=4 => 2,
        5..=7 => 3,
        8..=9 => 4,
        _ => 5,
    }
}

#[test]
fn lpips_weights_load_in_the_lpips_package_s_and_torchvision_s_own_key_layouts() {
    let canonical = fixture("lpips_alex_random.safetensors");
    let tensors = candle_core::safetensors::load(&canonical, &Device::Cpu).unwrap();
    let reference = Lpips::load(&canonical, &Device::Cpu).unwrap();
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("lpips-layouts");
    std::fs::create_dir_all(&dir).unwrap();
    // LPIPS(net='alex').state_dict(), as the lpips package names it (its scaling buffers included).
    let mut package: HashMap<String, Tensor> = HashMap::new();
    for (k, t) in &tensors {
        let key = match k.strip_prefix("features.") {
            Some(rest) => {
                let layer: usize = rest.split('.').next().unwrap().parse().unwrap();
                format!("net.slice{}.{rest}", lpips_slice(layer))
            }
            None => k.clone(),
        };
        package.insert(key, t.clone());
    }
    package.insert(
        "scaling_layer.shift".into(),
        Tensor::zeros((1, 3, 1, 1), DType::F32, &Device::Cpu).unwrap(),
    );
    let package_file = dir.join("lpips_state_dict.safetensors");
    candle_core::safetensors::save(&package, &package_file).unwrap();
    // A torchvision trunk (under DataParallel's `module.` prefix, with a classifier) plus lpips' own
    // alex.pth for the linear layers, a PyTorch pickle (tools/make_lpips_pth_fixture.py).
    let mut trunk: HashMap<String, Tensor> = tensors
        .iter()
        .filter(|(k, _)| k.starts_with("features."))
        .map(|(k, t)| (format!("module.{k}"), t.clone()))
        .collect();
    trunk.insert(
        "module.classifier.1.weight".into(),
        Tensor::zeros((4, 4), DType::F32, &Device::Cpu).unwrap(),
    );
    let trunk_file = dir.join("alexnet_trunk.safetensors");
    candle_core::safetensors::save(&trunk, &trunk_file).unwrap();
    let lin_pth = fixture("lpips_lin.pth");

    let a = Tensor::rand(0f32, 1., (2, 3, 64, 64), &Device::Cpu).unwrap();
    let b = Tensor::rand(0f32, 1., (2, 3, 64, 64), &Device::Cpu).unwrap();
    let want = reference.distance(&a, &b).unwrap();
    for (name, model) in [
        ("lpips state dict", Lpips::load(&package_file, &Device::Cpu).unwrap()),
        (
            "torchvision trunk + alex.pth",
            Lpips::load_files(&[trunk_file.as_path(), lin_pth.as_path()], &Device::Cpu).unwrap(),
        ),
    ] {
        assert_eq!(model.distance(&a, &b).unwrap(), want, "{name}");
    }
    // Two files with the same key: refused, naming both.
    let e = format!(
        "{:#}",
        Lpips::load_files(&[canonical.as_path(), package_file.as_path()], &Device::Cpu).unwrap_err()
    );
    assert!(e.contains("is in both"), "{e}");
    // The trunk alone: the missing linear layers are named.
    let e = format!("{:#}", Lpips::load(&trunk_file, &Device::Cpu).unwrap_err());
    assert!(e.contains("lin0.model.1.weight"), "{e}");
}

#[test]
fn score_reproduces_scikit_image_and_lpips_on_photographs() {
    // tests/fixtures/score (tools/make_score_fixture.py): scikit-image's photographs against JPEG and
    // blurred-shifted versions, as PNG; references from scikit-image and the lpips package.
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/score");
    let refs: Value = serde_json::from_str(&std::fs::read_to_string(dir.join("references.json")).unwrap()).unwrap();
    let json = Path::new(env!("CARGO_TARGET_TMPDIR")).join("score-photographs.json");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_surgwam"))
        .arg("score")
        .arg(dir.join("pred"))
        .arg(dir.join("truth"))
        .arg("--lpips")
        .arg(fixture("lpips_alex_random.safetensors"))
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let got: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let pairs = got["pairs"].as_array().unwrap();
    let want = refs["pairs"].as_array().unwrap();
    assert_eq!(pairs.len(), want.len());
    let mut worst = 0f64;
    for r in want {
        let name = r["name"].as_str().unwrap();
        let p = pairs
            .iter()
            .find(|p| p["prediction"].as_str().unwrap().ends_with(name))
            .unwrap_or_else(|| panic!("{name} not scored"));
        for (ours, theirs) in [
            (&p["psnr"], &r["psnr"]),
            (&p["ssim"]["wang"], &r["ssim_wang"]),
            (&p["ssim"]["skimage-default"], &r["ssim_skimage_default"]),
            (&p["ssim"]["global"], &r["ssim_global"]),
            (&p["ssim"]["global-pooled"], &r["ssim_global_pooled"]),
            (&p["lpips"], &r["lpips"]),
        ] {
            let (a, b) = (ours.as_f64().unwrap(), theirs.as_f64().unwrap());
            worst = worst.max((a - b).abs());
            assert!((a - b).abs() <= 1e-5, "{name}: {a} against the reference {b}");
        }
    }
    println!("worst difference to scikit-image / lpips: {worst:.2e}");
}

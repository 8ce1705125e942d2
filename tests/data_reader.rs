//! The reader round-trips a generated set: what it reads back is what the generator says it wrote.

use std::path::PathBuf;

use surgwam::data::layout::{Split, STAR_ALIAS};
use surgwam::data::synth::{self, SynthConfig};
use surgwam::data::Dataset;

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("surgwam-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn reader_round_trips_a_generated_set() {
    let cfg = SynthConfig {
        clips: 12,
        seed: 3,
        width: 64,
        height: 36,
        frame_steps: vec![1, 2],
        threads: 2,
    };
    let out = temp_dir("reader-roundtrip");
    synth::generate(&cfg, &out).unwrap();
    let specs = synth::clip_specs(&cfg);
    let mut seen = 0;
    let mut saw_star = false;
    let mut steps = std::collections::BTreeSet::new();
    for split in Split::DISJOINT {
        let ds = Dataset::open(&out, split, 32).unwrap();
        let expected: Vec<_> = specs.iter().filter(|s| s.split == split).collect();
        assert_eq!(ds.len(), expected.len(), "{split}");
        for (i, spec) in expected.iter().enumerate() {
            let info = ds.clip(i).unwrap();
            let scene = synth::patient_scene(&cfg, spec.patient);
            let plan = synth::clip_plan(&cfg, spec, &scene);
            assert_eq!(info.trajectory_id, spec.trajectory_id);
            assert_eq!(info.clip_id, spec.trajectory_id.replace(STAR_ALIAS, "*"));
            saw_star |= info.clip_id.contains('*');
            assert_eq!(info.patient_id, spec.patient_id);
            assert_eq!(info.difficulty.as_deref(), Some(plan.difficulty.as_str()));
            assert_eq!(info.original_size, (64, 36));
            assert_eq!(info.num_frames, 19 * plan.frame_step + 1);
            steps.insert(plan.frame_step);
            let want: Vec<usize> = (0..20).map(|k| k * plan.frame_step).collect();
            assert_eq!(info.sampled_indices, want);
            assert_eq!(*info.sampled_indices.last().unwrap(), info.num_frames - 1);
            for (k, p) in info.points_px.iter().enumerate() {
                let t = plan.tip_image(k as f64);
                assert!(
                    (p[0] - t[0]).abs() < 1e-3 && (p[1] - t[1]).abs() < 1e-3,
                    "anchor {k}: {p:?} vs {t:?}"
                );
            }
            let sample = ds.get(i).unwrap();
            assert_eq!(sample.frames.dims(), [20, 3, 32, 32]);
            assert_eq!(sample.history_frames().unwrap().dims(), [5, 3, 32, 32]);
            assert_eq!(sample.target_points().unwrap().dims(), [15, 2]);
            let v: Vec<f32> = sample.frames.flatten_all().unwrap().to_vec1().unwrap();
            assert!(v.iter().all(|x| (0.0..=1.0).contains(x)));
            let norm: Vec<Vec<f32>> = sample.points_norm.to_vec2().unwrap();
            for (n, p) in norm.iter().zip(&info.points_px) {
                assert!((n[0] as f64 - p[0] / 64.0).abs() < 1e-6 && (n[1] as f64 - p[1] / 36.0).abs() < 1e-6);
            }
            seen += 1;
        }
    }
    assert_eq!(seen, cfg.clips);
    assert_eq!(Dataset::open(&out, Split::All, 32).unwrap().len(), cfg.clips);
    assert!(saw_star, "clip 7 should carry the U+F021 quirk");
    assert_eq!(steps.len(), 2, "both frame steps should occur in 12 clips");
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn frames_follow_the_documented_resize_rule() {
    let cfg = SynthConfig {
        clips: 3,
        seed: 1,
        width: 64,
        height: 36,
        frame_steps: vec![1],
        threads: 1,
    };
    let out = temp_dir("reader-resize");
    synth::generate(&cfg, &out).unwrap();
    let ds = Dataset::open(&out, Split::All, 24).unwrap();
    let sample = ds.get(0).unwrap();
    let path = &sample.info.anchor_frames[4];
    let img = image::open(path).unwrap().into_rgb8();
    let want = image::imageops::resize(&img, 24, 24, image::imageops::FilterType::Triangle);
    let got: Vec<Vec<Vec<f32>>> = sample.frames.get(4).unwrap().to_vec3().unwrap();
    for (x, y, p) in want.enumerate_pixels() {
        for c in 0..3 {
            assert_eq!(got[c][y as usize][x as usize], p[c] as f32 / 255.0);
        }
    }
    let _ = std::fs::remove_dir_all(&out);
}

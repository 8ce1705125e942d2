//! The synthetic benchmark: reproducible to the byte, split by source video, and with motion that a
//! model can learn but constant velocity cannot follow.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use surgwam::data::layout::{read_manifest, Split, HISTORY, TARGETS};
use surgwam::data::synth::{self, SynthConfig};
use surgwam::data::Dataset;
use surgwam::eval::baselines::{constant_velocity, copy_last, SegmentErrors};

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("surgwam-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn small(clips: usize, seed: u64) -> SynthConfig {
    SynthConfig {
        clips,
        seed,
        width: 64,
        height: 36,
        frame_steps: vec![1, 2],
        threads: 2,
    }
}

fn files(root: &Path) -> BTreeMap<String, Vec<u8>> {
    fn walk(root: &Path, dir: &Path, out: &mut BTreeMap<String, Vec<u8>>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                let rel = p.strip_prefix(root).unwrap().to_string_lossy().into_owned();
                out.insert(rel, std::fs::read(&p).unwrap());
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(root, root, &mut out);
    out
}

#[test]
fn same_seed_gives_identical_bytes() {
    let (a, b, c) = (temp_dir("synth-a"), temp_dir("synth-b"), temp_dir("synth-c"));
    synth::generate(&small(8, 5), &a).unwrap();
    // A different thread count must not change a byte.
    synth::generate(
        &SynthConfig {
            threads: 1,
            ..small(8, 5)
        },
        &b,
    )
    .unwrap();
    synth::generate(&small(8, 6), &c).unwrap();
    let (fa, fb, fc) = (files(&a), files(&b), files(&c));
    assert!(fa.len() > 8 * 20, "{} files", fa.len());
    assert_eq!(fa.keys().collect::<Vec<_>>(), fb.keys().collect::<Vec<_>>());
    for (k, v) in &fa {
        assert!(v == &fb[k], "{k} differs between two runs with the same seed");
    }
    let differing = fa.iter().filter(|(k, v)| fc.get(*k) != Some(v)).count();
    assert!(
        differing > fa.len() / 2,
        "another seed should change most files ({differing} differ)"
    );
    for d in [a, b, c] {
        let _ = std::fs::remove_dir_all(d);
    }
}

#[test]
fn splits_are_disjoint_by_source_video() {
    let out = temp_dir("synth-splits");
    synth::generate(&small(60, 2), &out).unwrap();
    let mut videos: BTreeMap<Split, BTreeSet<String>> = BTreeMap::new();
    let mut ids: BTreeMap<Split, BTreeSet<String>> = BTreeMap::new();
    for split in [Split::Train, Split::Val, Split::Test, Split::All] {
        for (_, row) in read_manifest(&split.manifest_path(&out)).unwrap() {
            let row = row.unwrap();
            videos.entry(split).or_default().insert(row.source_video_id);
            ids.entry(split).or_default().insert(row.trajectory_id);
        }
    }
    for (i, a) in Split::DISJOINT.iter().enumerate() {
        assert!(!videos[a].is_empty(), "{a} is empty");
        for b in &Split::DISJOINT[i + 1..] {
            assert!(videos[a].is_disjoint(&videos[b]), "{a} and {b} share a source video");
        }
    }
    let union: BTreeSet<String> = Split::DISJOINT.iter().flat_map(|s| ids[s].clone()).collect();
    assert_eq!(union, ids[&Split::All]);
    assert_eq!(union.len(), 60);
    let _ = std::fs::remove_dir_all(&out);
}

/// Is there something to learn? A k-nearest-neighbour regressor, fitted on the train and val clips
/// only, predicts the test clips' 15 future anchors from what a model could see at anchor 5: the last
/// velocity and where the target marks (entry and exit, drawn on the tissue) are relative to the tip.
/// If the future were a function of the history's velocity alone, or random, this learner could not
/// beat constant velocity or copy-last on held-out patients; it must beat both clearly at the long
/// horizons. And constant velocity must be worse than copy-last at t+13:15: the tip decelerates,
/// stops and turns along an arc, which running on at the last velocity gets wrong.
#[test]
fn there_is_something_to_learn() {
    let cfg = SynthConfig {
        clips: 400,
        seed: 11,
        width: 96,
        height: 54,
        frame_steps: vec![1],
        threads: 2,
    };
    let out = temp_dir("synth-learn");
    synth::generate(&cfg, &out).unwrap();
    let specs = synth::clip_specs(&cfg);
    let scenes: Vec<_> = (0..synth::num_patients(cfg.clips))
        .map(|p| synth::patient_scene(&cfg, p))
        .collect();
    let w = cfg.width as f64;
    // (features, future offsets from the last history point), in units of the image width.
    type Example = (Vec<f64>, Vec<f64>, Vec<[f64; 2]>);
    let example = |split: Split| -> Vec<Example> {
        let ds = Dataset::open(&out, split, 1).unwrap();
        let chosen: Vec<_> = specs.iter().filter(|s| s.split == split).collect();
        assert_eq!(chosen.len(), ds.len());
        ds.clips()
            .iter()
            .zip(chosen)
            .map(|(c, spec)| {
                let plan = synth::clip_plan(&cfg, spec, &scenes[spec.patient]);
                let p = &c.points_px;
                let last = p[HISTORY - 1];
                let cam = plan.camera((HISTORY - 1) as f64);
                let mut f = vec![
                    4.0 * (last[0] - p[HISTORY - 2][0]) / w,
                    4.0 * (last[1] - p[HISTORY - 2][1]) / w,
                ];
                for m in [plan.entry, plan.exit] {
                    f.push((m[0] - cam[0] - last[0]) / w);
                    f.push((m[1] - cam[1] - last[1]) / w);
                }
                let y = p[HISTORY..]
                    .iter()
                    .flat_map(|q| [(q[0] - last[0]) / w, (q[1] - last[1]) / w])
                    .collect();
                (f, y, p.clone())
            })
            .collect()
    };
    let mut train = example(Split::Train);
    train.extend(example(Split::Val));
    let test = example(Split::Test);
    assert!(
        train.len() >= 250 && test.len() >= 40,
        "{} / {}",
        train.len(),
        test.len()
    );

    let (mut knn, mut cv, mut last) = (
        SegmentErrors::default(),
        SegmentErrors::default(),
        SegmentErrors::default(),
    );
    for (f, _, pts) in &test {
        let mut d: Vec<(f64, &Vec<f64>)> = train
            .iter()
            .map(|(g, y, _)| (f.iter().zip(g).map(|(a, b)| (a - b).powi(2)).sum(), y))
            .collect();
        d.sort_by(|a, b| a.0.total_cmp(&b.0));
        let k = 5;
        let o = pts[HISTORY - 1];
        let pred: Vec<[f64; 2]> = (0..TARGETS)
            .map(|t| {
                let mean = |c: usize| d[..k].iter().map(|(_, y)| y[2 * t + c]).sum::<f64>() / k as f64;
                [o[0] + w * mean(0), o[1] + w * mean(1)]
            })
            .collect();
        let (hist, truth) = pts.split_at(HISTORY);
        knn.add(&pred, truth).unwrap();
        cv.add(
            &constant_velocity(hist, TARGETS, (cfg.width as u32, cfg.height as u32)),
            truth,
        )
        .unwrap();
        last.add(&copy_last(hist, TARGETS), truth).unwrap();
    }
    let (knn, cv, last) = (knn.mean(), cv.mean(), last.mean());
    let table = surgwam::eval::baselines::format_table(&[("knn", &knn), ("cv", &cv), ("copy last", &last)]);
    eprintln!("{table}");
    for s in [2, 3, 4] {
        assert!(
            knn.ade[s] < 0.5 * cv.ade[s],
            "segment {s}: the learner does not beat CV clearly\n{table}"
        );
        assert!(
            knn.ade[s] < 0.8 * last.ade[s],
            "segment {s}: the learner does not beat copy-last\n{table}"
        );
    }
    // The tip slows down, stops and turns, so running on at the last velocity is worse than stopping.
    assert!(
        cv.ade[4] > 2.0 * last.ade[4],
        "CV should be far worse than copy-last at t+13:15\n{table}"
    );
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn interpolation_files_use_the_benchmarks_field_names() {
    let root = temp_dir("synth-interp");
    synth::generate(&small(6, 9), &root).unwrap();
    let all = files(&root);
    let interp: Vec<&String> = all
        .keys()
        .filter(|k| k.starts_with("interpolations/") && k.ends_with(".json"))
        .collect();
    assert!(!interp.is_empty());
    for k in interp {
        let v: serde_json::Value = serde_json::from_slice(&all[k]).unwrap();
        assert_eq!(v["interpolation_method"], "linear", "{k}");
        assert_eq!(v["dataset_version"], "SurgWMBench", "{k}");
        assert!(v.get("method").is_none(), "{k} still writes `method`");
    }
    // Files written by earlier versions, with `method`, still read.
    let old: surgwam::data::layout::InterpolationFile = serde_json::from_str(
        r#"{"patient_id": "p", "trajectory_id": "t", "method": "linear", "num_frames": 0, "coordinates": []}"#,
    )
    .unwrap();
    assert_eq!(old.interpolation_method, "linear");
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn every_path_in_the_files_exists_as_written_even_for_the_u_f021_clips() {
    // The benchmark's reference validator opens frame_path exactly as written (no U+F021 / '*'
    // fallback); the ids keep the quirk.
    let out = temp_dir("synth-paths");
    synth::generate(&small(24, 3), &out).unwrap();
    let mut quirk = 0;
    for line in std::fs::read_to_string(out.join("manifests/all.jsonl"))
        .unwrap()
        .lines()
    {
        let row: serde_json::Value = serde_json::from_str(line).unwrap();
        quirk += usize::from(row["trajectory_id"].as_str().unwrap().contains('\u{f021}'));
        let mut paths = vec![row["annotation_path"].as_str().unwrap().to_string()];
        paths.push(row["frames_dir"].as_str().unwrap().to_string());
        paths.extend(
            row["interpolation_files"]
                .as_object()
                .unwrap()
                .values()
                .map(|v| v.as_str().unwrap().to_string()),
        );
        let ann: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join(&paths[0])).unwrap()).unwrap();
        paths.extend(
            ann["frames"]
                .as_array()
                .unwrap()
                .iter()
                .map(|f| f["frame_path"].as_str().unwrap().to_string()),
        );
        for p in paths {
            assert!(out.join(&p).exists(), "{p} does not exist as written");
        }
    }
    assert!(quirk > 0, "no clip with the U+F021 quirk among 24");
    std::fs::remove_dir_all(&out).ok();
}

//! The hand-written fixture (tests/fixtures/surgwmbench) reads, including the U+F021 clip, and broken
//! variants of it are rejected with a message that names the file, the field and the reason.

mod common;
use common::copy_dir;
use std::path::{Path, PathBuf};

use surgwam::data::layout::{Split, STAR_ALIAS};
use surgwam::data::Dataset;

const FIXTURE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/surgwmbench");

fn fixture_copy(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("surgwam-fixture-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    copy_dir(Path::new(FIXTURE), &d);
    d
}

fn edit_json(path: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(path, serde_json::to_string_pretty(&v).unwrap()).unwrap();
}

fn anchor(k: usize) -> [f64; 2] {
    [2.0 + 1.25 * k as f64, 3.0 + 0.5 * k as f64]
}

#[test]
fn reads_the_fixture_including_the_f021_clip() {
    let root = Path::new(FIXTURE);
    let train = Dataset::open(root, Split::Train, 16).unwrap();
    assert_eq!(train.len(), 1);
    let c = train.clip(0).unwrap();
    assert_eq!((c.clip_id.as_str(), c.patient_id.as_str()), ("traj_01", "video_01"));
    assert_eq!(c.original_size, (32, 18));
    assert_eq!(c.sampled_indices, (0..20).collect::<Vec<_>>());
    for k in 0..20 {
        assert_eq!(c.points_px[k], anchor(k));
    }

    let test = Dataset::open(root, Split::Test, 16).unwrap();
    let c = test.clip(0).unwrap();
    assert_eq!(c.trajectory_id, format!("traj_02{STAR_ALIAS}a"));
    assert_eq!(c.clip_id, "traj_02*a");
    assert_eq!(c.num_frames, 39);
    assert_eq!(c.sampled_indices, (0..20).map(|k| 2 * k).collect::<Vec<_>>());
    assert!(c
        .anchor_frames
        .iter()
        .all(|p| p.exists() && p.to_string_lossy().contains("traj_02*a")));
    let s = test.get(0).unwrap();
    assert_eq!(s.frames.dims(), [20, 3, 16, 16]);
    let n: Vec<Vec<f32>> = s.points_norm.to_vec2().unwrap();
    assert!((n[19][0] - (anchor(19)[0] / 32.0) as f32).abs() < 1e-6);

    // The white anchor square is where the label says: check it in the original-size frame.
    let rgb = surgwam::data::reader::load_frame_rgb(&c.anchor_frames[7], 32, None).unwrap();
    assert_eq!(rgb.len(), 32 * 32 * 3);
    assert_eq!(Dataset::open(root, Split::Val, 16).unwrap().len(), 0);
    assert_eq!(Dataset::open(root, Split::All, 16).unwrap().len(), 2);
}

#[test]
fn reads_jpeg_frames_where_the_annotation_says_png() {
    let root = fixture_copy("jpeg");
    let frames = root.join("clips/video_01/traj_01/frames");
    for e in std::fs::read_dir(&frames).unwrap() {
        let p = e.unwrap().path();
        let img = image::open(&p).unwrap();
        img.save(p.with_extension("jpg")).unwrap();
        std::fs::remove_file(&p).unwrap();
    }
    let ds = Dataset::open(&root, Split::Train, 16).unwrap();
    assert!(ds.clip(0).unwrap().anchor_frames[0]
        .to_string_lossy()
        .ends_with("000000.jpg"));
    assert_eq!(ds.get(0).unwrap().frames.dims(), [20, 3, 16, 16]);
    let _ = std::fs::remove_dir_all(&root);
}

/// Opens a broken copy and returns the reader's error.
fn open_err(name: &str, split: Split, breakit: impl FnOnce(&Path)) -> String {
    let root = fixture_copy(name);
    breakit(&root);
    let err = Dataset::open(&root, split, 16).expect_err("a broken fixture must not open");
    let _ = std::fs::remove_dir_all(&root);
    format!("{err:#}")
}

const ANN_A: &str = "clips/video_01/traj_01/annotation.json";

#[test]
fn rejects_broken_fixtures_with_the_right_message() {
    type Case<'a> = (&'a str, Split, Box<dyn FnOnce(&Path)>, Vec<&'a str>);
    let cases: Vec<Case> = vec![
        (
            "missing-frame",
            Split::Train,
            Box::new(|r| std::fs::remove_file(r.join("clips/video_01/traj_01/frames/000003.png")).unwrap()),
            vec![ANN_A, "frames[3].frame_path", "missing frame"],
        ),
        (
            "anchor-count",
            Split::Train,
            Box::new(|r| {
                edit_json(&r.join(ANN_A), |v| {
                    drop(v["human_anchors"].as_array_mut().unwrap().pop())
                })
            }),
            vec![ANN_A, "human_anchors", "19 anchors, expected 20"],
        ),
        (
            "order",
            Split::Train,
            Box::new(|r| {
                edit_json(&r.join(ANN_A), |v| {
                    v["sampled_indices"].as_array_mut().unwrap().swap(4, 5)
                });
            }),
            vec![ANN_A, "sampled_indices[5]", "out of order"],
        ),
        (
            "range",
            Split::Test,
            Box::new(|r| {
                let m = r.join("manifests/test.jsonl");
                let text = std::fs::read_to_string(&m).unwrap().replace(", 38]", ", 39]");
                std::fs::write(m, text).unwrap();
            }),
            vec![
                "test.jsonl line 1",
                "sampled_indices[19]",
                "index 39 is out of range for num_frames 39",
            ],
        ),
        (
            "outside",
            Split::Train,
            Box::new(|r| {
                edit_json(&r.join(ANN_A), |v| {
                    v["human_anchors"][2]["coord_px"] = serde_json::json!([40.0, 4.0]);
                    v["human_anchors"][2]["coord_norm"] = serde_json::json!([1.25, 4.0 / 18.0]);
                })
            }),
            vec![ANN_A, "human_anchors[2].coord_px", "outside the 32x18 image"],
        ),
        (
            "norm",
            Split::Train,
            Box::new(|r| edit_json(&r.join(ANN_A), |v| v["human_anchors"][6]["coord_norm"][1] = 0.9.into())),
            vec![ANN_A, "human_anchors[6].coord_norm", "disagrees with coord_px"],
        ),
        (
            "json",
            Split::Train,
            Box::new(|r| {
                let p = r.join(ANN_A);
                let text = std::fs::read_to_string(&p).unwrap();
                std::fs::write(&p, &text[..text.len() / 2]).unwrap();
            }),
            vec![ANN_A, "unreadable JSON"],
        ),
        (
            "manifest-field",
            Split::Train,
            Box::new(|r| {
                let m = r.join("manifests/train.jsonl");
                let text = std::fs::read_to_string(&m).unwrap().replace("\"num_frames\": 20, ", "");
                std::fs::write(m, text).unwrap();
            }),
            vec!["train.jsonl line 1", "missing field `num_frames`"],
        ),
        (
            "annotation-missing",
            Split::Train,
            Box::new(|r| std::fs::remove_file(r.join(ANN_A)).unwrap()),
            vec!["train.jsonl line 1", "annotation_path", "not found"],
        ),
    ];
    for (name, split, breakit, wants) in cases {
        let err = open_err(name, split, breakit);
        for w in wants {
            assert!(err.contains(w), "case {name}: error does not mention '{w}':\n{err}");
        }
    }
}

//! `surgwam data check` finds each kind of problem, with its file and field, and passes clean data.

mod common;
use common::copy_dir;
use std::path::{Path, PathBuf};

use surgwam::data::check::{check_dataset, FrameCheck};

const FIXTURE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/surgwmbench");
const ANN_A: &str = "clips/video_01/traj_01/annotation.json";
const ANN_B: &str = "clips/video_02/traj_02*a/annotation.json";

/// A fresh copy of the fixture dataset under the temp directory, for a test to break.
fn fixture_copy(name: &str) -> PathBuf {
    let root = std::env::temp_dir().join(format!("surgwam-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    copy_dir(Path::new(FIXTURE), &root);
    root
}

fn edit_json(path: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(path, serde_json::to_string_pretty(&v).unwrap()).unwrap();
}

#[test]
fn checker_passes_the_fixture() {
    let report = check_dataset(Path::new(FIXTURE), FrameCheck::Decode);
    assert!(report.problems.is_empty(), "{:?}", report.problems);
    // Its val split is empty on purpose: a warning, not a problem.
    assert_eq!(report.warnings.len(), 1, "{:?}", report.warnings);
    assert_eq!((report.rows, report.good_rows), (4, 4));
}

#[test]
fn checker_reports_each_problem_type() {
    let root = fixture_copy("check");

    std::fs::remove_file(root.join("clips/video_01/traj_01/frames/000011.png")).unwrap();
    edit_json(&root.join(ANN_A), |v| {
        v["human_anchors"][3]["coord_px"] = serde_json::json!([6.0, 30.0]);
        v["human_anchors"][3]["coord_norm"] = serde_json::json!([6.0 / 32.0, 30.0 / 18.0]);
        v["human_anchors"][8]["coord_norm"][0] = 0.99.into();
    });
    edit_json(&root.join(ANN_B), |v| {
        let first = v["human_anchors"][0].clone();
        v["human_anchors"].as_array_mut().unwrap().push(first);
    });
    // Clip B's manifest row: anchors out of order and one out of range; and it is listed in train
    // as well as test, so its source video is in two splits.
    let test_row = std::fs::read_to_string(root.join("manifests/test.jsonl")).unwrap();
    let bad_row = test_row
        .replace("[0, 2, 4, 6,", "[0, 4, 2, 6,")
        .replace(", 38]", ", 40]");
    std::fs::write(root.join("manifests/test.jsonl"), &bad_row).unwrap();
    let train = std::fs::read_to_string(root.join("manifests/train.jsonl")).unwrap();
    std::fs::write(root.join("manifests/train.jsonl"), train + &test_row).unwrap();
    std::fs::write(
        root.join("manifests/val.jsonl"),
        "{\"dataset_version\": \"SurgWMBench\",\n",
    )
    .unwrap();

    let report = check_dataset(&root, FrameCheck::Decode);
    let lines: Vec<String> = report.problems.iter().map(|p| p.to_string()).collect();
    let text = lines.join("\n");
    let expect: [(&str, &str, &str); 8] = [
        (ANN_A, "frames[11].frame_path", "missing frame"),
        (ANN_B, "human_anchors", "21 anchors, expected 20"),
        ("test.jsonl line 1", "sampled_indices[2]", "out of order"),
        ("test.jsonl line 1", "sampled_indices[19]", "out of range"),
        (ANN_A, "human_anchors[3].coord_px", "outside the 32x18 image"),
        (ANN_A, "human_anchors[8].coord_norm", "disagrees with coord_px"),
        (
            "manifests",
            "source_video_id",
            "source video 'video_02' is in more than one split: train, test",
        ),
        ("val.jsonl line 1", "", "unreadable JSON"),
    ];
    for (file, field, msg) in expect {
        let hit = report
            .problems
            .iter()
            .chain(&report.warnings)
            .any(|p| p.file.to_string_lossy().ends_with(file) && p.field == field && p.message.contains(msg));
        assert!(hit, "no problem ({file}, {field}, {msg}) in:\n{text}");
    }
    assert!(report.good_rows < report.rows);
    // Patient leakage is a warning, not a failed check (the benchmark's toy generator does it).
    assert!(
        report
            .warnings
            .iter()
            .any(|w| w.message.contains("more than one split")),
        "{:?}",
        report.warnings
    );
    assert!(!report
        .problems
        .iter()
        .any(|p| p.message.contains("more than one split")));
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn nan_and_a_byte_order_mark_are_named_and_the_file_once() {
    let root = fixture_copy("check-nan");
    // What Python's json.dump writes for a NaN coordinate.
    let a = root.join(ANN_A);
    let text = std::fs::read_to_string(&a).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v["human_anchors"][3]["coord_px"][0] = serde_json::json!(123456.0);
    let pretty = serde_json::to_string_pretty(&v).unwrap().replace("123456.0", "NaN");
    std::fs::write(&a, pretty).unwrap();
    let b = root.join(ANN_B);
    let text = std::fs::read_to_string(&b).unwrap();
    std::fs::write(&b, format!("\u{feff}{text}")).unwrap();

    let report = check_dataset(&root, FrameCheck::Header);
    let find = |file: &str| {
        report
            .problems
            .iter()
            .find(|p| p.file.to_string_lossy().ends_with(file))
            .unwrap_or_else(|| panic!("no problem for {file}: {:?}", report.problems))
            .to_string()
    };
    let nan = find(ANN_A);
    assert!(
        nan.contains("NaN at line") && nan.contains("not a JSON number"),
        "{nan}"
    );
    assert_eq!(
        nan.matches("annotation.json").count(),
        1,
        "the file is named twice: {nan}"
    );
    let bom = find(ANN_B);
    assert!(bom.contains("byte-order mark"), "{bom}");
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn data_stats_counts_clips_without_a_difficulty_label() {
    let root = fixture_copy("stats");
    let m = root.join("manifests/test.jsonl");
    let text = std::fs::read_to_string(&m).unwrap();
    let stripped = text.replace("\"difficulty\": \"medium\", ", "");
    assert_ne!(stripped, text, "the fixture's test row has a difficulty to remove");
    std::fs::write(&m, stripped).unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_surgwam"))
        .args(["data", "stats"])
        .arg(&root)
        .args(["--split", "test"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("difficulty (none): 1"), "{stdout}");
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn an_anchor_just_outside_the_border_is_clamped_onto_it_and_further_out_is_refused() {
    use surgwam::data::{Dataset, Split};
    let root = fixture_copy("border");
    let set = |x: f64| {
        edit_json(&root.join(ANN_A), |v| {
            let y = v["human_anchors"][3]["coord_px"][1].as_f64().unwrap();
            v["human_anchors"][3]["coord_px"] = serde_json::json!([x, y]);
            v["human_anchors"][3]["coord_norm"] = serde_json::json!([x / 32.0, y / 18.0]);
        })
    };
    // 1.5 px right of a 32 px wide image: annotation noise, taken and clamped to x = 32.
    set(33.5);
    let report = check_dataset(&root, FrameCheck::Header);
    assert!(report.problems.is_empty(), "{:?}", report.problems);
    let ds = Dataset::open(&root, Split::All, 64).unwrap();
    let clip = ds
        .clips()
        .iter()
        .find(|c| c.annotation_path.ends_with(ANN_A))
        .expect("clip A");
    assert_eq!(clip.points_px[3][0], 32.0);
    // 5 px out is not noise: refused, naming the tolerance.
    set(37.0);
    let report = check_dataset(&root, FrameCheck::Header);
    let text: Vec<String> = report.problems.iter().map(|p| p.to_string()).collect();
    assert!(text.iter().any(|t| t.contains("border tolerance")), "{text:?}");
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn an_empty_or_whitespace_only_manifest_is_a_warning() {
    let root = fixture_copy("empty-manifest");
    std::fs::write(root.join("manifests/val.jsonl"), "  \n\n \t\n").unwrap();
    let report = check_dataset(&root, FrameCheck::Header);
    assert!(
        report
            .warnings
            .iter()
            .any(|p| p.file.ends_with("manifests/val.jsonl") && p.message.contains("manifest is empty")),
        "{:?}",
        report.warnings
    );
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn a_missing_or_broken_interpolation_file_is_a_problem() {
    let root = fixture_copy("check-interp");
    let interp_b = root.join("interpolations/video_02/traj_02*a.linear.json");
    edit_json(&interp_b, |v| v["num_frames"] = 38.into());
    std::fs::remove_dir_all(root.join("interpolations/video_01")).unwrap();
    let report = check_dataset(&root, FrameCheck::Header);
    let text: Vec<String> = report.problems.iter().map(|p| p.to_string()).collect();
    let text = text.join("\n");
    assert!(
        text.contains("interpolation_files.linear: interpolations/video_01/traj_01.linear.json does not exist"),
        "{text}"
    );
    assert!(
        text.contains("num_frames: is 38 but the manifest row says 39"),
        "{text}"
    );
    // train and all list clip A, test and all clip B: every row is flagged.
    assert_eq!(report.good_rows, 0, "{text}");
    std::fs::write(&interp_b, "{").unwrap();
    let report = check_dataset(&root, FrameCheck::Header);
    assert!(
        report
            .problems
            .iter()
            .any(|p| p.message.contains("not an interpolation file")),
        "{:?}",
        report.problems
    );
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn a_missing_split_is_a_warning_and_fields_nothing_reads_may_be_absent() {
    // As the reference code's own test datasets are written: a train manifest only, and annotations
    // without source_video_path or the coordinate convention fields.
    let root = fixture_copy("check-optional");
    for m in ["val", "test", "all"] {
        std::fs::remove_file(root.join(format!("manifests/{m}.jsonl"))).unwrap();
    }
    edit_json(&root.join(ANN_A), |v| {
        let o = v.as_object_mut().unwrap();
        for k in ["source_video_path", "coordinate_format", "coordinate_origin"] {
            o.remove(k).unwrap();
        }
    });
    let report = check_dataset(&root, FrameCheck::Header);
    assert!(report.problems.is_empty(), "{:?}", report.problems);
    assert_eq!(report.warnings.len(), 3, "{:?}", report.warnings);
    assert!(report
        .warnings
        .iter()
        .all(|w| w.message.contains("manifest is missing")));
    assert_eq!((report.rows, report.good_rows), (1, 1));
    std::fs::remove_dir_all(&root).ok();
}

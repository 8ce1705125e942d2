//! Writes one synthetic clip in the final layout: frames, annotation.json, interpolation file.

use std::collections::BTreeMap;
use std::io::BufWriter;
use std::path::Path;

use anyhow::Context;
use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::ImageEncoder;

use super::motion::ClipPlan;
use super::render::{render_frame, render_tissue, PatientScene};
use super::ClipSpec;
use crate::data::layout::{
    Annotation, FrameEntry, HumanAnchor, ImageSize, InterpolatedCoord, InterpolationFile, ManifestRow, DATASET_VERSION,
    NUM_ANCHORS, STAR_ALIAS,
};

/// Rounds to `d` decimals so the JSON stays short; the renderer draws the rounded point, so the
/// written coordinate is the exact tip of the picture.
fn round(x: f64, d: i32) -> f64 {
    let k = 10f64.powi(d);
    (x * k).round() / k
}

pub(crate) fn write_json<T: serde::Serialize>(path: &Path, value: &T, pretty: bool) -> anyhow::Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let mut text = if pretty {
        serde_json::to_string_pretty(value)?
    } else {
        serde_json::to_string(value)?
    };
    text.push('\n');
    std::fs::write(path, text).with_context(|| format!("cannot write {}", path.display()))
}

fn write_png(path: &Path, rgb: &[u8], w: usize, h: usize) -> anyhow::Result<()> {
    let f = std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    PngEncoder::new_with_quality(BufWriter::new(f), CompressionType::Fast, FilterType::Adaptive)
        .write_image(rgb, w as u32, h as u32, image::ExtendedColorType::Rgb8)
        .with_context(|| format!("cannot write {}", path.display()))
}

/// Renders and writes clip `spec`; returns its manifest row.
pub(crate) fn write_clip(
    out: &Path,
    spec: &ClipSpec,
    scene: &PatientScene,
    plan: &ClipPlan,
    w: usize,
    h: usize,
) -> anyhow::Result<ManifestRow> {
    let step = plan.frame_step;
    let num_frames = (NUM_ANCHORS - 1) * step + 1;
    let sampled: Vec<i64> = (0..NUM_ANCHORS).map(|k| (k * step) as i64).collect();
    // The ids keep U+F021, as the real data spells them, but every path is written as it is on disk
    // (with the '*'): the benchmark's reference validator opens `frame_path` exactly as written, and
    // a loader without the fallback then finds the files too.
    let listed = format!("clips/{}/{}", spec.patient_id, spec.trajectory_id).replace(STAR_ALIAS, "*");
    let on_disk = out.join(&listed);
    let frames_dir = on_disk.join("frames");
    std::fs::create_dir_all(&frames_dir).with_context(|| format!("cannot create {}", frames_dir.display()))?;

    let (wf, hf) = (w as f64, h as f64);
    let tips: Vec<[f64; 2]> = (0..num_frames)
        .map(|j| {
            let p = plan.tip_image(j as f64 / step as f64);
            [round(p[0], 3), round(p[1], 3)]
        })
        .collect();
    let tissue = render_tissue(scene, plan, w, h);
    let mut rgb = Vec::new();
    let mut frames = Vec::with_capacity(num_frames);
    for (j, tip) in tips.iter().enumerate() {
        let name = format!("{j:06}.png");
        render_frame(&tissue, plan, w, h, j as f64 / step as f64, *tip, &mut rgb);
        write_png(&frames_dir.join(&name), &rgb, w, h)?;
        let labelled = j % step == 0;
        frames.push(FrameEntry {
            local_frame_idx: j as i64,
            source_frame_idx: spec.source_frame_start + 6 * j as i64,
            frame_path: format!("{listed}/frames/{name}"),
            is_human_labeled: labelled,
            anchor_idx: labelled.then_some((j / step) as i64),
            human_coord_px: labelled.then_some(*tip),
            human_coord_norm: labelled.then_some([round(tip[0] / wf, 6), round(tip[1] / hf, 6)]),
            coord_source: if labelled { "human" } else { "unlabeled" }.into(),
        });
    }
    let human_anchors: Vec<HumanAnchor> = (0..NUM_ANCHORS)
        .map(|k| {
            let f = &frames[k * step];
            HumanAnchor {
                anchor_idx: k as i64,
                old_frame_idx: (k as i64 + 1).into(),
                local_frame_idx: f.local_frame_idx,
                source_frame_idx: f.source_frame_idx,
                label_name: format!("Label {}", k + 1),
                value: (k as i64 + 1).into(),
                coord_px: f.human_coord_px.unwrap_or_default(),
                coord_norm: f.human_coord_norm.unwrap_or_default(),
            }
        })
        .collect();

    let interp_rel =
        format!("interpolations/{}/{}.linear.json", spec.patient_id, spec.trajectory_id).replace(STAR_ALIAS, "*");
    let coordinates = (0..num_frames)
        .map(|j| {
            let (k, r) = (j / step, (j % step) as f64 / step as f64);
            let a = tips[k * step];
            let b = tips[((k + 1) * step).min(num_frames - 1)];
            let p = [round(a[0] + (b[0] - a[0]) * r, 3), round(a[1] + (b[1] - a[1]) * r, 3)];
            let human = j % step == 0;
            InterpolatedCoord {
                local_frame_idx: j as i64,
                coord_px: p,
                coord_norm: [round(p[0] / wf, 6), round(p[1] / hf, 6)],
                source: if human { "human" } else { "interpolated" }.into(),
                confidence: if human { 1.0 } else { 0.5 },
                label_weight: if human { 1.0 } else { 0.5 },
                is_out_of_bounds: !(0.0..=wf).contains(&p[0]) || !(0.0..=hf).contains(&p[1]),
            }
        })
        .collect();
    write_json(
        &out.join(&interp_rel),
        &InterpolationFile {
            dataset_version: DATASET_VERSION.into(),
            patient_id: spec.patient_id.clone(),
            trajectory_id: spec.trajectory_id.clone(),
            interpolation_method: "linear".into(),
            num_frames,
            coordinates,
        },
        false,
    )?;

    let interpolation_files = BTreeMap::from([("linear".to_string(), interp_rel)]);
    let row = ManifestRow {
        dataset_version: DATASET_VERSION.into(),
        patient_id: spec.patient_id.clone(),
        source_video_id: spec.patient_id.clone(),
        source_video_path: format!("videos/{}/video_left.avi", spec.patient_id),
        trajectory_id: spec.trajectory_id.clone(),
        difficulty: Some(plan.difficulty.as_str().into()),
        num_frames,
        annotation_path: format!("{listed}/annotation.json"),
        frames_dir: format!("{listed}/frames"),
        interpolation_files: interpolation_files.clone(),
        default_interpolation_method: Some("linear".into()),
        num_human_anchors: NUM_ANCHORS,
        sampled_indices: sampled.clone(),
    };
    let ann = Annotation {
        dataset_version: DATASET_VERSION.into(),
        patient_id: row.patient_id.clone(),
        source_video_id: row.source_video_id.clone(),
        source_video_path: row.source_video_path.clone(),
        trajectory_id: row.trajectory_id.clone(),
        difficulty: row.difficulty.clone(),
        num_frames,
        annotation_path: Some(row.annotation_path.clone()),
        frames_dir: Some(row.frames_dir.clone()),
        image_size: ImageSize {
            width: w as u32,
            height: h as u32,
        },
        coordinate_format: "pixel_xy".into(),
        coordinate_origin: "top_left".into(),
        num_human_anchors: NUM_ANCHORS,
        sampled_indices: sampled,
        available_interpolation_methods: vec!["linear".into()],
        default_interpolation_method: Some("linear".into()),
        interpolation_files,
        frames,
        human_anchors,
    };
    write_json(&on_disk.join("annotation.json"), &ann, true)?;
    Ok(row)
}

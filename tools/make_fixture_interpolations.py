"""Writes the linear interpolation files of the committed SurgWMBench-layout fixture
(tests/fixtures/surgwmbench/interpolations/): for each clip, every dense frame's point, linear in the
local frame index between the annotation's human anchors, in the benchmark's field names. Standard
library only.

    python3 tools/make_fixture_interpolations.py
"""
import json
from pathlib import Path

root = Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "surgwmbench"
for ann_path in sorted(root.glob("clips/*/*/annotation.json")):
    ann = json.loads(ann_path.read_text())
    w, h = ann["image_size"]["width"], ann["image_size"]["height"]
    anchors = sorted(ann["human_anchors"], key=lambda a: a["local_frame_idx"])
    coords = []
    for f in range(ann["num_frames"]):
        a = max((x for x in anchors if x["local_frame_idx"] <= f), key=lambda x: x["local_frame_idx"])
        b = min((x for x in anchors if x["local_frame_idx"] >= f), key=lambda x: x["local_frame_idx"])
        fa, fb = a["local_frame_idx"], b["local_frame_idx"]
        t = 0.0 if fb == fa else (f - fa) / (fb - fa)
        px = [a["coord_px"][i] + t * (b["coord_px"][i] - a["coord_px"][i]) for i in range(2)]
        human = f in (fa, fb) and (fa == f or fb == f)
        coords.append({
            "local_frame_idx": f,
            "coord_px": px,
            "coord_norm": [px[0] / w, px[1] / h],
            "source": "human" if human else "linear",
            "confidence": 1.0 if human else 0.5,
            "label_weight": 1.0 if human else 0.5,
            "is_out_of_bounds": False,
        })
    rel = ann["interpolation_files"]["linear"]
    # The directory on disk spells the U+F021 of the ids as '*', as the clip folders do.
    out = root / rel.replace("\uf021", "*")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({
        "dataset_version": ann["dataset_version"],
        "patient_id": ann["patient_id"],
        "trajectory_id": ann["trajectory_id"],
        "interpolation_method": "linear",
        "num_frames": ann["num_frames"],
        "coordinates": coords,
    }, indent=1) + "\n")
    print(f"wrote {out.relative_to(root)}: {len(coords)} frames")

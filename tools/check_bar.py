#!/usr/bin/env python3
"""Checks an evaluation's results.json against the world-model bar, segment by segment.

The bar a world model has to clear, in every segment t+1:3 ... t+13:15:
  chunked ADE < constant velocity, < copy-last and < the nearest-neighbour baseline;
  chunked ADE <= one-shot ADE;
  chunked SSIM > the last observed frame's SSIM;
  chunked PSNR > the decoded last latent's PSNR.

Usage: python3 tools/check_bar.py runs/eval-test/results.json
Prints one line per criterion and segment and exits 1 if any fails. Where results.json holds the
evaluation's paired comparisons (`paired_with_chunked`, docs/EVALUATION.md), each cell also gives the
mean per-clip difference, its 95% bootstrap interval over clips and whether it is resolved; the pass
or fail itself is always the cells' comparison, as the bar states it. Standard library only.
"""

import json
import sys

SEGMENTS = ["t+1:3", "t+4:6", "t+7:9", "t+10:12", "t+13:15"]


def main(path: str) -> int:
    with open(path) as f:
        results = json.load(f)
    seg = results["segments"]
    # The evaluation's paired comparisons (results.json "paired_with_chunked"), when it has them: each
    # cell then also says whether the difference is resolved over the split's clips.
    paired = {
        (c["row"], c["segment"]): c
        for c in results.get("paired_with_chunked", {}).get("comparisons", [])
    }
    neighbour = next((k for k in seg if "neighbour" in k), None)
    checks = [
        ("ADE", "ade_px", "constant_velocity", "<"),
        ("ADE", "ade_px", "copy_last", "<"),
        ("ADE", "ade_px", neighbour, "<"),
        ("ADE", "ade_px", "oneshot", "<="),
        ("SSIM", "ssim", "last_frame", ">"),
        ("PSNR", "psnr", "decoded_last_latent", ">"),
    ]
    failed = 0
    for label, metric, other, op in checks:
        if other is None or other not in seg or "chunked" not in seg:
            print(f"unavailable: chunked {label} {op} {other}: row missing from {path}")
            failed += 1
            continue
        cells = []
        for s in SEGMENTS:
            a, b = seg["chunked"][s].get(metric), seg[other][s].get(metric)
            if a is None or b is None:
                cells.append(f"{s} unavailable")
                failed += 1
                continue
            ok = {"<": a < b, "<=": a <= b, ">": a > b}[op]
            failed += not ok
            cell = f"{s} {a:.4g} vs {b:.4g} {'ok' if ok else 'FAIL'}"
            p = paired.get((other, s))
            if p is not None:
                lo, hi = p["interval95"]
                cell += f" (paired {p['chunked_minus_row']:+.3g} [{lo:+.3g}, {hi:+.3g}], {p['verdict']})"
            cells.append(cell)
        print(f"chunked {label} {op} {other}: " + "; ".join(cells))
    print("bar met" if failed == 0 else f"bar not met: {failed} failing cells")
    return 1 if failed else 0


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    sys.exit(main(sys.argv[1]))

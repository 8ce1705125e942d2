#!/usr/bin/env python3
"""Two bundles' forecasts on the same clips, paired clip by clip: the candidate-minus-shipped figure
of docs/ABLATION.md's stages ("paired over the 250 clips ... [95% bootstrap interval]").

`surgwam eval` pairs the chunked rollout with the other rows of one run (`paired_with_chunked`);
this compares one row across two runs, for example a candidate bundle against the shipped one on the
same validation sets.

Usage: python3 tools/paired_evals.py [--mode chunked] A1 B1 [A2 B2 ...]
  Ai, Bi: output directories of `surgwam eval` on the same split (Ai the candidate, Bi the baseline),
  each with predictions.json and results.json; pairs of several sets are pooled, clips weighted alike.
Prints the pooled mean 15-step ADE of each side, the mean per-clip difference A - B with its 95%
percentile bootstrap interval over clips (2,000 resamples, seed 0) and the share of clips where A is
better. Each side's per-clip ADE is first checked against the mean its results.json reports (within
0.01 px), so a mismatched pair of directories or a changed file layout stops it (exit 1).
Standard library only.
"""

import json
import math
import random
import sys

SEGMENTS = ["t+1:3", "t+4:6", "t+7:9", "t+10:12", "t+13:15"]
RESAMPLES = 2000


def per_clip_ade(out_dir, mode):
    """{clip_id: 15-step ADE in original pixels} of `mode`, checked against results.json."""
    with open(f"{out_dir}/predictions.json") as f:
        clips = json.load(f)["clips"]
    ades = {}
    for c in clips:
        pred, truth = c["predictions"][mode]["points_px"], c["truth"]["points_px"]
        if len(pred) != len(truth):
            sys.exit(f"{out_dir}: {c['clip_id']} has {len(pred)} predicted and {len(truth)} true points")
        ades[c["clip_id"]] = sum(math.dist(p, t) for p, t in zip(pred, truth)) / len(truth)
    with open(f"{out_dir}/results.json") as f:
        segments = json.load(f)["segments"][mode]
    reported = sum(segments[s]["ade_px"] for s in SEGMENTS) / len(SEGMENTS)
    mine = sum(ades.values()) / len(ades)
    if abs(mine - reported) > 0.01:
        sys.exit(f"{out_dir}: per-clip ADE averages {mine:.3f} px, results.json reports {reported:.3f}")
    return ades


def main(argv):
    mode = "chunked"
    if argv[:1] == ["--mode"]:
        mode, argv = argv[1], argv[2:]
    if not argv or len(argv) % 2:
        sys.exit(__doc__)
    diffs, a_all, b_all = [], [], []
    for a_dir, b_dir in zip(argv[::2], argv[1::2]):
        a, b = per_clip_ade(a_dir, mode), per_clip_ade(b_dir, mode)
        if a.keys() != b.keys():
            sys.exit(f"{a_dir} and {b_dir} hold different clips")
        for clip in sorted(a):
            diffs.append(a[clip] - b[clip])
            a_all.append(a[clip])
            b_all.append(b[clip])
    n = len(diffs)
    rng = random.Random(0)
    means = sorted(sum(diffs[rng.randrange(n)] for _ in range(n)) / n for _ in range(RESAMPLES))
    low, high = means[int(0.025 * RESAMPLES)], means[int(0.975 * RESAMPLES) - 1]
    better = sum(d < 0 for d in diffs) / n
    print(
        f"{mode}, {n} clips: A {sum(a_all) / n:.3f} px, B {sum(b_all) / n:.3f} px; "
        f"A - B {sum(diffs) / n:+.3f} [{low:+.3f}, {high:+.3f}], A better on {better:.0%} of clips"
    )


if __name__ == "__main__":
    main(sys.argv[1:])

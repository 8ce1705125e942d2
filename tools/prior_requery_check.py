#!/usr/bin/env python3
"""Would the chunked rollout gain from asking the neighbour prior again at every chunk?

The shipped predictors fix the neighbour trajectory prior once, from the five observed points, and
each chunk takes its three steps of that 15-step forecast (`Predictor::rollout_plan`). A chunked
rollout could instead ask the bank again at each chunk, from its current window (the last five
points, some of them fed back). This script scores that idea for the prior alone, without the
model, on an evaluation's clips:

- one-shot: the prior as shipped, asked once (it must reproduce the eval's `trajectory_prior` row;
  the script checks that, so a mismatch in the feature or the bank's layout cannot go unnoticed);
- re-asked, own points: every 3 steps, the window of the prior's own last five points;
- re-asked, true points: every 3 steps, the window of the true last five points (an oracle: what
  re-asking could give at best with this bank).

Usage (with an eval's output directory, whose predictions.json holds the clips' histories, truth
and the eval's rows):
    surgwam eval --data D --split val --weights weights --cache C --no-lpips --out E
    python3 tools/prior_requery_check.py weights E [E2 ...]

Needs numpy and safetensors (tools/requirements-bench.txt). The search's weights and k are read
from the bundle's config.toml; the feature is `NeighbourBaseline::feature` (src/model/neighbours.rs).
"""
import json
import sys
import tomllib

import numpy as np
from safetensors.numpy import load_file

# NeighbourBaseline::WEIGHTS: relative positions, last velocity, last position.
WEIGHTS = (1.0, 2.0, 0.5)
SEGMENTS = ["t+1:3", "t+4:6", "t+7:9", "t+10:12", "t+13:15"]


def feature(history, y_scale):
    h = np.asarray(history, dtype=np.float64)
    ws, wv, wp = WEIGHTS
    scale = np.array([1.0, y_scale])
    last = h[-1]
    return np.concatenate(
        [((h[:-1] - last) * ws * scale).ravel(), (h[-1] - h[-2]) * wv * scale, last * wp * scale]
    )


class Bank:
    def __init__(self, bundle):
        cfg = tomllib.load(open(f"{bundle}/config.toml", "rb"))["predictor"]
        if cfg.get("traj_prior") != "neighbour":
            sys.exit(f"{bundle}: predictor.traj_prior is not \"neighbour\"")
        self.k = int(cfg.get("traj_prior_k", 8))
        self.y_scale = float(cfg.get("traj_prior_y_scale", 1.0))
        t = load_file(f"{bundle}/trajectory_prior.safetensors")
        self.futures = t["futures_rel"].astype(np.float64)
        self.features = np.stack([feature(h, self.y_scale) for h in t["histories"]])
        self.k = min(self.k, len(self.features))

    def predict(self, history):
        d = ((self.features - feature(history, self.y_scale)) ** 2).sum(1)
        nearest = np.argsort(d, kind="stable")[: self.k]
        return np.asarray(history)[-1] + self.futures[nearest].mean(0)


def rollout(bank, history, truth_norm, chunk, true_windows):
    window, out = list(history), []
    for j in range(len(truth_norm) // chunk):
        step = bank.predict(window[-5:])[:chunk]
        out.extend(step)
        fed = truth_norm[j * chunk : (j + 1) * chunk] if true_windows else step
        window = window + list(fed)
    return np.array(out)


def main():
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    bank = Bank(sys.argv[1])
    for out_dir in sys.argv[2:]:
        clips = json.load(open(f"{out_dir}/predictions.json"))["clips"]
        rows = {"one-shot": [], "re-asked, own points": [], "re-asked, true points": []}
        for c in clips:
            size = np.array(c["original_size"], dtype=np.float64)
            history = np.array(c["history"]["points_norm"])
            truth_norm = np.array(c["truth"]["points_norm"])
            truth_px = np.array(c["truth"]["points_px"])
            once = bank.predict(history)[: len(truth_px)]
            shipped = np.array(c["predictions"]["trajectory_prior"]["points_px"])
            if np.abs(once * size - shipped).max() > 1e-2:
                sys.exit(f"{c['clip_id']}: the one-shot prior does not reproduce the eval's trajectory_prior row")
            for name, pts in [
                ("one-shot", once),
                ("re-asked, own points", rollout(bank, history, truth_norm, 3, False)),
                ("re-asked, true points", rollout(bank, history, truth_norm, 3, True)),
            ]:
                err = np.linalg.norm(pts * size - truth_px, axis=1)
                rows[name].append(err.reshape(len(SEGMENTS), -1).mean(1))
        print(f"{out_dir}: {len(clips)} clips, k {bank.k}, vertical weight {bank.y_scale}")
        for name, per_clip in rows.items():
            seg = np.mean(per_clip, axis=0)
            cells = " / ".join(f"{v:.2f}" for v in seg)
            print(f"  {name:22s} ADE px {cells}  (mean {seg.mean():.2f})")


if __name__ == "__main__":
    main()

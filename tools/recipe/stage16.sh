#!/usr/bin/env bash
# Stage 16 (an experiment on top of the shipped recipe; docs/ABLATION.md, "Stage 16"): one
# closed-loop epoch of each shipped predictor on 2,100 clips of seed 43 with the trajectory loss in
# pixel units (loss.traj_units = "pixels"), and the same epoch in the paper's normalised units as the
# control, so the difference is the units and not the extra epoch. Run from the repository root after
# `cargo build --release`; BIN and OUT may be overridden. Logs the wall time and peak RSS of every
# step (GNU time) to OUT/stage16.log. Whether anything ships is decided on validation afterwards.
set -euo pipefail
# shellcheck source=tools/recipe/common.sh
source "$(dirname "$0")/common.sh"
recipe_start stage16 runs/stage16
step convert-f32 "$BIN/surgwam" convert --weights weights --out "$OUT/b0" --dtype f32
fresh_data 43 "$OUT/b0"
for units in pixels normalised; do
  train_pair "$OUT/b0" "configs/tiny-predictor-units-chunked-$units.toml" "runs/units-chunked-$units" \
    "configs/tiny-predictor-units-oneshot-$units.toml" "runs/units-oneshot-$units" "$OUT/b-$units"
done
echo "== $(date -u +%FT%TZ) stage 16 done: $OUT/b-pixels, $OUT/b-normalised" | tee -a "$log"

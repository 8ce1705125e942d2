#!/usr/bin/env bash
# Stage 11 of the shipped tiny model's recipe (weights/README.md): one closed-loop epoch of each
# predictor on 2,100 clips of an eleventh seed, with the neighbour prior averaging the 16 training
# trajectories the shipped config (stage 10) serves it with. Run from the repository root after
# `cargo build --release`; BIN and OUT may be overridden. Logs the wall time and peak RSS of every
# step (GNU time) to OUT/stage11.log. Which of the two trained predictors ships is decided on
# validation afterwards (docs/ABLATION.md, "Stage 11": neither was adopted); this script only trains them.
set -euo pipefail
# shellcheck source=tools/recipe/common.sh
source "$(dirname "$0")/common.sh"
recipe_start stage11 runs/stage11
step convert-f32 "$BIN/surgwam" convert --weights weights --out "$OUT/b0" --dtype f32
grep -q '^traj_prior_k = 16$' "$OUT/b0/config.toml" || { echo "the bundle's prior is not k = 16" >&2; exit 1; }
fresh_data 21 "$OUT/b0"
# Both trained predictors in one bundle too, for the validation comparison.
train_pair "$OUT/b0" configs/tiny-predictor-k16-chunked.toml runs/k16-chunked \
  configs/tiny-predictor-k16-oneshot.toml runs/k16-oneshot "$OUT/b-both"
echo "== $(date -u +%FT%TZ) stage 11 done: $OUT/b0-c, $OUT/b0-o, $OUT/b-both" | tee -a "$log"

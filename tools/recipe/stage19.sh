#!/usr/bin/env bash
# Stage 19 (an experiment on top of the shipped recipe; docs/ABLATION.md, "Stage 19"): a second
# closed-loop epoch in pixel units for each shipped (stage-17) predictor, on 2,100 clips of seed 44.
# Run from the repository root after `cargo build --release`; BIN and OUT may be overridden. Logs the
# wall time and peak RSS of every step (GNU time) to OUT/stage19.log. Whether anything ships is decided
# on validation afterwards.
set -euo pipefail
# shellcheck source=tools/recipe/common.sh
source "$(dirname "$0")/common.sh"
recipe_start stage19 runs/stage19
step convert-f32 "$BIN/surgwam" convert --weights weights --out "$OUT/b0" --dtype f32
fresh_data 44 "$OUT/b0"
train_pair "$OUT/b0" configs/tiny-predictor-second-pixels-chunked.toml runs/second-pixels-chunked \
  configs/tiny-predictor-second-pixels-oneshot.toml runs/second-pixels-oneshot "$OUT/b"
echo "== $(date -u +%FT%TZ) stage 19 done: $OUT/b" | tee -a "$log"

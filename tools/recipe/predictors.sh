#!/usr/bin/env bash
# Stage 15 (docs/ABLATION.md, "Stage 15"): the paper's training stage, both predictors from a fresh
# initialisation, in under two hours of wall time on a 2-core CPU. The frozen parts (encoder, decoder,
# composer) and the neighbour prior's bank are the shipped bundle's; the predictors see 2,100 clips of a
# seed no other stage used, four epochs each, side by side on one thread each. Run from the repository
# root after `cargo build --release`; BIN and OUT may be overridden. Logs the wall time and peak RSS of
# every step (GNU time) to OUT/predictors.log. Whether the result ships is decided on validation
# afterwards; this script only builds OUT/b-scratch (f32) and OUT/b-scratch-f16.
set -euo pipefail
# shellcheck source=tools/recipe/common.sh
source "$(dirname "$0")/common.sh"
recipe_start predictors runs/stage15
echo "== $(date -u +%FT%TZ) stage 15 start" | tee -a "$log"
rm -rf "$OUT/b-frozen" "$OUT/b-scratch-f16"
step convert-f32 "$BIN/surgwam" convert --weights weights --out "$OUT/b-frozen" --dtype f32
fresh_data 31 "$OUT/b-frozen"
train_pair "$OUT/b-frozen" configs/tiny-predictor-scratch-chunked.toml runs/scratch-chunked \
  configs/tiny-predictor-scratch-oneshot.toml runs/scratch-oneshot "$OUT/b-scratch"
step convert-f16 "$BIN/surgwam" convert --weights "$OUT/b-scratch" --out "$OUT/b-scratch-f16" --dtype f16
echo "== $(date -u +%FT%TZ) stage 15 done: $OUT/b-scratch, $OUT/b-scratch-f16" | tee -a "$log"

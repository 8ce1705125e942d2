#!/usr/bin/env bash
# Stage 32 (docs/ABLATION.md, "Stage 32"): both predictors from a fresh initialisation as in stage 15,
# with twice its epochs (eight each), the pixel-unit trajectory loss and the bundle's current
# architecture, on stage 19's seed-44 clips, side by side on one thread each. The frozen parts and the
# neighbour prior's bank are the shipped bundle's. Run from the repository root after
# `cargo build --release`; BIN and OUT may be overridden. Whether either predictor ships is decided
# on validation afterwards by the rule in docs/ABLATION.md; this script builds OUT/b-long (f32) and
# OUT/b-long-16 (f16, as it would ship), logging every step's wall time and peak RSS to OUT/stage32.log.
set -euo pipefail
# shellcheck source=tools/recipe/common.sh
source "$(dirname "$0")/common.sh"
recipe_start stage32 runs/stage32
echo "== $(date -u +%FT%TZ) stage 32 start" | tee -a "$log"
rm -rf "$OUT/b-frozen"
step convert-f32 "$BIN/surgwam" convert --weights weights --out "$OUT/b-frozen" --dtype f32
[[ -d runs/cache-s44 ]] || fresh_data 44 "$OUT/b-frozen"
train_pair "$OUT/b-frozen" configs/tiny-predictor-scratch-long-chunked.toml runs/scratch-long-chunked \
  configs/tiny-predictor-scratch-long-oneshot.toml runs/scratch-long-oneshot "$OUT/b-long"
to_f16 "$OUT/b-long"
echo "== $(date -u +%FT%TZ) stage 32 done: $OUT/b-long, $OUT/b-long-16" | tee -a "$log"

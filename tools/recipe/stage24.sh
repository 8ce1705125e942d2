#!/usr/bin/env bash
# Stage 24 (an experiment on top of the shipped recipe; docs/ABLATION.md, "Stage 24"): stage 19's
# chunked epoch on the seed-44 clips again, twice, with the rollout loss truncated to one and to
# two chunks ([sampling] backprop_chunks); stage 19's own chunked run (the whole rollout) is the
# control. Run from the repository root after `cargo build --release` (stage 19's data and caches are reused when
# complete, made otherwise); BIN and OUT may be overridden. Logs the wall time and peak RSS of every
# step (GNU time) to OUT/stage24.log. Whether anything ships is decided on validation afterwards.
set -euo pipefail
# shellcheck source=tools/recipe/common.sh
source "$(dirname "$0")/common.sh"
recipe_start stage24 runs/stage24
step convert-f32 "$BIN/surgwam" convert --weights weights --out "$OUT/b0" --dtype f32
[[ -d runs/cache-s44 ]] || fresh_data 44 "$OUT/b0"
rm -rf "$OUT/b1" "$OUT/b2"
cp -r "$OUT/b0" "$OUT/b1"
cp -r "$OUT/b0" "$OUT/b2"
RAYON_NUM_THREADS=1 step train-truncated-1 "$BIN/surgwam-train" --config configs/tiny-predictor-truncated-1-chunked.toml \
  --out runs/truncated-1-chunked --bundle "$OUT/b1" --no-progress &
pid=$!
RAYON_NUM_THREADS=1 step train-truncated-2 "$BIN/surgwam-train" --config configs/tiny-predictor-truncated-2-chunked.toml \
  --out runs/truncated-2-chunked --bundle "$OUT/b2" --no-progress
wait "$pid"
for b in b1 b2; do
  step "convert-$b" "$BIN/surgwam" convert --weights "$OUT/$b" --out "$OUT/$b-16" --dtype f16
done
echo "== $(date -u +%FT%TZ) stage 24 done: $OUT/b1-16 $OUT/b2-16" | tee -a "$log"

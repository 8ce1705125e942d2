#!/usr/bin/env bash
# Stage 22 (an experiment on top of the shipped recipe; docs/ABLATION.md, "Stage 22"): stage 19's
# chunked epoch on the seed-44 clips again, twice, with noise of 0.01 and 0.02 (normalised) on the
# points fed back into the window; stage 19's own chunked run is the control without noise. Run from
# the repository root after `cargo build --release` (stage 19's data and caches are reused when
# complete, made otherwise); BIN and OUT may be overridden. Logs the wall time and peak RSS of every
# step (GNU time) to OUT/stage22.log. Whether anything ships is decided on validation afterwards.
set -euo pipefail
# shellcheck source=tools/recipe/common.sh
source "$(dirname "$0")/common.sh"
recipe_start stage22 runs/stage22
step convert-f32 "$BIN/surgwam" convert --weights weights --out "$OUT/b0" --dtype f32
[[ -d runs/cache-s44 ]] || fresh_data 44 "$OUT/b0"
rm -rf "$OUT/b01" "$OUT/b02"
cp -r "$OUT/b0" "$OUT/b01"
cp -r "$OUT/b0" "$OUT/b02"
RAYON_NUM_THREADS=1 step train-noise-01 "$BIN/surgwam-train" --config configs/tiny-predictor-noise-01-chunked.toml \
  --out runs/noise-01-chunked --bundle "$OUT/b01" --no-progress &
pid=$!
RAYON_NUM_THREADS=1 step train-noise-02 "$BIN/surgwam-train" --config configs/tiny-predictor-noise-02-chunked.toml \
  --out runs/noise-02-chunked --bundle "$OUT/b02" --no-progress
wait "$pid"
for b in b01 b02; do
  step "convert-$b" "$BIN/surgwam" convert --weights "$OUT/$b" --out "$OUT/$b-16" --dtype f16
done
echo "== $(date -u +%FT%TZ) stage 22 done: $OUT/b01-16 $OUT/b02-16" | tee -a "$log"

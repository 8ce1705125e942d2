#!/usr/bin/env bash
# Stage 29 (an experiment on top of the shipped recipe; docs/ABLATION.md, "Stage 29"): stage 19's
# chunked epoch on the seed-44 clips again, twice, from the shipped chunked predictor, with the
# rollout's points also trained towards the shipped one-shot predictor's forecast of each clip
# (loss.oneshot_teacher 5 and 20); with STAGE29_CONTROL=1 instead the control, the same epoch without
# the teacher (configs/tiny-predictor-oneshot-teacher-0-chunked.toml), on one thread. Run from the repository root after `cargo build --release`
# (stage 19's data and caches are reused when complete, made otherwise); BIN and OUT may be
# overridden. Logs the wall time and peak RSS of every step (GNU time) to OUT/stage29.log. Whether
# anything ships is decided on validation afterwards.
set -euo pipefail
# shellcheck source=tools/recipe/common.sh
source "$(dirname "$0")/common.sh"
recipe_start stage29 runs/stage29
step convert-f32 "$BIN/surgwam" convert --weights weights --out "$OUT/b0" --dtype f32
if [[ ${STAGE29_CONTROL:-0} == 1 ]]; then
  rm -rf "$OUT/t0"
  cp -r "$OUT/b0" "$OUT/t0"
  RAYON_NUM_THREADS=1 step train-oneshot-teacher-0-chunked "$BIN/surgwam-train" --config configs/tiny-predictor-oneshot-teacher-0-chunked.toml \
    --out runs/oneshot-teacher-0-chunked --bundle "$OUT/t0" --no-progress
  to_f16 "$OUT/t0"
  exit 0
fi
seed44_pair "stage 29" "$OUT/b0" configs/tiny-predictor-oneshot-teacher-5-chunked.toml runs/oneshot-teacher-5-chunked "$OUT/t5" \
  configs/tiny-predictor-oneshot-teacher-20-chunked.toml runs/oneshot-teacher-20-chunked "$OUT/t20"

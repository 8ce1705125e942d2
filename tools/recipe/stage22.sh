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
seed44_pair "stage 22" "$OUT/b0" configs/tiny-predictor-noise-01-chunked.toml runs/noise-01-chunked "$OUT/b01" \
  configs/tiny-predictor-noise-02-chunked.toml runs/noise-02-chunked "$OUT/b02"

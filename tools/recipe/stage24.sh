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
seed44_pair "stage 24" "$OUT/b0" configs/tiny-predictor-truncated-1-chunked.toml runs/truncated-1-chunked "$OUT/b1" \
  configs/tiny-predictor-truncated-2-chunked.toml runs/truncated-2-chunked "$OUT/b2"

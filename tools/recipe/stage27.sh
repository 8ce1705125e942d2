#!/usr/bin/env bash
# Stage 27 (an experiment on top of the shipped recipe; docs/ABLATION.md, "Stage 27"): stage 19's
# chunked epoch on the seed-44 clips again, twice, with predictor.observed_context on (the later
# chunks also read the first forward's context through a layer added as zeros), the layer at the
# fine-tune's rate and at ten times it; stage 19's own chunked run is the control. Run from the
# repository root after `cargo build --release` (stage 19's data and caches are reused when complete,
# made otherwise); BIN and OUT may be overridden. Logs the wall time and peak RSS of every step (GNU
# time) to OUT/stage27.log. Whether anything ships is decided on validation afterwards.
set -euo pipefail
# shellcheck source=tools/recipe/common.sh
source "$(dirname "$0")/common.sh"
recipe_start stage27 runs/stage27
step convert-f32 "$BIN/surgwam" convert --weights weights --out "$OUT/b0" --dtype f32 --observed-context
seed44_pair "stage 27" "$OUT/b0" configs/tiny-predictor-observed-context-chunked.toml runs/observed-context-chunked "$OUT/b1" \
  configs/tiny-predictor-observed-context-fast-chunked.toml runs/observed-context-fast-chunked "$OUT/b10"

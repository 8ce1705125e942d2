#!/usr/bin/env bash
# Stage 28 (an experiment on top of the shipped recipe; docs/ABLATION.md, "Stage 28"): stage 19's
# chunked epoch on the seed-44 clips again, twice, with predictor.observed_context on (the later
# chunks also read the first forward's context through a layer added as zeros) and that layer trained
# alone, at ten and at forty times the fine-tune's rate; the shipped chunked predictor is the control. Run from the
# repository root after `cargo build --release` (stage 19's data and caches are reused when complete,
# made otherwise); BIN and OUT may be overridden. Logs the wall time and peak RSS of every step (GNU
# time) to OUT/stage28.log. Whether anything ships is decided on validation afterwards.
set -euo pipefail
# shellcheck source=tools/recipe/common.sh
source "$(dirname "$0")/common.sh"
recipe_start stage28 runs/stage28
step convert-f32 "$BIN/surgwam" convert --weights weights --out "$OUT/b0" --dtype f32 --observed-context
seed44_pair "stage 28" "$OUT/b0" configs/tiny-predictor-observed-context-only-10-chunked.toml runs/observed-context-only-10-chunked "$OUT/b10" \
  configs/tiny-predictor-observed-context-only-40-chunked.toml runs/observed-context-only-40-chunked "$OUT/b40"

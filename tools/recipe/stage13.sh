#!/usr/bin/env bash
# Stage 13 of the shipped tiny model's recipe (docs/ABLATION.md, "Stage 13"; not adopted): the chunked
# predictor started from the one-shot predictor's weights, then one closed-loop epoch on the train
# split of the README's seed-0 benchmark. Run from the repository root after `cargo build --release`;
# BIN and OUT may be overridden. Logs the wall time and peak RSS of every step (GNU time) to
# OUT/stage13.log. Whether the result ships is decided on validation afterwards; this script only
# builds the two candidates: OUT/b-transplant (the one-shot weights, untrained as chunked) and
# OUT/b-trained (after the epoch), both f32.
set -euo pipefail
# shellcheck source=tools/recipe/common.sh
source "$(dirname "$0")/common.sh"
recipe_start stage13 runs/stage13
rm -rf "$OUT/b-transplant" "$OUT/b-trained"
step convert-f32 "$BIN/surgwam" convert --weights weights --out "$OUT/b-transplant" --dtype f32
step transplant python3 tools/oneshot_to_chunked.py "$OUT/b-transplant"
synth data/synth 1000 0
caches data/synth "$OUT/b-transplant" runs/cache-s0
cp -r "$OUT/b-transplant" "$OUT/b-trained"
# The trainer writes the trained predictor into --bundle.
step train-chunked "$BIN/surgwam-train" --config configs/tiny-predictor-from-oneshot-chunked.toml \
  --out runs/from-oneshot --bundle "$OUT/b-trained" --no-progress
echo "== $(date -u +%FT%TZ) stage 13 done: $OUT/b-transplant, $OUT/b-trained" | tee -a "$log"

#!/usr/bin/env bash
# Stage 15 (docs/ABLATION.md, "Stage 15"): the paper's training stage, both predictors from a fresh
# initialisation, in under two hours of wall time on a 2-core CPU. The frozen parts (encoder, decoder,
# composer) and the neighbour prior's bank are the shipped bundle's; the predictors see 2,100 clips of a
# seed no other stage used, four epochs each, side by side on one thread each. Run from the repository
# root after `cargo build --release`; BIN and OUT may be overridden. Logs the wall time and peak RSS of
# every step (GNU time) to OUT/predictors.log. Whether the result ships is decided on validation
# afterwards; this script only builds OUT/b-scratch (f32) and OUT/b-scratch-f16.
set -euo pipefail
BIN=${BIN:-target/release}
OUT=${OUT:-runs/stage15}
mkdir -p "$OUT" data runs
log="$OUT/predictors.log"
# shellcheck source=tools/recipe/common.sh
source "$(dirname "$0")/common.sh"
export RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-2}
echo "== $(date -u +%FT%TZ) stage 15 start" | tee -a "$log"
rm -rf "$OUT/b-frozen" "$OUT/b-chunked" "$OUT/b-oneshot" "$OUT/b-scratch" "$OUT/b-scratch-f16"
step convert-f32 "$BIN/surgwam" convert --weights weights --out "$OUT/b-frozen" --dtype f32
synth data/synth-s31 3000 31
for split in train val; do
  step "cache-$split" "$BIN/surgwam" data cache data/synth-s31 --split "$split" \
    --weights "$OUT/b-frozen" --cache-dir runs/cache-s31
done
cp -r "$OUT/b-frozen" "$OUT/b-chunked"
cp -r "$OUT/b-frozen" "$OUT/b-oneshot"
# Both predictors at once, one thread each (the trainer writes the trained predictor into --bundle).
RAYON_NUM_THREADS=1 step train-chunked "$BIN/surgwam-train" --config configs/tiny-predictor-scratch-chunked.toml \
  --out runs/scratch-chunked --bundle "$OUT/b-chunked" --no-progress &
pc=$!
RAYON_NUM_THREADS=1 step train-oneshot "$BIN/surgwam-train" --config configs/tiny-predictor-scratch-oneshot.toml \
  --out runs/scratch-oneshot --bundle "$OUT/b-oneshot" --no-progress
wait $pc
# One bundle: the chunked run's, with the one-shot run's one-shot predictor.
cp -r "$OUT/b-chunked" "$OUT/b-scratch"
cp "$OUT/b-oneshot/predictor_oneshot.safetensors" "$OUT/b-scratch/"
(cd "$OUT/b-scratch" && sha256sum config.toml *.safetensors > SHA256SUMS)
step convert-f16 "$BIN/surgwam" convert --weights "$OUT/b-scratch" --out "$OUT/b-scratch-f16" --dtype f16
echo "== $(date -u +%FT%TZ) stage 15 done: $OUT/b-scratch, $OUT/b-scratch-f16" | tee -a "$log"

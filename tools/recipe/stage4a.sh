#!/usr/bin/env bash
# Stage 4a of the shipped tiny model's recipe (weights/README.md): the neighbour trajectory prior
# on top of the stage-3i predictors, then two epochs of each predictor with it. Run from the
# repository root after `cargo build --release`; BIN and OUT may be overridden. Logs the wall time
# and peak RSS of every step (GNU time) to OUT/stage4a.log.
set -euo pipefail
BIN=${BIN:-target/release}
OUT=${OUT:-runs/stage4a}
mkdir -p "$OUT" data runs
log="$OUT/stage4a.log"
# shellcheck source=tools/recipe/common.sh
source "$(dirname "$0")/common.sh"
export RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-2}
# The prior's bank: the train splits of two fresh seeds (2 x 2,100 clips).
synth data/synth-s16 3000 16 &
p16=$!
RAYON_NUM_THREADS=1 synth data/synth-s17 3000 17
wait $p16
step convert-prior "$BIN/surgwam" convert --weights weights --out "$OUT/w-prior0" --dtype f32 \
  --neighbour-prior data/synth-s16 --neighbour-prior data/synth-s17
# The training set: a third fresh seed the bank does not hold.
synth data/synth-s18 3000 18
for split in train val; do
  step "cache-$split" "$BIN/surgwam" data cache data/synth-s18 --split "$split" \
    --weights "$OUT/w-prior0" --cache-dir runs/cache-s18
done
rm -rf "$OUT/w-prior-c" "$OUT/w-prior-o"
cp -r "$OUT/w-prior0" "$OUT/w-prior-c"
cp -r "$OUT/w-prior0" "$OUT/w-prior-o"
# Both predictors at once, one thread each (the trainer writes the trained predictor into --bundle).
RAYON_NUM_THREADS=1 step train-chunked "$BIN/surgwam-train" --config configs/tiny-predictor-neighbour-prior-chunked.toml \
  --out runs/neighbour-prior-chunked --bundle "$OUT/w-prior-c" --no-progress &
pc=$!
RAYON_NUM_THREADS=1 step train-oneshot "$BIN/surgwam-train" --config configs/tiny-predictor-neighbour-prior-oneshot.toml \
  --out runs/neighbour-prior-oneshot --bundle "$OUT/w-prior-o" --no-progress
wait $pc
# One bundle: the chunked run's, with the one-shot run's one-shot predictor.
rm -rf "$OUT/w-final32"
cp -r "$OUT/w-prior-c" "$OUT/w-final32"
cp "$OUT/w-prior-o/predictor_oneshot.safetensors" "$OUT/w-final32/"
(cd "$OUT/w-final32" && sha256sum config.toml *.safetensors > SHA256SUMS)
step convert-f16 "$BIN/surgwam" convert --weights "$OUT/w-final32" --out "$OUT/w-ship" --dtype f16
echo "== $(date -u +%FT%TZ) stage 4a done: $OUT/w-ship" | tee -a "$log"

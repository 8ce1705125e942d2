#!/usr/bin/env bash
# Stage 4a of the shipped tiny model's recipe (weights/README.md): the neighbour trajectory prior
# on top of the stage-3i predictors, then two epochs of each predictor with it. Run from the
# repository root after `cargo build --release`; BIN and OUT may be overridden. Logs the wall time
# and peak RSS of every step (GNU time) to OUT/stage4a.log.
set -euo pipefail
# shellcheck source=tools/recipe/common.sh
source "$(dirname "$0")/common.sh"
recipe_start stage4a runs/stage4a
# The prior's bank: the train splits of two fresh seeds (2 x 2,100 clips).
synth data/synth-s16 3000 16 &
p16=$!
RAYON_NUM_THREADS=1 synth data/synth-s17 3000 17
wait $p16
step convert-prior "$BIN/surgwam" convert --weights weights --out "$OUT/w-prior0" --dtype f32 \
  --neighbour-prior data/synth-s16 --neighbour-prior data/synth-s17
# The training set: a third fresh seed the bank does not hold.
synth data/synth-s18 3000 18
caches data/synth-s18 "$OUT/w-prior0" runs/cache-s18
# One bundle: the chunked run's, with the one-shot run's one-shot predictor.
train_pair "$OUT/w-prior0" configs/tiny-predictor-neighbour-prior-chunked.toml runs/neighbour-prior-chunked \
  configs/tiny-predictor-neighbour-prior-oneshot.toml runs/neighbour-prior-oneshot "$OUT/w-final32"
step convert-f16 "$BIN/surgwam" convert --weights "$OUT/w-final32" --out "$OUT/w-ship" --dtype f16
echo "== $(date -u +%FT%TZ) stage 4a done: $OUT/w-ship" | tee -a "$log"

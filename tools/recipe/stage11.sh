#!/usr/bin/env bash
# Stage 11 of the shipped tiny model's recipe (weights/README.md): one closed-loop epoch of each
# predictor on 2,100 clips of an eleventh seed, with the neighbour prior averaging the 16 training
# trajectories the shipped config (stage 10) serves it with. Run from the repository root after
# `cargo build --release`; BIN and OUT may be overridden. Logs the wall time and peak RSS of every
# step (GNU time) to OUT/stage11.log. Which of the two trained predictors ships is decided on
# validation afterwards (docs/ABLATION.md, "Stage 11": neither was adopted); this script only trains them.
set -euo pipefail
BIN=${BIN:-target/release}
OUT=${OUT:-runs/stage11}
mkdir -p "$OUT" data runs
log="$OUT/stage11.log"
# shellcheck source=tools/recipe/common.sh
source "$(dirname "$0")/common.sh"
export RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-2}
step convert-f32 "$BIN/surgwam" convert --weights weights --out "$OUT/b0" --dtype f32
grep -q '^traj_prior_k = 16$' "$OUT/b0/config.toml" || { echo "the bundle's prior is not k = 16" >&2; exit 1; }
synth data/synth-s21 3000 21
for split in train val; do
  step "cache-$split" "$BIN/surgwam" data cache data/synth-s21 --split "$split" \
    --weights "$OUT/b0" --cache-dir runs/cache-s21
done
rm -rf "$OUT/b-c" "$OUT/b-o"
cp -r "$OUT/b0" "$OUT/b-c"
cp -r "$OUT/b0" "$OUT/b-o"
# Both predictors at once, one thread each (the trainer writes the trained predictor into --bundle).
RAYON_NUM_THREADS=1 step train-chunked "$BIN/surgwam-train" --config configs/tiny-predictor-k16-chunked.toml \
  --out runs/k16-chunked --bundle "$OUT/b-c" --no-progress &
pc=$!
RAYON_NUM_THREADS=1 step train-oneshot "$BIN/surgwam-train" --config configs/tiny-predictor-k16-oneshot.toml \
  --out runs/k16-oneshot --bundle "$OUT/b-o" --no-progress
wait $pc
# Both trained predictors in one bundle, for the validation comparison.
rm -rf "$OUT/b-both"
cp -r "$OUT/b-c" "$OUT/b-both"
cp "$OUT/b-o/predictor_oneshot.safetensors" "$OUT/b-both/"
(cd "$OUT/b-both" && sha256sum config.toml *.safetensors > SHA256SUMS)
echo "== $(date -u +%FT%TZ) stage 11 done: $OUT/b-c, $OUT/b-o, $OUT/b-both" | tee -a "$log"

# shellcheck shell=bash
# Shared by the stage scripts of tools/recipe (sourced, not run): `step` runs one command of a stage
# under GNU time, logging its start, end, wall time and peak RSS to $log; `synth` makes a synthetic
# set once, keeping one that is already complete; `caches` builds a set's train and val latent caches;
# `fresh_data` does both for a stage's 3,000 clips of a new seed; `train_side_by_side` trains two
# configs at once, each from its own copy of a bundle; `train_pair` does that for both predictors
# and merges them into one bundle; `to_f16` converts bundles as they would ship; `seed44_pair` is the
# fine-tuning experiment of stages 22-28 (two configs from one bundle on stage 19's clips). A stage script
# sources this file, then calls `recipe_start NAME DEFAULT_OUT`, which sets BIN (the release
# binaries, overridable), OUT (overridable), the log $OUT/NAME.log and two compute threads unless set.
recipe_start() { # recipe_start NAME DEFAULT_OUT
  BIN=${BIN:-target/release}
  OUT=${OUT:-$2}
  mkdir -p "$OUT" data runs
  log="$OUT/$1.log"
  export RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-2}
}
step() {
  local name=$1
  shift
  echo "== $(date -u +%FT%TZ) start $name: $*" | tee -a "$log"
  /usr/bin/time -f "== $name wall %e s, peak RSS %M KB" -a -o "$log" "$@"
  echo "== $(date -u +%FT%TZ) done $name" | tee -a "$log"
}
synth() { # synth DIR CLIPS SEED
  [[ -f "$1/.complete" ]] && return 0
  step "synth-$3" "$BIN/surgwam" synth --out "$1" --clips "$2" --seed "$3"
  touch "$1/.complete"
}
caches() { # caches DATA BUNDLE CACHE_DIR: the latent caches of DATA's train and val splits
  local split
  for split in train val; do
    step "cache-$split" "$BIN/surgwam" data cache "$1" --split "$split" --weights "$2" --cache-dir "$3"
  done
}
fresh_data() { # fresh_data SEED BUNDLE: 3,000 clips of SEED in data/synth-sSEED, and their train and
  # val latent caches by BUNDLE's encoder in runs/cache-sSEED (a fine-tuning stage's fresh clips)
  synth "data/synth-s$1" 3000 "$1"
  caches "data/synth-s$1" "$2" "runs/cache-s$1"
}
train_side_by_side() { # train_side_by_side BASE CONFIG_A RUN_A BUNDLE_A CONFIG_B RUN_B BUNDLE_B
  # Two trainings at once, one thread each, each from its own copy of the bundle BASE (the trainer
  # writes what it trains into --bundle: BUNDLE_A and BUNDLE_B); each step is named by its run.
  local base=$1 pid
  rm -rf "$4" "$7"
  cp -r "$base" "$4"
  cp -r "$base" "$7"
  RAYON_NUM_THREADS=1 step "train-$(basename "$3")" "$BIN/surgwam-train" --config "$2" --out "$3" --bundle "$4" --no-progress &
  pid=$!
  RAYON_NUM_THREADS=1 step "train-$(basename "$6")" "$BIN/surgwam-train" --config "$5" --out "$6" --bundle "$7" --no-progress
  wait "$pid"
}
to_f16() { # to_f16 BUNDLE...: each BUNDLE converted to f16 as it would ship, in BUNDLE-16
  local b
  for b in "$@"; do
    rm -rf "$b-16"
    step "convert-$(basename "$b")" "$BIN/surgwam" convert --weights "$b" --out "$b-16" --dtype f16
  done
}
seed44_pair() { # seed44_pair STAGE BASE CONFIG_A RUN_A BUNDLE_A CONFIG_B RUN_B BUNDLE_B
  # Stage 19's fine-tuning clips (seed 44; made, with their caches by BASE's encoder, when the caches
  # are missing), the two configs trained side by side from BASE (train_side_by_side), both bundles
  # converted to f16 as they would ship (BUNDLE_A-16, BUNDLE_B-16).
  [[ -d runs/cache-s44 ]] || fresh_data 44 "$2"
  train_side_by_side "${@:2}"
  to_f16 "$5" "$8"
  echo "== $(date -u +%FT%TZ) $1 done: $5-16 $8-16" | tee -a "$log"
}
train_pair() { # train_pair BASE CHUNKED_CONFIG CHUNKED_RUN ONESHOT_CONFIG ONESHOT_RUN MERGED
  # Both predictors side by side (BASE-c and BASE-o), then MERGED, BASE-c with BASE-o's one-shot
  # predictor and fresh hashes.
  local base=$1 merged=$6
  train_side_by_side "$base" "$2" "$3" "$base-c" "$4" "$5" "$base-o"
  rm -rf "$merged"
  cp -r "$base-c" "$merged"
  cp "$base-o/predictor_oneshot.safetensors" "$merged/"
  (cd "$merged" && sha256sum -- config.toml *.safetensors > SHA256SUMS)
}

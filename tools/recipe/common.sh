# Shared by the stage scripts of tools/recipe (sourced, not run): `step` runs one command of a stage
# under GNU time, logging its start, end, wall time and peak RSS to $log; `synth` makes a synthetic
# set once, keeping one that is already complete; `caches` builds a set's train and val latent caches;
# `fresh_data` does both for a stage's 3,000 clips of a new seed; `train_pair` trains both predictors
# side by side and merges them into one bundle. A stage script sources this file, then calls
# `recipe_start NAME DEFAULT_OUT`, which sets BIN (the release binaries, overridable), OUT
# (overridable), the log $OUT/NAME.log and two compute threads unless set.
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
train_pair() { # train_pair BASE CHUNKED_CONFIG CHUNKED_RUN ONESHOT_CONFIG ONESHOT_RUN MERGED
  # Both predictors at once, one thread each, each from its own copy of the bundle BASE (the trainer
  # writes the trained predictor into --bundle: BASE-c and BASE-o); then MERGED, BASE-c with BASE-o's
  # one-shot predictor and fresh hashes.
  local base=$1 merged=$6 pc
  rm -rf "$base-c" "$base-o" "$merged"
  cp -r "$base" "$base-c"
  cp -r "$base" "$base-o"
  RAYON_NUM_THREADS=1 step train-chunked "$BIN/surgwam-train" --config "$2" --out "$3" --bundle "$base-c" --no-progress &
  pc=$!
  RAYON_NUM_THREADS=1 step train-oneshot "$BIN/surgwam-train" --config "$4" --out "$5" --bundle "$base-o" --no-progress
  wait "$pc"
  cp -r "$base-c" "$merged"
  cp "$base-o/predictor_oneshot.safetensors" "$merged/"
  (cd "$merged" && sha256sum config.toml *.safetensors > SHA256SUMS)
}

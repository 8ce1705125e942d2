# shellcheck shell=bash
# Shared by the stage scripts of tools/recipe (sourced, not run): `step` runs one command of a stage
# under GNU time, logging its start, end, wall time and peak RSS to $log; `synth` makes a synthetic
# set once, keeping one that is already complete; `caches` builds a set's train and val latent caches;
# `fresh_data` does both for a stage's 3,000 clips of a new seed; `train_or_resume` trains one config
# into a bundle copied from a base, resuming where an earlier run of the script stopped;
# `train_side_by_side` trains two configs at once that way; `train_pair` does that for both predictors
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
step() { # step NAME COMMAND...: the command's exit status is step's, also where errexit is off
  local name=$1 status=0
  shift
  echo "== $(date -u +%FT%TZ) start $name: $*" | tee -a "$log"
  /usr/bin/time -f "== $name wall %e s, peak RSS %M KB" -a -o "$log" "$@" || status=$?
  if ((status == 0)); then
    echo "== $(date -u +%FT%TZ) done $name" | tee -a "$log"
  else
    echo "== $(date -u +%FT%TZ) FAILED $name (exit $status)" | tee -a "$log"
  fi
  return "$status"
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
train_or_resume() { # train_or_resume BASE CONFIG RUN BUNDLE: CONFIG trained in RUN into BUNDLE
  # A run that finished (RUN/done) is not run again; one that was stopped (a killed script, an ended
  # session) resumes exactly from its last finished epoch (`surgwam-train --resume`) into the BUNDLE
  # it started with; otherwise BUNDLE becomes a fresh copy of BASE and the run starts. Delete RUN to
  # start over.
  if [[ -f "$3/done" ]]; then
    echo "== $(date -u +%FT%TZ) $3 finished before: not run again (delete it to start over)" | tee -a "$log"
    return 0
  elif [[ -f "$3/latest.ckpt.safetensors" ]]; then
    [[ -d "$4" ]] || { echo "$3 has a checkpoint but its bundle $4 is gone: delete $3 to start over" >&2; return 1; }
    RAYON_NUM_THREADS=1 step "train-$(basename "$3")" "$BIN/surgwam-train" --config "$2" --out "$3" --bundle "$4" --resume --no-progress || return
  else
    rm -rf "$3" "$4"
    cp -r "$1" "$4" || return
    RAYON_NUM_THREADS=1 step "train-$(basename "$3")" "$BIN/surgwam-train" --config "$2" --out "$3" --bundle "$4" --no-progress || return
  fi
  touch "$3/done"
}
train_side_by_side() { # train_side_by_side BASE CONFIG_A RUN_A BUNDLE_A CONFIG_B RUN_B BUNDLE_B
  # Two trainings at once, one thread each (train_or_resume each, so running the script again
  # resumes both); each step is named by its run; fails if either does, after both have ended.
  local pid status=0
  train_or_resume "$1" "$2" "$3" "$4" &
  pid=$!
  train_or_resume "$1" "$5" "$6" "$7" || status=$?
  wait "$pid" || status=$?
  return "$status"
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

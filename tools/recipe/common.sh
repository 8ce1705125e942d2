# Shared by the stage scripts of tools/recipe (sourced, not run): `step` runs one command of a stage
# under GNU time, logging its start, end, wall time and peak RSS to $log; `synth` makes a synthetic
# set once, keeping one that is already complete. The caller sets BIN (the release binaries) and log.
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

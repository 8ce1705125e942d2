#!/usr/bin/env bash
# Tests common.sh's resumable training (train_or_resume, train_side_by_side) against a stub trainer,
# so a rerun of a stage script after an ended session is known to resume, skip what finished and fail
# loudly, without training anything. Run from anywhere; CI runs it (.ci/run).
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
mkdir -p "$work/bin" "$work/base"
echo 'stub = true' > "$work/base/config.toml"
# The stub records its arguments, leaves a checkpoint as a real run does after its first epoch, and
# exits 3 when FAIL names its run directory.
cat > "$work/bin/surgwam-train" <<'EOF'
#!/usr/bin/env bash
out="" prev=""
for a in "$@"; do [[ $prev == --out ]] && out=$a; prev=$a; done
echo "$*" >> "$CALLS"
mkdir -p "$out" && touch "$out/latest.ckpt.safetensors"
[[ -n ${FAIL:-} && $(basename "$out") == "$FAIL" ]] && exit 3
exit 0
EOF
chmod +x "$work/bin/surgwam-train"
export CALLS="$work/calls"
failures=0
pair() { # pair: train_side_by_side on the stub, in $work; prints the exit status
  (
    cd "$work"
    # shellcheck source=tools/recipe/common.sh
    source "$here/common.sh"
    BIN="$work/bin" log="$work/log"
    status=0
    train_side_by_side base ca ra ba cb rb bb > /dev/null 2>&1 || status=$?
    echo "$status"
  )
}
check() { # check WHAT EXPECTED ACTUAL
  if [[ "$2" == "$3" ]]; then
    echo "ok   $1"
  else
    echo "FAIL $1: expected [$2], got [$3]"
    failures=$((failures + 1))
  fi
}
calls() { sort "$CALLS" 2> /dev/null | tr '\n' ';'; : > "$CALLS"; }

check "fresh pair succeeds" 0 "$(pair)"
check "fresh pair starts both runs" "--config ca --out ra --bundle ba --no-progress;--config cb --out rb --bundle bb --no-progress;" "$(calls)"
check "each bundle is a copy of the base" "stub = true stub = true" "$(cat "$work/ba/config.toml") $(cat "$work/bb/config.toml")"
check "finished runs are marked" "yes" "$([[ -f $work/ra/done && -f $work/rb/done ]] && echo yes)"

check "rerun succeeds" 0 "$(pair)"
check "rerun trains nothing" "" "$(calls)"

rm "$work/ra/done"
echo kept > "$work/ba/trained"
check "a stopped run resumes" 0 "$(pair)"
check "only the stopped run is resumed" "--config ca --out ra --bundle ba --resume --no-progress;" "$(calls)"
check "a resumed run keeps its bundle" "kept" "$(cat "$work/ba/trained")"

rm -rf "$work/rb"
check "a failing run fails the pair" 3 "$(FAIL=rb pair)"
check "the failing run is not marked finished" "no" "$([[ -f $work/rb/done ]] && echo yes || echo no)"
check "the failure is logged" "1" "$(grep -c 'FAILED train-rb (exit 3)' "$work/log")"
: > "$CALLS"

rm -rf "$work/ba" "$work/ra/done"
check "a checkpoint without its bundle is refused" 1 "$(pair)"
check "a refused run is not started over" "no" "$(grep -q 'out ra' "$CALLS" && echo yes || echo no)"

if ((failures)); then
  echo "$failures check(s) failed" >&2
  exit 1
fi
echo "common.sh: all checks passed"

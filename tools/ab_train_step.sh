#!/bin/bash
# Candle against candle: the training step of two surgwam binaries (two builds), one process at a
# time, in the order A B, B A, A B, ... so that a slow spell of this shared machine falls on both, each
# pinned to one CPU with one thread. Prints one line per process (binary, step s, backward s) and
# then the median of the per-pair ratios B / A. docs/PERFORMANCE.md, "Three fewer kinds of graph
# node", shows how it was used.
#
#   tools/ab_train_step.sh A_BINARY B_BINARY [PRESET] [RUNS] [PAIRS] [CPU]
#   tools/ab_train_step.sh /tmp/before/surgwam target/release/surgwam tiny 8 10
set -euo pipefail
cd "$(dirname "$0")/.."
a=${1:?usage: tools/ab_train_step.sh A_BINARY B_BINARY [PRESET] [RUNS] [PAIRS] [CPU]}
b=${2:?usage: tools/ab_train_step.sh A_BINARY B_BINARY [PRESET] [RUNS] [PAIRS] [CPU]}
preset=${3:-tiny}
runs=${4:-8}
pairs=${5:-10}
cpu=${6:-0}
for bin in "$a" "$b"; do
  [ -x "$bin" ] || { echo "not an executable: $bin" >&2; exit 2; }
done
log=$(mktemp)
report=$(mktemp)
trap 'rm -f "$log" "$report"' EXIT
for p in $(seq 1 "$pairs"); do
  if [ $((p % 2)) = 1 ]; then order="A B"; else order="B A"; fi
  for side in $order; do
    if [ "$side" = A ]; then bin=$a; else bin=$b; fi
    rm -f "$report"
    if ! taskset -c "$cpu" "$bin" bench --preset "$preset" --what train --runs "$runs" --threads 1 \
      --json "$report" > /dev/null 2>&1; then
      echo "the bench failed: $bin" >&2
      exit 1
    fi
    # The JSON report's candle train item: step and backward medians in seconds.
    read -r step backward < <(python3 -c 'import json, sys
t = json.load(open(sys.argv[1]))["candle"]["train"]
print(t["step_s"], t["backward_s"])' "$report")
    echo "$p $side $step $backward" | tee -a "$log"
  done
done
python3 - "$log" <<'PY'
import statistics, sys
rows = [line.split() for line in open(sys.argv[1])]
by = {(int(p), side): (float(s), float(bw)) for p, side, s, bw in rows}
pairs = sorted({p for p, _ in by})
step = [by[p, "B"][0] / by[p, "A"][0] for p in pairs]
back = [by[p, "B"][1] / by[p, "A"][1] for p in pairs]
mean = lambda side, i: statistics.mean(by[p, side][i] for p in pairs)
print(f"step A {mean('A', 0):.4f} s, B {mean('B', 0):.4f} s (means)")
print(f"B / A per pair: median {statistics.median(step):.3f}, range {min(step):.3f}-{max(step):.3f}, "
      f"{sum(r < 1 for r in step)} of {len(step)} below 1; backward median {statistics.median(back):.3f}")
PY

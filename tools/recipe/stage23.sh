#!/usr/bin/env bash
# Stage 23 (an experiment on top of the shipped recipe; docs/ABLATION.md, "Stage 23"): composers
# whose motion layers hand the frames after the third future step over to the pivot layers
# (`[decoder.composer] motion_layers_until = 3`): R from scratch (two threads), RQ from stage 20's
# composer (runs/stage20/bundle, one thread), side by side. Run from the repository root after
# `cargo build --release`; BIN and OUT may be overridden. Logs the wall time and peak RSS of every
# step (GNU time) to OUT/stage23.log. Each trained bundle is written back with `composition =
# "composer"` and converted to f16 as it would ship; whether anything ships is decided on
# validation afterwards.
set -euo pipefail
# shellcheck source=tools/recipe/common.sh
source "$(dirname "$0")/common.sh"
recipe_start stage23 runs/stage23
[[ -f runs/stage20/bundle/composer.safetensors ]] || { echo "stage 20's bundle is missing: run stage 20 first" >&2; exit 1; }
rm -rf "$OUT/bR" "$OUT/bRQ"
cp -r weights "$OUT/bR"
cp -r runs/stage20/bundle "$OUT/bRQ"
add_handover() { # add_handover BUNDLE COMPOSITION: pivot layers, the hand-over, the composition named
  python3 - "$1/config.toml" "$2" <<'PY'
import re, sys
path, composition = sys.argv[1], sys.argv[2]
text = open(path).read()
text = re.sub(r'^composition = ".*"$', f'composition = "{composition}"', text, count=1, flags=re.M)
if not re.search(r"^pivot_layers = ", text, flags=re.M):
    text = re.sub(r"^(motion_layers = 4)$", r"\1\npivot_layers = 8", text, count=1, flags=re.M)
if not re.search(r"^motion_layers_until = ", text, flags=re.M):
    text = re.sub(r"^(pivot_layers = 8)$", r"\1\nmotion_layers_until = 3", text, count=1, flags=re.M)
assert "motion_layers_until = 3" in text and f'composition = "{composition}"' in text, text
open(path, "w").write(text)
PY
  (cd "$1" && sha256sum -- config.toml *.safetensors > SHA256SUMS)
}
rm "$OUT/bR/composer.safetensors" # R starts from scratch: the shipped file has H's shape
add_handover "$OUT/bR" direct
add_handover "$OUT/bRQ" composer
RAYON_NUM_THREADS=1 step train-rq "$BIN/surgwam-train" --config configs/tiny-composer-handover-from-q.toml \
  --out "$OUT/rq" --bundle "$OUT/bRQ" --no-progress &
pid=$!
step train-r "$BIN/surgwam-train" --config configs/tiny-composer-handover.toml --out "$OUT/r" --bundle "$OUT/bR" --no-progress
wait "$pid"
add_handover "$OUT/bR" composer
to_f16 "$OUT/bR" "$OUT/bRQ"
echo "== $(date -u +%FT%TZ) stage 23 done: $OUT/bR-16 $OUT/bRQ-16" | tee -a "$log"

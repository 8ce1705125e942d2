#!/usr/bin/env bash
# Stage 33 (docs/ABLATION.md, "Stage 33"): stage 32 with twice its epochs again (sixteen each), both
# predictors from a fresh initialisation on the shipped bundle's frozen parts and neighbour bank, on
# stage 19's seed-44 clips, side by side on one thread each. About 2 h 40 min of training on two cores,
# so it may outlive a session: run again, it resumes each trainer exactly from its last finished epoch
# (`surgwam-train --resume`) instead of starting over, and a finished trainer is not run again. Run
# from the repository root after `cargo build --release`; BIN and OUT may be overridden. Builds
# OUT/b-longer (f32) and OUT/b-longer-16 (f16, as it would ship); whether either predictor ships is
# decided on validation afterwards by the rule in docs/ABLATION.md. Logs to OUT/stage33.log.
set -euo pipefail
# shellcheck source=tools/recipe/common.sh
source "$(dirname "$0")/common.sh"
recipe_start stage33 runs/stage33
echo "== $(date -u +%FT%TZ) stage 33 start" | tee -a "$log"
[[ -d runs/cache-s44 ]] || { echo "stage 33 needs stage 19's seed-44 data and caches (tools/recipe/stage19.sh)" >&2; exit 1; }
[[ -d "$OUT/b-frozen" ]] || step convert-f32 "$BIN/surgwam" convert --weights weights --out "$OUT/b-frozen" --dtype f32
# train_pair trains both side by side (resuming a stopped trainer, skipping a finished one:
# common.sh's train_or_resume) and merges them into b-longer.
train_pair "$OUT/b-frozen" configs/tiny-predictor-scratch-longer-chunked.toml runs/scratch-longer-chunked \
  configs/tiny-predictor-scratch-longer-oneshot.toml runs/scratch-longer-oneshot "$OUT/b-longer"
to_f16 "$OUT/b-longer"
echo "== $(date -u +%FT%TZ) stage 33 done: $OUT/b-longer, $OUT/b-longer-16" | tee -a "$log"

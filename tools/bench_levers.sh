#!/bin/bash
# The lever tables of docs/PERFORMANCE.md: one `surgwam bench` run per row, in order, on both presets.
# Row a is the commit before the levers (6bd188a), built once into its own target directory; rows b-f
# are the current build with levers switched off (SURGWAM_DISABLE_KERNELS, SURGWAM_MALLOC_TUNING).
# Set BASE (a surgwam binary built from the base commit) to skip building it.
# Needs tools/.venv with torch (docs/PERFORMANCE.md, "Commands"). About 12 minutes on 2 cores.
set -euo pipefail
cd "$(dirname "$0")/.."
BASE_COMMIT=${BASE_COMMIT:-6bd188a}
BASE_DIR=${BASE_DIR:-/tmp/surgwam-base}
BASE=${BASE:-$BASE_DIR/target/release/surgwam}
if [ ! -x "$BASE" ]; then
  git worktree add -f "$BASE_DIR" "$BASE_COMMIT"
  (cd "$BASE_DIR" && cargo build --release --bin surgwam)
fi
cargo build --release --bin surgwam
CUR=target/release/surgwam
T=tools/.venv/bin/python
OUT=runs/levers
mkdir -p "$OUT"
W=matmul,encoder,predictor,decoder,forecast
for preset in surgmotion-vitl tiny; do
  if [ "$preset" = tiny ]; then R=20; else R=3; fi
  echo "== a baseline $preset"
  "$BASE" bench --preset $preset --runs $R --what $W --torch $T --json $OUT/$preset-a.json | tail -16
  echo "== b + AVX-512 GEMM"
  SURGWAM_DISABLE_KERNELS=all SURGWAM_MALLOC_TUNING=0 $CUR bench --preset $preset --runs $R --what $W --json $OUT/$preset-b.json | tail -14
  echo "== c + malloc reuse"
  SURGWAM_DISABLE_KERNELS=all $CUR bench --preset $preset --runs $R --what $W --json $OUT/$preset-c.json | tail -14
  echo "== d + fused attention"
  SURGWAM_DISABLE_KERNELS=linear,layer_norm,weight_layout,spin_pool $CUR bench --preset $preset --runs $R --what $W --json $OUT/$preset-d.json | tail -14
  echo "== e + linear epilogues, LayerNorm"
  SURGWAM_DISABLE_KERNELS=weight_layout,spin_pool $CUR bench --preset $preset --runs $R --what $W --json $OUT/$preset-e.json | tail -14
  echo "== f + weights stored [in, out]"
  SURGWAM_DISABLE_KERNELS=spin_pool $CUR bench --preset $preset --runs $R --what $W --json $OUT/$preset-f.json | tail -14
  echo "== g + spinning pool, every GEMM split by rows; h: the stream item"
  $CUR bench --preset $preset --runs $R --what $W,stream --torch $T --json $OUT/$preset-g.json | tail -20
done

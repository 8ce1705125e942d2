#!/usr/bin/env python3
"""The PyTorch peer of `surgwam bench --what gemm`: the predictor training step's matrix products,
one shape at a time, on the operands candle used.

    python tools/torch_gemm_reference.py --shapes shapes.json --check candle_products.safetensors \
        --threads 1 [--cpu C] [--serve] --json out.json

shapes.json is the list `surgwam bench` writes (name, kind, m, n, k per product). Each operand is
made by the formula of `src/bench/gemm.rs` (value i of operand w: ((i + 7 w) 2654435761 mod 1009)
/ 1009 - 1/2), and each product is computed as eager PyTorch training computes it: x @ W.t() for a
linear forward (kind x_wt, W [n, k]), g @ W for its input gradient (g_w), g.t() @ x for its weight
gradient (gt_x, g [k, m]). Before timing, every product is compared with candle's
(||torch - candle|| / ||candle|| in the L2 norm, at most 1e-4); the report says which, and
`parity.ok` is false if any differs, in which case nothing is timed and it exits 1. Without
--serve that check is all it does. With --serve (how `surgwam bench` runs it, so that the two sides
take turns) it prints `ready` after the check and then times one product per `time I` line read
from stdin, answering each with a JSON line {"s": seconds}, until `done`; the report then holds the
best of the served timings.
"""
import argparse
import json
import math
import os
import sys
import time

import numpy as np
import torch
from safetensors.numpy import load_file

TOLERANCE = 1e-4


def operand(length: int, which: int) -> torch.Tensor:
    i = np.arange(length, dtype=np.uint64) + np.uint64(7 * which)
    v = ((i * np.uint64(2654435761)) % np.uint64(1009)).astype(np.float32) / np.float32(1009.0) - np.float32(0.5)
    return torch.from_numpy(v)


def product_fn(kind: str, m: int, n: int, k: int):
    a = operand(m * k, 0)
    b = operand(n * k, 1)
    if kind == "x_wt":
        x, w = a.view(m, k), b.view(n, k)
        return lambda: x @ w.t()
    if kind == "g_w":
        g, w = a.view(m, k), b.view(k, n)
        return lambda: g @ w
    if kind == "gt_x":
        g, x = a.view(k, m), b.view(k, n)
        return lambda: g.t() @ x
    raise SystemExit(f"unknown product kind {kind!r}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shapes", required=True)
    ap.add_argument("--check", required=True, help="candle's products (out0, out1, ...)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--cpu", type=int, help="pin this process to this CPU (surgwam bench passes the one it pinned itself to)")
    ap.add_argument("--serve", action="store_true", help="after the check, time one product per 'time I' line on stdin")
    ap.add_argument("--json", required=True)
    args = ap.parse_args()
    if args.cpu is not None:
        os.sched_setaffinity(0, {args.cpu})
    torch.set_num_threads(max(1, args.threads))
    shapes = json.load(open(args.shapes))
    expected = load_file(args.check)
    fns, worst, ok, rels = [], 0.0, True, []
    with torch.no_grad():
        for i, s in enumerate(shapes):
            m, n, k = int(s["m"]), int(s["n"]), int(s["k"])
            f = product_fn(s["kind"], m, n, k)
            out = f()  # also the warm-up
            want = torch.from_numpy(expected[f"out{i}"]).to(torch.float64)
            if tuple(want.shape) != (m, n):
                print(f"{s['name']}: candle's product is {tuple(want.shape)}, not {(m, n)}", file=sys.stderr)
                rel = float("inf")
            else:
                rel = float((out.to(torch.float64) - want).norm() / want.norm().clamp_min(1e-30))
            # NaN (a product that is not finite) fails too, and JSON has no NaN: it is written as null.
            if not math.isfinite(rel):
                rel = float("inf")
            worst = max(worst, rel)
            ok = ok and rel <= TOLERANCE
            fns.append(f)
            rels.append(rel)
        best = [float("inf")] * len(fns)

        def timed(i):
            t = time.perf_counter()
            fns[i]()
            dt = time.perf_counter() - t
            best[i] = min(best[i], dt)
            return dt

        if not ok:
            print("gemm parity FAILED: nothing timed", file=sys.stderr)
        elif args.serve:
            print("ready", flush=True)
            for line in sys.stdin:
                words = line.split()
                if words == ["done"]:
                    break
                if len(words) != 2 or words[0] != "time" or not words[1].isdigit() or int(words[1]) >= len(fns):
                    print(f"unknown command {line.strip()!r}", file=sys.stderr)
                    return 2
                print(json.dumps({"s": timed(int(words[1]))}), flush=True)
    items = []
    for s, b, rel in zip(shapes, best, rels):
        m, n, k = int(s["m"]), int(s["n"]), int(s["k"])
        timed_ok = math.isfinite(b)
        items.append({
            "name": s["name"], "kind": s["kind"], "m": m, "n": n, "k": k,
            "best_s": b if timed_ok else None,
            "gflops": 2.0 * m * n * k / b / 1e9 if timed_ok else None,
            "relative_difference": rel if math.isfinite(rel) else None,
        })
    report = {
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cpus": sorted(os.sched_getaffinity(0)),
        "mkl": torch.backends.mkl.is_available(),
        "items": items,
        "parity": {"ok": ok, "max_relative": worst if math.isfinite(worst) else None, "tolerance": TOLERANCE},
    }
    with open(args.json, "w") as fh:
        json.dump(report, fh, indent=2)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

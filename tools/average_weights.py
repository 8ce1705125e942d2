#!/usr/bin/env python3
"""Average two safetensors files of the same model, tensor by tensor (a "weight soup").

    python3 tools/average_weights.py A.safetensors B.safetensors OUT.safetensors [--weight-b 0.5]

OUT = (1 - w) A + w B, computed in float64 and stored in A's dtype. Both files must hold exactly the
same tensor names, shapes and dtypes, and every value must be finite; otherwise it exits with an
error and writes nothing. Used by docs/ABLATION.md (stage 21) to average a predictor with its own
one-epoch fine-tune. Needs numpy and safetensors (tools/requirements-bench.txt).
"""
import argparse
import os
import sys

import numpy as np
from safetensors.numpy import load_file, save_file


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("out")
    ap.add_argument("--weight-b", type=float, default=0.5, help="w in (1 - w) A + w B, in [0, 1]")
    args = ap.parse_args()
    w = args.weight_b
    if not (0.0 <= w <= 1.0):
        sys.exit(f"--weight-b must lie in [0, 1], got {w}")
    a, b = load_file(args.a), load_file(args.b)
    if a.keys() != b.keys():
        only_a = sorted(a.keys() - b.keys())[:5]
        only_b = sorted(b.keys() - a.keys())[:5]
        sys.exit(f"the files hold different tensors: only in A {only_a}, only in B {only_b}")
    out = {}
    for name, ta in a.items():
        tb = b[name]
        if ta.shape != tb.shape or ta.dtype != tb.dtype:
            sys.exit(f"{name}: A is {ta.dtype}{list(ta.shape)}, B is {tb.dtype}{list(tb.shape)}")
        mixed = (1.0 - w) * ta.astype(np.float64) + w * tb.astype(np.float64)
        if not np.isfinite(mixed).all():
            sys.exit(f"{name}: the average holds a value that is not finite")
        out[name] = mixed.astype(ta.dtype)
    tmp = args.out + ".tmp"
    save_file(out, tmp)
    os.replace(tmp, args.out)
    print(f"{args.out}: {len(out)} tensors, (1 - {w}) A + {w} B")
    return 0


if __name__ == "__main__":
    sys.exit(main())

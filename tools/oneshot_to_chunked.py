#!/usr/bin/env python3
"""Give a bundle's chunked predictor the one-shot predictor's weights (stage 13, docs/ABLATION.md).

The two predictors of a bundle differ in one tensor: `future_embed`, one learned query per predicted
step ([horizon, hidden] for one-shot, [chunk, hidden] for chunked). Everything else has the same name
and shape. This writes BUNDLE/predictor_chunked.safetensors from BUNDLE/predictor_oneshot.safetensors
with `future_embed` cut to the chunked predictor's first `chunk` rows (the one-shot queries for
t+1..t+chunk), keeps the chunked file's metadata, and rewrites BUNDLE/SHA256SUMS.

Standard library only: a safetensors file is an 8-byte little-endian header length, a JSON header
naming each tensor's dtype, shape and byte range, then the bytes.

    python3 tools/oneshot_to_chunked.py BUNDLE
"""
import hashlib
import json
import os
import struct
import sys


def read(path):
    with open(path, "rb") as f:
        data = f.read()
    if len(data) < 8:
        sys.exit(f"{path}: truncated (no header length)")
    (n,) = struct.unpack("<Q", data[:8])
    if 8 + n > len(data):
        sys.exit(f"{path}: truncated (header of {n} bytes past the end)")
    header = json.loads(data[8 : 8 + n])
    meta = header.pop("__metadata__", None)
    base = 8 + n
    tensors = {}
    for name, info in header.items():
        start, end = info["data_offsets"]
        if base + end > len(data):
            sys.exit(f"{path}: truncated ({name} past the end)")
        tensors[name] = (info["dtype"], info["shape"], data[base + start : base + end])
    return tensors, meta


def write(path, tensors, meta):
    header, blobs, offset = {}, [], 0
    for name in sorted(tensors):
        dtype, shape, raw = tensors[name]
        header[name] = {"dtype": dtype, "shape": shape, "data_offsets": [offset, offset + len(raw)]}
        offset += len(raw)
        blobs.append(raw)
    if meta:
        header["__metadata__"] = meta
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * ((8 - len(text) % 8) % 8)
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        f.write(struct.pack("<Q", len(text)))
        f.write(text)
        for raw in blobs:
            f.write(raw)
    os.replace(tmp, path)


def main():
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    bundle = sys.argv[1]
    oneshot, _ = read(os.path.join(bundle, "predictor_oneshot.safetensors"))
    chunked, meta = read(os.path.join(bundle, "predictor_chunked.safetensors"))
    if set(oneshot) != set(chunked):
        sys.exit(f"the predictors hold different tensors: {sorted(set(oneshot) ^ set(chunked))}")
    out = {}
    for name, (dtype, shape, raw) in oneshot.items():
        c_dtype, c_shape, _ = chunked[name]
        if dtype != c_dtype:
            sys.exit(f"{name}: one-shot {dtype}, chunked {c_dtype}")
        if shape == c_shape:
            out[name] = (dtype, shape, raw)
        elif name.endswith("future_embed") and shape[1:] == c_shape[1:] and c_shape[0] <= shape[0]:
            row = len(raw) // shape[0]
            out[name] = (dtype, c_shape, raw[: c_shape[0] * row])
            print(f"{name}: {shape} -> {c_shape} (the first {c_shape[0]} one-shot queries)")
        else:
            sys.exit(f"{name}: one-shot {shape} and chunked {c_shape} cannot be matched")
    write(os.path.join(bundle, "predictor_chunked.safetensors"), out, meta)
    names = sorted(f for f in os.listdir(bundle) if f.endswith(".safetensors") or f == "config.toml")
    with open(os.path.join(bundle, "SHA256SUMS"), "w") as sums:
        for name in names:
            with open(os.path.join(bundle, name), "rb") as f:
                sums.write(f"{hashlib.sha256(f.read()).hexdigest()}  {name}\n")
    print(f"wrote {bundle}/predictor_chunked.safetensors and {bundle}/SHA256SUMS")


if __name__ == "__main__":
    main()

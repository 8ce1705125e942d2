#!/usr/bin/env python3
"""PyTorch eager reference of the surgwam world model: the peer that `surgwam bench --torch` times.

It re-implements, from src/model/ and with the same safetensors keys, the frozen V-JEPA 2 encoder
(with its 3D RoPE quirk), the causal (frame t-1, frame t) step clips, the joint predictor of eqs.
(3)-(7), the decoder, and the chunked (slide_window) and one-shot rollouts. It reads a model bundle
directory: config.toml + encoder / decoder / predictor_{chunked,oneshot}.safetensors.

    # parity against candle's outputs (written by `surgwam bench export-reference --out DIR`)
    python tools/torch_reference.py --bundle DIR/bundle --check DIR/input.safetensors DIR/candle_outputs.safetensors
    # the committed fixture of tests/bench_parity.rs (see tests/fixtures/bench/README.md)
    python tools/torch_reference.py --bundle DIR/bundle --input DIR/input.safetensors --write-fixture tests/fixtures/bench
    # timings (JSON): encoder per history step, predictor per chunk, decoder per frame, forecast p50/p95
    python tools/torch_reference.py --bundle DIR/bundle --input DIR/input.safetensors --bench --runs 5 --threads 2

Output names: encoder.{mid,last} [1, K, n, d]; per mode: {mode}.{mid,last} [1, H, n, d],
{mode}.points [1, H, 2], {mode}.frames [1, H, 3, s, s] (decoded, clamped to [0, 1]).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import math
import sys
import time
import tomllib
from pathlib import Path

import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

TOL = 1e-4
# Fixture subsampling: every stride-th element of the flattened output (points kept whole).
STRIDES = {"mid": 23, "last": 23, "points": 1, "frames": 97}


def linear(w, prefix, x):
    return F.linear(x, w[prefix + ".weight"], w.get(prefix + ".bias"))


def layer_norm(w, prefix, x, eps):
    return F.layer_norm(x, (x.shape[-1],), w[prefix + ".weight"], w[prefix + ".bias"], eps)


def mlp(w, prefix, x):
    return linear(w, prefix + ".fc2", F.gelu(linear(w, prefix + ".fc1", x)))  # exact (erf) GELU


def rope_tables(head_dim, grid, theta):
    """V-JEPA 2 3D RoPE: sections of 2 * ((head_dim // 3) // 2) dims for (time, row, col); inside a
    section the frequencies are TILED [f0..f(s/2-1), f0..f(s/2-1)] while the rotation pairs
    neighbouring dims; the last head_dim - 3 * section dims are not rotated."""
    nt, nh, nw = grid
    section = 2 * ((head_dim // 3) // 2)
    half = section // 2
    i = torch.arange(section, dtype=torch.float64) % half
    omega = theta ** (-i / half)
    t, r, c = torch.meshgrid(torch.arange(nt), torch.arange(nh), torch.arange(nw), indexing="ij")
    pos = torch.stack([t.flatten(), r.flatten(), c.flatten()], 1).double()  # [n, 3]
    angle = (pos[:, :, None] * omega[None, None, :]).reshape(pos.shape[0], 3 * section)
    n = pos.shape[0]
    cos = torch.ones(n, head_dim, dtype=torch.float64)
    sin = torch.zeros(n, head_dim, dtype=torch.float64)
    cos[:, : 3 * section], sin[:, : 3 * section] = angle.cos(), angle.sin()
    return cos.float(), sin.float()


def apply_rope(x, cos, sin):
    x0, x1 = x[..., 0::2], x[..., 1::2]
    swapped = torch.stack([-x1, x0], -1).flatten(-2)  # (x0, x1) -> (-x1, x0)
    return x * cos + swapped * sin


def attention(w, prefix, x, heads, rope, sdpa):
    b, n, c = x.shape
    hd = c // heads
    qkv = linear(w, prefix + ".qkv", x).reshape(b, n, 3, heads, hd).permute(2, 0, 3, 1, 4)
    q, k, v = qkv[0], qkv[1], qkv[2]
    if rope is not None:
        q, k = apply_rope(q, *rope), apply_rope(k, *rope)
    if sdpa:
        out = F.scaled_dot_product_attention(q, k, v, scale=hd**-0.5)
    else:
        out = torch.softmax((q @ k.transpose(-2, -1)) * hd**-0.5, dim=-1) @ v
    return linear(w, prefix + ".proj", out.transpose(1, 2).reshape(b, n, c))


def block(w, prefix, x, heads, eps, rope=None, sdpa=True):
    x = x + attention(w, prefix + ".attn", layer_norm(w, prefix + ".norm1", x, eps), heads, rope, sdpa)
    return x + mlp(w, prefix + ".mlp", layer_norm(w, prefix + ".norm2", x, eps))


def blend_matrix(grid, patch, overlap):
    """[grid patch, grid painted]: where pixel u of token i's painted patch lands, with its weight."""
    painted, side = patch + 2 * overlap, grid * patch
    s = torch.zeros(side, grid * painted, dtype=torch.float64)
    for i in range(grid):
        for u in range(painted):
            y = i * patch + u - overlap
            if 0 <= y < side:
                s[y, i * painted + u] = min((u + 0.5) / (2 * overlap), (painted - u - 0.5) / (2 * overlap), 1.0)
    return (s / s.sum(1, keepdim=True)).float()


class Model:
    def __init__(self, bundle: Path, sdpa: bool = True, device: str = "cpu"):
        self.cfg = tomllib.loads((bundle / "config.toml").read_text())
        self.e, self.p, self.d, self.r = (self.cfg[k] for k in ("encoder", "predictor", "decoder", "rollout"))
        if self.p.get("traj_prior", "constant_velocity") != "constant_velocity":
            # The neighbour prior (a bank search) is not mirrored here; refuse rather than differ.
            raise SystemExit(f"{bundle}: traj_prior {self.p['traj_prior']!r} is not implemented in the PyTorch peer")
        if self.p.get("visual_head_action", "none") != "none":
            raise SystemExit(f"{bundle}: visual_head_action {self.p['visual_head_action']!r} is not implemented in the PyTorch peer")
        self.sdpa = sdpa
        enc = bundle / "encoder.safetensors"  # absent in a training step's directory (predictor stage)
        self.enc = load_file(enc, device=device) if enc.exists() else None
        self.dec = load_file(bundle / "decoder.safetensors", device=device)
        self.pred = {}
        for mode in ("chunked", "oneshot"):
            path = bundle / f"predictor_{mode}.safetensors"
            if path.exists():
                self.pred[mode] = load_file(path, device=device)
        self.mean = torch.tensor(self.e["image_mean"], dtype=torch.float32)
        self.std = torch.tensor(self.e["image_std"], dtype=torch.float32)
        e = self.e
        g = e["image_size"] // e["patch_size"]
        self.rope = rope_tables(e["hidden_size"] // e["num_heads"], (1, g, g), e["rope_theta"])

    # ---- encoder -------------------------------------------------------------------------------
    def encode_steps(self, frames):
        """frames [b, K, 3, s, s] RGB in [0, 1] -> (mid, last), each [b, K, n, d]."""
        e = self.e
        b, k, c, h, wd = frames.shape
        x = (frames - self.mean.view(1, 1, 3, 1, 1)) / self.std.view(1, 1, 3, 1, 1)
        if self.cfg["causal_rule"] == "previous_and_current":
            prev = torch.tensor([max(t - 1, 0) for t in range(k)])
            clips = torch.stack([x[:, prev], x], 3)  # [b, k, c, 2, h, w]
        else:
            clips = torch.stack([x] * e["tubelet_size"], 3)
        clips = clips.reshape(b * k, c, e["tubelet_size"], h, wd)
        w = self.enc
        ps, kt = e["patch_size"], e["tubelet_size"]
        tokens = F.conv3d(clips, w["patch_embed.proj.weight"], w["patch_embed.proj.bias"], stride=(kt, ps, ps))
        x = tokens.flatten(2).transpose(1, 2)  # tokens ordered time, row, column
        eps, mid = e["layer_norm_eps"], None
        for i in range(e["num_layers"]):
            x = block(w, f"blocks.{i}", x, e["num_heads"], eps, self.rope, self.sdpa)
            if i == e["mid_layer"]:
                mid = layer_norm(w, "norm", x, eps)
        last = layer_norm(w, "norm", x, eps)
        n, d = last.shape[1], last.shape[2]
        return mid.reshape(b, k, n, d), last.reshape(b, k, n, d)

    # ---- predictor, eqs. (3)-(7) -----------------------------------------------------------------
    def predict(self, mode, mid, last, points):
        w, p = self.pred[mode], self.p
        eps, heads, sdpa = p["layer_norm_eps"], p["num_heads"], self.sdpa
        b, k, n, de = mid.shape
        prev = torch.cat([points[:, :1], points[:, :-1]], 1)  # p_0's velocity is 0
        feats = torch.cat([2.0 * points - 1.0, (points - prev) * p["traj_velocity_scale"]], 2)
        x = (
            linear(w, "phi_mid", mid)
            + linear(w, "phi_final", last)
            + mlp(w, "phi_traj", feats)[:, :, None, :]
            + w["time_embed"][None, :, None, :]
            + w["space_embed"]
        )
        d = x.shape[-1]
        for i in range(p["num_layers"]):
            t = x.transpose(1, 2).reshape(b * n, k, d)
            t = block(w, f"blocks.{i}.temporal", t, heads, eps, sdpa=sdpa).reshape(b, n, k, d).transpose(1, 2)
            x = block(w, f"blocks.{i}.spatial", t.reshape(b * k, n, d), heads, eps, sdpa=sdpa).reshape(b, k, n, d)
        steps_repr = x[:, k - 1 : k] + w["future_embed"][None, :, None, :]  # [b, s, n, d]
        s = steps_repr.shape[1]
        v = steps_repr.reshape(b * s, n, d)
        for i in range(p["visual_head_layers"]):
            v = block(w, f"visual_head.blocks.{i}", v, heads, eps, sdpa=sdpa)
        delta = linear(w, "visual_head.out", layer_norm(w, "visual_head.norm", v, eps)).reshape(b, s, n, 2 * de)
        grids = delta + torch.cat([mid[:, k - 1 : k], last[:, k - 1 : k]], 3)
        p_last = points[:, k - 1 : k]
        vel = p_last - points[:, k - 2 : k - 1]
        pooled = layer_norm(w, "traj_head.norm", steps_repr.mean(2), eps)
        feats_kind = p.get("traj_head_features", "raw")
        if feats_kind == "scaled":
            head = torch.cat([2.0 * p_last - 1.0, vel * p["traj_velocity_scale"]], 2)
        elif feats_kind == "history":
            steps_v = (points[:, 1:] - points[:, :-1]) * p["traj_velocity_scale"]
            head = torch.cat([2.0 * p_last - 1.0, steps_v.reshape(b, 1, -1)], 2)
        else:
            head = torch.cat([p_last, vel], 2)
        head_in = torch.cat([pooled, head.expand(b, s, head.shape[2])], 2)
        j = torch.arange(1, s + 1, dtype=points.dtype).view(1, s, 1)
        pts = p_last + vel * j + mlp(w, "traj_head.mlp", head_in)
        return grids[..., :de], grids[..., de:], pts

    def rollout(self, mode, mid, last, points, horizon):
        if mode == "oneshot":
            m, l, p = self.predict(mode, mid, last, points)
            return m[:, :horizon], l[:, :horizon], p[:, :horizon]
        chunk, outs = self.r["chunk"], []
        for _ in range(horizon // chunk):
            pred = self.predict(mode, mid, last, points)
            # slide_window: drop the oldest `chunk` states, append the predictions.
            mid, last, points = (torch.cat([a[:, chunk:], c], 1) for a, c in zip((mid, last, points), pred))
            outs.append(pred)
        return tuple(torch.cat([o[i] for o in outs], 1) for i in range(3))

    # ---- decoder ---------------------------------------------------------------------------------
    def decode(self, grids, clamp=True):
        """grids [f, n, 2 de] -> RGB [f, 3, s, s], clamped to [0, 1] (unless not `clamp`: what the
        training losses see, as candle's Decoder::forward)."""
        w, dc = self.dec, self.d
        x = linear(w, "embed", grids) + w["pos_embed"]
        for i in range(dc["num_layers"]):
            x = block(w, f"blocks.{i}", x, dc["num_heads"], dc["layer_norm_eps"], sdpa=self.sdpa)
        patches = linear(w, "to_pixels", layer_norm(w, "norm", x, dc["layer_norm_eps"]))
        f, p = grids.shape[0], self.e["patch_size"]
        g = self.e["image_size"] // p
        m = dc.get("patch_overlap", 0)
        if m == 0:
            img = patches.reshape(f, g, g, 3, p, p).permute(0, 3, 1, 4, 2, 5).reshape(f, 3, g * p, g * p)
        else:
            # Overlapping painted patches (side p + 2m), blended by linear ramps: image = S E S^T.
            lp = p + 2 * m
            e = patches.reshape(f, g, g, 3, lp, lp).permute(0, 3, 1, 4, 2, 5).reshape(f * 3, g * lp, g * lp)
            s_mat = blend_matrix(g, p, m)
            img = (s_mat @ e @ s_mat.T).reshape(f, 3, g * p, g * p)
        img = img * self.std.view(1, 3, 1, 1) + self.mean.view(1, 3, 1, 1)
        return img.clamp(0.0, 1.0) if clamp else img

    def decode_steps(self, mid, last, clamp=True):
        b, s, n, _ = mid.shape
        img = self.decode(torch.cat([mid, last], 3).reshape(b * s, n, -1), clamp)
        return img.reshape(b, s, *img.shape[1:])

    def forecast(self, frames, points, mode, horizon, decode=True):
        mid, last = self.encode_steps(frames)
        m, l, p = self.rollout(mode, mid, last, points, horizon)
        return m, l, p, (self.decode_steps(m, l) if decode else None)

    def outputs(self, frames, points):
        mid, last = self.encode_steps(frames)
        out = {"encoder.mid": mid, "encoder.last": last}
        for mode in self.pred:  # the history is encoded once for both modes
            m, l, p = self.rollout(mode, mid, last, points, self.r["horizon"])
            img = self.decode_steps(m, l)
            out.update({f"{mode}.mid": m, f"{mode}.last": l, f"{mode}.points": p, f"{mode}.frames": img})
        return {k: v.contiguous() for k, v in out.items()}


# bf16 (autocast against candle's bf16 path): both sides round every product's operands to bf16, in
# different places (autocast also runs attention in bf16), so the bound is relative to each output's
# largest magnitude: 3 %, against the 2 % that tests/precision.rs allows one side against f32.
BF16_REL_TOL = 0.03


def check(model, inputs, expected_path, dtype="f32"):
    expected = load_file(expected_path)
    got = {k: v.float().cpu() for k, v in model.outputs(inputs["frames"], inputs["points"]).items()}
    errors, relative = {}, {}
    for name, want in sorted(expected.items()):
        if name not in got or got[name].shape != want.shape:
            errors[name] = relative[name] = float("inf")
        else:
            errors[name] = (got[name] - want).abs().max().item()
            relative[name] = errors[name] / max(want.abs().max().item(), 1e-12)
    worst = max(errors.values())
    for name, err in errors.items():
        print(f"parity {name:<16} max abs {err:.3e} relative {relative[name]:.3e}", file=sys.stderr)
    if dtype == "bf16":
        worst_rel = max(relative.values())
        return {"max_abs": worst, "max_relative": worst_rel, "per_output": errors, "ok": worst_rel <= BF16_REL_TOL,
                "tolerance": BF16_REL_TOL, "tolerance_kind": "relative to each output's largest magnitude"}
    return {"max_abs": worst, "per_output": errors, "ok": worst <= TOL, "tolerance": TOL}


def sha256(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def write_fixture(model, inputs, input_path, bundle, out: Path, seed, preset):
    """The committed fixture: subsampled PyTorch outputs, per-step means, and the hashes of what was read."""
    got = {k: v.cpu() for k, v in model.outputs(inputs["frames"], inputs["points"]).items()}
    tensors, strides = {}, {}
    for name, t in got.items():
        stride = STRIDES[name.split(".")[1]]
        strides[name] = stride
        tensors[name] = t.flatten()[::stride].contiguous()
        steps = t.shape[1]
        tensors[name + ".step_mean"] = t.double().reshape(steps, -1).mean(1).float()
    out.mkdir(parents=True, exist_ok=True)
    save_file(tensors, out / "expected.safetensors", metadata={"source": "tools/torch_reference.py"})
    files = ["encoder.safetensors", "decoder.safetensors", "predictor_chunked.safetensors", "predictor_oneshot.safetensors"]
    manifest = {
        "preset": preset,
        "seed": seed,
        "strides": strides,
        "tolerance": TOL,
        "torch": torch.__version__,
        "sha256": {"input.safetensors": sha256(input_path), **{f: sha256(bundle / f) for f in files}},
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    print(f"wrote {out / 'expected.safetensors'} and {out / 'manifest.json'}", file=sys.stderr)


def sync():
    """Waits for the GPU's queued work (CUDA runs asynchronously); nothing on the CPU."""
    if torch.cuda.is_available() and torch.get_default_device().type == "cuda":
        torch.cuda.synchronize()


def timed(runs, fn):
    fn()  # warm-up
    sync()
    times = []
    for _ in range(max(runs, 1)):
        t = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t)
    return sorted(times)


def pct(sorted_times, q):
    return sorted_times[min(max(math.ceil(q * len(sorted_times)), 1), len(sorted_times)) - 1]


def encoder_flops_per_step(e):
    """Same count as harness::encoder_flops_per_step in src/bench/harness.rs."""
    n = (e["image_size"] // e["patch_size"]) ** 2
    d, m = e["hidden_size"], e["mlp_hidden_size"]
    patch = 2 * n * (e["in_channels"] * e["tubelet_size"] * e["patch_size"] ** 2) * d
    blk = 2 * n * d * 3 * d + 2 * n * d * d + 2 * (2 * n * d * m) + 2 * (2 * n * n * d)
    return patch + e["num_layers"] * blk


def bench(model, inputs, runs, dtype="f32"):
    frames, points = inputs["frames"], inputs["points"]
    k, horizon = model.r["history"], model.r["horizon"]
    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)  # on the default device
    if dtype == "bf16":  # the bf16 GEMM autocast runs (oneDNN: AMX or AVX-512 BF16 where the CPU has them)
        a, b = a.bfloat16(), b.bfloat16()
    mm = timed(max(runs, 5), lambda: a @ b)
    enc = timed(runs, lambda: model.encode_steps(frames))
    mid, last = model.encode_steps(frames)
    pred = timed(runs, lambda: model.predict("chunked", mid, last, points))
    grid = torch.cat([mid[:, k - 1], last[:, k - 1]], 2)  # [1, n, 2 de]
    dec = timed(runs, lambda: model.decode(grid))
    fc = timed(runs, lambda: model.forecast(frames, points, "chunked", horizon, True))
    per_step = pct(enc, 0.5) / k
    return {
        "torch_version": torch.__version__,
        "threads": torch.get_num_threads(),
        "device": str(torch.get_default_device()),
        "dtype": dtype,
        "attention": "sdpa" if model.sdpa else "math",
        "matmul_gflops": 2 * 1024**3 / mm[0] / 1e9,
        "encoder_per_step_s": per_step,
        "encoder_gflops": encoder_flops_per_step(model.e) / per_step / 1e9,
        "predictor_per_chunk_s": pct(pred, 0.5),
        "decoder_per_frame_s": pct(dec, 0.5),
        "forecast_p50_s": pct(fc, 0.5),
        "forecast_p95_s": pct(fc, 0.95),
        "forecast_runs": len(fc),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", type=Path, required=True, help="model bundle directory")
    ap.add_argument("--input", type=Path, help="input.safetensors (frames [1,K,3,s,s], points [1,K,2])")
    ap.add_argument("--check", nargs=2, type=Path, metavar=("INPUT", "EXPECTED"), help="parity with candle outputs")
    ap.add_argument("--write-fixture", type=Path, metavar="DIR", help="write the tests/bench_parity.rs fixture")
    ap.add_argument("--seed", type=int, default=0, help="seed recorded in the fixture manifest")
    ap.add_argument("--bench", action="store_true", help="time the model and print JSON")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--attention", choices=["sdpa", "math"], default="sdpa")
    ap.add_argument("--json", type=Path, help="also write the JSON report here")
    ap.add_argument("--device", default="cpu", help="cpu or cuda[:N]: where the weights, inputs and every new tensor live")
    ap.add_argument("--dtype", choices=["f32", "bf16"], default="f32",
                    help="bf16: check and time under torch.autocast(dtype=torch.bfloat16), the weights kept f32")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    # Every tensor the model makes without naming a device (rope tables, aranges, zeros) lands here.
    torch.set_default_device(a.device)
    input_path = a.input or (a.check[0] if a.check else None)
    if input_path is None:
        ap.error("give --input or --check")
    model = Model(a.bundle, sdpa=a.attention == "sdpa", device=a.device)
    inputs = load_file(input_path, device=a.device)
    report = {}
    if a.dtype == "bf16" and a.write_fixture:
        ap.error("--write-fixture writes the f32 fixture; leave out --dtype bf16")
    precision = (torch.autocast(torch.device(a.device).type, dtype=torch.bfloat16) if a.dtype == "bf16"
                 else contextlib.nullcontext())
    with torch.inference_mode(), precision:
        if a.check:
            report["parity"] = check(model, inputs, a.check[1], a.dtype)
        if a.write_fixture:
            write_fixture(model, inputs, input_path, a.bundle, a.write_fixture, a.seed, model.cfg["preset"])
        if a.bench:
            if report.get("parity", {}).get("ok") is False:
                print("parity failed: timing anyway, but the ratios compare different computations", file=sys.stderr)
            report["bench"] = bench(model, inputs, a.runs, a.dtype)
    text = json.dumps(report, indent=1)
    print(text)
    if a.json:
        a.json.write_text(text + "\n")
    return 0 if report.get("parity", {}).get("ok", True) else 1


if __name__ == "__main__":
    sys.exit(main())

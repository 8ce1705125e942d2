#!/usr/bin/env python3
"""PyTorch eager peer of one training step of the chunked predictor stage (`surgwam bench --what
train --torch PYTHON`).

It re-implements, from src/train/{objective,losses,adamw}.rs, the scheduled-sampling rollout
(`training_rollout`: chunks of the predictor of tools/torch_reference.py, the fed-back states mixed
with the truth by candle's Bernoulli draws, detached unless backprop through the rollout is on,
candle's point noise added), the paper's weighted loss (`predictor_loss`: token MSE and cosine,
trajectory position, velocity and endpoint, and RGB, Sobel and temporal-difference terms on a run of
frames decoded by the frozen decoder, unclamped), backward, and the optimiser as a PyTorch user
writes it: `torch.nn.utils.clip_grad_norm_` and `torch.optim.AdamW` (decoupled weight decay, bias
correction), which is the formula of src/train/adamw.rs.

It reads the directory that `surgwam bench export-train --out DIR` (or the bench) writes:
config.toml, decoder.safetensors, predictor_chunked.safetensors (the weights before the step),
train_config.toml, train_batch.safetensors (mid, last, points, frames), train_draws.json (the draws
candle made) and candle's result (candle_step.json: loss terms and gradient norm;
candle_step.safetensors: the updated weights).

    python tools/torch_train_reference.py --dir DIR --check                 # parity of one step
    python tools/torch_train_reference.py --dir DIR --check --bench --runs 5 --threads 1 --json OUT
    python tools/torch_train_reference.py --dir DIR --check --serve --threads 1 --json OUT  # surgwam bench's
    python tools/torch_train_reference.py --dir DIR --write-fixture tests/fixtures/bench_train

--check compares every loss term and the gradient norm (relative error), and every updated weight
tensor and every AdamW first moment (the clipped gradient; relative L2 error per tensor) with
candle's, within 1e-4, and exits 1 (before any timing) when one disagrees. Element by element the
first AdamW step is ill-conditioned: its update is lr g / (|g| + eps) (bias-corrected m / sqrt(v)),
so a gradient element near zero moves by up to lr on float noise; the report also gives the max-norm
errors, the largest update difference and how many updates have opposite signs.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

sys.path.insert(0, str(Path(__file__).resolve().parent))
from torch_reference import Model  # noqa: E402

TOL = 1e-4
MOMENT_PREFIX = "adam_m."  # bench::train::MOMENT_PREFIX
TERMS = ["total", "token_mse", "token_cosine", "rgb", "sobel", "temporal_diff", "traj_position", "velocity", "endpoint"]
# Fixture: every stride-th element of each updated weight tensor (flattened), at most this many per
# tensor, at least one.
FIXTURE_PER_TENSOR = 600


# ---- losses (src/train/losses.rs) --------------------------------------------------------------------
def step_weights(steps, horizon, first, last):
    """Normalised weights of 1-based steps, in f32 as candle computes them."""
    w = [np.float32(first if horizon <= 1 else first + (last - first) * (j - 1) / (horizon - 1)) for j in steps]
    total = np.float32(0.0)
    for x in w:
        total = np.float32(total + x)
    return torch.tensor(np.array([x / total for x in w], dtype=np.float32))


def weighted(err, w):
    b, s = err.shape[0], err.shape[1]
    return (err.reshape(b, s, -1).mean(2).mean(0) * w).sum()


def token_mse(p, g, w):
    return weighted((p - g) ** 2, w)


def token_cosine(p, g, w):
    dot = (p * g).sum(-1)
    norms = (p * p).sum(-1).sqrt() * (g * g).sum(-1).sqrt()
    return weighted(1.0 - dot / (norms + 1e-8), w)


SOBEL = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]])
SOBEL_KERNELS = torch.stack([SOBEL, SOBEL.t()], 0).unsqueeze(1)  # [2, 1, 3, 3]


def sobel(frames):
    b, s, _, h, wd = frames.shape
    grey = frames.mean(2, keepdim=True).reshape(b * s, 1, h, wd)
    g = F.conv2d(grey, SOBEL_KERNELS.to(frames.dtype))
    return g.reshape(b, s, 2, h - 2, wd - 2)


def sobel_l1(p, g, w):
    return weighted((sobel(p) - sobel(g)).abs(), w)


def temporal_difference(p, g, w):
    def d(x):
        return x[:, 1:] - x[:, :-1]

    return weighted((d(p) - d(g)) ** 2, w)


def trajectory_position(p, g, w):
    return weighted((p - g).abs(), w)


def velocity(p, g, p_last, w):
    def disp(x):
        return x - torch.cat([p_last, x[:, :-1]], 1)

    return weighted((disp(p) - disp(g)).abs(), w)


def endpoint(p, g):
    d = p[:, -1:] - g[:, -1:]
    return ((d * d).sum(-1) + 1e-12).sqrt().mean()


# ---- the step ------------------------------------------------------------------------------------
class Step:
    def __init__(self, d: Path):
        self.dir = d
        self.model = Model(d)
        self.tc = tomllib.loads((d / "train_config.toml").read_text())
        if self.tc["loss"].get("traj_units", "normalised") != "normalised":
            sys.exit("torch_train_reference: loss.traj_units other than \"normalised\" has no PyTorch peer here; bench a config without it")
        if self.tc["loss"].get("ssim", 0.0) != 0.0:
            sys.exit("torch_train_reference: the SSIM term (loss.ssim) has no PyTorch peer here; bench a config without it")
        self.batch = load_file(d / "train_batch.safetensors")
        self.draws = json.loads((d / "train_draws.json").read_text())
        self.initial = load_file(d / "predictor_chunked.safetensors")
        # Trainable leaves, sorted by name as candle's AdamW visits them.
        self.names = sorted(self.initial)
        self.params = {n: self.initial[n].clone().requires_grad_(True) for n in self.names}
        self.model.pred["chunked"] = self.params
        o = self.tc["optim"]
        self.lr = o["lr"]
        self.opt = torch.optim.AdamW(
            [self.params[n] for n in self.names],
            lr=o["lr"],
            betas=(o["beta1"], o["beta2"]),
            eps=o["eps"],
            weight_decay=o["weight_decay"],
        )
        self.grad_clip = o["grad_clip"]
        dr, r = self.draws, self.model.r
        b, c = dr["batch"], dr["chunk"]
        self.mask = torch.tensor(dr["mask"], dtype=torch.float32).reshape(dr["chunks"], b, c) if dr["mask"] else None
        self.noise = torch.tensor(dr["noise"], dtype=torch.float32).reshape(dr["chunks"], b, c, 2) if dr["noise"] else None
        self.k, self.horizon = r["history"], r["horizon"]

    def rollout(self):
        """objective::training_rollout, chunked, with candle's draws."""
        s, k = self.tc["sampling"], self.k
        rho, backprop = s["max_prob"], s["backprop_through_rollout"]
        mid, last, points = self.batch["mid"], self.batch["last"], self.batch["points"]
        total = points.shape[1]
        window = (mid[:, :k], last[:, :k], points[:, :k])
        preds, nxt, c = [], k, 0
        while nxt < total:
            pred = self.model.predict("chunked", *window)
            chunk = pred[2].shape[1]
            gt = (mid[:, nxt : nxt + chunk], last[:, nxt : nxt + chunk], points[:, nxt : nxt + chunk])
            if rho <= 0.0:
                mixed = gt
            else:
                m = self.mask[c]  # [b, chunk]

                def pick(p, t):
                    mm = m.reshape(*m.shape, *([1] * (p.dim() - 2)))
                    p = p if backprop else p.detach()
                    return p * mm + t * (1.0 - mm)

                mixed = tuple(pick(p, t) for p, t in zip(pred, gt))
            if self.noise is not None:
                mixed = (mixed[0], mixed[1], mixed[2] + self.noise[c])
            window = tuple(torch.cat([wv[:, chunk:], nv], 1) for wv, nv in zip(window, mixed))
            preds.append(pred)
            nxt += chunk
            c += 1
        return tuple(torch.cat([p[i] for p in preds], 1) for i in range(3))

    def loss(self, pred):
        """objective::predictor_loss: (weighted total, terms as floats)."""
        lc, k = self.tc["loss"], self.k
        pm, pl, pp = pred
        h = pp.shape[1]
        first, lastw = lc["step_weight_first"], lc["step_weight_last"]
        w = step_weights(range(1, h + 1), h, first, lastw)
        gm, gl, gpts = (self.batch[n][:, k : k + h] for n in ("mid", "last", "points"))
        pg, tg = torch.cat([pm, pl], 3), torch.cat([gm, gl], 3)
        p_last = self.batch["points"][:, k - 1 : k]
        terms = {}
        total = torch.zeros(())

        def add(name, value, weight):
            nonlocal total
            terms[name] = value.item()
            if weight != 0.0:
                total = total + value * weight

        add("token_mse", token_mse(pg, tg, w), lc["token_mse"])
        add("token_cosine", token_cosine(pg, tg, w), lc["token_cosine"])
        add("traj_position", trajectory_position(pp, gpts, w), lc["traj_position"])
        add("velocity", velocity(pp, gpts, p_last, w), lc["velocity"])
        add("endpoint", endpoint(pp, gpts), lc["endpoint"])
        start, n = self.draws["start"], self.draws["run"]
        if start is not None:
            decoded = self.model.decode_steps(pm[:, start : start + n], pl[:, start : start + n], clamp=False)
            target = self.batch["frames"][:, k + start : k + start + n]
            run_steps = list(range(start + 1, start + n + 1))
            wr = step_weights(run_steps, h, first, lastw)
            add("rgb", token_mse(decoded, target, wr), lc["rgb"])
            add("sobel", sobel_l1(decoded, target, wr), lc["sobel"])
            if n >= 2:
                wd = step_weights(run_steps[1:], h, first, lastw)
                add("temporal_diff", temporal_difference(decoded, target, wd), lc["temporal_diff"])
        for t in TERMS[1:]:
            terms.setdefault(t, 0.0)
        terms["total"] = total.item()
        return total, terms

    def step(self):
        """One optimiser step; (terms, grad norm before clipping, [rollout, loss, backward, optimiser] s)."""
        t0 = time.perf_counter()
        pred = self.rollout()
        t1 = time.perf_counter()
        total, terms = self.loss(pred)
        t2 = time.perf_counter()
        total.backward()
        t3 = time.perf_counter()
        params = [p for p in self.opt.param_groups[0]["params"] if p.grad is not None]
        if self.grad_clip > 0.0:
            norm = torch.nn.utils.clip_grad_norm_(params, self.grad_clip).item()
        else:
            norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(p.grad) for p in params])).item()
        self.opt.step()
        self.opt.zero_grad(set_to_none=True)
        t4 = time.perf_counter()
        return terms, norm, [t1 - t0, t2 - t1, t3 - t2, t4 - t3]

    def weights(self):
        return {n: self.params[n].detach().clone() for n in self.names}

    def first_moments(self):
        """AdamW's exp_avg, by name: after one step (1 - beta1) times the clipped gradient."""
        out = {}
        for n in self.names:
            st = self.opt.state.get(self.params[n], {})
            if "exp_avg" in st:
                out[MOMENT_PREFIX + n] = st["exp_avg"].detach().clone()
        return out


def rel(a, b):
    return abs(a - b) / abs(b) if b != 0 else (0.0 if a == 0 else float("inf"))


def tensor_errors(got, want, initial=None):
    """Per tensor: ||torch - candle||_2 / ||candle||_2 (the gated figure, `rel_l2`), the same in the
    max norm (`rel_max`), the max abs difference, and for weights the update (after - before)
    compared the same way, with the count of elements whose update has opposite signs."""
    out = {}
    for name in sorted(want):
        a, b = got[name].double(), want[name].double()
        d = (a - b).abs()
        e = {
            "rel_l2": (d.norm() / b.norm()).item() if b.norm() > 0 else (0.0 if d.max() == 0 else float("inf")),
            "rel_max": (d.max() / b.abs().max()).item() if b.abs().max() > 0 else (0.0 if d.max() == 0 else float("inf")),
            "max_abs": d.max().item(),
            "elements": b.numel(),
        }
        if initial is not None:
            w0 = initial[name].double()
            ua, ub = a - w0, b - w0
            e["update_rel_l2"] = ((ua - ub).norm() / ub.norm()).item()
            e["update_max_abs"] = (ua - ub).abs().max().item()
            e["update_sign_flips"] = int(((ua * ub) < 0).sum().item())
        out[name] = e
    return out


def check(step, terms, norm, weights, moments):
    cs = json.loads((step.dir / "candle_step.json").read_text())
    want = load_file(step.dir / "candle_step.safetensors")
    want_w = {k: v for k, v in want.items() if not k.startswith(MOMENT_PREFIX)}
    want_m = {k: v for k, v in want.items() if k.startswith(MOMENT_PREFIX)}
    term_err = {t: {"torch": terms[t], "candle": cs["terms"][t], "rel": rel(terms[t], cs["terms"][t])} for t in TERMS}
    norm_err = rel(norm, cs["grad_norm"])
    missing = sorted((set(want_w) ^ set(weights)) | (set(want_m) ^ set(moments)))
    w_err = tensor_errors(weights, want_w, step.initial) if not missing else {}
    m_err = tensor_errors(moments, want_m) if not missing else {}

    def worst(errs, key):
        return max((v[key] for v in errs.values()), default=float("inf"))

    max_terms = max([v["rel"] for v in term_err.values()] + [norm_err])
    for t, v in term_err.items():
        print(f"parity {t:<14} torch {v['torch']:.8g} candle {v['candle']:.8g} rel {v['rel']:.2e}", file=sys.stderr)
    print(f"parity grad_norm      torch {norm:.8g} candle {cs['grad_norm']:.8g} rel {norm_err:.2e}", file=sys.stderr)
    for what, errs in (("weights", w_err), ("moments", m_err)):
        for n, v in sorted(errs.items(), key=lambda kv: -kv[1]["rel_l2"])[:3]:
            print(f"parity {what} {n:<44} rel l2 {v['rel_l2']:.2e} rel max {v['rel_max']:.2e} "
                  f"max abs {v['max_abs']:.2e}", file=sys.stderr)
    ok = max_terms <= TOL and worst(w_err, "rel_l2") <= TOL and worst(m_err, "rel_l2") <= TOL and not missing
    return {
        "ok": ok,
        "tolerance": TOL,
        "max_rel_terms": max_terms,
        "max_rel_weights": worst(w_err, "rel_l2"),
        "max_rel_moments": worst(m_err, "rel_l2"),
        "weights_rel_max_norm": worst(w_err, "rel_max"),
        "weights_max_abs": worst(w_err, "max_abs"),
        "moments_rel_max_norm": worst(m_err, "rel_max"),
        "update_rel_l2": worst(w_err, "update_rel_l2"),
        "update_max_abs": worst(w_err, "update_max_abs"),
        "update_sign_flips": sum(v["update_sign_flips"] for v in w_err.values()),
        "lr": step.lr,
        "parameters": sum(v["elements"] for v in w_err.values()),
        "terms": term_err,
        "grad_norm": {"torch": norm, "candle": cs["grad_norm"], "rel": norm_err},
        "weights": w_err,
        "moments": m_err,
        "missing": missing,
    }


def sha256(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def write_fixture(step, terms, norm, weights, moments, out: Path):
    """The committed fixture of tests/bench_train.rs: PyTorch's loss terms and gradient norm, every
    stride-th element of each updated weight tensor and of its AdamW first moment, and the hashes
    of the files it read."""
    tensors, strides = {}, {}
    for n in step.names:
        flat = weights[n].flatten()
        stride = max(1, -(-flat.numel() // FIXTURE_PER_TENSOR))
        strides[n] = stride
        tensors[n] = flat[::stride].contiguous()
        m = MOMENT_PREFIX + n
        if m in moments:
            tensors[m] = moments[m].flatten()[::stride].contiguous()
    out.mkdir(parents=True, exist_ok=True)
    save_file(tensors, out / "expected.safetensors", metadata={"source": "tools/torch_train_reference.py"})
    files = ["config.toml", "train_config.toml", "train_setup.json", "decoder.safetensors",
             "predictor_chunked.safetensors", "train_batch.safetensors", "train_draws.json"]
    setup = json.loads((step.dir / "train_setup.json").read_text())
    manifest = {
        **setup,
        "train_config": (step.dir / "train_config.toml").read_text(),
        "terms": terms,
        "grad_norm": norm,
        "strides": strides,
        "tolerance": TOL,
        "torch": torch.__version__,
        "sha256": {f: sha256(step.dir / f) for f in files},
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    print(f"wrote {out / 'expected.safetensors'} and {out / 'manifest.json'}", file=sys.stderr)


def peak_rss_mb():
    """VmHWM of this process, MiB (getrusage's ru_maxrss would include the parent's at fork)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return None


def median(xs):
    xs = sorted(xs)
    return xs[(len(xs) + 1) // 2 - 1]  # nearest rank, as harness::median


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dir", type=Path, required=True, help="directory of `surgwam bench export-train`")
    ap.add_argument("--check", action="store_true", help="compare the first step with candle's")
    ap.add_argument("--write-fixture", type=Path, metavar="DIR", help="write the tests/bench_train.rs fixture")
    ap.add_argument("--bench", action="store_true", help="time --runs further steps (after the first)")
    ap.add_argument(
        "--serve",
        action="store_true",
        help="after the check, print 'ready' and time one step per 'step' line read from stdin "
        "(answering each with a JSON line of its phases) until 'done' or the end of input: "
        "how `surgwam bench` alternates the two sides' steps",
    )
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--cpu", type=int, help="pin this process to this CPU (surgwam bench passes the one it pinned itself to)")
    ap.add_argument("--json", type=Path, help="also write the JSON report here")
    a = ap.parse_args()
    if a.cpu is not None:
        os.sched_setaffinity(0, {a.cpu})
    torch.set_num_threads(a.threads)
    step = Step(a.dir)
    terms, norm, first_phases = step.step()  # the step candle exported; also the warm-up
    weights, moments = step.weights(), step.first_moments()
    report = {"first_step": {"terms": terms, "grad_norm": norm, "phases_s": first_phases}}
    if a.check:
        report["parity"] = check(step, terms, norm, weights, moments)
    if a.write_fixture:
        write_fixture(step, terms, norm, weights, moments, a.write_fixture)
    ok = report.get("parity", {}).get("ok", True)
    if not ok:
        print("training step parity FAILED: nothing timed", file=sys.stderr)
    elif a.bench or a.serve:
        phases, steps = [[], [], [], []], []

        def timed():
            _, _, ph = step.step()  # the first step's draws again: the same work
            steps.append(sum(ph))
            for slot, t in zip(phases, ph):
                slot.append(t)
            return ph

        if a.serve:
            print("ready", flush=True)
            for line in sys.stdin:
                if line.strip() == "done":
                    break
                if line.strip() != "step":
                    print(f"unknown command {line.strip()!r}", file=sys.stderr)
                    return 2
                ph = timed()
                print(json.dumps({"step_s": sum(ph), "phases_s": ph}), flush=True)
        else:
            for _ in range(max(a.runs, 1)):
                timed()
        report["bench"] = {
            "torch_version": torch.__version__,
            "threads": torch.get_num_threads(),
            "cpus": sorted(os.sched_getaffinity(0)),
            "runs": len(steps),
            "step_s": median(steps),
            "rollout_s": median(phases[0]),
            "loss_and_decode_s": median(phases[1]),
            "backward_s": median(phases[2]),
            "optimiser_s": median(phases[3]),
            "peak_rss_mb": peak_rss_mb(),
        }
    text = json.dumps(report, indent=1)
    if not a.serve:  # in serve mode stdout is the protocol; the report goes to --json
        print(text)
    if a.json:
        a.json.write_text(text + "\n")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

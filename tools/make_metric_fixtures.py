#!/usr/bin/env python3
"""Parity fixtures for the Rust evaluation metrics (src/eval), and a converter for real LPIPS weights.

Fixture mode (default) writes tests/fixtures/metrics/:
  images.safetensors            image pairs (f32, [3, H, W], values in [0, 1]) + a resize source/reference
  lpips_alex_random.safetensors LPIPS AlexNet weights actually used by the reference (backbone f16, lin f32)
  references.json               reference values: PSNR, SSIM variants, LPIPS (+ per layer), trajectories
  README.md                     what is where (written by hand, not by this script)

Reference implementations: scikit-image (PSNR, SSIM 'wang' and 'skimage-default'), numpy formulas (SSIM
'global' and 'global-pooled', ADE, FDE, Frechet, path length), scipy directed_hausdorff (Hausdorff),
the `lpips` package (LPIPS v0.1, AlexNet), PIL (bicubic resize on float 'F' images).

Conversion mode writes a real-weights LPIPS file for the Rust code:
  python tools/make_metric_fixtures.py --alexnet alexnet-owt-7be5be79.pth \
      --lin <site-packages>/lpips/weights/v0.1/alex.pth --out weights/lpips_alex.safetensors

Everything is deterministic (fixed seeds, CPU, float64 where the reference allows).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file

ROOT = Path(__file__).resolve().parent.parent
OUT_DIR = ROOT / "tests" / "fixtures" / "metrics"

# AlexNet `features` conv layers that LPIPS taps (relu1..relu5 follow features.1, .4, .7, .9, .11).
ALEX_CONVS = [0, 3, 6, 8, 10]
ALEX_SHAPES = {
    0: (64, 3, 11, 11),
    3: (192, 64, 5, 5),
    6: (384, 192, 3, 3),
    8: (256, 384, 3, 3),
    10: (256, 256, 3, 3),
}
LIN_CHANNELS = [64, 192, 384, 256, 256]


# ----------------------------------------------------------------------------------------------------
# LPIPS weight files
# ----------------------------------------------------------------------------------------------------


def _load_state_dict(path: str) -> dict:
    sd = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(sd, dict) and "state_dict" in sd and isinstance(sd["state_dict"], dict):
        sd = sd["state_dict"]
    return {k.removeprefix("module."): v for k, v in sd.items()}


def convert_real(alexnet_path: str, lin_path: str, out_path: str, dtype: str) -> None:
    """torchvision AlexNet state dict + lpips lin layers -> one safetensors file (key layout in docs/METRICS.md)."""
    alex = _load_state_dict(alexnet_path)
    lin = _load_state_dict(lin_path)
    tdtype = {"f32": torch.float32, "f16": torch.float16}[dtype]
    out = {}
    for i in ALEX_CONVS:
        for suffix in ("weight", "bias"):
            key = f"features.{i}.{suffix}"
            if key not in alex:
                sys.exit(f"{alexnet_path}: missing {key} (expected a torchvision AlexNet state dict)")
            t = alex[key]
            want = ALEX_SHAPES[i] if suffix == "weight" else (ALEX_SHAPES[i][0],)
            if tuple(t.shape) != want:
                sys.exit(f"{alexnet_path}: {key} has shape {tuple(t.shape)}, expected {want}")
            out[key] = t.to(tdtype).contiguous()
    for k, c in enumerate(LIN_CHANNELS):
        key = f"lin{k}.model.1.weight"
        if key not in lin:
            sys.exit(f"{lin_path}: missing {key} (expected lpips weights/v0.1/alex.pth)")
        if tuple(lin[key].shape) != (1, c, 1, 1):
            sys.exit(f"{lin_path}: {key} has shape {tuple(lin[key].shape)}, expected (1, {c}, 1, 1)")
        out[key] = lin[key].to(torch.float32).contiguous()
    Path(out_path).parent.mkdir(parents=True, exist_ok=True)
    save_file(out, out_path, metadata={"format": "surgwam-lpips-alex-v0.1"})
    n = sum(t.numel() for t in out.values())
    print(f"wrote {out_path}: {len(out)} tensors, {n} parameters, backbone {dtype}")


def make_random_lpips(seed: int):
    """lpips.LPIPS(alex, v0.1 lin layers from the package) with a random backbone rounded to f16.

    The backbone is re-initialised with He-normal weights (fan_in, relu gain) and small normal biases: the
    torchvision default init makes every image pair nearly identical in feature space (LPIPS ~1e-3), which
    would make the 1e-4 parity tolerance meaningless. The f16 rounding happens BEFORE the reference runs,
    so the exported f16 file reproduces the reference exactly once cast back to f32.
    """
    import warnings

    import lpips

    warnings.filterwarnings("ignore", message=".*(pretrained|weight enum).*")
    torch.manual_seed(seed)
    model = lpips.LPIPS(net="alex", version="0.1", lpips=True, spatial=False, pretrained=True, pnet_rand=True,
                        verbose=False)
    model.eval()
    assert model.version == "0.1" and model.lpips and not model.spatial
    g = torch.Generator().manual_seed(seed)
    slices = [model.net.slice1, model.net.slice2, model.net.slice3, model.net.slice4, model.net.slice5]
    features = {i: s._modules[str(i)] for i, s in zip(ALEX_CONVS, slices)}  # keys are torchvision's indices
    tensors = {}
    with torch.no_grad():
        for i, conv in features.items():
            assert tuple(conv.weight.shape) == ALEX_SHAPES[i]
            fan_in = conv.weight[0].numel()
            w = torch.randn(conv.weight.shape, generator=g) * math.sqrt(2.0 / fan_in)
            b = torch.randn(conv.bias.shape, generator=g) * 0.05
            w16, b16 = w.to(torch.float16), b.to(torch.float16)
            conv.weight.copy_(w16.to(torch.float32))
            conv.bias.copy_(b16.to(torch.float32))
            tensors[f"features.{i}.weight"] = w16.contiguous()
            tensors[f"features.{i}.bias"] = b16.contiguous()
        for k, lin in enumerate(model.lins):
            w = lin.model[-1].weight
            assert tuple(w.shape) == (1, LIN_CHANNELS[k], 1, 1)
            tensors[f"lin{k}.model.1.weight"] = w.detach().to(torch.float32).contiguous().clone()
    return model, tensors


# ----------------------------------------------------------------------------------------------------
# Procedural "natural-looking" images
# ----------------------------------------------------------------------------------------------------


def smooth_noise(rng, h, w, scale):
    """Low-frequency noise: bilinear upsampling of a coarse random grid."""
    gh, gw = max(2, h // scale + 2), max(2, w // scale + 2)
    grid = rng.random((gh, gw))
    ys = np.linspace(0, gh - 1.001, h)
    xs = np.linspace(0, gw - 1.001, w)
    y0, x0 = ys.astype(int), xs.astype(int)
    fy, fx = (ys - y0)[:, None], (xs - x0)[None, :]
    a = grid[y0][:, x0]
    b = grid[y0][:, x0 + 1]
    c = grid[y0 + 1][:, x0]
    d = grid[y0 + 1][:, x0 + 1]
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


def scene(rng, h, w):
    """Gradient background + smooth colour noise + ellipses + a textured band, HWC in [0, 1]."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.zeros((h, w, 3))
    base = rng.random(3) * 0.5 + 0.2
    dirn = rng.normal(size=2)
    grad = (xx * dirn[0] / w + yy * dirn[1] / h)
    for ch in range(3):
        img[..., ch] = base[ch] + 0.25 * grad + 0.2 * (smooth_noise(rng, h, w, 8) - 0.5)
    for _ in range(4):
        cy, cx = rng.random() * h, rng.random() * w
        ry, rx = (0.1 + 0.25 * rng.random()) * h, (0.1 + 0.25 * rng.random()) * w
        inside = ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 <= 1.0
        colour = rng.random(3)
        shade = 0.8 + 0.2 * np.cos(xx / rx * 2.0)
        for ch in range(3):
            img[..., ch] = np.where(inside, colour[ch] * shade, img[..., ch])
    freq = 0.3 + 0.5 * rng.random()
    band = (yy > 0.6 * h) & (yy < 0.8 * h)
    tex = 0.15 * np.sin(freq * xx + 0.7 * yy) * np.cos(0.5 * freq * yy)
    img += np.where(band, tex, 0.0)[..., None]
    img += 0.01 * rng.normal(size=img.shape)  # sensor-like grain
    return np.clip(img, 0.0, 1.0)


def gaussian_blur(img, sigma):
    from scipy.ndimage import gaussian_filter

    return gaussian_filter(img, sigma=(sigma, sigma, 0), mode="nearest")


def shift(img, dy, dx):
    out = np.roll(img, (dy, dx), axis=(0, 1))
    if dy > 0:
        out[:dy] = out[dy:dy + 1]
    if dx > 0:
        out[:, :dx] = out[:, dx:dx + 1]
    return out


def make_pairs(seed):
    rng = np.random.default_rng(seed)
    pairs = []
    # (name, H, W, distortion)
    specs = [
        ("blur", 64, 64),
        ("noise", 72, 96),
        ("shift", 47, 61),
        ("tone_blur", 48, 64),
        ("jpeg_like", 35, 41),
        ("mixed", 72, 96),
        ("unrelated", 64, 64),
    ]
    for name, h, w in specs:
        a = scene(rng, h, w)
        if name == "blur":
            b = gaussian_blur(a, 1.0)
        elif name == "noise":
            b = a + 0.05 * rng.normal(size=a.shape)
        elif name == "shift":
            b = shift(a, 1, 2)
        elif name == "tone_blur":
            b = gaussian_blur(0.9 * a + 0.05, 0.7)
        elif name == "jpeg_like":
            # 4x4 block averaging blended with the original (blocky artefacts)
            hh, ww = h // 4 * 4, w // 4 * 4
            blk = a.copy()
            blocks = a[:hh, :ww].reshape(hh // 4, 4, ww // 4, 4, 3).mean(axis=(1, 3))
            blk[:hh, :ww] = np.repeat(np.repeat(blocks, 4, axis=0), 4, axis=1)
            b = 0.5 * a + 0.5 * blk
        elif name == "unrelated":
            b = scene(rng, h, w)  # a different scene: large distances for every metric
        else:  # mixed: shift + blur + noise + colour cast
            b = gaussian_blur(shift(a, 2, 1), 0.8) + 0.03 * rng.normal(size=a.shape) + np.array([0.03, -0.02, 0.0])
        b = np.clip(b, 0.0, 1.0)
        # round to f32: the stored values are exactly what both implementations see
        pairs.append((name, a.astype(np.float32), b.astype(np.float32)))
    return pairs


# ----------------------------------------------------------------------------------------------------
# Reference metrics
# ----------------------------------------------------------------------------------------------------


def ssim_global(a, b, pooled):
    """Single window over the whole image, population (co)variances. a, b: HWC float64."""
    c1, c2 = 0.01 ** 2, 0.03 ** 2

    def one(x, y):
        mx, my = x.mean(), y.mean()
        vx = ((x - mx) ** 2).mean()
        vy = ((y - my) ** 2).mean()
        cxy = ((x - mx) * (y - my)).mean()
        return ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))

    if pooled:
        return float(one(a, b))
    return float(np.mean([one(a[..., c], b[..., c]) for c in range(a.shape[2])]))


def image_references(pairs, lpips_model):
    from skimage.metrics import peak_signal_noise_ratio, structural_similarity

    refs = []
    for name, a32, b32 in pairs:
        a, b = a32.astype(np.float64), b32.astype(np.float64)  # exact widening; the references run in f64
        psnr = float(peak_signal_noise_ratio(a, b, data_range=1.0))
        ssim_wang = float(structural_similarity(a, b, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                                                data_range=1.0, channel_axis=2))
        ssim_skd = float(structural_similarity(a, b, data_range=1.0, channel_axis=2))
        ta = torch.from_numpy(a32).permute(2, 0, 1)[None].contiguous()
        tb = torch.from_numpy(b32).permute(2, 0, 1)[None].contiguous()
        with torch.no_grad():
            # manual 2x-1 (identical to normalize=True)
            val, per_layer = lpips_model(2 * ta - 1, 2 * tb - 1, retPerLayer=True)
        refs.append({
            "name": name,
            "height": int(a.shape[0]),
            "width": int(a.shape[1]),
            "psnr": psnr,
            "mse": float(np.mean((a - b) ** 2)),
            "ssim_wang": ssim_wang,
            "ssim_skimage_default": ssim_skd,
            "ssim_global": ssim_global(a, b, pooled=False),
            "ssim_global_pooled": ssim_global(a, b, pooled=True),
            "lpips": float(val.flatten()[0]),
            "lpips_per_layer": [float(r.flatten()[0]) for r in per_layer],
        })
    return refs


def frechet(p, q):
    n, m = len(p), len(q)
    d = np.linalg.norm(p[:, None, :] - q[None, :, :], axis=-1)
    ca = np.full((n, m), np.inf)
    for i in range(n):
        for j in range(m):
            if i == 0 and j == 0:
                ca[i, j] = d[0, 0]
            elif i == 0:
                ca[i, j] = max(ca[0, j - 1], d[0, j])
            elif j == 0:
                ca[i, j] = max(ca[i - 1, 0], d[i, 0])
            else:
                ca[i, j] = max(min(ca[i - 1, j], ca[i - 1, j - 1], ca[i, j - 1]), d[i, j])
    return float(ca[n - 1, m - 1])


def hausdorff(p, q):
    try:
        from scipy.spatial.distance import directed_hausdorff

        return float(max(directed_hausdorff(p, q)[0], directed_hausdorff(q, p)[0]))
    except ImportError:
        d = np.linalg.norm(p[:, None, :] - q[None, :, :], axis=-1)
        return float(max(d.min(axis=1).max(), d.min(axis=0).max()))


def path_length(p):
    return float(np.linalg.norm(np.diff(p, axis=0), axis=-1).sum()) if len(p) > 1 else 0.0


def trajectory_references(seed):
    rng = np.random.default_rng(seed)
    cases = []
    for k in range(6):
        n = 15
        m = 15 if k < 4 else (9 if k == 4 else 20)  # last two: unequal lengths (Frechet/Hausdorff only)
        scale = 1920.0 if k % 2 == 0 else 1.0  # pixel-sized and normalised-sized coordinates
        t = np.linspace(0, 1, n)[:, None]
        start, vel = rng.random(2) * scale, (rng.random(2) - 0.5) * scale * 0.5
        gt = start + vel * t + 0.05 * scale * np.sin(3 * t + rng.random(2) * 6)
        tq = np.linspace(0, 1, m)[:, None]
        pred = start + vel * 1.1 * tq + 0.05 * scale * np.cos(2 * tq + rng.random(2) * 6) \
            + 0.01 * scale * rng.normal(size=(m, 2))
        case = {"pred": pred.tolist(), "gt": gt.tolist(), "frechet": frechet(pred, gt),
                "hausdorff": hausdorff(pred, gt), "path_length_pred": path_length(pred),
                "path_length_gt": path_length(gt)}
        if m == n:
            dist = np.linalg.norm(pred - gt, axis=-1)
            case.update(ade=float(dist.mean()), fde=float(dist[-1]),
                        path_length_error=abs(path_length(pred) - path_length(gt)))
            # the paper's five segments and the benchmark's horizons, 1-based inclusive step offsets
            spans = {"t+1:3": (1, 3), "t+4:6": (4, 6), "t+7:9": (7, 9), "t+10:12": (10, 12), "t+13:15": (13, 15),
                     "h5": (1, 5), "h10": (1, 10), "h15": (1, 15)}
            case["spans"] = {lbl: {"ade": float(dist[a - 1:b].mean()), "fde": float(dist[b - 1])}
                             for lbl, (a, b) in spans.items()}
        cases.append(case)
    return cases


def resize_reference(seed):
    """PIL bicubic on float ('F') images, per channel, clipped to [0, 1]."""
    from PIL import Image

    rng = np.random.default_rng(seed)
    src = scene(rng, 18, 24).astype(np.float32)  # H=18, W=24
    out_w, out_h = 61, 43
    out = np.stack([np.asarray(Image.fromarray(src[..., c], mode="F").resize((out_w, out_h), Image.BICUBIC))
                    for c in range(3)], axis=-1)
    return src, np.clip(out, 0.0, 1.0).astype(np.float32)


def chw(x):
    return torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))


def make_fixtures(out_dir: Path, seed: int) -> None:
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    out_dir.mkdir(parents=True, exist_ok=True)
    model, lp_tensors = make_random_lpips(seed)
    save_file(lp_tensors, str(out_dir / "lpips_alex_random.safetensors"),
              metadata={"format": "surgwam-lpips-alex-v0.1"})  # one key: safetensors orders metadata at random
    pairs = make_pairs(seed)
    images = {}
    for i, (_, a, b) in enumerate(pairs):
        images[f"pair{i}.a"] = chw(a)
        images[f"pair{i}.b"] = chw(b)
    src, ref = resize_reference(seed + 1)
    images["resize.src"] = chw(src)
    images["resize.ref"] = chw(ref)
    save_file(images, str(out_dir / "images.safetensors"))
    import lpips
    import PIL
    import scipy
    import skimage

    refs = {
        "generator": "tools/make_metric_fixtures.py",
        "seed": seed,
        "versions": {"numpy": np.__version__, "torch": torch.__version__, "scikit-image": skimage.__version__,
                     "scipy": scipy.__version__, "lpips": getattr(lpips, "__version__", "unknown"),
                     "pillow": PIL.__version__},
        "lpips_input": "manual 2*x-1 of the stored [0,1] f32 images (same as normalize=True)",
        "images": image_references(pairs, model),
        "trajectories": trajectory_references(seed),
        "resize": {"src_hw": list(src.shape[:2]), "out_hw": list(ref.shape[:2]),
                   "method": "PIL Image.resize BICUBIC on mode 'F' per channel, clipped to [0,1]"},
    }
    with open(out_dir / "references.json", "w") as f:
        json.dump(refs, f, indent=1)
        f.write("\n")
    for p in sorted(out_dir.iterdir()):
        print(f"{p.relative_to(ROOT)}: {os.path.getsize(p)} bytes")
    for r in refs["images"]:
        print(f"{r['name']:10s} {r['height']}x{r['width']} psnr {r['psnr']:.4f} ssim {r['ssim_wang']:.4f} "
              f"skd {r['ssim_skimage_default']:.4f} glob {r['ssim_global']:.4f} lpips {r['lpips']:.4f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--alexnet", help="torchvision AlexNet state dict (e.g. alexnet-owt-7be5be79.pth)")
    ap.add_argument("--lin", help="lpips linear layers (lpips/weights/v0.1/alex.pth)")
    ap.add_argument("--out", help="conversion output (.safetensors) or fixture directory")
    ap.add_argument("--dtype", choices=["f32", "f16"], default="f32", help="backbone dtype of a converted file")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.alexnet or args.lin:
        if not (args.alexnet and args.lin and args.out):
            ap.error("conversion needs --alexnet, --lin and --out")
        convert_real(args.alexnet, args.lin, args.out, args.dtype)
    else:
        make_fixtures(Path(args.out) if args.out else OUT_DIR, args.seed)


if __name__ == "__main__":
    main()

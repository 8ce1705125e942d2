"""Writes tests/fixtures/score/: real photographs (scikit-image's bundled astronaut, coffee and chelsea)
as PNG pairs, each photo against a JPEG-compressed and a blurred-and-shifted version of itself, and
references.json with scikit-image's PSNR and SSIM and the lpips package's LPIPS of every pair,
computed on the PNGs' own 8-bit values (what `surgwam score` reads). LPIPS uses the committed random
fixture weights (tests/fixtures/metrics/lpips_alex_random.safetensors), so the check is of the
arithmetic, not of published LPIPS values. Checked by `tests/eval_metrics.rs`
(`score_reproduces_scikit_image_and_lpips_on_photographs`).

    tools/.venv/bin/pip install -r tools/requirements-metrics.txt
    tools/.venv/bin/python tools/make_score_fixture.py
"""
import io
import json
import sys
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageFilter
from safetensors.torch import load_file
from skimage import data

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_metric_fixtures import image_references, make_random_lpips  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent / "tests" / "fixtures"
OUT = ROOT / "score"
SIZE = (128, 96)  # width, height


def photo(name):
    img = Image.fromarray(getattr(data, name)()).convert("RGB")
    return img.resize(SIZE, Image.LANCZOS)


def jpeg(img, quality=20):
    buf = io.BytesIO()
    img.save(buf, format="JPEG", quality=quality)
    return Image.open(io.BytesIO(buf.getvalue())).convert("RGB")


def blur_shift(img):
    blurred = img.filter(ImageFilter.GaussianBlur(radius=1.5))
    return blurred.transform(img.size, Image.AFFINE, (1, 0, 2, 0, 1, 1), resample=Image.BILINEAR)


def main():
    model, tensors = make_random_lpips(0)
    committed = load_file(str(ROOT / "metrics" / "lpips_alex_random.safetensors"))
    for k, t in tensors.items():
        assert torch.equal(t, committed[k]), f"{k}: regenerated LPIPS weights differ from the committed fixture"
    (OUT / "truth").mkdir(parents=True, exist_ok=True)
    (OUT / "pred").mkdir(parents=True, exist_ok=True)
    pairs = []
    for name in ["astronaut", "coffee", "chelsea"]:
        truth = photo(name)
        for kind, pred in [("jpeg", jpeg(truth)), ("blur_shift", blur_shift(truth))]:
            file = f"{name}_{kind}.png"
            truth.save(OUT / "truth" / file)
            pred.save(OUT / "pred" / file)
            # Exactly the values the PNGs hold, in [0, 1].
            a = np.asarray(Image.open(OUT / "pred" / file).convert("RGB"), dtype=np.float32) / 255.0
            b = np.asarray(Image.open(OUT / "truth" / file).convert("RGB"), dtype=np.float32) / 255.0
            pairs.append((file, a, b))
    refs = image_references(pairs, model)
    import lpips
    import skimage
    meta = {"versions": {"scikit-image": skimage.__version__, "torch": torch.__version__,
                         "lpips": getattr(lpips, "__version__", "0.1.4"), "numpy": np.__version__},
            "pairs": refs}
    (OUT / "references.json").write_text(json.dumps(meta, indent=1) + "\n")
    print(f"wrote {len(refs)} pairs to {OUT}")


if __name__ == "__main__":
    main()

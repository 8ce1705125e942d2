"""Writes tests/fixtures/metrics/lpips_lin.pth: the linear layers of the committed random LPIPS fixture
(lpips_alex_random.safetensors), saved with torch.save as the lpips package ships its own
weights/v0.1/alex.pth (keys lin0.model.1.weight ... lin4.model.1.weight). The Rust test loads it
together with the fixture's trunk and checks that the distances equal the one-file fixture's.

    tools/.venv/bin/python tools/make_lpips_pth_fixture.py
"""
from pathlib import Path

import torch
from safetensors.torch import load_file

root = Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "metrics"
tensors = load_file(str(root / "lpips_alex_random.safetensors"))
lin = {k: tensors[k].clone() for k in sorted(tensors) if k.startswith("lin")}
assert len(lin) == 5, sorted(lin)
torch.save(lin, root / "lpips_lin.pth")
print(f"wrote {root / 'lpips_lin.pth'}: {', '.join(lin)}")

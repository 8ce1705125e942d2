#!/usr/bin/env python3
"""Build the reference fixture for the Rust V-JEPA 2 encoder parity test.

Usage (from the repository root):

    python3 -m venv tools/.venv
    tools/.venv/bin/pip install torch transformers safetensors numpy
    tools/.venv/bin/python tools/make_encoder_fixture.py [--out tests/fixtures/encoder_parity]

What it does (see tests/fixtures/encoder_parity/README.md for the full write-up):

1. Builds a SMALL random Hugging Face `transformers` V-JEPA 2 model (VJEPA2Config / VJEPA2Model):
   width 96, 3 heads (head dim 32), 3 blocks, MLP ratio 4, crop 64, patch 16, tubelet 2, 4 frames.
   Every encoder weight is re-drawn from a fixed-seed generator, with O(1)-scale weights (so attention
   and the RoPE matter) and non-trivial LayerNorm gains/biases and linear/conv biases (so a wrong norm
   or a missing bias shows in the outputs).
2. Runs the encoder only (no masking, no predictor) in float32 with eager attention on a fixed
   standard-normal video [1, 4, 3, 64, 64] (B, T, C, H, W) and records:
     final = encoder last_hidden_state (after `encoder.layernorm`),
     mid   = encoder.layernorm(hidden state after block index 1, 0-based) = layernorm(hidden_states[2]).
3. Writes the input, expected outputs, the weights in the original SurgMotion / V-JEPA 2 key layout,
   the weights in the HF key layout, a SurgMotion-like `checkpoint.pt`, a RoPE reference, and a README.
4. Self-checks: hidden_states convention, round trip original->HF weights, checkpoint.pt contents,
   an independent NumPy re-implementation of the whole encoder (original keys, B,C,T,H,W input) and of
   the RoPE as described in the README, and that the fixture is sensitive to RoPE/bias/norm mistakes.

Everything is deterministic: fixed seeds, CPU, float32, single thread, eager attention.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

import transformers
from transformers import VJEPA2Config, VJEPA2Model
from transformers.models.vjepa2 import modeling_vjepa2 as hf_vjepa2

# --------------------------------------------------------------------------------------------------
# Fixed settings
# --------------------------------------------------------------------------------------------------
SEED = 20250101  # master seed; every random draw below comes from a generator derived from it
HIDDEN = 96
HEADS = 3
HEAD_DIM = HIDDEN // HEADS  # 32
LAYERS = 3
MLP_RATIO = 4.0
CROP = 64
PATCH = 16
TUBELET = 2
FRAMES = 4
LN_EPS = 1e-6
MID_LAYER_INDEX = 1  # 0-based block index whose output (then final layernorm) is "mid"

GRID_T = FRAMES // TUBELET  # 2 temporal token positions
GRID_HW = CROP // PATCH  # 4 x 4 spatial tokens
NUM_TOKENS = GRID_T * GRID_HW * GRID_HW  # 32

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_OUT = REPO_ROOT / "tests" / "fixtures" / "encoder_parity"

# Determinism: float32 everywhere, one CPU thread, deterministic algorithms.
torch.set_default_dtype(torch.float32)
torch.set_num_threads(1)
torch.use_deterministic_algorithms(True)


def make_config(crop: int = CROP) -> VJEPA2Config:
    """Small random config. The predictor is shrunk as far as the config allows (we never run it)."""
    return VJEPA2Config(
        patch_size=PATCH,
        crop_size=crop,
        frames_per_clip=FRAMES,
        tubelet_size=TUBELET,
        hidden_size=HIDDEN,
        in_chans=3,
        num_attention_heads=HEADS,
        num_hidden_layers=LAYERS,
        drop_path_rate=0.0,
        mlp_ratio=MLP_RATIO,
        layer_norm_eps=LN_EPS,
        qkv_bias=True,
        attention_probs_dropout_prob=0.0,
        attention_dropout=0.0,
        hidden_act="gelu",
        # predictor: as small as possible (1 layer, 1 head, width 6, 1 mask token)
        pred_hidden_size=6,
        pred_num_attention_heads=1,
        pred_num_hidden_layers=1,
        pred_num_mask_tokens=1,
        pred_mlp_ratio=1.0,
        num_pooler_layers=1,
        # eager = the plain matmul/softmax formula; SDPA is checked against it below
        attn_implementation="eager",
    )


def build_model(seed: int, attn_implementation: str = "eager") -> VJEPA2Model:
    torch.manual_seed(seed)
    cfg = make_config()
    cfg._attn_implementation = attn_implementation
    model = VJEPA2Model(cfg)
    model.eval()
    return model


# --------------------------------------------------------------------------------------------------
# Weight randomisation
# --------------------------------------------------------------------------------------------------
def randomize_encoder(model: VJEPA2Model, seed: int) -> None:
    """Overwrite every encoder parameter with deterministic random values.

    - Linear / Conv3d weights: N(0, (gain / sqrt(fan_in))^2) with gain 1.2, so q.k logits and MLP
      activations are O(1) and the attention pattern (and hence the RoPE) really matters.
    - All biases: N(0, 0.1^2)   (a missing bias changes the outputs visibly).
    - LayerNorm weight: 1 + N(0, 0.2^2), LayerNorm bias: N(0, 0.1^2) (a wrong norm shows).
    Parameters are visited in sorted-name order so the draw order never depends on module order.
    """
    g = torch.Generator().manual_seed(seed)
    params = dict(model.encoder.named_parameters())
    with torch.no_grad():
        for name in sorted(params):
            p = params[name]
            is_norm = "norm" in name  # norm1, norm2, layernorm
            if name.endswith("weight") and is_norm:
                val = 1.0 + 0.2 * torch.randn(p.shape, generator=g)
            elif name.endswith("bias") and is_norm:
                val = 0.1 * torch.randn(p.shape, generator=g)
            elif name.endswith("bias"):
                val = 0.1 * torch.randn(p.shape, generator=g)
            elif name.endswith("weight"):
                fan_in = int(np.prod(p.shape[1:]))
                val = (1.2 / fan_in**0.5) * torch.randn(p.shape, generator=g)
            else:
                raise RuntimeError(f"unexpected encoder parameter {name}")
            p.copy_(val)


# --------------------------------------------------------------------------------------------------
# Key conversion HF <-> original (SurgMotion / facebookresearch vjepa2)
# --------------------------------------------------------------------------------------------------
def hf_encoder_state_dict(model: VJEPA2Model) -> "OrderedDict[str, torch.Tensor]":
    """Encoder-only part of model.state_dict(), keys exactly as HF names them (prefix `encoder.`)."""
    sd = model.state_dict()
    out = OrderedDict()
    for k, v in sd.items():
        if k.startswith("encoder."):
            out[k] = v.detach().to(torch.float32).contiguous().clone()
    return out


def hf_to_original(hf: dict) -> "OrderedDict[str, torch.Tensor]":
    """HF encoder keys -> original keys. q, k, v are concatenated in that order along dim 0."""
    o = OrderedDict()
    pe = "encoder.embeddings.patch_embeddings.proj."
    o["patch_embed.proj.weight"] = hf[pe + "weight"]  # [96, 3, 2, 16, 16] (out, C, t, h, w)
    o["patch_embed.proj.bias"] = hf[pe + "bias"]
    for i in range(LAYERS):
        h = f"encoder.layer.{i}."
        b = f"blocks.{i}."
        for n in ("weight", "bias"):
            o[b + f"norm1.{n}"] = hf[h + f"norm1.{n}"]
            o[b + f"attn.qkv.{n}"] = torch.cat(
                [hf[h + f"attention.query.{n}"], hf[h + f"attention.key.{n}"], hf[h + f"attention.value.{n}"]],
                dim=0,
            )
            o[b + f"attn.proj.{n}"] = hf[h + f"attention.proj.{n}"]
            o[b + f"norm2.{n}"] = hf[h + f"norm2.{n}"]
            o[b + f"mlp.fc1.{n}"] = hf[h + f"mlp.fc1.{n}"]
            o[b + f"mlp.fc2.{n}"] = hf[h + f"mlp.fc2.{n}"]
    o["norm.weight"] = hf["encoder.layernorm.weight"]
    o["norm.bias"] = hf["encoder.layernorm.bias"]
    return OrderedDict((k, v.contiguous().clone()) for k, v in o.items())


def original_to_hf(orig: dict) -> "OrderedDict[str, torch.Tensor]":
    """Inverse of hf_to_original (ignores `pos_embed`, as the Rust loader must)."""
    h = OrderedDict()
    pe = "encoder.embeddings.patch_embeddings.proj."
    h[pe + "weight"] = orig["patch_embed.proj.weight"]
    h[pe + "bias"] = orig["patch_embed.proj.bias"]
    for i in range(LAYERS):
        p = f"encoder.layer.{i}."
        b = f"blocks.{i}."
        for n in ("weight", "bias"):
            h[p + f"norm1.{n}"] = orig[b + f"norm1.{n}"]
            q, k, v = orig[b + f"attn.qkv.{n}"].chunk(3, dim=0)
            h[p + f"attention.query.{n}"] = q
            h[p + f"attention.key.{n}"] = k
            h[p + f"attention.value.{n}"] = v
            h[p + f"attention.proj.{n}"] = orig[b + f"attn.proj.{n}"]
            h[p + f"norm2.{n}"] = orig[b + f"norm2.{n}"]
            h[p + f"mlp.fc1.{n}"] = orig[b + f"mlp.fc1.{n}"]
            h[p + f"mlp.fc2.{n}"] = orig[b + f"mlp.fc2.{n}"]
    h["encoder.layernorm.weight"] = orig["norm.weight"]
    h["encoder.layernorm.bias"] = orig["norm.bias"]
    return h


# --------------------------------------------------------------------------------------------------
# Running the HF encoder
# --------------------------------------------------------------------------------------------------
@torch.no_grad()
def run_encoder(model: VJEPA2Model, video_btchw: torch.Tensor):
    """Encoder only: VJEPA2Model.forward(skip_predictor=True, output_hidden_states=True).

    (The hidden-state hooks are installed by the `capture_outputs` decorator on VJEPA2Model.forward,
    so calling model.encoder(...) directly would not return hidden states; with skip_predictor=True
    the predictor is never run, and with no masks the encoder sees all tokens.)

    HF hidden_states convention (transformers/utils/output_capturing.py, OutputRecorder on
    VJEPA2Layer under "encoder.layer", capture_initial_hidden_state=True,
    tie_last_hidden_states=False):
        len(hidden_states) == num_hidden_layers + 1
        hidden_states[0]   = patch embeddings (input of block 0)
        hidden_states[i]   = raw output of block i-1 (0-based), BEFORE the final layernorm
        hidden_states[-1]  = raw output of the last block (NOT normed; last_hidden_state is normed)
    so the output after 0-based block b is hidden_states[b + 1].
    """
    out = model(pixel_values_videos=video_btchw, skip_predictor=True, output_hidden_states=True)
    hs = out.hidden_states
    assert len(hs) == LAYERS + 1, len(hs)
    final = out.last_hidden_state
    mid = model.encoder.layernorm(hs[MID_LAYER_INDEX + 1])
    # Convention checks: hs[0] == patch embeddings, layernorm(hs[-1]) == last_hidden_state.
    emb = model.encoder.embeddings(video_btchw)
    assert torch.equal(hs[0], emb), "hidden_states[0] is not the patch embedding"
    assert torch.allclose(model.encoder.layernorm(hs[-1]), final, atol=0, rtol=0), "hs[-1] convention"
    # And hs[b+1] really is the output after block b (re-run the blocks by hand).
    x = emb
    for i, layer in enumerate(model.encoder.layer):
        x = layer(x, None)[0]
        assert torch.equal(x, hs[i + 1]), f"hidden_states[{i + 1}] is not the output of block {i}"
    return final.contiguous(), mid.contiguous(), hs


# --------------------------------------------------------------------------------------------------
# Independent NumPy implementation (float64) of the encoder as described in the README
# --------------------------------------------------------------------------------------------------
def np_rope_section(x: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """x [..., N, D] (D even), pos [N] integers. HF/V-JEPA 2 quirk: tiled tables, interleaved pairs."""
    d = x.shape[-1]
    half = d // 2
    omega = 1.0 / (10000.0 ** (np.arange(half) / half))  # omega_i = 10000^(-i/(D/2)), i < D/2
    ang = pos[:, None].astype(np.float64) * omega[None, :]  # [N, D/2]
    cos = np.concatenate([np.cos(ang), np.cos(ang)], axis=-1)  # TILED: [f0..f(D/2-1), f0..f(D/2-1)]
    sin = np.concatenate([np.sin(ang), np.sin(ang)], axis=-1)
    rot = np.empty_like(x)  # interleaved pair rotation: (x0, x1) -> (-x1, x0)
    rot[..., 0::2] = -x[..., 1::2]
    rot[..., 1::2] = x[..., 0::2]
    return x * cos + rot * sin


def np_positions(t: int, h: int, w: int):
    """Token order time-row-column: token n = (ti*h + hi)*w + wi."""
    n = np.arange(t * h * w)
    return n // (h * w), (n % (h * w)) // w, n % w


def np_rope(x: np.ndarray, t: int, h: int, w: int) -> np.ndarray:
    """x [..., N, head_dim]; sections [t | h | w | unrotated] of s = 2*((head_dim//3)//2) dims each."""
    hd = x.shape[-1]
    s = 2 * ((hd // 3) // 2)
    pt, ph, pw = np_positions(t, h, w)
    return np.concatenate(
        [
            np_rope_section(x[..., 0:s], pt),
            np_rope_section(x[..., s : 2 * s], ph),
            np_rope_section(x[..., 2 * s : 3 * s], pw),
            x[..., 3 * s :],
        ],
        axis=-1,
    )


def np_layernorm(x, w, b, eps=LN_EPS):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)  # biased variance
    return (x - mu) / np.sqrt(var + eps) * w + b


def np_gelu(x):
    from math import erf, sqrt

    return 0.5 * x * (1.0 + np.vectorize(erf)(x / sqrt(2.0)))  # exact erf GELU


def np_encoder(orig: dict, video_bcthw: np.ndarray, taps=(MID_LAYER_INDEX,)):
    """Full encoder from ORIGINAL keys and a B,C,T,H,W video. Returns (final, {tap: norm(x)})."""
    W = {k: v.double().numpy() for k, v in orig.items()}
    B, C, T, H, Wd = video_bcthw.shape
    t, h, w = T // TUBELET, H // PATCH, Wd // PATCH
    v = video_bcthw.astype(np.float64)
    # Patch embedding = reshape into (C, 2, 16, 16) patches (same flattening as the conv weight) + matmul.
    v = v.reshape(B, C, t, TUBELET, h, PATCH, w, PATCH)
    v = v.transpose(0, 2, 4, 6, 1, 3, 5, 7).reshape(B, t * h * w, C * TUBELET * PATCH * PATCH)
    pw = W["patch_embed.proj.weight"].reshape(HIDDEN, -1)
    x = v @ pw.T + W["patch_embed.proj.bias"]
    taps_out = {}
    for i in range(LAYERS):
        p = f"blocks.{i}."
        y = np_layernorm(x, W[p + "norm1.weight"], W[p + "norm1.bias"])
        qkv = y @ W[p + "attn.qkv.weight"].T + W[p + "attn.qkv.bias"]  # [B, N, 3*D]
        qkv = qkv.reshape(B, -1, 3, HEADS, HEAD_DIM).transpose(2, 0, 3, 1, 4)  # [3, B, heads, N, hd]
        q, k, vv = qkv[0], qkv[1], qkv[2]
        q, k = np_rope(q, t, h, w), np_rope(k, t, h, w)
        logits = (q @ k.transpose(0, 1, 3, 2)) * HEAD_DIM**-0.5
        logits -= logits.max(-1, keepdims=True)
        a = np.exp(logits)
        a /= a.sum(-1, keepdims=True)
        o = (a @ vv).transpose(0, 2, 1, 3).reshape(B, -1, HIDDEN)  # heads concatenated
        x = x + o @ W[p + "attn.proj.weight"].T + W[p + "attn.proj.bias"]
        y = np_layernorm(x, W[p + "norm2.weight"], W[p + "norm2.bias"])
        y = np_gelu(y @ W[p + "mlp.fc1.weight"].T + W[p + "mlp.fc1.bias"])
        x = x + y @ W[p + "mlp.fc2.weight"].T + W[p + "mlp.fc2.bias"]
        if i in taps:
            taps_out[i] = np_layernorm(x, W["norm.weight"], W["norm.bias"])
    final = np_layernorm(x, W["norm.weight"], W["norm.bias"])
    return final, taps_out


# --------------------------------------------------------------------------------------------------
# RoPE reference for the Rust RoPE unit test
# --------------------------------------------------------------------------------------------------
@torch.no_grad()
def make_rope_reference(seed: int):
    """q [1 head, 8 tokens, 32] on a (T=2, H=2, W=2) grid, rotated by HF's own functions.

    HF derives positions from config geometry: grid_size = crop_size // patch_size (rows = columns)
    and frames from the token index, so a (2, 2, 2) grid needs crop_size = 2 * patch = 32.
    We call VJEPA2RopeAttention.get_position_ids + VJEPA2RopeAttention.apply_rotary_embeddings
    (which calls the module-level rotate_queries_or_keys per section) directly.
    """
    cfg = make_config(crop=2 * PATCH)
    attn = hf_vjepa2.VJEPA2RopeAttention(cfg, hidden_size=HIDDEN, num_attention_heads=HEADS)
    assert attn.attention_head_size == HEAD_DIM and attn.grid_size == 2
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(1, 8, HEAD_DIM, generator=g)  # [heads=1, N=8, head_dim=32]
    dummy_hidden = torch.zeros(1, 8, HIDDEN)  # only its .size(1) (= N) is used for positions
    pos = attn.get_position_ids(dummy_hidden)  # (frame_ids, height_ids, width_ids), each [8] int64
    q_rot = attn.apply_rotary_embeddings(q.unsqueeze(0), pos)[0]  # input must be [B, heads, N, D]
    pos_thw = torch.stack([p.to(torch.int64) for p in pos], dim=-1)  # [8, 3] (t, h, w) per token
    # Independent check of the README description.
    ref = np_rope(q.double().numpy(), 2, 2, 2)
    err = np.abs(ref - q_rot.double().numpy()).max()
    assert err < 1e-5, f"NumPy RoPE description disagrees with HF: {err}"
    # The unrotated tail (dims 30, 31) must be untouched.
    assert torch.equal(q_rot[..., 30:], q[..., 30:])
    return OrderedDict(
        q=q.contiguous(),
        q_rotated=q_rot.contiguous(),
        positions_thw=pos_thw.contiguous(),
    ), err


# --------------------------------------------------------------------------------------------------
# Checks that the fixture can tell right from wrong
# --------------------------------------------------------------------------------------------------
@torch.no_grad()
def sensitivity_report(model: VJEPA2Model, video: torch.Tensor, final: torch.Tensor) -> dict:
    """Max |diff| of `final` under typical implementation mistakes (each must be >> tolerance)."""
    report = {}
    orig_rot = hf_vjepa2.rotate_queries_or_keys

    def interleaved_rope(x, pos):  # "textbook" RoPE with interleaved tables (the WRONG one here)
        B_, H_, N_, D_ = x.size()
        omega = 1.0 / 10000 ** (torch.arange(D_ // 2, dtype=x.dtype) / (D_ / 2.0))
        f = pos.unsqueeze(-1) * omega
        cos = f.cos().repeat_interleave(2, dim=-1)
        sin = f.sin().repeat_interleave(2, dim=-1)
        y = torch.stack((-x[..., 1::2], x[..., 0::2]), dim=-1).flatten(-2)
        return x * cos + y * sin

    def half_rope(x, pos):  # NeoX-style rotate_half with tiled tables (also WRONG here)
        B_, H_, N_, D_ = x.size()
        omega = 1.0 / 10000 ** (torch.arange(D_ // 2, dtype=x.dtype) / (D_ / 2.0))
        f = pos.unsqueeze(-1) * omega
        cos, sin = f.cos().repeat(1, 2), f.sin().repeat(1, 2)
        y = torch.cat((-x[..., D_ // 2 :], x[..., : D_ // 2]), dim=-1)
        return x * cos + y * sin

    for name, fn in (
        ("no_rope", lambda x, pos: x),
        ("interleaved_tables_rope", interleaved_rope),
        ("rotate_half_rope", half_rope),
    ):
        hf_vjepa2.rotate_queries_or_keys = fn
        try:
            f2 = model(pixel_values_videos=video, skip_predictor=True).last_hidden_state
        finally:
            hf_vjepa2.rotate_queries_or_keys = orig_rot
        report[name] = (f2 - final).abs().max().item()

    # Swapped spatial axes in positions (h <-> w) and reversed time.
    orig_gp = hf_vjepa2.VJEPA2RopeAttention.get_position_ids
    for name, remap in (
        ("swap_h_w_positions", lambda t, h, w: (t, w, h)),
        ("zero_time_positions", lambda t, h, w: (t * 0, h, w)),
    ):
        hf_vjepa2.VJEPA2RopeAttention.get_position_ids = lambda self, x, masks=None, _r=remap: _r(
            *orig_gp(self, x, masks)
        )
        try:
            f2 = model(pixel_values_videos=video, skip_predictor=True).last_hidden_state
        finally:
            hf_vjepa2.VJEPA2RopeAttention.get_position_ids = orig_gp
        report[name] = (f2 - final).abs().max().item()

    # Missing biases / default norm parameters.
    sd = {k: v.clone() for k, v in model.state_dict().items()}
    for name, pred in (
        ("qkv_bias_zeroed", lambda k: "attention." in k and k.endswith("bias") and "proj" not in k),
        ("layernorm_affine_default", lambda k: "norm" in k),
        ("final_norm_default", lambda k: "encoder.layernorm" in k),
    ):
        with torch.no_grad():
            for k, p in model.state_dict().items():
                if k.startswith("encoder.") and pred(k):
                    p.copy_(torch.ones_like(p) if k.endswith("weight") else torch.zeros_like(p))
        f2 = model(pixel_values_videos=video, skip_predictor=True).last_hidden_state
        model.load_state_dict(sd)
        report[name] = (f2 - final).abs().max().item()
    return report


# --------------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------------
def save_st(tensors: dict, path: Path, meta: dict | None = None) -> None:
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(path), metadata=meta)


def save_checkpoint_pt(orig: dict, path: Path) -> None:
    """SurgMotion-like pickle: {"encoder": {"module.backbone.<original key>": tensor}, "epoch": 0}."""
    enc = OrderedDict(("module.backbone." + k, v.contiguous().to(torch.float32).clone()) for k, v in orig.items())
    torch.save({"encoder": enc, "epoch": 0}, str(path))  # default zip format


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args()
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)

    # ---- model with deterministic random weights ------------------------------------------------
    model = build_model(SEED)
    randomize_encoder(model, SEED + 1)
    hf_sd = hf_encoder_state_dict(model)

    # ---- input video ------------------------------------------------------------------------------
    g = torch.Generator().manual_seed(SEED + 2)
    video = torch.randn(1, FRAMES, 3, CROP, CROP, generator=g)  # (B, T, C, H, W), "normalised pixels"
    video_bcthw = video.permute(0, 2, 1, 3, 4).contiguous()  # (B, C, T, H, W) for the Rust side

    # ---- reference outputs ------------------------------------------------------------------------
    final, mid, hs = run_encoder(model, video)
    assert final.shape == (1, NUM_TOKENS, HIDDEN) and mid.shape == (1, NUM_TOKENS, HIDDEN)

    # SDPA (the transformers default when not forced to eager) must agree with eager.
    model_sdpa = build_model(SEED, attn_implementation="sdpa")
    model_sdpa.load_state_dict(model.state_dict())
    with torch.no_grad():
        f_sdpa = model_sdpa(pixel_values_videos=video, skip_predictor=True).last_hidden_state
    sdpa_err = (f_sdpa - final).abs().max().item()
    assert sdpa_err < 1e-4, sdpa_err

    # ---- weights in both layouts --------------------------------------------------------------------
    orig = hf_to_original(hf_sd)
    orig_with_pos = OrderedDict(orig)
    orig_with_pos["pos_embed"] = torch.zeros(1, NUM_TOKENS, HIDDEN)  # unused; loader must ignore it

    # ---- write --------------------------------------------------------------------------------------
    # ONE metadata entry only: safetensors serialises __metadata__ from a hash map, so with two or more
    # entries their order (hence the file bytes) changes from run to run.
    st_meta = {"generator": f"tools/make_encoder_fixture.py (transformers {transformers.__version__})"}
    save_st({"video": video, "video_bcthw": video_bcthw}, out / "input.safetensors", st_meta)
    save_st(
        {"final": final, "mid": mid, "mid_layer_index": torch.tensor([MID_LAYER_INDEX], dtype=torch.int64)},
        out / "expected.safetensors",
        st_meta,
    )
    save_st(orig_with_pos, out / "weights_original.safetensors", st_meta)
    save_st(hf_sd, out / "weights_hf.safetensors", st_meta)
    save_checkpoint_pt(orig_with_pos, out / "checkpoint.pt")
    rope, rope_err = make_rope_reference(SEED + 3)
    save_st(rope, out / "rope_reference.safetensors", st_meta)

    # ---- round-trip checks --------------------------------------------------------------------------
    # (a) weights_original -> HF keys -> fresh model (different seed) reproduces the outputs exactly.
    loaded = load_file(str(out / "weights_original.safetensors"))
    assert "pos_embed" in loaded
    fresh = build_model(SEED + 100)
    missing, unexpected = fresh.load_state_dict(original_to_hf(loaded), strict=False)
    assert not unexpected, unexpected
    assert all(not k.startswith("encoder.") for k in missing), missing
    f2, m2, _ = run_encoder(fresh, load_file(str(out / "input.safetensors"))["video"])
    exp = load_file(str(out / "expected.safetensors"))
    assert torch.equal(f2, exp["final"]) and torch.equal(m2, exp["mid"]), "original-key round trip"
    # (b) weights_hf loads into a fresh model with every encoder key present, same outputs.
    fresh2 = build_model(SEED + 200)
    missing, unexpected = fresh2.load_state_dict(load_file(str(out / "weights_hf.safetensors")), strict=False)
    assert not unexpected and all(not k.startswith("encoder.") for k in missing)
    f3, _, _ = run_encoder(fresh2, video)
    assert torch.equal(f3, final)
    # (c) checkpoint.pt holds the same tensors under "encoder" with "module.backbone." prefixes.
    ck = torch.load(str(out / "checkpoint.pt"), map_location="cpu", weights_only=True)
    assert set(ck) == {"encoder", "epoch"} and ck["epoch"] == 0
    stripped = {k.removeprefix("module.").removeprefix("backbone."): v for k, v in ck["encoder"].items()}
    assert stripped.keys() == loaded.keys()
    assert all(torch.equal(stripped[k], loaded[k]) for k in loaded)
    # (d) independent NumPy float64 implementation from ORIGINAL keys on the B,C,T,H,W video.
    np_final, np_taps = np_encoder(loaded, load_file(str(out / "input.safetensors"))["video_bcthw"].numpy())
    np_err_final = np.abs(np_final - final.double().numpy()).max()
    np_err_mid = np.abs(np_taps[MID_LAYER_INDEX] - mid.double().numpy()).max()
    assert np_err_final < 1e-4 and np_err_mid < 1e-4, (np_err_final, np_err_mid)

    sens = sensitivity_report(model, video, final)

    # ---- summary ------------------------------------------------------------------------------------
    print(f"torch {torch.__version__}  transformers {transformers.__version__}  numpy {np.__version__}")
    print(f"final: shape {tuple(final.shape)} mean {final.mean():.6f} std {final.std():.6f}")
    print(f"mid:   shape {tuple(mid.shape)} mean {mid.mean():.6f} std {mid.std():.6f}")
    print(f"hidden_states: {len(hs)} entries; mid = encoder.layernorm(hidden_states[{MID_LAYER_INDEX + 1}])")
    print(f"eager vs sdpa max|diff| {sdpa_err:.3e}")
    print(f"numpy float64 reference vs HF: final {np_err_final:.3e}, mid {np_err_mid:.3e}; rope {rope_err:.3e}")
    print("sensitivity (max|diff| of final under a mistake):")
    for k, v in sens.items():
        print(f"  {k:28s} {v:.4f}")
    for p in sorted(out.iterdir()):
        if p.is_file():
            print(f"{p.name:32s} {p.stat().st_size:9d} B  sha256 {sha256(p)[:16]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

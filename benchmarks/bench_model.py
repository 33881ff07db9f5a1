"""VertexFormer training-step throughput (SDPA) vs the same network on nn.MultiheadAttention.

Paper configuration: T=10, d=64, L=2, 4 heads, 196 patch tokens of 768, AdamW. On CPU the batch is
reduced (default 2 clips, say so in the table); on a GPU run `--device cuda --batch 128 --bf16`.
The reference calls nn.MultiheadAttention the straightforward way (`attn(q, k, v)[0]`, default
need_weights=True, which materialises and averages the attention weights).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hope_model.config import ModelConfig  # noqa: E402
from hope_model.model import VertexFormer, training_flops_per_clip  # noqa: E402


class MHASelfAttention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)

    def forward(self, x):
        return self.attn(x, x, x)[0]


class MHACrossAttention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.attn = nn.MultiheadAttention(dim, heads, batch_first=True)

    def forward(self, x, memory):
        return self.attn(x, memory, memory)[0]


class VertexFormerMHA(VertexFormer):
    """The same network with every attention through nn.MultiheadAttention (benchmark reference)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__(cfg, self_attention=MHASelfAttention, cross_attention=MHACrossAttention)


def copy_weights(src: VertexFormer, dst: VertexFormerMHA) -> None:
    """Load the SDPA model's weights into the MHA model (fused in_proj = [q; k; v])."""
    state = {}
    for key, value in src.state_dict().items():
        parts = key.split(".")
        if len(parts) >= 4 and parts[0] == "blocks" and parts[2] in ("spatial", "temporal", "cross"):
            prefix = ".".join(parts[:3]) + ".attn."
            name, kind = parts[3], parts[4]
            if name == "proj":
                state[prefix + f"out_proj.{kind}"] = value
                continue
            if name in ("qkv", "q"):
                other = src.state_dict().get(".".join(parts[:3]) + f".kv.{kind}")
                fused = value if name == "qkv" else torch.cat([value, other])
                state[prefix + f"in_proj_{kind}"] = fused
            continue
        state[key] = value
    dst.load_state_dict(state)


def make_batch(cfg: ModelConfig, batch: int, frames: int, device, patches: int = 196):
    g = torch.Generator().manual_seed(0)
    inputs = {
        "verts_local": torch.randn(batch, frames, 778, 3, generator=g) * 0.05,
        "global_orient": torch.randn(batch, frames, 3, generator=g),
        "transl": torch.randn(batch, frames, 3, generator=g) * 0.3,
        "patch_tokens": torch.randn(batch, frames, patches, cfg.patch_dim, generator=g),
    }
    target = torch.rand(batch, frames, 778, generator=g)
    return {k: v.to(device) for k, v in inputs.items()}, target.to(device)


def time_train_step(model, inputs, target, *, steps: int, bf16: bool, device) -> float:
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)

    def step():
        with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=bf16):
            out = model(inputs)
        loss = (out["pressure"] - target).abs().mean() + out["contact_logit"].square().mean() * 1e-3
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    step()  # warm-up
    if device.type == "cuda":
        torch.cuda.synchronize()
    start = time.perf_counter()
    for _ in range(steps):
        step()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return (time.perf_counter() - start) / steps


@torch.no_grad()
def time_inference(model, inputs, *, repeats: int, bf16: bool, device) -> float:
    model.eval()
    one = {k: v[:1] for k, v in inputs.items()}
    with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=bf16):
        model(one)
        if device.type == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        for _ in range(repeats):
            model(one)
        if device.type == "cuda":
            torch.cuda.synchronize()
    model.train()
    return (time.perf_counter() - start) / repeats


def run(quick: bool, *, device: str = "cpu", batch: int | None = None, bf16: bool = False) -> list[dict]:
    dev = torch.device(device)
    cfg = ModelConfig()  # the paper's d=64, L=2, 4 heads, all inputs on
    frames = 10
    batch = batch or (1 if quick else 2)
    steps = 2 if quick else 5
    torch.manual_seed(0)
    sdpa = VertexFormer(cfg).to(dev)
    mha = VertexFormerMHA(cfg).to(dev)
    copy_weights(sdpa, mha)
    inputs, target = make_batch(cfg, batch, frames, dev)
    with torch.no_grad():  # same network: outputs agree before timing
        a, b = sdpa(inputs)["pressure"], mha(inputs)["pressure"]
        max_diff = float((a - b).abs().max())
    t_sdpa = time_train_step(sdpa, inputs, target, steps=steps, bf16=bf16, device=dev)
    t_mha = time_train_step(mha, inputs, target, steps=steps, bf16=bf16, device=dev)
    flops = 3 * training_flops_per_clip(cfg, frames) * batch
    lat_sdpa = time_inference(sdpa, inputs, repeats=steps, bf16=bf16, device=dev)
    lat_mha = time_inference(mha, inputs, repeats=steps, bf16=bf16, device=dev)
    tag = f"{device}, batch {batch}{' (reduced from 128)' if batch < 128 else ''}{', bf16' if bf16 else ', fp32'}"
    return [
        {"name": f"train step clips/s, SDPA [{tag}]", "value": batch / t_sdpa, "unit": "clips/s",
         "reference": batch / t_mha, "ratio": t_mha / t_sdpa, "target": 1.5},
        {"name": f"train step clips/s, nn.MultiheadAttention [{tag}]", "value": batch / t_mha, "unit": "clips/s"},
        {"name": f"train achieved GFLOP/s, SDPA [{tag}]", "value": flops / t_sdpa / 1e9, "unit": "GFLOP/s",
         "reference": flops / t_mha / 1e9},
        {"name": f"inference latency per clip, SDPA [{device}]", "value": lat_sdpa * 1e3, "unit": "ms",
         "reference": lat_mha * 1e3, "ratio": lat_mha / lat_sdpa},
        {"name": "SDPA vs MHA max |pressure| difference", "value": max_diff, "unit": "kPa"},
    ]


def _print(rows: list[dict]) -> None:
    for r in rows:
        extra = "".join(f"  {k}={r[k]:.3g}" for k in ("reference", "ratio", "target") if k in r)
        print(f"{r['name']:<70} {r['value']:>10.3f} {r['unit']}{extra}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batch", type=int, default=None)
    parser.add_argument("--bf16", action="store_true")
    args = parser.parse_args()
    _print(run(args.quick, device=args.device, batch=args.batch, bf16=args.bf16))

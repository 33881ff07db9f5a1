"""MANO layer forward throughput (hands/s) on the stand-in model, CPU, no autograd."""

from __future__ import annotations

import tempfile
import time

import torch

from hope_data.mano import ManoLayer, load_mano_arrays
from hope_data.standin import write_standin_mano


def _time_forward(layer: ManoLayer, batch: int, repeats: int) -> float:
    g = torch.Generator().manual_seed(0)
    args = (torch.randn(batch, 3, generator=g) * 0.5, torch.randn(batch, 45, generator=g) * 0.5,
            torch.randn(batch, 10, generator=g), torch.randn(batch, 3, generator=g) * 0.1)
    with torch.no_grad():
        layer(*args)
        best = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter()
            layer(*args)
            best = min(best, time.perf_counter() - t0)
    return best


def run(quick: bool) -> list[dict]:
    with tempfile.TemporaryDirectory() as tmp:
        write_standin_mano(tmp)
        layer = ManoLayer(load_mano_arrays(tmp, "right"))
    rows = []
    for batch in (1, 128, 1024):
        best = _time_forward(layer, batch, 5 if quick else 20)
        rows.append({"name": f"mano_forward_B{batch}", "value": batch / best, "unit": "hands/s",
                     "ms_per_call": best * 1e3, **({"target": 1024 / 0.1} if batch == 1024 else {})})
    return rows


if __name__ == "__main__":
    print(f"torch threads: {torch.get_num_threads()}")
    for row in run(quick=False):
        print(f"{row['name']:<22} {row['value']:>12.0f} {row['unit']:<8} {row['ms_per_call']:8.2f} ms/call")

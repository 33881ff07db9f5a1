"""How the synthetic scenes look: skin tones, load-dependent blanching and table-top backgrounds.

The rasteriser itself is hope_data/mesh_rasterizer.py, shared with the label pictures (hope_data/pictures) and
PVDB's pad projection.
"""
from __future__ import annotations

import cv2
import numpy as np

# Blanched skin (pale, slightly yellow-white): what a fingertip pulp looks like under load.
BLANCHED_RGB = np.array([0.96, 0.91, 0.80])
SKIN_TONES_RGB = np.array(
    [[0.93, 0.76, 0.65], [0.87, 0.66, 0.53], [0.76, 0.55, 0.42], [0.60, 0.42, 0.31], [0.45, 0.31, 0.23]]
)


def blanch(skin_rgb: np.ndarray, pressure_kpa: np.ndarray, half_kpa: float = 6.0, max_mix: float = 0.85) -> np.ndarray:
    """Skin colour under load: mixes toward pale yellow-white as pressure rises (saturating)."""
    mix = max_mix * (1.0 - np.exp(-np.maximum(pressure_kpa, 0.0) / half_kpa))
    return skin_rgb * (1.0 - mix[:, None]) + BLANCHED_RGB * mix[:, None]


def procedural_background(seed: int, width: int, height: int) -> np.ndarray:
    """A table-top-like texture (smooth colour noise plus grain and stripes), fixed by the seed."""
    rng = np.random.default_rng(seed)
    grey = rng.uniform(0.3, 0.7)
    base = grey + 0.35 * (rng.uniform(0.2, 0.8, size=3) - 0.5)  # muted, table-like colours
    out = np.zeros((height, width, 3), np.float32)
    tint = rng.uniform(0.6, 1.0, size=3).astype(np.float32)  # noise mostly in brightness, a little in hue
    for cells, amp in ((4, 0.16), (16, 0.07), (64, 0.035)):
        noise = rng.normal(0.0, 1.0, size=(cells * height // width + 2, cells + 2, 1)).astype(np.float32)
        noise = noise * tint + 0.12 * rng.normal(0.0, 1.0, size=noise.shape[:2] + (3,)).astype(np.float32)
        out += amp * cv2.resize(noise, (width, height), interpolation=cv2.INTER_CUBIC)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    angle, period = rng.uniform(0, np.pi), rng.uniform(12, 60)
    stripes = np.sin((xx * np.cos(angle) + yy * np.sin(angle)) * (2 * np.pi / period) + out[..., 0] * 6.0)
    out += (0.05 * stripes)[..., None]
    img = np.clip(base[None, None, :] + out, 0.0, 1.0)
    return (img * 255.0 + 0.5).astype(np.uint8)

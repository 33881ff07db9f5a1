"""EgoPressure's labels on the world-frame (pad-frame) hand: which vertices the pad can measure, the pad
projection that cross-checks the UV labels (the Sensel grid read under each vertex, as PVDB's lift reads its
pad), and the agreement of the two.

Validity (`sensed`): the pad measures only its top surface. A vertex is labelled where it is over the pad's
interior (EDGE_MARGIN_M inside the 240 x 137.5 mm footprint) and no deeper than SURFACE_TOL_M below the top
surface (MANO fits sink a few millimetres into the pad), or where it is more than SURFACE_TOL_M above the top
surface's plane (nothing there to touch). Near or below that plane beyond the interior it could touch the
pad's edge or underside, which no sensel sees: not valid (grasp-edge gestures: fingers on the edge, thumb
under; a wrist hanging over the edge). Only palmar vertices carry labels (the side a pad is pressed with;
hope_data.mano.palm_side), as for PVDB."""
from __future__ import annotations

import numpy as np

from converters.egopressure.release import FORCE_SHAPE, KPA_PER_COUNT, PAD_HALF_X, PAD_HALF_Y

EDGE_MARGIN_M = 0.005
SURFACE_TOL_M = 0.005
PAD_MAX_HEIGHT_M = 0.005  # the cross-check reads the pad under vertices within this of the top surface
VALIDITY_RULE = (f"palmar vertices over the pad interior ({EDGE_MARGIN_M * 1000:g} mm inside the footprint) at "
                 f"z <= +{SURFACE_TOL_M * 1000:g} mm, or anywhere at z < -{SURFACE_TOL_M * 1000:g} mm (above the "
                 "top surface); annotated frames only")


def pad_grid(verts_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(row, col) sensel coordinates of world points: col = 185 (x + 0.120) / 0.240, row = 105 (y + 0.06875) /
    0.1375 (the toolkit's corner correspondences)."""
    rows, cols = FORCE_SHAPE
    col = cols * (verts_world[..., 0] + PAD_HALF_X) / (2 * PAD_HALF_X)
    row = rows * (verts_world[..., 1] + PAD_HALF_Y) / (2 * PAD_HALF_Y)
    return row, col


def sensed(verts_world: np.ndarray, palmar: np.ndarray) -> np.ndarray:
    """(n, 778) bool: the vertices whose pressure the pad can measure (module docstring)."""
    x, y, z = verts_world[..., 0], verts_world[..., 1], verts_world[..., 2]
    interior = (np.abs(x) <= PAD_HALF_X - EDGE_MARGIN_M) & (np.abs(y) <= PAD_HALF_Y - EDGE_MARGIN_M)
    ok = (interior & (z <= SURFACE_TOL_M)) | (z < -SURFACE_TOL_M)
    return ok & np.asarray(palmar, bool)[None]


def pad_projection_kpa(verts_world: np.ndarray, force_counts: np.ndarray) -> np.ndarray:
    """(n, 778) kPa of the sensel under each vertex within PAD_MAX_HEIGHT_M of the top surface (nearest cell,
    floor, as the toolkit's warp_force_to_image), NaN where no sensel is under it or it is higher."""
    rows, cols = FORCE_SHAPE
    row, col = pad_grid(verts_world)
    inside = (col >= 0) & (col < cols) & (row >= 0) & (row < rows) & (np.abs(verts_world[..., 2]) <= PAD_MAX_HEIGHT_M)
    r = np.clip(np.floor(row), 0, rows - 1).astype(np.int64)
    c = np.clip(np.floor(col), 0, cols - 1).astype(np.int64)
    n = len(verts_world)
    flat = force_counts.reshape(n, -1)
    kpa = np.take_along_axis(flat, r * cols + c, axis=1) * KPA_PER_COUNT
    return np.where(inside, np.maximum(kpa, 0), np.nan).astype(np.float32)


class Agreement:
    """The UV labels against the pad projection, pooled over vertex-frames where both exist and are valid."""

    def __init__(self):
        self.n = 0
        self.both = self.either = 0
        self.abs_sum = 0.0
        self.sums = np.zeros(5)  # x, y, xx, yy, xy for a Pearson correlation

    def add(self, uv_kpa: np.ndarray, pad_kpa: np.ndarray, valid: np.ndarray, threshold: float) -> None:
        keep = valid & np.isfinite(pad_kpa) & np.isfinite(uv_kpa)
        a, b = uv_kpa[keep].astype(np.float64), pad_kpa[keep].astype(np.float64)
        self.n += a.size
        self.both += int(np.count_nonzero((a > threshold) & (b > threshold)))
        self.either += int(np.count_nonzero((a > threshold) | (b > threshold)))
        self.abs_sum += float(np.abs(a - b).sum())
        self.sums += [a.sum(), b.sum(), (a * a).sum(), (b * b).sum(), (a * b).sum()]

    def merge(self, other: dict) -> None:
        self.n += other["n"]
        self.both += other["both"]
        self.either += other["either"]
        self.abs_sum += other["abs_sum"]
        self.sums += np.asarray(other["sums"])

    def state(self) -> dict:
        return {"n": self.n, "both": self.both, "either": self.either, "abs_sum": self.abs_sum,
                "sums": [float(s) for s in self.sums]}

    def summary(self) -> dict:
        if not self.n:
            return {"vertex_frames": 0}
        sx, sy, sxx, syy, sxy = self.sums
        var = (sxx - sx * sx / self.n) * (syy - sy * sy / self.n)
        return {"vertex_frames": self.n, "contact_iou": self.both / self.either if self.either else None,
                "mean_abs_kpa": self.abs_sum / self.n,
                "pearson": float((sxy - sx * sy / self.n) / np.sqrt(var)) if var > 0 else None}

"""The measured pad map lifted onto a hand's palmar vertices: `sample` (the bilinear kPa at each vertex's
orthogonal foot on the pad, PV's image-space route) or `fit` (the per-vertex kPa whose splat onto the pad,
hope-eval's kernel, reproduces the map best in least squares), and the round-trip terms of those labels."""
from __future__ import annotations

import numpy as np

from hope_data.pad import PAD_COLS, PAD_ROWS, PadCamera, pad_splat_weights, splat, world_pad_coords

LIFT_MODES = ("sample", "fit")


# -- lifting by sampling -----------------------------------------------------------------------
def pad_maps_padded(kpa: np.ndarray) -> np.ndarray:
    """(F, 105, 185) -> (F, 107, 187) with a zero border: OpenCV's constant border for bilinear taps."""
    return np.pad(np.asarray(kpa, dtype=np.float32), ((0, 0), (1, 1), (1, 1)))


def sample_bilinear(padded: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Bilinear kPa at (row, col) per frame (index = coordinate), 0 beyond the pad; rows/cols (F, P)."""
    f, hp, wp = padded.shape
    r0f, c0f = np.floor(rows), np.floor(cols)
    fr, fc = (rows - r0f).astype(np.float32), (cols - c0f).astype(np.float32)
    r0, c0 = r0f.astype(np.int64) + 1, c0f.astype(np.int64) + 1
    inside = (r0 >= 0) & (r0 <= hp - 2) & (c0 >= 0) & (c0 <= wp - 2)
    base = np.arange(f)[:, None] * (hp * wp) + np.clip(r0, 0, hp - 2) * wp + np.clip(c0, 0, wp - 2)
    flat = padded.reshape(-1)
    top = flat[base] * (1 - fc) + flat[base + 1] * fc
    bottom = flat[base + wp] * (1 - fc) + flat[base + wp + 1] * fc
    return np.where(inside, top * (1 - fr) + bottom * fr, np.float32(0))


def on_pad(rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Inside the pad rectangle of PV's corner correspondences, [0, 105] x [0, 185]."""
    return (rows >= 0) & (rows <= PAD_ROWS) & (cols >= 0) & (cols <= PAD_COLS)


def lift_sample(pad_palmar: np.ndarray, kpa_padded: np.ndarray, palmar_index: np.ndarray, frame_valid: np.ndarray,
                max_height_m: float | None = None, num_vertices: int = 778):
    """Per-vertex (pressure kPa, pressure_valid) from the pad coordinates (F, P, 3) of the palmar vertices."""
    f = pad_palmar.shape[0]
    rows, cols, height = pad_palmar[..., 0], pad_palmar[..., 1], pad_palmar[..., 2]
    valid = on_pad(rows, cols) & np.asarray(frame_valid, bool)[:, None]
    if max_height_m is not None:
        valid &= height <= max_height_m
    sampled = sample_bilinear(kpa_padded, rows, cols)
    pressure = np.zeros((f, num_vertices), np.float32)
    pressure_valid = np.zeros((f, num_vertices), bool)
    pressure[:, palmar_index] = np.where(valid, sampled, 0)
    pressure_valid[:, palmar_index] = valid
    return pressure, pressure_valid


def lift_pressure(vertices_cam: np.ndarray, camera: PadCamera, kpa_padded: np.ndarray, palmar_index: np.ndarray,
                  frame_valid: np.ndarray, max_height_m: float | None = None):
    """Per-vertex (pressure kPa, pressure_valid) for (F, 778, 3) camera-frame vertices (the `sample` lift)."""
    pad = camera.pad_coords(vertices_cam[:, palmar_index])
    return lift_sample(pad, kpa_padded, palmar_index, frame_valid, max_height_m, vertices_cam.shape[1])


# -- the splat: vertex values -> pad map, and the lift that inverts it ---------------------------
FIT_RIDGE = 1e-10  # relative to the mean diagonal of the normal equations: damps only unobservable directions


def fit_from_weights(pix: np.ndarray, vidx: np.ndarray, w: np.ndarray, kpa: np.ndarray, num_vertices: int = 778):
    """The `fit` lift: per-vertex kPa p minimising |splat(p) - map| over the covered sensels.

    A map that is the splat of some p >= 0 is reproduced exactly (to the FIT_RIDGE damping, which
    only sends directions no sensel observes to 0); negatives are clipped to 0. Vertices with no
    weight on any covered sensel are not observed: (pressure 0, observed False). The normal
    equations are sparse (a vertex couples to its neighbours only) and solved sparse: dense
    least squares on a few hundred unknowns costs 10-100x more per frame.
    """
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    pressure = np.zeros(num_vertices, np.float32)
    observed = np.zeros(num_vertices, bool)
    keep = (w > 0).any(axis=1)
    if not keep.any():
        return pressure, observed
    pix, vidx, w = pix[keep], vidx[keep], w[keep]
    cols, inverse = np.unique(vidx.ravel(), return_inverse=True)
    A = sp.csr_matrix((w.ravel(), (np.repeat(np.arange(len(pix)), 3), inverse.ravel())), shape=(len(pix), len(cols)))
    seen = np.asarray((A > 0).sum(axis=0)).ravel() > 0
    G = (A.T @ A).tocsc()
    ridge = FIT_RIDGE * G.diagonal().mean()
    b = A.T @ np.asarray(kpa, dtype=np.float64).reshape(-1)[pix]
    solution = np.atleast_1d(spsolve(G + ridge * sp.identity(len(cols), format="csc"), b))
    pressure[cols[seen]] = np.maximum(solution[seen], 0.0)
    observed[cols[seen]] = True
    return pressure, observed


# -- one hand's labels ---------------------------------------------------------------------------
def lift_labels(verts_world, frame_valid, kpa_label, kpa_padded, kpa_measured, up, palmar, faces, *, lift: str,
                max_height_m: float | None):
    """Labels from world-frame vertices (F, 778, 3), and per-frame round-trip terms (the splat of
    those labels against the measured map, and a zero prediction's, for frames left out)."""
    from hope_data.metrics import pad_map_terms

    f = len(frame_valid)
    pad = world_pad_coords(verts_world, up)
    palmar_mask = np.zeros(verts_world.shape[1], bool)
    palmar_mask[palmar] = True
    if lift == "sample":
        pressure, pvalid = lift_sample(pad[:, palmar], kpa_padded, palmar, frame_valid, max_height_m)
    else:
        pressure = np.zeros((f, verts_world.shape[1]), np.float32)
        pvalid = np.zeros(pressure.shape, bool)
    pred = np.zeros((f, PAD_ROWS, PAD_COLS), np.float32)
    for t in np.flatnonzero(frame_valid):
        weights = pad_splat_weights(pad[t], faces, palmar_mask)  # hope-eval's kernel
        if lift == "fit":
            fit_weights = weights
            if max_height_m is not None:
                fit_weights = pad_splat_weights(pad[t], faces, palmar_mask & (pad[t, :, 2] <= max_height_m))
            pressure[t], pvalid[t] = fit_from_weights(*fit_weights, kpa_label[t], verts_world.shape[1])
        pred[t] = splat(*weights, np.where(pvalid[t], pressure[t], 0))
    terms = pad_map_terms(pred, kpa_measured)
    zero_terms = pad_map_terms(np.zeros_like(kpa_measured), kpa_measured)
    return pressure, pvalid, terms, zero_terms

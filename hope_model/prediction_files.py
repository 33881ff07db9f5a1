"""A method's own predictions, scored with hope-eval's protocol (`hope-eval --predictions FILE STORE`):
the file layout and the predictor that reads it."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from hope_data.errors import HopeError
from hope_model.predictors import Predictor

PREDICTIONS_LAYOUT = (
    "A predictions file is one .npz per store (`hope-eval --predictions FILE STORE`): `pressure` float (N, 778) in "
    "the store's pressure unit and `contact_prob` float (N, 778) in [0, 1] (or `contact` bool (N, 778)), row i for "
    "the store's frame i (N = the store's frame count; frame i is `frames.zarr` row i, tracks in the store's order); "
    "or the same arrays for a subset of frames with `frame` int (M,) giving each row's store frame. A frame without "
    "a row, or a row with NaN, counts as predicting no contact and zero pressure (HACO's rule: every sample counts). "
    "`pressure` may be left out for a contact-only method (pressure n/a)."
)


def predictions_predictor(path: str | Path, store) -> tuple[Predictor, bool]:
    """(predictor over StoreClips batches, whether the file has pressure) for a predictions .npz (PREDICTIONS_LAYOUT).

    Every labelled frame of the chosen split is scored, whether or not the store holds a hand input for it."""
    path = Path(path)
    try:
        data = dict(np.load(path, allow_pickle=False))
    except (OSError, ValueError) as e:
        raise HopeError(f"{path}: not a readable .npz ({type(e).__name__})") from None
    n = int(store.num_frames)
    if "contact_prob" in data:
        prob = np.asarray(data["contact_prob"], dtype=np.float32)
    elif "contact" in data:
        prob = np.asarray(data["contact"]).astype(np.float32)
    else:
        raise HopeError(f"{path}: field 'contact_prob' (or 'contact') missing")
    has_pressure = "pressure" in data
    pressure = np.asarray(data["pressure"], dtype=np.float32) if has_pressure else np.zeros_like(prob)
    rows = np.asarray(data["frame"], dtype=np.int64) if "frame" in data else np.arange(len(prob))
    for name, a in (("contact_prob", prob), ("pressure", pressure)):
        if a.ndim != 2 or a.shape[1] != 778 or len(a) != len(rows):
            raise HopeError(f"{path}: field '{name}' has shape {a.shape}, expected ({len(rows)}, 778)")
    if "frame" not in data and len(prob) != n:
        raise HopeError(f"{path}: {len(prob)} rows but the store has {n} frames; give 'frame' for a subset")
    if len(rows) and (rows.min() < 0 or rows.max() >= n):
        raise HopeError(f"{path}: field 'frame' holds indices outside the store's {n} frames")
    full_p, full_c = np.zeros((n, 778), np.float32), np.zeros((n, 778), np.float32)
    ok = np.isfinite(prob).all(1) & np.isfinite(pressure).all(1)
    full_c[rows[ok]], full_p[rows[ok]] = np.clip(prob[ok], 0.0, 1.0), pressure[ok]
    starts = np.array([t.start for t in store.tracks], dtype=np.int64)

    def predict(batch: dict) -> dict:
        ti = batch["track_index"].cpu().numpy().reshape(-1)
        cs = batch["clip_start"].cpu().numpy().reshape(-1)
        t = batch["contact"].shape[1]
        frames = starts[ti][:, None] + cs[:, None] + np.arange(t)[None, :]
        batch["mano_valid"] = torch.ones_like(batch["mano_valid"])  # a method's own inputs: every frame counts
        return {"contact_prob": torch.from_numpy(full_c[frames]), "pressure": torch.from_numpy(full_p[frames])}

    return predict, has_pressure

"""The plain HOPE estimates npz: already in the schema's convention, read without pickle.

Keys (N = frames of the video, frame t at row t):
  global_orient (N, 3)  axis-angle, camera frame
  hand_pose     (N, 45) absolute axis-angle, flat-hand-mean convention (left hands: left-MANO convention)
  betas         (N, 10)
  transl        (N, 3)  metres, camera frame (MANO transl)
  valid         (N,)    bool
  side          ()      str, "right" or "left"
  frame         (N,)    int, optional: frame numbers (default 0..N-1)
  camera_K      (3, 3)  optional: the camera the translation refers to, when not the video's own
Left-hand betas are read as the reconstructors' "fixed" left MANO model (hope_data.hand_estimates.LEFT_MODEL).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from hope_data.hand_estimates.estimates import Estimates, require_numeric
from hope_data.errors import HopeError
from hope_data.safe_pickle import load_plain_npz

REQUIRED = {"global_orient": 3, "hand_pose": 45, "betas": 10, "transl": 3}


def write_hope_npz(path: str | Path, global_orient, hand_pose, betas, transl, valid, side: str,
                   frame=None, camera_K=None) -> None:
    extra = {} if camera_K is None else {"camera_K": np.asarray(camera_K, np.float64)}
    n = len(valid)
    np.savez(path, global_orient=np.asarray(global_orient, np.float32), hand_pose=np.asarray(hand_pose, np.float32),
             betas=np.asarray(betas, np.float32), transl=np.asarray(transl, np.float32),
             valid=np.asarray(valid, bool), side=np.array(side),
             frame=np.arange(n, dtype=np.int64) if frame is None else np.asarray(frame, np.int64), **extra)


def load_hope_npz(path: Path, *, side: str | None = None) -> Estimates:
    data = load_plain_npz(path, label=str(path))
    for key in (*REQUIRED, "valid", "side"):
        if key not in data:
            raise HopeError(f"{path}: field '{key}' missing")
    require_numeric(data, path, (*REQUIRED, "frame", "camera_K"))
    n = data["valid"].shape[0] if data["valid"].ndim == 1 else -1
    if n < 0 or data["valid"].dtype != bool:
        raise HopeError(f"{path}: field 'valid' must be a (N,) bool array, got {data['valid'].dtype} {data['valid'].shape}")
    for key, width in REQUIRED.items():
        if data[key].shape != (n, width):
            raise HopeError(f"{path}: field '{key}' has shape {data[key].shape}, expected ({n}, {width})")
    file_side = str(data["side"])
    if file_side not in ("right", "left"):
        raise HopeError(f"{path}: field 'side' is {file_side!r}, expected right or left")
    if side is not None and side != file_side:
        raise HopeError(f"{path}: field 'side' is {file_side!r}, the sequence's hand is {side!r}")
    frame = data.get("frame", np.arange(n))
    if frame.shape != (n,) or not np.array_equal(frame, np.arange(n)):
        raise HopeError(f"{path}: field 'frame' must be 0..N-1 (row t is frame t)")
    K = data.get("camera_K")
    if K is not None and K.shape != (3, 3):
        raise HopeError(f"{path}: field 'camera_K' has shape {K.shape}, expected (3, 3)")
    return Estimates(global_orient=data["global_orient"].astype(np.float64), hand_pose=data["hand_pose"].astype(np.float64),
                     betas=data["betas"].astype(np.float64), transl=data["transl"].astype(np.float64),
                     valid=data["valid"].copy(), side=file_side, frame_ids=np.arange(n, dtype=np.int64),
                     source="hope", path=str(path), camera_K=None if K is None else K.astype(np.float64))

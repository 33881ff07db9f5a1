"""The MOW hand: MANO right posed as MOW's code poses it and placed in the scene, and the same hand folded into
the MANO fields of a MANO-sized hand in the camera frame."""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from converters.mow.poses import MowEntry, place

_ROTATION_TOL = 1e-4


@functools.lru_cache(maxsize=2)
def _right_layer64(mano_dir: str):
    from hope_data.mano import ManoLayer, load_mano_arrays

    import torch

    arrays = load_mano_arrays(mano_dir, "right")
    return ManoLayer(arrays, dtype=torch.float64).eval(), arrays.hands_mean.copy()


def is_rotation(m: np.ndarray, tol: float = _ROTATION_TOL) -> bool:
    return bool(np.abs(m.T @ m - np.eye(3)).max() < tol and np.linalg.det(m) > 0)


@dataclass
class MowHand:
    vertices: np.ndarray  # (778, 3) MOW units, placed
    global_orient: np.ndarray  # (3,) folded (camera frame, the hand divided by hand_s)
    hand_pose: np.ndarray  # (45,) absolute, flat-hand-mean convention
    transl: np.ndarray  # (3,) folded, MANO metres
    foldable: bool  # hand_R is a proper rotation, so the folded MANO reproduces the hand


def mow_hand(entry: MowEntry, mano_dir: str) -> MowHand:
    import torch
    from scipy.spatial.transform import Rotation

    layer, hands_mean = _right_layer64(mano_dir)
    go = entry.hand_pose[:3]
    pose_abs = entry.hand_pose[3:] + hands_mean  # MOW's flat_hand_mean=False layer adds the mean
    as_t = lambda a: torch.as_tensor(np.asarray(a, np.float64)[None])  # noqa: E731
    with torch.no_grad():
        out = layer(as_t(go), as_t(pose_abs), as_t(np.zeros(10)), as_t(entry.trans))
    v = out.vertices[0].numpy()
    j0 = out.joints[0, 0].numpy() - entry.trans  # rest wrist joint: MANO rotates about it
    H = entry.hand_R
    foldable = is_rotation(H)
    if foldable:  # v @ H + hand_t == MANO(H^T R_go, pose, (j0 + trans) @ H + hand_t - j0)
        go_f = Rotation.from_matrix(H.T @ Rotation.from_rotvec(go).as_matrix()).as_rotvec()
        transl_f = (j0 + entry.trans) @ H + entry.hand_t - j0
    else:
        go_f, transl_f = np.zeros(3), np.zeros(3)
    return MowHand(place(v, H, entry.hand_t, entry.hand_s), go_f, pose_abs, transl_f, foldable)

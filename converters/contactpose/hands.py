"""ContactPose's MANO fits posed the way the release poses them (utilities/misc.py load_mano_meshes), and expressed
as the schema's MANO inputs in a stored image's camera frame (../shared/formats/contactpose.md section 5).

The release evaluates MANO with ``ncomps = len(pose) - 3`` PCA components, ``flat_hand_mean=False`` (the mean
pose added), the fit's betas and zero translation, in the model frame; ``hTm = inv(mTc)`` takes it to the hand
frame and ``oTh`` (identity for a static hand) to the object frame. A camera sees it through ``cTo``, and the
stored (rotated) image's camera frame is ``Rc`` times that. The schema wants a full 45-d absolute pose
(``flat_hand_mean=True``: mean + coefficients @ components) with the rigid ``T = Rc cTo oTh hTm`` folded into the
global orientation and translation about the rest wrist joint (hope_data.mano.transform_mano_to_frame).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from converters.contactpose.files import ManoFit
from converters.contactpose.release import LEFT_MODEL


@dataclass
class PosedFit:
    side: str
    global_orient: np.ndarray  # (3,) model frame (the fit's pose[:3])
    hand_pose: np.ndarray  # (45,) absolute axis-angle (flat-hand-mean convention)
    betas: np.ndarray  # (10,)
    hTm: np.ndarray  # (4, 4)
    model_vertices: np.ndarray  # (778, 3) MANO at zero translation, model frame, metres
    rest_wrist: np.ndarray  # (3,) the posing layer's rest wrist joint for these betas

    def object_vertices(self, oTh: np.ndarray | None = None) -> np.ndarray:
        """(778, 3) for one oTh (default identity: a static hand), or (F, 778, 3) for oTh (F, 4, 4)."""
        T = self.hTm if oTh is None else np.asarray(oTh, np.float64) @ self.hTm
        return np.einsum("...ij,vj->...vi", T[..., :3, :3], self.model_vertices) + T[..., None, :3, 3]

    def in_frame(self, frame_from_hand: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(global_orient (F, 3), transl (F, 3)) of the schema's MANO in the frames that the rigid transforms
        ``frame_from_hand`` (F, 4, 4) map the hand frame to (the fit's hTm is applied first)."""
        from hope_data.mano import transform_mano_to_frame

        T = np.asarray(frame_from_hand, np.float64) @ self.hTm
        n = len(T)
        go = np.broadcast_to(self.global_orient, (n, 3))
        return transform_mano_to_frame(go, np.zeros((n, 3)), T[:, :3, :3], T[:, :3, 3], self.rest_wrist)


@functools.lru_cache(maxsize=8)
def _mano_arrays(mano_dir: str, side: str):
    """The side's MANO arrays, read once per process and folder (as hope_data.mano.get_layer caches its layers):
    reading the pickle costs more than posing a grasp."""
    from hope_data.mano import load_mano_arrays

    return load_mano_arrays(mano_dir, side, LEFT_MODEL)


def pose_fit(fit: ManoFit, mano_dir: str) -> PosedFit:
    """Pose one fit with the side's MANO model as the release fitted it (LEFT_MODEL for the left hand)."""
    from hope_data.mano import get_layer, mano_vertices, pca_to_axis_angle, rest_wrist_joint

    arrays = _mano_arrays(str(Path(mano_dir).resolve()), fit.side)
    hand_pose = np.asarray(pca_to_axis_angle(fit.pose[None, 3:], arrays, flat_hand_mean=False), np.float64)[0]
    layer = get_layer(mano_dir, fit.side, left_model=LEFT_MODEL)
    verts = mano_vertices(layer, fit.pose[None, :3], hand_pose[None], fit.betas, np.zeros((1, 3)))[0]
    return PosedFit(fit.side, fit.pose[:3].copy(), hand_pose, fit.betas.copy(), fit.hTm, verts,
                    rest_wrist_joint(layer, fit.betas))


def rigid_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid 4x4 transforms (..., 4, 4); NaN stays NaN."""
    R = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = R
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", R, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out

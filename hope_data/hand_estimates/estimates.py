"""The `Estimates` every reader returns (one hand over one video, in the schema's convention) and the checks and
conversions the readers share."""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from hope_data.errors import HopeError


# the left MANO model every format's betas are fitted for (the hope npz follows the reconstructors)
LEFT_MODEL = "fixed"


@dataclass
class Estimates:
    global_orient: np.ndarray  # (N, 3) axis-angle, camera frame
    hand_pose: np.ndarray  # (N, 45) absolute axis-angle, flat-hand-mean convention
    betas: np.ndarray  # (N, 10)
    transl: np.ndarray  # (N, 3) metres, camera frame (MANO transl, added after LBS)
    valid: np.ndarray  # (N,) bool
    side: str  # "right" | "left"
    frame_ids: np.ndarray  # (N,) int64 video frame numbers
    source: str  # format name
    path: str
    # Intrinsics of the camera the translation refers to (an estimator's own virtual camera);
    # None when it is the video's real camera.
    camera_K: np.ndarray | None = None
    notes: list[str] = field(default_factory=list)
    left_model: str = LEFT_MODEL  # hope_data.mano.LEFT_MODELS entry the betas belong to (left hands)

    @property
    def num_frames(self) -> int:
        return int(self.valid.shape[0])

    def in_camera(self, K_target: np.ndarray, anchor_offset: np.ndarray | None = None) -> "Estimates":
        """Re-express the translation for the real camera `K_target`.

        Keeps the image position of the anchor (transl + anchor_offset, e.g. the rest wrist joint)
        and scales its depth by the focal ratio: the weak-perspective reading of an estimator whose
        focal length is a convention, not a calibration.
        """
        if self.camera_K is None:
            return self
        K_from = np.asarray(self.camera_K, dtype=np.float64)
        K_to = np.asarray(K_target, dtype=np.float64)
        offset = np.zeros_like(self.transl) if anchor_offset is None else \
            np.broadcast_to(anchor_offset, self.transl.shape)
        transl = retarget_translation(self.transl, K_from, K_to, offset)
        transl[~self.valid] = 0.0
        return replace(self, transl=transl, camera_K=None,
                       notes=[*self.notes, "translation re-expressed for the target camera's intrinsics"])


def retarget_translation(transl: np.ndarray, K_from: np.ndarray, K_to: np.ndarray,
                         anchor_offset: np.ndarray) -> np.ndarray:
    anchor = transl + anchor_offset
    z = anchor[:, 2]
    u = K_from[0, 0] * anchor[:, 0] / np.where(z == 0, 1, z) + K_from[0, 2]
    v = K_from[1, 1] * anchor[:, 1] / np.where(z == 0, 1, z) + K_from[1, 2]
    f_from = 0.5 * (K_from[0, 0] + K_from[1, 1])
    f_to = 0.5 * (K_to[0, 0] + K_to[1, 1])
    z_new = z * f_to / f_from
    out = np.stack([(u - K_to[0, 2]) * z_new / K_to[0, 0], (v - K_to[1, 2]) * z_new / K_to[1, 1], z_new], axis=1)
    return out - anchor_offset


def require_numeric(data: dict, path, keys) -> None:
    """Every listed field of a loaded npz is a numeric array with at least one axis (else a HopeError
    naming the field), so that the readers' casts and shape checks cannot fail on a string or 0-d array."""
    for key in keys:
        if key not in data:
            continue
        a = np.asarray(data[key])
        if a.dtype.kind not in "biuf":
            raise HopeError(f"{path}: field '{key}' holds {a.dtype} values, expected numbers")
        if a.ndim == 0:
            raise HopeError(f"{path}: field '{key}' is a single value, expected an array with a frame axis")


def flip_to_left(axis_angle: np.ndarray) -> np.ndarray:
    """Mirrored-right axis-angles (..., 3k) -> left-MANO convention: negate y and z of each."""
    a = np.array(axis_angle, dtype=np.float64, copy=True)
    shape = a.shape
    a = a.reshape(*shape[:-1], shape[-1] // 3, 3)  # explicit: an empty (0, 3k) array has no -1 to infer
    a[..., 1:] *= -1
    return a.reshape(shape)


def finish(est: Estimates, num_frames: int | None) -> Estimates:
    """Shared checks: length against the video, NaN frames flagged invalid and zeroed."""
    n = est.valid.shape[0]
    for name, width in (("global_orient", 3), ("hand_pose", 45), ("betas", 10), ("transl", 3)):
        arr = getattr(est, name)
        if arr.shape != (n, width):
            raise HopeError(f"{est.path}: field '{name}' has shape {arr.shape}, expected ({n}, {width})")
    if num_frames is not None and n != num_frames:
        raise HopeError(f"{est.path}: estimates cover {n} frames, the video has {num_frames}: "
                        "an estimates file for another video?")
    stacked = np.concatenate([est.global_orient, est.hand_pose, est.betas, est.transl], axis=1)
    bad = est.valid & ~np.isfinite(stacked).all(axis=1)
    valid = est.valid & ~bad
    if bad.any():
        frames = est.frame_ids[bad]
        shown = ", ".join(map(str, frames[:10])) + (" ..." if frames.size > 10 else "")
        est.notes.append(f"{est.path}: {int(bad.sum())} frame(s) with NaN/inf parameters flagged invalid: {shown}")
    arrays = {}
    for name in ("global_orient", "hand_pose", "betas", "transl"):
        a = np.asarray(getattr(est, name), dtype=np.float64).copy()
        a[~valid] = 0.0
        arrays[name] = a
    return replace(est, valid=valid, **arrays)

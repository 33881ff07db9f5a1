"""HaMeR / WiLoR output dictionaries, stacked over detections and saved as one npz per video.

Neither tool saves MANO parameters, so this is the project's wrapper format: one row per
detected hand (M rows), the model's own output keys plus the crop geometry it was run on:
  frame         (M,)        int   video frame of the detection
  is_right      (M,)        0/1   handedness (left crops are mirrored before inference)
  global_orient (M, 1, 3, 3)      root rotation matrix (mirrored-right convention for left hands)
  hand_pose     (M, 15, 3, 3)     finger rotation matrices, relative to the flat hand
  betas         (M, 10)
  pred_cam      (M, 3)            weak-perspective [s, tx, ty] of the crop, as the network emits it
  box_center    (M, 2)            box centre in the full image (pixels)
  box_size      (M,)              box side (pixels)
  img_size      (M, 2)            full image (W, H)
  cam_t         (M, 3)            optional: full-image translation as the demo computes it (checked)
  focal_length  (M,)              optional: full-image focal (default 5000 / 256 * max(W, H))
  score         (M,)              optional: detection confidence (picks one hand per frame and side)
Both tools share this form (same heads, same `cam_crop_to_full`), so one reader serves both.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from hope_data.hand_estimates.estimates import Estimates, flip_to_left, require_numeric
from hope_data.errors import HopeError
from hope_data.safe_pickle import load_plain_npz

CROP_FOCAL = 5000.0
CROP_SIZE = 256.0


def full_image_focal(img_size: np.ndarray) -> np.ndarray:
    return CROP_FOCAL / CROP_SIZE * img_size.max(axis=-1)


def cam_crop_to_full(pred_cam: np.ndarray, box_center: np.ndarray, box_size: np.ndarray, img_size: np.ndarray,
                     focal: np.ndarray) -> np.ndarray:
    """Crop weak-perspective camera -> full-image translation (principal point at the image centre)."""
    s, tx, ty = pred_cam[:, 0], pred_cam[:, 1], pred_cam[:, 2]
    bs = box_size * s
    w, h = img_size[:, 0], img_size[:, 1]
    return np.stack([tx + 2 * (box_center[:, 0] - w / 2) / bs, ty + 2 * (box_center[:, 1] - h / 2) / bs,
                     2 * focal / bs], axis=1)


def rotmats_to_axis_angle(mats: np.ndarray, path: Path, field: str) -> np.ndarray:
    flat = mats.reshape(-1, 3, 3).astype(np.float64)
    finite = np.isfinite(flat).all(axis=(1, 2))
    good = flat[finite]
    if good.size:
        ortho = np.abs(good @ good.transpose(0, 2, 1) - np.eye(3)).max(axis=(1, 2))
        det = np.linalg.det(good)
        if ortho.max() > 1e-3 or np.abs(det - 1).max() > 1e-3:
            raise HopeError(f"{path}: field '{field}' holds matrices that are not rotations "
                            f"(max |R R^T - I| {ortho.max():.2g}, det range {det.min():.3g}..{det.max():.3g})")
    out = np.full((flat.shape[0], 3), np.nan)
    if good.size:
        out[finite] = Rotation.from_matrix(good).as_rotvec()
    return out.reshape(*mats.shape[:-2], 3)


def load_hamer(path: Path, *, fmt: str, side: str | None, num_frames: int | None) -> Estimates:
    d, is_right, frames = _read_detections(path, fmt)
    m = d["frame"].shape[0]
    if side is None:
        sides = set(np.where(is_right == 1, "right", "left"))
        if len(sides) != 1:
            raise HopeError(f"{path}: holds {'both hands' if sides else 'no hand'}; say which side to read")
        side = sides.pop()
    n = num_frames if num_frames is not None else (int(frames.max()) + 1 if m else 0)
    if m and frames.max() >= n:
        raise HopeError(f"{path}: field 'frame' reaches frame {int(frames.max())}, the video has {n} frames: "
                        "an estimates file for another video?")
    notes = []
    cam_t, focal, img_size = _full_image_translation(path, d, is_right, notes)
    keep = _one_detection_per_frame(path, d, is_right, frames, side, notes)
    go = rotmats_to_axis_angle(d["global_orient"][keep], path, "global_orient").reshape(-1, 3)
    hp = rotmats_to_axis_angle(d["hand_pose"][keep], path, "hand_pose").reshape(-1, 45)
    if side == "left":
        go, hp = flip_to_left(go), flip_to_left(hp)
    out = {k: np.zeros((n, w)) for k, w in (("global_orient", 3), ("hand_pose", 45), ("betas", 10), ("transl", 3))}
    valid = np.zeros(n, bool)
    f = frames[keep]
    out["global_orient"][f], out["hand_pose"][f] = go, hp
    out["betas"][f], out["transl"][f] = d["betas"][keep], cam_t[keep]
    valid[f] = True
    Ks = np.zeros((keep.size, 3, 3))
    if keep.size:
        Ks[:, 0, 0] = Ks[:, 1, 1] = focal[keep]
        Ks[:, 0, 2], Ks[:, 1, 2] = img_size[keep, 0] / 2, img_size[keep, 1] / 2
        Ks[:, 2, 2] = 1
        if np.abs(Ks - Ks[0]).max() > 1e-6:
            raise HopeError(f"{path}: field 'img_size'/'focal_length' changes within one video")
    return Estimates(valid=valid, side=side, frame_ids=np.arange(n, dtype=np.int64), source=fmt, path=str(path),
                     camera_K=Ks[0] if keep.size else None, notes=notes, **out)


def _read_detections(path: Path, fmt: str) -> tuple[dict, np.ndarray, np.ndarray]:
    """(the npz's fields, is_right (M,) as 0/1 floats, frame (M,) int64), every field's presence, type and shape
    checked."""
    d = load_plain_npz(path, label=str(path))
    required = ("frame", "is_right", "global_orient", "hand_pose", "betas", "pred_cam", "box_center", "box_size",
                "img_size")
    for key in required:
        if key not in d:
            raise HopeError(f"{path}: field '{key}' missing ({fmt} output dictionary, see hope_data/hand_estimates/hamer.py)")
    require_numeric(d, path, (*required, "score", "focal_length", "cam_t"))
    m = d["frame"].shape[0]
    shapes = {"is_right": (m,), "hand_pose": (m, 15, 3, 3), "betas": (m, 10), "pred_cam": (m, 3),
              "box_center": (m, 2), "box_size": (m,), "img_size": (m, 2)}
    if d["global_orient"].shape == (m, 3, 3):
        d["global_orient"] = d["global_orient"][:, None]
    shapes["global_orient"] = (m, 1, 3, 3)
    for key, shape in shapes.items():
        if d[key].shape != shape:
            raise HopeError(f"{path}: field '{key}' has shape {d[key].shape}, expected {shape}")
    is_right = d["is_right"].astype(np.float64)
    if not np.isin(is_right, (0, 1)).all():
        raise HopeError(f"{path}: field 'is_right' must be 0 or 1")
    frames = d["frame"].astype(np.int64)
    if frames.size and frames.min() < 0:
        raise HopeError(f"{path}: field 'frame' has negative frame numbers")
    return d, is_right, frames


def _full_image_translation(path: Path, d: dict, is_right: np.ndarray,
                            notes: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(cam_t (M, 3), focal (M,), img_size (M, 2)): each detection's translation in the full image, checked against
    a saved cam_t where there is one."""
    m = d["frame"].shape[0]
    img_size = d["img_size"].astype(np.float64)
    focal = d["focal_length"].astype(np.float64) if "focal_length" in d else full_image_focal(img_size)
    if focal.shape != (m,):
        raise HopeError(f"{path}: field 'focal_length' has shape {focal.shape}, expected ({m},)")
    if (d["pred_cam"][:, 0] <= 0).any():
        raise HopeError(f"{path}: field 'pred_cam' has a non-positive scale s")
    # The network works on mirrored left crops: un-mirror its tx before going to the full image.
    sign = np.where(is_right == 1, 1.0, -1.0)
    raw_cam = d["pred_cam"].astype(np.float64)
    cam_t = cam_crop_to_full(raw_cam * np.stack([np.ones(m), sign, np.ones(m)], 1), d["box_center"].astype(np.float64),
                             d["box_size"].astype(np.float64), img_size, focal)
    if "cam_t" in d and m:
        given = d["cam_t"].astype(np.float64)
        tol = 1e-4 * np.maximum(1, np.abs(given))
        if not np.all(np.abs(given - cam_t) <= tol):
            # The demo flips pred_cam[:, 1] in place; a wrapper that saved it afterwards stored the flipped value.
            already = cam_crop_to_full(raw_cam, d["box_center"].astype(np.float64), d["box_size"].astype(np.float64),
                                       img_size, focal)
            if np.all(np.abs(given - already) <= tol):
                cam_t = already
                notes.append(f"{path}: pred_cam[:, 1] of left hands was saved already un-mirrored (matches cam_t)")
            else:
                worst = int(np.argmax(np.abs(given - cam_t).max(axis=1)))
                raise HopeError(f"{path}: field 'cam_t' row {worst} disagrees with pred_cam/box_center/box_size/"
                                f"img_size under cam_crop_to_full (focal {focal[worst]:.1f})")
    return cam_t, focal, img_size


def _one_detection_per_frame(path: Path, d: dict, is_right: np.ndarray, frames: np.ndarray, side: str,
                             notes: list[str]) -> np.ndarray:
    """Rows of the side's detections, one per frame: the most confident (or the largest box), in frame order."""
    want = 1.0 if side == "right" else 0.0
    rows = np.flatnonzero(is_right == want)
    score = d["score"].astype(np.float64) if "score" in d else d["box_size"].astype(np.float64)
    order = rows[np.lexsort((-score[rows], frames[rows]))]
    keep = order[np.r_[True, np.diff(frames[order]) != 0]] if order.size else order
    if keep.size < rows.size:
        notes.append(f"{path}: {rows.size - keep.size} extra {side} detection(s) in shared frames dropped")
    return keep

"""PressureVisionDB: Sensel pad pressure lifted onto MANO vertices posed from a hand reconstructor.

Reads `data/<split>/<participant>/<sequence>/` (metadata.json, camera_<c>/<t:05d>.jpg,
force/<t:05d>.pkl) and one estimates file per camera video, laid out as
`ESTIMATES/<participant>/<sequence>/camera_<c>.npz` (hope, hamer, wilor) or
`ESTIMATES/<participant>/<sequence>/camera_<c>/` (a HaWoR video folder). One track per
(sequence, camera). The hand is the side the sequence folder's name gives, else the side its path
gives (`sequence_side`, PV's rule); left hands are posed with the estimates' left MANO model
(`LEFT_MODEL`, "fixed").

Views (`--views`): `fused` (default, the paper's multi-view refinement) moves every camera's
estimate of a frame into the pad's world frame with the calibrated extrinsics and fuses them
(`fuse_views`: medoid mesh, outlier views rejected, rotations and shape averaged); the pad map is
lifted once onto the fused hand and every camera's track gets the same labels and the fused hand
expressed in its own camera frame. `per-camera` lifts each camera from its own estimate.

Lifting (`--lift`): `sample` (default) gives each palmar vertex over the pad the bilinear kPa
sample at its orthogonal foot on the pad (PV's image-space route, exact for points on the plane);
`fit` gives the per-vertex kPa whose splat onto the pad (`pad_splat_weights`, the kernel hope-eval
projects predictions with) reproduces the measured map best in least squares. Contact is
pressure > 1 kPa.

Beside the labels the store keeps, per frame, the measured pad map (`pad/pressure_kpa`, kPa as PV
converts it, not clipped: what hope-eval scores against), the cameras' disagreement before fusion
(`fusion/disagreement_mm`) and the number of views in the frame's hand (`fusion/views`); the
manifest's `pvdb` entry summarises fusion and the pad round-trip ceiling (the score a perfect
vertex predictor gets against the measured maps through these hands).
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import typer

from hope_data.hand_estimates import LEFT_MODEL as ESTIMATES_LEFT_MODEL
from converters.options import (Format, Limit, ManoDir, Overwrite, Part, Resume, Split, Strict, Workers, exit_with,
                                  run_cli)
from converters.conversion import Converter
from hope_data.bounded import read_bytes
from hope_data.errors import HopeError
from hope_data.pad import (PAD_ARRAY, PAD_COLS, PAD_PLANE_Y, PAD_ROWS, PadCamera, mano_for, pad_splat_weights, splat,
                           world_pad_coords)
from hope_data.store import Track

# PVDB ships no hand pose: its MANO is a reconstructor's estimate set, whose betas belong to the
# reconstructors' left model (hope_data.hand_estimates.LEFT_MODEL, "fixed"); every posing here uses it.
LEFT_MODEL = ESTIMATES_LEFT_MODEL
COUNTS_PER_NEWTON = 1736.0
SENSEL_PITCH_M = 0.00125
IMAGE_SIZE = (1920, 1080)  # PV's reader assumes it instead of reading it
MAX_METADATA_BYTES = 1 << 20  # a sequence's metadata.json is a few KB
KPA_TO_COUNTS = COUNTS_PER_NEWTON * SENSEL_PITCH_M ** 2 * 1000.0  # 2.7125 counts per kPa (PV's conversion)
MAX_PLAUSIBLE_KPA = 10_000.0  # 10 MPa on one sensel: far above a hand on the pad, far below garbage
MAX_JPEG_BYTES = 64 << 20  # a 1920x1080 JPEG is well under 2 MB
CONTACT_KPA = 1.0
EXCLUDE_ACTIONS = ("type_sentence", "calibration", "type_ipad")
SPLIT_OF_FOLDER = {"train_fold_1": "train", "train_fold_2": "train", "train_fold_3": "train",
                   "train_fold_4": "train", "val_fold_5": "val", "test": "test"}
FOLD_PARTICIPANTS = {
    "test": "9010_cray_crane 9011_pug_rahl 9014_jean_anthony 9019_eden_lawrence 9025_patricia_petty 9036_dellie_roy",
    "train_fold_1": "9002_gwydion_black 9009_murlynd_rune 9017_charles_gibson 9023_alec_ben 9029_cassie_fitzgerald "
                    "9034_evard_dresden",
    "train_fold_2": "9003_julian_case 9012_archie_mccullough 9018_winifer_dee 9024_leanardo_mcdaniel "
                    "9030_haley_rosmerta 9035_griselda_hollow",
    "train_fold_3": "9006_jane_fox 9013_john_archer 9020_nystul_baxter 9026_beth_kane 9031_rhys_gibbs 9037_jasmine_meyers",
    "train_fold_4": "9007_mustrum_buchanan 9015_kovertol_potter 9021_owen_osullivan 9027_mason_beck 9032_emily_wallace "
                    "9038_lottie_shaw",
    "val_fold_5": "9008_beryl_cabric 9016_frankie_brady 9022_herbert_stokes 9028_bailey_larson 9033_rowan_burch "
                  "9039_tiana_gordon",
}
FOLD_OF_PARTICIPANT = {p: fold for fold, names in FOLD_PARTICIPANTS.items() for p in names.split()}
# PV's sequence_to_handedness special cases: (left, right) hands present.
SPECIAL_SIDES = {"type_sentence_5x_left": (True, True), "type_sentence_5x_right": (True, True),
                 "type_sentence_5x_both": (True, True), "type_sentence_5x_both(2)": (True, True),
                 "type_ipad_5x_both": (True, False), "type_ipad_5x_both(2)": (False, True)}
LICENCE = {"name": "PressureVisionDB terms (see the PressureVision repository)",
           "url": "https://github.com/facebookresearch/PressureVision", "redistribution": "unknown",
           "note": "Pseudonymised participants; check the dataset's terms before sharing derived stores."}

VIEW_MODES = ("fused", "per-camera")
LIFT_MODES = ("sample", "fit")
JPEG_CHECKS = ("decode", "header")
DEFAULT_OUTLIER_MM = 30.0
# An estimate frame beyond these is not a hand at the pad (PVDB cameras are ~0.6 m away): it is
# masked like a missing one. Generous on purpose: they catch garbage, not inaccuracy.
MAX_WRIST_DISTANCE_M = 5.0
MIN_WRIST_DEPTH_M = 0.05
MAX_ABS_BETA = 10.0
MAX_ROTVEC_RAD = 4 * np.pi
DISAGREEMENT_ARRAY = "fusion/disagreement_mm"
VIEWS_ARRAY = "fusion/views"


def counts_to_kpa(counts: np.ndarray) -> np.ndarray:
    """Raw Sensel counts -> kPa, as PV converts them (counts per newton, 1.25 mm sensels)."""
    return np.asarray(counts, dtype=np.float64) / COUNTS_PER_NEWTON / SENSEL_PITCH_M ** 2 / 1000.0


def sequence_side(relative: str, where: str | Path | None = None) -> str:
    """The one hand of a PVDB sequence, from its path relative to the data root
    (`<split>/<participant>/<sequence>`; a bare sequence name works too).

    Searched as PV's `sequence_to_handedness` searches (substrings, case as written): the sequence
    folder's name first (PV's special cases, then 'left' / 'right'), then, when the name has
    neither, the whole relative path (the side may sit in a parent folder's name). Unlike PV, which
    takes 'left' whenever both appear, a name (or, for a name without a side, a path) holding both
    is refused, and so is a two-hand special case. HopeError naming `where` (default: the path).
    """
    parts = [p for p in str(relative).replace("\\", "/").split("/") if p]
    name, path = (parts[-1] if parts else ""), "/".join(parts)
    label = where if where is not None else path
    if name in SPECIAL_SIDES:
        left, right = SPECIAL_SIDES[name]
        if left and right:
            raise HopeError(f"{label}: sequence folder name {name!r} is a two-hand sequence in PV's special cases; "
                            "tracks hold one hand; skipped")
        return "left" if left else "right"
    for scope, text in (("sequence folder name", name), ("path", path)):
        found = [side for side in ("left", "right") if side in text]
        if len(found) == 2:
            raise HopeError(f"{label}: {scope} {text!r} holds both 'left' and 'right'; the hand side is ambiguous; "
                            "skipped")
        if found:
            return found[0]
    raise HopeError(f"{label}: no hand side in the sequence folder name {name!r} nor in its path {path!r} (PV names "
                    "contain 'left' or 'right'); skipped")


# -- PVDB's camera calibration
def camera_from_calibration(entry: dict, where: str) -> PadCamera:
    """One metadata.json camera_calibrations entry (ModelViewMatrix in mm, fx, fy, cx, cy) -> a PadCamera."""
    for key in ("ModelViewMatrix", "fx", "fy", "cx", "cy"):
        if key not in entry:
            raise HopeError(f"{where}: field '{key}' missing")
    try:
        mv = np.asarray(entry["ModelViewMatrix"], dtype=np.float64)
        fx, fy, cx, cy = (float(entry[k]) for k in ("fx", "fy", "cx", "cy"))
    except (TypeError, ValueError):
        raise HopeError(f"{where}: field 'ModelViewMatrix'/'fx..cy' is not numeric") from None
    if mv.shape not in ((4, 4), (3, 4)):
        raise HopeError(f"{where}: field 'ModelViewMatrix' has shape {mv.shape}, expected (4, 4)")
    if not (np.isfinite(mv).all() and np.isfinite([fx, fy, cx, cy]).all()):
        raise HopeError(f"{where}: field 'ModelViewMatrix'/'fx..cy' holds NaN or infinite values")
    if not (fx > 0 and fy > 0):
        raise HopeError(f"{where}: field 'fx'/'fy' is {fx:g}/{fy:g}, expected positive focal lengths in pixels")
    R = mv[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0:
        raise HopeError(f"{where}: field 'ModelViewMatrix' rotation is not orthonormal with det +1")
    t = mv[:3, 3] / 1000.0  # millimetres on disk
    distance = np.linalg.norm(t)
    if not 0.05 < distance < 20.0:
        raise HopeError(f"{where}: field 'ModelViewMatrix' translation puts the camera {distance:.4g} m from the "
                        "world origin; PVDB stores millimetres (is it in metres?)")
    cam = PadCamera.from_extrinsics(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]]), R, t)
    height = abs((-R.T @ t)[1] - PAD_PLANE_Y)
    if height < 0.02:
        raise HopeError(f"{where}: field 'ModelViewMatrix' puts the camera {height * 1000:.1f} mm from the pad "
                        "plane Y = -1 mm; extrinsics are not world-to-camera?")
    return cam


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


# -- raw-value checks: PVDB's own bounds (a hand at the pad); JPEGs through hope_data.checks --------
def read_force(path: Path) -> np.ndarray:
    """One force/<t>.pkl: a pickled plain numpy array of raw counts, (105, 185)."""
    from hope_data.safe_pickle import NUMPY_ARRAY_ONLY, restricted_load

    if not path.exists():
        raise HopeError(f"{path}: force file missing")
    arr = restricted_load(path, NUMPY_ARRAY_ONLY, label=str(path))
    if not isinstance(arr, np.ndarray):
        raise HopeError(f"{path}: pickle holds a {type(arr).__name__}, expected a numpy array")
    if arr.shape != (PAD_ROWS, PAD_COLS):
        raise HopeError(f"{path}: force array has shape {arr.shape}, expected ({PAD_ROWS}, {PAD_COLS}) "
                        "(rows x columns of the Sensel Morph)")
    if not np.issubdtype(arr.dtype, np.number) or not np.isfinite(arr).all():
        raise HopeError(f"{path}: force array is not finite numbers (dtype {arr.dtype})")
    peak = float(np.abs(arr).max()) if arr.size else 0.0
    if peak > MAX_PLAUSIBLE_KPA * KPA_TO_COUNTS:
        r, c = np.unravel_index(int(np.abs(arr).argmax()), arr.shape)
        raise HopeError(f"{path}: force array holds {float(arr[r, c]):.4g} counts at row {r}, column {c} "
                        f"({float(arr[r, c]) / KPA_TO_COUNTS:.4g} kPa), beyond any hand's {MAX_PLAUSIBLE_KPA:g} kPa: "
                        "not raw Sensel counts")
    return arr


def jpeg_problem(data: bytes, decode: bool = True) -> str | None:
    """Why a PVDB frame's JPEG cannot be used, or None: `hope_data.checks.check_jpeg` (markers, then
    with `decode` a 1/8-scale decode), which must give PVDB's calibrated 1920x1080."""
    from hope_data.checks import check_jpeg

    return check_jpeg(data, decode=decode, expect_size=IMAGE_SIZE)


def implausible_frames(est, arrays) -> np.ndarray:
    """Valid estimate frames whose values no hand at the pad has (see the MAX_/MIN_ constants)."""
    from hope_data.mano import rest_wrist_joint

    wrist = est.transl + rest_wrist_joint(arrays, est.betas)
    rot = np.concatenate([est.global_orient, est.hand_pose], axis=1).reshape(len(wrist), -1, 3)
    bad = ((np.linalg.norm(wrist, axis=1) > MAX_WRIST_DISTANCE_M) | (wrist[:, 2] < MIN_WRIST_DEPTH_M)
           | (np.abs(est.betas) > MAX_ABS_BETA).any(axis=1) | (np.linalg.norm(rot, axis=2) > MAX_ROTVEC_RAD).any(axis=1))
    return bad & est.valid


def read_metadata(seq_dir: Path) -> dict:
    path = seq_dir / "metadata.json"
    if not path.exists():
        raise HopeError(f"{path}: metadata.json missing")
    from hope_data.bounded import read_json

    meta = read_json(path, max_bytes=MAX_METADATA_BYTES, what="metadata.json")[0]  # a FIFO or a 1 GB file is refused
    if not isinstance(meta, dict):
        raise HopeError(f"{path}: holds {type(meta).__name__}, expected an object")
    for key in ("num_frames", "camera_calibrations"):
        if key not in meta:
            raise HopeError(f"{path}: field '{key}' missing")
    n = meta["num_frames"]
    if not isinstance(n, int) or n < 1:
        raise HopeError(f"{path}: field 'num_frames' is {n!r}, expected a positive integer")
    if "timesteps" in meta and len(meta["timesteps"]) != n:
        raise HopeError(f"{path}: field 'timesteps' has {len(meta['timesteps'])} entries for num_frames {n}")
    calib = meta["camera_calibrations"]
    ncam = meta.get("num_cameras", len(calib))
    if not isinstance(calib, dict) or sorted(calib) != sorted(str(c) for c in range(ncam)):
        raise HopeError(f"{path}: field 'camera_calibrations' keys {sorted(calib)} do not match num_cameras {ncam}")
    return meta


def image_size(path: Path) -> tuple[int, int]:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise HopeError(f"{path}: not a readable JPEG")
    return img.shape[1], img.shape[0]


def pose_mano(layer, global_orient, hand_pose, betas, transl, valid, batch: int = 512) -> np.ndarray:
    """MANO vertices (N, 778, 3) of the valid frames (zeros elsewhere), in the parameters' frame."""
    import torch

    valid = np.asarray(valid, bool)
    out = np.zeros((len(valid), 778, 3), np.float32)
    idx = np.flatnonzero(valid)
    with torch.no_grad():
        for s in range(0, idx.size, batch):
            i = idx[s:s + batch]
            res = layer(*(torch.as_tensor(np.asarray(a)[i], dtype=torch.float32)
                          for a in (global_orient, hand_pose, betas, transl)))
            out[i] = res.vertices.numpy()
    return out


def pose_vertices(layer, est, batch: int = 512) -> np.ndarray:
    """MANO vertices (N, 778, 3) in the camera frame for the valid frames of `est` (zeros elsewhere)."""
    return pose_mano(layer, est.global_orient, est.hand_pose, est.betas, est.transl, est.valid, batch)


def estimates_path(root: Path, participant: str, sequence: str, camera: str, fmt: str) -> Path:
    base = root / participant / sequence / f"camera_{camera}"
    return base if fmt == "hawor" else base.with_suffix(".npz")


def check_estimates_layout(root: Path, fmt: str, probe: int = 2000) -> None:
    """Before any work: the --estimates folder holds files in FMT's layout (camera_<c>.npz, or camera_<c>/
    for HaWoR); a folder of the other layout names what it found and the format that reads it."""
    folders, files, other, seen = 0, 0, [], 0
    for path in sorted(root.glob("*/*/camera_*")):
        seen += 1
        if path.is_dir():
            folders += 1
        elif path.suffix == ".npz":
            files += 1
        else:
            other.append(path.name)
        if seen >= probe:
            break
    want, have = (folders, files) if fmt == "hawor" else (files, folders)
    if want or not seen:
        return  # the layout is right (a sequence without its file fails alone, and says so), or nothing to judge
    layout = "<participant>/<sequence>/camera_<c>/ (HaWoR)" if fmt == "hawor" else "<participant>/<sequence>/camera_<c>.npz"
    found = (f"{have} camera_<c>/ folder(s) (HaWoR's layout: --estimates-format hawor)" if fmt != "hawor" and have else
             f"{have} camera_<c>.npz file(s) (--estimates-format hope, hamer or wilor)" if have else
             f"only {', '.join(sorted(set(other))[:5])}")
    raise HopeError(f"{root}: --estimates-format {fmt} reads {layout}, and the folder holds none; it holds {found}")


# -- multi-view fusion ---------------------------------------------------------------------------
def mesh_distance_mm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mean per-vertex distance between two (..., 778, 3) meshes, in millimetres: (...,)."""
    return np.linalg.norm(np.asarray(a) - np.asarray(b), axis=-1).mean(-1) * 1000.0


def view_disagreement_mm(verts: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Per frame, the mean over pairs of views of `mesh_distance_mm` (C, n, 778, 3), (C, n) -> (n,);
    NaN where fewer than two views have a hand."""
    C, n = valid.shape
    total, pairs = np.zeros(n), np.zeros(n)
    for a in range(C):
        for b in range(a + 1, C):
            both = valid[a] & valid[b]
            total[both] += mesh_distance_mm(verts[a][both], verts[b][both])
            pairs += both
    out = np.full(n, np.nan, np.float32)
    out[pairs > 0] = total[pairs > 0] / pairs[pairs > 0]
    return out


@dataclass
class FusedHand:
    """One hand per frame in the pad's world frame, fused from the cameras' estimates."""

    global_orient: np.ndarray  # (n, 3) world frame
    hand_pose: np.ndarray  # (n, 45)
    betas: np.ndarray  # (n, 10)
    transl: np.ndarray  # (n, 3) world frame
    valid: np.ndarray  # (n,) bool
    views: np.ndarray  # (n,) int8: views averaged into the hand
    rejected: np.ndarray  # (n,) int8: views with a hand left out as outliers
    disagree: np.ndarray  # (n,) bool: two or more views, but no two within the outlier distance


def _quat_mean(rotvecs: np.ndarray, weights: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Weighted mean rotation of (C, n, J, 3) rotation vectors over C: sign-aligned unit quaternions
    summed and normalised (the chordal mean of close rotations; exact when the views agree)."""
    from scipy.spatial.transform import Rotation

    shape = rotvecs.shape
    q = Rotation.from_rotvec(rotvecs.reshape(-1, 3)).as_quat().reshape(*shape[:-1], 4)
    ref = Rotation.from_rotvec(reference.reshape(-1, 3)).as_quat().reshape(*shape[1:-1], 4)
    sign = np.where((q * ref[None]).sum(-1, keepdims=True) < 0, -1.0, 1.0)
    total = (q * sign * weights[:, :, None, None]).sum(0)
    norm = np.linalg.norm(total, axis=-1, keepdims=True)
    total = np.where(norm > 0, total / np.where(norm > 0, norm, 1), [0, 0, 0, 1.0])
    return Rotation.from_quat(total.reshape(-1, 4)).as_rotvec().reshape(*shape[1:])


def fuse_views(global_orient, hand_pose, betas, transl, valid, verts, rest_wrist, outlier_mm: float) -> FusedHand:
    """Fuse C views' world-frame MANO estimates of n frames: (C, n, ...) arrays, verts (C, n, 778, 3).

    Rule, per frame: the medoid view is the one with the least summed mean per-vertex distance to
    the other views; views within `outlier_mm` of it are inliers (the medoid included). One view
    alone is used as is; two or more views need two inliers, else the frame has no hand (`disagree`).
    The fused hand averages the inliers: rotations (global and each finger joint) by the normalised
    sign-aligned quaternion mean, betas arithmetically, and the wrist position (rest wrist joint +
    transl, the centre of MANO's rotation) arithmetically, from which transl follows.
    `rest_wrist(betas (..., 10)) -> (..., 3)`.
    """
    valid = np.asarray(valid, bool)
    C, n = valid.shape
    D = np.zeros((n, C, C))
    for a in range(C):
        for b in range(a + 1, C):
            D[:, a, b] = D[:, b, a] = mesh_distance_mm(verts[a], verts[b])
    both = valid.T[:, :, None] & valid.T[:, None, :]
    score = np.where(valid.T, np.where(both, D, 0).sum(2), np.inf)
    medoid = score.argmin(1)
    d_medoid = D[np.arange(n), medoid]  # (n, C)
    inlier = valid.T & (d_medoid <= outlier_mm)
    count_valid = valid.sum(0)
    fused = (count_valid == 1) | (inlier.sum(1) >= 2)
    weights = (inlier & fused[:, None]).T.astype(np.float64)  # (C, n)
    wsum = np.maximum(weights.sum(0), 1.0)
    mean = lambda a: (np.asarray(a) * weights[..., None]).sum(0) / wsum[:, None]  # noqa: E731
    rot = np.concatenate([global_orient, hand_pose], axis=2).reshape(C, n, 16, 3)
    rot_ref = rot[medoid, np.arange(n)]
    rot_mean = _quat_mean(rot, weights, rot_ref).reshape(n, 48)
    betas_f = mean(betas)
    wrist = mean(np.asarray(transl) + rest_wrist(np.asarray(betas)))
    transl_f = wrist - rest_wrist(betas_f)
    zero = ~fused
    out = [rot_mean[:, :3], rot_mean[:, 3:], betas_f, transl_f]
    for a in out:
        a[zero] = 0.0
    return FusedHand(*out, valid=fused, views=np.where(fused, inlier.sum(1), 0).astype(np.int8),
                     rejected=np.where(fused, count_valid - inlier.sum(1), count_valid).astype(np.int8),
                     disagree=~fused & (count_valid >= 2))


@dataclass
class TrackHand:
    """What one camera's track gets: a world-frame hand per frame and the labels lifted onto it."""

    global_orient: np.ndarray  # (n, 3) world frame
    hand_pose: np.ndarray  # (n, 45)
    betas: np.ndarray  # (n, 10)
    transl: np.ndarray  # (n, 3) world frame
    valid: np.ndarray  # (n,) bool
    views: np.ndarray  # (n,) int8: estimates behind the hand
    pressure: np.ndarray  # (n, 778) kPa
    pressure_valid: np.ndarray  # (n, 778) bool
    roundtrip_terms: np.ndarray  # (n, 4) pad_map_terms of the labels' splat against the measured map
    zero_terms: np.ndarray  # (n, 4) the same for an empty prediction (a frame without a hand)


class PVDBConverter(Converter):
    name = "pvdb"

    def __init__(self, raw, arguments: dict | None = None):
        super().__init__(raw, arguments)
        a = self.arguments
        if not a.get("estimates"):
            raise HopeError("--estimates: required (a folder of per-camera estimates, see `hope-convert pvdb --help`)")
        from hope_data.hand_estimates import FORMATS
        from hope_data.mano import resolve_mano_dir

        self.fmt = a.get("estimates_format", "hope")
        if self.fmt not in FORMATS:
            raise HopeError(f"--estimates-format: expected one of {', '.join(FORMATS)}, got {self.fmt!r}")
        self.estimates = Path(a["estimates"])
        if not self.estimates.is_dir():
            raise HopeError(f"{self.estimates}: --estimates folder not found")
        check_estimates_layout(self.estimates, self.fmt)
        self.mano_dir = str(resolve_mano_dir(a.get("mano_dir")))
        self.max_height_m = None if a.get("max_height_mm") is None else float(a["max_height_mm"]) / 1000.0
        fps = 15.0 if a.get("fps") is None else a["fps"]
        if not isinstance(fps, (int, float)) or not (math.isfinite(fps) and fps > 0):
            raise HopeError(f"--fps: expected a positive, finite frame rate, got {fps!r}")
        self.fps = float(fps)
        self.split = a.get("split")
        self.views = a.get("views") or "fused"
        self.lift = a.get("lift") or "sample"
        self.outlier_mm = float(a.get("fusion_outlier_mm") or DEFAULT_OUTLIER_MM)
        self.jpeg_check = a.get("jpeg_check") or "decode"
        for option, value, allowed in (("--views", self.views, VIEW_MODES), ("--lift", self.lift, LIFT_MODES),
                                       ("--jpeg-check", self.jpeg_check, JPEG_CHECKS)):
            if value not in allowed:
                raise HopeError(f"{option}: expected one of {', '.join(allowed)}, got {value!r}")
        if not self.outlier_mm > 0:
            raise HopeError(f"--fusion-outlier-mm: expected a positive distance, got {self.outlier_mm}")
        self.spool_dir: str | None = None  # set by `convert` and the CLI (see the spool section below)
        self.data = self.raw / "data" if (self.raw / "data").is_dir() else self.raw
        self._units, self.excluded = self._scan()

    def _scan(self) -> tuple[list[str], list[str]]:
        units, excluded = [], []
        for fold in sorted(SPLIT_OF_FOLDER):
            if self.split and self.split not in (fold, SPLIT_OF_FOLDER[fold]):
                continue
            for seq in sorted(self.data.glob(f"{fold}/*/*")):
                if not seq.is_dir():
                    continue
                unit = f"{fold}/{seq.parent.name}/{seq.name}"
                if any(x in unit for x in EXCLUDE_ACTIONS):
                    excluded.append(unit)  # PV's EXCLUDE_ACTIONS: never trained or evaluated on
                else:
                    units.append(unit)
        return units, excluded

    def units(self) -> list[str]:
        return list(self._units)

    def _mano(self, side: str):
        """(layer, palmar vertex ids, faces, arrays) of `side` (hope_data.pad.mano_for: the pad-facing palmar
        vertices hope-eval projects with), refused unless posed with LEFT_MODEL."""
        layer, palmar, faces, arrays = mano_for(self.mano_dir, side)
        if side == "left" and arrays.left_model != LEFT_MODEL:
            raise HopeError(f"{arrays.path}: loaded as the {arrays.left_model!r} left MANO model; PVDB's estimates "
                            f"are for {LEFT_MODEL!r}")
        return layer, palmar, faces, arrays

    def store_attrs(self) -> dict:
        from hope_data.mano import palm_side

        arrays = {s: self._mano(s)[3] for s in ("right", "left")}
        files = {f"MANO_{s.upper()}.pkl": a.sha256 for s, a in arrays.items()}
        lift = {"sample": "bilinear kPa at each palmar vertex's orthogonal foot on the pad (PV's route)",
                "fit": "least-squares per-vertex kPa whose splat onto the pad reproduces the measured map "
                       "(negatives clipped to 0)"}[self.lift]
        return {"source_release": "PressureVisionDB (facebookresearch/PressureVision)", "pressure_unit": "kPa",
                "contact_rule": {"kind": "force", "threshold": CONTACT_KPA, "unit": "kPa"}, "mano_origin": self.fmt,
                "image_mode": "full", "licence": LICENCE, "mano_files": files,
                "mano_left_model": LEFT_MODEL,
                # pressure is lifted onto these palm-side vertices (those over the pad)
                "palm_side": {s: palm_side(a).record() for s, a in arrays.items()},
                "pad_lift": {"mode": self.lift, "method": lift},
                "views": {"mode": self.views, "outlier_mm": self.outlier_mm,
                          "method": "medoid view, views within outlier_mm of it averaged (quaternion mean of "
                                    "rotations, mean betas and wrist); two or more views need two inliers"
                          if self.views == "fused" else "each camera lifted from its own estimate"},
                "pad_maps": {"array": PAD_ARRAY, "unit": "kPa", "dims": ["frame", "pad_row", "pad_col"],
                             "note": "measured Sensel map of every frame, kPa as PV converts counts, not clipped; "
                                     "row r / col c sit at PV-world X = 0.149 - 0.135 r / 105, Z = 0.016 + 0.235 c / 185"},
                "raw_value_checks": {"estimates": {"max_wrist_distance_m": MAX_WRIST_DISTANCE_M,
                                                   "min_wrist_depth_m": MIN_WRIST_DEPTH_M, "max_abs_beta": MAX_ABS_BETA,
                                                   "max_rotvec_rad": MAX_ROTVEC_RAD},
                                     "jpeg": self.jpeg_check},
                "assumptions": [
                    "kPa = counts / 1736 / 0.00125^2 / 1000 (PV's conversion); negative counts clipped to 0 for labels",
                    "pad rectangle and sensel coordinates from PV's homography corners (index = coordinate)",
                    "pressure labels only on palmar vertices over the pad (palm_side); lens distortion ignored as PV does",
                    f"MANO from a reconstructor: left hands posed with the {LEFT_MODEL!r} left model its betas "
                    "belong to",
                    "hand side from the sequence folder name, else from its path (PV's sequence_to_handedness)",
                    f"timestamp_ns = frame index at {self.fps:g} fps (metadata timesteps have unknown units)",
                    "an estimate frame that is NaN or implausible (raw_value_checks) counts as no estimate",
                    "a frame whose JPEG fails the check keeps no image bytes, no MANO and no labels in that camera"]}

    def extra_manifest(self) -> dict:
        return {"excluded_sequences": self.excluded}

    def before_publish(self, writer) -> dict:
        """The spooled measured pad maps and fusion arrays go into the staging store, so they are
        checksummed and published with it (a store is never complete without them)."""
        if not self.spool_dir:
            return {}
        return {"pvdb": write_extras(writer.group, writer.track_infos(), writer.attrs, self.spool_dir)}

    # -- one unit --------------------------------------------------------------------------------
    def _images(self, seq_dir: Path, c: str, n: int) -> tuple[list[bytes], dict[int, str]]:
        """The camera's JPEGs (b"" for a frame that fails the check) and {frame: problem}."""
        images, problems = [], {}
        for t in range(n):
            p = seq_dir / f"camera_{c}" / f"{t:05d}.jpg"
            if not p.exists():
                raise HopeError(f"{p}: image missing (num_frames {n})")
            data = read_bytes(p, max_bytes=MAX_JPEG_BYTES, what="a camera frame")
            why = jpeg_problem(data, decode=self.jpeg_check == "decode")
            if why is not None:
                problems[t] = why
                data = b""
            images.append(data)
        good = [t for t in range(n) if t not in problems]
        if not good:
            first = seq_dir / f"camera_{c}" / "00000.jpg"
            raise HopeError(f"{first}: no frame of camera {c} is a usable JPEG ({problems[0]})")
        if self.jpeg_check == "header":  # the decode check verifies every frame's size; here the first one's
            p = seq_dir / f"camera_{c}" / f"{good[0]:05d}.jpg"
            size = image_size(p)
            if size != IMAGE_SIZE:
                raise HopeError(f"{p}: image is {size[0]}x{size[1]}, PVDB's calibration is for "
                                f"{IMAGE_SIZE[0]}x{IMAGE_SIZE[1]}")
        return images, problems

    def _estimates(self, participant: str, sequence: str, c: str, side: str, n: int, cam: PadCamera, arrays):
        from hope_data.hand_estimates import load_estimates
        from hope_data.mano import rest_wrist_joint

        path = estimates_path(self.estimates, participant, sequence, c, self.fmt)
        est = load_estimates(path, self.fmt, side=side, num_frames=n, mano_dir=self.mano_dir)
        if side == "left" and est.left_model != LEFT_MODEL:
            raise HopeError(f"{path}: estimates for the {est.left_model!r} left MANO model, posed here with "
                            f"{LEFT_MODEL!r}")
        if est.camera_K is not None:
            est = est.in_camera(cam.K, rest_wrist_joint(arrays, est.betas))
        bad = implausible_frames(est, arrays)
        if bad.any():
            keep = ~bad
            est = replace(est, valid=est.valid & keep,
                          **{k: np.where(keep[:, None], getattr(est, k), 0.0)
                             for k in ("global_orient", "hand_pose", "betas", "transl")},
                          notes=[*est.notes, f"{path}: {int(bad.sum())} frame(s) with implausible values masked: "
                                             f"{', '.join(map(str, np.flatnonzero(bad)[:10]))}"])
        return path, est, np.flatnonzero(bad)

    def _world_views(self, participant, sequence, side, n, cameras, layer, arrays):
        """Every camera's estimate, checked and moved into the pad's world frame: (paths, estimates,
        implausible frames) per camera and the stacked world-frame views (C, n, ...), meshes included."""
        from hope_data.mano import rest_wrist_joint, transform_mano_to_frame

        paths, ests, implausible = {}, {}, {}
        world = {k: [] for k in ("global_orient", "hand_pose", "betas", "transl", "valid", "verts")}
        for c, cam in cameras.items():
            paths[c], est, implausible[c] = self._estimates(participant, sequence, c, side, n, cam, arrays)
            ests[c] = est
            go_w, transl_w = transform_mano_to_frame(est.global_orient, est.transl, cam.R.T, -cam.R.T @ cam.t,
                                                     rest_wrist_joint(arrays, est.betas))
            verts = np.where(est.valid[:, None, None], cam.to_world(pose_vertices(layer, est)), 0.0)
            for key, value in (("global_orient", np.where(est.valid[:, None], go_w, 0.0)), ("hand_pose", est.hand_pose),
                               ("betas", est.betas), ("transl", np.where(est.valid[:, None], transl_w, 0.0)),
                               ("valid", est.valid), ("verts", verts.astype(np.float32))):
                world[key].append(value)
        return paths, ests, implausible, {k: np.stack(v) for k, v in world.items()}

    def _labels(self, verts_world, frame_valid, kpa_label, kpa_padded, kpa_measured, up, palmar, faces):
        """Labels from world-frame vertices (F, 778, 3), and per-frame round-trip terms (the splat of
        those labels against the measured map, and a zero prediction's, for frames left out)."""
        from hope_data.metrics import pad_map_terms

        f = len(frame_valid)
        pad = world_pad_coords(verts_world, up)
        palmar_mask = np.zeros(verts_world.shape[1], bool)
        palmar_mask[palmar] = True
        if self.lift == "sample":
            pressure, pvalid = lift_sample(pad[:, palmar], kpa_padded, palmar, frame_valid, self.max_height_m)
        else:
            pressure = np.zeros((f, verts_world.shape[1]), np.float32)
            pvalid = np.zeros(pressure.shape, bool)
        pred = np.zeros((f, PAD_ROWS, PAD_COLS), np.float32)
        for t in np.flatnonzero(frame_valid):
            weights = pad_splat_weights(pad[t], faces, palmar_mask)  # hope-eval's kernel
            if self.lift == "fit":
                fit_weights = weights
                if self.max_height_m is not None:
                    fit_weights = pad_splat_weights(pad[t], faces, palmar_mask & (pad[t, :, 2] <= self.max_height_m))
                pressure[t], pvalid[t] = fit_from_weights(*fit_weights, kpa_label[t], verts_world.shape[1])
            pred[t] = splat(*weights, np.where(pvalid[t], pressure[t], 0))
        terms = pad_map_terms(pred, kpa_measured)
        zero_terms = pad_map_terms(np.zeros_like(kpa_measured), kpa_measured)
        return pressure, pvalid, terms, zero_terms

    def convert_unit(self, unit: str) -> Iterator[Track]:
        from hope_data.mano import rest_wrist_joint, transform_mano_to_frame

        fold, participant, sequence = unit.split("/")
        seq_dir = self.data / unit
        expected = FOLD_OF_PARTICIPANT.get(participant)
        if expected is not None and expected != fold:
            raise HopeError(f"{seq_dir}: participant {participant} belongs to {expected} in PVDB's split, found in {fold}")
        side = sequence_side(unit, seq_dir)
        meta = read_metadata(seq_dir)
        n = meta["num_frames"]
        meta_path = seq_dir / "metadata.json"
        cameras = {c: camera_from_calibration(e, f"{meta_path} camera_calibrations[{c}]")
                   for c, e in sorted(meta["camera_calibrations"].items(), key=lambda kv: int(kv[0]))}
        ups = {c: cam.up for c, cam in cameras.items()}
        if len(set(ups.values())) > 1:
            raise HopeError(f"{meta_path}: field 'camera_calibrations' puts cameras on both sides of the pad plane "
                            f"(world Y side per camera: {ups}); the extrinsics do not share one world frame")
        up = next(iter(ups.values()))
        counts = np.stack([read_force(seq_dir / "force" / f"{t:05d}.pkl") for t in range(n)])
        negative = int((counts < 0).sum())
        kpa_measured = counts_to_kpa(counts).astype(np.float32)
        kpa_label = np.maximum(kpa_measured, 0)
        kpa_padded = pad_maps_padded(kpa_label)
        layer, palmar, faces, arrays = self._mano(side)
        rest_wrist = lambda b: rest_wrist_joint(arrays, b)  # noqa: E731

        cams = list(cameras)
        images, image_problems = zip(*(self._images(seq_dir, c, n) for c in cams))
        images, image_problems = dict(zip(cams, images)), dict(zip(cams, image_problems))
        est_paths, ests, implausible, world = self._world_views(participant, sequence, side, n, cameras, layer, arrays)
        before_mm = view_disagreement_mm(world["verts"], world["valid"])

        # the hand of each camera's track (world frame) and its labels
        if self.views == "fused":
            hand = fuse_views(world["global_orient"], world["hand_pose"], world["betas"], world["transl"],
                              world["valid"], world["verts"], rest_wrist, self.outlier_mm)
            verts_f = pose_mano(layer, hand.global_orient, hand.hand_pose, hand.betas, hand.transl, hand.valid)
            labels = self._labels(verts_f, hand.valid, kpa_label, kpa_padded, kpa_measured, up, palmar, faces)
            track_hand = {c: TrackHand(hand.global_orient, hand.hand_pose, hand.betas, hand.transl, hand.valid,
                                       hand.views, *labels) for c in cams}
            fusion_counts = {"frames_multi_view": int((hand.views >= 2).sum()), "frames_single_view":
                             int((hand.views == 1).sum()), "frames_views_disagree": int(hand.disagree.sum()),
                             "views_rejected": int(hand.rejected[hand.valid].sum())}
        else:
            track_hand = {}
            for i, c in enumerate(cams):
                v = world["valid"][i]
                labels = self._labels(world["verts"][i], v, kpa_label, kpa_padded, kpa_measured, up, palmar, faces)
                track_hand[c] = TrackHand(world["global_orient"][i], world["hand_pose"][i], world["betas"][i],
                                          world["transl"][i], v, v.astype(np.int8), *labels)
            fusion_counts = {}

        frames_of, out_verts, out_valid = {}, [], []
        for c in cams:
            cam = cameras[c]
            h = track_hand[c]
            go_c, transl_c = transform_mano_to_frame(h.global_orient, h.transl, cam.R, cam.t, rest_wrist(h.betas))
            keep = h.valid.copy()
            keep[list(image_problems[c])] = False  # no image, no input: the frame is masked in this camera
            fr = Track.empty_labels(n)
            fr["pressure"] = np.where(keep[:, None], h.pressure, 0).astype(np.float32)
            fr["pressure_valid"] = h.pressure_valid & keep[:, None]
            fr["contact"] = fr["pressure_valid"] & (fr["pressure"] > CONTACT_KPA)
            fr["contact_valid"] = fr["pressure_valid"].copy()
            for key, value in (("mano_global_orient", go_c), ("mano_hand_pose", h.hand_pose), ("mano_betas", h.betas),
                               ("mano_transl", transl_c)):
                fr[key] = np.where(keep[:, None], value, 0).astype(np.float32)
            fr["mano_valid"] = keep
            fr["camera_K"] = np.broadcast_to(cam.K.astype(np.float32), (n, 3, 3)).copy()
            fr["source_frame"] = np.arange(n, dtype=np.int64)
            fr["timestamp_ns"] = np.round(np.arange(n) * 1e9 / self.fps).astype(np.int64)
            frames_of[c] = (fr, np.where(keep[:, None], h.roundtrip_terms, h.zero_terms).sum(0))
            # what a reader gets: the stored float32 hand, posed and moved back to the world frame
            out_verts.append(cam.to_world(pose_mano(layer, fr["mano_global_orient"], fr["mano_hand_pose"],
                                                    fr["mano_betas"], fr["mano_transl"], keep)).astype(np.float32))
            out_valid.append(keep)
        after_mm = view_disagreement_mm(np.stack(out_verts), np.stack(out_valid))
        contact_disagreement = _label_disagreement([frames_of[c][0] for c in cams])
        summary = {"views": self.views, "lift": self.lift, "frames": n, **fusion_counts,
                   "disagreement_before_mm": _stats(before_mm), "disagreement_after_mm": _stats(after_mm),
                   "contact_label_disagreement": contact_disagreement}

        participant_meta = meta.get("participant", {}) if isinstance(meta.get("participant"), dict) else {}
        tracks, extras = [], []
        for c in cams:
            cam = cameras[c]
            fr, ceiling = frames_of[c]
            calib = meta["camera_calibrations"][c]
            tracks.append(Track(
                track_id=f"{participant}/{sequence}/camera_{c}", split=SPLIT_OF_FOLDER[fold], side=side, camera=str(c),
                sequence=f"{participant}/{sequence}", frames=fr, images=images[c],
                meta={"participant": participant, "fold": fold, "action": sequence,
                      "skintone": participant_meta.get("Skintone"),
                      "light_direction": participant_meta.get("Light Direction"),
                      "distortion": {k: calib.get(k) for k in ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")},
                      "world_to_camera_m": np.vstack([np.hstack([cam.R, cam.t[:, None]]), [0, 0, 0, 1]]),
                      "pad_up_sign": cam.up, "estimates": str(est_paths[c]), "estimates_notes": ests[c].notes,
                      "negative_force_counts": negative, "fusion": summary,
                      "pad_roundtrip": dict(zip(("contact_intersection", "contact_union", "volume_min", "volume_max"),
                                                ceiling.tolist())) | {"maps": n},
                      "raw_value_checks": {"implausible_estimate_frames": implausible[c].tolist(),
                                           "unusable_jpegs": {str(t): why for t, why in image_problems[c].items()}}}))
            # the same map object for every camera: stored once in the spool (and pickled once)
            extras.append({PAD_ARRAY: kpa_measured, DISAGREEMENT_ARRAY: before_mm, VIEWS_ARRAY: track_hand[c].views})
        if self.spool_dir:
            write_spool(Path(self.spool_dir), unit, [t.track_id for t in tracks], extras)
        yield from tracks


def _stats(values: np.ndarray) -> dict:
    """mean / median / p95 / max of the finite values, and how many there were."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    if not v.size:
        return {"frames": 0}
    return {"frames": int(v.size), "mean": float(v.mean()), "median": float(np.median(v)),
            "p95": float(np.percentile(v, 95)), "max": float(v.max())}


def _label_disagreement(frames: list[dict]) -> dict:
    """Over frames where two or more cameras have contact labels: the mean fraction of vertices that
    two cameras' tracks label differently (both labelled), and the number of such frames."""
    n = frames[0]["contact"].shape[0]
    total, pairs = np.zeros(n), np.zeros(n)
    for i in range(len(frames)):
        for j in range(i + 1, len(frames)):
            both = frames[i]["contact_valid"] & frames[j]["contact_valid"]
            k = both.sum(1)
            differ = (both & (frames[i]["contact"] != frames[j]["contact"])).sum(1)
            total += np.where(k > 0, differ / np.maximum(k, 1), 0.0)
            pairs += k > 0
    used = pairs > 0
    return {"frames": int(used.sum()), "mean_fraction": float((total[used] / pairs[used]).mean()) if used.any() else None}


# -- per-frame arrays beside the schema's fields ----------------------------------------------------
# The store writer writes schema fields only, so convert_unit (in a worker) spools each unit's pad
# maps and fusion arrays beside the store (OUT/.pvdb_spool, kept over a crash for --resume), and
# `before_publish` writes them into the staging store after the last unit, before the manifest:
# they are checksummed and published with the store, never added after it looks complete.
SPOOL = ".pvdb_spool"
EXTRA_ARRAYS = {  # name -> (dtype, tail shape, dimension names, fill value, frames per chunk)
    PAD_ARRAY: (np.float32, (PAD_ROWS, PAD_COLS), ("frame", "pad_row", "pad_col"), float("nan"), 16),
    DISAGREEMENT_ARRAY: (np.float32, (), ("frame",), float("nan"), 4096),
    VIEWS_ARRAY: (np.int8, (), ("frame",), 0, 4096),
}


def _part_name(part: str | None) -> str | None:
    from converters.conversion import parse_part

    parsed = parse_part(part)
    return None if parsed is None else f"part-{parsed[0]:03d}-of-{parsed[1]:03d}"  # run_conversion's naming


def part_out(out: str | Path, part: str | None = None) -> Path:
    """The store run_conversion publishes for `--part` (OUT itself without one)."""
    name = _part_name(part)
    return Path(out) if name is None else Path(out) / name


def spool_path(out: str | Path, part: str | None = None) -> Path:
    return Path(out) / SPOOL / (_part_name(part) or "all")


def _start_spool(converter: PVDBConverter, out, part, resume: bool) -> Path:
    """Point the converter at its spool; a fresh (not resumed) run starts from an empty one."""
    spool = spool_path(out, part)
    if not resume:
        shutil.rmtree(spool, ignore_errors=True)
    converter.spool_dir = str(spool)
    return spool


def write_spool(spool: Path, unit: str, track_ids: list[str], extras: list[dict[str, np.ndarray]]) -> Path:
    """One unit's extra arrays: an npz holding each distinct array once and a JSON index."""
    spool.mkdir(parents=True, exist_ok=True)
    arrays, index, seen = {}, {}, {}
    for track_id, extra in zip(track_ids, extras):
        index[track_id] = {}
        for name, arr in extra.items():
            key = seen.setdefault(id(arr), f"a{len(seen)}")
            arrays[key] = arr
            index[track_id][name] = key
    path = spool / f"{hashlib.sha1(unit.encode()).hexdigest()}.npz"
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez_compressed(tmp, index=np.array(json.dumps({"unit": unit, "tracks": index})), **arrays)
    os.replace(tmp, path)
    return path


def spooled(spool: str | Path, tracks) -> dict:
    """{track_id: (npz path, {array name: key})} of the spool; HopeError naming a track it lacks."""
    spool = Path(spool)
    where = {}
    for path in sorted(spool.glob("*.npz")) if spool.is_dir() else []:
        with np.load(path, allow_pickle=False) as z:
            index = json.loads(str(z["index"]))
        for track_id, names in index["tracks"].items():
            where[track_id] = (path, names)
    missing = [t.track_id for t in tracks if t.track_id not in where]
    if missing:
        raise HopeError(f"{spool}: no spooled pad maps for track {missing[0]} (and {len(missing) - 1} more): the "
                        "conversion ran without pvdb.convert or the spool was removed; convert again with --overwrite")
    return where


def write_extras(group, tracks, attrs: dict, spool: str | Path) -> dict:
    """Write the spooled per-frame arrays of `tracks` (TrackInfo) into the zarr `group` (every chunk
    written) and return the manifest's `pvdb` summary. Refused, naming the track, when the spool
    lacks one."""
    from zarr.codecs import BloscCodec

    where = spooled(spool, tracks)
    compressor = BloscCodec(cname="zstd", clevel=3, shuffle="bitshuffle")
    n = sum(t.length for t in tracks)
    targets = {}
    for name, (dtype, tail, dims, fill, chunk) in EXTRA_ARRAYS.items():
        parent, leaf = name.split("/")
        g = group.require_group(parent)
        if leaf in g:
            del g[leaf]
        targets[name] = g.create_array(leaf, shape=(n, *tail), chunks=(chunk, *tail), dtype=dtype,
                                       dimension_names=list(dims), compressors=compressor, fill_value=fill,
                                       config={"write_empty_chunks": True})  # a missing chunk stays damage
    loaded: dict = {}
    first_track_of_sequence: dict[str, object] = {}
    for t in tracks:
        path, names = where[t.track_id]
        if path not in loaded:
            loaded = {path: dict(np.load(path, allow_pickle=False))}
        for name, key in names.items():
            arr = loaded[path][key]
            if arr.shape[0] != t.length:
                raise HopeError(f"{path}: spooled '{name}' has {arr.shape[0]} frames, track {t.track_id} has "
                                f"{t.length}; convert again with --overwrite")
            targets[name][t.start:t.start + t.length] = arr
        first_track_of_sequence.setdefault(t.sequence, t)
    return pvdb_summary(tracks, attrs, targets[DISAGREEMENT_ARRAY], first_track_of_sequence.values())


def finish_store(out: str | Path, spool: str | Path) -> dict:
    """Write the spooled arrays into an already published store (through `republish`: the store is
    incomplete while this runs), for stores converted without `pvdb.convert`; then drop the spool.
    `pvdb.convert` and the CLI write them before publishing instead (`PVDBConverter.before_publish`)."""
    from hope_data.store import open_store, republish

    out, spool = Path(out), Path(spool)
    store = open_store(out)
    spooled(spool, store.tracks)  # refused before the store is touched

    def update(group, manifest: dict) -> dict:
        return {"pvdb": write_extras(group, store.tracks, store.attrs, spool),
                "change": "pvdb: measured pad maps and view-fusion arrays"}

    manifest = republish(out, update)
    drop_spool(spool)
    return manifest


def drop_spool(spool: str | Path) -> None:
    spool = Path(spool)
    shutil.rmtree(spool, ignore_errors=True)
    if spool.parent.name == SPOOL and spool.parent.is_dir() and not any(spool.parent.iterdir()):
        spool.parent.rmdir()


def pvdb_summary(tracks, attrs: dict, disagreement, sequence_tracks) -> dict:
    """The manifest's `pvdb` entry: fusion over the store's frames (one track per sequence) and the
    pad round-trip ceiling pooled over every track (as hope-eval pools its samples)."""
    from hope_data.metrics import PadMapIoU

    sequence_tracks = list(sequence_tracks)
    before = np.concatenate([disagreement[t.start:t.start + t.length] for t in sequence_tracks]) if sequence_tracks \
        else np.zeros(0)
    fusion = [t.meta.get("fusion", {}) for t in sequence_tracks]
    counts = {k: int(sum(f.get(k, 0) for f in fusion))
              for k in ("frames", "frames_multi_view", "frames_single_view", "frames_views_disagree", "views_rejected")}
    after_max = max((f.get("disagreement_after_mm", {}).get("max", 0.0) for f in fusion), default=0.0)
    label = [f.get("contact_label_disagreement", {}) for f in fusion]
    label_frames = sum(d.get("frames", 0) for d in label)
    label_mean = (sum(d["mean_fraction"] * d["frames"] for d in label if d.get("frames")) / label_frames
                  if label_frames else None)
    ceiling = PadMapIoU()
    for t in tracks:
        rt = t.meta["pad_roundtrip"]
        ceiling.add_terms([rt["contact_intersection"], rt["contact_union"], rt["volume_min"], rt["volume_max"]], rt["maps"])
    return {"views": attrs.get("views", {}).get("mode"), "lift": attrs.get("pad_lift", {}).get("mode"),
            "fusion": counts | {"disagreement_before_mm": _stats(before), "disagreement_after_max_mm": after_max,
                                "contact_label_disagreement": {"frames": label_frames, "mean_fraction": label_mean}},
            "pad_roundtrip_ceiling": ceiling.compute(),
            "arrays": {name: {"dtype": np.dtype(spec[0]).name, "dims": list(spec[2])} for name, spec in EXTRA_ARRAYS.items()}}


def convert(converter: PVDBConverter, out: str | Path, *, resume: bool = False, part: str | None = None, **kwargs):
    """`run_conversion` plus the PVDB finishing step (measured pad maps, fusion arrays, manifest summary)."""
    from converters.conversion import run_conversion

    spool = _start_spool(converter, out, part, resume)
    report = run_conversion(converter, out, resume=resume, part=part, **kwargs)  # writes them (before_publish)
    drop_spool(spool)
    return report


def command(
    raw: Annotated[Path, typer.Argument(help="PVDB root (holding data/<split>/<participant>/<sequence>/).")],
    out: Annotated[Path, typer.Argument(help="Output store folder.")],
    estimates: Annotated[Path, typer.Option("--estimates", help="Folder of per-camera estimates: "
                                            "<participant>/<sequence>/camera_<c>.npz, or camera_<c>/ for HaWoR.")],
    estimates_format: Annotated[str, typer.Option("--estimates-format", help="hawor | hamer | wilor | hope")] = "hope",
    mano_dir: ManoDir = None,
    views: Annotated[str, typer.Option("--views", help="fused: the cameras' estimates of a frame fused in the pad's "
                                       "world frame and labelled once (the paper's); per-camera: each camera "
                                       "lifted from its own estimate.")] = "fused",
    fusion_outlier_mm: Annotated[float, typer.Option("--fusion-outlier-mm", help="A view farther than this (mean "
                                                     "per-vertex distance) from the medoid view is left out.")]
    = DEFAULT_OUTLIER_MM,
    lift: Annotated[str, typer.Option("--lift", help="sample: bilinear kPa at each palmar vertex's foot on the pad; "
                                      "fit: least-squares vertex kPa whose splat reproduces the measured map.")]
    = "sample",
    max_height_mm: Annotated[Optional[float], typer.Option("--max-height-mm", help="Label only palmar vertices "
                                                           "at most this high above the pad.")] = None,
    fps: Annotated[float, typer.Option("--fps", help="Frame rate for timestamps (15 full, 3 small release).")] = 15.0,
    jpeg_check: Annotated[str, typer.Option("--jpeg-check", help="decode: every JPEG decoded at 1/8 scale (a frame "
                                            "that fails is masked); header: markers only (faster).")] = "decode",
    split: Split = None, workers: Workers = 1, limit: Limit = None, resume: Resume = False,
    overwrite: Overwrite = False, part: Part = None, strict: Strict = False, fmt: Format = "zarr",
) -> None:
    """PressureVisionDB: planar pad pressure lifted onto MANO vertices posed from hand estimates."""
    converter = PVDBConverter(raw, {"estimates": str(estimates), "estimates_format": estimates_format,
                                    "mano_dir": None if mano_dir is None else str(mano_dir),
                                    "max_height_mm": max_height_mm, "fps": fps, "split": split, "views": views,
                                    "fusion_outlier_mm": fusion_outlier_mm, "lift": lift, "jpeg_check": jpeg_check})
    spool = _start_spool(converter, out, part, resume)
    code = run_cli(converter, out, workers=workers, limit=limit, resume=resume, overwrite=overwrite, part=part,
                   strict=strict, fmt=fmt)
    drop_spool(spool)
    exit_with(code)



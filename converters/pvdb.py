"""PressureVisionDB: Sensel pad pressure lifted onto MANO vertices posed from a hand reconstructor.

Reads `data/<split>/<participant>/<sequence>/` (metadata.json, camera_<c>/<t:05d>.jpg,
force/<t:05d>.pkl) and one estimates file per camera video, laid out as
`ESTIMATES/<participant>/<sequence>/camera_<c>.npz` (hope, hamer, wilor) or
`ESTIMATES/<participant>/<sequence>/camera_<c>/` (a HaWoR video folder). Each palmar vertex is
moved into the pad's world frame, projected orthogonally onto the pad and given the bilinear kPa
sample there; contact is pressure > 1 kPa. One track per (sequence, camera).
"""
from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import typer

from hope_data.cli_common import (Format, Limit, ManoDir, Overwrite, Part, Resume, Split, Strict, Workers, exit_with,
                                  run_cli)
from hope_data.convert import Converter
from hope_data.errors import HopeError
from hope_data.store import Track

PAD_ROWS, PAD_COLS = 105, 185
COUNTS_PER_NEWTON = 1736.0
SENSEL_PITCH_M = 0.00125
# PV's pad rectangle in its world frame (metres): columns run along world Z, rows against world X.
PAD_EXTENT_Z, PAD_EXTENT_X = 0.235, 0.135
PAD_ORIGIN_Z, PAD_ORIGIN_X, PAD_PLANE_Y = 0.016, 0.014, -0.001
IMAGE_SIZE = (1920, 1080)  # PV's reader assumes it instead of reading it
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


def counts_to_kpa(counts: np.ndarray) -> np.ndarray:
    """Raw Sensel counts -> kPa, as PV converts them (counts per newton, 1.25 mm sensels)."""
    return np.asarray(counts, dtype=np.float64) / COUNTS_PER_NEWTON / SENSEL_PITCH_M ** 2 / 1000.0


def sequence_side(name: str) -> str | None:
    """The hand a PV sequence name gives, or None (no side, or both hands)."""
    if name in SPECIAL_SIDES:
        left, right = SPECIAL_SIDES[name]
        return None if left == right else ("left" if left else "right")
    if "left" in name:
        return "left"
    if "right" in name:
        return "right"
    return None


# -- pad geometry ------------------------------------------------------------------------------
@dataclass
class PadCamera:
    """One calibrated PVDB camera and the affine map from its frame to pad coordinates."""

    K: np.ndarray  # (3, 3)
    R: np.ndarray  # (3, 3) world -> camera
    t: np.ndarray  # (3,) metres
    up: float  # +1 / -1: which world-Y side of the pad plane holds the camera
    to_pad: np.ndarray  # (3, 3): camera point -> (row, col, height)
    to_pad_offset: np.ndarray  # (3,)

    @classmethod
    def from_extrinsics(cls, K, R, t_m) -> "PadCamera":
        K, R, t = (np.asarray(a, dtype=np.float64) for a in (K, R, t_m))
        centre = -R.T @ t
        up = 1.0 if centre[1] - PAD_PLANE_Y > 0 else -1.0
        # world = R^T (cam - t); row = 105 (0.149 - X) / 0.135, col = 185 (Z - 0.016) / 0.235, h = up (Y + 0.001)
        scale = np.array([[-PAD_ROWS / PAD_EXTENT_X, 0, 0], [0, 0, PAD_COLS / PAD_EXTENT_Z], [0, up, 0]])
        offset = np.array([PAD_ROWS * (PAD_ORIGIN_X + PAD_EXTENT_X) / PAD_EXTENT_X, -PAD_COLS * PAD_ORIGIN_Z / PAD_EXTENT_Z,
                           -up * PAD_PLANE_Y])
        A = scale @ R.T
        return cls(K=K, R=R, t=t, up=up, to_pad=A, to_pad_offset=offset - A @ t)

    @classmethod
    def from_calibration(cls, entry: dict, where: str) -> "PadCamera":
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
        R = mv[:3, :3]
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0:
            raise HopeError(f"{where}: field 'ModelViewMatrix' rotation is not orthonormal with det +1")
        t = mv[:3, 3] / 1000.0  # millimetres on disk
        distance = np.linalg.norm(t)
        if not 0.05 < distance < 20.0:
            raise HopeError(f"{where}: field 'ModelViewMatrix' translation puts the camera {distance:.4g} m from the "
                            "world origin; PVDB stores millimetres (is it in metres?)")
        cam = cls.from_extrinsics(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]]), R, t)
        height = abs((-R.T @ t)[1] - PAD_PLANE_Y)
        if height < 0.02:
            raise HopeError(f"{where}: field 'ModelViewMatrix' puts the camera {height * 1000:.1f} mm from the pad "
                            "plane Y = -1 mm; extrinsics are not world-to-camera?")
        return cam

    def pad_coords(self, points_cam: np.ndarray) -> np.ndarray:
        """(..., 3) camera-frame points -> (..., 3) = (row, col, height above the pad in metres)."""
        return points_cam @ self.to_pad.T + self.to_pad_offset

    def corners_in_image(self) -> np.ndarray:
        """The four pad corners projected into the image (no distortion, as PV does), (4, 2)."""
        world = np.array([[PAD_ORIGIN_X + PAD_EXTENT_X, PAD_PLANE_Y, PAD_ORIGIN_Z + PAD_EXTENT_Z],
                          [PAD_ORIGIN_X, PAD_PLANE_Y, PAD_ORIGIN_Z + PAD_EXTENT_Z],
                          [PAD_ORIGIN_X, PAD_PLANE_Y, PAD_ORIGIN_Z],
                          [PAD_ORIGIN_X + PAD_EXTENT_X, PAD_PLANE_Y, PAD_ORIGIN_Z]])
        cam = world @ self.R.T + self.t
        uv = cam @ self.K.T
        return uv[:, :2] / uv[:, 2:]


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


def lift_pressure(vertices_cam: np.ndarray, camera: PadCamera, kpa_padded: np.ndarray, palmar_index: np.ndarray,
                  frame_valid: np.ndarray, max_height_m: float | None = None):
    """Per-vertex (pressure kPa, pressure_valid) for (F, 778, 3) camera-frame vertices."""
    f, v = vertices_cam.shape[:2]
    pad = camera.pad_coords(vertices_cam[:, palmar_index])
    rows, cols, height = pad[..., 0], pad[..., 1], pad[..., 2]
    valid = on_pad(rows, cols) & frame_valid[:, None]
    if max_height_m is not None:
        valid &= height <= max_height_m
    sampled = sample_bilinear(kpa_padded, rows, cols)
    pressure = np.zeros((f, v), np.float32)
    pressure_valid = np.zeros((f, v), bool)
    pressure[:, palmar_index] = np.where(valid, sampled, 0)
    pressure_valid[:, palmar_index] = valid
    return pressure, pressure_valid


# -- back-projection for evaluation ------------------------------------------------------------
def backproject_to_pad(vertices_cam: np.ndarray, pressure: np.ndarray, faces: np.ndarray, camera: PadCamera,
                       vertex_mask: np.ndarray | None = None) -> np.ndarray:
    """Per-vertex pressure -> a (105, 185) pad map by splatting the projected palmar surface.

    Each triangle whose three vertices are in `vertex_mask` (palmar and labelled) is projected
    orthogonally onto the pad; every sensel (index = coordinate) inside it gets the barycentric
    interpolation of its vertices' pressure. Where triangles overlap, the one nearest the pad wins
    (the touching surface). Batched: (N, 778, 3) and (N, 778) give (N, 105, 185).
    """
    if vertices_cam.ndim == 3:
        masks = [None] * len(vertices_cam) if vertex_mask is None or vertex_mask.ndim == 1 else vertex_mask
        if vertex_mask is not None and vertex_mask.ndim == 1:
            masks = [vertex_mask] * len(vertices_cam)
        return np.stack([backproject_to_pad(v, p, faces, camera, m) for v, p, m in zip(vertices_cam, pressure, masks)])
    out = np.zeros((PAD_ROWS, PAD_COLS), np.float32)
    keep = np.ones(len(vertices_cam), bool) if vertex_mask is None else np.asarray(vertex_mask, bool)
    faces = np.asarray(faces)[keep[faces].all(axis=1)]
    if faces.size == 0:
        return out
    pad = camera.pad_coords(np.asarray(vertices_cam, dtype=np.float64))
    tri = pad[faces]  # (T, 3, 3): row, col, height
    lo = np.maximum(np.ceil(tri[..., :2].min(axis=1)), 0).astype(np.int64)
    hi = np.minimum(np.floor(tri[..., :2].max(axis=1)), [PAD_ROWS - 1, PAD_COLS - 1]).astype(np.int64)
    span = hi - lo + 1
    live = (span > 0).all(axis=1)
    tri, lo, span, faces = tri[live], lo[live], span[live], faces[live]
    if len(tri) == 0:
        return out
    k = int(span.max())
    dr, dc = np.meshgrid(np.arange(k), np.arange(k), indexing="ij")
    r = lo[:, :1] + dr.reshape(1, -1)  # (T, k*k) candidate sensels in each bounding box
    c = lo[:, 1:] + dc.reshape(1, -1)
    inbox = (r - lo[:, :1] < span[:, :1]) & (c - lo[:, 1:] < span[:, 1:])
    a, b, cc = tri[:, 0, None, :2], tri[:, 1, None, :2], tri[:, 2, None, :2]
    p = np.stack([r, c], axis=-1).astype(np.float64)
    v0, v1, v2 = b - a, cc - a, p - a
    d00 = (v0 * v0).sum(-1)
    d01 = (v0 * v1).sum(-1)
    d11 = (v1 * v1).sum(-1)
    d20 = (v2 * v0).sum(-1)
    d21 = (v2 * v1).sum(-1)
    den = d00 * d11 - d01 * d01
    ok = np.abs(den) > 1e-12
    den = np.where(ok, den, 1.0)
    w1 = (d11 * d20 - d01 * d21) / den
    w2 = (d00 * d21 - d01 * d20) / den
    w0 = 1 - w1 - w2
    eps = -1e-9
    inside = inbox & ok & (w0 >= eps) & (w1 >= eps) & (w2 >= eps)
    t_idx, cand = np.nonzero(inside)
    if t_idx.size == 0:
        return out
    w = np.stack([w0[t_idx, cand], w1[t_idx, cand], w2[t_idx, cand]], axis=1)
    heights = (w * tri[t_idx, :, 2]).sum(1)
    values = (w * np.asarray(pressure, dtype=np.float64)[faces[t_idx]]).sum(1)
    pix = r[t_idx, cand] * PAD_COLS + c[t_idx, cand]
    order = np.lexsort((heights, pix))
    first = order[np.r_[True, np.diff(pix[order]) != 0]]
    out.reshape(-1)[pix[first]] = values[first]
    return out


def pad_iou_terms(pred: np.ndarray, gt: np.ndarray, threshold: float = CONTACT_KPA) -> dict:
    """Sums to pool over a test set, as PV's evaluator does (one ratio, not a mean of ratios).

    contact IoU = sum(intersection) / sum(union) of pressure > threshold (strict);
    volumetric IoU = sum(min) / sum(max).
    """
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    pc, gc = pred > threshold, gt > threshold
    return {"contact_intersection": float((pc & gc).sum()), "contact_union": float((pc | gc).sum()),
            "volume_min": float(np.minimum(pred, gt).sum()), "volume_max": float(np.maximum(pred, gt).sum())}


# -- reading -----------------------------------------------------------------------------------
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
    return arr


def read_metadata(seq_dir: Path) -> dict:
    path = seq_dir / "metadata.json"
    if not path.exists():
        raise HopeError(f"{path}: metadata.json missing")
    try:
        meta = json.loads(path.read_text())
    except ValueError as e:
        raise HopeError(f"{path}: not valid JSON ({e})") from None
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


_MANO_CACHE: dict = {}


def mano_for(mano_dir, side: str):
    """(layer, palmar vertex indices, faces, arrays) per process, built once."""
    key = (str(mano_dir), side)
    if key not in _MANO_CACHE:
        from hope_data.geometry import palmar_vertex_mask
        from hope_data.mano import get_layer, load_mano_arrays

        arrays = load_mano_arrays(mano_dir, side)
        palmar = np.flatnonzero(palmar_vertex_mask(arrays.v_template, arrays.faces))
        _MANO_CACHE[key] = (get_layer(mano_dir, side), palmar, np.asarray(arrays.faces), arrays)
    return _MANO_CACHE[key]


def pose_vertices(layer, est, batch: int = 512) -> np.ndarray:
    """MANO vertices (N, 778, 3) in the camera frame for the valid frames (zeros elsewhere)."""
    import torch

    n = est.num_frames
    out = np.zeros((n, 778, 3), np.float32)
    idx = np.flatnonzero(est.valid)
    with torch.no_grad():
        for s in range(0, idx.size, batch):
            i = idx[s:s + batch]
            res = layer(*(torch.as_tensor(getattr(est, k)[i], dtype=torch.float32)
                          for k in ("global_orient", "hand_pose", "betas", "transl")))
            out[i] = res.vertices.numpy()
    return out


def estimates_path(root: Path, participant: str, sequence: str, camera: str, fmt: str) -> Path:
    base = root / participant / sequence / f"camera_{camera}"
    return base if fmt == "hawor" else base.with_suffix(".npz")


class PVDBConverter(Converter):
    name = "pvdb"

    def __init__(self, raw, arguments: dict | None = None):
        super().__init__(raw, arguments)
        a = self.arguments
        if not a.get("estimates"):
            raise HopeError("--estimates: required (a folder of per-camera estimates, see `hope-convert pvdb --help`)")
        from converters.estimates import FORMATS
        from hope_data.mano import resolve_mano_dir

        self.fmt = a.get("estimates_format", "hope")
        if self.fmt not in FORMATS:
            raise HopeError(f"--estimates-format: expected one of {', '.join(FORMATS)}, got {self.fmt!r}")
        self.estimates = Path(a["estimates"])
        if not self.estimates.is_dir():
            raise HopeError(f"{self.estimates}: --estimates folder not found")
        self.mano_dir = str(resolve_mano_dir(a.get("mano_dir")))
        self.max_height_m = None if a.get("max_height_mm") is None else float(a["max_height_mm"]) / 1000.0
        self.fps = float(a.get("fps") or 15.0)
        self.split = a.get("split")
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

    def store_attrs(self) -> dict:
        from hope_data.mano import load_mano_arrays

        files = {f"MANO_{s.upper()}.pkl": load_mano_arrays(self.mano_dir, s).sha256 for s in ("right", "left")}
        return {"source_release": "PressureVisionDB (facebookresearch/PressureVision)", "pressure_unit": "kPa",
                "contact_rule": {"kind": "force", "threshold": CONTACT_KPA, "unit": "kPa"}, "mano_origin": self.fmt,
                "image_mode": "full", "licence": LICENCE, "mano_files": files,
                "assumptions": [
                    "kPa = counts / 1736 / 0.00125^2 / 1000 (PV's conversion); negative counts clipped to 0",
                    "pad rectangle and sensel coordinates from PV's homography corners (index = coordinate)",
                    "pressure labels only on palmar vertices projecting onto the pad; lens distortion ignored as PV does",
                    f"timestamp_ns = frame index at {self.fps:g} fps (metadata timesteps have unknown units)"]}

    def extra_manifest(self) -> dict:
        return {"excluded_sequences": self.excluded}

    def convert_unit(self, unit: str) -> Iterator[Track]:
        fold, participant, sequence = unit.split("/")
        seq_dir = self.data / unit
        expected = FOLD_OF_PARTICIPANT.get(participant)
        if expected is not None and expected != fold:
            raise HopeError(f"{seq_dir}: participant {participant} belongs to {expected} in PVDB's split, found in {fold}")
        side = sequence_side(sequence)
        if side is None:
            raise HopeError(f"{seq_dir}: sequence name {sequence!r} gives no single hand side "
                            "(PV names contain 'left' or 'right'); skipped")
        meta = read_metadata(seq_dir)
        n = meta["num_frames"]
        cameras = {c: PadCamera.from_calibration(e, f"{seq_dir / 'metadata.json'} camera_calibrations[{c}]")
                   for c, e in sorted(meta["camera_calibrations"].items(), key=lambda kv: int(kv[0]))}
        counts = np.stack([read_force(seq_dir / "force" / f"{t:05d}.pkl") for t in range(n)])
        negative = int((counts < 0).sum())
        kpa_padded = pad_maps_padded(np.maximum(counts_to_kpa(counts), 0))
        layer, palmar, faces, arrays = mano_for(self.mano_dir, side)
        participant_meta = meta.get("participant", {}) if isinstance(meta.get("participant"), dict) else {}
        for c, cam in cameras.items():
            images = []
            for t in range(n):
                p = seq_dir / f"camera_{c}" / f"{t:05d}.jpg"
                if not p.exists():
                    raise HopeError(f"{p}: image missing (num_frames {n})")
                images.append(p.read_bytes())
            size = image_size(seq_dir / f"camera_{c}" / "00000.jpg")
            if size != IMAGE_SIZE:
                raise HopeError(f"{seq_dir / f'camera_{c}' / '00000.jpg'}: image is {size[0]}x{size[1]}, PVDB's "
                                f"calibration is for {IMAGE_SIZE[0]}x{IMAGE_SIZE[1]}")
            from converters.estimates import load_estimates

            est_path = estimates_path(self.estimates, participant, sequence, c, self.fmt)
            est = load_estimates(est_path, self.fmt, side=side, num_frames=n, mano_dir=self.mano_dir)
            if est.camera_K is not None:
                from hope_data.mano import rest_wrist_joint

                est = est.in_camera(cam.K, rest_wrist_joint(arrays, est.betas))
            verts = pose_vertices(layer, est)
            pressure, pvalid = lift_pressure(verts, cam, kpa_padded, palmar, est.valid, self.max_height_m)
            frames = Track.empty_labels(n)
            frames["pressure"], frames["pressure_valid"] = pressure, pvalid
            frames["contact"], frames["contact_valid"] = pvalid & (pressure > CONTACT_KPA), pvalid.copy()
            for key, src in (("mano_global_orient", "global_orient"), ("mano_hand_pose", "hand_pose"),
                             ("mano_betas", "betas"), ("mano_transl", "transl")):
                frames[key] = getattr(est, src).astype(np.float32)
            frames["mano_valid"] = est.valid.copy()
            frames["camera_K"] = np.broadcast_to(cam.K.astype(np.float32), (n, 3, 3)).copy()
            frames["source_frame"] = np.arange(n, dtype=np.int64)
            frames["timestamp_ns"] = np.round(np.arange(n) * 1e9 / self.fps).astype(np.int64)
            calib = meta["camera_calibrations"][c]
            yield Track(track_id=f"{participant}/{sequence}/camera_{c}", split=SPLIT_OF_FOLDER[fold], side=side,
                        camera=str(c), sequence=f"{participant}/{sequence}", frames=frames, images=images,
                        meta={"participant": participant, "fold": fold, "action": sequence,
                              "skintone": participant_meta.get("Skintone"),
                              "light_direction": participant_meta.get("Light Direction"),
                              "distortion": {k: calib.get(k) for k in ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")},
                              "world_to_camera_m": np.vstack([np.hstack([cam.R, cam.t[:, None]]), [0, 0, 0, 1]]),
                              "pad_up_sign": cam.up, "estimates": str(est_path), "estimates_notes": est.notes,
                              "negative_force_counts": negative})


def command(
    raw: Annotated[Path, typer.Argument(help="PVDB root (holding data/<split>/<participant>/<sequence>/).")],
    out: Annotated[Path, typer.Argument(help="Output store folder.")],
    estimates: Annotated[Path, typer.Option("--estimates", help="Folder of per-camera estimates: "
                                            "<participant>/<sequence>/camera_<c>.npz, or camera_<c>/ for HaWoR.")],
    estimates_format: Annotated[str, typer.Option("--estimates-format", help="hawor | hamer | wilor | hope")] = "hope",
    mano_dir: ManoDir = None,
    max_height_mm: Annotated[Optional[float], typer.Option("--max-height-mm", help="Label only palmar vertices "
                                                           "at most this high above the pad.")] = None,
    fps: Annotated[float, typer.Option("--fps", help="Frame rate for timestamps (15 full, 3 small release).")] = 15.0,
    split: Split = None, workers: Workers = 1, limit: Limit = None, resume: Resume = False,
    overwrite: Overwrite = False, part: Part = None, strict: Strict = False, fmt: Format = "zarr",
) -> None:
    """PressureVisionDB: planar pad pressure lifted onto MANO vertices posed from hand estimates."""
    converter = PVDBConverter(raw, {"estimates": str(estimates), "estimates_format": estimates_format,
                                    "mano_dir": None if mano_dir is None else str(mano_dir),
                                    "max_height_mm": max_height_mm, "fps": fps, "split": split})
    exit_with(run_cli(converter, out, workers=workers, limit=limit, resume=resume, overwrite=overwrite, part=part,
                      strict=strict, fmt=fmt))


def pad_projector(store, mano_dir):
    """hope-eval's PVDB hook: (batch, per-vertex pressure (B,T,778)) -> pad maps (B,T,105,185).

    The hand is posed in the camera frame from the batch's MANO inputs and splatted onto the pad
    through each track's calibrated camera (the track meta of this converter).
    """
    import torch

    cameras: dict[int, PadCamera] = {}

    def camera(track_index: int) -> PadCamera:
        if track_index not in cameras:
            t = store.tracks[track_index]
            w2c = np.asarray(t.meta["world_to_camera_m"], dtype=np.float64)
            K = store.read("camera_K", t.start, t.start + 1)[0].astype(np.float64)
            cameras[track_index] = PadCamera.from_extrinsics(K, w2c[:3, :3], w2c[:3, 3])
        return cameras[track_index]

    def project(batch: dict, pressure: np.ndarray) -> np.ndarray:
        b, t = pressure.shape[:2]
        maps = np.zeros((b, t, PAD_ROWS, PAD_COLS), np.float32)
        tracks = np.asarray(batch["track_index"].cpu() if torch.is_tensor(batch["track_index"]) else batch["track_index"])
        for i in range(b):
            side = "left" if bool(batch["is_left"][i]) else "right"
            layer, palmar, faces, _ = mano_for(mano_dir, side)
            with torch.no_grad():
                out = layer(torch.as_tensor(batch["global_orient"][i]).float().cpu(),
                            torch.as_tensor(batch["hand_pose"][i]).float().cpu(),
                            torch.as_tensor(batch["betas"][i]).float().cpu(),
                            torch.as_tensor(batch["transl"][i]).float().cpu())
            mask = np.zeros(pressure.shape[-1], bool)
            mask[palmar] = True
            maps[i] = backproject_to_pad(out.vertices.numpy(), pressure[i], faces, camera(int(tracks[i])), mask)
        return maps

    return project

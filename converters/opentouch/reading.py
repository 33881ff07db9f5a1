"""Reading OpenTouch's scene files (`<scene>.hdf5`): the clips they hold, one clip's per-frame datasets
(timestamps, JPEGs, glove grids, landmarks, camera poses) trimmed to a common length and checked, the head
camera's calibration, and the quality record."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from converters.opentouch.release import GRID, SIDES
from hope_data.checks import check_jpeg
from hope_data.errors import HopeError


def scene_files(raw: Path) -> list[Path]:
    """`<scene>.hdf5` files in RAW or RAW/data (the download script puts them in data/)."""
    for folder in (raw, raw / "data"):
        found = sorted(folder.glob("*.hdf5")) + sorted(folder.glob("*.h5"))
        if found:
            return found
    return []


def list_clips(path: Path) -> list[str] | None:
    """Clip names under /data, or None when the file is unreadable or has no `data` group."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            group = f.get("data")
            if not isinstance(group, h5py.Group):
                return None
            return sorted(k for k, v in group.items() if isinstance(v, h5py.Group))
    except OSError:
        return None


def jpeg_bytes(element, where: str) -> bytes:
    """One `rgb_images_jpeg` element (bytes, numpy uint8 array or opaque void) as JPEG bytes."""
    if isinstance(element, (bytes, bytearray)):
        data = bytes(element)
    elif isinstance(element, np.void):
        data = element.tobytes()
    elif isinstance(element, np.ndarray) and element.dtype in (np.uint8, np.int8) or \
            isinstance(element, np.ndarray) and element.dtype.kind in "SV":
        data = element.tobytes()
    else:
        raise HopeError(f"{where}: element type {type(element).__name__} is neither bytes nor a uint8 array")
    data = data.rstrip(b"\x00") if data.endswith(b"\x00") else data  # fixed-length opaque storage pads with NULs
    why = check_jpeg(data)
    if why:
        raise HopeError(f"{where}: {why}")
    return data


def as_grid(raw: np.ndarray, attrs: dict, where: str) -> np.ndarray:
    if raw.ndim == 3 and raw.shape[1:] == (GRID, GRID):
        return raw
    shape = tuple(int(x) for x in np.asarray(attrs.get("grid_shape", ()))) if "grid_shape" in attrs else None
    if raw.ndim == 2 and raw.shape[1] == GRID * GRID and shape in (None, (GRID, GRID)):
        return raw.reshape(-1, GRID, GRID)
    raise HopeError(f"{where}: shape {raw.shape}, expected (T, 16, 16)")


def check_timestamps(ts: np.ndarray, where: str) -> np.ndarray:
    """int64 ns, as inferred; a float or a per-frame step far from video rates means another unit."""
    if ts.dtype.kind == "f" and not np.all(ts == np.round(ts)):
        raise HopeError(f"{where}: dtype {ts.dtype} with fractional values, expected int64 nanoseconds")
    ts = ts.astype(np.int64)
    if ts.size > 1:
        step = float(np.median(np.diff(ts)))
        if not 1e6 <= step <= 1e9:  # 1 ms .. 1 s per frame in ns
            raise HopeError(f"{where}: median frame step is {step:g}, expected nanoseconds (about 3.3e7 at 30 Hz)")
    return ts


def read_calibration(f, name: str) -> dict | None:
    rgb = f.get("calibration/rgb")
    if rgb is None:
        return None
    try:
        focal = float(np.asarray(rgb["focal_length"][()]).reshape(-1)[0])
        pp = np.asarray(rgb["principal_point"][()], np.float64).reshape(-1)
        t_dc = np.asarray(rgb["T_device_camera"][()], np.float64) if "T_device_camera" in rgb else None
        size = np.asarray(rgb["image_size"][()]).reshape(-1) if "image_size" in rgb else None
    except KeyError as e:
        raise HopeError(f"{name}: field 'calibration/rgb/{e.args[0]}' missing") from None
    if pp.shape != (2,) or not np.isfinite(focal) or focal <= 0:
        raise HopeError(f"{name}: field 'calibration/rgb' has focal_length {focal} and principal_point {pp.tolist()}")
    if t_dc is not None and t_dc.shape != (4, 4):
        raise HopeError(f"{name}: field 'calibration/rgb/T_device_camera' has shape {t_dc.shape}, expected (4, 4)")
    K = np.array([[focal, 0, pp[0]], [0, focal, pp[1]], [0, 0, 1]])
    return {"K": K, "T_device_camera": t_dc, "image_size": None if size is None else size.astype(int).tolist()}


def image_size(jpeg: bytes, calib: dict | None, where: str) -> list[int]:
    """(W, H) of the first frame from its JPEG header; the attribute's order is checked against it."""
    import cv2

    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise HopeError(f"{where} field 'rgb_images_jpeg' frame 0: JPEG does not decode")
    wh = [int(img.shape[1]), int(img.shape[0])]
    if calib is not None and calib["image_size"] is not None:
        calib["image_size_order"] = ("WH" if calib["image_size"] == wh else
                                     "HW" if calib["image_size"] == wh[::-1] else "differs from the JPEG size")
    return wh


def read_quality(group) -> dict | None:
    if "labels" not in group:
        return None
    rec = group["labels"][()]
    rec = rec[0] if getattr(rec, "shape", ()) else rec
    names = rec.dtype.names or ()
    return {k: int(rec[k]) for k in names}


@dataclass
class Clip:
    """One clip's datasets, every per-frame one trimmed to the shortest (`lengths`: each one's own length)."""

    where: str  # "<file>: clip <clip>", for messages
    sides: list[str]  # the gloves the clip has ("right", "left")
    calib: dict | None  # the scene's head camera (read_calibration)
    lengths: dict[str, int]
    timestamps: np.ndarray  # (n,) int64 ns
    images: list[bytes]  # n JPEGs
    poses: np.ndarray | None  # (n, 4, 4) camera_poses
    quality: dict | None
    gloves: dict[str, tuple]  # side -> (raw grid readings, landmarks (n, 21, 3) or None)
    pressure_attrs: dict[str, dict]  # side -> the pressure dataset's attributes


def read_clip(f, name: str, clip: str) -> Clip:
    """Clip `clip` of the open scene file `f` (called `name` in messages)."""
    group = f["data"][clip]
    where = f"{name}: clip {clip}"
    sides = [s for s in SIDES if f"{s}_pressure" in group]
    if not sides:
        raise HopeError(f"{where}: field 'right_pressure' missing (no glove dataset)")
    calib = read_calibration(f, name)
    per_frame = ["timestamps", "rgb_images_jpeg", *(f"{s}_pressure" for s in sides),
                 *(f"{s}_hand_landmarks" for s in sides if f"{s}_hand_landmarks" in group),
                 *(["camera_poses"] if "camera_poses" in group else [])]
    for dataset in ("timestamps", "rgb_images_jpeg"):
        if dataset not in group:
            raise HopeError(f"{where}: field '{dataset}' missing")
    lengths = {d: int(group[d].shape[0]) if group[d].shape else 0 for d in per_frame}
    n = min(lengths.values())
    if n < 1:
        short = min(lengths, key=lengths.get)
        raise HopeError(f"{where}: field '{short}' has {lengths[short]} frames; a clip needs at least one")
    ts = check_timestamps(np.asarray(group["timestamps"][:n]), f"{where} field 'timestamps'")
    images = [jpeg_bytes(e, f"{where} field 'rgb_images_jpeg' frame {i}")
              for i, e in enumerate(group["rgb_images_jpeg"][:n])]
    poses = np.asarray(group["camera_poses"][:n], np.float64) if "camera_poses" in group else None
    quality = read_quality(group)
    gloves = {s: (np.asarray(group[f"{s}_pressure"][:n]),
                  np.asarray(group[f"{s}_hand_landmarks"][:n], np.float64)
                  if f"{s}_hand_landmarks" in group else None) for s in sides}
    return Clip(where, sides, calib, lengths, ts, images, poses, quality, gloves,
                {s: dict(group[f"{s}_pressure"].attrs) for s in sides})

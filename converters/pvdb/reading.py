"""Reading a PVDB sequence's own files: metadata.json (frame count and camera calibrations), the force
pickles (raw Sensel counts) and the cameras' JPEGs, each checked against PVDB's bounds (a hand at the pad);
JPEGs through hope_data.checks."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from converters.pvdb.release import IMAGE_SIZE, KPA_TO_COUNTS, MAX_JPEG_BYTES, MAX_METADATA_BYTES, MAX_PLAUSIBLE_KPA
from hope_data.bounded import read_bytes
from hope_data.errors import HopeError
from hope_data.pad import PAD_COLS, PAD_PLANE_Y, PAD_ROWS, PadCamera

JPEG_CHECKS = ("decode", "header")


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


def read_cameras(seq_dir: Path, meta: dict) -> tuple[dict[str, PadCamera], float]:
    """The sequence's cameras in camera order and the one side of the pad plane they all sit on (`up`)."""
    meta_path = seq_dir / "metadata.json"
    cameras = {c: camera_from_calibration(e, f"{meta_path} camera_calibrations[{c}]")
               for c, e in sorted(meta["camera_calibrations"].items(), key=lambda kv: int(kv[0]))}
    ups = {c: cam.up for c, cam in cameras.items()}
    if len(set(ups.values())) > 1:
        raise HopeError(f"{meta_path}: field 'camera_calibrations' puts cameras on both sides of the pad plane "
                        f"(world Y side per camera: {ups}); the extrinsics do not share one world frame")
    return cameras, next(iter(ups.values()))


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


def image_size(path: Path) -> tuple[int, int]:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise HopeError(f"{path}: not a readable JPEG")
    return img.shape[1], img.shape[0]


def read_camera_images(seq_dir: Path, c: str, n: int, jpeg_check: str) -> tuple[list[bytes], dict[int, str]]:
    """Camera c's JPEGs (b"" for a frame that fails the check) and {frame: problem}."""
    images, problems = [], {}
    for t in range(n):
        p = seq_dir / f"camera_{c}" / f"{t:05d}.jpg"
        if not p.exists():
            raise HopeError(f"{p}: image missing (num_frames {n})")
        data = read_bytes(p, max_bytes=MAX_JPEG_BYTES, what="a camera frame")
        why = jpeg_problem(data, decode=jpeg_check == "decode")
        if why is not None:
            problems[t] = why
            data = b""
        images.append(data)
    good = [t for t in range(n) if t not in problems]
    if not good:
        first = seq_dir / f"camera_{c}" / "00000.jpg"
        raise HopeError(f"{first}: no frame of camera {c} is a usable JPEG ({problems[0]})")
    if jpeg_check == "header":  # the decode check verifies every frame's size; here the first one's
        p = seq_dir / f"camera_{c}" / f"{good[0]:05d}.jpg"
        size = image_size(p)
        if size != IMAGE_SIZE:
            raise HopeError(f"{p}: image is {size[0]}x{size[1]}, PVDB's calibration is for "
                            f"{IMAGE_SIZE[0]}x{IMAGE_SIZE[1]}")
    return images, problems

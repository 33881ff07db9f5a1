"""The per-sequence config JSON's cameras: pinhole intrinsics of the released (undistorted) colour images,
each static camera's ModelViewMatrix (world -> colour camera, translation in millimetres) and the ego
camera's per-frame pose (metres, from annotation.parquet), checked for the units the note states; and a
JPEG's size read from its frame header, to tie the intrinsics to the stored image."""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from converters.egopressure.release import CONFIG_KEY, EGO
from hope_data.errors import HopeError

MAX_CAMERA_DISTANCE_M = 10.0  # a camera farther from the pad centre than this is in another unit


@dataclass
class CameraCalibration:
    token: str  # d, 1..7
    K: np.ndarray  # (3, 3) pixels; the released images are undistorted: plain pinhole
    size: tuple[int, int]  # (ImageSizeX, ImageSizeY)
    world_to_camera_m: np.ndarray | None  # (4, 4) static cameras, translation in metres; None for the ego camera


def read_config(path: Path) -> dict:
    if not path.is_file():
        raise HopeError(f"{path}: file is missing")
    try:
        config = json.loads(path.read_text())
    except ValueError as e:
        raise HopeError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(config, dict) or not isinstance(config.get("camera_calibrations"), dict):
        raise HopeError(f"{path}: field 'camera_calibrations' is missing")
    return config


def _rotation_ok(R: np.ndarray) -> bool:
    return bool(np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3), atol=1e-3) and np.all(np.linalg.det(R) > 0))


def camera_calibration(config: dict, path: Path, token: str) -> CameraCalibration:
    key = CONFIG_KEY[token]
    entry = config["camera_calibrations"].get(key)
    where = f"{path}: field 'camera_calibrations.{key}"
    if not isinstance(entry, dict):
        raise HopeError(f"{where}' is missing (camera cam-{token})")
    try:
        fx, fy, cx, cy = (float(entry[k]) for k in ("fx", "fy", "cx", "cy"))
        size = (int(entry["ImageSizeX"]), int(entry["ImageSizeY"]))
    except (KeyError, TypeError, ValueError) as e:
        raise HopeError(f"{where}' must hold fx, fy, cx, cy, ImageSizeX, ImageSizeY ({e})") from None
    if not (fx > 0 and fy > 0 and np.isfinite([cx, cy]).all()):
        raise HopeError(f"{where}.fx' gives focal lengths {fx}, {fy}: expected positive pixels")
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    if token == EGO:
        return CameraCalibration(token, K, size, None)
    try:
        mvm = np.asarray(entry["ModelViewMatrix"], np.float64)
    except (KeyError, TypeError, ValueError):
        raise HopeError(f"{where}.ModelViewMatrix' is missing or not numbers") from None
    if mvm.shape != (4, 4) or not np.isfinite(mvm).all() or not _rotation_ok(mvm[:3, :3]):
        raise HopeError(f"{where}.ModelViewMatrix' is not a 4x4 rigid world-to-camera matrix")
    w2c = mvm.copy()
    w2c[:3, 3] /= 1000.0  # X_cam = (MVM [1000 X_w; 1])[:3] / 1000: the translation is in millimetres
    check_camera_distance(w2c[:3, :3], w2c[:3, 3], f"{where}.ModelViewMatrix'", "millimetres")
    return CameraCalibration(token, K, size, w2c)


def check_camera_distance(R: np.ndarray, t: np.ndarray, where: str, unit: str) -> None:
    """HopeError when a camera sits implausibly far from (or at) the pad: its translation is in another unit."""
    centre = -np.einsum("...ji,...j->...i", R, t)
    dist = np.linalg.norm(centre, axis=-1)
    far = np.flatnonzero(np.atleast_1d(~((dist > 0.02) & (dist < MAX_CAMERA_DISTANCE_M))))
    if far.size:
        d = float(np.atleast_1d(dist)[far[0]])
        raise HopeError(f"{where} puts the camera {d:.4g} m from the pad centre (row {far[0]}): the translation is "
                        f"not in {unit}")


def ego_world_to_camera(R: np.ndarray, T: np.ndarray, path: Path, frames: np.ndarray) -> np.ndarray:
    """(n, 4, 4) ego poses from ego_R, ego_T (metres: P_cam = R P_world + T), checked rigid and in metres."""
    bad = np.flatnonzero(~np.array([_rotation_ok(r) for r in R])) if len(R) else np.zeros(0, int)
    if bad.size:
        raise HopeError(f"{path}: field 'ego_R' is not a rotation at frame {frames[bad[0]]}")
    out = np.tile(np.eye(4), (len(R), 1, 1))
    out[:, :3, :3], out[:, :3, 3] = R, T
    if len(R):
        check_camera_distance(R, T, f"{path}: field 'ego_T'", "metres")
    return out


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's start-of-frame header, None when none is found (a few header bytes read)."""
    i, n = 2, len(data)
    while i + 9 < n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        length = (data[i + 2] << 8) | data[i + 3]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            return (data[i + 7] << 8) | data[i + 8], (data[i + 5] << 8) | data[i + 6]
        i += 2 + length
    return None

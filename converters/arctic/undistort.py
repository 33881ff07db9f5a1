"""ARCTIC's egocentric frames made pinhole: decode, remap through the lens's undistortion maps, re-encode.

The head camera has lens distortion (egocam.dist.npy ``dist8``, OpenCV order k1, k2, p1, p2, k3, k4, k5, k6,
as ARCTIC's ``common/transforms.py`` distort_pts3d_all applies it); its frames are undistorted to a pinhole
image with the same intrinsics and size, so that ``camera_K`` describes the stored image. This is the
conversion's costliest per-frame work (a full decode, a remap and a JPEG encode of a 2800 x 2000 frame), so
the maps are built once per camera (K, dist8, size) in a process, not once per sequence.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from hope_data.checks import check_jpeg, decode_jpeg_strict
from hope_data.errors import HopeError

EGO_JPEG_QUALITY = 95  # an undistorted egocentric frame is re-encoded at this quality (as OpenTouch/MOW crops)
EGO_CROP_SCALE = 0.3  # scripts_data/crop_images.py EGO_IMAGE_SCALE: cropped_images/.../0 is the whole frame resized
EGO_UNDISTORTION = ("view 0: dist8 (OpenCV k1,k2,p1,p2,k3,k4,k5,k6) removed with cv2.initUndistortRectifyMap(K, "
                    "dist8, None, K) + cv2.remap (bilinear, black where the raw frame has no pixel); the new K is the "
                    f"egocam intrinsics unchanged, same image size; JPEG re-encoded at quality {EGO_JPEG_QUALITY}; "
                    "an all-zero dist8 keeps the JPEG bytes as released")
# maps by (K, dist8, size): a subject's sequences share the head camera; two full-size maps are ~70 MB
_MAPS: dict[tuple, tuple] = {}
_MAPS_KEPT = 2


def undistortion_maps(K: np.ndarray, dist8: np.ndarray, width: int, height: int) -> tuple[tuple, float]:
    """(fixed-point remap maps, fraction of stored pixels the raw frame does not cover) of one camera."""
    key = (np.asarray(K, np.float64).tobytes(), np.asarray(dist8, np.float64).tobytes(), width, height)
    if key not in _MAPS:
        import cv2

        mx, my = cv2.initUndistortRectifyMap(K, dist8, None, K, (width, height), cv2.CV_32FC1)
        outside = (mx < -0.5) | (mx > width - 0.5) | (my < -0.5) | (my > height - 0.5)
        fixed = cv2.convertMaps(mx, my, cv2.CV_16SC2)  # fixed-point maps: the fast remap
        while len(_MAPS) >= _MAPS_KEPT:
            _MAPS.pop(next(iter(_MAPS)))
        _MAPS[key] = (fixed, float(outside.mean()))
    return _MAPS[key]


def decode_colour(data: bytes, path: Path) -> np.ndarray:
    """A frame's JPEG decoded to BGR (EXIF orientation ignored, as the raw pixels the lens model describes);
    damaged entropy-coded data is refused (decode_jpeg_strict), not re-encoded as a grey-filled frame."""
    img, why = decode_jpeg_strict(data)
    if img is None or img.size == 0:
        raise HopeError(f"{path}: JPEG does not decode ({why})")
    return img


def undistort_jpeg(img: np.ndarray, maps: tuple, path: Path) -> bytes:
    """A decoded distorted frame remapped to the pinhole image and encoded at EGO_JPEG_QUALITY."""
    import cv2

    flat = cv2.remap(img, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    ok, buf = cv2.imencode(".jpg", flat, [cv2.IMWRITE_JPEG_QUALITY, EGO_JPEG_QUALITY])
    if not ok:
        raise HopeError(f"{path}: cannot encode the undistorted frame")
    return buf.tobytes()


class EgoUndistortion:
    """One sequence's egocentric frames made pinhole: the same K (or, for ARCTIC's cropped images,
    that K resized by 0.3) and the same size, through maps built once per camera and image size.

    Keeping K (rather than cv2.getOptimalNewCameraMatrix) keeps camera_K equal to ARCTIC's own
    intrinsics, so ARCTIC's undistorted 2-D projections (project2d with K_ego) land on the stored
    pixels, and the image keeps its size; with barrel distortion (k1 < 0) every stored pixel comes
    from the raw frame (the raw frame's outermost rim falls outside the stored one).
    """

    def __init__(self, K: np.ndarray, dist8: np.ndarray, full_size: tuple[int, int] | None = None):
        self.K, self.dist8 = np.asarray(K, np.float64), np.asarray(dist8, np.float64)
        self.identity = not np.any(self.dist8)
        self.full_size = full_size  # (width, height) of the full frame when the images are 0.3 resizes of it

    def stored_K(self, width: int, height: int, where: str) -> np.ndarray:
        """Intrinsics of a width x height frame (a cropped_images frame: the full frame's K resized)."""
        if self.full_size is None:
            return self.K
        W, H = self.full_size
        want = (int(W * EGO_CROP_SCALE), int(H * EGO_CROP_SCALE))
        if (width, height) != want:
            raise HopeError(f"{where}: cropped egocentric image is {width}x{height}, expected {want[0]}x{want[1]} "
                            f"(ARCTIC's {EGO_CROP_SCALE:g} resize of the {W}x{H} frame in misc.json image_size)")
        sx, sy = width / W, height / H
        # a whole-image resize moves pixel centres as u' = sx (u + 0.5) - 0.5
        A = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])
        return A @ self.K

    def apply(self, images: list[bytes], paths: list[Path]) -> tuple[list[bytes], np.ndarray, dict]:
        """(stored JPEGs, their K (3, 3), the record for the track meta); HopeError for a bad frame."""
        out, K, uncovered, size = [], self.K, 0.0, None
        as_released = self.identity and self.full_size is None  # a pinhole camera already: the bytes as released
        for data, path in zip(images, paths):
            why = check_jpeg(data, decode=as_released)  # the full decode below checks the others
            if why:
                raise HopeError(f"{path}: {why}")
            if as_released:
                out.append(data)
                continue
            img = decode_colour(data, path)
            height, width = img.shape[:2]
            if size is not None and (width, height) != size:
                raise HopeError(f"{path}: egocentric image is {width}x{height}, the sequence's first is "
                                f"{size[0]}x{size[1]}")
            size = (width, height)
            K = self.stored_K(width, height, str(path))
            if self.identity:
                out.append(data)
                continue
            maps, uncovered = undistortion_maps(K, self.dist8, width, height)
            out.append(undistort_jpeg(img, maps, path))
        record = {"dist8": [float(x) for x in self.dist8], "undistorted": not self.identity,
                  "camera_K": np.asarray(K, np.float64).round(6).tolist(),
                  "source_images": "full" if self.full_size is None else f"cropped ({EGO_CROP_SCALE:g} resize)"}
        if not self.identity:
            record.update({"method": "cv2.initUndistortRectifyMap + cv2.remap, new K = K",
                           "jpeg_quality": EGO_JPEG_QUALITY, "uncovered_fraction": round(uncovered, 6)})
        return out, np.asarray(K, np.float64), record

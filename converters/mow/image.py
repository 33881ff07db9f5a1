"""A MOW image as the store holds it (JPEG), and the intrinsics MOW's renderer implies for it."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from hope_data.checks import decode_jpeg_strict
from hope_data.errors import HopeError


def read_image(raw: Path, image_id: str) -> tuple[bytes, int, int, bool]:
    """(JPEG bytes, height, width, re-encoded?) of images/<image_id>.jpg; HopeError if it does not decode."""
    import cv2

    path = raw / "images" / f"{image_id}.jpg"
    if not path.is_file():
        raise HopeError(f"{path}: image is missing (poses.json field 'image_id')")
    data = path.read_bytes()
    is_jpeg = data[:3] == b"\xff\xd8\xff"
    if is_jpeg:  # libjpeg's warnings (damaged data) refuse the image, as check_jpeg does
        img, why = decode_jpeg_strict(data)
    else:
        img, why = (cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None), ""
    if img is None:
        reason = f": {why}" if why else ""
        raise HopeError(f"{path}: image does not decode (poses.json field 'image_id' {image_id!r}){reason}")
    if not is_jpeg:  # the store holds JPEG: a PNG saved as .jpg is re-encoded
        return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes(), img.shape[0], img.shape[1], True
    return data, img.shape[0], img.shape[1], False


def mow_intrinsics(height: int, width: int) -> np.ndarray:
    """MOW's renderer: K = [[1,0,.5],[0,1,.5]] on the image zero-padded (bottom/right) to a square of
    side L = max(H, W), i.e. f = L px and principal point (L/2, L/2) in the stored image (inferred)."""
    side = float(max(height, width))
    return np.array([[side, 0, side / 2], [0, side, side / 2], [0, 0, 1]], np.float32)

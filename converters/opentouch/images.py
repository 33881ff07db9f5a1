"""`--image-mode crop`: a square hand crop of every frame around its projected landmarks (the nearest
frame's box where a frame has none, the centred square where no frame has one), with its intrinsics."""
from __future__ import annotations

import numpy as np

from hope_data.errors import HopeError


def crop_box(points_px: np.ndarray, width: int, height: int, margin: float = 1.6, min_side: float = 48.0):
    """Square box (x0, y0, side) around 2-D points, widened by `margin`."""
    lo, hi = points_px.min(0), points_px.max(0)
    centre = 0.5 * (lo + hi)
    side = max(float((hi - lo).max()) * margin, min_side)
    return centre[0] - side / 2, centre[1] - side / 2, side


def crop_image(jpeg: bytes, box, size: int, where: str) -> bytes:
    import cv2

    from hope_data.checks import decode_jpeg_strict

    img, why = decode_jpeg_strict(jpeg)  # damaged data is refused, not cropped from a grey-filled frame
    if img is None:
        raise HopeError(f"{where}: JPEG does not decode ({why})")
    x0, y0, side = box
    s = size / side
    # pixel centres at integers in both images: u' = s (u - x0)
    m = np.array([[s, 0, -s * x0], [0, s, -s * y0]])
    out = cv2.warpAffine(img, m, (size, size), flags=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, 95])
    if not ok:
        raise HopeError(f"{where}: cannot encode the crop")
    return buf.tobytes()


def crop_intrinsics(K: np.ndarray, box, size: int) -> np.ndarray:
    x0, y0, side = box
    s = size / side
    out = K.astype(np.float64).copy()
    out[0, :] = s * (K[0, :] - x0 * K[2, :])
    out[1, :] = s * (K[1, :] - y0 * K[2, :])
    return out


def crop_frames(images, lm_cam, lm_ok, K, image_size, crop_size: int, where: str):
    """(the cropped JPEGs, their intrinsics (n, 3, 3) float32) of a clip's frames."""
    n = len(images)
    w, h = image_size
    boxes = [None] * n
    if lm_cam is not None and lm_ok.any():
        z = lm_cam[..., 2:3]
        px = np.concatenate([K[0, 0] * lm_cam[..., :1] / z + K[0, 2], K[1, 1] * lm_cam[..., 1:2] / z + K[1, 2]], -1)
        good = np.flatnonzero(lm_ok & (z[..., 0] > 0).all(1))
        for i in good:
            boxes[i] = crop_box(px[i], w, h)
        if good.size:
            nearest = good[np.abs(np.arange(n)[:, None] - good[None, :]).argmin(1)]
            boxes = [boxes[j] for j in nearest]
    default = ((w - min(w, h)) / 2, (h - min(w, h)) / 2, float(min(w, h)))
    boxes = [b if b is not None else default for b in boxes]
    out = [crop_image(images[i], boxes[i], crop_size, f"{where} field 'rgb_images_jpeg' frame {i}")
           for i in range(n)]
    ks = np.stack([crop_intrinsics(K, b, crop_size) for b in boxes]).astype(np.float32)
    return out, ks

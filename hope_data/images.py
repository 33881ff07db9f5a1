"""The one JPEG rule: stored JPEG bytes -> RGB uint8 frames at the model's input size, as training reads them.

Every path that hands a stored image to a model or to a user decodes here, so that a frame means the same
pixels everywhere: training (`hope_model.data.decode_frames`), feature extraction (`hope-features extract`),
the shard reader (`ClipStream(decode_images=True)`) and, for frames that come already decoded from a video,
hope-predict (`model_input_from_bgr`: the resize half of the rule).

The rule: OpenCV's decoder (`cv2.imdecode`, colour), a bilinear resize (`cv2.INTER_LINEAR`, the DINOv3
processor's) of the decoded image, then the channels reversed from OpenCV's BGR to RGB. A bilinear resize
treats each channel alone, so resizing before or after the channel swap gives the same pixels; a resize to
the image's own size leaves it unchanged.
"""
from __future__ import annotations

import numpy as np

from hope_data.errors import HopeError

MODEL_INPUT_SIZE = 224  # the frozen backbone's input (DINOv3 ViT-B/16 and the stand-in: 14 x 14 patches of 16 px)


def _height_width(size) -> tuple[int, int] | None:
    """`size` as (height, width): an int is a square, a pair is (height, width), None is none."""
    if size is None:
        return None
    if isinstance(size, (int, np.integer)):
        return int(size), int(size)
    height, width = size
    return int(height), int(width)


def resize_to_model_input(image: np.ndarray, size=MODEL_INPUT_SIZE) -> np.ndarray:
    """The resize of the rule on a decoded (H, W, 3) uint8 image, channel order kept (RGB in, RGB out);
    `size`: int (square) or (height, width); None or the image's own size leaves it as it is."""
    hw = _height_width(size)
    if hw is None or image.shape[:2] == hw:
        return image
    import cv2

    return cv2.resize(image, hw[::-1], interpolation=cv2.INTER_LINEAR)


def model_input_from_bgr(bgr: np.ndarray, size=MODEL_INPUT_SIZE) -> np.ndarray:
    """An already decoded OpenCV frame (H, W, 3) uint8 BGR -> (h, w, 3) uint8 RGB, resized by the rule.

    For frames that never were JPEG bytes (hope-predict reads a video); `size`: int (square), (height,
    width), or None to keep the frame's size."""
    return np.ascontiguousarray(resize_to_model_input(bgr, size)[:, :, ::-1])


def decode_jpeg(data, size=MODEL_INPUT_SIZE, *, where: str = "image") -> np.ndarray:
    """JPEG bytes -> (h, w, 3) uint8 RGB resized to `size` (int: square; (height, width); None: as stored).

    Bytes OpenCV cannot decode (none at all included) raise HopeError "<where> is not a decodable JPEG"."""
    import cv2

    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR) if len(data) else None
    if bgr is None:
        raise HopeError(f"{where} is not a decodable JPEG")
    return model_input_from_bgr(bgr, size)


def decode_jpegs(jpegs, size=MODEL_INPUT_SIZE, *, where: str = "image") -> np.ndarray:
    """Frames of JPEG bytes -> (N, h, w, 3) uint8 RGB by `decode_jpeg`; frame i that does not decode raises
    HopeError "<where>: frame i is not a decodable JPEG"."""
    hw = _height_width(size)
    if hw is None:
        raise HopeError(f"{where}: decode_jpegs needs a size (frames of different sizes cannot be stacked)")
    out = np.empty((len(jpegs), *hw, 3), dtype=np.uint8)
    for i, data in enumerate(jpegs):
        out[i] = decode_jpeg(data, hw, where=f"{where}: frame {i}")
    return out

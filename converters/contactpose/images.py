"""One camera's colour frames of a grasp: images_full/<camera>/color/frame%03d.png, re-encoded as the JPEGs the store
holds, in the orientation the release stores them (left and right transposed; camera_K describes that image).

A frame whose PNG is absent (a dropped frame) has no image (b""), the frame itself stays; a PNG that does not
decode, or has another size than the camera's stored image, costs the camera (its tracks are skipped and
reported). Cost: one PNG decode and one JPEG encode per camera-frame (shared by both hands' tracks), which is
nearly all of the converter's time on real data.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from converters.contactpose.release import color_image_name

JPEG_QUALITY = 95


@dataclass
class CameraImages:
    jpegs: list[bytes]  # one per frame; b"" where the PNG is absent
    missing: list[int] = field(default_factory=list)  # frames without a PNG
    extra: int = 0  # PNGs beyond the annotated frames (not read)
    problem: str | None = None  # why the camera cannot be used (its tracks are skipped)


def encode_png_as_jpeg(data: bytes, expect_size: tuple[int, int], where: Path) -> tuple[bytes | None, str | None]:
    """(JPEG bytes, None) or (None, why) for one PNG file's bytes; expect_size = (width, height)."""
    import cv2

    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)  # BGR, as the release's code reads it
    if img is None:
        return None, f"{where}: PNG does not decode"
    if (img.shape[1], img.shape[0]) != tuple(expect_size):
        return None, (f"{where}: image is {img.shape[1]}x{img.shape[0]}, expected {expect_size[0]}x{expect_size[1]} "
                      "for this camera's stored orientation")
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        return None, f"{where}: JPEG encoding failed"
    return buf.tobytes(), None


def read_camera_images(color_dir: Path, num_frames: int, expect_size: tuple[int, int]) -> CameraImages:
    """The camera's frames as JPEGs; CameraImages.problem says why the camera cannot be used (not raised: the
    other cameras of the grasp go on). The caller has checked that the folder exists."""
    import cv2

    cv2.setNumThreads(1)  # the conversion's workers are the parallelism
    names = {p.name for p in color_dir.iterdir()}
    out = CameraImages(jpegs=[])
    for f in range(num_frames):
        name = color_image_name(f)
        if name not in names:
            out.jpegs.append(b"")
            out.missing.append(f)
            continue
        jpeg, why = encode_png_as_jpeg((color_dir / name).read_bytes(), expect_size, color_dir / name)
        if why:
            return CameraImages(jpegs=[], problem=why)
        out.jpegs.append(jpeg)
    if len(out.missing) == num_frames:
        return CameraImages(jpegs=[], problem=f"{color_dir}: none of the {num_frames} annotated frames has a PNG")
    out.extra = len({n for n in names if n.endswith(".png")} - {color_image_name(f) for f in range(num_frames)})
    return out

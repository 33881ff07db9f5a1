"""ContactPose conversion: camera-frames (images) per second per core, against the floor of its image work.

One synthetic grasp in the release's layout (converters/contactpose/synth.py: 3 cameras, 960x540 PNGs, stored
rotated), converted by ``convert_unit`` (annotations, MANO fit, contact map transfer, every PNG decoded and
re-encoded as JPEG) in this process, single-threaded, CPU seconds. Two kinds of PNG: the writer's own (flat,
very compressible) and camera-like ones (a textured scene with sensor noise, about 1 MB each, as large as the
release's colour PNGs), which is what real data costs. Reference: ``cv2.imdecode`` + ``cv2.imencode`` of the same
PNGs alone, the floor any converter storing JPEGs pays. Runs in well under a minute.
"""
from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")  # per-core figures

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _camera_like(png: Path, seed: int) -> None:
    """Overwrite a PNG with a camera-like image of the same size: texture and sensor noise (poorly compressible)."""
    h, w = cv2.imread(str(png)).shape[:2]
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.float32) + rng.uniform(60, 180, 3).astype(np.float32)
    for cells, amp in ((6, 50.0), (24, 25.0), (96, 12.0)):  # smooth structure at three scales
        noise = rng.normal(0, amp, (max(2, cells * h // w), cells, 3)).astype(np.float32)
        img += cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC)
    img += rng.normal(0, 4.0, img.shape).astype(np.float32)  # sensor noise
    cv2.imwrite(str(png), np.clip(img, 0, 255).astype(np.uint8))


def _floor(pngs: list[Path]) -> float:
    """CPU seconds per PNG of decoding and re-encoding it alone."""
    from converters.contactpose.images import JPEG_QUALITY

    data = [p.read_bytes() for p in pngs]
    t0 = time.process_time()
    for d in data:
        img = cv2.imdecode(np.frombuffer(d, np.uint8), cv2.IMREAD_COLOR)
        cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    return (time.process_time() - t0) / len(data)


def run(quick: bool) -> list[dict]:
    from converters.contactpose import convert, synth
    from hope_data.synth.world import make_sequence, standin_dir

    cv2.setNumThreads(1)
    mano_dir = standin_dir()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        seq = make_sequence("sphere", "wrap", 24 if quick else 60, 0, mano_dir, num_cameras=3, render=False,
                            width=160, height=90)
        unit = synth.write(root, [seq], mano_dir=mano_dir, dropped_frame=-1)[0]["unit"]
        conv = convert.ContactPoseConverter(root, mano_dir, mano_fits=45)
        pngs = sorted((root / "contactpose_data" / unit).rglob("*.png"))
        for kind in ("writer PNGs", "camera-like PNGs"):
            if kind == "camera-like PNGs":
                for i, p in enumerate(pngs):
                    _camera_like(p, i)
            conv.convert_unit(unit)  # warm: MANO layer, object model cache, imports
            t0 = time.process_time()
            tracks = conv.convert_unit(unit)
            spent = time.process_time() - t0
            images = len({(t.camera, k) for t in tracks for k in range(len(t.images))})
            floor = _floor(pngs)
            kb = np.mean([p.stat().st_size for p in pngs]) / 1024
            rows.append({"name": f"convert_unit, {kind} ({kb:.0f} KB, 960x540)", "value": images / spent,
                         "unit": "images/s per core", "reference": 1.0 / floor, "ratio": (images / spent) * floor,
                         "target": 200})
    return rows


if __name__ == "__main__":
    for row in run(quick="--quick" in sys.argv):
        print(f"{row['name']:<52} {row['value']:7.1f} {row['unit']}  (decode + encode alone: "
              f"{row['reference']:.1f} images/s; converter at {row['ratio']:.0%} of that floor; "
              f"target {row['target']})")

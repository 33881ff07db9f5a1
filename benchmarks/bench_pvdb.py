"""PVDB lifting speed: projection + bilinear sampling per frame (one core), MANO forward and JPEG apart."""
from __future__ import annotations

import tempfile
import time

import numpy as np


def _best(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def run(quick: bool) -> list[dict]:
    import cv2
    import torch

    from converters import pvdb
    from hope_data.mano import get_layer, load_mano_arrays
    from hope_data.geometry import palmar_vertex_mask
    from hope_data.standin import write_standin_mano

    torch.set_num_threads(1)
    frames = 500 if quick else 4000
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as d:
        write_standin_mano(d)
        arrays = load_mano_arrays(d, "right")
        layer = get_layer(d, "right")
        palmar = np.flatnonzero(palmar_vertex_mask(arrays.v_template, arrays.faces))
        R = cv2.Rodrigues(np.array([2.0, 0.3, -0.2]))[0]
        cam = pvdb.PadCamera.from_extrinsics(np.diag([1400.0, 1400, 1]), R, np.array([0.0, 0.05, 0.6]))
        kpa = pvdb.pad_maps_padded(rng.uniform(0, 20, (frames, 105, 185)).astype(np.float32))
        go = torch.tensor(rng.normal(0, 0.5, (frames, 3)))
        hp = torch.tensor(rng.normal(0, 0.2, (frames, 45)))
        betas = torch.zeros(frames, 10, dtype=torch.float64)
        transl = torch.tensor(np.c_[np.zeros((frames, 2)), np.full(frames, 0.6)])
        with torch.no_grad():
            t_mano = _best(lambda: layer(go, hp, betas, transl), 2)
            verts = layer(go, hp, betas, transl).vertices.float().numpy()
        valid = np.ones(frames, bool)
        t_lift = _best(lambda: pvdb.lift_pressure(verts, cam, kpa, palmar, valid), 3)
        img = rng.integers(0, 255, (1080, 1920, 3), dtype=np.uint8)
        img = cv2.GaussianBlur(img, (0, 0), 3)
        jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
        n_img = 10 if quick else 40
        t_jpg = _best(lambda: [cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR) for _ in range(n_img)], 2)
        faces = np.asarray(arrays.faces)
        p, pv = pvdb.lift_pressure(verts[:50], cam, kpa[:50], palmar, valid[:50])
        t_back = _best(lambda: [pvdb.backproject_to_pad(verts[i], p[i], faces, cam, pv[i]) for i in range(50)], 2)
    return [
        {"name": "pvdb projection + bilinear sampling", "value": frames / t_lift, "unit": "frames/s/core",
         "target": 2000, "ratio": frames / t_lift / 2000},
        {"name": "MANO forward (separate)", "value": frames / t_mano, "unit": "frames/s/core"},
        {"name": "JPEG decode 1920x1080 (separate; the converter copies JPEG bytes)", "value": n_img / t_jpg,
         "unit": "images/s/core"},
        {"name": "back-projection to the pad (evaluation)", "value": 50 / t_back, "unit": "frames/s/core"},
    ]


if __name__ == "__main__":
    import sys

    for row in run("--quick" in sys.argv):
        extra = f"  (target {row['target']}, x{row['ratio']:.1f})" if "target" in row else ""
        print(f"{row['name']:<70} {row['value']:>12.1f} {row['unit']}{extra}")

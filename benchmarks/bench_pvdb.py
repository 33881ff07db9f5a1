"""PVDB conversion kernels per frame (one core): the sampling lift, the fit lift, the splat used by
hope-eval and the round-trip ceiling, four-view fusion, the JPEG check; MANO forward and JPEG decode apart."""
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

    from converters.pvdb import convert as pvdb
    from hope_data import pad as pad_geometry
    from hope_data.mano import get_layer, load_mano_arrays, palm_side
    from hope_data.standin import write_standin_mano

    torch.set_num_threads(1)
    frames = 500 if quick else 4000
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as d:
        write_standin_mano(d)
        arrays = load_mano_arrays(d, "right")
        layer = get_layer(d, "right")
        palmar = np.flatnonzero(palm_side(arrays).palmar)
        R = cv2.Rodrigues(np.array([2.0, 0.3, -0.2]))[0]
        cam = pad_geometry.PadCamera.from_extrinsics(np.diag([1400.0, 1400, 1]), R, np.array([0.0, 0.05, 0.6]))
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
        t_back = _best(lambda: [pad_geometry.backproject_to_pad(verts[i], p[i], faces, cam, pv[i]) for i in range(50)], 2)
        # a flat hand lying on the pad (pad coordinates directly), so that the fit has sensels to fit
        mask = np.zeros(778, bool)
        mask[palmar] = True
        v = arrays.v_template - arrays.v_template.mean(0)
        n_fit = 20 if quick else 100
        pads = [np.stack([52 + v[:, 1] / 0.00128 + rng.normal(0, 0.3), 92 + v[:, 0] / 0.00127 + rng.normal(0, 0.3),
                          v[:, 2] - v[:, 2].min()], 1) for _ in range(n_fit)]
        maps = rng.uniform(0, 20, (n_fit, 105, 185))
        t_weights = _best(lambda: [pad_geometry.pad_splat_weights(q, faces, mask) for q in pads], 2)
        weights = [pad_geometry.pad_splat_weights(q, faces, mask) for q in pads]
        t_fit = _best(lambda: [pvdb.fit_from_weights(*w, m) for w, m in zip(weights, maps)], 2)
        # four noisy views of every frame, fused in the world frame
        n_fuse = 100 if quick else 500
        world = layer(go[:n_fuse], hp[:n_fuse], betas[:n_fuse], transl[:n_fuse]).vertices.detach().numpy()
        noise = rng.normal(0, 0.004, (4, n_fuse, 1, 3))
        views = world[None] + noise
        ones = np.ones((4, n_fuse), bool)
        args = (np.repeat(go[None, :n_fuse].numpy(), 4, 0), np.repeat(hp[None, :n_fuse].numpy(), 4, 0),
                np.zeros((4, n_fuse, 10)), np.repeat(transl[None, :n_fuse].numpy(), 4, 0) + noise[:, :, 0])
        t_fuse = _best(lambda: pvdb.fuse_views(*args, ones, views, lambda b: np.zeros((*np.shape(b)[:-1], 3)), 30.0), 2)
        t_check = _best(lambda: [pvdb.jpeg_problem(jpg) for _ in range(n_img)], 2)
    return [
        {"name": "pvdb projection + bilinear sampling", "value": frames / t_lift, "unit": "frames/s/core",
         "target": 2000, "ratio": frames / t_lift / 2000},
        {"name": "MANO forward (separate)", "value": frames / t_mano, "unit": "frames/s/core"},
        {"name": "JPEG decode 1920x1080 (separate; the converter copies JPEG bytes)", "value": n_img / t_jpg,
         "unit": "images/s/core"},
        {"name": "back-projection to the pad (evaluation)", "value": 50 / t_back, "unit": "frames/s/core"},
        {"name": "splat weights of a hand on the pad (ceiling, fit, evaluation)", "value": n_fit / t_weights,
         "unit": "frames/s/core"},
        {"name": "fit lift: sparse least squares from the weights", "value": n_fit / t_fit, "unit": "frames/s/core"},
        {"name": "fusion of 4 views (medoid, rotations averaged)", "value": n_fuse / t_fuse, "unit": "frames/s/core"},
        {"name": "JPEG check 1920x1080 (markers + 1/8-scale decode)", "value": n_img / t_check, "unit": "images/s/core"},
    ]


if __name__ == "__main__":
    import sys

    for row in run("--quick" in sys.argv):
        extra = f"  (target {row['target']}, x{row['ratio']:.1f})" if "target" in row else ""
        print(f"{row['name']:<70} {row['value']:>12.1f} {row['unit']}{extra}")

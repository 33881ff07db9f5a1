"""Does a frame's colour at each vertex's projected pixel say more about contact than the pose does?
A probe on the demo's stores, not a model.

The synthetic renderer blanches loaded skin, so a visible contact vertex should look paler than the
rest of its hand. For every labelled frame this takes, per vertex, the CIE Lab colour around its
projected pixel (3x3 and 9x9 box means, minus the median over the hand's projected vertices in that
frame, so that the skin tone cancels), its depth against the hand's median depth and whether it
projects inside the frame. Two small MLPs per source are then fitted on the same rows: one on pose
evidence only (the nearest training pose's contact label as in bench_pose_lookup, the training
labels' per-vertex log-odds, the vertex's rest and posed hand-local position), one on that and the
colour features. Each is scored by vertex F1 on sequences it was not fitted on: the sequences of
a source are split into FOLDS groups, and each group is predicted by MLPs fitted on the others
(the nearest-pose feature of a fitting row ignores its own sequence, so that it is as good as a held-out one).

The difference between the two rows is what the pixels add that the pose does not, to a learner that
is told where each vertex lands in the image (VertexFormer's cross-attention has to learn that too).
Builds the demo's world (`hope_apps.demo`, without image features) unless --stores names a demo
output's `stores/` folder; `--quick` uses the demo's tiny size. On the demo's stores it takes about
14 minutes on 2 cores (the colour sampling and 32 MLP fits).
"""
from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import bench_pose_lookup as pose_lookup  # noqa: E402
from hope_data.metrics import precision_recall_f1  # noqa: E402

SOURCES = pose_lookup.SOURCES
FOLDS = 4
BLUR_SIZES = (3, 9)
COLOUR_FEATURES = 3 * len(BLUR_SIZES) + 2


def pixel_colours(rgb: np.ndarray, verts_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H,W,3) uint8 RGB, (V,3) camera-frame vertices (m), (3,3) intrinsics -> (V, COLOUR_FEATURES):
    Lab (each channel /255) box means around each vertex's pixel, bilinear, minus their median over
    the vertices inside the frame; depth minus the median depth (x50, about 2 cm per unit); inside flag."""
    import cv2

    h, w = rgb.shape[:2]
    lab = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2Lab).astype(np.float32) / 255.0
    uvw = np.asarray(verts_cam, np.float64) @ np.asarray(K, np.float64).T
    z = uvw[:, 2]
    ahead = z > 1e-6
    u = np.where(ahead, uvw[:, 0] / np.where(ahead, z, 1), -1)
    v = np.where(ahead, uvw[:, 1] / np.where(ahead, z, 1), -1)
    inside = ahead & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    map_x, map_y = np.clip(u, 0, w - 1).astype(np.float32)[None], np.clip(v, 0, h - 1).astype(np.float32)[None]
    parts = []
    for k in BLUR_SIZES:
        sampled = cv2.remap(cv2.blur(lab, (k, k)), map_x, map_y, cv2.INTER_LINEAR)[0]
        parts.append(sampled - (np.median(sampled[inside], 0) if inside.any() else 0))
    depth = (z - np.median(z)) * 50
    return np.concatenate(parts + [depth[:, None], inside[:, None]], 1).astype(np.float32)


def track_colours(store, track, mano_dir) -> np.ndarray:
    """(frames, 778, COLOUR_FEATURES) of one track, from its stored frames, camera_K and MANO inputs."""
    import cv2
    import torch

    from hope_data.mano import get_layer

    a, b = track.start, track.start + track.length
    arrays = {k: torch.from_numpy(store.read(k, a, b)).float()
              for k in ("mano_global_orient", "mano_hand_pose", "mano_betas", "mano_transl")}
    with torch.no_grad():
        verts = get_layer(mano_dir, track.side)(arrays["mano_global_orient"], arrays["mano_hand_pose"],
                                                arrays["mano_betas"], arrays["mano_transl"]).vertices.numpy()
    K = store.read("camera_K", a, b)
    out = np.zeros((track.length, verts.shape[1], COLOUR_FEATURES), np.float32)
    for i, jpeg in enumerate(store.images(a, b)):
        bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise RuntimeError(f"{store.path}: frame {a + i} does not decode")
        out[i] = pixel_colours(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), verts[i], K[i])
    return out


def source_rows(store, poser, mano_dir) -> dict:
    """bench_pose_lookup's frames of both splits, with the colour features in the same track order."""
    frames = [pose_lookup._frames(store, poser, split) for split in ("train", "test")]
    frames = [f for f in frames if f]
    rows = {k: np.concatenate([f[k] for f in frames]) for k in frames[0]}
    rows["colour"] = np.concatenate([track_colours(store, t, mano_dir) for split in ("train", "test")
                                     for t in store.tracks if t.split == split])
    return rows


def features(rows: dict, lookup: np.ndarray, prior: np.ndarray, rest: np.ndarray, colour: bool) -> np.ndarray:
    n, v = rows["contact"].shape
    parts = [lookup[..., None].astype(np.float32), np.broadcast_to(prior[None, :, None], (n, v, 1)),
             np.broadcast_to(rest[None], (n, v, 3)), rows["x"].reshape(n, v, 3)]
    if colour:
        parts.append(rows["colour"])
    return np.concatenate(parts, -1).reshape(n * v, -1)


def fit_predict(x_fit, y_fit, x_query, seed: int, steps: int) -> np.ndarray:
    """A 2x64 GELU MLP under plain BCE on standardised inputs -> query probabilities >= 0.5."""
    import torch

    torch.manual_seed(seed)
    mu, sd = x_fit.mean(0), x_fit.std(0) + 1e-6
    xf, xq = torch.from_numpy((x_fit - mu) / sd).float(), torch.from_numpy((x_query - mu) / sd).float()
    yf = torch.from_numpy(y_fit).float()
    net = torch.nn.Sequential(torch.nn.Linear(xf.shape[1], 64), torch.nn.GELU(), torch.nn.Linear(64, 64),
                              torch.nn.GELU(), torch.nn.Linear(64, 1))
    opt = torch.optim.Adam(net.parameters(), 3e-3)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        idx = torch.randint(0, len(xf), (4096,), generator=gen)
        loss = torch.nn.functional.binary_cross_entropy_with_logits(net(xf[idx]).squeeze(-1), yf[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        return (net(xq).squeeze(-1) >= 0).numpy()


def probe_source(rows: dict, rest: np.ndarray, folds: int = FOLDS, steps: int = 1500, seed: int = 0) -> dict:
    """{"pose": (tp, fp, fn), "pose+colour": (tp, fp, fn)} over every labelled vertex, each sequence
    predicted by MLPs fitted on the other folds' sequences."""
    sequences = np.unique(rows["sequence"])
    group = {s: i % folds for i, s in enumerate(np.random.default_rng(seed).permutation(sequences))}
    fold_of = np.array([group[s] for s in rows["sequence"]])
    counts = {"pose": np.zeros(3, np.int64), "pose+colour": np.zeros(3, np.int64)}
    for k in range(min(folds, len(sequences))):
        fit = {key: value[fold_of != k] for key, value in rows.items()}
        query = {key: value[fold_of == k] for key, value in rows.items()}
        prior = np.log((fit["contact"] & fit["valid"]).sum(0) + 1.0) - np.log((~fit["contact"] & fit["valid"]).sum(0) + 1.0)
        lookup_fit = pose_lookup.nearest_pose_labels(fit, fit, leave_sequence_out=True)[0]
        lookup_query = pose_lookup.nearest_pose_labels(fit, query)[0]
        m_fit, m_query = fit["valid"].reshape(-1), query["valid"].reshape(-1)
        y_fit, y_query = fit["contact"].reshape(-1)[m_fit], query["contact"].reshape(-1)[m_query]
        for name, colour in (("pose", False), ("pose+colour", True)):
            pred = fit_predict(features(fit, lookup_fit, prior, rest, colour)[m_fit], y_fit,
                               features(query, lookup_query, prior, rest, colour)[m_query], seed, steps)
            counts[name] += [(pred & y_query).sum(), (pred & ~y_query).sum(), (~pred & y_query).sum()]
    return counts


def f1(counts) -> float:
    return precision_recall_f1(*(float(c) for c in counts))["f1"]


def probe(stores: Path, mano_dir: Path, steps: int = 1500) -> dict:
    from hope_data.store import open_store
    from hope_model.data import HandPoser

    poser = HandPoser(mano_dir)
    rest = poser.canonical_vertices().numpy()
    out, pooled = {}, {"pose": np.zeros(3, np.int64), "pose+colour": np.zeros(3, np.int64)}
    for source in SOURCES:
        path = stores / source
        if not path.exists():
            continue
        counts = probe_source(source_rows(open_store(path), poser, mano_dir), rest, steps=steps)
        out[source] = {name: f1(c) for name, c in counts.items()}
        for name in pooled:
            pooled[name] += counts[name]
        print(f"[bench_image_cue] {source}: {json.dumps(out[source])}", flush=True)
    out["pooled"] = {name: f1(c) for name, c in pooled.items()}
    return out


def run(quick: bool = False, stores: Path | None = None, mano_dir: Path | None = None) -> list[dict]:
    with tempfile.TemporaryDirectory() as tmp:
        if stores is None:
            stores, mano_dir = pose_lookup.build_stores(Path(tmp), quick)
        result = probe(Path(stores), Path(mano_dir), steps=300 if quick else 1500)
    rows = []
    for source, r in result.items():
        for name, value in r.items():
            rows.append({"name": f"contact F1 from {name}, {source}, sequences held out ({FOLDS} folds)",
                         "value": value, "unit": "F1"})
    return rows


def main() -> None:
    pose_lookup.demo_stores_main(run, __doc__)


if __name__ == "__main__":
    main()

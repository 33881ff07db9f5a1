"""How much of each source's contact does the hand's pose alone fix? A lookup, not a model.

For every labelled test frame of the demo's stores, take the training frame of the same source whose
posed hand-local vertices are nearest (sum of squared distances; a hand of the other side is
compared as its mirror image in x) and copy its contact labels. Scored like hope-eval: vertex F1
pooled over every contact-labelled (frame, vertex) of the test split. The same lookup on the
training split, leaving out the query's own sequence, shows how stable that figure is. It uses no
image, no motion and no camera frame, so it says what the pose determines given this many training
sequences, which is what VertexFormer's contact has to beat (docs/training.md).

Builds the demo's world (`hope_apps.demo`, without image features) unless --stores names a demo
output's `stores/` folder; `--quick` uses the demo's tiny size.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hope_apps.demo import load_config  # noqa: E402
from hope_data.metrics import precision_recall_f1  # noqa: E402

SOURCES = load_config().names  # the demo's sources, in its order (configs/demo.yaml)


def _frames(store, poser, split: str) -> dict[str, np.ndarray]:
    """Posed hand-local vertices (N, 2334), contact, contact_valid, is_left and sequence per frame."""
    import torch

    from hope_model.data import hand_input_arrays

    names = hand_input_arrays(store, str(store.path))
    cols = {k: [] for k in ("x", "contact", "valid", "left", "sequence")}
    for t in store.tracks:
        if t.split != split:
            continue
        a, b = t.start, t.start + t.length
        hand_pose = torch.from_numpy(store.read(names["mano_hand_pose"], a, b)).float()[None]
        betas = torch.from_numpy(store.read(names["mano_betas"], a, b)).float()[None]
        with torch.no_grad():
            verts = poser(hand_pose, betas, torch.tensor([t.side == "left"]))[0].numpy()
        valid = store.read("contact_valid", a, b).astype(bool) & store.read(names["mano_valid"], a, b).astype(bool)[:, None]
        cols["x"].append(verts.reshape(t.length, -1))
        cols["contact"].append(store.read("contact", a, b).astype(bool))
        cols["valid"].append(valid)
        cols["left"].append(np.full(t.length, t.side == "left"))
        cols["sequence"].append(np.full(t.length, t.sequence))
    return {k: np.concatenate(v) for k, v in cols.items()} if cols["x"] else {}


def nearest_pose_labels(train: dict, query: dict, leave_sequence_out: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(labels (N, V) bool, found (N,) bool): each labelled query frame gets the contact of the training
    frame whose posed vertices are nearest (a hand of the other side compared as its mirror in x);
    found is False for a query frame without labels or without any candidate (labels all False)."""
    keep = train["valid"].any(1)  # a frame without labels has none to give
    x_train, c_train = train["x"][keep], train["contact"][keep]
    left_train, seq_train = train["left"][keep], train["sequence"][keep]
    mirror = np.tile(np.array([-1.0, 1.0, 1.0], np.float32), x_train.shape[1] // 3)
    sq_train = (x_train ** 2).sum(1)
    labels = np.zeros(query["contact"].shape, bool)
    found = np.zeros(len(labels), bool)
    for i in np.flatnonzero(query["valid"].any(1)):
        q = query["x"][i]
        same = left_train == query["left"][i]
        d = sq_train + (q ** 2).sum() - 2 * np.where(same, x_train @ q, x_train @ (q * mirror))
        if leave_sequence_out:
            d = np.where(seq_train == query["sequence"][i], np.inf, d)
        if np.isfinite(d).any():
            labels[i], found[i] = c_train[int(np.argmin(d))], True
    return labels, found


def lookup_counts(train: dict, query: dict, leave_sequence_out: bool = False) -> np.ndarray:
    """(tp, fp, fn) of the nearest-training-pose labels over the query's labelled vertices."""
    labels, found = nearest_pose_labels(train, query, leave_sequence_out)
    valid = query["valid"] & found[:, None]
    pred, truth = labels & valid, query["contact"] & valid
    return np.array([(pred & truth).sum(), (pred & ~truth).sum(), (~pred & truth).sum()], np.int64)


def f1(counts) -> float:
    return precision_recall_f1(*(float(c) for c in counts))["f1"]  # hope-eval's pooled vertex F1


def build_stores(root: Path, quick: bool) -> tuple[Path, Path]:
    from hope_apps import demo
    from hope_data.standin import write_standin_mano

    size = replace(demo.load_config().sizes["tiny" if quick else "check"], use_rgb=False)
    mano_dir = root / "mano"
    write_standin_mano(mano_dir)
    timer = demo.Timer()
    for k, source in enumerate(SOURCES):
        result, _ = demo.build_source(source, root, size, mano_dir, k, timer)  # the demo's seeds (seed 0)
        if not result.ok:
            raise RuntimeError(f"{source}: {result.error}")
    return root / "stores", mano_dir


def lookup(stores: Path, mano_dir: Path) -> dict:
    from hope_data.store import open_store
    from hope_model.data import HandPoser

    poser = HandPoser(mano_dir)
    out, pooled_test, pooled_loso = {}, np.zeros(3, np.int64), np.zeros(3, np.int64)
    for source in SOURCES:
        store = open_store(stores / source)
        train, test = _frames(store, poser, "train"), _frames(store, poser, "test")
        if not train or not test:
            continue
        sub = {k: v[::3] for k, v in train.items()}  # every third training frame as a query
        t, s = lookup_counts(train, test), lookup_counts(train, sub, leave_sequence_out=True)
        pooled_test += t
        pooled_loso += s
        out[source] = {"test_f1": f1(t), "train_leave_sequence_out_f1": f1(s)}
    out["pooled"] = {"test_f1": f1(pooled_test), "train_leave_sequence_out_f1": f1(pooled_loso)}
    return out


def run(quick: bool = False, stores: Path | None = None, mano_dir: Path | None = None) -> list[dict]:
    with tempfile.TemporaryDirectory() as tmp:
        if stores is None:
            stores, mano_dir = build_stores(Path(tmp), quick)
        result = lookup(Path(stores), Path(mano_dir))
    rows = []
    for source, r in result.items():
        rows.append({"name": f"nearest-pose contact F1, {source} test", "value": r["test_f1"], "unit": "F1"})
        rows.append({"name": f"nearest-pose contact F1, {source} train (own sequence left out)",
                     "value": r["train_leave_sequence_out_f1"], "unit": "F1"})
    return rows


def demo_stores_main(run_on_stores, description: str) -> None:
    """The command line of a benchmark on the demo's stores: run(quick, stores, mano_dir) -> rows."""
    ap = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--stores", type=Path, help="a demo output's stores/ folder (default: build the demo's world)")
    ap.add_argument("--mano-dir", type=Path, help="the stand-in hand those stores were made with (default: STORES/../mano)")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    mano_dir = args.mano_dir or (args.stores.parent / "mano" if args.stores else None)
    for row in run_on_stores(args.quick, args.stores, mano_dir):
        print(json.dumps(row))


def main() -> None:
    demo_stores_main(run, __doc__)


if __name__ == "__main__":
    main()

"""MOW conversion: seconds per entry (one image, one object model), against HACO's labelling path.

Reference: HACO's geometric path for the same entry: the same model reading and MANO hand, then
trimesh ``ProximityQuery.on_surface`` of the 778 hand vertices on the placed object (float32).
Ours: the whole ``convert_unit`` (also the image decode, the exact clamped distances and the frame
fields). Objects: the synthetic fixture's models and a ~20k-face sphere model (MOW's models are
scanned/CAD meshes of unknown size). CPU seconds of this process, single-threaded.
"""
from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")  # per-core figures

import numpy as np  # noqa: E402
import trimesh  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _fixture(root: Path, n: int, big_model: bool):
    from converters.synth_datasets import make_sequences
    from hope_data.synth.world import standin_dir
    from converters.mow import synth as writer

    seqs = make_sequences("mow", n, 1, 3, standin_dir(), render=False, width=320, height=240)
    if big_model:  # swap every object for a dense sphere of the same size
        for s in seqs:
            p = s.parts[0]
            r = float(np.linalg.norm(p.vertices - p.vertices.mean(0), axis=1).max())
            sphere = trimesh.creation.icosphere(5, radius=r)
            p.vertices, p.faces = np.asarray(sphere.vertices) + p.vertices.mean(0), np.asarray(sphere.faces)
    writer.write(root, seqs, mano_dir=standin_dir())
    return standin_dir()


def run(quick: bool) -> list[dict]:
    from converters.mow import convert as mow

    rows = []
    n = 2 if quick else 6
    for big in (False, True):
        with tempfile.TemporaryDirectory() as tmp:
            root = Path(tmp)
            mano_dir = _fixture(root, n, big)
            conv = mow.MOWConverter(root, mano_dir)
            units = conv.units()
            list(conv.convert_unit(units[0]))  # warm caches (MANO layer, JSON)
            t0 = time.process_time()
            for u in units:
                list(conv.convert_unit(u))
            ours = (time.process_time() - t0) / len(units)
            t0 = time.process_time()
            for u in units:  # HACO's labelling alone, on our rebuilt meshes
                entry = mow.parse_entry(mow.read_poses(root / "poses.json")[conv._unit_index()[u]], 0, "bench")
                v, f, _ = mow.object_rest_mesh(root, entry.obj_instance, False)
                hand = mow.mow_hand(entry, mano_dir).vertices
                mesh = trimesh.Trimesh(mow.place(v, entry.R, entry.t, entry.s), f)
                trimesh.proximity.ProximityQuery(mesh).on_surface(hand.astype(np.float32))
            ref = (time.process_time() - t0) / len(units)
            faces = len(trimesh.load(next((root / "models").iterdir()), process=False, force="mesh").faces)
            rows.append({"name": f"convert_unit per entry, {faces}-face model", "value": ours, "unit": "s",
                         "reference": ref, "ratio": ref / ours})
    return rows


if __name__ == "__main__":
    for row in run(quick="--quick" in sys.argv):
        ref = f"  (HACO on_surface path {row['reference']:.4f} s, ratio {row['ratio']:.2f})" if "reference" in row else ""
        print(f"{row['name']:<45} {row['value']:.4f} {row['unit']}{ref}")

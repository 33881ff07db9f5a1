"""Synthetic world speed on one core: scene generation (grasp solve, MANO, physics labels), rendering,
and the issue's budget: four sources x 2 sequences x 30 frames at 640x480, written, in under 30 s.

Frames/s counts sequence frames (one time step, all its cameras). Every registered source's writer
(converters.registry) is timed; the budget counts the issue's four (BUDGET_SOURCES). A source whose
writer cannot be imported is reported as skipped.
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from converters.registry import NAMES
from converters.registry import source as registered

BUDGET_SOURCES = ("opentouch", "pvdb", "dexycb", "arctic")  # the four sources the budget names
BUDGET_S = 30.0


def _writer(source: str):
    try:
        return registered(source).synth
    except ModuleNotFoundError:
        return None


def time_writers(tmp: Path, mano_dir: Path, n_seq: int, frames: int) -> tuple[list[dict], float, float, list[str]]:
    """Every registered source's make + render + write: (rows, the budget sources' wall and CPU seconds, the
    sources without a writer). The budget's four render at the issue's 640x480, the others at hope-synth's size."""
    import inspect

    from converters import synth_datasets
    from converters.synthesize import render_size

    rows, total, total_cpu, missing = [], 0.0, 0.0, [s for s in BUDGET_SOURCES if s not in NAMES]
    for source in NAMES:
        module = _writer(source)
        if module is None:
            missing.append(source)
            continue
        width, height = (640, 480) if source in BUDGET_SOURCES else render_size(source, module, None, None)
        out = tmp / source
        t0, c0 = time.perf_counter(), time.process_time()
        seqs = synth_datasets.make_sequences(source, n_seq, frames, 0, mano_dir, width=width, height=height)
        t_make = time.perf_counter() - t0
        kwargs = {"mano_dir": mano_dir} if "mano_dir" in inspect.signature(module.write).parameters else {}
        module.write(out, seqs, **kwargs)
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        n_frames = sum(s.num_frames for s in seqs)
        n_images = sum(len(c.images) for s in seqs for c in s.cameras)
        rows.append({"name": f"{source}: make + render + write ({n_images} images)", "value": n_frames / dt,
                     "unit": "frames/s", "reference": f"{t_make:.1f} s of {dt:.1f} s in make_sequences"})
        if source in BUDGET_SOURCES:
            total += dt
            total_cpu += cpu
    return rows, total, total_cpu, missing


def run(quick: bool) -> list[dict]:
    import torch

    from hope_data import mesh_rasterizer as raster
    from hope_data.standin import write_standin_mano
    from hope_data.synth import appearance as rnd
    from hope_data.synth import world

    torch.set_num_threads(1)
    n_seq, frames = (1, 10) if quick else (2, 30)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        mano_dir = Path(tmp) / "mano"
        write_standin_mano(mano_dir)
        world.make_sequence("box", "wrap", 2, 0, mano_dir, render=False)  # warm caches (rig, layer)

        t0 = time.perf_counter()
        seqs = [world.make_sequence(k, g, frames, 1, mano_dir, render=False)
                for k, g in (("box", "wrap"), ("pad", "fingertip_press"), ("cylinder", "pinch"))]
        dt = time.perf_counter() - t0
        rows.append({"name": "scene generation, no render (3 kinds)", "value": len(seqs) * frames / dt, "unit": "frames/s"})

        seq = world.make_sequence("articulated_box", "palm_press", frames, 2, mano_dir, render=False, two_hands=True)
        rig = world.hand_rig(str(mano_dir), "right")
        K = raster.intrinsics(640, 480, 55.0)
        w2c = raster.look_at(seq.hand.vertices[0].mean(0) + [0.25, -0.25, 0.3], seq.hand.vertices[0].mean(0))
        bg = rnd.procedural_background(0, 640, 480)
        colors = raster.shade(np.tile(rnd.SKIN_TONES_RGB[1], (778, 1)), rig.posed_normals(seq.hand.vertices[0]), np.ones(3))
        reps = 10 if quick else 40
        t0 = time.perf_counter()
        for i in range(reps):
            img = raster.render_mesh(seq.hand.vertices[i % frames], rig.outward_faces, colors, K, w2c, 640, 480, bg, True)
        t_render = (time.perf_counter() - t0) / reps
        t0 = time.perf_counter()
        for _ in range(reps):
            raster.encode_jpeg(img)
        t_jpeg = (time.perf_counter() - t0) / reps
        rows.append({"name": "render_mesh, hand only, 640x480", "value": t_render * 1000, "unit": "ms/image", "target": 40.0})
        rows.append({"name": "JPEG encode 640x480 q90", "value": t_jpeg * 1000, "unit": "ms/image"})

        writers, total, total_cpu, missing = time_writers(Path(tmp), mano_dir, n_seq, frames)
        rows += writers
        if not set(missing) & set(BUDGET_SOURCES):
            rows.append({"name": f"{'/'.join(BUDGET_SOURCES)} x {n_seq} seq x {frames} frames, total", "value": total,
                         "unit": "s", "target": BUDGET_S if not quick else None,
                         "reference": f"{total_cpu:.1f} s CPU time (wall time counts other processes' load)",
                         "ratio": total / BUDGET_S if not quick else None})
        for source in missing:
            rows.append({"name": f"{source} writer", "value": "skipped (not in this release)", "unit": ""})
    return rows


if __name__ == "__main__":
    import sys

    for row in run(quick="--quick" in sys.argv):
        extra = "  ".join(f"{k}={row[k]}" for k in ("reference", "target", "ratio") if row.get(k) is not None)
        value = f"{row['value']:.3g}" if isinstance(row["value"], float) else row["value"]
        print(f"{row['name']:60s} {value:>10} {row['unit']:10s} {extra}")

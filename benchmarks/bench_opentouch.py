"""OpenTouch converter speed: taxel lifting alone (one core), a synthetic scene end to end, and peak
memory against the number of clips (each clip is one unit; memory must not grow with the count).

Runs on a generated stand-in hand (not MANO) and the project's OpenTouch fixture writer.
"""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

_MEMORY_CHILD = r"""
import json, resource, sys, tempfile
from pathlib import Path
from converters.opentouch.convert import OpenTouchConverter
from converters.conversion import run_conversion
raw, mano = Path(sys.argv[1]), Path(sys.argv[2])
conv = OpenTouchConverter(raw, mano_dir=mano, layout=raw / "assets/handLayoutNewest_meshid.json",
                          subdiv_mesh=raw / "assets/mano_right_neutral_subdiv.obj")
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
with tempfile.TemporaryDirectory() as out:
    rep = run_conversion(conv, Path(out) / "store", progress=False)
after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"clips": rep.units_converted, "frames": rep.frames, "growth_kb": after - before, "peak_kb": after}))
"""


def _world(tmp: Path, mano_dir: Path, clips: int, frames: int, tag: str) -> dict:
    from converters.opentouch.synth import press_sequence, write

    seqs = [press_sequence(mano_dir, frames=frames, seed=i, seq_id=f"{tag}{i}", width=640, height=480)
            for i in range(clips)]
    return write(tmp / tag, seqs, mano_dir=mano_dir, scenes=("fablab_ml_p1",), mismatched_lengths=False,
                 unlabelled_clip=False, timestamp_join_row=False)


def run(quick: bool) -> list[dict]:
    import torch

    from converters.opentouch.convert import OpenTouchConverter
    from converters.conversion import run_conversion
    from hope_data.standin import write_standin_mano

    torch.set_num_threads(1)
    rows = []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        mano_dir = tmp / "mano"
        write_standin_mano(mano_dir)
        frames = 30 if quick else 120
        info = _world(tmp, mano_dir, 2 if quick else 4, frames, "scene")
        t0 = time.perf_counter()
        conv = OpenTouchConverter(info["raw"], mano_dir=mano_dir, layout=info["layout"], subdiv_mesh=info["subdiv_mesh"])
        rows.append({"name": "opentouch: bridge + smoothing operator setup", "value": time.perf_counter() - t0,
                     "unit": "s"})

        # Lifting alone: relative pressure of (T, 256) taxels -> (T, 778) vertices, one core.
        rng = np.random.default_rng(0)
        t = 2000 if quick else 20000
        raw = np.where(rng.random((t, 256)) < 0.2, rng.uniform(0, 3072, (t, 256)), 3072.0)
        q, ok, meta = conv.taxel_pressure(raw, "bench")
        mask = meta["_mask"]
        conv.lifter.lift(q[:10], mask)  # operator built and cached outside the timing
        best = np.inf
        for _ in range(3):
            t0 = time.perf_counter()
            conv.lifter.lift(q, mask)
            best = min(best, time.perf_counter() - t0)
        lift_fps = t / best
        rows.append({"name": "opentouch: lifting alone (sparse S^K A product), 1 core", "value": lift_fps,
                     "unit": "frames/s", "target": 5000.0, "ratio": lift_fps / 5000.0})
        t0 = time.perf_counter()
        conv.taxel_pressure(raw, "bench")
        rows.append({"name": "opentouch: raw -> relative taxel pressure", "value": t / (time.perf_counter() - t0),
                     "unit": "frames/s"})

        # A whole synthetic scene, end to end (read HDF5, lift, full-mode JPEG bytes, zarr write).
        t0 = time.perf_counter()
        rep = run_conversion(conv, tmp / "store", progress=False)
        wall = time.perf_counter() - t0
        rows.append({"name": f"opentouch: scene end to end ({rep.units_converted} clips x {frames} frames, 640x480 "
                             "JPEG, 1 worker)", "value": rep.frames / wall, "unit": "frames/s"})

        # Peak memory against the clip count, each in a fresh process.
        counts = (2, 6) if quick else (3, 12)
        mem = {}
        for n in counts:
            w = _world(tmp, mano_dir, n, frames, f"mem{n}")
            res = subprocess.run([sys.executable, "-c", _MEMORY_CHILD, str(w["raw"]), str(mano_dir)], cwd=ROOT,
                                 capture_output=True, text=True, timeout=1200)
            if res.returncode:
                raise RuntimeError(res.stderr[-2000:])
            mem[n] = json.loads(res.stdout.strip().splitlines()[-1])
        for n in counts:
            rows.append({"name": f"opentouch: peak RSS of the converting process, {n} clips x {frames} frames",
                         "value": mem[n]["peak_kb"] / 1024, "unit": "MiB"})
            rows.append({"name": f"opentouch: peak RSS growth beyond the set-up peak, {n} clips",
                         "value": mem[n]["growth_kb"] / 1024, "unit": "MiB"})
        a, b = (mem[n]["peak_kb"] for n in counts)
        rows.append({"name": f"opentouch: peak RSS ratio {counts[1]} vs {counts[0]} clips (flat = 1)", "value": b / a,
                     "unit": "x", "target": 1.1})
    return rows


if __name__ == "__main__":
    quick = "--quick" in sys.argv
    for r in run(quick):
        extra = "".join(f"  {k}={r[k]:.4g}" if isinstance(r[k], float) else f"  {k}={r[k]}"
                        for k in ("target", "ratio") if k in r)
        print(f"{r['name']:<90} {r['value']:>12.4g} {r['unit']}{extra}")

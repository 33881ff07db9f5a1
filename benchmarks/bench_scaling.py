"""How conversion scales with workers on one machine (issue 36, item 5), and what that projects for the full
releases (about 3M frames) on 16 cores: meant to run in one command of under 10 minutes the moment a 16-core
machine is lent (`python benchmarks/bench_scaling.py`); `--quick` is a smoke run for a 2-core machine.

Source: ARCTIC, the largest release (2.1M of the ~3M frames' images) and the heaviest per image (2800 x 2000
JPEGs, the egocentric view decoded, undistorted and re-encoded); DexYCB's synthetic writer holds at most 19
sequences, too few to keep 16 workers busy. The dataset is bench_convert's ARCTIC one (its BENCH entry: all
9 views, every JPEG replaced by a distinct photo-like one of the release's size), with 32 sequences of 30
frames, 270 images each (--quick: 4 of 2).

Each worker count N in 1, 2, 4, 8, 16 (capped at os.cpu_count(); the rows say so) runs the real command,
`hope-convert arctic ... --workers N --limit L` (OpenCV and OpenMP on one thread a process, so N workers use N
cores), into a store of its own, with L = N (one sequence a worker) and L = 2N (two), each the faster of two
runs. The whole run's time holds fixed costs that a full release spreads over hours (the CLI, the
converter, the fork server's imports, the worker start-up, publishing: a few seconds, as long as a 30-frame
sequence or longer), so the rate the release sees is the marginal one: the second run's extra frames over its
extra wall time (`steady_frames_per_s`). Both are printed; speed-up and efficiency are of the steady rate
over the 1-worker one (1.0 is linear).

Projection: the full releases' frames (3M, the issue's figure) at the 16-worker steady rate, in minutes
(target 30, which needs 1667 frames/s: 110 per core with near-linear scaling); below 16 cores, the largest
measured rate scaled by 16 / N (linear: an upper bound). ARCTIC's own release converts the same way (its
frames: 2.1M images x the frames per image this run stored, bench_convert's rule). Every other source is
assumed as fast per frame as ARCTIC here; bench_convert gives each its own rate.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

SOURCE = "arctic"
WORKER_COUNTS = (1, 2, 4, 8, 16)
FULL_RELEASES_FRAMES = 3_000_000  # issue 36: the full releases of every source, about 3M frames
TARGET_MINUTES = 30
CORES = 16
SIZES = {False: (32, 30), True: (4, 2)}  # (sequences, frames per sequence); runs take 1 and 2 a worker
REPEATS = 2  # each run the faster of two


def write_raw(raw: Path, mano_dir: Path, quick: bool, most_workers: int = CORES) -> list[str]:
    """The ARCTIC dataset (bench_convert's sizes and JPEGs), as many sequences as the largest run takes
    (two a worker); returns its hope-convert argv (STORE: the store)."""
    from bench_convert import BENCH, replace_jpegs

    from converters.synth_datasets import make_sequences, write_dataset

    sequences, frames = SIZES[quick]
    sequences = min(sequences, 2 * most_workers)
    width, height = BENCH[SOURCE].camera_size  # the release's cameras: the egocentric K matches the frame
    seqs = make_sequences(SOURCE, sequences, frames, 0, mano_dir, render=False, num_cameras=BENCH[SOURCE].cameras,
                          width=width, height=height)
    ds = write_dataset(SOURCE, raw, seqs, mano_dir, estimates=None)  # ARCTIC's own MANO fits
    replace_jpegs(raw, SOURCE)
    return ds.commands("STORE")[0]


def convert(argv: list[str], out: Path, workers: int, limit: int) -> dict:
    """`hope-convert ARGV --workers N --limit L`: wall seconds and the store's counts (the store is removed)."""
    from hope_data.store import open_store

    command = [str(Path(sys.executable).parent / "hope-convert"), *[str(out) if a == "STORE" else a for a in argv],
               "--workers", str(workers), "--limit", str(limit)]
    t0 = time.perf_counter()
    # one thread per worker: with --workers 1 the conversion runs in this process, where OpenCV would use every
    # core for remap and encode, and the speed-up over it would be understated (workers set one thread already)
    res = subprocess.run(command, capture_output=True, text=True, timeout=1200,
                         env={**os.environ, "HOPE_PROGRESS": "off", "OPENCV_FOR_THREADS_NUM": "1",
                              "OMP_NUM_THREADS": "1"})
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise RuntimeError(f"hope-convert --workers {workers} failed: {res.stderr.strip()[-2000:]}")
    counts = open_store(out).manifest["counts"]
    shutil.rmtree(out, ignore_errors=True)
    return {"wall": wall, "frames": counts["frames"], "images": counts["distinct_images"]}


def measure(argv: list[str], tmp: Path, workers: int) -> dict:
    """Two runs with N workers (one and two sequences a worker), each the faster of REPEATS: the second's
    figures, and the steady rate, its extra frames over its extra wall time (what is left once the fixed
    costs are paid). The steady rate is a difference of two walls, so one slowed run would swing it (94 to
    280 frames/s for the same case on a shared 2-core machine); the faster of two runs damps that."""
    def fastest(limit: int, name: str) -> dict:
        return min((convert(argv, tmp / name, workers, limit) for _ in range(REPEATS)), key=lambda r: r["wall"])

    one = fastest(workers, f"store{workers}a")
    two = fastest(2 * workers, f"store{workers}b")
    extra_wall = two["wall"] - one["wall"]
    steady = (two["frames"] - one["frames"]) / extra_wall if extra_wall > 0 else float("nan")
    return {**two, "sequences": 2 * workers, "steady": steady, "fixed_s": one["wall"] - extra_wall}


def scaling_rows(runs: dict[int, dict], capped: list[int]) -> list[dict]:
    one = runs[1]["steady"]
    rows = []
    for n, r in runs.items():
        rows.append({"name": f"scaling_{SOURCE}_workers_{n}", "value": r["steady"], "unit": "frames/s",
                     "reference": one, "ratio": r["steady"] / one, "efficiency": r["steady"] / one / n,
                     "steady_frames_per_s_per_worker": r["steady"] / n,
                     "whole_run_frames_per_s": r["frames"] / r["wall"],
                     "fixed_s": r["fixed_s"], "wall_s": r["wall"], "frames": r["frames"], "sequences": r["sequences"]})
    for n in capped:
        rows.append({"name": f"scaling_{SOURCE}_workers_{n}", "value": None, "unit": "frames/s",
                     "note": f"not run: this machine has {os.cpu_count()} cores (capped at os.cpu_count())"})
    return rows


def projection_rows(runs: dict[int, dict]) -> list[dict]:
    from bench_convert import BENCH

    n = max(runs)
    rate = runs[n]["steady"] * CORES / n  # n < 16: linear, an upper bound
    basis = f"steady rate measured with {n} workers"
    basis += "" if n == CORES else f", scaled by {CORES}/{n} (linear: an upper bound)"
    spec = BENCH[SOURCE]
    release_frames = spec.release_count * runs[n]["frames"] / max(runs[n]["images"], 1)
    minutes = FULL_RELEASES_FRAMES / rate / 60
    return [
        {"name": "projected_minutes_full_releases_16_cores", "value": minutes, "unit": "min",
         "reference": TARGET_MINUTES, "ratio": TARGET_MINUTES / minutes, "target": f"< {TARGET_MINUTES} min",
         "frames": FULL_RELEASES_FRAMES, "frames_per_s_16_cores": rate, "basis": basis},
        {"name": "projected_frames_per_s_per_core_16_cores", "value": rate / CORES, "unit": "frames/s/core",
         "reference": 110, "ratio": rate / CORES / 110, "target": ">= 110", "basis": basis},
        {"name": f"projected_hours_{SOURCE}_release_16_cores", "value": release_frames / rate / 3600, "unit": "h",
         "release": spec.release, "release_frames": release_frames, "basis": basis},
    ]


def run(quick: bool) -> list[dict]:
    from hope_data.standin import write_standin_mano

    counts = [n for n in WORKER_COUNTS if n <= (os.cpu_count() or 1)]
    capped = [n for n in WORKER_COUNTS if n not in counts]
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        write_standin_mano(tmp / "mano")
        argv = write_raw(tmp / "raw", tmp / "mano", quick, max(counts))
        runs = {n: measure(argv, tmp, n) for n in counts}
    return scaling_rows(runs, capped) + projection_rows(runs)


if __name__ == "__main__":
    for row in run("--quick" in sys.argv):
        extra = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in row.items()
                 if k not in ("name", "value", "unit")}
        value = "n/a" if row["value"] is None else f"{row['value']:.2f}"
        print(f"{row['name']:<44} {value:>10} {row['unit']:<14} {json.dumps(extra)}")

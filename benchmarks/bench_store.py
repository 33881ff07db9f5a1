"""Store write/read throughput, pack throughput, clip streaming speed per core, and writer peak memory.

Frames carry every schema field plus a ~50 KB 640x480 JPEG (store and pack rows). Streaming reads
T=10 clips from local shards in one process (= one core): arrays alone from an image-less store,
and with ten 224x224 JPEGs decoded. Peak memory is each writer subprocess's own ru_maxrss, for 1x
and 4x the number of tracks (same track length).
"""
from __future__ import annotations

import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hope_data.store import StoreWriter, Track, open_store  # noqa: E402

ATTRS = dict(source="bench", source_release="synthetic", pressure_unit="kPa",
             contact_rule={"kind": "force", "threshold": 1.0, "unit": "kPa"}, mano_origin="ground_truth",
             image_mode="full", licence={"name": "benchmark data", "redistribution": "allowed"},
             converter={"name": "bench_store", "version": "0", "arguments": {}})


def _photo_like(h: int, w: int, seed: int) -> np.ndarray:
    """Smooth shapes plus sensor noise: JPEG sizes like real frames, unlike pure noise."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.zeros((h, w, 3), np.float32)
    for _ in range(12):
        cy, cx, r = rng.uniform(0, h), rng.uniform(0, w), rng.uniform(20, h / 2)
        img += np.exp(-((y - cy) ** 2 + (x - cx) ** 2) / (2 * r * r))[..., None] * rng.uniform(0, 120, 3)
    img += rng.normal(0, 12, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def _jpegs(h: int, w: int, target_kb: float | None, count: int = 8) -> list[bytes]:
    out = []
    for i in range(count):
        img = _photo_like(h, w, i)
        quality = 95
        while True:
            data = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes()
            if target_kb is None or len(data) <= target_kb * 1.1 * 1024 or quality <= 30:
                break
            quality -= 5
        out.append(data)
    return out


def _track(i: int, n: int, jpegs: list[bytes] | None) -> Track:
    rng = np.random.default_rng(i)
    f = Track.empty_labels(n)
    f["pressure_valid"][:, :300] = True
    f["pressure"][:, :300] = rng.random((n, 300), dtype=np.float32) * 3
    f["contact_valid"][:, :300] = True
    f["contact"][:, :300] = f["pressure"][:, :300] > 1.0
    f["mano_valid"][:] = True
    f["mano_hand_pose"][:] = rng.normal(size=(n, 45)).astype(np.float32)
    f["source_frame"][:] = np.arange(n)
    images = [jpegs[k % len(jpegs)] for k in range(n)] if jpegs else [b""] * n
    return Track(f"t{i:05d}", "train", "right", "cam0", f"seq{i:05d}", f, images)


def write_store(out, tracks: int, frames: int, jpegs) -> tuple[float, int]:
    """Seconds to write and publish; bytes handed to the writer (raw arrays + JPEGs)."""
    w = StoreWriter(out, ATTRS)
    t0, nbytes = time.perf_counter(), 0
    for i in range(tracks):
        t = _track(i, frames, jpegs)
        nbytes += sum(a.nbytes for a in t.frames.values()) + sum(map(len, t.images))
        w.add_track(t)
        w.mark_unit_done(t.sequence, 1)
    w.publish()
    return time.perf_counter() - t0, nbytes


def _stream_rate(path, decode: bool, min_seconds: float) -> tuple[float, float]:
    """(clips per CPU-second of this process, clips per wall second): one process is one core, and
    CPU time stays fair when other work shares the machine."""
    from hope_data.shards import ClipStream

    stream = ClipStream([path], decode_images=decode)
    for _ in stream:  # warm: imports, page cache
        pass
    n, t0, c0 = 0, time.perf_counter(), time.process_time()
    while True:
        for _ in stream:
            n += 1
        if time.perf_counter() - t0 >= min_seconds:
            return n / (time.process_time() - c0), n / (time.perf_counter() - t0)


def _child_peak_kib() -> int:
    """This process's peak RSS. getrusage's ru_maxrss counts the parent's RSS at fork too, so on
    Linux the address space's own high-water mark (VmHWM, reset at exec) is read instead."""
    try:
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def _peak_rss_mb(tracks: int, frames: int) -> float:
    code = (f"import sys, tempfile\nsys.path.insert(0, {str(Path(__file__).parent)!r})\nimport bench_store as b\n"
            "with tempfile.TemporaryDirectory() as d:\n"
            f"    b.write_store(d + '/s', {tracks}, {frames}, b._jpegs(480, 640, 50))\n"
            "print(b._child_peak_kib())")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout
    return int(out.split()[-1]) / 1024


def run(quick: bool) -> list[dict]:
    from hope_data.shards import pack_store

    cv2.setNumThreads(1)  # per-core figures
    tracks, frames = (6, 150) if quick else (24, 300)
    big = _jpegs(480, 640, 50)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        secs, nbytes = write_store(tmp / "full", tracks, frames, big)
        n = tracks * frames
        rows += [{"name": "store_write", "value": n / secs, "unit": "frames/s",
                  "mb_per_s": nbytes / secs / 1e6, "jpeg_kb": float(np.mean([len(b) for b in big]) / 1024)},
                 {"name": "store_write_mb", "value": nbytes / secs / 1e6, "unit": "MB/s"}]
        store = open_store(tmp / "full")
        t0 = time.perf_counter()
        read = 0
        for t in store.tracks:
            clip = store.track_frames(t.index, images=True)
            read += sum(a.nbytes for k, a in clip.items() if k != "images") + sum(map(len, clip["images"]))
        secs = time.perf_counter() - t0
        rows += [{"name": "store_read", "value": n / secs, "unit": "frames/s"},
                 {"name": "store_read_mb", "value": read / secs / 1e6, "unit": "MB/s"}]
        t0 = time.perf_counter()
        index = pack_store(tmp / "full", clip_len=10, stride=5, progress=False)["train"]
        secs = time.perf_counter() - t0
        rows += [{"name": "pack", "value": index["samples"] / secs, "unit": "clips/s",
                  "mb_per_s": index["bytes"] / secs / 1e6, "frames_per_s": n / secs},
                 {"name": "pack_mb", "value": index["bytes"] / secs / 1e6, "unit": "MB/s"}]

        write_store(tmp / "arrays", tracks, frames, None)
        pack_store(tmp / "arrays", clip_len=10, stride=5, progress=False)
        cpu, wall = _stream_rate(tmp / "arrays", False, 1 if quick else 3)
        rows.append({"name": "stream_T10_arrays", "value": cpu, "unit": "clips/s/core", "target": 1000,
                     "wall_clips_per_s": wall})
        small = _jpegs(224, 224, None)
        write_store(tmp / "small", tracks // 2, frames, small)
        pack_store(tmp / "small", clip_len=10, stride=5, progress=False)
        cpu, wall = _stream_rate(tmp / "small", True, 1 if quick else 3)
        rows.append({"name": "stream_T10_jpeg224_decoded", "value": cpu, "unit": "clips/s/core", "target": 80,
                     "wall_clips_per_s": wall,
                     "jpeg_kb": float(np.mean([len(b) for b in small]) / 1024)})

    few = 4 if quick else 8
    m1, m4 = _peak_rss_mb(few, 120), _peak_rss_mb(4 * few, 120)
    rows += [{"name": f"write_peak_rss_{few}_tracks", "value": m1, "unit": "MB"},
             {"name": f"write_peak_rss_{4 * few}_tracks", "value": m4, "unit": "MB", "reference": m1,
              "ratio": m4 / m1, "target": "ratio <= 1.2"}]
    for row in rows:
        if "target" in row and isinstance(row["target"], (int, float)):
            row["ratio"] = row["value"] / row["target"]
    return rows


if __name__ == "__main__":
    quick = "--quick" in sys.argv
    for row in run(quick):
        extra = {k: (round(v, 2) if isinstance(v, float) else v) for k, v in row.items()
                 if k not in ("name", "value", "unit")}
        print(f"{row['name']:<30} {row['value']:>10.1f} {row['unit']:<13} {json.dumps(extra) if extra else ''}")

"""Store write against a plain file write of the same bytes, store read, read amplification and the cost
of reads vouched for by the manifest, pack and stream throughput per core, and writer peak memory.

Frames carry every schema field plus a distinct ~50 KB 640x480 JPEG (a comment segment makes each
frame's bytes unique, so nothing is deduplicated away). Timings are wall and CPU seconds of this
process; on a shared machine the CPU figures are the fairer ones.

- store_write: one process doing everything a conversion's store side does (the worker's part:
  checks, concatenation, image region written and hashed; the writer's part: label chunks, image
  chunks renamed into place, publish with checksums) against writing the same bytes to one file,
  `ratio` = plain write seconds / store write seconds, both from the same run. The cases take turns
  for a few rounds and each reports its fastest. `writer_only` is the writing process alone (what
  caps a conversion with many workers); `store_write_hash_thread` hashes the image chunks in a
  second thread instead of in line; `ratio_to_write_and_sha256` / `_blake3` compare with a
  plain write that also hashes every byte (the least a store that vouches for its bytes must do).
  Issue 36 (before: sha256; after: blake3, flat image-region files, no re-opened arrays): see
  benchmarks/results_store_write.md. `store_write_to_disk` times the store write and the plain write
  until syncfs(2) returns (the bytes on the disk, as a release larger than the page cache meets them).
- read amplification: bytes decompressed / bytes used for an epoch of T=10, stride-5 clips.
  Before: every clip read on its own from 256-frame chunks (the previous layout and reader: zarr
  decodes whole chunks), computed from the chunk geometry. After: tracks read whole through the
  store's chunk cache, clips cut from them (measured).
- verified reads: the same epoch with `verify=True` (every file read checked against the manifest's
  digest: blake3 in stores written now) and `verify=False`.
"""
from __future__ import annotations

import json
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hope_data.store import StoreWriter, Track, open_store, prepare_unit  # noqa: E402

ATTRS = dict(source="bench", source_release="synthetic", pressure_unit="kPa",
             contact_rule={"kind": "force", "threshold": 1.0, "unit": "kPa"}, mano_origin="ground_truth",
             image_mode="full", licence={"name": "benchmark data", "redistribution": "allowed"},
             converter={"name": "bench_store", "version": "0", "arguments": {}})
OLD_CHUNK_FRAMES = 256  # every frame field of the previous layout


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


def distinct_jpeg(base: bytes, tag: str) -> bytes:
    """`base` with a JPEG comment segment (FF FE) after SOI: a valid JPEG, same size, unique bytes."""
    text = tag.encode()
    return base[:2] + b"\xff\xfe" + (len(text) + 2).to_bytes(2, "big") + text + base[2:]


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
    images = [distinct_jpeg(jpegs[k % len(jpegs)], f"{i}/{k}") for k in range(n)] if jpegs else [b""] * n
    return Track(f"t{i:05d}", "train", "right", "cam0", f"seq{i:05d}", f, images)


def _payload(tracks) -> int:
    return sum(sum(a.nbytes for a in t.frames.values()) + sum(map(len, t.images)) for t in tracks)


def write_store(out, tracks: int, frames: int, jpegs) -> tuple[float, int]:
    """Seconds to write and publish; bytes handed to the writer (raw arrays + JPEGs). Tracks are made one
    at a time (the writer's memory must not grow with their number)."""
    t0, nbytes = time.perf_counter(), 0
    with StoreWriter(out, ATTRS) as w:
        for i in range(tracks):
            t = _track(i, frames, jpegs)
            nbytes += _payload([t])
            w.add_track(t)
            w.mark_unit_done(t.sequence, 1)
        w.publish()
    return time.perf_counter() - t0, nbytes


def _sync_file_system(path: Path) -> None:
    """Flush the dirty pages of the file system holding `path` (syncfs(2); os.sync where libc lacks it)."""
    import ctypes
    import os

    fd = os.open(path, os.O_RDONLY)
    try:
        if ctypes.CDLL(None, use_errno=True).syncfs(fd) != 0:
            os.sync()
    except AttributeError:
        os.sync()
    finally:
        os.close(fd)


def _to_disk(write, folder: Path) -> float:
    """Wall seconds of `write()` (it writes under `folder` and keeps what it wrote) plus the flush of its bytes
    to the disk; the file system is flushed first, so no earlier write is counted."""
    _sync_file_system(folder)
    t0 = time.perf_counter()
    write()
    _sync_file_system(folder)
    return time.perf_counter() - t0


def _disk_rows(tmp: Path, ts, nbytes: int, reps: int) -> list[dict]:
    """The store write and the plain write of the same bytes, each until its bytes are on the disk (what a
    release larger than the page cache meets); turns and fastest rounds as in _store_write_rows."""
    plain, store = [], []
    for _ in range(reps):
        plain.append(_to_disk(lambda: _plain_write(tmp / "plain.bin", ts, keep=True), tmp))
        (tmp / "plain.bin").unlink()
        store.append(_to_disk(lambda: _timed_store_write(tmp / "w", ts, hash_thread=False, keep=True), tmp))
        shutil.rmtree(tmp / "w")
    pw, sw, mb = min(plain), min(store), nbytes / 1e6
    return [{"name": "store_write_to_disk", "value": mb / sw, "unit": "MB/s", "reference": mb / pw, "ratio": pw / sw,
             "target": "ratio >= 0.5", "note": "both timed until syncfs(2) returns: the bytes are on the disk"},
            {"name": "plain_file_write_to_disk", "value": mb / pw, "unit": "MB/s"}]


def _plain_write(path: Path, tracks, checksum: str | None = None, keep: bool = False) -> tuple[float, float]:
    """(wall, cpu) seconds to write the tracks' bytes to one file (and hash them with `checksum`, sha256 or
    blake3: the least any store that vouches for its bytes must do)."""
    from hope_data.store.hashing import new_hasher

    t0, c0 = time.perf_counter(), time.process_time()
    h = new_hasher(checksum) if checksum else None
    with open(path, "wb") as f:
        for t in tracks:
            for buf in [memoryview(np.ascontiguousarray(a)).cast("B") for a in t.frames.values()] + t.images:
                f.write(buf)
                if h is not None:
                    h.update(buf)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    if not keep:
        path.unlink()
    return wall, cpu


def _timed_store_write(out: Path, tracks, hash_thread: bool, keep: bool = False) -> tuple[float, float, float, float,
                                                                                         float]:
    """(wall, cpu, worker wall, worker cpu, calling thread's cpu) seconds of one whole store write: every unit
    prepared (the worker's part, timed apart) and added, then published. cpu counts every thread; the calling
    thread's alone is what a write costs where the hash and chunk threads find a free core."""
    t0, c0, m0 = time.perf_counter(), time.process_time(), time.thread_time()
    t_prep = c_prep = 0.0
    with StoreWriter(out, ATTRS) as w:
        for t in tracks:
            p0, q0 = time.perf_counter(), time.process_time()
            prepared = prepare_unit(t.sequence, [t], w.attrs, w.scratch, w.image_chunk_bytes, hash_thread=hash_thread)
            t_prep, c_prep = t_prep + time.perf_counter() - p0, c_prep + time.process_time() - q0
            w.check_ids(prepared)
            w.add_prepared(prepared)
            w.mark_unit_done(t.sequence, 1)
        w.publish()
    wall, cpu, main = time.perf_counter() - t0, time.process_time() - c0, time.thread_time() - m0
    if not keep:
        shutil.rmtree(out)  # before the next case: its dirty pages are never written back to slow that one down
    return wall, cpu, t_prep, c_prep, main


def _store_write_rows(tmp: Path, tracks: int, frames: int, big: list[bytes], reps: int) -> list[dict]:
    """The cases take turns, `reps` rounds; each figure is its case's fastest round (a shared machine only
    ever slows a round down), CPU seconds likewise."""
    ts = [_track(i, frames, big) for i in range(tracks)]
    nbytes = _payload(ts)
    cases = {"plain": lambda: _plain_write(tmp / "plain.bin", ts),
             "sha256": lambda: _plain_write(tmp / "plain.bin", ts, "sha256"),
             "blake3": lambda: _plain_write(tmp / "plain.bin", ts, "blake3"),
             "store": lambda: _timed_store_write(tmp / "w", ts, hash_thread=False),
             "store_hash_thread": lambda: _timed_store_write(tmp / "w", ts, hash_thread=True)}
    runs: dict[str, list[tuple]] = {k: [] for k in cases}
    _timed_store_write(tmp / "w", ts[:1], True)  # imports and first-use costs, not measured
    for _ in range(reps):
        for name, case in cases.items():
            runs[name].append(case())
    best = {name: [min(r[i] for r in rs) for i in range(len(rs[0]))] for name, rs in runs.items()}
    (pw, pc), (sw, sc), (bw, bc) = best["plain"], best["sha256"], best["blake3"]
    wall, cpu, tw, tc, main = best["store"]
    writer_wall, writer_cpu = wall - tw, cpu - tc
    thread_wall, thread_cpu, _, _, thread_main = best["store_hash_thread"]
    mb = nbytes / 1e6
    return [
        {"name": "store_write", "value": mb / wall, "unit": "MB/s", "reference": mb / pw,
         "ratio": pw / wall, "target": "ratio >= 0.5", "cpu_ratio": pc / cpu, "main_thread_cpu_ratio": pc / main,
         "ratio_to_write_and_sha256": sw / wall, "ratio_to_write_and_blake3": bw / wall,
         "frames_per_s": tracks * frames / wall, "jpeg_kb": float(np.mean([len(b) for b in big]) / 1024)},
        {"name": "store_write_hash_thread", "value": mb / thread_wall, "unit": "MB/s", "reference": mb / pw,
         "ratio": pw / thread_wall, "cpu_ratio": pc / thread_cpu, "main_thread_cpu_ratio": pc / thread_main,
         "note": "image chunks hashed in a second thread (hash_thread=True)"},
        {"name": "store_write_writer_only", "value": mb / writer_wall, "unit": "MB/s", "reference": mb / pw,
         "ratio": pw / writer_wall, "target": "ratio >= 0.5", "cpu_ratio": pc / writer_cpu,
         "writer_cpu_us_per_frame": writer_cpu / (tracks * frames) * 1e6},
        {"name": "store_write_worker_part", "value": mb / tw, "unit": "MB/s",
         "cpu_us_per_frame": tc / (tracks * frames) * 1e6},
        {"name": "plain_file_write", "value": mb / pw, "unit": "MB/s", "cpu_s": pc},
        {"name": "plain_file_write_and_sha256", "value": mb / sw, "unit": "MB/s", "cpu_s": sc},
        {"name": "plain_file_write_and_blake3", "value": mb / bw, "unit": "MB/s", "cpu_s": bc},
    ]


def _epoch(store, tracks, clip_len=10, stride=5, whole_tracks=True) -> int:
    """Read every T-frame clip of every track (fields only); returns the number of clips."""
    fields = ["pressure", "pressure_valid", "contact", "contact_valid", "mano_hand_pose", "mano_global_orient",
              "mano_transl", "mano_betas", "mano_valid"]
    n = 0
    for t in tracks:
        if whole_tracks:
            store.track_frames(t.index, fields)
        for s in range(0, t.length - clip_len + 1, stride):
            store.clip(t.index, s, clip_len, fields, images=False)
            n += 1
    return n, fields


def _old_amplification(store, tracks, fields, clip_len=10, stride=5) -> float:
    """Bytes the previous reader decompressed per byte used: each clip decodes every 256-frame chunk it touches."""
    decoded = used = 0
    for name in fields:
        arr = store.array(name)
        per_frame = arr.dtype.itemsize * int(np.prod(arr.shape[1:]))
        for t in tracks:
            used += t.length * per_frame
            for s in range(0, t.length - clip_len + 1, stride):
                a, b = t.start + s, t.start + s + clip_len
                decoded += ((b - 1) // OLD_CHUNK_FRAMES - a // OLD_CHUNK_FRAMES + 1) * OLD_CHUNK_FRAMES * per_frame
    return decoded / used


def _read_rows(tmp: Path, quick: bool) -> list[dict]:
    rows = []
    for length in (72, 600):  # DexYCB-like and ARCTIC-like tracks
        count = (8 if quick else 24) if length == 72 else (2 if quick else 6)
        path = tmp / f"amp{length}"
        write_store(path, count, length, None)
        store = open_store(path)
        rng = np.random.default_rng(0)
        order = [store.tracks[i] for i in rng.permutation(len(store.tracks))]  # a shuffled epoch
        _, fields = _epoch(store, order)
        used = sum(store.array(k).dtype.itemsize * int(np.prod(store.array(k).shape[1:])) for k in fields) \
            * store.num_frames
        rows.append({"name": f"read_amplification_T10_track{length}", "value": store.read_stats["decoded_bytes"] / used,
                     "unit": "x", "reference": _old_amplification(store, order, fields),
                     "note": "value: whole-track reads + chunk cache (chunk "
                             f"{store.array('pressure').chunks[0]} frames); reference: per-clip reads of "
                             f"{OLD_CHUNK_FRAMES}-frame chunks"})
        for verify in (True, False):
            s = open_store(path, verify=verify)
            t0, c0 = time.perf_counter(), time.process_time()
            clips, _ = _epoch(s, order)
            rows.append({"name": f"clips_T10_track{length}_verify_{'on' if verify else 'off'}",
                         "value": clips / (time.process_time() - c0), "unit": "clips/s/core",
                         "wall_clips_per_s": clips / (time.perf_counter() - t0)})
        on, off = rows[-2]["value"], rows[-1]["value"]
        rows.append({"name": f"verify_cost_track{length}", "value": on / off, "unit": "x (on/off)",
                     "target": "> 0.5"})
    return rows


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
        rows += _store_write_rows(tmp, tracks, frames, big, reps=2 if quick else 3)
        ts = [_track(i, frames, big) for i in range(tracks)]
        rows += _disk_rows(tmp, ts, _payload(ts), reps=2 if quick else 3)
        del ts
        secs, nbytes = write_store(tmp / "full", tracks, frames, big)
        n = tracks * frames
        store = open_store(tmp / "full")
        t0 = time.perf_counter()
        read = 0
        for t in store.tracks:
            clip = store.track_frames(t.index, images=True)
            read += sum(a.nbytes for k, a in clip.items() if k != "images") + sum(map(len, clip["images"]))
        secs = time.perf_counter() - t0
        rows += [{"name": "store_read", "value": n / secs, "unit": "frames/s"},
                 {"name": "store_read_mb", "value": read / secs / 1e6, "unit": "MB/s"}]
        rows += _read_rows(tmp, quick)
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
        print(f"{row['name']:<34} {row['value']:>10.2f} {row['unit']:<13} {json.dumps(extra) if extra else ''}")

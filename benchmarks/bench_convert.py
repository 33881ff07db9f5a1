"""Conversion throughput per source at realistic image sizes, with 1 and 2 workers, the store size, and
the projected wall time for the paper's 536k frames and the full releases on 16 cores, disk included.

Raw data: each source's fixture writer (converters/<source>/synth.py, the release's layout) on the
generated stand-in hand, then every JPEG replaced by a distinct photo-like JPEG of the release's size
(a comment segment makes each frame's bytes unique, so only images the source itself shares are
deduplicated). Per-core figures are CPU seconds: the parent's own CPU (the store writer and the pool)
and its workers' (RUSAGE_CHILDREN) are measured apart.

Projection on 16 cores, per source: frames/s = min(15 workers / conversion CPU per frame,
1 / writer CPU per frame, disk bandwidth / (raw bytes read + store bytes written) per frame), from
the 1-worker run: the writer's CPU is the writing thread's time inside StoreWriter, the conversion's
the rest of the process. The disk bandwidth is this machine's, measured with fsync; a shared machine
makes every figure low and the 2-worker scaling meaningless beyond "does not collapse".
"""
from __future__ import annotations

import json
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests"), str(Path(__file__).resolve().parent)]

PAPER_FRAMES = 536_000
CORES = 16
# Release sizes from ../shared/formats (images; frames = images x hands per image, measured below).
RELEASES = {
    "arctic": ("2.1M images, 9 views (649 GB full resolution)", 2_100_000),
    "dexycb": ("582k images: 10 subjects x 100 sequences x 8 cameras x ~72.7 frames", 582_000),
    "opentouch": ("324,072 frames in 2,958 clips (HF card)", 324_072),
    "pvdb": ("release size not in the format notes: per 1M images", 1_000_000),
}
# (height, width, target KB) of one release image: ARCTIC 649 GB / 2.1M; OpenTouch 14.6 GB / 324k;
# DexYCB 640x480 colour; PVDB 1920x1080 (quality 80, the fixture writer's).
IMAGE = {"arctic": (2000, 2800, 310), "dexycb": (480, 640, 50), "opentouch": (480, 640, 45), "pvdb": (1080, 1920, 250)}


def _base_jpeg(source: str) -> bytes:
    from bench_store import _jpegs

    h, w, kb = IMAGE[source]
    return _jpegs(h, w, kb, count=1)[0]


def _replace_files(files, base: bytes) -> int:
    from bench_store import distinct_jpeg

    n = 0
    for p in sorted(files):
        p.write_bytes(distinct_jpeg(base, str(p)))
        n += 1
    return n


def _arctic(root: Path, mano_dir: Path, quick: bool):
    from converters.arctic.convert import ArcticConverter
    from hope_data.synth.world import make_sequence
    from converters.arctic import synth as writer

    seqs = [make_sequence("articulated_box", "palm_press", 8 if quick else 30, 4 + i, mano_dir, num_cameras=3,
                          camera_style="ego+orbit", two_hands=True, render=False, sequence_id=f"box_grab_{i:02d}",
                          left_model="as-released")  # ARCTIC's fits: the left file as released
            for i in range(3)]
    writer.write(root, seqs, mano_dir=mano_dir)
    _replace_files(root.rglob("images/**/*.jpg"), _base_jpeg("arctic"))
    return ArcticConverter(root, mano_dir)


def _dexycb(root: Path, mano_dir: Path, quick: bool):
    from converters.dexycb.convert import DexYCBConverter
    from converters.synth_datasets import release_constraints
    from hope_data.synth.world import make_sequence
    from converters.dexycb import synth as writer

    n = 8 if quick else 30
    # what the release fixes (intrinsics per camera serial, the left model of its fits), as hope-synth does
    seqs = [make_sequence(kind, grasp, n, i, mano_dir, side=side, num_cameras=4, render=False,
                          **release_constraints("dexycb", i))
            for i, (kind, grasp, side) in enumerate([("box", "wrap", "right"), ("cylinder", "pinch", "left"),
                                                      ("box", "pinch", "right"), ("cylinder", "wrap", "right")])]
    writer.write(root, seqs, mano_dir=mano_dir)
    _replace_files(root.rglob("color_*.jpg"), _base_jpeg("dexycb"))
    return DexYCBConverter(root, mano_dir)


def _pvdb(root: Path, mano_dir: Path, quick: bool):
    from converters.pvdb.convert import PVDBConverter
    from converters.pvdb import synth as pvdb_synth
    from converters.pvdb import synth as writer
    from test_synth_writer_pvdb import pad_sequence, rect_map

    n = 4 if quick else 15
    seqs = [pad_sequence(mano_dir, frames=n, pressure=rect_map(n, (35, 70), (70, 115), 12.0), seq_id="flat"),
            pad_sequence(mano_dir, side="left", frames=n, tilt_deg=12.0, lift_m=0.002, seq_id="tilt"),
            pad_sequence(mano_dir, frames=n, tilt_deg=6.0, seq_id="tilt6")]
    records = writer.write(root, seqs, split="test")
    pvdb_synth.write_camera_estimates(root / "estimates", [seqs[r["index"]] for r in records], fmt="hope", mano_dir=mano_dir,
                     names=[r["name"] for r in records])
    _replace_files(root.rglob("camera_*/*.jpg"), _base_jpeg("pvdb"))
    return PVDBConverter(root, {"estimates": str(root / "estimates"), "estimates_format": "hope",
                                "mano_dir": str(mano_dir)})


def _opentouch(root: Path, mano_dir: Path, quick: bool):
    import h5py

    from bench_store import distinct_jpeg
    from converters.opentouch.convert import OpenTouchConverter
    from converters.opentouch import synth as writer

    n = 10 if quick else 60
    seqs = [writer.press_sequence(mano_dir, frames=n, seed=i, seq_id=f"s{i}", width=640, height=480) for i in range(3)]
    info = writer.write(root, seqs, mano_dir=mano_dir, scenes=("fablab_ml_p1",), mismatched_lengths=False,
                        unlabelled_clip=False, timestamp_join_row=False)
    base = _base_jpeg("opentouch")
    for path in sorted(Path(info["raw"]).rglob("*.hdf5")):
        with h5py.File(path, "r+") as f:
            for clip in list(f["data"]):
                group = f["data"][clip]
                count = group["rgb_images_jpeg"].shape[0]
                del group["rgb_images_jpeg"]
                ds = group.create_dataset("rgb_images_jpeg", (count,), dtype=h5py.vlen_dtype(np.uint8))
                for i in range(count):
                    ds[i] = np.frombuffer(distinct_jpeg(base, f"{path.name}/{clip}/{i}"), np.uint8)
    return OpenTouchConverter(info["raw"], mano_dir=mano_dir, layout=info["layout"], subdiv_mesh=info["subdiv_mesh"])


SOURCES = {"arctic": _arctic, "dexycb": _dexycb, "opentouch": _opentouch, "pvdb": _pvdb}


def _cpu() -> tuple[float, float]:
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime, kids.ru_utime + kids.ru_stime


class _WriterClock:
    """CPU time of the writing thread inside StoreWriter's append, checkpoint and publish methods."""

    METHODS = ("check_ids", "add_prepared", "mark_unit_done", "publish")

    def __init__(self):
        from hope_data.store import StoreWriter

        self.seconds, self.cls, self.saved = 0.0, StoreWriter, {}

    def __enter__(self):
        for name in self.METHODS:
            real = self.saved[name] = getattr(self.cls, name)

            def timed(*a, _real=real, **k):
                t0 = time.thread_time()
                try:
                    return _real(*a, **k)
                finally:
                    self.seconds += time.thread_time() - t0
            setattr(self.cls, name, timed)
        return self

    def __exit__(self, *exc):
        for name, real in self.saved.items():
            setattr(self.cls, name, real)


def _disk_mb_per_s(folder: Path, mb: int = 256) -> float:
    """Sequential write of `mb` MB with fsync: this machine's disk, not its page cache."""
    import os

    data = np.random.default_rng(0).integers(0, 256, 1 << 20, dtype=np.uint8).tobytes()
    path = folder / "disk.bin"
    t0 = time.perf_counter()
    with open(path, "wb") as f:
        for _ in range(mb):
            f.write(data)
        f.flush()
        os.fsync(f.fileno())
    secs = time.perf_counter() - t0
    path.unlink()
    return mb / secs


def _raw_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def run(quick: bool) -> list[dict]:
    import torch

    from converters.conversion import run_conversion
    from hope_data.standin import write_standin_mano
    from hope_data.store import open_store

    torch.set_num_threads(1)
    rows = []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        mano_dir = tmp / "mano"
        write_standin_mano(mano_dir)
        disk = _disk_mb_per_s(tmp, 64 if quick else 256)
        rows.append({"name": "disk_write_fsync", "value": disk, "unit": "MB/s"})
        for source, make in SOURCES.items():
            raw = tmp / source / "raw"
            conv = make(raw, mano_dir, quick)
            raw_bytes = _raw_bytes(raw)
            result = {}
            for workers in (1, 2):
                out = tmp / source / f"store{workers}"
                me0, kids0 = _cpu()
                t0 = time.perf_counter()
                with _WriterClock() as clock:
                    report = run_conversion(conv, out, workers=workers, progress=False)
                wall = time.perf_counter() - t0
                me1, kids1 = _cpu()
                result[workers] = {"wall": wall, "parent_cpu": me1 - me0, "worker_cpu": kids1 - kids0,
                                   "writer_cpu": clock.seconds, "frames": report.frames}
            store = open_store(tmp / source / "store1")
            counts = store.manifest["counts"]
            frames, images = counts["frames"], counts["distinct_images"]
            store_bytes = sum(p.stat().st_size for p in (tmp / source / "store1" / "frames.zarr").rglob("*")
                              if p.is_file())
            one, two = result[1], result[2]
            writer_s = one["writer_cpu"] / frames                      # the writing process, per frame
            convert_s = (one["parent_cpu"] - one["writer_cpu"]) / frames  # a worker's share, per frame
            io_mb = (raw_bytes + store_bytes) / frames / 1e6            # read + written per frame
            limits = {"cpu": (CORES - 1) / max(convert_s, 1e-9), "writer": 1 / max(writer_s, 1e-9),
                      "disk": disk / io_mb}
            rate16 = min(limits.values())
            frames_per_image = frames / max(images, 1)
            label, release_images = RELEASES[source]
            release_frames = release_images * frames_per_image if source != "opentouch" else release_images
            rows.append({
                "name": f"convert_{source}", "value": images / one["parent_cpu"], "unit": "images/s/core",
                "frames_per_s_per_core": frames / one["parent_cpu"],
                "jpeg_kb": IMAGE[source][2], "frames": frames, "distinct_images": images,
                "wall_1_worker_s": one["wall"], "wall_2_workers_s": two["wall"],
                "scaling_2_over_1": one["wall"] / two["wall"],
                "convert_cpu_ms_per_frame": convert_s * 1e3, "writer_cpu_us_per_frame": writer_s * 1e6,
                "writer_share_of_cpu": writer_s / (writer_s + convert_s),
                "store_mb_per_1000_frames": store_bytes / frames * 1000 / 1e6,
                "projected_frames_per_s_16_cores": rate16,
                "projected_hours_536k_frames_16_cores": PAPER_FRAMES / rate16 / 3600,
                "projected_hours_release_16_cores": release_frames / rate16 / 3600,
                "release": label, "bound": min(limits, key=limits.get),
                "writer_limit_frames_per_s": limits["writer"], "disk_limit_frames_per_s": limits["disk"],
            })
    return rows


if __name__ == "__main__":
    for row in run("--quick" in sys.argv):
        extra = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in row.items()
                 if k not in ("name", "value", "unit")}
        print(f"{row['name']:<22} {row['value']:>10.2f} {row['unit']:<14} {json.dumps(extra)}")

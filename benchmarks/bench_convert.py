"""Conversion throughput per source at realistic image sizes, with 1 and 2 workers, the store size, and
the projected wall time for the paper's 536k frames and the full releases on 16 cores, disk included.

Every registered source (converters.registry) is benchmarked, with its sizes and its release's figures
from BENCH; a source with a benchmark of its own is named in SEPARATE, and one in neither gets a row
saying it was not measured. A source with several releases has a BENCH key per release (arctic: full
resolution; arctic_cropped: its cropped_images/, converted with --images cropped_images), each a row.
Raw data: the source's synthetic dataset as hope-synth writes it (its synth module's PLAN and fixture
writer, converters.synth_datasets; the sources that read a hand reconstructor's estimates get them) on
the generated stand-in hand, then every JPEG replaced by a distinct photo-like JPEG of the release's
size (a comment segment makes each frame's bytes unique, so only images the source itself shares are
deduplicated; a release whose views differ in size, as ARCTIC's cropped one, gets each view's). The
converter is the one its `hope-convert` command builds from the dataset's command line. Per-core figures
are CPU seconds: the parent's own CPU (the store writer and the pool) and its workers' (RUSAGE_CHILDREN)
are measured apart.

Projection on 16 cores, per source: frames/s = min(15 workers / conversion CPU per frame,
1 / writer CPU per frame, disk bandwidth / (raw bytes read + store bytes written) per frame), from
the 1-worker run: the writer's CPU is the writing thread's time inside StoreWriter, the conversion's
the rest of the process. The disk bandwidth is this machine's, measured with fsync; a shared machine
makes every figure low and the 2-worker scaling meaningless beyond "does not collapse".

Stages: a third 1-worker conversion runs under cProfile (convert_stages.py) and gives each stage's CPU ms per
image (read, image check, image decode, undistort, image encode, MANO, labels, write, hash, start, other), so
the next bottleneck is visible. OpenCV runs one thread, as torch does here: the pool is the parallelism, and a
threaded remap or decode costs more CPU per image than a single-threaded one.
"""
from __future__ import annotations

import json
import resource
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests"), str(Path(__file__).resolve().parent)]

PAPER_FRAMES = 536_000
CORES = 16


@dataclass(frozen=True)
class SourceBench:
    """What the bench writes of one source, and the release it projects to."""

    sequences: int
    frames: tuple[int, int]  # frames per sequence: (--quick, full)
    cameras: int
    image: tuple[int, int, int]  # (height, width, target KB) of one release image
    jpegs: str  # where the writer puts its JPEGs: a glob under RAW, or "hdf5:GLOB:DATASET" (one JPEG per row)
    release: str  # the release's size, as ../shared/formats states it
    release_count: int
    release_counts: str = "images"  # what release_count counts: images, or frames (hands x images)
    source: str | None = None  # the registered source, where the key names one of its releases (else the key)
    jpeg_sizes: tuple = ()  # ((glob, image), ...) where the release's image size differs by part of the tree
    camera_size: tuple[int, int] = (640, 480)  # the synthetic cameras' (width, height): misc.json image_size, K
    flags: tuple = ()  # the writer's flags, ((name, value), ...)
    convert_args: tuple[str, ...] = ()  # hope-convert options after the dataset's own
    drop: str | None = None  # a folder (glob under RAW) the release lacks, removed after writing


# Release sizes from ../shared/formats (images; frames = images x hands per image, measured below). Images:
# ARCTIC 649 GB / 2.1M; OpenTouch 14.6 GB / 324k; DexYCB 640x480 colour; PVDB 1920x1080 (quality 80, the
# fixture writer's).
BENCH = {
    "opentouch": SourceBench(3, (10, 60), 1, (480, 640, 45), "hdf5:**/*.hdf5:rgb_images_jpeg",
                             "324,072 frames in 2,958 clips (HF card)", 324_072, release_counts="frames"),
    "pvdb": SourceBench(3, (4, 15), 4, (1080, 1920, 250), "**/camera_*/*.jpg",
                        "release size not in the format notes: per 1M images", 1_000_000),
    "dexycb": SourceBench(4, (8, 30), 4, (480, 640, 50), "**/color_*.jpg",
                          "582k images: 10 subjects x 100 sequences x 8 cameras x ~72.7 frames", 582_000),
    # all 9 views, as the release: 1 egocentric (decoded, undistorted, re-encoded) to 8 allocentric (checked)
    "arctic": SourceBench(3, (8, 30), 9, (2000, 2800, 310), "**/images/**/*.jpg",
                          "2.1M images, 9 views (649 GB full resolution)", 2_100_000, camera_size=(2800, 2000)),
    # the release most labs train on (formats/arctic.md 8): view 0 the whole frame resized by 0.3, views 1-8
    # 1000 x 1000 crops; 116 GB / 2.1M = 55 KB a JPEG. The cameras are the full release's, as misc.json states
    # them: the converter derives the cropped egocentric K from that size (int(0.3 W) x int(0.3 H) = 840 x 600)
    "arctic_cropped": SourceBench(3, (8, 30), 9, (1000, 1000, 55), "**/cropped_images/**/*.jpg",
                                  "2.1M images, 9 views (116 GB cropped_images)", 2_100_000, source="arctic",
                                  jpeg_sizes=(("**/cropped_images/*/*/0/*.jpg", (600, 840, 55)),
                                              ("**/cropped_images/*/*/[1-8]/*.jpg", (1000, 1000, 55))),
                                  camera_size=(2800, 2000), flags=(("cropped_images", True),),
                                  convert_args=("--images", "cropped_images"), drop="arctic_data/data/images"),
}
SEPARATE = {"mow": "bench_mow.py (single images: seconds per entry against HACO's labelling)",
            "contactpose": "bench_contactpose.py (its release holds PNGs, which this bench's JPEG swap does not fit)",
            "egopressure": "bench_egopressure.py (camera-frames per second and memory as sequences grow)"}


def registry_source(key: str) -> str:
    """The registered source a BENCH key converts (arctic_cropped: arctic)."""
    return BENCH[key].source or key


def benchmarked_sources() -> tuple[list[str], list[str]]:
    """(the BENCH keys this bench converts, the registered sources it has no entry for), in registry order."""
    from converters.registry import NAMES

    keys = [key for name in NAMES for key in BENCH if registry_source(key) == name]
    covered = {registry_source(key) for key in keys}
    return keys, [n for n in NAMES if n not in covered and n not in SEPARATE]


def _base_jpeg(image: tuple[int, int, int]) -> bytes:
    from bench_store import _jpegs

    h, w, kb = image
    return _jpegs(h, w, kb, count=1)[0]


def replace_jpegs(raw: Path, source: str) -> int:
    """Every JPEG the writer wrote under ``raw``, replaced by a distinct one of the release's size (``source``: a
    BENCH key; its jpeg_sizes, where given, size each part of the tree)."""
    from bench_store import distinct_jpeg

    spec, n = BENCH[source], 0
    if not spec.jpegs.startswith("hdf5:"):
        for where, image in spec.jpeg_sizes or ((spec.jpegs, spec.image),):
            base = _base_jpeg(image)
            for p in sorted(raw.glob(where)):
                p.write_bytes(distinct_jpeg(base, str(p)))
                n += 1
        return n
    import h5py

    base = _base_jpeg(spec.image)
    _, files, name = spec.jpegs.split(":")
    for path in sorted(raw.glob(files)):
        with h5py.File(path, "r+") as f:
            for clip in list(f["data"]):
                group = f["data"][clip]
                count = group[name].shape[0]
                del group[name]
                ds = group.create_dataset(name, (count,), dtype=h5py.vlen_dtype(np.uint8))
                for i in range(count):
                    ds[i] = np.frombuffer(distinct_jpeg(base, f"{path.name}/{clip}/{i}"), np.uint8)
                n += count
    return n


def write_raw(source: str, raw: Path, mano_dir: Path, quick: bool) -> list[str]:
    """The source's synthetic dataset under ``raw``, JPEGs replaced; returns its hope-convert argv (STORE: the
    output store)."""
    import shutil

    from converters.registry import source as registered
    from converters.synth_datasets import make_sequences, write_dataset

    spec, name = BENCH[source], registry_source(source)
    width, height = spec.camera_size
    seqs = make_sequences(name, spec.sequences, spec.frames[0 if quick else 1], 0, mano_dir, render=False,
                          num_cameras=spec.cameras, width=width, height=height)
    estimates = "hope" if registered(name).reads_estimates else None  # else the release's own MANO fits
    ds = write_dataset(name, raw, seqs, mano_dir, estimates=estimates, flags=dict(spec.flags))
    for folder in raw.glob(spec.drop) if spec.drop else ():
        shutil.rmtree(folder)  # not read, and not counted as read: the release holds no such folder
    replace_jpegs(raw, source)
    return ds.commands("STORE")[0] + list(spec.convert_args)


class _Built(Exception):
    def __init__(self, converter):
        super().__init__("converter built")
        self.converter = converter


def converter_of(argv: list) -> object:
    """The converter `hope-convert ARGV` builds, not run: the command runs up to its conversion, stopped there."""
    import converters.conversion as conversion
    from converters.cli import app

    def stop(converter, *args, **kwargs):
        raise _Built(converter)

    real, conversion.run_conversion = conversion.run_conversion, stop
    try:
        app(args=[str(a) for a in argv], standalone_mode=False)
    except _Built as built:
        return built.converter
    finally:
        conversion.run_conversion = real
    raise RuntimeError(f"hope-convert {argv[0]}: the command ended before its conversion")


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
    """What the converter reads: every file under RAW but hope-predict's try-out video (RAW/example)."""
    from converters.synth_datasets import EXAMPLE

    return sum(p.stat().st_size for p in root.rglob("*")
               if p.is_file() and p.relative_to(root).parts[0] != EXAMPLE)


def time_conversions(argv: list, folder: Path) -> dict:
    """Wall, parent, worker and writer CPU of converting with 1 and 2 workers (into FOLDER/store1, store2)."""
    from converters.conversion import run_conversion

    result = {}
    for workers in (1, 2):
        out = folder / f"store{workers}"
        conv = converter_of([out if a == "STORE" else a for a in argv])
        me0, kids0 = _cpu()
        t0 = time.perf_counter()
        with _WriterClock() as clock:
            report = run_conversion(conv, out, workers=workers, progress=False)
        wall = time.perf_counter() - t0
        me1, kids1 = _cpu()
        result[workers] = {"wall": wall, "parent_cpu": me1 - me0, "worker_cpu": kids1 - kids0,
                           "writer_cpu": clock.seconds, "frames": report.frames}
    return result


def profile_conversion(argv: list, folder: Path) -> dict[str, float]:
    """CPU seconds per stage of a 1-worker conversion under cProfile (into FOLDER/store_profiled)."""
    from convert_stages import profiled

    from converters.conversion import run_conversion

    out = folder / "store_profiled"
    conv = converter_of([out if a == "STORE" else a for a in argv])
    return profiled(run_conversion, conv, out, workers=1, progress=False)[1]


def source_row(source: str, result: dict, raw_bytes: int, store: Path, disk: float) -> dict:
    """The source's figures and its 16-core projection, from the 1-worker run."""
    from hope_data.store import open_store

    counts = open_store(store).manifest["counts"]
    frames, images = counts["frames"], counts["distinct_images"]
    store_bytes = sum(p.stat().st_size for p in (store / "frames.zarr").rglob("*") if p.is_file())
    one, two = result[1], result[2]
    writer_s = one["writer_cpu"] / frames                      # the writing process, per frame
    convert_s = (one["parent_cpu"] - one["writer_cpu"]) / frames  # a worker's share, per frame
    io_mb = (raw_bytes + store_bytes) / frames / 1e6            # read + written per frame
    limits = {"cpu": (CORES - 1) / max(convert_s, 1e-9), "writer": 1 / max(writer_s, 1e-9),
              "disk": disk / io_mb}
    rate16 = min(limits.values())
    spec = BENCH[source]
    release_frames = spec.release_count * (frames / max(images, 1) if spec.release_counts == "images" else 1)
    return {
        "name": f"convert_{source}", "value": images / one["parent_cpu"], "unit": "images/s/core",
        "frames_per_s_per_core": frames / one["parent_cpu"],
        "jpeg_kb": spec.image[2], "frames": frames, "distinct_images": images,
        "wall_1_worker_s": one["wall"], "wall_2_workers_s": two["wall"],
        "scaling_2_over_1": one["wall"] / two["wall"],
        "convert_cpu_ms_per_frame": convert_s * 1e3, "writer_cpu_us_per_frame": writer_s * 1e6,
        "writer_share_of_cpu": writer_s / (writer_s + convert_s),
        "store_mb_per_1000_frames": store_bytes / frames * 1000 / 1e6,
        "projected_frames_per_s_16_cores": rate16,
        "projected_hours_536k_frames_16_cores": PAPER_FRAMES / rate16 / 3600,
        "projected_hours_release_16_cores": release_frames / rate16 / 3600,
        "release": spec.release, "bound": min(limits, key=limits.get),
        "writer_limit_frames_per_s": limits["writer"], "disk_limit_frames_per_s": limits["disk"],
    }


def run(quick: bool, only: list[str] | None = None) -> list[dict]:
    """Every benchmarked source's row (`only`: just these sources, e.g. `--only arctic` on the command line)."""
    import cv2
    import torch
    from convert_stages import stage_fields

    from hope_data.standin import write_standin_mano

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    sources, missing = benchmarked_sources()
    if only:
        sources, missing = [s for s in sources if s in only], []
    rows = [{"name": f"convert_{source}", "value": None, "unit": "", "note": "not measured: no entry in BENCH"}
            for source in missing]
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        mano_dir = tmp / "mano"
        write_standin_mano(mano_dir)
        disk = _disk_mb_per_s(tmp, 64 if quick else 256)
        rows.append({"name": "disk_write_fsync", "value": disk, "unit": "MB/s"})
        for source in sources:
            raw = tmp / source / "raw"
            argv = write_raw(source, raw, mano_dir, quick)
            result = time_conversions(argv, tmp / source)
            row = source_row(source, result, _raw_bytes(raw), tmp / source / "store1", disk)
            row.update(stage_fields(profile_conversion(argv, tmp / source), row["distinct_images"]))
            rows.append(row)
    return rows


if __name__ == "__main__":
    only = sys.argv[sys.argv.index("--only") + 1].split(",") if "--only" in sys.argv else None
    for row in run("--quick" in sys.argv, only):
        extra = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in row.items()
                 if k not in ("name", "value", "unit")}
        value = "n/a" if row["value"] is None else f"{row['value']:.2f}"
        print(f"{row['name']:<22} {value:>10} {row['unit']:<14} {json.dumps(extra)}")

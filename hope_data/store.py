"""HOPE stores: a zarr v3 group of frames plus a manifest written last (DESIGN section 3).

Writing goes into ``OUT/.staging`` and is published atomically: ``manifest.json`` appears only
after every array is complete, so an interrupted run never looks like a finished store. One
writer per store: the writer holds ``hope_data.lock.exclusive_lock`` from before it touches the
staging area until it publishes or closes.

Layout (schema 2; ``schemas/hope_schema_v1.json`` "array_layout" says it for readers):
- frame-axis arrays are buffered per field and written as whole chunks (a partial last chunk only
  at checkpoints), with no empty-chunk scan; every chunk is written, so a missing chunk is damage,
  never a fill value;
- each unit's distinct JPEGs form one chunk-aligned region of ``image_bytes``; frame i's JPEG is
  ``image_bytes[image_span[i, 0]:image_span[i, 1]]`` and frames showing the same image (ARCTIC's
  two hands) share one span. The process that converted the unit writes its region's chunk files
  and the writer renames them into place: the writing process never copies image bytes;
- sha256 of every file is taken as it is written (for the manifest), not re-read at publish.

Resume: ``progress.json`` is written at checkpoints (every ``checkpoint_seconds``, 30 s unless
``HOPE_CHECKPOINT_SECONDS`` says otherwise, and at close) with the partial last chunk of every
array; ``--resume`` continues after the last checkpoint. Reading checks every file it reads
against the manifest (``verify=True``) and keeps a small cache of decoded chunks.
"""
from __future__ import annotations

import asyncio
import contextlib
import functools
import hashlib
import json
import math
import os
import shutil
import time
import uuid
from collections import OrderedDict
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from hope_data.checks import check_values, finite_mano_mask
from hope_data.errors import HopeError
from hope_data.schema import (FRAME_FIELDS, NUM_VERTICES, SCHEMA_MAJOR, SCHEMA_VERSION, STORE_FIELDS, FieldSpec,
                              check_attrs, check_frames, check_major, fill_value, schema)

MANIFEST = "manifest.json"
FRAMES = "frames.zarr"
STAGING = ".staging"
PROGRESS = "progress.json"
CHECKSUM_LOG = "checksums.log"  # sha256 of every file written, appended at checkpoints
UNITS = "units"                 # scratch: one folder per unit whose image region is being written
IMAGE_CHUNK_BYTES = 1 << 20     # image_bytes chunk when no unit with images has set it
IMAGE_CHUNK_RANGE = (1 << 16, 1 << 22)
CHUNK_FRAMES_RANGE = (16, 256)  # frames per chunk of the per-vertex fields
SMALL_CHUNK_RANGE = (256, 1024)  # frames per chunk of the other frame-axis arrays
CHECKPOINT_SECONDS = 30.0       # default; HOPE_CHECKPOINT_SECONDS overrides
CACHE_BYTES = 64 << 20          # decoded chunks a Store keeps (per process)
LAYOUT_FIELDS = ("track", "image_span")  # frame-axis store fields the writer fills itself
# Reading a store from elsewhere (hope_data.bounded): caps on what one file may hold.
MAX_MANIFEST_BYTES = 256 << 20   # manifest.json (a million chunk entries is ~150 MB)
MAX_METADATA_BYTES = 64 << 20    # one zarr.json (the track table's attributes are the largest)
MAX_PROGRESS_BYTES = 256 << 20   # .staging/progress.json
MAX_CHUNK_BYTES = 512 << 20      # one decoded chunk (the writer's largest: 4 MiB of JPEG, ~20 MB of tokens)
# what the toolkit writes (zstd: schema-1 stores); nothing else is decoded. blosc and zstd chunks declare their
# decoded size in a header, checked against the array's chunk before decoding.
ALLOWED_CODECS = ("bytes", "blosc", "zstd", "transpose", "crc32c")
NUMERIC_DATA_TYPES = ("bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64",
                      "float16", "float32", "float64")


# -- layout -------------------------------------------------------------------------------------
def chunk_frames_for(lengths) -> int:
    """Frames per chunk of the per-vertex fields: a power of two near half the median track length.

    Training reads whole tracks, so a chunk of about half a track keeps the bytes decoded per track
    within ~1.5x of the bytes used while keeping the number of chunk files low.
    """
    median = float(np.median(np.asarray(lengths, dtype=np.float64))) if len(lengths) else 1.0
    c = 2 ** int(math.floor(math.log2(max(median / 2.0, 1.0))))
    return int(min(max(c, CHUNK_FRAMES_RANGE[0]), CHUNK_FRAMES_RANGE[1]))


def image_chunk_for(unit_image_bytes: int) -> int:
    """image_bytes chunk size: a power of two near 1/16 of a unit's distinct JPEG bytes, in [64 KiB, 4 MiB].

    A unit's images start at a chunk boundary and its last chunk is zero-padded (JPEG bytes are not
    worth compressing), so the padding stays near 3 % of the images while chunk files stay few.
    """
    c = 2 ** int(math.floor(math.log2(max(unit_image_bytes / 16.0, 1.0))))
    return int(min(max(c, IMAGE_CHUNK_RANGE[0]), IMAGE_CHUNK_RANGE[1]))


def small_chunk_frames(chunk_frames: int) -> int:
    """Frames per chunk of the small frame-axis arrays (MANO, K, time, track, spans: < 200 B a frame)."""
    return int(min(max(4 * chunk_frames, SMALL_CHUNK_RANGE[0]), SMALL_CHUNK_RANGE[1]))


def _codec(dtype: np.dtype):
    """blosc lz4: it encodes ~5x faster than zstd clevel 3 for a similar size on these labels; masks
    bit-shuffled (8 vertices a byte), numbers byte-shuffled. JPEG bytes take no codec at all."""
    from zarr.codecs import BloscCodec

    return BloscCodec(cname="lz4", clevel=5, shuffle="bitshuffle" if dtype == np.bool_ else "shuffle")


def _legacy_store_fields(major: int) -> dict[str, FieldSpec]:
    """Store fields of an older layout (kept readable), from the schema file's superseded entries."""
    entries = schema().get("superseded_store_fields", {}).get(str(major), {})
    return {k: FieldSpec(k, np.dtype(v["dtype"]), tuple(v["dims"]), (), None, v["description"])
            for k, v in entries.items()}


@dataclass
class Track:
    """One hand seen from one camera over one sequence, as a converter produces it."""

    track_id: str
    split: str
    side: str
    camera: str
    sequence: str
    frames: dict[str, np.ndarray]
    images: list[bytes]
    meta: dict = field(default_factory=dict)

    @staticmethod
    def empty_labels(n: int) -> dict[str, np.ndarray]:
        """Every per-frame field filled with its 'absent' value (masks false, distance NaN)."""
        out = {}
        for name, spec in FRAME_FIELDS.items():
            out[name] = np.full((n, *spec.tail_shape), fill_value(name), dtype=spec.dtype)
        return out


@dataclass(frozen=True)
class TrackInfo:
    index: int
    track_id: str
    sequence: str
    split: str
    side: str
    camera: str
    start: int
    length: int
    meta: dict


def _atomic_write_json(path: Path, obj, indent: int | None = 1) -> None:
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(obj, f, indent=indent, sort_keys=True, default=_json_default)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def _plain(obj):
    return json.loads(json.dumps(obj, default=_json_default))


def sha256_file(path: Path, bufsize: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(bufsize):
            h.update(chunk)
    return h.hexdigest()


def file_checksums(root: Path, sub: str) -> dict[str, dict]:
    """{relative path: {bytes, sha256}} for every file below root/sub."""
    out = {}
    base = root / sub
    for p in sorted(base.rglob("*")):
        if p.is_file():
            out[p.relative_to(root).as_posix()] = {"bytes": p.stat().st_size, "sha256": sha256_file(p)}
    return out


class StoreWriteError(HopeError):
    """The disk refused a write (full, read-only, quota, file-size limit): fatal for the whole run, not
    the fault of the unit being written."""


@contextlib.contextmanager
def _disk_errors(where):
    """A failing disk becomes one line naming the file (StoreWriteError)."""
    try:
        yield
    except OSError as e:
        what = e.filename or where
        raise StoreWriteError(f"{what}: cannot write the store ({e.strerror or e}); free space or fix permissions, "
                              "then run again with --resume") from None


# -- zarr metadata from elsewhere --------------------------------------------------------------------
def _chunk_allowance(chunk_bytes: int) -> int:
    """Most bytes an encoded chunk of `chunk_bytes` decoded bytes may take (blosc adds at most a header and
    a few bytes a block)."""
    return chunk_bytes + chunk_bytes // 64 + 4096


def _check_node(meta, where: str, name: str) -> tuple[int, str | None] | None:
    """(decoded chunk bytes, compressor 'blosc' / 'zstd' / None) of an array's metadata, None for a group; HopeError for anything the
    toolkit would not decode safely."""
    at = f"{where}: " + (f"member '{name}': " if name else "")
    if not isinstance(meta, dict):
        raise HopeError(f"{at}zarr metadata is not a JSON object")
    node = meta.get("node_type")
    if meta.get("zarr_format") != 3 or node not in ("group", "array"):
        raise HopeError(f"{at}field 'node_type'/'zarr_format' is {node!r}/{meta.get('zarr_format')!r}, expected a "
                        "zarr v3 group or array")
    if node == "group":
        return None
    codecs = meta.get("codecs")
    if not isinstance(codecs, list) or not codecs:
        raise HopeError(f"{at}field 'codecs' is not a list of codecs")
    compressors = []
    for c in codecs:
        cname = c.get("name") if isinstance(c, dict) else c
        if not isinstance(cname, str) or cname not in ALLOWED_CODECS:
            raise HopeError(f"{at}field 'codecs' names codec {str(cname)[:60]!r}, which this toolkit does not decode "
                            f"(allowed: {', '.join(ALLOWED_CODECS)}); not read")
        if cname in ("blosc", "zstd"):
            compressors.append(cname)
    if len(compressors) > 1:
        raise HopeError(f"{at}field 'codecs' chains {' and '.join(compressors)}; one compressor is read")
    dtype = meta.get("data_type")
    if not isinstance(dtype, str) or dtype not in NUMERIC_DATA_TYPES:
        raise HopeError(f"{at}field 'data_type' is {str(dtype)[:60]!r}, expected a numeric type "
                        f"({', '.join(NUMERIC_DATA_TYPES)})")
    grid = meta.get("chunk_grid")
    chunk = grid.get("configuration", {}).get("chunk_shape") if isinstance(grid, dict) else None
    shape = meta.get("shape")
    if (not isinstance(grid, dict) or grid.get("name") != "regular" or not isinstance(chunk, list)
            or not isinstance(shape, list) or len(chunk) != len(shape) or len(shape) > 32
            or not all(type(n) is int and n >= 1 for n in chunk) or not all(type(n) is int and n >= 0 for n in shape)):
        raise HopeError(f"{at}field 'chunk_grid'/'shape' is not a regular grid of positive chunk sizes")
    nbytes = math.prod(chunk) * np.dtype(dtype).itemsize
    if nbytes > MAX_CHUNK_BYTES:
        raise HopeError(f"{at}field 'chunk_grid' declares chunks of {nbytes} bytes, more than the "
                        f"{MAX_CHUNK_BYTES >> 20} MiB this toolkit decodes; not read")
    return nbytes, (compressors[0] if compressors else None)


def _declared_size(data: bytes, compressor: str) -> int | None:
    """Decoded bytes a blosc or zstd chunk declares in its header (None: it declares none)."""
    if compressor == "blosc":  # version, versionlz, flags, typesize, nbytes, blocksize, cbytes
        return int.from_bytes(data[4:8], "little") if len(data) >= 16 else None
    if len(data) < 6 or data[:4] != b"\x28\xb5\x2f\xfd":  # a zstd frame
        return None
    fhd = data[4]
    fcs_flag, single, dict_flag = fhd >> 6, (fhd >> 5) & 1, fhd & 3
    pos = 5 + (0 if single else 1) + (0, 1, 2, 4)[dict_flag]
    size = (1 if single else 0, 2, 4, 8)[fcs_flag]
    if size == 0 or len(data) < pos + size:
        return None
    value = int.from_bytes(data[pos:pos + size], "little")
    return value + 256 if size == 2 else value


def check_zarr_metadata(raw: bytes, where: str) -> dict[str, tuple[int, str | None]]:
    """Parse one zarr.json (depth-capped) and check it and any consolidated member metadata: codecs in
    ALLOWED_CODECS, numeric data types, chunks within MAX_CHUNK_BYTES. Returns {member path ('' for this
    node): (decoded chunk bytes, compressor)} for the arrays it describes."""
    from hope_data.bounded import parse_json

    meta = parse_json(raw, where)
    out = {}
    info = _check_node(meta, where, "")
    if info is not None:
        out[""] = info
    consolidated = meta.get("consolidated_metadata")
    if consolidated is not None:
        members = consolidated.get("metadata") if isinstance(consolidated, dict) else None
        if not isinstance(members, dict):
            raise HopeError(f"{where}: field 'consolidated_metadata' is not an object of member metadata")
        for name, sub in members.items():
            info = _check_node(sub, where, str(name))
            if info is not None:
                out[str(name)] = info
    return out


# -- zarr store wrappers ---------------------------------------------------------------------------
@functools.lru_cache(maxsize=1)
def _wrappers():
    """The two zarr store wrappers, built on first use (importing zarr costs ~1 s of start-up)."""
    from zarr.storage import WrapperStore

    class RecordingStore(WrapperStore):
        """Writes through to a zarr store and remembers (bytes, sha256) of every key it writes, so that
        publishing never re-reads what was just written."""

        def __init__(self, store, records: dict | None = None):
            super().__init__(store)
            self.records: dict[str, tuple[int, str]] = {} if records is None else records
            self.dirty: set[str] = set()

        def _with_store(self, store):
            return type(self)(store, self.records)

        def note(self, key: str, size: int, digest: str) -> None:
            self.records[key] = (size, digest)
            self.dirty.add(key)

        async def set(self, key, value) -> None:
            data = value.as_numpy_array()
            await self._store.set(key, value)
            self.note(key, int(data.nbytes), hashlib.sha256(data).hexdigest())

        async def set_if_not_exists(self, key, value) -> None:
            if not await self._store.exists(key):
                await self.set(key, value)

        async def _set_many(self, values) -> None:
            for key, value in values:
                await self.set(key, value)

        def forget(self, key: str) -> None:
            if self.records.pop(key, None) is not None:
                self.dirty.add(key)

        async def delete(self, key) -> None:
            await self._store.delete(key)
            self.forget(key)

        def flush_log(self, path: Path) -> None:
            """Append the records changed since the last flush (a deleted key is logged as '-')."""
            if not self.dirty:
                return
            lines = []
            for key in sorted(self.dirty):
                size, digest = self.records.get(key, (-1, "-"))
                lines.append(f"{digest} {size} {key}\n")
            with open(path, "a", encoding="utf-8") as f:
                f.writelines(lines)
                f.flush()
                os.fsync(f.fileno())
            self.dirty.clear()

        @staticmethod
        def read_log(path: Path) -> dict[str, tuple[int, str]]:
            from hope_data.bounded import read_bytes

            records: dict[str, tuple[int, str]] = {}
            raw = read_bytes(path, max_bytes=MAX_PROGRESS_BYTES, what=CHECKSUM_LOG, missing_ok=True)
            for i, line in enumerate((raw or b"").decode("utf-8", "replace").splitlines()):
                parts = line.split(" ", 2)
                if len(parts) != 3 or not parts[1].lstrip("-").isdigit():
                    raise HopeError(f"{path}: line {i + 1} is not '<sha256> <bytes> <key>'; run again without --resume")
                digest, size, key = parts
                if digest == "-":
                    records.pop(key, None)
                else:
                    records[key] = (int(size), digest)
            return records

    class VouchedStore(WrapperStore):
        """Read-only view that reads every key itself, bounded (`hope_data.bounded`), and returns only
        bytes that are safe to hand to zarr and, with a manifest, that it vouches for.

        - each key is read as a regular file inside the store (or one bounded GET), at most the size
          the manifest lists (else the array's largest possible chunk, or MAX_METADATA_BYTES for a
          `zarr.json`); a FIFO, device or symbolic link leaving the store is refused unread;
        - every `zarr.json` is parsed here first: depth-capped JSON, only the codecs the toolkit writes
          (ALLOWED_CODECS; `numcodecs.pickle` and friends are refused naming the file and the codec),
          numeric data types, and chunks of at most MAX_CHUNK_BYTES decoded;
        - a blosc chunk whose header declares more bytes than its array's chunk holds is refused before
          it is inflated;
        - with `files` (verify): every key read must be listed in the manifest with the same size and
          sha256; a listed key that is missing (deleted, HTTP 404) is an error, never a fill value. In a
          schema-2 store every chunk was written, so an unlisted chunk key is an error too; only
          metadata probes (``zarr.json`` of a member that does not exist) read as absent.
        """

        def __init__(self, store, files: dict[str, dict] | None, where: str, every_chunk_written: bool,
                     root=None, arrays: dict | None = None):
            super().__init__(store)
            self.files, self.where, self.every_chunk_written = files, where, every_chunk_written
            self.root = root  # a local folder (Path) or a URL (str) the keys are read under
            self.arrays = {} if arrays is None else arrays  # array prefix -> (chunk bytes, blosc?)

        def _with_store(self, store):
            return type(self)(store, self.files, self.where, self.every_chunk_written, self.root, self.arrays)

        def _cap(self, key: str) -> int:
            if key.endswith("zarr.json"):
                return MAX_METADATA_BYTES
            info = self.arrays.get(key.rsplit("/c/", 1)[0] if "/c/" in key else "")
            return _chunk_allowance(MAX_CHUNK_BYTES if info is None else info[0])

        def _read(self, key: str, cap: int) -> bytes | None:
            from hope_data.bounded import read_bytes

            if self.root is None:  # no location known: the wrapped store reads (tests of other stores)
                return None
            if isinstance(self.root, Path):
                return read_bytes(self.root / key, max_bytes=cap, what="this key", missing_ok=True, root=self.root.parent)
            return read_bytes(_join(self.root, key), max_bytes=cap, what="this key", missing_ok=True)

        async def get(self, key, prototype, byte_range=None):
            from hope_data.bounded import TooLarge

            want = None if self.files is None else self.files.get(key)
            cap = int(want["bytes"]) if want is not None else self._cap(key)
            try:
                data = await asyncio.to_thread(self._read, key, cap)
            except TooLarge as e:
                size = f"{e.size} bytes" if e.size is not None else f"more than {cap} bytes"
                if want is not None:
                    raise HopeError(f"{self.where}/{key}: {size}, {MANIFEST} says {want['bytes']}; the store is "
                                    "damaged: run `hope-convert verify` on it") from None
                raise HopeError(f"{self.where}/{key}: {size}, more than this key may hold; not read") from None
            except HopeError as e:  # a special file, a link leaving the store, a failed or timed-out read
                why = str(e).split(": ", 1)[1] if ": " in str(e) else str(e)
                raise HopeError(f"{self.where}/{key}: {why}") from None
            except Exception as e:  # noqa: BLE001 - a file-system failure: say so, do not read it as absent
                why = " ".join(f"{type(e).__name__}: {e}".split())
                raise HopeError(f"{self.where}/{key}: cannot be read ({why})") from None
            if data is None:
                if want is not None:
                    raise HopeError(f"{self.where}/{key}: listed in {MANIFEST} but missing (deleted, or not served: "
                                    "HTTP 404); the store is damaged: run `hope-convert verify` on it")
                if self.files is not None and self.every_chunk_written and not key.endswith("zarr.json"):
                    raise HopeError(f"{self.where}/{key}: chunk missing and not listed in {MANIFEST}; the store is "
                                    "damaged (every chunk of a schema-2 store is written)")
                return None
            if self.files is not None:
                if want is None:
                    raise HopeError(f"{self.where}/{key}: not listed in {MANIFEST}; the manifest does not vouch for "
                                    "it (changed after publishing?)")
                if len(data) != int(want["bytes"]):
                    raise HopeError(f"{self.where}/{key}: {len(data)} bytes, {MANIFEST} says {want['bytes']}; the "
                                    "store is damaged: run `hope-convert verify` on it")
                digest = await asyncio.to_thread(lambda: hashlib.sha256(data).hexdigest())
                if digest != want["sha256"]:
                    raise HopeError(f"{self.where}/{key}: sha256 differs from {MANIFEST} (content changed since "
                                    "publishing); the store is damaged: run `hope-convert verify` on it")
            if key.endswith("zarr.json"):
                prefix = key[:-len("zarr.json")]
                for member, info in check_zarr_metadata(data, f"{self.where}/{key}").items():
                    self.arrays[(prefix + member).rstrip("/")] = info
            else:
                self._check_chunk(key, data)
            n = len(data)
            if byte_range is None:
                return prototype.buffer.from_bytes(data)
            from zarr.abc.store import OffsetByteRequest, RangeByteRequest, SuffixByteRequest

            if isinstance(byte_range, RangeByteRequest):
                lo, hi = byte_range.start, byte_range.end
            elif isinstance(byte_range, OffsetByteRequest):
                lo, hi = byte_range.offset, n
            elif isinstance(byte_range, SuffixByteRequest):
                lo, hi = max(0, n - byte_range.suffix), n
            else:
                raise TypeError(f"unexpected byte range {byte_range!r}")
            return prototype.buffer.from_bytes(data[lo:hi])

        def _check_chunk(self, key: str, data: bytes) -> None:
            info = self.arrays.get(key.rsplit("/c/", 1)[0] if "/c/" in key else "")
            if info is None or info[1] is None:
                return
            declared = _declared_size(data, info[1])
            if declared is None or declared > info[0]:
                said = "no decoded size" if declared is None else f"{declared} decoded bytes"
                raise HopeError(f"{self.where}/{key}: {info[1]} chunk declares {said}, its array's chunks hold "
                                f"{info[0]}; refused before decoding")

        async def get_partial_values(self, prototype, key_ranges):
            return [await self.get(key, prototype, rng) for key, rng in key_ranges]

        async def _get_many(self, requests):
            for key, prototype, rng in requests:
                yield key, await self.get(key, prototype, rng)

    return RecordingStore, VouchedStore


# -- statistics ------------------------------------------------------------------------------------
class _Stats:
    """Running per-split counts and per-vertex label coverage, kept across resumes and mergeable
    (workers compute a unit's counts, the writer adds them up)."""

    def __init__(self, state: dict | None = None):
        s = state or {}
        self.frames = int(s.get("frames", 0))
        self.tracks = int(s.get("tracks", 0))
        self.images = int(s.get("images", 0))
        self.distinct_images = int(s.get("distinct_images", 0))
        self.distinct_image_bytes = int(s.get("distinct_image_bytes", 0))
        self.mano_valid = int(s.get("mano_valid", 0))
        self.splits = {k: dict(v) for k, v in s.get("splits", {}).items()}
        self.sides = dict(s.get("sides", {}))
        self.pressure_valid = np.asarray(s.get("pressure_valid", np.zeros(NUM_VERTICES)), dtype=np.int64)
        self.contact_valid = np.asarray(s.get("contact_valid", np.zeros(NUM_VERTICES)), dtype=np.int64)
        self.contact = np.asarray(s.get("contact", np.zeros(NUM_VERTICES)), dtype=np.int64)
        self.pressure_sum = float(s.get("pressure_sum", 0.0))
        self.pressure_max = float(s.get("pressure_max", 0.0))

    def add(self, track: Track) -> None:
        f = track.frames
        n = f["pressure"].shape[0]
        self.frames += n
        self.tracks += 1
        self.images += sum(1 for b in track.images if b)
        self.mano_valid += int(f["mano_valid"].sum())
        sp = self.splits.setdefault(track.split, {"tracks": 0, "frames": 0})
        sp["tracks"] += 1
        sp["frames"] += n
        self.sides[track.side] = self.sides.get(track.side, 0) + 1
        self.pressure_valid += f["pressure_valid"].sum(0)
        self.contact_valid += f["contact_valid"].sum(0)
        self.contact += f["contact"].sum(0)
        pv = f["pressure"][f["pressure_valid"]]
        if pv.size:
            self.pressure_sum += float(pv.sum(dtype=np.float64))
            self.pressure_max = max(self.pressure_max, float(pv.max()))

    def merge(self, other: "_Stats") -> None:
        for name in ("frames", "tracks", "images", "distinct_images", "distinct_image_bytes", "mano_valid",
                     "pressure_sum"):
            setattr(self, name, getattr(self, name) + getattr(other, name))
        for split, c in other.splits.items():
            sp = self.splits.setdefault(split, {"tracks": 0, "frames": 0})
            sp["tracks"] += c["tracks"]
            sp["frames"] += c["frames"]
        for side, c in other.sides.items():
            self.sides[side] = self.sides.get(side, 0) + c
        self.pressure_valid += other.pressure_valid
        self.contact_valid += other.contact_valid
        self.contact += other.contact
        self.pressure_max = max(self.pressure_max, other.pressure_max)

    def state(self) -> dict:
        return {"frames": self.frames, "tracks": self.tracks, "images": self.images,
                "distinct_images": self.distinct_images, "distinct_image_bytes": self.distinct_image_bytes,
                "mano_valid": self.mano_valid, "splits": self.splits, "sides": self.sides,
                "pressure_valid": self.pressure_valid.tolist(), "contact_valid": self.contact_valid.tolist(),
                "contact": self.contact.tolist(), "pressure_sum": self.pressure_sum,
                "pressure_max": self.pressure_max}

    def summary(self) -> dict:
        n = max(self.frames, 1)
        npv = int(self.pressure_valid.sum())
        return {
            "frames": self.frames, "tracks": self.tracks, "frames_with_image": self.images,
            "distinct_images": self.distinct_images, "distinct_image_bytes": self.distinct_image_bytes,
            "frames_with_mano": self.mano_valid, "splits": self.splits, "sides": self.sides,
            "vertex_frames_pressure_valid": npv, "vertex_frames_contact_valid": int(self.contact_valid.sum()),
            "vertex_frames_in_contact": int(self.contact.sum()),
            "mean_valid_pressure": self.pressure_sum / npv if npv else None,
            "max_valid_pressure": self.pressure_max if npv else None,
            "vertices_with_pressure_labels": int((self.pressure_valid > 0).sum()),
            "vertices_with_contact_labels": int((self.contact_valid > 0).sum()),
            # Per-vertex coverage (fraction of frames): which vertices this source supervises.
            "coverage_pressure": np.round(self.pressure_valid / n, 4).tolist(),
            "coverage_contact": np.round(self.contact_valid / n, 4).tolist(),
            "contact_rate": np.round(self.contact / np.maximum(self.contact_valid, 1), 4).tolist(),
        }


def _progress_spec() -> dict:
    """What progress.json holds (StoreWriter._write_progress), field by field."""
    from hope_data.bounded import Int, ListOf, MapOf, Nullable, Num

    count = Int(0)
    per_vertex = ListOf(count, NUM_VERTICES)
    stats = {"frames": count, "tracks": count, "images": count, "distinct_images": count,
             "distinct_image_bytes": count, "mano_valid": count, "splits": MapOf({"tracks": count, "frames": count}),
             "sides": MapOf(count), "pressure_valid": per_vertex, "contact_valid": per_vertex, "contact": per_vertex,
             "pressure_sum": Num(), "pressure_max": Num()}
    track = {"track_id": str, "sequence": str, "split": str, "side": str, "camera": str, "meta": dict}
    return {"resume_key": dict, "layout": Int(0), "units_done": MapOf(count), "num_frames": count,
            "image_chunks": count, "image_chunk_bytes": Nullable(Int(1)), "track_meta": ListOf(track),
            "track_lengths": ListOf(Int(1)), "stats": stats}


def _resume_key(attrs: dict) -> dict:
    return {k: v for k, v in attrs.items() if k not in ("created", "converter")} | {
        "arguments": attrs.get("converter", {}).get("arguments")}


# -- one unit, prepared where it was converted ----------------------------------------------------------
def check_track_content(track: Track, attrs: dict, where: str) -> int:
    """Everything about one track the writer would refuse, except id uniqueness; returns its frames."""
    n = check_frames(track.frames, attrs, where)
    if n < 1:
        raise HopeError(f"{where}: has no frames")
    if len(track.images) != n:
        raise HopeError(f"{where}: field 'images' has {len(track.images)} entries for {n} frames")
    if track.side not in ("right", "left"):
        raise HopeError(f"{where}: field 'side' is {track.side!r}, expected right or left")
    bad = np.flatnonzero(np.asarray(track.frames["mano_valid"], bool) & ~finite_mano_mask(track.frames))
    if bad.size:  # the converters mask such frames; this is the net under them
        raise HopeError(f"{where}: field 'mano_valid' is true at frame {int(bad[0])} ({bad.size} frames) whose MANO "
                        "inputs are NaN or implausible (mask them: hope_data.checks.mask_mano)")
    check_values(track.frames, where)  # the rest of the value rules the readers apply too (camera_K, time, ...)
    return n


@dataclass
class PreparedUnit:
    """A unit's tracks ready to append: checked, concatenated per field, images deduplicated and
    already written as a chunk-aligned image region (in `region`, a scratch folder of the staging)."""

    unit: str
    tracks: list[dict]              # track_id, sequence, split, side, camera, meta, length
    frames: dict[str, np.ndarray]   # every FRAME_FIELDS array, tracks concatenated
    spans: np.ndarray               # (frames, 2) byte spans relative to the region; [0, 0] = no image
    region: dict | None             # {"folder", "chunk_bytes", "chunks": [(bytes, sha256)]}; None: no image
    stats: dict

    @property
    def num_frames(self) -> int:
        return int(self.spans.shape[0])


def prepare_unit(unit: str, tracks: list[Track], attrs: dict, scratch: Path,
                 image_chunk_bytes: int | None = None) -> PreparedUnit:
    """Check a unit's tracks, concatenate them and write their distinct JPEGs once (raises HopeError).

    Runs in the worker that converted the unit, so the writing process never touches image bytes.
    image_chunk_bytes: the store's image_bytes chunk (None: the store has none yet, choose one).
    Identical JPEG bytes within the unit (ARCTIC's two hands of one view, a frozen camera) are stored
    once and share one span; equality is exact (candidates found by length and last bytes, then
    compared byte for byte).
    """
    taken: set[str] = set()
    for t in tracks:
        where = f"{unit}: track {t.track_id}"
        check_track_content(t, attrs, where)
        if t.track_id in taken:
            raise HopeError(f"{where}: field 'track_id' is not unique in the store")
        taken.add(t.track_id)
    frames = {name: np.concatenate([t.frames[name] for t in tracks]) for name in FRAME_FIELDS}
    total = sum(len(t.images) for t in tracks)
    spans = np.zeros((total, 2), np.int64)
    # Candidates by (length, last 64 bytes), confirmed by comparing the bytes: exact, and no pass over
    # every byte (a JPEG's header is the same for a whole camera, its end is not).
    distinct: dict[tuple, list[tuple[bytes, tuple[int, int]]]] = {}
    order: list[bytes] = []
    pos = i = 0
    for t in tracks:
        for b in t.images:
            if b:
                candidates = distinct.setdefault((len(b), bytes(b[-64:])), [])
                span = next((sp for other, sp in candidates if other is b or other == b), None)
                if span is None:
                    span = (pos, pos + len(b))
                    candidates.append((b, span))
                    order.append(b)
                    pos += len(b)
                spans[i] = span
            i += 1
    stats = _Stats()
    for t in tracks:
        stats.add(t)
    stats.distinct_images, stats.distinct_image_bytes = len(order), pos
    chunk = image_chunk_bytes or image_chunk_for(pos)
    region = write_image_region(scratch, order, chunk) if order else None
    meta = [{"track_id": t.track_id, "sequence": t.sequence, "split": t.split, "side": t.side, "camera": t.camera,
             "meta": _plain(t.meta), "length": len(t.images)} for t in tracks]
    return PreparedUnit(unit, meta, frames, spans, region, stats.state())


def write_image_region(scratch: Path, images: list[bytes], chunk_bytes: int) -> dict:
    """Write `images` back to back as whole uncompressed `image_bytes` chunk files (zero-padded after the
    last image) in a scratch folder, hashing as it goes; the writer renames the files into the store.

    The JPEG bytes go to the kernel straight from the converter's buffers (gather writes, no copy);
    an uncompressed zarr chunk is exactly its bytes, so no codec is involved.
    """
    folder = Path(scratch) / uuid.uuid4().hex
    chunks: list[tuple[int, str]] = []
    pieces: list[memoryview] = []
    zeros = memoryview(bytes(chunk_bytes))
    digest, fill = hashlib.sha256(), 0

    def close_chunk() -> None:
        nonlocal digest, fill, pieces
        if fill < chunk_bytes:
            pieces.append(zeros[:chunk_bytes - fill])
            digest.update(pieces[-1])
        _write_pieces(folder / "c" / str(len(chunks)), pieces)
        chunks.append((chunk_bytes, digest.hexdigest()))
        digest, fill, pieces = hashlib.sha256(), 0, []

    try:
        with _disk_errors(folder):
            (folder / "c").mkdir(parents=True)
            for b in images:
                view = memoryview(b).cast("B")
                while len(view):
                    piece, view = view[:chunk_bytes - fill], view[chunk_bytes - fill:]
                    pieces.append(piece)
                    digest.update(piece)
                    fill += len(piece)
                    if fill == chunk_bytes:
                        close_chunk()
            if fill:
                close_chunk()
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    return {"folder": str(folder), "chunk_bytes": chunk_bytes, "chunks": chunks}


def _write_pieces(path: Path, pieces: list) -> None:
    """Write buffers to a new file with gather writes (os.writev), however many bytes each call takes."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        for i in range(0, len(pieces), 512):  # IOV_MAX is 1024 on Linux
            group = list(pieces[i:i + 512])
            while group:
                n = os.writev(fd, group)
                while group and n >= len(group[0]):
                    n -= len(group.pop(0))
                if group and n:
                    group[0] = group[0][n:]
    finally:
        os.close(fd)


def discard_prepared(prepared: PreparedUnit | None) -> None:
    if prepared is not None and prepared.region:
        shutil.rmtree(prepared.region["folder"], ignore_errors=True)


# -- writing ---------------------------------------------------------------------------------------
_SHUFFLES = {"noshuffle": 0, "shuffle": 1, "bitshuffle": 2}


class _ChunkFiles:
    """Encodes whole chunks of one zarr array with the array's own codecs and writes their files.

    Written by hand because zarr's per-chunk Python overhead (about 2 ms of CPU a chunk, several times
    the lz4 encoding itself) made the store writer the conversion's bottleneck. Only the payloads are
    ours: the array metadata, chunk keys and codec parameters are zarr's (read from the array), the
    encoder is numcodecs' Blosc that zarr itself calls, and zarr reads the chunks back (tested).
    Each file is written to a temporary name and renamed, so a crash never leaves half a chunk.
    """

    def __init__(self, root: Path, name: str, metadata: dict, note):
        import numcodecs

        codecs = metadata["codecs"]
        if len(codecs) != 2 or codecs[0]["name"] != "bytes" or codecs[1]["name"] != "blosc" or \
                codecs[0].get("configuration", {}).get("endian", "little") != "little":
            raise HopeError(f"{root / name}: codecs {codecs} are not the writer's own (bytes + blosc)")
        c = codecs[1]["configuration"]
        self.blosc = numcodecs.Blosc(cname=c["cname"], clevel=c["clevel"], shuffle=_SHUFFLES[c["shuffle"]],
                                     blocksize=c["blocksize"], typesize=c["typesize"])
        self.root, self.name, self.note = root, name, note
        self.ndim = len(metadata["shape"])
        self.dtype = np.dtype(str(metadata["data_type"]))
        self.chunk_shape = tuple(metadata["chunk_grid"]["configuration"]["chunk_shape"])
        self.made: set[str] = set()  # chunk folders known to exist (plain strings: this path is hot)

    def key(self, k: int) -> str:
        return "/".join(["c", str(k), *["0"] * (self.ndim - 1)])

    def write(self, k: int, block: np.ndarray) -> None:
        if block.dtype != self.dtype or block.shape != self.chunk_shape:  # the bytes would be read as garbage
            raise HopeError(f"{self.root / self.name}: chunk {k} is {block.dtype} {block.shape}, the array holds "
                            f"{self.dtype} {self.chunk_shape}")
        data = self.blosc.encode(np.ascontiguousarray(block).view(np.uint8).reshape(-1))
        key = self.key(k)
        path = os.path.join(self.root, self.name, key)
        folder = os.path.dirname(path)
        if folder not in self.made:
            os.makedirs(folder, exist_ok=True)
            self.made.add(folder)
        tmp = path + ".tmp"
        try:
            with open(tmp, "wb") as f:
                f.write(data)
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise
        self.note(f"{self.name}/{key}", len(data), hashlib.sha256(data).hexdigest())


def _remove_chunks_beyond(root: Path, name: str, count: int) -> list[str]:
    """Delete chunk files of array `name` with index >= count (left by a run that crashed after its last
    checkpoint); returns their keys."""
    top = root / name / "c"
    gone = []
    if top.is_dir():
        for entry in top.iterdir():
            if not entry.name.isdigit() or int(entry.name) >= count:
                files = [entry] if entry.is_file() else [p for p in entry.rglob("*") if p.is_file()]
                gone += [p.relative_to(root).as_posix() for p in files]
                shutil.rmtree(entry) if entry.is_dir() else entry.unlink()
    return gone


class _FrameWriter:
    """Appends along the frame axis of one array and writes whole chunks only; the partial last chunk
    is written padded at checkpoints and at the end, and rewritten once it fills."""

    def __init__(self, files: _ChunkFiles, chunk: int, tail_shape: tuple, fill, durable: int, tail):
        self.files, self.chunk, self.tail_shape, self.fill = files, int(chunk), tuple(tail_shape), fill
        self.base = durable // self.chunk * self.chunk  # frames before the buffer, all in whole chunks
        self.pieces: list[np.ndarray] = [tail] if tail is not None and len(tail) else []
        self.count = durable - self.base

    @property
    def total(self) -> int:
        return self.base + self.count

    def _block(self) -> np.ndarray:
        if len(self.pieces) != 1:
            self.pieces = [np.concatenate(self.pieces)]
        return self.pieces[0]

    def append(self, data: np.ndarray) -> None:
        self.pieces.append(data)
        self.count += len(data)
        if self.count >= self.chunk:
            block = self._block()
            whole = self.count // self.chunk
            for i in range(whole):
                self.files.write(self.base // self.chunk + i, block[i * self.chunk:(i + 1) * self.chunk])
            rest = block[whole * self.chunk:]
            self.pieces = [rest.copy()] if len(rest) else []
            self.base, self.count = self.base + whole * self.chunk, self.count - whole * self.chunk

    def write_tail(self) -> None:
        if self.count:
            block = self._block()
            padded = np.full((self.chunk, *self.tail_shape), self.fill, dtype=block.dtype)
            padded[:self.count] = block
            self.files.write(self.base // self.chunk, padded)


class StoreWriter:
    """Append tracks to a staging store; publish atomically when every unit is done.

    `add_track` / `add_tracks` take Track objects; `add_prepared` takes a unit prepared by
    `prepare_unit` in a worker. `mark_unit_done` records a completed unit; it is durable at the next
    checkpoint (every `checkpoint_seconds`, at `close` and at `publish`). Use as a context manager or
    call `close()`: the store's lock is held until `publish` or `close`.
    """

    def __init__(self, out: str | Path, attrs: dict, *, overwrite: bool = False, resume: bool = False,
                 chunk_frames: int | None = None, image_chunk_bytes: int | None = None,
                 checkpoint_seconds: float | None = None):
        from hope_data.lock import exclusive_lock

        self.out = Path(out)
        self.attrs = {"schema_version": SCHEMA_VERSION, "created": datetime.now(timezone.utc).isoformat(), **attrs}
        check_attrs(self.attrs, str(self.out))
        self.staging = self.out / STAGING
        self.scratch = self.staging / UNITS
        if checkpoint_seconds is None:
            checkpoint_seconds = float(os.environ.get("HOPE_CHECKPOINT_SECONDS", CHECKPOINT_SECONDS))
        self.checkpoint_seconds = float(checkpoint_seconds)
        self._fixed_chunk_frames = chunk_frames
        self.image_chunk_bytes = image_chunk_bytes  # None: chosen from the first unit with images
        self._lock = contextlib.ExitStack()
        self._lock.enter_context(exclusive_lock(self.out, "conversion"))  # before anything is touched
        self._open = True
        try:
            with _disk_errors(self.out):
                self._start(overwrite, resume)
        except BaseException:
            self._lock.close()
            self._open = False
            raise

    def _start(self, overwrite: bool, resume: bool) -> None:
        self._recover_interrupted_publish()
        if (self.out / MANIFEST).exists():
            if not overwrite:
                raise HopeError(f"{self.out}: a complete store exists (manifest.json); pass --overwrite to replace it")
            # Drop the manifest first: from here on the old store no longer looks complete.
            (self.out / MANIFEST).unlink()
            # the old store's derived files go too: its shards and an interrupted feature extraction
            for name in (FRAMES, "README.md", "wds", ".features-staging"):
                p = self.out / name
                if p.is_dir():
                    shutil.rmtree(p)
                elif p.exists():
                    p.unlink()
        progress = self.staging / PROGRESS
        if resume and progress.exists():
            self._open_staging(self._read_progress(progress))
        else:
            if self.staging.exists():
                shutil.rmtree(self.staging)
            self._create_staging()
        shutil.rmtree(self.scratch, ignore_errors=True)  # regions of units that never landed
        self.scratch.mkdir(parents=True, exist_ok=True)
        self._last_checkpoint = time.monotonic()
        self._unit_open = False

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- staging ---------------------------------------------------------------------------
    def _recover_interrupted_publish(self) -> None:
        """A publish killed between moving frames.zarr and the manifest: put the data back in staging."""
        if (self.out / FRAMES).is_dir() and not (self.out / MANIFEST).exists() \
                and (self.staging / PROGRESS).exists() and not (self.staging / FRAMES).exists():
            os.replace(self.out / FRAMES, self.staging / FRAMES)
            for name in (MANIFEST, "README.md"):
                (self.staging / name).unlink(missing_ok=True)

    def _zarr_group(self, mode: str):
        import zarr
        from zarr.storage import LocalStore

        recording = _wrappers()[0]
        log = self.staging / CHECKSUM_LOG
        self._records_store = recording(LocalStore(self.staging / FRAMES),
                                        recording.read_log(log) if mode == "r+" else None)
        self._arrays: dict = {}
        return zarr.open_group(store=self._records_store, mode=mode, zarr_format=3)

    def _create_staging(self) -> None:
        self.staging.mkdir(parents=True)
        self.group = self._zarr_group("w")
        self.group.create_group("tracks")
        self.track_meta: list[dict] = []
        self.track_lengths: list[int] = []
        self._track_ids: set[str] = set()
        self.units_done: dict[str, int] = {}
        self.stats = _Stats()
        self.num_frames = 0
        self.image_chunks = 0
        self._writers: dict[str, _FrameWriter] = {}
        self._write_progress()

    def _read_progress(self, path: Path) -> dict:
        """progress.json, read bounded and checked field by field: a damaged or hand-edited one is one line
        naming the field (run again without --resume), never a crash in the resume."""
        from hope_data.bounded import check_json, parse_json, read_bytes

        hint = "the interrupted run cannot be resumed: run again without --resume"
        try:
            raw = read_bytes(path, max_bytes=MAX_PROGRESS_BYTES, what=PROGRESS)
            progress = parse_json(raw, str(path))
        except HopeError as e:
            raise HopeError(f"{e}; {hint}") from None
        need = ("resume_key", "layout", "units_done", "num_frames", "image_chunks", "image_chunk_bytes", "track_meta",
                "track_lengths", "stats")
        missing = [k for k in need if not isinstance(progress, dict) or k not in progress]
        if missing:
            raise HopeError(f"{path}: field '{missing[0]}' missing (written by another toolkit version, or damaged); "
                            "run again without --resume")
        try:
            check_json(progress, _progress_spec(), str(path))
            lengths, meta = progress["track_lengths"], progress["track_meta"]
            if len(lengths) != len(meta):
                raise HopeError(f"{path}: field 'track_lengths' has {len(lengths)} entries, 'track_meta' {len(meta)}")
            if sum(lengths) != progress["num_frames"]:
                raise HopeError(f"{path}: field 'num_frames' is {progress['num_frames']}, the tracks hold {sum(lengths)}")
            ids = [m["track_id"] for m in meta]
            if len(set(ids)) != len(ids):
                raise HopeError(f"{path}: field 'track_meta' lists a track_id twice")
        except HopeError as e:
            raise HopeError(f"{e}; {hint}") from None
        return progress

    def _open_staging(self, progress: dict) -> None:
        where = self.staging / PROGRESS
        if progress["resume_key"] != _plain(_resume_key(self.attrs)):
            raise HopeError(f"{where}: field 'resume_key' differs: the interrupted run used other "
                            "arguments; run again without --resume (or with the original arguments)")
        if progress["layout"] != SCHEMA_MAJOR:
            raise HopeError(f"{where}: field 'layout' is {progress['layout']}, this toolkit writes layout "
                            f"{SCHEMA_MAJOR}; run again without --resume")
        if not progress["track_meta"]:  # nothing durable yet: start afresh
            shutil.rmtree(self.staging)
            self._create_staging()
            return
        try:
            self.group = self._zarr_group("r+")
        except FileNotFoundError:
            raise HopeError(f"{self.staging / FRAMES}: missing; run again without --resume") from None
        self.units_done = dict(progress["units_done"])
        self.stats = _Stats(progress["stats"])
        self.num_frames = int(progress["num_frames"])
        self.image_chunks = int(progress["image_chunks"])
        self.image_chunk_bytes = progress["image_chunk_bytes"]
        self.track_meta = list(progress["track_meta"])
        self.track_lengths = [int(n) for n in progress["track_lengths"]]
        self._track_ids = {m["track_id"] for m in self.track_meta}
        self._writers = {}
        # Cut whatever a crash left after the last checkpoint; reload the partial last chunks.
        for name in (*FRAME_FIELDS, *LAYOUT_FIELDS, "image_bytes"):
            if name not in self.group:
                raise HopeError(f"{self.staging / FRAMES}: array '{name}' missing; run again without --resume")
        self._writers = {name: self._writer(name, self.num_frames) for name in (*FRAME_FIELDS, *LAYOUT_FIELDS)}
        for key in _remove_chunks_beyond(self.staging / FRAMES, "image_bytes", self.image_chunks):
            self._records_store.forget(key)

    def _array(self, name: str):
        if name not in self._arrays:
            self._arrays[name] = self.group[name]
        return self._arrays[name]

    def _files(self, name: str) -> _ChunkFiles:
        return _ChunkFiles(self.staging / FRAMES, name, self._array(name).metadata.to_dict(), self._records_store.note)

    def _writer(self, name: str, durable: int) -> _FrameWriter:
        arr = self._array(name)
        files = self._files(name)
        for key in _remove_chunks_beyond(self.staging / FRAMES, name, -(-durable // int(arr.chunks[0]))):
            self._records_store.forget(key)
        base = durable // int(arr.chunks[0]) * int(arr.chunks[0])
        tail = np.asarray(arr[base:durable]) if durable > base else None
        fill = fill_value(name) if name in FRAME_FIELDS else 0
        return _FrameWriter(files, int(arr.chunks[0]), arr.shape[1:], fill, durable, tail)

    def _set_shapes(self) -> None:
        """Array metadata covering what is written (zarr metadata; chunk files are already in place)."""
        if not self._writers:
            return
        for name, w in self._writers.items():
            arr = self._array(name)
            if arr.shape[0] != w.total:
                arr.resize((w.total, *arr.shape[1:]))
        arr = self._array("image_bytes")
        if arr.shape[0] != self.image_chunks * self.image_chunk_bytes:
            arr.resize((self.image_chunks * self.image_chunk_bytes,))

    def _create_arrays(self, chunk_frames: int) -> None:
        small = small_chunk_frames(chunk_frames)
        g = self.group
        for name, spec in FRAME_FIELDS.items():
            c = chunk_frames if "vertex" in spec.dims else small
            g.create_array(name, shape=(0, *spec.tail_shape), chunks=(c, *spec.tail_shape), dtype=spec.dtype,
                           dimension_names=list(spec.dims), compressors=_codec(spec.dtype), fill_value=fill_value(name))
        g.create_array("track", shape=(0,), chunks=(small,), dtype="int32", dimension_names=["frame"],
                       compressors=_codec(np.dtype("int32")), fill_value=0)
        g.create_array("image_span", shape=(0, 2), chunks=(small, 2), dtype="int64", dimension_names=["frame", "span"],
                       compressors=_codec(np.dtype("int64")), fill_value=0)
        g.create_array("image_bytes", shape=(0,), chunks=(self.image_chunk_bytes,), dtype="uint8",
                       dimension_names=["byte"], compressors=None, fill_value=0)
        self._writers = {name: self._writer(name, 0) for name in (*FRAME_FIELDS, *LAYOUT_FIELDS)}

    def _write_progress(self) -> None:
        self._records_store.flush_log(self.staging / CHECKSUM_LOG)
        _atomic_write_json(self.staging / PROGRESS, {
            "resume_key": _resume_key(self.attrs), "layout": SCHEMA_MAJOR, "units_done": self.units_done,
            "num_frames": self.num_frames, "image_chunks": self.image_chunks,
            "image_chunk_bytes": self.image_chunk_bytes, "track_meta": self.track_meta,
            "track_lengths": self.track_lengths, "stats": self.stats.state()}, indent=None)

    def checkpoint(self) -> None:
        """Make everything added so far durable: partial last chunks, checksums, then progress.json."""
        with _disk_errors(self.staging):
            for w in self._writers.values():
                w.write_tail()
            self._set_shapes()
            self._write_progress()
        self._last_checkpoint = time.monotonic()

    # -- writing ---------------------------------------------------------------------------
    def check_track(self, track: Track, where: str | None = None, taken: set[str] = frozenset()) -> int:
        """Everything add_track would refuse, without writing; returns the number of frames.

        `taken`: track ids of the same unit checked before this one (they are not written yet).
        """
        where = where or f"track {track.track_id}"
        n = check_track_content(track, self.attrs, where)
        if track.track_id in self._track_ids or track.track_id in taken:
            raise HopeError(f"{where}: field 'track_id' is not unique in the store")
        return n

    def add_track(self, track: Track, *, checked: bool = False) -> None:
        """Append one track (`checked` is accepted for compatibility; the track is checked either way)."""
        self.add_tracks([track])

    def add_tracks(self, tracks: list[Track], unit: str | None = None) -> None:
        """Append tracks; identical JPEGs among them are stored once."""
        if not tracks:
            return
        unit = unit or (tracks[0].sequence if tracks else "unit")
        prepared = prepare_unit(unit, tracks, self.attrs, self.scratch, self.image_chunk_bytes)
        try:
            self.check_ids(prepared)
        except HopeError:
            discard_prepared(prepared)
            raise
        self.add_prepared(prepared)

    def check_ids(self, prepared: PreparedUnit) -> None:
        """The one check that needs the store: track ids unique. Raises HopeError, writes nothing."""
        for t in prepared.tracks:
            if t["track_id"] in self._track_ids:
                raise HopeError(f"{prepared.unit}: track {t['track_id']}: field 'track_id' is not unique in the store")
        if prepared.region and self.image_chunk_bytes and prepared.region["chunk_bytes"] != self.image_chunk_bytes:
            raise HopeError(f"{prepared.unit}: image region written with {prepared.region['chunk_bytes']}-byte chunks, "
                            f"the store uses {self.image_chunk_bytes}")

    def add_prepared(self, prepared: PreparedUnit) -> None:
        """Append a unit checked by `check_ids`. A failure here (disk) is fatal for the run."""
        self._unit_open = True
        with _disk_errors(self.staging):
            if not self._writers:
                chunk = self._fixed_chunk_frames or chunk_frames_for([t["length"] for t in prepared.tracks])
                if self.image_chunk_bytes is None:
                    self.image_chunk_bytes = prepared.region["chunk_bytes"] if prepared.region else IMAGE_CHUNK_BYTES
                self._create_arrays(chunk)
            spans = prepared.spans
            if prepared.region:
                base = self._adopt_region(prepared.region)
                spans = np.where(spans[:, 1:] > spans[:, :1], spans + base, 0)
            for name in FRAME_FIELDS:
                self._writers[name].append(prepared.frames[name])
            index = np.repeat(np.arange(len(self.track_meta), len(self.track_meta) + len(prepared.tracks),
                                        dtype=np.int32), [t["length"] for t in prepared.tracks])
            self._writers["track"].append(index)
            self._writers["image_span"].append(spans)
        for t in prepared.tracks:
            self.track_meta.append({k: t[k] for k in ("track_id", "sequence", "split", "side", "camera", "meta")})
            self.track_lengths.append(int(t["length"]))
            self._track_ids.add(t["track_id"])
        self.num_frames += prepared.num_frames
        self.stats.merge(_Stats(prepared.stats))

    def _adopt_region(self, region: dict) -> int:
        """Rename a unit's image chunks into image_bytes (no bytes copied); returns the region's offset."""
        start = self.image_chunks
        chunks = region["chunks"]
        target = os.path.join(self.staging, FRAMES, "image_bytes", "c")
        os.makedirs(target, exist_ok=True)
        source = os.path.join(region["folder"], "c")
        for i, (size, digest) in enumerate(chunks):
            os.replace(os.path.join(source, str(i)), os.path.join(target, str(start + i)))
            self._records_store.note(f"image_bytes/c/{start + i}", size, digest)
        os.rmdir(source)
        os.rmdir(region["folder"])
        self.image_chunks += len(chunks)
        return start * self.image_chunk_bytes

    def mark_unit_done(self, unit: str, num_tracks: int) -> None:
        """Record a completed unit; it is durable at the next checkpoint (at most checkpoint_seconds away)."""
        self.units_done[unit] = num_tracks
        self._unit_open = False
        if time.monotonic() - self._last_checkpoint >= self.checkpoint_seconds:
            self.checkpoint()

    def close(self) -> None:
        """Checkpoint (unless a unit is half added) and release the lock, without publishing."""
        if not self._open:
            return
        try:
            if not self._unit_open and self.staging.exists():
                with contextlib.suppress(StoreWriteError):  # the last good checkpoint stays valid
                    self.checkpoint()
            shutil.rmtree(self.scratch, ignore_errors=True)
        finally:
            self._open = False
            self._lock.close()

    def _checksums(self) -> dict[str, dict]:
        """{path relative to OUT: {bytes, sha256}} of frames.zarr, from the records taken on write (a file
        without a record of its size is hashed)."""
        root = str(self.staging / FRAMES)
        records = self._records_store.records
        out = {}
        for folder, _, names in os.walk(root):
            for name in names:
                path = os.path.join(folder, name)
                if name.endswith((".partial", ".tmp")):  # temporary file of a write a crash interrupted
                    os.unlink(path)
                    continue
                key = os.path.relpath(path, root).replace(os.sep, "/")
                size = os.stat(path).st_size
                rec = records.get(key)
                out[f"{FRAMES}/{key}"] = {"bytes": size, "sha256": rec[1] if rec and rec[0] == size else sha256_file(path)}
        return dict(sorted(out.items()))

    def track_infos(self) -> list[TrackInfo]:
        """The tracks written so far, as a published store's `tracks` will list them."""
        starts = np.concatenate([[0], np.cumsum(self.track_lengths)[:-1]]).astype(np.int64)
        return [TrackInfo(i, m["track_id"], m["sequence"], m["split"], m["side"], m["camera"], int(s), int(n),
                          m.get("meta", {}))
                for i, (m, s, n) in enumerate(zip(self.track_meta, starts, self.track_lengths))]

    def publish(self, extra: dict | None = None) -> dict:
        """Write the last chunks and the track table, then the manifest last, atomically."""
        if not self.track_meta:
            raise HopeError(f"{self.out}: no track was converted; nothing to publish")
        with _disk_errors(self.staging):
            for w in self._writers.values():
                w.write_tail()
            self._set_shapes()
            lengths = np.array(self.track_lengths, dtype=np.int64)
            starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
            t = self.group["tracks"]
            for name, values in (("start", starts), ("length", lengths)):
                t.create_array(name, shape=values.shape, chunks=(max(len(values), 1),), dtype="int64",
                               dimension_names=["track"], compressors=_codec(np.dtype("int64")), fill_value=0,
                               overwrite=True, config={"write_empty_chunks": True})[:] = values
            t.attrs["tracks"] = self.track_meta
            self.group.attrs["hope"] = _plain(self.attrs)
            self._write_progress()
            manifest = {
                "schema_version": SCHEMA_VERSION,
                "source": self.attrs["source"],
                "attrs": self.attrs,
                "counts": self.stats.summary(),
                "units_done": sorted(self.units_done),
                **(extra or {}),
            }
            manifest["files"] = self._checksums()
            from hope_data.card import write_card  # the card reads the manifest it describes

            write_card(self.staging, manifest)
            card = self.staging / "README.md"
            manifest["files"]["README.md"] = {"bytes": card.stat().st_size, "sha256": sha256_file(card)}
            _atomic_write_json(self.staging / MANIFEST, manifest)
            # Commit: data first, the manifest last (renames need no space on a full disk).
            target = self.out / FRAMES
            if target.exists():
                shutil.rmtree(target)
            os.replace(self.staging / FRAMES, target)
            os.replace(card, self.out / "README.md")
            os.replace(self.staging / MANIFEST, self.out / MANIFEST)
        shutil.rmtree(self.staging, ignore_errors=True)
        self._open = False
        self._lock.close()
        return manifest


def republish(out: str | Path, update) -> dict:
    """Change a published store in place: manifest removed first, `update(group, manifest)` run,
    checksums redone for the files it added or changed only (the others keep their entry).

    Used by attach-mano and feature extraction, which add groups to an existing store. Holds the
    store's writer lock; arrays written by `update` write every chunk (a missing chunk stays an error).
    """
    import zarr

    from hope_data.lock import exclusive_lock

    out = Path(out)
    with exclusive_lock(out, "republish"):
        manifest = read_manifest(out)
        root = out / FRAMES
        before = {p: _file_state(p) for p in root.rglob("*") if p.is_file()}
        (out / MANIFEST).unlink()
        g = zarr.open_group(root, mode="r+", zarr_format=3)
        with zarr.config.set({"array.write_empty_chunks": True}):
            result = update(g, manifest) or {}
        manifest.update(result)
        old = manifest.get("files", {})
        files = {}
        for p in sorted(root.rglob("*")):
            if not p.is_file():
                continue
            rel = p.relative_to(out).as_posix()
            if rel in old and before.get(p) == _file_state(p):
                files[rel] = old[rel]
            else:
                files[rel] = {"bytes": p.stat().st_size, "sha256": sha256_file(p)}
        card = out / "README.md"
        if card.exists():
            files["README.md"] = {"bytes": card.stat().st_size, "sha256": sha256_file(card)}
        manifest["files"] = files
        manifest.setdefault("history", []).append({"time": datetime.now(timezone.utc).isoformat(),
                                                   "change": result.get("change", "update")})
        _atomic_write_json(out / MANIFEST, manifest)
    return manifest


def _file_state(p: Path) -> tuple[int, int, int]:
    st = p.stat()
    return st.st_size, st.st_mtime_ns, st.st_ino


# -- reading ---------------------------------------------------------------------------------
def _is_url(path) -> bool:
    return "://" in str(path)


def _join(base: str, *parts: str) -> str:
    return "/".join([str(base).rstrip("/"), *parts])


def _manifest_spec():
    from hope_data.bounded import Int, ListOf, MapOf, Num, Str

    count = Int(0)
    return {"schema_version": str, "source?": str, "attrs?": dict, "units_done?": ListOf(str),
            "failed_units?": dict, "history?": list, "parts?": list,
            "files?": MapOf({"bytes": Int(0), "sha256": Str(r"[0-9a-f]{64}")}),
            "counts?": {"frames?": count, "tracks?": count, "frames_with_image?": count, "frames_with_mano?": count,
                        "splits?": MapOf({"tracks": count, "frames": count}), "sides?": MapOf(count),
                        "coverage_pressure?": ListOf(Num(0), NUM_VERTICES),
                        "coverage_contact?": ListOf(Num(0), NUM_VERTICES)}}


def read_manifest(path) -> dict:
    """A store's manifest.json, read bounded (a regular file of at most MAX_MANIFEST_BYTES, or one bounded
    GET), depth-capped and type-checked: every defect is one HopeError line naming the file and field."""
    from hope_data.bounded import read_json

    loc = _join(path, MANIFEST) if _is_url(path) else Path(path) / MANIFEST
    found = read_json(loc, max_bytes=MAX_MANIFEST_BYTES, what=MANIFEST, missing_ok=True)
    if found is None:
        raise HopeError(f"{path}: no manifest.json: not a complete HOPE store (an interrupted conversion? "
                        "run it again with --resume)")
    manifest = found[0]
    if not isinstance(manifest, dict) or "schema_version" not in manifest:
        raise HopeError(f"{loc}: field 'schema_version' missing")
    check_major(manifest["schema_version"], str(loc))
    from hope_data.bounded import check_json

    check_json(manifest, _manifest_spec(), str(loc))
    return manifest


class _ChunkCache:
    """Decoded chunks by (array, chunk index), least recently used dropped first, bounded in bytes."""

    def __init__(self, max_bytes: int):
        self.max_bytes = int(max_bytes)
        self.items: OrderedDict = OrderedDict()
        self.nbytes = 0

    def get(self, key):
        value = self.items.get(key)
        if value is not None:
            self.items.move_to_end(key)
        return value

    def put(self, key, value: np.ndarray) -> None:
        if value.nbytes > self.max_bytes:
            return
        old = self.items.pop(key, None)
        if old is not None:
            self.nbytes -= old.nbytes
        self.items[key] = value
        self.nbytes += value.nbytes
        while self.nbytes > self.max_bytes:
            _, dropped = self.items.popitem(last=False)
            self.nbytes -= dropped.nbytes


def _track_table(where: str, meta, starts: np.ndarray, lengths: np.ndarray, num_frames: int) -> list[TrackInfo]:
    """The track table, checked: one entry per start and length, string ids, tracks inside the frames."""
    from hope_data.bounded import ListOf, check_json

    entry = {"track_id": str, "sequence": str, "split": str, "side": str, "camera": str, "meta?": dict}
    check_json(meta, ListOf(entry), where, "tracks")
    if not (len(meta) == len(starts) == len(lengths)) or starts.ndim != 1 or lengths.ndim != 1:
        raise HopeError(f"{where}: track table has {len(starts)} starts, {len(lengths)} lengths, {len(meta)} entries")
    if len(meta) and (starts.dtype.kind not in "iu" or lengths.dtype.kind not in "iu" or starts.min() < 0
                      or lengths.min() < 1 or int((starts + lengths).max()) > num_frames):
        raise HopeError(f"{where}: arrays 'start'/'length' give tracks outside the store's {num_frames} frames")
    return [TrackInfo(i, m["track_id"], m["sequence"], m["split"], m["side"], m["camera"], int(s), int(n),
                      m.get("meta", {}))
            for i, (m, s, n) in enumerate(zip(meta, starts.tolist(), lengths.tolist()))]


class Store:
    """A published HOPE store, opened read-only from a local path or an fsspec URL.

    verify: every file read is checked against the manifest (size and sha256); a missing or
    changed chunk raises HopeError instead of reading as zeros. cache_bytes: decoded chunks kept,
    so clips of a track read after `track_frames` (or overlapping clips) decode nothing twice;
    `read_stats` counts the bytes decoded and the bytes returned (read amplification).
    """

    def __init__(self, path, *, verify: bool = True, cache_bytes: int = CACHE_BYTES):
        import zarr

        self.path = path if _is_url(path) else Path(path)
        self.manifest = read_manifest(path)
        self.layout = int(str(self.manifest["schema_version"]).split(".")[0])
        where = f"{path}/{FRAMES}"
        if _is_url(path):
            from zarr.storage import FsspecStore

            # keys are read by the bounded view; the fsspec store only lists (with a total timeout)
            options = {}
            if str(path).startswith(("http://", "https://")):
                import aiohttp

                from hope_data.bounded import http_timeout

                options = {"client_kwargs": {"timeout": aiohttp.ClientTimeout(total=http_timeout())}}
            zstore = FsspecStore.from_url(_join(path, FRAMES), read_only=True, storage_options=options)
        else:
            from zarr.storage import LocalStore

            if not (Path(path) / FRAMES).is_dir():
                raise HopeError(f"{where}: missing; the store is damaged")
            zstore = LocalStore(Path(path) / FRAMES, read_only=True)
        self.verified = verify
        # Every key is read by the bounded view; with verify, only what the manifest vouches for.
        prefix = FRAMES + "/"
        files = {k[len(prefix):]: v for k, v in self.manifest.get("files", {}).items() if k.startswith(prefix)}
        root = _join(path, FRAMES) if _is_url(path) else Path(path) / FRAMES
        zstore = _wrappers()[1](zstore, files if verify else None, where, every_chunk_written=self.layout >= 2,
                                root=root)
        with self._open_errors(where):
            self.group = zarr.open_group(store=zstore, mode="r", zarr_format=3)
            attrs = self.group.attrs.get("hope", {})
            if not isinstance(attrs, dict):
                raise HopeError(f"{where}: attribute 'hope' is not an object")
            self.attrs = dict(attrs)
            check_major(self.attrs.get("schema_version", "?"), where)
            self.store_fields = STORE_FIELDS if self.layout >= 2 else {"track": STORE_FIELDS["track"],
                                                                       **_legacy_store_fields(self.layout)}
            for name in (*FRAME_FIELDS, *self.store_fields):
                if name not in self.group:
                    raise HopeError(f"{path}: array '{name}' missing from {FRAMES}")
            self.num_frames = int(self.group["track"].shape[0])
            t = self.group["tracks"]
            starts, lengths = np.asarray(t["start"][:]), np.asarray(t["length"][:])
            meta = t.attrs.get("tracks")
        self.tracks = _track_table(f"{where}/tracks", meta, starts, lengths, self.num_frames)
        self._arrays: dict = {}
        self._cache = _ChunkCache(cache_bytes)
        self.read_stats = {"decoded_bytes": 0, "returned_bytes": 0}

    @staticmethod
    @contextlib.contextmanager
    def _open_errors(where: str):
        """zarr's own failures while opening (a group or array that is not one) as one line."""
        try:
            yield
        except HopeError:
            raise
        except FileNotFoundError:
            raise HopeError(f"{where}: no zarr group; the store is damaged") from None
        except Exception as e:  # noqa: BLE001 - metadata zarr refuses: name it, never a traceback
            why = " ".join(f"{type(e).__name__}: {e}".split())[:300]
            raise HopeError(f"{where}: zarr metadata cannot be read ({why}); the store is damaged") from None

    def __repr__(self) -> str:
        return f"Store({self.path}, source={self.attrs.get('source')}, tracks={len(self.tracks)}, frames={self.num_frames})"

    def array(self, name: str):
        if name not in self._arrays:
            self._arrays[name] = self.group[name]
        return self._arrays[name]

    def _get(self, name: str, start: int, stop: int) -> np.ndarray:
        """Elements start..stop of an array, read directly (no cache)."""
        with self._decode_errors(name, start, stop):
            return self.array(name)[start:stop]

    @contextlib.contextmanager
    def _decode_errors(self, name: str, start: int, stop: int):
        try:
            yield
        except (KeyError, HopeError):
            raise
        except Exception as e:  # a corrupt or truncated chunk: zarr/numcodecs raise many kinds
            why = " ".join(f"{type(e).__name__}: {e}".split())
            raise HopeError(f"{self.path}/{FRAMES}/{name}: elements {start}..{stop - 1} cannot be decoded ({why}); "
                            "run `hope-convert verify` on the store") from None

    def _chunks(self, name: str, ks) -> dict[int, np.ndarray]:
        """Decoded chunks `ks` of an array along its first axis, from the cache or read in contiguous runs."""
        arr = self.array(name)
        c, n = int(arr.chunks[0]), int(arr.shape[0])
        per_chunk = c * arr.dtype.itemsize * int(np.prod(arr.shape[1:], dtype=np.int64))
        out, missing = {}, []
        for k in ks:
            hit = self._cache.get((name, k))
            if hit is None:
                missing.append(k)
            else:
                out[k] = hit
        runs = []
        for k in missing:
            if runs and runs[-1][1] == k - 1:
                runs[-1][1] = k
            else:
                runs.append([k, k])
        for k0, k1 in runs:
            lo, hi = k0 * c, min((k1 + 1) * c, n)
            with self._decode_errors(name, lo, hi):
                block = np.asarray(arr[lo:hi])
            self.read_stats["decoded_bytes"] += (k1 - k0 + 1) * per_chunk
            for k in range(k0, k1 + 1):
                piece = block[(k - k0) * c:(k - k0 + 1) * c]
                piece = piece.copy() if k1 > k0 else piece  # a cached chunk must not pin the whole run
                out[k] = piece
                self._cache.put((name, k), piece)
        return out

    def _frames(self, name: str, start: int, stop: int) -> np.ndarray:
        arr = self.array(name)
        if stop <= start:
            return np.zeros((0, *arr.shape[1:]), arr.dtype)
        c = int(arr.chunks[0])
        k0, k1 = start // c, (stop - 1) // c
        chunks = self._chunks(name, range(k0, k1 + 1))
        pieces = [chunks[k][max(start - k * c, 0):stop - k * c] for k in range(k0, k1 + 1)]
        out = pieces[0].copy() if len(pieces) == 1 else np.concatenate(pieces)
        self.read_stats["returned_bytes"] += out.nbytes
        return out

    def read(self, name: str, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Frames start..stop of a frame-axis array (a field, `track` or `image_span`)."""
        stop = self.num_frames if stop is None else min(stop, self.num_frames)
        if start < 0 or start > stop:
            raise HopeError(f"{self.path}: frames {start}..{stop} outside the store's {self.num_frames} frames")
        arr = self.array(name)
        per_frame = arr.dtype.itemsize * int(np.prod(arr.shape[1:], dtype=np.int64))
        if (stop - start) * per_frame > self._cache.max_bytes // 4:  # a bulk read: do not flush the cache
            c = int(arr.chunks[0])
            out = self._get(name, start, stop)
            self.read_stats["decoded_bytes"] += ((stop - 1) // c - start // c + 1) * c * per_frame if stop > start else 0
            self.read_stats["returned_bytes"] += out.nbytes
            return out
        return self._frames(name, start, stop)

    def image_spans(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        """(frames, 2) byte spans [start, stop) of the frames' JPEGs in image_bytes (older layouts too)."""
        stop = self.num_frames if stop is None else stop
        if self.layout >= 2:
            return self.read("image_span", start, stop)
        off = self._frames("image_offsets", start, stop + 1)
        return np.stack([off[:-1], off[1:]], axis=1)

    def images(self, start: int, stop: int) -> list[bytes]:
        spans = self.image_spans(start, stop)
        arr = self.array("image_bytes")
        b, size = int(arr.chunks[0]), int(arr.shape[0])
        present = spans[:, 1] > spans[:, 0]
        if np.any(spans < 0) or np.any(spans[:, 1] < spans[:, 0]) or np.any(spans[:, 1] > size):
            bad = int(start + np.flatnonzero((spans < 0).any(1) | (spans[:, 1] < spans[:, 0]) | (spans[:, 1] > size))[0])
            raise HopeError(f"{self.path}/{FRAMES}: frame {bad}: its image span lies outside image_bytes "
                            f"({size} bytes); the store is damaged")
        need = sorted({k for s, e in spans[present] for k in range(int(s) // b, (int(e) - 1) // b + 1)})
        chunks = self._chunks("image_bytes", need)
        out = []
        for (s, e), ok in zip(spans.tolist(), present.tolist()):
            if not ok:
                out.append(b"")
                continue
            k0, k1 = s // b, (e - 1) // b
            if k0 == k1:
                out.append(chunks[k0][s - k0 * b:e - k0 * b].tobytes())
            else:
                out.append(b"".join(chunks[k][max(s - k * b, 0):e - k * b].tobytes() for k in range(k0, k1 + 1)))
        self.read_stats["returned_bytes"] += sum(map(len, out))
        return out

    def clip(self, track: int, start: int, length: int, fields=None, images: bool = True) -> dict:
        """Frames start..start+length of one track (start relative to the track) as numpy arrays."""
        info = self.tracks[track]
        if start < 0 or length < 1 or start + length > info.length:
            raise HopeError(f"{self.path}: clip {start}+{length} outside track {info.track_id} of {info.length} frames")
        a = info.start + start
        out = {name: self._frames(name, a, a + length) for name in (fields or FRAME_FIELDS)}
        # The values leave the store only by the writer's rules (hope_data.checks.VALUE_RULES): the manifest
        # proves the bytes are what was published, not that a store from elsewhere is sane.
        check_values(out, f"{self.path}: track {info.track_id}", start)
        if images:
            out["images"] = self.images(a, a + length)
        return out

    def track_frames(self, track: int, fields=None, images: bool = False) -> dict:
        """A whole track: reads only the chunks of the track (cached, so its clips decode nothing again)."""
        return self.clip(track, 0, self.tracks[track].length, fields, images)

    def has_group(self, path: str) -> bool:
        try:
            self.group[path]
            return True
        except KeyError:
            return False

    def image_layout_defects(self, block: int = 1 << 16) -> list[str]:
        """The image arrays' own consistency (validate): spans inside image_bytes; v1 offsets monotone."""
        where, n = str(self.path), self.num_frames
        size = int(self.array("image_bytes").shape[0])
        if self.layout < 2:
            off = self._get("image_offsets", 0, n + 1)
            if off.shape != (n + 1,) or off[0] != 0 or np.any(np.diff(off) < 0) or off[-1] != size:
                return [f"{where}: array 'image_offsets' is not N+1 non-decreasing offsets from 0 to len(image_bytes)"]
            return []
        if self.array("image_span").shape != (n, 2):
            return [f"{where}: array 'image_span' has shape {self.array('image_span').shape}, expected ({n}, 2)"]
        for a in range(0, n, block):
            s = self._get("image_span", a, min(n, a + block))
            bad = (s[:, 0] < 0) | (s[:, 1] < s[:, 0]) | (s[:, 1] > size)
            if bad.any():
                return [f"{where}: array 'image_span' of frame {a + int(np.flatnonzero(bad)[0])} is not a span "
                        f"0 <= start <= stop <= len(image_bytes) ({size})"]
        return []


class MultiStore:
    """A folder of part stores (from --part I/N) opened as one dataset."""

    def __init__(self, path, parts: list[Store]):
        self.path = path
        self.parts = parts
        first = parts[0].attrs
        for p in parts[1:]:
            for key in ("source", "pressure_unit", "contact_rule", "schema_version"):
                if p.attrs.get(key) != first.get(key):
                    raise HopeError(f"{p.path}: field '{key}' differs from {parts[0].path}; parts do not form one dataset")
        self.attrs = first
        self.manifest = {"parts": [p.manifest for p in parts], "schema_version": parts[0].manifest["schema_version"]}
        self.tracks, self._where = [], []
        offset = 0
        for pi, p in enumerate(parts):
            for t in p.tracks:
                self.tracks.append(TrackInfo(len(self.tracks), t.track_id, t.sequence, t.split, t.side, t.camera,
                                             t.start + offset, t.length, t.meta))
                self._where.append((pi, t.index))
            offset += p.num_frames
        self.num_frames = offset

    def clip(self, track: int, start: int, length: int, fields=None, images: bool = True) -> dict:
        pi, ti = self._where[track]
        return self.parts[pi].clip(ti, start, length, fields, images)

    def track_frames(self, track: int, fields=None, images: bool = False) -> dict:
        pi, ti = self._where[track]
        return self.parts[pi].track_frames(ti, fields, images)

    def read(self, name: str, start: int = 0, stop: int | None = None) -> np.ndarray:
        stop = self.num_frames if stop is None else stop
        pieces, offset = [], 0
        for p in self.parts:
            lo, hi = max(start - offset, 0), min(stop - offset, p.num_frames)
            if lo < hi:
                pieces.append(p.read(name, lo, hi))
            offset += p.num_frames
        return np.concatenate(pieces) if pieces else self.parts[0].read(name, 0, 0)

    def images(self, start: int, stop: int) -> list[bytes]:
        out, offset = [], 0
        for p in self.parts:
            lo, hi = max(start - offset, 0), min(stop - offset, p.num_frames)
            if lo < hi:
                out += p.images(lo, hi)
            offset += p.num_frames
        return out


def part_dirs(path: Path) -> list[Path]:
    return sorted(p for p in path.iterdir() if p.is_dir() and (p / MANIFEST).exists())


def open_store(path, *, verify: bool = True, cache_bytes: int = CACHE_BYTES) -> Store | MultiStore:
    """Open a published store, or a folder of part stores as one dataset (see `Store` for the options)."""
    if not _is_url(path):
        path = Path(path)
        if not path.exists():
            raise HopeError(f"{path}: no such store")
        if not (path / MANIFEST).exists() and path.is_dir():
            parts = part_dirs(path)
            if parts:
                return MultiStore(path, [Store(p, verify=verify, cache_bytes=cache_bytes) for p in parts])
    return Store(path, verify=verify, cache_bytes=cache_bytes)

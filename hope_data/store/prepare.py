"""One unit prepared where it was converted: its tracks checked and concatenated, its distinct JPEGs
written once as a chunk-aligned region of `image_bytes` that the writer only renames into place."""
from __future__ import annotations

import contextlib
import os
import uuid
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hope_data.checks import check_values, finite_mano_mask
from hope_data.errors import HopeError
from hope_data.schema import FRAME_FIELDS, check_frames
from hope_data.store.files import _disk_errors, _plain
from hope_data.store.frame_arrays import FrameArraySpec, check_track_extra, concatenate_extra
from hope_data.store.hashing import WRITE_HASH, new_hasher
from hope_data.store.layout import image_chunk_for
from hope_data.store.stats import _Stats
from hope_data.store.tracks import Track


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
    region: dict | None             # {folder, stem, chunk_bytes, hash, chunks: [(bytes, digest)]}; None: no image
    stats: dict
    extra: dict[str, np.ndarray] = field(default_factory=dict)  # every declared frame array, tracks concatenated

    @property
    def num_frames(self) -> int:
        return int(self.spans.shape[0])


def prepare_unit(unit: str, tracks: list[Track], attrs: dict, scratch: Path,
                 image_chunk_bytes: int | None = None,
                 frame_arrays: dict[str, FrameArraySpec] | None = None, *, hash_thread: bool = False,
                 choose_chunk: Callable[[int], int] = image_chunk_for) -> PreparedUnit:
    """Check a unit's tracks, concatenate them and write their distinct JPEGs once (raises HopeError).

    Runs in the worker that converted the unit, so the writing process never touches image bytes.
    image_chunk_bytes: the store's image_bytes chunk (None: the store has none yet, choose one).
    choose_chunk: what chooses it from the unit's distinct JPEG bytes (a pool's workers settle it among
    themselves: converters.workers.ImageChunkChoice).
    frame_arrays: the per-frame arrays the converter declares; every track brings each in `extra`.
    hash_thread: hash the image chunks in a second thread while writing (write_image_region; off by default).
    Identical JPEG bytes within the unit (ARCTIC's two hands of one view, a frozen camera) are stored
    once and share one span; equality is exact (candidates found by length and last bytes, then
    compared byte for byte).
    """
    frame_arrays = frame_arrays or {}
    taken: set[str] = set()
    for t in tracks:
        where = f"{unit}: track {t.track_id}"
        n = check_track_content(t, attrs, where)
        check_track_extra(t.extra, frame_arrays, n, where)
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
    region = None
    if order:
        chunk = image_chunk_bytes or choose_chunk(pos)
        region = write_image_region(scratch, order, chunk, hash_thread=hash_thread)
    meta = [{"track_id": t.track_id, "sequence": t.sequence, "split": t.split, "side": t.side, "camera": t.camera,
             "meta": _plain(t.meta), "length": len(t.images)} for t in tracks]
    return PreparedUnit(unit, meta, frames, spans, region, stats.state(), concatenate_extra(tracks, frame_arrays))


def write_image_region(scratch: Path, images: list[bytes], chunk_bytes: int, *, hash_thread: bool = False) -> dict:
    """Write `images` back to back as whole uncompressed `image_bytes` chunk files (zero-padded after the
    last image) in the scratch folder, hashing as it goes; the writer renames the files into the store.
    They lie flat in `scratch` as `<stem>.<i>` (region_file): no folder per unit, whose removal costs
    milliseconds on a file system mounted with online discard.

    The JPEG bytes go to the kernel straight from the converter's buffers (gather writes, no copy);
    an uncompressed zarr chunk is exactly its bytes, so no codec is involved. `hash_thread`: each chunk
    is hashed in a second thread while it is written (both release the GIL). Off by default: it costs
    ~8 % more CPU (each chunk read from memory twice) and wins only where a core is idle (bench_store,
    store_write_hash_thread: 0.38 against 0.33 of a plain write on 2 quiet cores, slower under load).
    """
    region = {"folder": str(scratch), "stem": uuid.uuid4().hex, "chunk_bytes": chunk_bytes, "hash": WRITE_HASH}
    digests: list = []  # per chunk: its hex digest, or the future of it
    pieces: list[memoryview] = []
    zeros = memoryview(bytes(chunk_bytes))
    fill = 0
    pool = ThreadPoolExecutor(1, thread_name_prefix="hope-hash") if hash_thread else None

    def close_chunk() -> None:
        nonlocal fill, pieces
        if fill < chunk_bytes:
            pieces.append(zeros[:chunk_bytes - fill])
        digests.append(pool.submit(_hash_pieces, pieces) if pool else _hash_pieces(pieces))
        _write_pieces(region_file(region, len(digests) - 1), pieces)
        fill, pieces = 0, []

    try:
        with _disk_errors(scratch):
            os.makedirs(scratch, exist_ok=True)
            for b in images:
                view = memoryview(b).cast("B")
                while len(view):
                    piece, view = view[:chunk_bytes - fill], view[chunk_bytes - fill:]
                    pieces.append(piece)
                    fill += len(piece)
                    if fill == chunk_bytes:
                        close_chunk()
            if fill:
                close_chunk()
        chunks = [(chunk_bytes, d.result() if pool else d) for d in digests]
    except BaseException:
        _remove_region_files(region, len(digests))
        raise
    finally:
        if pool:
            pool.shutdown(cancel_futures=True)
    return {**region, "chunks": chunks}


def region_file(region: dict, i: int) -> str:
    """The scratch file of a region's chunk i."""
    return os.path.join(region["folder"], f"{region['stem']}.{i}")


def _remove_region_files(region: dict, count: int) -> None:
    for i in range(count):
        with contextlib.suppress(FileNotFoundError):
            os.unlink(region_file(region, i))


def _hash_pieces(pieces: list) -> str:
    h = new_hasher()
    for piece in pieces:
        h.update(piece)
    return h.hexdigest()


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
    """Remove the scratch files of a unit that will not be added."""
    if prepared is not None and prepared.region:
        _remove_region_files(prepared.region, len(prepared.region["chunks"]))

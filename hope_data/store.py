"""HOPE stores: a zarr v3 group of frames plus a manifest written last (DESIGN section 3).

Writing goes into ``OUT/.staging`` and is published atomically: ``manifest.json`` appears only
after every array is complete, so an interrupted run never looks like a finished store. Progress
is recorded after each completed unit of work, so ``resume=True`` continues after the last one.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import BloscCodec

from hope_data.errors import HopeError
from hope_data.schema import (FRAME_FIELDS, NUM_VERTICES, SCHEMA_VERSION, STORE_FIELDS, check_attrs,
                              check_frames, check_major, fill_value)

MANIFEST = "manifest.json"
FRAMES = "frames.zarr"
STAGING = ".staging"
PROGRESS = "progress.json"
CHUNK_FRAMES = 256
IMAGE_CHUNK_BYTES = 1 << 22
_COMPRESSOR = BloscCodec(cname="zstd", clevel=3, shuffle="bitshuffle")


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


def _atomic_write_json(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(obj, f, indent=1, sort_keys=True, default=_json_default)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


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


class _Stats:
    """Running per-split counts and per-vertex label coverage, kept across resumes."""

    def __init__(self, state: dict | None = None):
        s = state or {}
        self.frames = int(s.get("frames", 0))
        self.tracks = int(s.get("tracks", 0))
        self.images = int(s.get("images", 0))
        self.mano_valid = int(s.get("mano_valid", 0))
        self.splits = dict(s.get("splits", {}))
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

    def state(self) -> dict:
        return {"frames": self.frames, "tracks": self.tracks, "images": self.images, "mano_valid": self.mano_valid,
                "splits": self.splits, "sides": self.sides, "pressure_valid": self.pressure_valid.tolist(),
                "contact_valid": self.contact_valid.tolist(), "contact": self.contact.tolist(),
                "pressure_sum": self.pressure_sum, "pressure_max": self.pressure_max}

    def summary(self) -> dict:
        n = max(self.frames, 1)
        npv = int(self.pressure_valid.sum())
        return {
            "frames": self.frames, "tracks": self.tracks, "frames_with_image": self.images,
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


def _resume_key(attrs: dict) -> dict:
    return {k: v for k, v in attrs.items() if k not in ("created", "converter")} | {
        "arguments": attrs.get("converter", {}).get("arguments")}


class StoreWriter:
    """Append tracks to a staging store; publish atomically when every unit is done."""

    def __init__(self, out: str | Path, attrs: dict, *, overwrite: bool = False, resume: bool = False,
                 chunk_frames: int = CHUNK_FRAMES):
        self.out = Path(out)
        self.attrs = {"schema_version": SCHEMA_VERSION, "created": datetime.now(timezone.utc).isoformat(), **attrs}
        check_attrs(self.attrs, str(self.out))
        self.chunk_frames = chunk_frames
        self.staging = self.out / STAGING
        if (self.out / MANIFEST).exists():
            if not overwrite:
                raise HopeError(f"{self.out}: a complete store exists (manifest.json); pass --overwrite to replace it")
            # Drop the manifest first: from here on the old store no longer looks complete.
            (self.out / MANIFEST).unlink()
            for name in (FRAMES, "README.md", "wds"):
                p = self.out / name
                if p.is_dir():
                    shutil.rmtree(p)
                elif p.exists():
                    p.unlink()
        self.out.mkdir(parents=True, exist_ok=True)
        progress = self.staging / PROGRESS
        if resume and progress.exists():
            self._open_staging(json.loads(progress.read_text()))
        else:
            if self.staging.exists():
                shutil.rmtree(self.staging)
            self._create_staging()

    # -- staging ---------------------------------------------------------------------------
    def _create_staging(self) -> None:
        self.staging.mkdir(parents=True)
        g = zarr.open_group(self.staging / FRAMES, mode="w", zarr_format=3)
        for name, spec in FRAME_FIELDS.items():
            g.create_array(name, shape=(0, *spec.tail_shape), chunks=(self.chunk_frames, *spec.tail_shape),
                           dtype=spec.dtype, dimension_names=list(spec.dims), compressors=_COMPRESSOR,
                           fill_value=fill_value(name))
        g.create_array("track", shape=(0,), chunks=(self.chunk_frames * 16,), dtype="int32",
                       dimension_names=["frame"], compressors=_COMPRESSOR, fill_value=0)
        # JPEGs are already compressed: no codec.
        g.create_array("image_bytes", shape=(0,), chunks=(IMAGE_CHUNK_BYTES,), dtype="uint8",
                       dimension_names=["byte"], compressors=None, fill_value=0)
        off = g.create_array("image_offsets", shape=(1,), chunks=(self.chunk_frames * 16,), dtype="int64",
                             dimension_names=["frame_edge"], compressors=_COMPRESSOR, fill_value=0)
        off[:] = 0
        t = g.create_group("tracks")
        for name in ("start", "length"):
            t.create_array(name, shape=(0,), chunks=(4096,), dtype="int64", dimension_names=["track"],
                           compressors=_COMPRESSOR, fill_value=0)
        t.attrs["tracks"] = []
        self.group = g
        self.track_meta: list[dict] = []
        self._track_ids: set[str] = set()
        self.units_done: dict[str, int] = {}
        self.stats = _Stats()
        self.num_frames = 0
        self.num_bytes = 0
        self._write_progress()

    def _open_staging(self, progress: dict) -> None:
        if progress.get("resume_key") != json.loads(json.dumps(_resume_key(self.attrs), default=_json_default)):
            raise HopeError(f"{self.staging / PROGRESS}: field 'resume_key' differs: the interrupted run used other "
                            "arguments; run again without --resume (or with the original arguments)")
        self.group = zarr.open_group(self.staging / FRAMES, mode="r+")
        self.units_done = dict(progress["units_done"])
        self.stats = _Stats(progress["stats"])
        self.num_frames = int(progress["num_frames"])
        self.num_bytes = int(progress["num_bytes"])
        ntracks = int(progress["num_tracks"])
        self.track_meta = list(self.group["tracks"].attrs["tracks"])[:ntracks]
        self._track_ids = {m["track_id"] for m in self.track_meta}
        # Cut whatever a crash left after the last completed unit.
        for name, spec in FRAME_FIELDS.items():
            self.group[name].resize((self.num_frames, *spec.tail_shape))
        self.group["track"].resize((self.num_frames,))
        self.group["image_offsets"].resize((self.num_frames + 1,))
        self.group["image_bytes"].resize((self.num_bytes,))
        for name in ("start", "length"):
            self.group["tracks"][name].resize((ntracks,))

    def _write_progress(self) -> None:
        self.group["tracks"].attrs["tracks"] = self.track_meta
        _atomic_write_json(self.staging / PROGRESS, {
            "resume_key": _resume_key(self.attrs), "units_done": self.units_done, "num_frames": self.num_frames,
            "num_bytes": self.num_bytes, "num_tracks": len(self.track_meta), "stats": self.stats.state()})

    # -- writing ---------------------------------------------------------------------------
    def check_track(self, track: Track, where: str | None = None, taken: set[str] = frozenset()) -> int:
        """Everything add_track would refuse, without writing; returns the number of frames.

        `taken`: track ids of the same unit checked before this one (they are not written yet).
        """
        where = where or f"track {track.track_id}"
        n = check_frames(track.frames, self.attrs, where)
        if n < 1:
            raise HopeError(f"{where}: has no frames")
        if len(track.images) != n:
            raise HopeError(f"{where}: field 'images' has {len(track.images)} entries for {n} frames")
        if track.side not in ("right", "left"):
            raise HopeError(f"{where}: field 'side' is {track.side!r}, expected right or left")
        if track.track_id in self._track_ids or track.track_id in taken:
            raise HopeError(f"{where}: field 'track_id' is not unique in the store")
        return n

    def add_track(self, track: Track, *, checked: bool = False) -> None:
        """Append one track; `checked=True` when check_track has just accepted it."""
        n = track.frames["pressure"].shape[0] if checked else self.check_track(track)
        index = len(self.track_meta)
        for name in FRAME_FIELDS:
            self.group[name].append(track.frames[name], axis=0)
        self.group["track"].append(np.full(n, index, dtype=np.int32))
        sizes = np.fromiter((len(b) for b in track.images), dtype=np.int64, count=n)
        if sizes.sum():
            self.group["image_bytes"].append(np.frombuffer(b"".join(track.images), dtype=np.uint8))
        self.group["image_offsets"].append(self.num_bytes + np.cumsum(sizes))
        self.group["tracks"]["start"].append(np.array([self.num_frames], dtype=np.int64))
        self.group["tracks"]["length"].append(np.array([n], dtype=np.int64))
        self.track_meta.append({"track_id": track.track_id, "sequence": track.sequence, "split": track.split,
                                "side": track.side, "camera": track.camera,
                                "meta": json.loads(json.dumps(track.meta, default=_json_default))})
        self._track_ids.add(track.track_id)
        self.num_frames += n
        self.num_bytes += int(sizes.sum())
        self.stats.add(track)

    def mark_unit_done(self, unit: str, num_tracks: int) -> None:
        """Record a completed unit; after a crash, --resume continues from here."""
        self.units_done[unit] = num_tracks
        self._write_progress()

    def publish(self, extra: dict | None = None) -> dict:
        """Move the staging store into place and write manifest.json last, atomically."""
        if not self.track_meta:
            raise HopeError(f"{self.out}: no track was converted; nothing to publish")
        self._write_progress()
        self.group.attrs["hope"] = json.loads(json.dumps(self.attrs, default=_json_default))
        target = self.out / FRAMES
        if target.exists():
            shutil.rmtree(target)
        os.replace(self.staging / FRAMES, target)
        manifest = {
            "schema_version": SCHEMA_VERSION,
            "source": self.attrs["source"],
            "attrs": self.attrs,
            "counts": self.stats.summary(),
            "units_done": sorted(self.units_done),
            **(extra or {}),
        }
        manifest["files"] = file_checksums(self.out, FRAMES)
        from hope_data.card import write_card  # the card reads the manifest it describes

        write_card(self.out, manifest)
        manifest["files"]["README.md"] = {"bytes": (self.out / "README.md").stat().st_size,
                                          "sha256": sha256_file(self.out / "README.md")}
        _atomic_write_json(self.out / MANIFEST, manifest)
        shutil.rmtree(self.staging, ignore_errors=True)
        return manifest


def republish(out: str | Path, update) -> dict:
    """Change a published store in place: manifest removed first, `update(group)` run, checksums redone.

    Used by attach-mano and feature extraction, which add groups to an existing store.
    """
    out = Path(out)
    manifest = read_manifest(out)
    (out / MANIFEST).unlink()
    g = zarr.open_group(out / FRAMES, mode="r+")
    result = update(g, manifest) or {}
    manifest.update(result)
    manifest["files"] = file_checksums(out, FRAMES)
    if (out / "README.md").exists():
        manifest["files"]["README.md"] = {"bytes": (out / "README.md").stat().st_size,
                                          "sha256": sha256_file(out / "README.md")}
    manifest.setdefault("history", []).append({"time": datetime.now(timezone.utc).isoformat(),
                                               "change": result.get("change", "update")})
    _atomic_write_json(out / MANIFEST, manifest)
    return manifest


# -- reading ---------------------------------------------------------------------------------
def _is_url(path) -> bool:
    return "://" in str(path)


def _join(base: str, *parts: str) -> str:
    return "/".join([str(base).rstrip("/"), *parts])


def read_manifest(path) -> dict:
    import fsspec

    loc = _join(path, MANIFEST) if _is_url(path) else Path(path) / MANIFEST
    try:
        with fsspec.open(str(loc), "rb") as f:
            raw = f.read()
    except FileNotFoundError:
        raise HopeError(f"{path}: no manifest.json: not a complete HOPE store (an interrupted conversion? "
                        "run it again with --resume)") from None
    try:
        manifest = json.loads(raw)
    except ValueError as e:
        raise HopeError(f"{loc}: not valid JSON ({e})") from None
    if "schema_version" not in manifest:
        raise HopeError(f"{loc}: field 'schema_version' missing")
    check_major(manifest["schema_version"], str(loc))
    return manifest


class Store:
    """A published HOPE store, opened read-only from a local path or an fsspec URL."""

    def __init__(self, path):
        self.path = path if _is_url(path) else Path(path)
        self.manifest = read_manifest(path)
        if _is_url(path):
            from zarr.storage import FsspecStore

            zstore = FsspecStore.from_url(_join(path, FRAMES), read_only=True)
            self.group = zarr.open_group(store=zstore, mode="r")
        else:
            self.group = zarr.open_group(Path(path) / FRAMES, mode="r")
        self.attrs = dict(self.group.attrs.get("hope", {}))
        check_major(self.attrs.get("schema_version", "?"), f"{path}/{FRAMES}")
        for name in (*FRAME_FIELDS, *STORE_FIELDS):
            if name not in self.group:
                raise HopeError(f"{path}: array '{name}' missing from {FRAMES}")
        t = self.group["tracks"]
        starts, lengths = t["start"][:], t["length"][:]
        meta = t.attrs["tracks"]
        if not (len(meta) == len(starts) == len(lengths)):
            raise HopeError(f"{path}: track table has {len(starts)} starts, {len(lengths)} lengths, {len(meta)} entries")
        self.tracks = [TrackInfo(i, m["track_id"], m["sequence"], m["split"], m["side"], m["camera"],
                                 int(s), int(n), m.get("meta", {}))
                       for i, (m, s, n) in enumerate(zip(meta, starts, lengths))]
        self.num_frames = int(self.group["track"].shape[0])
        self._arrays: dict[str, zarr.Array] = {}
        self._offsets: np.ndarray | None = None

    def __repr__(self) -> str:
        return f"Store({self.path}, source={self.attrs.get('source')}, tracks={len(self.tracks)}, frames={self.num_frames})"

    def array(self, name: str) -> zarr.Array:
        if name not in self._arrays:
            self._arrays[name] = self.group[name]
        return self._arrays[name]

    def _get(self, name: str, start: int, stop: int) -> np.ndarray:
        try:
            return self.array(name)[start:stop]
        except (KeyError, HopeError):
            raise
        except Exception as e:  # a corrupt or truncated chunk: zarr/numcodecs raise many kinds
            why = " ".join(f"{type(e).__name__}: {e}".split())
            raise HopeError(f"{self.path}/{FRAMES}/{name}: elements {start}..{stop - 1} cannot be decoded ({why}); "
                            "run `hope-convert verify` on the store") from None

    def read(self, name: str, start: int = 0, stop: int | None = None) -> np.ndarray:
        stop = self.num_frames if stop is None else stop
        return self._get(name, start, stop)

    def image_offsets(self) -> np.ndarray:
        if self._offsets is None:
            self._offsets = self._get("image_offsets", 0, self.num_frames + 1)
        return self._offsets

    def images(self, start: int, stop: int) -> list[bytes]:
        off = self.image_offsets()[start:stop + 1]
        blob = bytes(self._get("image_bytes", int(off[0]), int(off[-1]))) if off[-1] > off[0] else b""
        rel = off - off[0]
        return [blob[rel[i]:rel[i + 1]] for i in range(len(rel) - 1)]

    def clip(self, track: int, start: int, length: int, fields=None, images: bool = True) -> dict:
        """Frames start..start+length of one track (start relative to the track) as numpy arrays."""
        info = self.tracks[track]
        if start < 0 or length < 1 or start + length > info.length:
            raise HopeError(f"{self.path}: clip {start}+{length} outside track {info.track_id} of {info.length} frames")
        a = info.start + start
        out = {name: self.read(name, a, a + length) for name in (fields or FRAME_FIELDS)}
        if images:
            out["images"] = self.images(a, a + length)
        return out

    def track_frames(self, track: int, fields=None, images: bool = False) -> dict:
        return self.clip(track, 0, self.tracks[track].length, fields, images)

    def has_group(self, path: str) -> bool:
        try:
            self.group[path]
            return True
        except KeyError:
            return False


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


def part_dirs(path: Path) -> list[Path]:
    return sorted(p for p in path.iterdir() if p.is_dir() and (p / MANIFEST).exists())


def open_store(path) -> Store | MultiStore:
    """Open a published store, or a folder of part stores as one dataset."""
    if not _is_url(path):
        path = Path(path)
        if not path.exists():
            raise HopeError(f"{path}: no such store")
        if not (path / MANIFEST).exists() and path.is_dir():
            parts = part_dirs(path)
            if parts:
                return MultiStore(path, [Store(p) for p in parts])
    return Store(path)

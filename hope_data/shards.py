"""Webdataset shards of clips: pack a store into tar shards, stream clips back safely, verify checksums.

Layout (DESIGN section 3): ``OUT/wds/<split>/<source>-<split>-NNNNNN.tar``, an ``index.json`` per split
and ``OUT/wds/pack.json`` (written last: the packing is complete when it exists) that ties the split
indexes to the store manifest they were packed from and to the dataset card rewritten for them.

A sample is T consecutive frames of one track: one ``<field>.npy`` per schema field, a ``json``
with its metadata, ``frame_NN.jpg`` with the stored JPEG bytes and, when packed with features,
``patch_tokens.<backbone_id>.npy`` (T, P, C) (plus ``patch_scale.<backbone_id>.npy`` (T, P) for int8).

Integrity: index.json lists each shard's size and sha256 and a digest of every sample (xxh3-128 over
each member's name, size and bytes). The reader checks a sample's digest before it yields anything
of it, so a damaged shard never hands over a damaged clip and no shard is buffered whole; `verify`
rechecks whole shards' sha256 too. Shards may come from anyone, so the reader parses tar headers itself
and refuses anything but plain members of the types above, each no larger than the index allows.
"""
from __future__ import annotations

import hashlib
import io
import json
import math
import os
import random
import re
import tarfile
import warnings
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import numpy as np
import xxhash

from hope_data import bounded
from hope_data.checks import value_defects
from hope_data.errors import HopeError
from hope_data.features import FEATURES_GROUP, SCALE, TOKENS, precision_of, quantize, scale_path, tokens_path
from hope_data.lock import exclusive_lock
from hope_data.schema import FRAME_FIELDS, SCHEMA_VERSION, check_major
from hope_data.store import MANIFEST, _atomic_write_json, _is_url, _join, open_store, part_dirs, read_manifest

WDS = "wds"
INDEX = "index.json"
PACK = "pack.json"
CARD = "README.md"
SAMPLE_DIGEST = "xxh3_128"    # per clip, checked on every read (see _sample_hasher)
KEY_RE = re.compile(r"^[a-z0-9_]+$")
SHARD_NAME_RE = re.compile(r"^[a-z0-9_][a-z0-9_.-]*\.tar$")
SPLIT_RE = re.compile(r"^[A-Za-z0-9_-]+$")
BACKBONE_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]*$")  # goes into member names: no dots
HEX64_RE = re.compile(r"^[0-9a-f]{64}$")
HEX32_RE = re.compile(r"^[0-9a-f]{32}$")
NPY_EXT = re.compile(r"^[A-Za-z0-9_]+(\.[A-Za-z0-9_-]+)?\.npy$")
JPG_EXT = re.compile(r"^frame_([0-9]+)\.jpg$")
STORE_ATTRS_IN_META = ("schema_version", "source", "source_release", "pressure_unit", "contact_rule",
                       "mano_origin", "image_mode", "mano_standin", "mano_left_model")
MAX_MEMBER_BYTES = 64 << 20    # any member, whatever its type
MAX_IMAGE_BYTES = 32 << 20
MAX_JSON_BYTES = 1 << 20
MAX_INDEX_BYTES = 64 << 20
NPY_HEADER_ALLOWANCE = 4096    # an .npy header is at most this long
READ_BLOCK = 1 << 20
TAR_BLOCK = 512
TAR_RECORD = 10240             # tarfile pads the archive to a multiple of this
PACK_WINDOW = 512              # frames read from the store at once while packing
PACK_WINDOW_BYTES = 64 << 20   # ... fewer when features make frames large
HTTP_TIMEOUT_S = bounded.HTTP_TIMEOUT_S  # remote reads: HOPE_HTTP_TIMEOUT (see hope_data.bounded)


def _tar_member_bytes(size: int) -> int:
    return TAR_BLOCK + -(-size // TAR_BLOCK) * TAR_BLOCK


def _tar_final_bytes(payload: int) -> int:
    return -(-(payload + 2 * TAR_BLOCK) // TAR_RECORD) * TAR_RECORD


def _npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(arr), allow_pickle=False)
    return buf.getvalue()


def _sample_hasher():
    """The per-clip digest. xxh3-128 rather than sha256: the check runs on every clip read and sha256
    alone costs more than the rest of streaming a clip with features (1.3 GB/s against 24 GB/s per
    core), while a 128-bit xxh3 misses a damaged clip with odds of 2^-128. It guards against damage,
    not forgery: `verify` checks each whole shard's sha256 against index.json, which pack.json and
    the manifest chain."""
    return xxhash.xxh3_128()


def _digest_member(h, name: str, data) -> None:
    """A sample's digest covers each member's name, size and bytes, in tar order."""
    h.update(name.encode() + b"\0" + len(data).to_bytes(8, "little"))
    h.update(data)


def feature_member(backbone_id: str, name: str) -> str:
    """Member extension of a feature array: `patch_tokens.<backbone_id>.npy`."""
    return f"{name}.{backbone_id}.npy"


# -- reading files and URLs without hanging (hope_data.bounded) -------------------------------
# The primitives live in hope_data.bounded; the names stay importable from here.
http_timeout = bounded.http_timeout
open_regular = bounded.open_regular
read_errors = bounded.read_errors
_file_kind = bounded.file_kind


def open_input(loc: str, max_bytes: int = 1 << 30):
    """A local regular file or a URL opened for one sequential read (`hope_data.bounded.open_input`):
    special files refused unopened, HTTP streamed in one GET under HOPE_HTTP_TIMEOUT and the
    HOPE_HTTP_MIN_RATE rule, `max_bytes` setting the remote read's total deadline."""
    return bounded.open_input(loc, max_bytes=max_bytes)


def _why(error: Exception) -> str:
    text = " ".join(str(error).split())
    return f"{type(error).__name__}: {text}" if text else type(error).__name__


def parse_json(raw: bytes, where: str):
    """json.loads with every malformed input (deep nesting included) as one HopeError line."""
    return bounded.parse_json(raw, where)


def _manifest_cap() -> int:
    import hope_data.store as store_module

    return store_module.MAX_MANIFEST_BYTES


def _read_json_opt(loc: str, limit: int = MAX_INDEX_BYTES) -> tuple[object, bytes] | None:
    """(parsed JSON, raw bytes) of a local path or URL, or None when it does not exist."""
    return bounded.read_json(loc, max_bytes=limit, what=loc.rsplit("/", 1)[-1], missing_ok=True)


def manifest_sha256(path) -> str:
    """sha256 of a store's manifest.json bytes (for a folder of parts: of the parts' digests in order)."""
    if not _is_url(path) and not Path(path, MANIFEST).exists() and Path(path).is_dir():
        parts = part_dirs(Path(path))
        if parts:
            return hashlib.sha256("".join(manifest_sha256(p) for p in parts).encode()).hexdigest()
    found = _read_json_opt(_loc(path, MANIFEST), _manifest_cap())
    if found is None:
        raise HopeError(f"{path}: no manifest.json: not a complete HOPE store")
    return hashlib.sha256(found[1]).hexdigest()


def _loc(base, *parts) -> str:
    return _join(base, *parts) if _is_url(base) else str(Path(base, *parts))


# -- packing ---------------------------------------------------------------------------------
class _HashingWriter:
    """File wrapper that hashes and counts what tarfile writes, so a shard is never read back."""

    def __init__(self, f):
        self.f, self.sha, self.bytes = f, hashlib.sha256(), 0

    def write(self, b) -> int:
        self.sha.update(b)
        self.bytes += len(b)
        return self.f.write(b)


class _SplitShards:
    """Shards of one split: cut by sample count and by size, each written to a temp name and renamed.

    Plain tarfile rather than webdataset's ShardWriter: that one opens its first shard before any
    sample (an empty shard), cuts only after a shard has outgrown its limit, writes in place, and
    importing webdataset imports torch (seconds per `pack`); its TarWriter also drops `format`.
    """

    def __init__(self, folder: Path, stem: str, max_samples: int, max_bytes: float, mtime: int):
        self.folder, self.stem, self.mtime = folder, stem, mtime
        self.max_samples, self.max_bytes = max_samples, max_bytes
        self.done: list[dict] = []
        self._writer = None

    def add(self, key: str, members: dict[str, bytes]) -> None:
        size = sum(_tar_member_bytes(len(v)) for v in members.values())
        if self._writer is not None and (self._count >= self.max_samples
                                         or _tar_final_bytes(self._payload + size) > self.max_bytes):
            self._finish()
        if self._writer is None:
            self._start()
        h = _sample_hasher()
        for ext in sorted(members):
            name = f"{key}.{ext}"
            _digest_member(h, name, members[ext])
            info = tarfile.TarInfo(name)
            info.size, info.mtime, info.mode = len(members[ext]), self.mtime, 0o444
            info.uname = info.gname = "hope"
            self._tar.addfile(info, io.BytesIO(members[ext]))
        self._digests.append(h.hexdigest())
        self._count += 1
        self._payload += size

    def _start(self) -> None:
        self._name = f"{self.stem}-{len(self.done):06d}.tar"
        self._tmp = self.folder / f".{self._name}.tmp"
        self._file = open(self._tmp, "wb")
        self._writer = _HashingWriter(self._file)
        self._tar = tarfile.open(fileobj=self._writer, mode="w|", format=tarfile.USTAR_FORMAT)
        self._count, self._payload, self._digests = 0, 0, []

    def _finish(self) -> None:
        self._tar.close()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        os.replace(self._tmp, self.folder / self._name)
        self.done.append({"name": self._name, "samples": self._count, "bytes": self._writer.bytes,
                          "sha256": self._writer.sha.hexdigest(), "sample_digests": self._digests})
        self._writer = None

    def abort(self) -> None:
        if self._writer is not None:
            self._writer.f = io.BytesIO()  # let tarfile finish into nothing; the temp file is dropped
            try:
                self._tar.close()
            finally:
                self._file.close()
                self._tmp.unlink(missing_ok=True)
                self._writer = None

    def close(self) -> list[dict]:
        if self._writer is not None:
            self._finish()
        return self.done


def _clip_starts(length: int, clip_len: int, stride: int) -> range:
    return range(0, length - clip_len + 1, stride) if length >= clip_len else range(0)


def _safe_name(text: str) -> str:
    return re.sub(r"[^a-z0-9_]+", "_", str(text).lower()).strip("_") or "store"


@dataclass(frozen=True)
class _FeatureSet:
    backbone_id: str
    precision: str          # as packed
    stored: str             # as stored in the store
    patches: int
    channels: int


def _feature_sets(store, store_path, features, precision: str | None, clip_len: int) -> list[_FeatureSet]:
    """The cached feature sets to pack: ids given, or "all" for every set under features/."""
    if not features:
        return []
    ids = list(dict.fromkeys(features))
    if "all" in ids:
        if len(ids) > 1:
            raise HopeError(f"{store_path}: --features: 'all' together with named backbones {ids}")
        ids = sorted(store.group[FEATURES_GROUP].group_keys()) if store.has_group(FEATURES_GROUP) else []
        if not ids:
            raise HopeError(f"{store_path}: --features all: the store holds no cached features "
                            f"({FEATURES_GROUP}/<backbone_id>/{TOKENS}); run `hope-features extract` first")
    if precision not in (None, "float16", "int8"):
        raise HopeError(f"{store_path}: --feature-precision: expected float16 or int8, got {precision!r}")
    sets = []
    for bid in ids:
        where = f"{store_path}/frames.zarr/{tokens_path(bid)}"
        if not BACKBONE_RE.match(bid):
            raise HopeError(f"{store_path}: --features: backbone id {bid!r} must be letters, digits, '_' or '-'")
        if not store.has_group(tokens_path(bid)):
            have = sorted(store.group[FEATURES_GROUP].group_keys()) if store.has_group(FEATURES_GROUP) else []
            raise HopeError(f"{where}: missing (cached sets: {', '.join(have) or 'none'}); run `hope-features extract`")
        tokens = store.group[tokens_path(bid)]
        if len(tokens.shape) != 3 or tokens.shape[0] != store.num_frames:
            raise HopeError(f"{where}: has shape {tokens.shape}, expected ({store.num_frames}, patch, channel)")
        stored = precision_of(tokens.dtype)
        if stored == "int8":
            if not store.has_group(scale_path(bid)):
                raise HopeError(f"{store_path}/frames.zarr/{scale_path(bid)}: missing for int8 '{TOKENS}'")
            scale = store.group[scale_path(bid)]
            if tuple(scale.shape) != tuple(tokens.shape[:2]) or scale.dtype != np.float32:
                raise HopeError(f"{store_path}/frames.zarr/{scale_path(bid)}: has dtype {scale.dtype} shape "
                                f"{scale.shape}, expected float32 {tuple(tokens.shape[:2])}")
        packed = precision or stored
        if stored == "int8" and packed == "float16":
            raise HopeError(f"{where}: stored as int8; float16 tokens cannot be recovered from it "
                            "(pack with --feature-precision int8 or leave it out)")
        _, p, c = tokens.shape
        if clip_len * p * c * (2 if packed == "float16" else 1) + NPY_HEADER_ALLOWANCE > MAX_MEMBER_BYTES:
            raise HopeError(f"{where}: a clip of {clip_len} frames of ({p}, {c}) tokens exceeds the "
                            f"{MAX_MEMBER_BYTES >> 20} MiB a shard member may hold; use a shorter --clip-len")
        sets.append(_FeatureSet(bid, packed, stored, int(p), int(c)))
    return sets


def _index_fields(clip_len: int, sets: list[_FeatureSet]) -> tuple[dict, dict]:
    fields = {k: {"dtype": v.dtype.str, "shape": [clip_len, *v.tail_shape]} for k, v in FRAME_FIELDS.items()}
    feats = {}
    for s in sets:
        entry = {"precision": s.precision,
                 TOKENS: {"dtype": np.dtype(np.float16 if s.precision == "float16" else np.int8).str,
                          "shape": [clip_len, s.patches, s.channels], "member": feature_member(s.backbone_id, TOKENS)}}
        if s.precision == "int8":
            entry[SCALE] = {"dtype": np.dtype(np.float32).str, "shape": [clip_len, s.patches],
                            "member": feature_member(s.backbone_id, SCALE)}
        feats[s.backbone_id] = entry
    return fields, feats


def pack_store(store_path, clip_len: int = 10, stride: int = 5, max_samples: int = 256,
               max_bytes: float = 512e6, progress: bool | None = None, features=None,
               feature_precision: str | None = None) -> dict[str, dict]:
    """Pack a published store into webdataset shards of clips; returns {split: index dict}.

    A clip is `clip_len` consecutive frames of one track; clips start every `stride` frames and
    never cross tracks, so a track shorter than `clip_len` gives none (listed in the index; a store
    of single frames gives no clip at all, with a warning). `features`: backbone ids (or ["all"])
    whose cached patch tokens go into every clip, as stored or quantised to `feature_precision`.
    Holds the store's writer lock throughout; the dataset card is rewritten to describe the shards.
    """
    store_path = Path(store_path)
    for name, value, low in (("clip_len", clip_len, 1), ("stride", stride, 1), ("max_samples", max_samples, 1)):
        if int(value) != value or value < low:
            raise HopeError(f"{store_path}: packing argument '{name}' is {value!r}, expected an integer >= {low}")
    if not max_bytes > 0:
        raise HopeError(f"{store_path}: packing argument 'max_bytes' is {max_bytes!r}, expected > 0")
    if isinstance(features, str):
        features = [features]
    if not store_path.is_dir():
        raise HopeError(f"{store_path}: no such store")
    with exclusive_lock(store_path, "pack"):
        if not (store_path / MANIFEST).exists() and part_dirs(store_path):
            return _pack_parts(store_path, clip_len, stride, max_samples, max_bytes, progress, features,
                               feature_precision)
        return _pack_one(store_path, clip_len, stride, max_samples, max_bytes, progress, features, feature_precision)


def _pack_one(store_path: Path, clip_len, stride, max_samples, max_bytes, show, features, feature_precision):
    from hope_data.card import json_type, merge_json_types
    from hope_data.progress import progress

    store = open_store(store_path)
    attrs = store.attrs
    sets = _feature_sets(store, store_path, features, feature_precision, clip_len)
    wds = store_path / WDS
    wds.mkdir(exist_ok=True)
    # From here on an interrupted packing never looks complete.
    (wds / PACK).unlink(missing_ok=True)
    for old in wds.glob(f"*/{INDEX}"):
        old.unlink()
    try:
        mtime = int(datetime.fromisoformat(attrs["created"]).timestamp())
    except (KeyError, ValueError, TypeError):
        mtime = 0
    source = _safe_name(attrs.get("source", "store"))
    sinks: dict[str, _SplitShards] = {}
    short: dict[str, list[str]] = {}
    track_count: dict[str, int] = {}
    meta_type = [None, True]  # merged JSON type of every sample's json (for the card), still consistent
    total = sum(len(_clip_starts(t.length, clip_len, stride)) for t in store.tracks)
    bar = progress(total=total, desc=f"pack {store_path.name}", unit="clip",
                   disable=None if show is None else not show)

    def add(split, key, members, meta):
        sinks[split].add(key, members)
        if meta_type[1]:
            try:
                meta_type[0] = merge_json_types(meta_type[0], json_type(meta))
            except ValueError:
                meta_type[1] = False
        bar.update(1)

    try:
        _pack_tracks(store, wds, sinks, short, track_count, source, sets, add,
                     (clip_len, stride, max_samples, max_bytes, mtime))
    except BaseException:
        for sink in sinks.values():
            sink.abort()
        bar.close()
        raise
    bar.close()
    result = {}
    manifest_raw = _read_json_opt(_loc(store_path, MANIFEST), _manifest_cap())[1]
    manifest_digest = hashlib.sha256(manifest_raw).hexdigest()
    fields, feats = _index_fields(clip_len, sets)
    pack_record = {"format": "hope-wds", "schema_version": SCHEMA_VERSION, "source": attrs.get("source"),
                   "clip_len": clip_len, "stride": stride, "max_samples": max_samples, "max_bytes": max_bytes,
                   "store_manifest_sha256": manifest_digest, "features": feats, "splits": {}}
    for split in sorted(sinks):
        shards = sinks[split].close()
        keep = {s["name"] for s in shards}
        for stale in (wds / split).iterdir():
            if stale.name != INDEX and stale.name not in keep:
                stale.unlink()
        index = {"format": "hope-wds", "schema_version": SCHEMA_VERSION, "source": attrs.get("source"),
                 "split": split, "clip_len": clip_len, "stride": stride, "store_manifest_sha256": manifest_digest,
                 "samples": sum(s["samples"] for s in shards), "bytes": sum(s["bytes"] for s in shards),
                 "tracks": track_count[split], "tracks_too_short": short.get(split, []),
                 "note": f"clips never cross tracks; a track shorter than {clip_len} frames gives no clip",
                 "sample_digest": SAMPLE_DIGEST, "fields": fields, "features": feats, "shards": shards}
        _atomic_write_json(wds / split / INDEX, index)
        pack_record["splits"][split] = {"index": f"{split}/{INDEX}", "sha256": _sha256_path(wds / split / INDEX),
                                        "samples": index["samples"], "shards": len(shards), "bytes": index["bytes"]}
        result[split] = index
    for stale in wds.iterdir():
        if stale.is_dir() and stale.name not in sinks:
            for f in stale.iterdir():
                f.unlink()
            stale.rmdir()
    card = _card_bytes(store.manifest, pack_record, meta_type[0] if meta_type[1] else None)
    pack_record["card"] = {"bytes": len(card), "sha256": hashlib.sha256(card).hexdigest()}
    _atomic_write_json(wds / PACK, pack_record)
    # The card is replaced after pack.json: a crash in between leaves the publish-time card, which
    # the manifest still vouches for; the new one is vouched for by pack.json (see checksum_defects).
    tmp = store_path / f".{CARD}.tmp"
    tmp.write_bytes(card)
    os.replace(tmp, store_path / CARD)
    clips = sum(idx["samples"] for idx in result.values())
    if clips == 0:
        longest = max((t.length for t in store.tracks), default=0)
        warnings.warn(f"{store_path}: pack wrote 0 clips: all {len(store.tracks)} tracks are shorter than "
                      f"--clip-len {clip_len} (the longest has {longest} frame(s)); a store of single frames "
                      "(such as MOW) is read with hope_data.open_store, or pack it with --clip-len 1",
                      UserWarning, stacklevel=3)
    return result


def _card_bytes(manifest: dict, pack_record: dict, meta_type) -> bytes:
    from hope_data.card import card_text

    return card_text(manifest, pack=pack_record, meta_type=meta_type).encode("utf-8")


def _pack_tracks(store, wds: Path, sinks, short, track_count, source: str, sets, add, args) -> None:
    clip_len, stride, max_samples, max_bytes, mtime = args
    frame_bytes = sum(s.patches * s.channels * (2 if s.precision == "float16" else 1) for s in sets)
    window = max(clip_len, min(PACK_WINDOW, PACK_WINDOW_BYTES // max(frame_bytes, 1)))
    for info in store.tracks:
        if not SPLIT_RE.match(info.split):
            raise HopeError(f"{store.path}: track {info.track_id}: field 'split' is {info.split!r}; "
                            "shards need a split name of letters, digits, '_' or '-'")
        track_count[info.split] = track_count.get(info.split, 0) + 1
        if info.split not in sinks:
            (wds / info.split).mkdir(exist_ok=True)
            sinks[info.split] = _SplitShards(wds / info.split, f"{source}-{_safe_name(info.split)}",
                                             max_samples, max_bytes, mtime)
        starts = _clip_starts(info.length, clip_len, stride)
        if not starts:
            short.setdefault(info.split, []).append(info.track_id)
            continue
        block, block_start, block_stop = None, 0, 0
        for s in starts:
            if block is None or s + clip_len > block_stop:
                block_start, block_stop = s, min(info.length, s + window)
                block = store.clip(info.index, block_start, block_stop - block_start, images=True)
                block.update(_feature_block(store, sets, info.start + block_start, info.start + block_stop))
            a = s - block_start
            members, meta = _clip_members(block, a, clip_len, info, s, store.attrs, sets)
            add(info.split, f"t{info.index:06d}_s{s:06d}", members, meta)


def _feature_block(store, sets, a: int, b: int) -> dict[str, np.ndarray]:
    out = {}
    for s in sets:
        tokens = store.read(tokens_path(s.backbone_id), a, b)
        if s.stored == "int8":
            out[feature_member(s.backbone_id, TOKENS)] = tokens
            out[feature_member(s.backbone_id, SCALE)] = store.read(scale_path(s.backbone_id), a, b)
        elif s.precision == "int8":
            q = quantize(tokens, "int8")
            out[feature_member(s.backbone_id, TOKENS)] = q[TOKENS]
            out[feature_member(s.backbone_id, SCALE)] = q[SCALE]
        else:
            out[feature_member(s.backbone_id, TOKENS)] = tokens
    return out


def _clip_members(block: dict, a: int, clip_len: int, info, start: int, attrs: dict, sets):
    members = {f"{name}.npy": _npy_bytes(block[name][a:a + clip_len]) for name in FRAME_FIELDS}
    for s in sets:
        for name in (TOKENS, SCALE) if s.precision == "int8" else (TOKENS,):
            ext = feature_member(s.backbone_id, name)
            members[ext] = _npy_bytes(block[ext][a:a + clip_len])
    meta = {"track_index": info.index, "track_id": info.track_id, "sequence": info.sequence, "split": info.split,
            "side": info.side, "camera": info.camera, "start": start, "length": clip_len,
            "source_frames": block["source_frame"][a:a + clip_len].tolist(), "track_meta": info.meta,
            "store": {k: attrs[k] for k in STORE_ATTRS_IN_META if k in attrs}}
    if sets:
        meta["features"] = [{"backbone_id": s.backbone_id, "precision": s.precision} for s in sets]
    members["json"] = json.dumps(meta, sort_keys=True).encode()
    width = max(2, len(str(clip_len - 1)))
    for i, jpg in enumerate(block["images"][a:a + clip_len]):
        if jpg:  # a frame without an image has no member; the reader gives b"" for it
            members[f"frame_{i:0{width}d}.jpg"] = jpg
    return members, meta


def _pack_parts(folder: Path, clip_len, stride, max_samples, max_bytes, progress, features, precision):
    merged: dict[str, dict] = {}
    for part in part_dirs(folder):
        for split, idx in pack_store(part, clip_len, stride, max_samples, max_bytes, progress, features,
                                     precision).items():
            m = merged.setdefault(split, {"split": split, "clip_len": clip_len, "stride": stride, "samples": 0,
                                          "bytes": 0, "shards": [], "tracks_too_short": []})
            m["samples"] += idx["samples"]
            m["bytes"] += idx["bytes"]
            m["tracks_too_short"] += idx["tracks_too_short"]
            m["shards"] += [{**s, "name": f"{part.name}/{WDS}/{split}/{s['name']}"} for s in idx["shards"]]
    return merged


def _sha256_path(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# -- locating shards -------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class MemberSpec:
    """What index.json says the .npy members of every sample hold."""

    clip_len: int
    arrays: dict          # member ext -> (dtype, shape, (backbone_id or None, output key))
    features: dict        # backbone id -> precision

    def limit(self, name: str, ext: str) -> int:
        """Most bytes member `name` may hold; ShardError for a member type that is not allowed."""
        if ext == "json":
            return MAX_JSON_BYTES
        if JPG_EXT.match(ext):
            return MAX_IMAGE_BYTES
        if ext in self.arrays:
            dtype, shape, _ = self.arrays[ext]
            return NPY_HEADER_ALLOWANCE + math.prod(shape) * dtype.itemsize
        if NPY_EXT.match(ext):
            raise ShardError(f"member {name!r}: an array that index.json does not list; refused")
        raise ShardError(f"member {name!r}: type .{ext.rsplit('.', 1)[-1]} is not allowed "
                         "(only .npy, .json, frame_NN.jpg); refused")


@dataclass(frozen=True, eq=False)
class ShardRef:
    url: str
    split: str
    samples: int
    bytes: int
    sha256: str
    sample_digests: tuple
    spec: MemberSpec

    @property
    def clip_len(self) -> int:
        return self.spec.clip_len


def _array_spec(where: str, entry, clip_len: int, expect=None) -> tuple[np.dtype, tuple]:
    try:
        dtype, shape = np.dtype(entry["dtype"]), tuple(entry["shape"])
        ok = dtype.kind in "biuf" and dtype.fields is None and all(type(n) is int and n >= 0 for n in shape)
    except (TypeError, KeyError, ValueError):
        ok = False
    if not ok or not shape or shape[0] != clip_len:
        raise HopeError(f"{where}: not a plain numeric array of {clip_len} frames ({entry!r})")
    if math.prod(shape) * dtype.itemsize + NPY_HEADER_ALLOWANCE > MAX_MEMBER_BYTES:
        raise HopeError(f"{where}: declares {shape} {dtype}, more than a member may hold")
    if expect is not None and (dtype, shape) != expect:
        raise HopeError(f"{where}: is {dtype} {shape}, this toolkit reads it as {expect[0]} {expect[1]}")
    return dtype, shape


def _member_spec(loc: str, index: dict, clip_len: int) -> MemberSpec:
    fields = index.get("fields")
    if not isinstance(fields, dict):
        raise HopeError(f"{loc}: field 'fields' missing or not an object")
    arrays = {}
    for name in FRAME_FIELDS:
        if name not in fields:
            raise HopeError(f"{loc}: field 'fields' lacks '{name}'")
    for name, entry in fields.items():
        if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9_]+", name):
            raise HopeError(f"{loc}: field 'fields' names {name!r}, not a field name")
        spec = FRAME_FIELDS.get(name)
        expect = (spec.dtype, (clip_len, *spec.tail_shape)) if spec is not None else None
        arrays[f"{name}.npy"] = (*_array_spec(f"{loc}: field 'fields.{name}'", entry, clip_len, expect), (None, name))
    feats = index.get("features", {})
    if not isinstance(feats, dict):
        raise HopeError(f"{loc}: field 'features' is not an object")
    precisions = {}
    for bid, entry in feats.items():
        where = f"{loc}: field 'features.{bid}'"
        if not isinstance(bid, str) or not BACKBONE_RE.match(bid) or not isinstance(entry, dict):
            raise HopeError(f"{where}: not a backbone id with its arrays")
        precision = entry.get("precision")
        names = {"float16": (TOKENS,), "int8": (TOKENS, SCALE)}.get(precision)
        if names is None:
            raise HopeError(f"{where}: field 'precision' is {precision!r}, expected float16 or int8")
        for name in names:
            dtype, shape = _array_spec(f"{where}.{name}", entry.get(name), clip_len)
            want = {TOKENS: np.dtype(np.float16 if precision == "float16" else np.int8), SCALE: np.dtype(np.float32)}
            if dtype != want[name] or len(shape) != (3 if name == TOKENS else 2):
                raise HopeError(f"{where}.{name}: is {dtype} {shape}, not {precision} patch {name}")
            arrays[feature_member(bid, name)] = (dtype, shape, (bid, name))
        precisions[bid] = precision
    return MemberSpec(clip_len, arrays, precisions)


def _index_refs(loc: str, index, split: str | None) -> list[ShardRef]:
    if not isinstance(index, dict):
        raise HopeError(f"{loc}: not a JSON object")
    for key in ("schema_version", "split", "clip_len", "shards"):
        if key not in index:
            raise HopeError(f"{loc}: field '{key}' missing")
    check_major(index["schema_version"], loc)
    if not isinstance(index["split"], str) or not SPLIT_RE.match(index["split"]):
        raise HopeError(f"{loc}: field 'split' is {index['split']!r}, not a split name")
    if split is not None and index["split"] != split:
        return []
    clip_len = index["clip_len"]
    if type(clip_len) is not int or clip_len < 1:
        raise HopeError(f"{loc}: field 'clip_len' is {clip_len!r}, expected an integer >= 1")
    if index.get("sample_digest") != SAMPLE_DIGEST:
        raise HopeError(f"{loc}: field 'sample_digest' is {index.get('sample_digest')!r}, expected "
                        f"{SAMPLE_DIGEST!r} (shards packed without these per-clip digests, by an older toolkit, "
                        "cannot be checked before use); run `hope-convert pack` again")
    spec = _member_spec(loc, index, clip_len)
    if not isinstance(index["shards"], list):
        raise HopeError(f"{loc}: field 'shards' is not a list")
    base = loc.rsplit("/", 1)[0] if _is_url(loc) else str(Path(loc).parent)
    refs = []
    for i, s in enumerate(index["shards"]):
        where = f"{loc}: field 'shards[{i}]'"
        if not isinstance(s, dict):
            raise HopeError(f"{where}: not an object")
        name = s.get("name", "")
        # An index from elsewhere must not point outside its folder.
        if not isinstance(name, str) or not SHARD_NAME_RE.match(name):
            raise HopeError(f"{loc}: field 'shards' names {name!r}, not a plain shard file name")
        samples, size, digest, digests = s.get("samples"), s.get("bytes"), s.get("sha256"), s.get("sample_digests")
        if type(samples) is not int or samples < 1 or type(size) is not int or size < 1:
            raise HopeError(f"{where}: fields 'samples' and 'bytes' must be positive integers")
        if not isinstance(digest, str) or not HEX64_RE.match(digest):
            raise HopeError(f"{where}: field 'sha256' is not a sha256 hex digest")
        if (not isinstance(digests, list) or len(digests) != samples
                or not all(isinstance(d, str) and HEX32_RE.match(d) for d in digests)):
            raise HopeError(f"{where}: field 'sample_digests' is not {samples} {SAMPLE_DIGEST} hex digests")
        refs.append(ShardRef(_loc(base, name), index["split"], samples, size, digest, tuple(digests), spec))
    return refs


def _pack_indexes(wds_loc: str, pack, split: str | None, where: str) -> list[tuple[str, str | None]]:
    """[(index location, expected sha256)] of the splits a pack.json lists."""
    if not isinstance(pack, dict):
        raise HopeError(f"{where}: not a JSON object")
    check_major(pack.get("schema_version", "?"), where)
    splits = pack.get("splits", {})
    if not isinstance(splits, dict) or not all(isinstance(v, dict) for v in splits.values()):
        raise HopeError(f"{where}: field 'splits' is not an object of split records")
    if split is not None and split not in splits:
        raise HopeError(f"{where}: no split {split!r} packed (packed: {', '.join(sorted(splits)) or 'none'})")
    out = []
    for name in sorted(splits) if split is None else [split]:
        if not SPLIT_RE.match(name):
            raise HopeError(f"{where}: field 'splits' names {name!r}, not a split name")
        out.append((_loc(wds_loc, name, INDEX), splits[name].get("sha256")))
    return out


def _refs_from_pack(wds_loc: str, pack, split: str | None) -> list[ShardRef]:
    refs = []
    for loc, want in _pack_indexes(wds_loc, pack, split, _loc(wds_loc, PACK)):
        idx = _read_json_opt(loc)
        if idx is None:
            raise HopeError(f"{loc}: listed in {PACK} but missing")
        if want is not None and hashlib.sha256(idx[1]).hexdigest() != want:
            raise HopeError(f"{loc}: sha256 differs from {PACK} (the index changed since packing); not used")
        refs += _index_refs(loc, idx[0], split)
    return refs


def resolve_shards(sources, split: str | None = None) -> list[ShardRef]:
    """Shards of the given stores, shard folders, index.json files or URLs (pack order, split filter)."""
    if isinstance(sources, (str, Path)):
        sources = [sources]
    refs: list[ShardRef] = []
    for src in sources:
        src = str(src)
        if src.endswith(".json"):
            found = _read_json_opt(src)
            if found is None:
                raise HopeError(f"{src}: no such index")
            refs += _index_refs(src, found[0], split)
            continue
        found = _read_json_opt(_loc(src, INDEX))
        if found is not None:
            got = found[0].get("split") if isinstance(found[0], dict) else None
            if split is not None and got != split:
                raise HopeError(f"{_loc(src, INDEX)}: field 'split' is {got!r}, asked for {split!r}")
            refs += _index_refs(_loc(src, INDEX), found[0], split)
            continue
        for wds_loc in (_loc(src, WDS), src):
            found = _read_json_opt(_loc(wds_loc, PACK))
            if found is not None:
                refs += _refs_from_pack(wds_loc, found[0], split)
                break
        else:
            parts = [] if _is_url(src) or not Path(src).is_dir() else [p for p in part_dirs(Path(src))]
            if not parts:
                raise HopeError(f"{src}: no shards (expected {INDEX}, {WDS}/{PACK} or a folder of packed part "
                                "stores); run `hope-convert pack` first")
            refs += resolve_shards([str(p) for p in parts], split)
    return refs


# -- reading one shard, refusing anything unsafe -----------------------------------------------
class ShardError(Exception):
    """A shard that is corrupt or unsafe (internal; surfaced as a warning or, when strict, HopeError)."""


_TAR_TYPES = {b"1": "a hard link", b"2": "a symbolic link", b"3": "a character device", b"4": "a block device",
              b"5": "a directory", b"6": "a FIFO", b"7": "a contiguous file", b"x": "a pax header",
              b"g": "a pax global header", b"L": "a GNU long name", b"K": "a GNU long link name"}


class _ShardReader:
    """Strict USTAR reader over a byte stream; never reads past the size index.json gives.

    Written by hand (not tarfile): tarfile follows pax/GNU extensions and yields links and devices we
    must refuse, and its per-member overhead alone is about 3x our streaming budget. `whole`: a
    hashlib object fed every byte read (verify's whole-shard checksum).
    """

    def __init__(self, f, ref: ShardRef, whole=None):
        self.f, self.ref, self.whole = f, ref, whole
        self.buf, self.pos, self.total = bytearray(), 0, 0

    def _count(self, data) -> None:
        self.total += len(data)
        if self.total > self.ref.bytes:
            raise ShardError(f"larger than the {self.ref.bytes} bytes its index.json says; refused")
        if self.whole is not None:
            self.whole.update(data)

    def _fill(self, n: int) -> int:
        """Make n bytes available from self.pos (fewer at end of file); returns how many are."""
        while len(self.buf) - self.pos < n:
            chunk = self.f.read(max(READ_BLOCK, n - (len(self.buf) - self.pos)))
            if not chunk:
                break
            self._count(chunk)
            if self.pos:
                del self.buf[:self.pos]
                self.pos = 0
            self.buf += chunk
        return min(n, len(self.buf) - self.pos)

    def _take(self, size: int, padded: int, name: str) -> bytearray:
        have = len(self.buf) - self.pos
        if padded <= max(have, READ_BLOCK):
            if self._fill(padded) < padded:
                raise ShardError(f"member {name!r} is cut short (truncated)")
            data = self.buf[self.pos:self.pos + size]
            self.pos += padded
            return data
        # A large member (feature tokens) is read straight into its own buffer: one copy, not three.
        out = bytearray(padded)
        with memoryview(out) as mv:
            with memoryview(self.buf) as b:
                mv[:have] = b[self.pos:]
            self.buf.clear()
            self.pos = 0
            got = have
            while got < padded:
                n = self.f.readinto(mv[got:])
                if not n:
                    raise ShardError(f"member {name!r} is cut short (truncated)")
                self._count(mv[got:got + n])
                got += n
        del out[size:]
        return out

    def members(self, spec: MemberSpec):
        """Yield (name, key, ext, data) of every member, refusing odd names, types and sizes unread."""
        while True:
            if self._fill(TAR_BLOCK) < TAR_BLOCK:
                raise ShardError("ends inside a tar header or without the end-of-archive marker (truncated)")
            h = self.buf[self.pos:self.pos + TAR_BLOCK]
            self.pos += TAR_BLOCK
            if not any(h):
                return
            name, size = self._header(h)
            key, _, ext = name.partition(".")
            if not KEY_RE.match(key):
                raise ShardError(f"member {name!r}: key is not [a-z0-9_]")
            limit = spec.limit(name, ext)
            if size > limit:
                raise ShardError(f"member {name!r} declares {size} bytes, more than the {limit} it may hold; "
                                 "refused unread")
            yield name, key, ext, self._take(size, size + (-size) % TAR_BLOCK, name)

    @staticmethod
    def _header(h: bytearray) -> tuple[str, int]:
        try:
            stored = int(bytes(h[148:156]).split(b"\0", 1)[0].strip() or b"0", 8)
        except ValueError:
            raise ShardError("tar header checksum is not octal (not a tar file?)") from None
        if stored != sum(h) - sum(h[148:156]) + 8 * 32:
            raise ShardError("tar header checksum mismatch (corrupt)")
        name = bytes(h[:100]).split(b"\0", 1)[0]
        prefix = bytes(h[345:500]).split(b"\0", 1)[0] if h[257:262] == b"ustar" else b""
        if prefix:
            name = prefix + b"/" + name
        try:
            name = name.decode("utf-8")
        except UnicodeDecodeError:
            raise ShardError(f"member name {name!r} is not UTF-8") from None
        kind = bytes(h[156:157])
        if kind not in (b"0", b"\0"):
            raise ShardError(f"member {name!r} is {_TAR_TYPES.get(kind, f'of tar type {kind!r}')}; refused")
        if name.startswith("/") or re.match(r"^[A-Za-z]:", name):
            raise ShardError(f"member {name!r} has an absolute path; refused")
        if ".." in name.replace("\\", "/").split("/"):
            raise ShardError(f"member {name!r} has a '..' path component; refused")
        raw = bytes(h[124:136])
        if raw[:1] and raw[0] & 0x80:
            raise ShardError(f"member {name!r} uses a base-256 size field; refused")
        try:
            size = int(raw.split(b"\0", 1)[0].strip() or b"0", 8)
        except ValueError:
            raise ShardError(f"member {name!r} has a non-octal size field") from None
        return name, size

    def finish(self) -> None:
        """Read the archive's padding too (hashing it for verify), then compare the size with the index."""
        self.pos = len(self.buf)
        while chunk := self.f.read(READ_BLOCK):
            self._count(chunk)
        if self.total != self.ref.bytes:
            raise ShardError(f"holds {self.total} bytes, its index.json says {self.ref.bytes} (truncated)")


def _checked_samples(reader: _ShardReader, ref: ShardRef, check: bool = True, keep=None):
    """(key, members) of each sample, after its digest matched index.json; ShardError on any defect.

    `keep(i)` false: sample i is neither kept nor hashed (another reader yields it). Returns the count.
    """
    n, key, members, h, wanted = 0, None, {}, None, False

    def close():
        if n >= ref.samples:
            raise ShardError(f"holds more samples than the {ref.samples} its index.json lists")
        if h is not None and h.hexdigest() != ref.sample_digests[n]:
            raise ShardError(f"sample {key} (clip {n + 1} of {ref.samples}) has a digest that differs from its "
                             "index.json (damaged); none of it was used")

    for name, k, ext, data in reader.members(ref.spec):
        if k != key:
            if key is not None:
                close()
                if wanted:
                    yield key, members
                n += 1
            key, members = k, {}
            wanted = keep is None or keep(n)
            h = _sample_hasher() if check and wanted else None
        if ext in members:
            raise ShardError(f"member {name!r} appears twice")
        if h is not None:
            _digest_member(h, name, data)
        members[ext] = data if wanted else None
    if key is not None:
        close()
        if wanted:
            yield key, members
        n += 1
    if n != ref.samples:
        raise ShardError(f"holds {n} samples, its index.json says {ref.samples}")


_NPY_HEADERS: dict[tuple[str, bytes], tuple] = {}


def _decode_npy(data: bytearray, ext: str, expect: tuple, where: str) -> np.ndarray:
    """np.load(allow_pickle=False) in effect, checked against index.json, each distinct header parsed once."""
    if data[:6] != b"\x93NUMPY" or len(data) < 10 or data[6] not in (1, 2, 3):
        raise ShardError(f"{where}: {ext} is not an .npy file")
    hlen_end = 10 if data[6] == 1 else 12
    header = bytes(data[:hlen_end + int.from_bytes(data[8:hlen_end], "little")])
    parsed = _NPY_HEADERS.get((ext, header))
    if parsed is None:
        try:
            read = np.lib.format.read_array_header_1_0 if data[6] == 1 else np.lib.format.read_array_header_2_0
            shape, fortran, dtype = read(io.BytesIO(header[8:]))
        except Exception as e:  # numpy's header parser raises several kinds on garbage
            raise ShardError(f"{where}: {ext} has a bad header ({_why(e)})") from None
        if dtype.hasobject or dtype.fields is not None or dtype.subdtype is not None:
            raise ShardError(f"{where}: {ext} holds dtype {dtype}; only plain numeric arrays are read")
        if (dtype, tuple(shape)) != expect[:2]:
            raise ShardError(f"{where}: {ext} has dtype {dtype} shape {tuple(shape)}, its index.json says "
                             f"{expect[0]} {expect[1]}")
        parsed = (tuple(shape), fortran, dtype, math.prod(shape) * dtype.itemsize)
        if len(_NPY_HEADERS) < 4096:
            _NPY_HEADERS[(ext, header)] = parsed
    shape, fortran, dtype, nbytes = parsed
    if len(data) != len(header) + nbytes:
        raise ShardError(f"{where}: {ext} holds {len(data) - len(header)} data bytes, its header says {nbytes}")
    arr = np.frombuffer(data, dtype=dtype, count=math.prod(shape), offset=len(header))
    return arr.reshape(shape, order="F" if fortran else "C")


def _decode_sample(key: str, members: dict, spec: MemberSpec, feature: str | None) -> dict:
    where = f"sample {key}"
    if "json" not in members:
        raise ShardError(f"{where}: no json member")
    try:
        meta = parse_json(bytes(members["json"]), f"{where}: json member")
    except HopeError as e:
        raise ShardError(str(e)) from None
    if not isinstance(meta, dict):
        raise ShardError(f"{where}: json member is not an object")
    out = {}
    for ext, (dtype, shape, (bid, name)) in spec.arrays.items():
        if ext not in members:
            raise ShardError(f"{where}: member {ext} missing")
        if bid is None or bid == feature:
            out[name] = _decode_npy(members[ext], ext, (dtype, shape), where)
    images = [b""] * spec.clip_len
    for ext, data in members.items():
        m = JPG_EXT.match(ext)
        if m:
            i = int(m.group(1))
            if i >= spec.clip_len:
                raise ShardError(f"{where}: member {ext} is beyond the clip's {spec.clip_len} frames")
            images[i] = bytes(data)
    # The values, by the rules the writer applied (hope_data.checks.VALUE_RULES): a re-packed clip with
    # NaN pressure has a valid digest, and must not pass as a clip.
    defects = value_defects(out)
    if defects:
        raise ShardError(f"{where}: {defects[0]} (clip values checked against the store's rules)")
    start, track = meta.get("start"), meta.get("track_index")
    if (type(start) is not int or start < 0 or type(track) is not int or track < 0
            or meta.get("length", spec.clip_len) != spec.clip_len):
        raise ShardError(f"{where}: json member field 'start', 'track_index' or 'length' is not a frame count "
                         f"(start {start!r}, track_index {track!r}, length {meta.get('length')!r})")
    out["images"] = images
    out["meta"] = meta
    return out


def _open_shard(ref: ShardRef):
    try:
        f = open_input(ref.url, max_bytes=ref.bytes + 1)
    except HopeError as e:
        raise ShardError(str(e).removeprefix(f"{ref.url}: ")) from None
    if not _is_url(ref.url):
        size = os.fstat(f.fileno()).st_size
        if size != ref.bytes:
            f.close()
            raise ShardError(f"is {size} bytes, its index.json says {ref.bytes} (truncated or altered); not read")
    return f


def iter_shard(ref: ShardRef, *, check_clips: bool = True, keep=None, feature: str | None = None):
    """Decoded samples of one shard, each checked against its digest before it is yielded.

    Raises ShardError on any defect; `keep(i)` false skips sample i; `feature`: the backbone id
    whose tokens are decoded into "patch_tokens" / "patch_scale" (None: none).
    """
    f = _open_shard(ref)
    try:
        reader = _ShardReader(f, ref)
        for key, members in _checked_samples(reader, ref, check_clips, keep):
            yield _decode_sample(key, members, ref.spec, feature)
        reader.finish()
    finally:
        f.close()


# -- streaming -------------------------------------------------------------------------------
def _node() -> tuple[int, int]:
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def _worker() -> tuple[int, int]:
    from torch.utils.data import get_worker_info

    info = get_worker_info()
    return (info.id, info.num_workers) if info is not None else (0, 1)


def _pick_feature(shards: list[ShardRef], features) -> str | None:
    packed = [set(r.spec.features) for r in shards]
    common = set.intersection(*packed) if packed else set()
    if features is None:
        return None
    if features == "auto":
        every = set().union(*packed) if packed else set()
        if not every:
            return None
        if len(common) == 1 and len(every) == 1:
            return common.pop()
        raise HopeError(f"the shards carry features {', '.join(sorted(every))} (not one set in all of them); "
                        "pass features=BACKBONE_ID or features=None")
    if features not in common:
        missing = sorted({r.url.rsplit("/", 1)[0] for r in shards if features not in r.spec.features})
        raise HopeError(f"features {features!r} are not packed in {', '.join(missing)}; pack with --features {features}")
    return features


class _ClipStreamBase:
    """Clips from webdataset shards, as `Store.clip` returns them plus "meta".

    `sources`: stores, shard folders, index.json files or URLs of them. Shards are divided between
    nodes (torch.distributed) and DataLoader workers; with fewer shards than readers every reader
    scans all shards and keeps every k-th clip, so no clip is lost or doubled. Every clip is checked
    against its digest in index.json before it is yielded (`check_clips=False` skips that); a
    damaged or unsafe shard is skipped from the first bad clip on, with a warning, and counted in
    `skipped_shards` (per process); `strict=True` raises instead. `features`: "auto" gives the
    packed patch tokens as "patch_tokens" (and int8's "patch_scale") when the shards carry one set,
    a backbone id picks one, None leaves them undecoded; `self.feature` says which.
    """

    def __init__(self, sources, split: str | None = None, shuffle_buffer: int = 0, decode_images: bool = False,
                 image_size=None, seed: int = 0, as_torch: bool = False, strict: bool = False,
                 shuffle_shards: bool | None = None, check_clips: bool = True, features="auto"):
        super().__init__()
        self.shards = resolve_shards(sources, split)
        self.split = split
        self.num_samples = sum(s.samples for s in self.shards)
        self.feature = _pick_feature(self.shards, features)
        self.feature_precision = self.shards[0].spec.features[self.feature] if self.feature else None
        self.shuffle_buffer = int(shuffle_buffer)
        self.shuffle_shards = self.shuffle_buffer > 0 if shuffle_shards is None else shuffle_shards
        self.decode_images = decode_images
        if isinstance(image_size, int):
            image_size = (image_size, image_size)
        self.image_size = tuple(image_size) if image_size is not None else None
        self.seed, self.epoch = int(seed), 0
        self.as_torch, self.strict, self.check_clips = as_torch, strict, check_clips
        self.skipped_shards = 0
        self.skipped: list[str] = []

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __iter__(self):
        shards = list(self.shards)
        if self.shuffle_shards:
            random.Random(self.seed * 1000003 + self.epoch).shuffle(shards)  # same order on every reader
        rank, world = _node()
        wid, nworkers = _worker()
        me, readers = rank * nworkers + wid, world * nworkers
        samples = self._samples(shards[me::readers] if len(shards) >= readers else shards,
                                None if len(shards) >= readers else (me, readers))
        if self.shuffle_buffer > 1:
            rng = random.Random(self.seed * 1000003 + self.epoch * 1009 + me)
            samples = _shuffled(samples, self.shuffle_buffer, rng)
        for sample in samples:
            yield self._finish(sample)

    def _samples(self, shards, modulo):
        counter = [0]

        def keep(_):
            counter[0] += 1
            return (counter[0] - 1) % modulo[1] == modulo[0]

        errors = (ShardError, HopeError, *read_errors())
        for ref in shards:
            read = 0
            try:
                for sample in iter_shard(ref, check_clips=self.check_clips, keep=keep if modulo else None,
                                         feature=self.feature):
                    read += 1
                    yield sample
            except errors as e:
                self._skip(ref, e, read)

    def _skip(self, ref: ShardRef, error: Exception, read: int) -> None:
        why = str(error) if isinstance(error, (ShardError, HopeError)) else _why(error)
        message = (f"{ref.url}: shard skipped: {why} ({read} of its {ref.samples} clips had been yielded"
                   + (", each checked against its digest)" if self.check_clips else ", unchecked)"))
        if self.strict:
            raise HopeError(message) from None
        self.skipped_shards += 1
        self.skipped.append(message)
        warnings.warn(message, RuntimeWarning, stacklevel=3)

    def _finish(self, sample: dict) -> dict:
        if self.decode_images:
            sample["images"] = self._decode_images(sample["images"], sample["meta"])
        if self.as_torch:
            import torch

            for k, v in sample.items():
                if isinstance(v, np.ndarray):
                    sample[k] = torch.from_numpy(v)
        return sample

    def _decode_images(self, jpgs: list[bytes], meta: dict) -> np.ndarray:
        import cv2

        frames = []
        for i, jpg in enumerate(jpgs):
            if not jpg:
                frames.append(None)
                continue
            img = cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR)
            if img is None:
                raise HopeError(f"clip {meta.get('track_id')}+{meta.get('start')}: frame {i} is not a decodable JPEG")
            if self.image_size is not None and img.shape[:2] != self.image_size:
                img = cv2.resize(img, self.image_size[::-1], interpolation=cv2.INTER_AREA)
            frames.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
        shapes = {f.shape for f in frames if f is not None}
        if len(shapes) > 1:
            raise HopeError(f"clip {meta.get('track_id')}+{meta.get('start')}: frames differ in size {sorted(shapes)}; "
                            "pass image_size")
        shape = shapes.pop() if shapes else (*(self.image_size or (0, 0)), 3)
        out = np.zeros((len(frames), *shape), np.uint8)  # a frame without an image stays black
        for i, f in enumerate(frames):
            if f is not None:
                out[i] = f
        return out

    def __len__(self) -> int:
        return self.num_samples


def _shuffled(samples, size: int, rng: random.Random):
    buf = []
    for s in samples:
        if len(buf) < size:
            buf.append(s)
            continue
        i = rng.randrange(size)
        yield buf[i]
        buf[i] = s
    rng.shuffle(buf)
    yield from buf


_CLASSES: dict[str, type] = {}


def __getattr__(name: str):
    # ClipStream subclasses torch's IterableDataset; built on first use so that packing and verifying
    # never pay for importing torch.
    if name == "ClipStream":
        if name not in _CLASSES:
            from torch.utils.data import IterableDataset

            cls = type("ClipStream", (_ClipStreamBase, IterableDataset), {"__module__": __name__,
                                                                          "__doc__": _ClipStreamBase.__doc__})
            _CLASSES[name] = cls
        return _CLASSES[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# -- verifying -------------------------------------------------------------------------------
def verify(path_or_url) -> list[str]:
    """Every checksum mismatch of a store, a packed wds folder, a shard folder or a URL of one.

    Reads each file once, sequentially (no HTTP range requests), never more bytes than its
    manifest or index says, and refuses special files and paths outside the store.
    """
    from hope_data.validate import checksum_defects

    src = str(path_or_url).rstrip("/")
    found = _read_json_opt(_loc(src, MANIFEST), _manifest_cap())
    if found is not None:
        manifest = read_manifest(src)
        problems = [f"{src}/{d}" for d in checksum_defects(src if _is_url(src) else Path(src), manifest)]
        pack = _read_json_opt(_loc(src, WDS, PACK))
        if pack is not None:
            digest = hashlib.sha256(found[1]).hexdigest()
            if not isinstance(pack[0], dict) or pack[0].get("store_manifest_sha256") != digest:
                problems.append(f"{_loc(src, WDS, PACK)}: field 'store_manifest_sha256' does not match "
                                f"{MANIFEST}: the shards were packed from another version of the store; pack again")
            problems += _verify_pack(_loc(src, WDS), pack[0])
        return problems
    pack = _read_json_opt(_loc(src, PACK))
    if pack is not None:
        return _verify_pack(src, pack[0])
    index = _read_json_opt(_loc(src, INDEX))
    if index is not None:
        return _verify_index(_loc(src, INDEX), index[0])
    if not _is_url(src) and Path(src).is_dir() and part_dirs(Path(src)):
        return [p for part in part_dirs(Path(src)) for p in verify(part)]
    raise HopeError(f"{src}: nothing to verify (no {MANIFEST}, {PACK} or {INDEX})")


def _verify_pack(wds_loc: str, pack) -> list[str]:
    try:
        listed = _pack_indexes(wds_loc, pack, None, _loc(wds_loc, PACK))
    except HopeError as e:
        return [str(e)]
    problems = []
    for loc, want in listed:
        try:
            found = _read_json_opt(loc)
        except HopeError as e:
            problems.append(str(e))
            continue
        if found is None:
            problems.append(f"{loc}: listed in {PACK} but missing")
            continue
        if want and hashlib.sha256(found[1]).hexdigest() != want:
            problems.append(f"{loc}: sha256 differs from {PACK} (index changed since packing)")
        problems += _verify_index(loc, found[0])
    return problems


def _verify_index(loc: str, index) -> list[str]:
    try:
        refs = _index_refs(loc, index, None)
    except HopeError as e:
        return [str(e)]
    problems = [p for ref in refs for p in _verify_shard(ref)]
    if not _is_url(loc):
        listed = {Path(r.url).name for r in refs}
        for p in sorted(Path(loc).parent.glob("*.tar")):
            if p.name not in listed:
                problems.append(f"{p}: shard not listed in {INDEX}")
    return problems


def _verify_shard(ref: ShardRef) -> list[str]:
    """Whole-shard size and sha256 plus every sample's digest, in one bounded sequential read."""
    try:
        f = _open_shard(ref)
    except FileNotFoundError:
        return [f"{ref.url}: shard listed in {INDEX} is missing"]
    except ShardError as e:
        return [f"{ref.url}: {e}"]
    except read_errors() as e:
        return [f"{ref.url}: cannot be read ({_why(e)})"]
    whole = hashlib.sha256()
    defect = None
    try:
        reader = _ShardReader(f, ref, whole)
        try:
            for key, members in _checked_samples(reader, ref):
                _decode_sample(key, members, ref.spec, None)  # the values too: a digest proves no sanity
        except ShardError as e:
            defect = str(e)
        reader.finish()  # the rest is hashed too: the whole-shard sha256 says whether the bytes changed
    except ShardError as e:
        return [f"{ref.url}: {e}"]  # the size is off: that says more than the first bad member
    except HopeError as e:
        return [str(e) if str(e).startswith(ref.url) else f"{ref.url}: {e}"]
    except read_errors() as e:
        return [f"{ref.url}: cannot be read ({_why(e)})"]
    finally:
        f.close()
    if whole.hexdigest() != ref.sha256:
        return [f"{ref.url}: sha256 mismatch (content changed since packing)" + (f": {defect}" if defect else "")]
    return [f"{ref.url}: {defect}"] if defect else []


# -- helpers of the store's checksum check (hope_data.validate.checksum_defects) -----------------
def safe_relative(rel) -> bool:
    """A manifest path that stays inside the store: relative, no '..', '.', empty or backslash parts."""
    if not isinstance(rel, str) or not rel or rel.startswith("/") or "\\" in rel or "\0" in rel or ":" in rel:
        return False
    return all(part not in ("", ".", "..") for part in rel.split("/"))


def file_digest(loc: str, want_bytes: int) -> tuple[int, str | None]:
    """(size, sha256) of a local regular file or URL, reading at most want_bytes + 1 bytes, once.

    The sha256 is None when the size differs (a larger file is not read to its end).
    """
    with open_input(loc, max_bytes=want_bytes + 1) as f:
        if not _is_url(loc):
            size = os.fstat(f.fileno()).st_size
            if size != want_bytes:
                return size, None
        h, size = hashlib.sha256(), 0
        while size <= want_bytes and (chunk := f.read(min(READ_BLOCK, want_bytes + 1 - size))):
            h.update(chunk)
            size += len(chunk)
    return size, h.hexdigest() if size == want_bytes else None


def card_vouched_by_pack(root) -> dict | None:
    """{bytes, sha256} of the card `pack` wrote, from wds/pack.json, if that names the current manifest.

    `pack` rewrites README.md after the manifest was published and records the new card there.
    """
    try:
        pack, manifest = _read_json_opt(_loc(root, WDS, PACK)), _read_json_opt(_loc(root, MANIFEST), _manifest_cap())
    except HopeError:
        return None
    if pack is None or manifest is None or not isinstance(pack[0], dict):
        return None
    if pack[0].get("store_manifest_sha256") != hashlib.sha256(manifest[1]).hexdigest():
        return None
    card = pack[0].get("card")
    return card if isinstance(card, dict) else None

"""Webdataset shards of clips: pack a store into tar shards, stream clips back safely, verify checksums.

Layout (DESIGN section 3): ``OUT/wds/<split>/<source>-<split>-NNNNNN.tar``, an ``index.json`` per split
(samples, bytes, sha256 per shard) and ``OUT/wds/pack.json`` (written last: the packing is complete
when it exists) that ties the split indexes to the store manifest they were packed from.

A sample is T consecutive frames of one track: one ``<field>.npy`` per schema field, a ``json``
with its metadata and ``frame_NN.jpg`` with the stored JPEG bytes. Shards may come from anyone, so
the reader parses tar headers itself and refuses anything but plain members of those three types.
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

from hope_data.errors import HopeError
from hope_data.schema import FRAME_FIELDS, SCHEMA_VERSION, check_major
from hope_data.store import MANIFEST, Store, _atomic_write_json, _is_url, _join, part_dirs, read_manifest

WDS = "wds"
INDEX = "index.json"
PACK = "pack.json"
KEY_RE = re.compile(r"^[a-z0-9_]+$")
SHARD_NAME_RE = re.compile(r"^[a-z0-9_][a-z0-9_.-]*\.tar$")
SPLIT_RE = re.compile(r"^[A-Za-z0-9_-]+$")
NPY_EXT = re.compile(r"^([A-Za-z0-9_]+)\.npy$")  # field names (camera_K)
JPG_EXT = re.compile(r"^frame_([0-9]+)\.jpg$")
STORE_ATTRS_IN_META = ("schema_version", "source", "source_release", "pressure_unit", "contact_rule",
                       "mano_origin", "image_mode")
MAX_MEMBER_BYTES = 64 << 20    # any member, whatever its type
MAX_IMAGE_BYTES = 32 << 20
MAX_JSON_BYTES = 1 << 20
NPY_HEADER_ALLOWANCE = 4096    # an .npy header is at most this long
READ_BLOCK = 1 << 20
TAR_BLOCK = 512
TAR_RECORD = 10240             # tarfile pads the archive to a multiple of this
PACK_WINDOW = 512              # frames read from the store at once while packing


def _tar_member_bytes(size: int) -> int:
    return TAR_BLOCK + -(-size // TAR_BLOCK) * TAR_BLOCK


def _tar_final_bytes(payload: int) -> int:
    return -(-(payload + 2 * TAR_BLOCK) // TAR_RECORD) * TAR_RECORD


def _npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(arr), allow_pickle=False)
    return buf.getvalue()


def manifest_sha256(path) -> str:
    """sha256 of a store's manifest.json bytes (for a folder of parts: of the parts' digests in order)."""
    import fsspec

    if not _is_url(path) and not Path(path, MANIFEST).exists() and Path(path).is_dir():
        parts = part_dirs(Path(path))
        if parts:
            return hashlib.sha256("".join(manifest_sha256(p) for p in parts).encode()).hexdigest()
    loc = _join(path, MANIFEST) if _is_url(path) else str(Path(path) / MANIFEST)
    try:
        with fsspec.open(loc, "rb") as f:
            return hashlib.sha256(f.read()).hexdigest()
    except FileNotFoundError:
        raise HopeError(f"{path}: no manifest.json: not a complete HOPE store") from None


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
        self._write(key, members)
        self._count += 1
        self._payload += size

    def _start(self) -> None:
        self._name = f"{self.stem}-{len(self.done):06d}.tar"
        self._tmp = self.folder / f".{self._name}.tmp"
        self._file = open(self._tmp, "wb")
        self._writer = _HashingWriter(self._file)
        self._tar = tarfile.open(fileobj=self._writer, mode="w|", format=tarfile.USTAR_FORMAT)
        self._count, self._payload = 0, 0

    def _write(self, key: str, members: dict[str, bytes]) -> None:
        for ext in sorted(members):
            info = tarfile.TarInfo(f"{key}.{ext}")
            info.size, info.mtime, info.mode = len(members[ext]), self.mtime, 0o444
            info.uname = info.gname = "hope"
            self._tar.addfile(info, io.BytesIO(members[ext]))

    def _finish(self) -> None:
        self._tar.close()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        os.replace(self._tmp, self.folder / self._name)
        self.done.append({"name": self._name, "samples": self._count, "bytes": self._writer.bytes,
                          "sha256": self._writer.sha.hexdigest()})
        self._writer = None

    def abort(self) -> None:
        if self._writer is not None:
            self._writer.f = io.BytesIO()  # let tarfile finish into nothing; the temp file is dropped
            self._tar.close()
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


def pack_store(store_path, clip_len: int = 10, stride: int = 5, max_samples: int = 256,
               max_bytes: float = 512e6, progress: bool | None = None) -> dict[str, dict]:
    """Pack a published store into webdataset shards of clips; returns {split: index dict}.

    A clip is `clip_len` consecutive frames of one track; clips start every `stride` frames and
    never cross tracks, so a track shorter than `clip_len` gives none (listed in the index).
    """
    store_path = Path(store_path)
    for name, value, low in (("clip_len", clip_len, 1), ("stride", stride, 1), ("max_samples", max_samples, 1)):
        if int(value) != value or value < low:
            raise HopeError(f"{store_path}: packing argument '{name}' is {value!r}, expected an integer >= {low}")
    if not max_bytes > 0:
        raise HopeError(f"{store_path}: packing argument 'max_bytes' is {max_bytes!r}, expected > 0")
    if not (store_path / MANIFEST).exists() and store_path.is_dir() and part_dirs(store_path):
        return _pack_parts(store_path, clip_len, stride, max_samples, max_bytes, progress)
    store = Store(store_path)
    attrs = store.attrs
    wds = store_path / WDS
    wds.mkdir(exist_ok=True)
    # From here on an interrupted packing never looks complete.
    (wds / PACK).unlink(missing_ok=True)
    for old in wds.glob(f"*/{INDEX}"):
        old.unlink()
    try:
        mtime = int(datetime.fromisoformat(attrs["created"]).timestamp())
    except (KeyError, ValueError):
        mtime = 0
    source = _safe_name(attrs.get("source", "store"))
    sinks: dict[str, _SplitShards] = {}
    short: dict[str, list[str]] = {}
    track_count: dict[str, int] = {}
    from tqdm import tqdm

    try:
        _pack_tracks(store, wds, tqdm(store.tracks, desc=f"pack {store_path.name}", unit="track",
                                      disable=None if progress is None else not progress),
                     sinks, short, track_count, source, (clip_len, stride, max_samples, max_bytes, mtime))
    except BaseException:
        for sink in sinks.values():
            sink.abort()
        raise
    result = {}
    manifest_digest = manifest_sha256(store_path)
    pack_record = {"format": "hope-wds", "schema_version": SCHEMA_VERSION, "source": attrs.get("source"),
                   "clip_len": clip_len, "stride": stride, "max_samples": max_samples, "max_bytes": max_bytes,
                   "store_manifest_sha256": manifest_digest, "splits": {}}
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
                 "fields": {k: {"dtype": v.dtype.str, "shape": [clip_len, *v.tail_shape]}
                            for k, v in FRAME_FIELDS.items()},
                 "shards": shards}
        _atomic_write_json(wds / split / INDEX, index)
        pack_record["splits"][split] = {"index": f"{split}/{INDEX}", "sha256": _sha256_path(wds / split / INDEX),
                                        "samples": index["samples"], "shards": len(shards)}
        result[split] = index
    for stale in wds.iterdir():
        if stale.is_dir() and stale.name not in sinks:
            for f in stale.iterdir():
                f.unlink()
            stale.rmdir()
    _atomic_write_json(wds / PACK, pack_record)
    return result


def _pack_tracks(store, wds: Path, tracks, sinks, short, track_count, source: str, args) -> None:
    clip_len, stride, max_samples, max_bytes, mtime = args
    for info in tracks:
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
                block_start, block_stop = s, min(info.length, s + max(PACK_WINDOW, clip_len))
                block = store.clip(info.index, block_start, block_stop - block_start, images=True)
            a = s - block_start
            sinks[info.split].add(f"t{info.index:06d}_s{s:06d}",
                                  _clip_members(block, a, clip_len, info, s, store.attrs))


def _clip_members(block: dict, a: int, clip_len: int, info, start: int, attrs: dict) -> dict[str, bytes]:
    members = {f"{name}.npy": _npy_bytes(block[name][a:a + clip_len]) for name in FRAME_FIELDS}
    meta = {"track_index": info.index, "track_id": info.track_id, "sequence": info.sequence, "split": info.split,
            "side": info.side, "camera": info.camera, "start": start, "length": clip_len,
            "source_frames": block["source_frame"][a:a + clip_len].tolist(), "track_meta": info.meta,
            "store": {k: attrs[k] for k in STORE_ATTRS_IN_META if k in attrs}}
    members["json"] = json.dumps(meta, sort_keys=True).encode()
    width = max(2, len(str(clip_len - 1)))
    for i, jpg in enumerate(block["images"][a:a + clip_len]):
        if jpg:  # a frame without an image has no member; the reader gives b"" for it
            members[f"frame_{i:0{width}d}.jpg"] = jpg
    return members


def _pack_parts(folder: Path, clip_len, stride, max_samples, max_bytes, progress) -> dict[str, dict]:
    merged: dict[str, dict] = {}
    for part in part_dirs(folder):
        for split, idx in pack_store(part, clip_len, stride, max_samples, max_bytes, progress).items():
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
@dataclass(frozen=True)
class ShardRef:
    url: str
    split: str
    samples: int
    bytes: int
    sha256: str
    clip_len: int


def _read_json_opt(loc: str, limit: int = 64 << 20) -> tuple[dict, bytes] | None:
    """(parsed JSON, raw bytes) of a local path or URL, or None when it does not exist."""
    import fsspec

    try:
        with fsspec.open(loc, "rb") as f:
            raw = f.read(limit + 1)
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
        return None
    if len(raw) > limit:
        raise HopeError(f"{loc}: larger than {limit} bytes; not a HOPE index")
    try:
        return json.loads(raw), raw
    except ValueError as e:
        raise HopeError(f"{loc}: not valid JSON ({e})") from None


def _loc(base, *parts) -> str:
    return _join(base, *parts) if _is_url(base) else str(Path(base, *parts))


def _index_refs(loc: str, index: dict, split: str | None) -> list[ShardRef]:
    for key in ("schema_version", "split", "clip_len", "shards"):
        if key not in index:
            raise HopeError(f"{loc}: field '{key}' missing")
    check_major(index["schema_version"], loc)
    if split is not None and index["split"] != split:
        return []
    base = loc.rsplit("/", 1)[0] if _is_url(loc) else str(Path(loc).parent)
    refs = []
    for s in index["shards"]:
        name = s.get("name", "")
        # An index from elsewhere must not point outside its folder.
        if not SHARD_NAME_RE.match(name):
            raise HopeError(f"{loc}: field 'shards' names {name!r}, not a plain shard file name")
        refs.append(ShardRef(_loc(base, name), index["split"], int(s["samples"]), int(s["bytes"]), str(s["sha256"]),
                             int(index["clip_len"])))
    return refs


def _pack_indexes(wds_loc: str, pack: dict, split: str | None, where: str) -> list[tuple[str, str | None]]:
    """[(index location, expected sha256)] of the splits a pack.json lists."""
    check_major(pack.get("schema_version", "?"), where)
    splits = pack.get("splits", {})
    if split is not None and split not in splits:
        raise HopeError(f"{where}: no split {split!r} packed (packed: {', '.join(sorted(splits)) or 'none'})")
    out = []
    for name in sorted(splits) if split is None else [split]:
        if not SPLIT_RE.match(name):
            raise HopeError(f"{where}: field 'splits' names {name!r}, not a split name")
        out.append((_loc(wds_loc, name, INDEX), splits[name].get("sha256")))
    return out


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
            if split is not None and found[0].get("split") != split:
                raise HopeError(f"{_loc(src, INDEX)}: field 'split' is {found[0].get('split')!r}, asked for {split!r}")
            refs += _index_refs(_loc(src, INDEX), found[0], split)
            continue
        for wds_loc in (_loc(src, WDS), src):
            found = _read_json_opt(_loc(wds_loc, PACK))
            if found is not None:
                for loc, _ in _pack_indexes(wds_loc, found[0], split, _loc(wds_loc, PACK)):
                    idx = _read_json_opt(loc)
                    if idx is None:
                        raise HopeError(f"{loc}: listed in {PACK} but missing")
                    refs += _index_refs(loc, idx[0], split)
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
    """Strict USTAR reader over a byte stream, hashing as it reads.

    Written by hand (not tarfile): tarfile follows pax/GNU extensions and yields links and devices we
    must refuse, and its per-member overhead alone is about 3x our streaming budget.
    """

    def __init__(self, f, ref: ShardRef):
        self.f, self.ref = f, ref
        self.buf, self.pos = bytearray(), 0
        self.total, self.sha = 0, hashlib.sha256()

    def _fill(self, n: int) -> int:
        """Make n bytes available from self.pos (fewer at end of file); returns how many are."""
        while len(self.buf) - self.pos < n:
            chunk = self.f.read(max(READ_BLOCK, n - (len(self.buf) - self.pos)))
            if not chunk:
                break
            self.total += len(chunk)
            if self.total > self.ref.bytes:
                raise ShardError(f"larger than the {self.ref.bytes} bytes its index.json says; refused")
            self.sha.update(chunk)
            if self.pos:
                del self.buf[:self.pos]
                self.pos = 0
            self.buf += chunk
        return min(n, len(self.buf) - self.pos)

    def _read(self, n: int) -> bytearray:
        got = self._fill(n)
        out = self.buf[self.pos:self.pos + got]
        self.pos += got
        return out

    def members(self, limit_for):
        """Yield (name, data); `limit_for(name)` gives the most bytes that member may hold."""
        while True:
            h = self._read(TAR_BLOCK)
            if len(h) < TAR_BLOCK:
                raise ShardError("ends inside a tar header or without the end-of-archive marker (truncated)")
            if not any(h):
                return
            name, size = self._header(h)
            limit = limit_for(name)
            if size > limit:
                raise ShardError(f"member {name!r} declares {size} bytes, more than the {limit} it may hold; "
                                 "refused unread")
            padded = size + (-size) % TAR_BLOCK
            if self._fill(padded) < padded:
                raise ShardError(f"member {name!r} is cut short (truncated)")
            data = self.buf[self.pos:self.pos + size]
            self.pos += padded
            yield name, data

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

    def finish(self, check_sha256: bool) -> None:
        """Read the archive's padding too, then compare size and sha256 with the index."""
        self.pos = len(self.buf)
        while self._read(READ_BLOCK):
            pass
        if self.total != self.ref.bytes:
            raise ShardError(f"holds {self.total} bytes, its index.json says {self.ref.bytes}")
        if check_sha256 and self.sha.hexdigest() != self.ref.sha256:
            raise ShardError("sha256 differs from its index.json (content changed)")


_NPY_HEADERS: dict[bytes, tuple] = {}


def _decode_npy(data: bytearray, field: str, clip_len: int, where: str) -> np.ndarray:
    """np.load(allow_pickle=False) in effect, with each distinct header parsed once (headers repeat)."""
    if data[:6] != b"\x93NUMPY" or len(data) < 10:
        raise ShardError(f"{where}: {field}.npy is not an .npy file")
    major = data[6]
    hlen_end = 10 if major == 1 else 12
    hlen = int.from_bytes(data[8:hlen_end], "little")
    header = bytes(data[:hlen_end + hlen])
    parsed = _NPY_HEADERS.get(header)
    if parsed is None:
        try:
            read = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
            shape, fortran, dtype = read(io.BytesIO(header[8:]))
        except (ValueError, OSError) as e:
            raise ShardError(f"{where}: {field}.npy has a bad header ({e})") from None
        if dtype.hasobject or dtype.fields is not None or dtype.subdtype is not None:
            raise ShardError(f"{where}: {field}.npy holds dtype {dtype}; only plain numeric arrays are read")
        spec = FRAME_FIELDS.get(field)
        if spec is not None and (dtype != spec.dtype or tuple(shape) != (clip_len, *spec.tail_shape)):
            raise ShardError(f"{where}: field '{field}' has dtype {dtype} shape {tuple(shape)}, expected "
                             f"{spec.dtype} {(clip_len, *spec.tail_shape)}")
        parsed = (tuple(shape), fortran, dtype, math.prod(shape) * dtype.itemsize)
        if len(_NPY_HEADERS) < 4096:
            _NPY_HEADERS[header] = parsed
    shape, fortran, dtype, nbytes = parsed
    if len(data) != len(header) + nbytes:
        raise ShardError(f"{where}: {field}.npy holds {len(data) - len(header)} data bytes, its header says {nbytes}")
    arr = np.frombuffer(data, dtype=dtype, count=math.prod(shape), offset=len(header))
    return arr.reshape(shape, order="F" if fortran else "C")


def _open_shard(ref: ShardRef):
    if _is_url(ref.url):
        import fsspec

        kw = {"block_size": 0} if ref.url.startswith(("http://", "https://")) else {}
        return fsspec.open(ref.url, "rb", **kw).open()
    size = os.stat(ref.url).st_size
    if size != ref.bytes:
        raise ShardError(f"is {size} bytes, its index.json says {ref.bytes} (truncated or altered); not read")
    return open(ref.url, "rb", buffering=0)


def _member_limit(clip_len: int):
    def limit(name: str) -> int:
        ext = name.split(".", 1)[1] if "." in name else ""
        m = NPY_EXT.match(ext)
        if m and m.group(1) in FRAME_FIELDS:
            spec = FRAME_FIELDS[m.group(1)]
            return NPY_HEADER_ALLOWANCE + clip_len * math.prod(spec.tail_shape) * spec.dtype.itemsize
        if ext == "json":
            return MAX_JSON_BYTES
        if JPG_EXT.match(ext):
            return MAX_IMAGE_BYTES
        return MAX_MEMBER_BYTES
    return limit


def _raw_samples(reader: _ShardReader, clip_len: int):
    """Group members into samples by key, refusing unknown member types and odd keys."""
    key, members = None, {}
    for name, data in reader.members(_member_limit(clip_len)):
        k, _, ext = name.partition(".")
        if not KEY_RE.match(k):
            raise ShardError(f"member {name!r}: key is not [a-z0-9_]")
        if not (ext == "json" or NPY_EXT.match(ext) or JPG_EXT.match(ext)):
            raise ShardError(f"member {name!r}: type .{ext.rsplit('.', 1)[-1]} is not allowed "
                             "(only .npy, .json, frame_NN.jpg); refused")
        if k != key:
            if key is not None:
                yield key, members
            key, members = k, {}
        if ext in members:
            raise ShardError(f"member {name!r} appears twice")
        members[ext] = data
    if key is not None:
        yield key, members


def _decode_sample(key: str, members: dict, clip_len: int) -> dict:
    where = f"sample {key}"
    if "json" not in members:
        raise ShardError(f"{where}: no json member")
    try:
        meta = json.loads(bytes(members["json"]))
    except ValueError as e:
        raise ShardError(f"{where}: json member is not valid JSON ({e})") from None
    if not isinstance(meta, dict):
        raise ShardError(f"{where}: json member is not an object")
    out = {}
    for ext, data in members.items():
        m = NPY_EXT.match(ext)
        if m:
            out[m.group(1)] = _decode_npy(data, m.group(1), clip_len, where)
    missing = [f for f in FRAME_FIELDS if f not in out]
    if missing:
        raise ShardError(f"{where}: member(s) {', '.join(f + '.npy' for f in missing)} missing")
    images = [b""] * clip_len
    for ext, data in members.items():
        m = JPG_EXT.match(ext)
        if m:
            i = int(m.group(1))
            if i >= clip_len:
                raise ShardError(f"{where}: member {ext} is beyond the clip's {clip_len} frames")
            images[i] = bytes(data)
    out["images"] = images
    out["meta"] = meta
    return out


def iter_shard(ref: ShardRef, *, check_sha256: bool = True, keep=None):
    """Decoded samples of one shard; raises ShardError on any defect. `keep(i)` skips decoding others."""
    f = _open_shard(ref)
    try:
        reader = _ShardReader(f, ref)
        n = 0
        for key, members in _raw_samples(reader, ref.clip_len):
            if keep is None or keep(n):
                yield _decode_sample(key, members, ref.clip_len)
            n += 1
        reader.finish(check_sha256)
        if n != ref.samples:
            raise ShardError(f"holds {n} samples, its index.json says {ref.samples}")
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


class _ClipStreamBase:
    """Clips from webdataset shards, as `Store.clip` returns them plus "meta".

    `sources`: stores, shard folders, index.json files or URLs of them. Shards are divided between
    nodes (torch.distributed) and DataLoader workers; with fewer shards than readers every reader
    scans all shards and keeps every k-th clip, so no clip is lost or doubled. A corrupt shard is
    skipped with a warning and counted in `skipped_shards` (per process); `strict=True` raises.
    """

    def __init__(self, sources, split: str | None = None, shuffle_buffer: int = 0, decode_images: bool = False,
                 image_size=None, seed: int = 0, as_torch: bool = False, strict: bool = False,
                 shuffle_shards: bool | None = None, check_sha256: bool = True):
        super().__init__()
        self.shards = resolve_shards(sources, split)
        self.split = split
        self.num_samples = sum(s.samples for s in self.shards)
        self.shuffle_buffer = int(shuffle_buffer)
        self.shuffle_shards = self.shuffle_buffer > 0 if shuffle_shards is None else shuffle_shards
        self.decode_images = decode_images
        if isinstance(image_size, int):
            image_size = (image_size, image_size)
        self.image_size = tuple(image_size) if image_size is not None else None
        self.seed, self.epoch = int(seed), 0
        self.as_torch, self.strict, self.check_sha256 = as_torch, strict, check_sha256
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

        for ref in shards:
            read = 0
            try:
                for sample in iter_shard(ref, check_sha256=self.check_sha256, keep=keep if modulo else None):
                    read += 1
                    yield sample
            except (ShardError, OSError, EOFError) as e:
                self._skip(ref, e, read)

    def _skip(self, ref: ShardRef, error: Exception, read: int) -> None:
        message = (f"{ref.url}: shard skipped: {error} ({read} of its {ref.samples} clips had been read)")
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
    """Every checksum mismatch of a store, a packed wds folder, a shard folder or a URL of one."""
    from hope_data.validate import checksum_defects

    src = str(path_or_url).rstrip("/")
    found = _read_json_opt(_loc(src, MANIFEST))
    if found is not None:
        manifest = read_manifest(src)
        problems = [f"{src}/{d}" for d in checksum_defects(src if _is_url(src) else Path(src), manifest)]
        pack = _read_json_opt(_loc(src, WDS, PACK))
        if pack is not None:
            digest = hashlib.sha256(found[1]).hexdigest()
            if pack[0].get("store_manifest_sha256") != digest:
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


def _verify_pack(wds_loc: str, pack: dict) -> list[str]:
    problems = []
    for loc, want in _pack_indexes(wds_loc, pack, None, _loc(wds_loc, PACK)):
        found = _read_json_opt(loc)
        if found is None:
            problems.append(f"{loc}: listed in {PACK} but missing")
            continue
        if want and hashlib.sha256(found[1]).hexdigest() != want:
            problems.append(f"{loc}: sha256 differs from {PACK} (index changed since packing)")
        problems += _verify_index(loc, found[0])
    return problems


def _verify_index(loc: str, index: dict) -> list[str]:
    import fsspec

    problems = []
    refs = _index_refs(loc, index, None)
    for ref in refs:
        h, size = hashlib.sha256(), 0
        try:
            with fsspec.open(ref.url, "rb") as f:
                while chunk := f.read(READ_BLOCK):
                    h.update(chunk)
                    size += len(chunk)
        except FileNotFoundError:
            problems.append(f"{ref.url}: shard listed in {INDEX} is missing")
            continue
        if size != ref.bytes:
            problems.append(f"{ref.url}: size {size} bytes, {INDEX} says {ref.bytes}")
        elif h.hexdigest() != ref.sha256:
            problems.append(f"{ref.url}: sha256 mismatch (content changed since packing)")
    if not _is_url(loc):
        listed = {Path(r.url).name for r in refs}
        for p in sorted(Path(loc).parent.glob("*.tar")):
            if p.name not in listed:
                problems.append(f"{p}: shard not listed in {INDEX}")
    return problems

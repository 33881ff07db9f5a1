"""index.json read back: what the members of every sample hold (`MemberSpec`) and the shards it lists
(`ShardRef`), each field checked before anything is read by it: an index may come from anyone."""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hope_data.errors import HopeError
from hope_data.features import SCALE, TOKENS
from hope_data.schema import FRAME_FIELDS, check_major
from hope_data.shards.digests import SAMPLE_DIGEST
from hope_data.shards.inputs import _loc
from hope_data.shards.layout import (
    BACKBONE_RE,
    HEX32_RE,
    HEX64_RE,
    JPG_EXT,
    MAX_IMAGE_BYTES,
    MAX_JSON_BYTES,
    MAX_MEMBER_BYTES,
    NPY_EXT,
    NPY_HEADER_ALLOWANCE,
    SHARD_NAME_RE,
    SPLIT_RE,
    ShardError,
    feature_member,
)
from hope_data.store import _is_url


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



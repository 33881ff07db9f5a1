"""One shard's clips: each sample's members decoded (.npy checked against index.json, the clip's values
against the store's rules) after its digest matched."""
from __future__ import annotations

import io
import math
import os

import numpy as np

from hope_data.checks import value_defects
from hope_data.errors import HopeError
from hope_data.shards.index import MemberSpec, ShardRef
from hope_data.shards.inputs import _why, open_input, parse_json
from hope_data.shards.layout import JPG_EXT, ShardError
from hope_data.shards.tar_reader import _checked_samples, _ShardReader
from hope_data.store import _is_url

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



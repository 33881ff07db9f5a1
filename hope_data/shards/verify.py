"""Verifying: every checksum of a store, its pack.json, the indexes and the shards (whole-shard size and
sha256 and every clip's digest), each file read once, sequentially, never past the size its record gives."""
from __future__ import annotations

import hashlib
from pathlib import Path

from hope_data.errors import HopeError
from hope_data.shards.index import ShardRef, _index_refs
from hope_data.shards.inputs import _loc, _manifest_cap, _read_json_opt, _why, read_errors
from hope_data.shards.layout import INDEX, PACK, WDS, ShardError
from hope_data.shards.resolve import _pack_indexes
from hope_data.shards.samples import _decode_sample, _open_shard
from hope_data.shards.store_checksums import checksum_defects
from hope_data.shards.tar_reader import _checked_samples, _ShardReader
from hope_data.store import MANIFEST, _is_url, part_dirs, read_manifest


def verify(path_or_url) -> list[str]:
    """Every checksum mismatch of a store, a packed wds folder, a shard folder or a URL of one.

    Reads each file once, sequentially (no HTTP range requests), never more bytes than its
    manifest or index says, and refuses special files and paths outside the store.
    """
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



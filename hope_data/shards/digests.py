"""The digests a packing is checked by: xxh3-128 per clip (on every read) and the store manifest's sha256
(which pack.json and every index.json name)."""
from __future__ import annotations

import hashlib
from pathlib import Path

import xxhash

from hope_data.errors import HopeError
from hope_data.shards.inputs import _loc, _manifest_cap, _read_json_opt
from hope_data.store import MANIFEST, _is_url, part_dirs

SAMPLE_DIGEST = "xxh3_128"    # per clip, checked on every read (see _sample_hasher)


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

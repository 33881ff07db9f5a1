"""Resolving shards: the stores, shard folders, index.json files or URLs a reader is given, turned into the
shards they hold (through pack.json, whose record of each index must match it)."""
from __future__ import annotations

import hashlib
from pathlib import Path

from hope_data.errors import HopeError
from hope_data.schema import check_major
from hope_data.shards.index import ShardRef, _index_refs
from hope_data.shards.inputs import _loc, _read_json_opt
from hope_data.shards.layout import INDEX, PACK, SPLIT_RE, WDS
from hope_data.store import _is_url, part_dirs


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



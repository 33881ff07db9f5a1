"""Packing: a published store cut into clips, written as the tar shards of each split, their index.json
files, pack.json (written last: the packing is complete when it exists) and the rewritten card."""
from __future__ import annotations

import hashlib
import io
import json
import re
import warnings
from datetime import datetime
from pathlib import Path

import numpy as np

from hope_data.errors import HopeError
from hope_data.features import SCALE, TOKENS, quantize, scale_path, tokens_path
from hope_data.lock import exclusive_lock
from hope_data.schema import FRAME_FIELDS, SCHEMA_VERSION
from hope_data.shards.digests import SAMPLE_DIGEST
from hope_data.shards.inputs import _loc, _manifest_cap, _read_json_opt
from hope_data.shards.layout import (
    INDEX,
    PACK,
    PACK_WINDOW,
    PACK_WINDOW_BYTES,
    SPLIT_RE,
    STORE_ATTRS_IN_META,
    WDS,
    feature_member,
)
from hope_data.shards.pack_card import _card_bytes, _MetaType, _replace_card
from hope_data.shards.packed_fields import _feature_sets, _index_fields
from hope_data.shards.tar_writer import _SplitShards
from hope_data.store import MANIFEST, _atomic_write_json, open_store, part_dirs


def _npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(arr), allow_pickle=False)
    return buf.getvalue()


def _clip_starts(length: int, clip_len: int, stride: int) -> range:
    return range(0, length - clip_len + 1, stride) if length >= clip_len else range(0)


def _safe_name(text: str) -> str:
    return re.sub(r"[^a-z0-9_]+", "_", str(text).lower()).strip("_") or "store"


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


class _PackRun:
    """The splits' shard writers of one packing and what its index files count: tracks per split, the
    tracks too short for a clip, the merged type of the clips' json (for the card), the progress bar."""

    def __init__(self, store_path, wds: Path, source: str, max_samples: int, max_bytes: float, mtime: int, bar):
        self.store_path, self.wds, self.source, self.bar = store_path, wds, source, bar
        self.max_samples, self.max_bytes, self.mtime = max_samples, max_bytes, mtime
        self.sinks: dict[str, _SplitShards] = {}
        self.short: dict[str, list[str]] = {}
        self.track_count: dict[str, int] = {}
        self.meta_type = _MetaType()

    def start_track(self, info) -> None:
        """Count a track in its split, the split's folder and writer made at its first track."""
        if not SPLIT_RE.match(info.split):
            raise HopeError(f"{self.store_path}: track {info.track_id}: field 'split' is {info.split!r}; "
                            "shards need a split name of letters, digits, '_' or '-'")
        self.track_count[info.split] = self.track_count.get(info.split, 0) + 1
        if info.split not in self.sinks:
            (self.wds / info.split).mkdir(exist_ok=True)
            self.sinks[info.split] = _SplitShards(self.wds / info.split, f"{self.source}-{_safe_name(info.split)}",
                                                  self.max_samples, self.max_bytes, self.mtime)

    def add(self, split: str, key: str, members: dict[str, bytes], meta: dict) -> None:
        self.sinks[split].add(key, members)
        self.meta_type.add(meta)
        self.bar.update(1)

    def abort(self) -> None:
        for sink in self.sinks.values():
            sink.abort()


def _pack_one(store_path: Path, clip_len, stride, max_samples, max_bytes, show, features, feature_precision):
    from hope_data.progress import progress

    store = open_store(store_path)
    attrs = store.attrs
    sets = _feature_sets(store, store_path, features, feature_precision, clip_len)
    wds = _clear_packing(store_path / WDS)
    total = sum(len(_clip_starts(t.length, clip_len, stride)) for t in store.tracks)
    bar = progress(total=total, desc=f"pack {store_path.name}", unit="clip",
                   disable=None if show is None else not show)
    run = _PackRun(store.path, wds, _safe_name(attrs.get("source", "store")), max_samples, max_bytes,
                   _member_mtime(attrs), bar)
    try:
        _pack_tracks(store, run, sets, clip_len, stride)
    except BaseException:
        run.abort()
        bar.close()
        raise
    bar.close()
    manifest_raw = _read_json_opt(_loc(store_path, MANIFEST), _manifest_cap())[1]
    fields, feats = _index_fields(clip_len, sets)
    pack_record = {"format": "hope-wds", "schema_version": SCHEMA_VERSION, "source": attrs.get("source"),
                   "clip_len": clip_len, "stride": stride, "max_samples": max_samples, "max_bytes": max_bytes,
                   "store_manifest_sha256": hashlib.sha256(manifest_raw).hexdigest(), "features": feats,
                   "splits": {}}
    result = _write_indexes(run, pack_record, fields)
    card = _card_bytes(store.manifest, pack_record, run.meta_type.value())
    pack_record["card"] = {"bytes": len(card), "sha256": hashlib.sha256(card).hexdigest()}
    _atomic_write_json(wds / PACK, pack_record)
    _replace_card(store_path, card)
    if sum(idx["samples"] for idx in result.values()) == 0:
        longest = max((t.length for t in store.tracks), default=0)
        warnings.warn(f"{store_path}: pack wrote 0 clips: all {len(store.tracks)} tracks are shorter than "
                      f"--clip-len {clip_len} (the longest has {longest} frame(s)); a store of single frames "
                      "(such as MOW) is read with hope_data.open_store, or pack it with --clip-len 1",
                      UserWarning, stacklevel=3)
    return result


def _clear_packing(wds: Path) -> Path:
    """The wds folder, made if need be; from here on an interrupted packing never looks complete."""
    wds.mkdir(exist_ok=True)
    (wds / PACK).unlink(missing_ok=True)
    for old in wds.glob(f"*/{INDEX}"):
        old.unlink()
    return wds


def _member_mtime(attrs: dict) -> int:
    """Every member's tar mtime: the store's creation time (0 when it has none), so a packing is reproducible."""
    try:
        return int(datetime.fromisoformat(attrs["created"]).timestamp())
    except (KeyError, ValueError, TypeError):
        return 0


def _write_indexes(run: _PackRun, pack_record: dict, fields: dict) -> dict[str, dict]:
    """Close every split's shards and write its index.json (recorded in `pack_record`); remove the shards
    and split folders an earlier packing left. Returns {split: index dict}."""
    wds, result = run.wds, {}
    clip_len, stride = pack_record["clip_len"], pack_record["stride"]
    for split in sorted(run.sinks):
        shards = run.sinks[split].close()
        keep = {s["name"] for s in shards}
        for stale in (wds / split).iterdir():
            if stale.name != INDEX and stale.name not in keep:
                stale.unlink()
        index = {"format": "hope-wds", "schema_version": SCHEMA_VERSION, "source": pack_record["source"],
                 "split": split, "clip_len": clip_len, "stride": stride,
                 "store_manifest_sha256": pack_record["store_manifest_sha256"],
                 "samples": sum(s["samples"] for s in shards), "bytes": sum(s["bytes"] for s in shards),
                 "tracks": run.track_count[split], "tracks_too_short": run.short.get(split, []),
                 "note": f"clips never cross tracks; a track shorter than {clip_len} frames gives no clip",
                 "sample_digest": SAMPLE_DIGEST, "fields": fields, "features": pack_record["features"],
                 "shards": shards}
        _atomic_write_json(wds / split / INDEX, index)
        pack_record["splits"][split] = {"index": f"{split}/{INDEX}", "sha256": _sha256_path(wds / split / INDEX),
                                        "samples": index["samples"], "shards": len(shards), "bytes": index["bytes"]}
        result[split] = index
    for stale in wds.iterdir():
        if stale.is_dir() and stale.name not in run.sinks:
            for f in stale.iterdir():
                f.unlink()
            stale.rmdir()
    return result


def _pack_tracks(store, run: _PackRun, sets, clip_len: int, stride: int) -> None:
    frame_bytes = sum(s.patches * s.channels * (2 if s.precision == "float16" else 1) for s in sets)
    window = max(clip_len, min(PACK_WINDOW, PACK_WINDOW_BYTES // max(frame_bytes, 1)))
    for info in store.tracks:
        run.start_track(info)
        starts = _clip_starts(info.length, clip_len, stride)
        if not starts:
            run.short.setdefault(info.split, []).append(info.track_id)
            continue
        block, block_start, block_stop = None, 0, 0
        for s in starts:
            if block is None or s + clip_len > block_stop:
                block_start, block_stop = s, min(info.length, s + window)
                block = store.clip(info.index, block_start, block_stop - block_start, images=True)
                block.update(_feature_block(store, sets, info.start + block_start, info.start + block_stop))
            a = s - block_start
            members, meta = _clip_members(block, a, clip_len, info, s, store.attrs, sets)
            run.add(info.split, f"t{info.index:06d}_s{s:06d}", members, meta)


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

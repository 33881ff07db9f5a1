"""What every clip of a packing holds: the schema's fields and the cached feature sets chosen for it, checked
against the store, and how index.json and pack.json describe them."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hope_data.errors import HopeError
from hope_data.features import FEATURES_GROUP, SCALE, TOKENS, precision_of, scale_path, tokens_path
from hope_data.schema import FRAME_FIELDS
from hope_data.shards.layout import BACKBONE_RE, MAX_MEMBER_BYTES, NPY_HEADER_ALLOWANCE, feature_member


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
    return [_feature_set(store, store_path, bid, precision, clip_len) for bid in ids]


def _feature_set(store, store_path, bid: str, precision: str | None, clip_len: int) -> _FeatureSet:
    """One backbone's cached tokens, checked: their shape, their int8 scale, what packing them costs."""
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
    return _FeatureSet(bid, packed, stored, int(p), int(c))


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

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

One job per module, each importing its siblings directly (never this package, which re-exports their
names, private ones too where tests and tools use them): `layout` (names and limits), `inputs` (bounded
reads of files and URLs), `digests`, packing (`packed_fields`, `tar_writer`, `packing`, and `pack_card`, the
card hook), reading (`index`, `resolve`, `tar_reader`, `samples`, `streaming`) and checking (`verify`,
`store_checksums`).
"""
from __future__ import annotations

from hope_data.shards.digests import SAMPLE_DIGEST, _digest_member, _sample_hasher, manifest_sha256
from hope_data.shards.index import MemberSpec, ShardRef, _index_refs
from hope_data.shards.inputs import HTTP_TIMEOUT_S, http_timeout, open_input, open_regular, parse_json, read_errors
from hope_data.shards.layout import (
    BACKBONE_RE,
    CARD,
    HEX32_RE,
    HEX64_RE,
    INDEX,
    JPG_EXT,
    KEY_RE,
    MAX_IMAGE_BYTES,
    MAX_INDEX_BYTES,
    MAX_JSON_BYTES,
    MAX_MEMBER_BYTES,
    NPY_EXT,
    NPY_HEADER_ALLOWANCE,
    PACK,
    PACK_WINDOW,
    PACK_WINDOW_BYTES,
    READ_BLOCK,
    SHARD_NAME_RE,
    SPLIT_RE,
    STORE_ATTRS_IN_META,
    TAR_BLOCK,
    TAR_RECORD,
    WDS,
    ShardError,
    feature_member,
)
from hope_data.shards.pack_card import card_vouched_by_pack
from hope_data.shards.packing import pack_store
from hope_data.shards.resolve import resolve_shards
from hope_data.shards.samples import iter_shard
from hope_data.shards.store_checksums import checksum_defects, file_digest, safe_relative
from hope_data.shards.verify import verify

__all__ = [
    "BACKBONE_RE",
    "CARD",
    "HEX32_RE",
    "HEX64_RE",
    "HTTP_TIMEOUT_S",
    "INDEX",
    "JPG_EXT",
    "KEY_RE",
    "MAX_IMAGE_BYTES",
    "MAX_INDEX_BYTES",
    "MAX_JSON_BYTES",
    "MAX_MEMBER_BYTES",
    "NPY_EXT",
    "NPY_HEADER_ALLOWANCE",
    "PACK",
    "PACK_WINDOW",
    "PACK_WINDOW_BYTES",
    "READ_BLOCK",
    "SAMPLE_DIGEST",
    "SHARD_NAME_RE",
    "SPLIT_RE",
    "STORE_ATTRS_IN_META",
    "TAR_BLOCK",
    "TAR_RECORD",
    "WDS",
    "ClipStream",
    "MemberSpec",
    "ShardError",
    "ShardRef",
    "_digest_member",
    "_index_refs",
    "_sample_hasher",
    "card_vouched_by_pack",
    "checksum_defects",
    "feature_member",
    "file_digest",
    "http_timeout",
    "iter_shard",
    "manifest_sha256",
    "open_input",
    "open_regular",
    "pack_store",
    "parse_json",
    "read_errors",
    "resolve_shards",
    "safe_relative",
    "verify",
]


def __getattr__(name: str):
    # ClipStream subclasses torch's IterableDataset; built on first use (hope_data.shards.streaming) so that
    # packing and verifying never pay for importing torch.
    if name == "ClipStream":
        from hope_data.shards.streaming import _clip_stream_class

        return _clip_stream_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

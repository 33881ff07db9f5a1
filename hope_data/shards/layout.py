"""What a packing is on disk: its file and member names, the limits a reader holds shards to, tar's sizes.

Layout (DESIGN section 3): ``OUT/wds/<split>/<source>-<split>-NNNNNN.tar``, an ``index.json`` per split
and ``OUT/wds/pack.json``; a sample's members are ``<field>.npy``, ``json``, ``frame_NN.jpg`` and
``patch_tokens.<backbone_id>.npy`` (``patch_scale.<backbone_id>.npy`` for int8).
"""
from __future__ import annotations

import re

WDS = "wds"
INDEX = "index.json"
PACK = "pack.json"
CARD = "README.md"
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


class ShardError(Exception):
    """A shard that is corrupt or unsafe (internal; surfaced as a warning or, when strict, HopeError)."""


def _tar_member_bytes(size: int) -> int:
    return TAR_BLOCK + -(-size // TAR_BLOCK) * TAR_BLOCK


def _tar_final_bytes(payload: int) -> int:
    return -(-(payload + 2 * TAR_BLOCK) // TAR_RECORD) * TAR_RECORD


def feature_member(backbone_id: str, name: str) -> str:
    """Member extension of a feature array: `patch_tokens.<backbone_id>.npy`."""
    return f"{name}.{backbone_id}.npy"

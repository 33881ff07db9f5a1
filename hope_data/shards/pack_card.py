"""The card hook: the dataset card (README.md) that `pack` rewrites to describe its shards, and how the
store's checksum check accepts that card although the manifest vouches for the publish-time one."""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

from hope_data.errors import HopeError
from hope_data.shards.inputs import _loc, _manifest_cap, _read_json_opt
from hope_data.shards.layout import CARD, PACK, WDS
from hope_data.store import MANIFEST


class _MetaType:
    """The merged JSON type of every packed clip's json (hope_data.card.json_type), for the card; None
    once two clips disagree in a way no one type describes."""

    def __init__(self):
        self.merged, self.consistent = None, True

    def add(self, meta: dict) -> None:
        from hope_data.card import json_type, merge_json_types

        if self.consistent:
            try:
                self.merged = merge_json_types(self.merged, json_type(meta))
            except ValueError:
                self.consistent = False

    def value(self):
        return self.merged if self.consistent else None


def _card_bytes(manifest: dict, pack_record: dict, meta_type) -> bytes:
    from hope_data.card import card_text

    return card_text(manifest, pack=pack_record, meta_type=meta_type).encode("utf-8")


def _replace_card(store_path: Path, card: bytes) -> None:
    """The card is replaced after pack.json: a crash in between leaves the publish-time card, which
    the manifest still vouches for; the new one is vouched for by pack.json (see checksum_defects)."""
    tmp = store_path / f".{CARD}.tmp"
    tmp.write_bytes(card)
    os.replace(tmp, store_path / CARD)


def card_vouched_by_pack(root) -> dict | None:
    """{bytes, sha256} of the card `pack` wrote, from wds/pack.json, if that names the current manifest.

    `pack` rewrites README.md after the manifest was published and records the new card there.
    """
    try:
        pack, manifest = _read_json_opt(_loc(root, WDS, PACK)), _read_json_opt(_loc(root, MANIFEST), _manifest_cap())
    except HopeError:
        return None
    if pack is None or manifest is None or not isinstance(pack[0], dict):
        return None
    if pack[0].get("store_manifest_sha256") != hashlib.sha256(manifest[1]).hexdigest():
        return None
    card = pack[0].get("card")
    return card if isinstance(card, dict) else None

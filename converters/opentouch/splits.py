"""OpenTouch's splits by clip: a `--split-file`, or the deterministic split in the paper's proportions
(NOT the authors' split, whose order depends on their own preprocessed frame table)."""
from __future__ import annotations

import json
import random
from pathlib import Path

from converters.opentouch.annotations import normal_key
from converters.opentouch.release import DEFAULT_SPLIT_SEED, DEFAULT_VAL_FRACTION, PAPER_TEST_FRACTION
from hope_data.errors import HopeError


def default_splits(keys: list[str], seed: int = DEFAULT_SPLIT_SEED, *, test_fraction: float = PAPER_TEST_FRACTION,
                   val_fraction: float = DEFAULT_VAL_FRACTION) -> dict[str, str]:
    """Deterministic split by clip: sorted keys shuffled with random.Random(seed); the first
    round(val_fraction n) are val, the next round(test_fraction n) test, the rest train. The defaults are
    the paper's test share (190 / 1,827) and a 5 % val part carved from its training part
    (`test_fraction=0.1, val_fraction=0.1` is the toolkit's earlier 80/10/10)."""
    order = sorted(keys)
    random.Random(seed).shuffle(order)
    n_val = round(val_fraction * len(order))
    n_test = round(test_fraction * len(order))
    return {k: ("val" if i < n_val else "test" if i < n_val + n_test else "train") for i, k in enumerate(order)}


def default_split_rule() -> str:
    return (f"deterministic by clip, seed {DEFAULT_SPLIT_SEED}: val {DEFAULT_VAL_FRACTION:.0%}, test "
            f"{PAPER_TEST_FRACTION:.4f} (the paper's 190 of 1,827 clips), train the rest (not the authors' order)")


def read_split_file(path: Path, keys: list[str]) -> dict[str, str]:
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise HopeError(f"{path}: cannot read the split file ({e})") from None
    if not isinstance(doc, dict) or not all(isinstance(v, list) for v in doc.values()):
        raise HopeError(f"{path}: expected an object mapping split name -> list of 'scene::clip' keys")
    lookup = {normal_key(k): k for k in keys}
    out = {}
    for split, entries in doc.items():
        for entry in entries:
            key = "::".join(map(str, entry)) if isinstance(entry, list) else str(entry).replace("/", "::")
            if normal_key(key) in lookup:
                out[lookup[normal_key(key)]] = str(split)
    return {k: out.get(k, "unassigned") for k in keys}

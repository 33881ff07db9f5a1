"""Property-style fuzzing of the shard reader: seeded random byte flips and truncations of valid
shard, index.json and pack.json files. Every outcome must be a clean HopeError or clips identical to
what was packed (a prefix of them before the error), never another exception and never a changed
clip; with the per-clip checks off, still never anything but a HopeError or clips."""
from __future__ import annotations

import hashlib
import json
import random

import numpy as np
import pytest

from hope_data.errors import HopeError
from hope_data.shards import ClipStream, pack_store
from tests.hope_data.test_shards import _add_features
from tests.hope_data.test_store import write_store

ROUNDS = 120


@pytest.fixture(scope="module")
def valid(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz")
    write_store(root / "s", [9, 7])
    _add_features(root / "s", "fz", np.random.default_rng(1).normal(size=(16, 2, 3)).astype(np.float16))
    index = pack_store(root / "s", clip_len=3, stride=3, max_samples=2, features="fz", progress=False)["train"]
    folder = root / "s" / "wds" / "train"
    files = {p.name: p.read_bytes() for p in folder.iterdir()} | {"pack.json": (root / "s" / "wds" / "pack.json")
                                                                   .read_bytes()}
    reference = [_key(c) for c in ClipStream([folder])]
    assert len(reference) == index["samples"] == 5 and len(index["shards"]) == 3
    return root / "s", folder, files, dict(reference)


def _key(clip):
    return (clip["meta"]["track_index"], clip["meta"]["start"]), clip


def _same(a: dict, b: dict) -> bool:
    if a.keys() != b.keys() or a["images"] != b["images"] or a["meta"] != b["meta"]:
        return False
    return all(a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k], equal_nan=True)
               for k in a if isinstance(a[k], np.ndarray))


def _outcome(source, check=True):
    """(clips, HopeError or None); any other exception propagates and fails the test."""
    got = []
    try:
        for clip in ClipStream([source], strict=True, check_clips=check):
            got.append(clip)
    except HopeError as e:
        assert "\n" not in str(e)
        return got, e
    return got, None


def _mutate(data: bytes, rng: random.Random) -> bytes:
    if rng.random() < 0.3:
        return data[:rng.randrange(len(data))]  # truncated
    out = bytearray(data)
    for _ in range(rng.randint(1, 3)):
        out[rng.randrange(len(out))] ^= rng.randint(1, 255)
    return bytes(out)


def _restore(store, folder, files):
    for name, data in files.items():
        (store / "wds" / name if name == "pack.json" else folder / name).write_bytes(data)


def _reindex(folder, name, data):
    """Make index.json agree with a changed shard's size and sha256 (as a stream that cannot stat would)."""
    idx = json.loads((folder / "index.json").read_text())
    for s in idx["shards"]:
        if s["name"] == name:
            s["bytes"], s["sha256"] = len(data), hashlib.sha256(data).hexdigest()
    (folder / "index.json").write_text(json.dumps(idx))


@pytest.mark.attack("random byte flips and truncations of shards, index.json and pack.json (seeded, 120 rounds)",
                    "every outcome is a one-line HopeError or clips identical to the packed ones")
def test_damaged_files_give_a_clean_error_or_identical_clips(valid):
    store, folder, files, reference = valid
    rng = random.Random(20240601)
    outcomes = {"identical": 0, "error": 0}
    for _ in range(ROUNDS):
        _restore(store, folder, files)
        target = rng.choice(sorted(files))
        data = _mutate(files[target], rng)
        (store / "wds" / target if target == "pack.json" else folder / target).write_bytes(data)
        source = store
        if target.endswith(".tar") and rng.random() < 0.6:
            _reindex(folder, target, data)
            source = folder  # read through index.json alone, so the reader parses the damaged bytes
        got, error = _outcome(source)
        for key, clip in map(_key, got):
            assert key in reference and _same(clip, reference[key]), (target, key)
        if error is None:
            assert sorted(k for k, _ in map(_key, got)) == sorted(reference), target
        outcomes["error" if error else "identical"] += 1
    assert outcomes["error"] > ROUNDS // 2 and outcomes["identical"] > 0, outcomes  # both kinds were exercised


@pytest.mark.attack("random byte flips and truncations of a shard read with the per-clip checks off",
                    "the parser still ends in a one-line HopeError or clips, never another exception")
def test_the_parser_alone_never_crashes(valid):
    store, folder, files, reference = valid
    rng = random.Random(7)
    shards = sorted(n for n in files if n.endswith(".tar"))
    for _ in range(ROUNDS):
        _restore(store, folder, files)
        target = rng.choice(shards)
        data = _mutate(files[target], rng)
        (folder / target).write_bytes(data)
        _reindex(folder, target, data)
        got, _ = _outcome(folder, check=False)
        assert len(got) <= len(reference)
    _restore(store, folder, files)

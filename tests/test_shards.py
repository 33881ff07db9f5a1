"""Packing a store into webdataset shards and streaming clips back (values checked against the store)."""
from __future__ import annotations

import hashlib
import io
import json
import math
import re
import tarfile

import numpy as np
import pytest
import torch
from PIL import Image

from hope_data.errors import HopeError
from hope_data import shards
from hope_data.shards import ClipStream, pack_store
from test_store import assert_clip_equals, expected_clips, write_store

LENGTHS = [30, 4, 26, 19]


@pytest.fixture(scope="module")
def packed(tmp_path_factory):
    root = tmp_path_factory.mktemp("packed")
    tracks = write_store(root / "s", LENGTHS, ["train", "train", "val", "train"])
    index = pack_store(root / "s", clip_len=5, stride=3, max_samples=4)
    return root / "s", tracks, index


def _clips(stream):
    return {(c["meta"]["track_index"], c["meta"]["start"]): c for c in stream}


def test_shards_are_cut_by_count_named_and_listed(packed):
    store, tracks, index = packed
    want = expected_clips(LENGTHS, 5, 3)
    n_train = sum(1 for t, _ in want if t != 2)
    assert index["train"]["samples"] == n_train and index["val"]["samples"] == len(want) - n_train
    assert len(index["train"]["shards"]) == math.ceil(n_train / 4)
    assert index["train"]["tracks_too_short"] == ["trk1"] and index["val"]["tracks_too_short"] == []
    for split, idx in index.items():
        on_disk = json.loads((store / "wds" / split / "index.json").read_text())
        assert on_disk == json.loads(json.dumps(idx))
        assert on_disk["clip_len"] == 5 and on_disk["stride"] == 3 and on_disk["schema_version"] == "1.0.0"
        assert on_disk["store_manifest_sha256"] == hashlib.sha256((store / "manifest.json").read_bytes()).hexdigest()
        for k, s in enumerate(idx["shards"]):
            path = store / "wds" / split / s["name"]
            assert s["name"] == f"synthetic-{split}-{k:06d}.tar"
            data = path.read_bytes()
            assert s["bytes"] == len(data) and s["sha256"] == hashlib.sha256(data).hexdigest()
            assert 1 <= s["samples"] <= 4
            with tarfile.open(path) as tf:  # read independently with the standard library
                names = tf.getnames()
                assert all(m.isreg() for m in tf.getmembers())
                keys = {n.split(".", 1)[0] for n in names}
                assert len(keys) == s["samples"]
                assert all(re.fullmatch(r"[a-z0-9_]+", k) for k in keys)
                assert all(re.fullmatch(r"[a-z0-9_]+\.([A-Za-z0-9_]+\.npy|json|frame_\d\d\.jpg)", n) for n in names)
                key = sorted(keys)[0]
                t, st = int(key[1:7]), int(key[9:])
                p = np.load(io.BytesIO(tf.extractfile(f"{key}.pressure.npy").read()), allow_pickle=False)
                np.testing.assert_array_equal(p, tracks[t].frames["pressure"][st:st + 5])
                jpgs = sorted(n for n in names if n.startswith(key) and n.endswith(".jpg"))
                present = [k for k in range(5) if tracks[t].images[st + k]]
                assert jpgs == [f"{key}.frame_{k:02d}.jpg" for k in present]
                assert tf.extractfile(jpgs[0]).read() == tracks[t].images[st + present[0]]
    assert sorted(p.name for p in (store / "wds").iterdir()) == ["pack.json", "train", "val"]


def test_shards_are_cut_by_size_and_repacking_replaces_old_shards(tmp_path):
    write_store(tmp_path / "s", [40])
    one = pack_store(tmp_path / "s", clip_len=4, stride=2, max_samples=1000)["train"]
    assert len(one["shards"]) == 1
    limit = one["bytes"] / 3.5
    small = pack_store(tmp_path / "s", clip_len=4, stride=2, max_samples=1000, max_bytes=limit)["train"]
    assert len(small["shards"]) >= 4 and small["samples"] == one["samples"]
    assert all(0 < s["bytes"] <= limit and s["samples"] > 0 for s in small["shards"])
    files = sorted(p.name for p in (tmp_path / "s" / "wds" / "train").iterdir())
    assert files == sorted([s["name"] for s in small["shards"]] + ["index.json"])
    again = pack_store(tmp_path / "s", clip_len=4, stride=2, max_samples=1000)["train"]
    assert again["shards"] == one["shards"]  # deterministic bytes
    assert len(list((tmp_path / "s" / "wds" / "train").glob("*.tar"))) == 1


def test_stream_values_equal_store_clips(packed):
    store, tracks, _ = packed
    got = _clips(ClipStream([store]))
    assert sorted(got) == expected_clips(LENGTHS, 5, 3)
    for (t, s), clip in got.items():
        assert_clip_equals(clip, tracks[t], s, 5)
        assert clip["meta"]["track_id"] == tracks[t].track_id and clip["meta"]["side"] == tracks[t].side
    assert len(ClipStream([store / "wds" / "val"])) == sum(1 for t, _ in got if t == 2)
    with pytest.raises(HopeError, match="no split 'test' packed"):
        ClipStream([store], split="test")


def test_split_by_worker_and_node_without_loss_or_duplicates(packed, monkeypatch):
    store, _, _ = packed
    everything = sorted(_clips(ClipStream([store], split="train")))
    loader = torch.utils.data.DataLoader(ClipStream([store], split="train"), batch_size=None, num_workers=2)
    seen = [(c["meta"]["track_index"], c["meta"]["start"]) for c in loader]
    assert sorted(seen) == everything
    for world in (2, 5):  # 3 shards: 2 nodes split shards, 5 nodes split clips
        per_node = []
        for rank in range(world):
            monkeypatch.setattr(shards, "_node", lambda r=rank: (r, world))
            per_node.append(list(_clips(ClipStream([store], split="train"))))
        assert sorted(sum(per_node, [])) == everything
        assert all(per_node)


def test_shuffle_is_seeded_and_keeps_every_clip(packed):
    store, _, _ = packed
    plain = [k for k in _clips(ClipStream([store]))]
    a = [(c["meta"]["track_index"], c["meta"]["start"]) for c in ClipStream([store], shuffle_buffer=5, seed=3)]
    b = [(c["meta"]["track_index"], c["meta"]["start"]) for c in ClipStream([store], shuffle_buffer=5, seed=3)]
    assert a == b and sorted(a) == sorted(plain) and a != plain


def test_decoded_images_and_torch_output(packed):
    store, tracks, _ = packed
    clip = next(iter(ClipStream([store], split="val", decode_images=True, as_torch=True)))
    t, s = clip["meta"]["track_index"], clip["meta"]["start"]
    assert clip["images"].shape == (5, 16, 16, 3) and clip["images"].dtype == torch.uint8
    for k in range(5):
        jpg = tracks[t].images[s + k]
        want = np.asarray(Image.open(io.BytesIO(jpg)).convert("RGB")) if jpg else np.zeros((16, 16, 3), np.uint8)
        assert np.abs(clip["images"][k].numpy().astype(int) - want).max() <= 2
    assert clip["pressure"].dtype == torch.float32 and clip["contact"].dtype == torch.bool
    torch.testing.assert_close(clip["pressure"], torch.from_numpy(tracks[t].frames["pressure"][s:s + 5]))
    small = next(iter(ClipStream([store], split="val", decode_images=True, image_size=(8, 12))))
    assert small["images"].shape == (5, 8, 12, 3)


def _reindex(split_dir, name):
    """Rewrite index.json so that the changed shard's bytes and sha256 match again."""
    idx = json.loads((split_dir / "index.json").read_text())
    data = (split_dir / name).read_bytes()
    for s in idx["shards"]:
        if s["name"] == name:
            s["bytes"], s["sha256"] = len(data), hashlib.sha256(data).hexdigest()
    (split_dir / "index.json").write_text(json.dumps(idx))


@pytest.mark.parametrize("damage", ["truncate_mid", "truncate_boundary", "bad_npy"])
def test_corrupted_shard_is_skipped_and_reported(tmp_path, damage):
    write_store(tmp_path / "s", [30])
    index = pack_store(tmp_path / "s", clip_len=4, stride=2, max_samples=5)["train"]
    split_dir = tmp_path / "s" / "wds" / "train"
    victim = index["shards"][1]
    path = split_dir / victim["name"]
    data = path.read_bytes()
    if damage == "truncate_mid":
        path.write_bytes(data[:len(data) // 2 + 100])
        _reindex(split_dir, victim["name"])
    elif damage == "truncate_boundary":  # cut after the first member: a tar reader alone would not notice
        with tarfile.open(path) as tf:
            first = tf.getmembers()[1]
        path.write_bytes(data[:first.offset])
        _reindex(split_dir, victim["name"])
    else:
        at = data.index(b"\x93NUMPY")
        path.write_bytes(data[:at] + b"\x93NUMPX" + data[at + 6:])
        _reindex(split_dir, victim["name"])
    stream = ClipStream([tmp_path / "s"])
    with pytest.warns(RuntimeWarning, match=re.escape(victim["name"])):
        got = list(stream)
    assert stream.skipped_shards == 1
    good = index["samples"] - victim["samples"]
    assert good <= len(got) < index["samples"]
    with pytest.raises(HopeError, match=re.escape(victim["name"])):
        list(ClipStream([tmp_path / "s"], strict=True))
    if damage == "truncate_mid":  # without the index rewrite the size mismatch is caught before reading
        (tmp_path / "s" / "wds" / "train" / "index.json").write_text(json.dumps(index))
        with pytest.warns(RuntimeWarning, match="not read"):
            assert len(list(ClipStream([tmp_path / "s"]))) == good


def test_folder_of_part_stores_packs_streams_and_verifies(tmp_path):
    from hope_data.shards import verify

    a = write_store(tmp_path / "all" / "part-1-of-2", [9], seed=1)
    b = write_store(tmp_path / "all" / "part-2-of-2", [7, 12], seed=2)
    merged = pack_store(tmp_path / "all", clip_len=4, stride=4)
    assert merged["train"]["samples"] == 2 + 1 + 3
    assert merged["train"]["shards"][0]["name"] == "part-1-of-2/wds/train/synthetic-train-000000.tar"
    got = [(c["meta"]["track_id"], c["meta"]["start"], c) for c in ClipStream([tmp_path / "all"])]
    assert [(t, s) for t, s, _ in got] == [("trk0", 0), ("trk0", 4), ("trk0", 0), ("trk1", 0), ("trk1", 4),
                                           ("trk1", 8)]
    assert_clip_equals(got[0][2], a[0], 0, 4)
    assert_clip_equals(got[5][2], b[1], 8, 4)
    assert verify(tmp_path / "all") == []


def test_shards_read_with_webdataset_itself(packed):
    import webdataset as wds

    store, tracks, index = packed
    urls = [str(store / "wds" / "val" / s["name"]) for s in index["val"]["shards"]]
    samples = list(wds.WebDataset(urls, shardshuffle=False, empty_check=False))  # no decoder: raw bytes
    assert len(samples) == index["val"]["samples"]
    first = samples[0]
    t, s = int(first["__key__"][1:7]), int(first["__key__"][9:])
    assert json.loads(first["json"])["start"] == s
    np.testing.assert_array_equal(np.load(io.BytesIO(first["contact.npy"]), allow_pickle=False),
                                  tracks[t].frames["contact"][s:s + 5])


def test_interrupted_packing_never_looks_complete(tmp_path, monkeypatch):
    write_store(tmp_path / "s", [30])
    pack_store(tmp_path / "s", clip_len=4, stride=2, max_samples=3)
    calls, real = [0], shards._clip_members

    def crash(*args):
        calls[0] += 1
        if calls[0] == 8:
            raise KeyboardInterrupt
        return real(*args)

    monkeypatch.setattr(shards, "_clip_members", crash)
    with pytest.raises(KeyboardInterrupt):
        pack_store(tmp_path / "s", clip_len=4, stride=2, max_samples=3)
    wds_dir = tmp_path / "s" / "wds"
    assert not (wds_dir / "pack.json").exists() and not (wds_dir / "train" / "index.json").exists()
    assert not list(wds_dir.rglob("*.tmp"))
    with pytest.raises(HopeError, match="run `hope-convert pack` first"):
        ClipStream([tmp_path / "s"])
    monkeypatch.setattr(shards, "_clip_members", real)
    assert pack_store(tmp_path / "s", clip_len=4, stride=2, max_samples=3)["train"]["samples"] == 14

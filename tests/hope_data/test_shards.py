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
from hope_data.schema import SCHEMA_VERSION
from hope_data.shards import ClipStream, pack_store
from hope_data.shards import packing as shard_packing
from hope_data.shards import streaming as shard_streaming
from tests.hope_data.test_store import assert_clip_equals, expected_clips, write_store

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
        assert on_disk["clip_len"] == 5 and on_disk["stride"] == 3 and on_disk["schema_version"] == SCHEMA_VERSION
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
            monkeypatch.setattr(shard_streaming, "_node", lambda r=rank: (r, world))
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


def _reindex(split_dir, name=None):
    """Rewrite index.json (and pack.json's record of it) so that the changed shard's bytes and sha256
    match again: a damaged shard that a whole-file checksum made on the damaged copy would not catch."""
    idx = json.loads((split_dir / "index.json").read_text())
    for s in idx["shards"]:
        if s["name"] == name:
            data = (split_dir / name).read_bytes()
            s["bytes"], s["sha256"] = len(data), hashlib.sha256(data).hexdigest()
    (split_dir / "index.json").write_text(json.dumps(idx))
    pack_path = split_dir.parent / "pack.json"
    pack = json.loads(pack_path.read_text())
    pack["splits"][split_dir.name]["sha256"] = hashlib.sha256((split_dir / "index.json").read_bytes()).hexdigest()
    pack_path.write_text(json.dumps(pack))


def _member_offsets(path):
    """{member name: offset of its data} read with the standard library."""
    with tarfile.open(path) as tf:
        return {m.name: m.offset_data for m in tf.getmembers()}


@pytest.mark.parametrize("damage", ["truncate_mid", "truncate_boundary", "bad_npy"])
def test_corrupted_shard_is_skipped_and_reported(tmp_path, damage):
    tracks = write_store(tmp_path / "s", [30])
    index = pack_store(tmp_path / "s", clip_len=4, stride=2, max_samples=5)["train"]
    split_dir = tmp_path / "s" / "wds" / "train"
    victim = index["shards"][1]
    path = split_dir / victim["name"]
    data = path.read_bytes()
    if damage == "truncate_mid":
        path.write_bytes(data[:len(data) // 2 + 100])
    elif damage == "truncate_boundary":  # cut after the first member: a tar reader alone would not notice
        with tarfile.open(path) as tf:
            first = tf.getmembers()[1]
        path.write_bytes(data[:first.offset])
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
    for clip in got:  # whatever was yielded is exactly what was packed
        assert_clip_equals(clip, tracks[0], clip["meta"]["start"], 4)
    with pytest.raises(HopeError, match=re.escape(victim["name"])):
        list(ClipStream([tmp_path / "s"], strict=True))
    if damage == "truncate_mid":  # without the index rewrite the size mismatch is caught before reading
        (tmp_path / "s" / "wds" / "train" / "index.json").write_text(json.dumps(index))
        _reindex(split_dir)  # pack.json's record of the restored index
        with pytest.warns(RuntimeWarning, match="not read"):
            assert len(list(ClipStream([tmp_path / "s"]))) == good


@pytest.mark.attack("one flipped byte inside a clip of a shard (index.json intact)",
                    "no clip of the damaged sample or after it is yielded; a warning (strict: error) names the shard")
@pytest.mark.parametrize("victim_clip", [0, 2])
def test_a_flipped_byte_yields_no_damaged_clip(tmp_path, victim_clip):
    tracks = write_store(tmp_path / "s", [30])
    index = pack_store(tmp_path / "s", clip_len=4, stride=2, max_samples=5)["train"]
    shard = index["shards"][1]
    path = tmp_path / "s" / "wds" / "train" / shard["name"]
    key = f"t000000_s{2 * (5 + victim_clip):06d}"  # clip victim_clip of the second shard
    at = _member_offsets(path)[f"{key}.pressure.npy"] + 200  # inside the array data, past the header
    data = bytearray(path.read_bytes())
    data[at] ^= 0x10
    path.write_bytes(bytes(data))
    stream = ClipStream([tmp_path / "s"])
    with pytest.warns(RuntimeWarning, match=rf"{re.escape(shard['name'])}.*sample {key} .*digest that differs"):
        got = [(c["meta"]["start"], c) for c in stream]
    starts = [s for s, _ in got]
    first_shard = list(range(0, 10, 2))
    assert starts == first_shard + [2 * (5 + k) for k in range(victim_clip)] + list(range(20, 27, 2))
    for start, clip in got:
        assert_clip_equals(clip, tracks[0], start, 4)
    with pytest.raises(HopeError, match=rf"{re.escape(shard['name'])}: shard skipped: sample {key}"):
        list(ClipStream([tmp_path / "s"], strict=True))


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
    calls, real = [0], shard_packing._clip_members

    def crash(*args):
        calls[0] += 1
        if calls[0] == 8:
            raise KeyboardInterrupt
        return real(*args)

    monkeypatch.setattr(shard_packing, "_clip_members", crash)
    with pytest.raises(KeyboardInterrupt):
        pack_store(tmp_path / "s", clip_len=4, stride=2, max_samples=3)
    wds_dir = tmp_path / "s" / "wds"
    assert not (wds_dir / "pack.json").exists() and not (wds_dir / "train" / "index.json").exists()
    assert not list(wds_dir.rglob("*.tmp"))
    with pytest.raises(HopeError, match="run `hope-convert pack` first"):
        ClipStream([tmp_path / "s"])
    monkeypatch.setattr(shard_packing, "_clip_members", real)
    assert pack_store(tmp_path / "s", clip_len=4, stride=2, max_samples=3)["train"]["samples"] == 14


def _add_features(store_path, backbone_id, tokens, scale=None):
    """Cache patch tokens in a published store as `hope-features extract` would (via republish)."""
    from hope_data.features import scale_path, tokens_path
    from hope_data.store import republish

    def update(group, manifest):
        a = group.create_array(tokens_path(backbone_id), shape=tokens.shape, chunks=(16, *tokens.shape[1:]),
                               dtype=tokens.dtype, dimension_names=["frame", "patch", "channel"])
        a[:] = tokens
        if scale is not None:
            b = group.create_array(scale_path(backbone_id), shape=scale.shape, chunks=(16, scale.shape[1]),
                                   dtype=scale.dtype, dimension_names=["frame", "patch"])
            b[:] = scale
        return {"change": f"features {backbone_id}"}

    republish(store_path, update)


@pytest.fixture(scope="module")
def featured(tmp_path_factory):
    """A store with two cached feature sets: float16 `dino-test` and int8 `tiny-int8` (with scales)."""
    from hope_data.features import quantize

    root = tmp_path_factory.mktemp("featured")
    write_store(root / "s", [13, 9], ["train", "test"])
    rng = np.random.default_rng(5)
    f16 = rng.normal(size=(22, 6, 8)).astype(np.float16)
    q = quantize(rng.normal(size=(22, 3, 5)), "int8")
    _add_features(root / "s", "dino-test", f16)
    _add_features(root / "s", "tiny-int8", q["patch_tokens"], q["patch_scale"])
    return root / "s", f16, q


def _frames_of(store, clip):
    start = store.tracks[clip["meta"]["track_index"]].start + clip["meta"]["start"]
    return start, start + clip["meta"]["length"]


def test_cached_features_travel_in_the_clips_as_the_store_holds_them(featured):
    from hope_data.features import dequantize, quantize, scale_path, tokens_path
    from hope_data.shards import verify
    from hope_data.store import open_store

    path, f16, q = featured
    index = pack_store(path, clip_len=4, stride=3, features=["dino-test"])
    assert index["train"]["features"] == {"dino-test": {
        "precision": "float16", "patch_tokens": {"dtype": "<f2", "shape": [4, 6, 8],
                                                 "member": "patch_tokens.dino-test.npy"}}}
    store = open_store(path)
    stream = ClipStream([path])
    assert stream.feature == "dino-test" and stream.feature_precision == "float16"
    clips = list(stream)
    assert len(clips) == index["train"]["samples"] + index["test"]["samples"] == 4 + 2
    for clip in clips:
        a, b = _frames_of(store, clip)
        assert clip["patch_tokens"].dtype == np.float16 and "patch_scale" not in clip
        np.testing.assert_array_equal(clip["patch_tokens"], store.read(tokens_path("dino-test"), a, b))
        np.testing.assert_array_equal(clip["patch_tokens"], f16[a:b])
        assert clip["meta"]["features"] == [{"backbone_id": "dino-test", "precision": "float16"}]
    assert all("patch_tokens" not in c for c in ClipStream([path], features=None))
    assert verify(path) == []

    pack_store(path, clip_len=4, stride=3, features=["all"])
    with pytest.raises(HopeError, match="carry features dino-test, tiny-int8"):
        ClipStream([path])
    for clip in ClipStream([path], features="tiny-int8", as_torch=True):
        a, b = _frames_of(store, clip)
        assert clip["patch_tokens"].dtype == torch.int8
        np.testing.assert_array_equal(clip["patch_tokens"].numpy(), store.read(tokens_path("tiny-int8"), a, b))
        np.testing.assert_array_equal(clip["patch_scale"].numpy(), q["patch_scale"][a:b])

    pack_store(path, clip_len=4, stride=3, features="dino-test", feature_precision="int8")
    for clip in ClipStream([path]):
        a, b = _frames_of(store, clip)
        want = quantize(f16[a:b], "int8")
        np.testing.assert_array_equal(clip["patch_tokens"], want["patch_tokens"])
        np.testing.assert_array_equal(clip["patch_scale"], want["patch_scale"])
        err = np.abs(dequantize(clip["patch_tokens"], clip["patch_scale"]) - f16[a:b].astype(np.float32))
        assert np.all(err <= clip["patch_scale"][..., None] / 2 + 1e-6)
    assert not store.has_group(scale_path("dino-test"))  # quantised for the shards only


def test_packing_features_that_are_not_there_fails_naming_them(featured, tmp_path):
    path, _, _ = featured
    with pytest.raises(HopeError, match=r"frames\.zarr/features/nope/patch_tokens: missing \(cached sets: "
                                        r"dino-test, tiny-int8\)"):
        pack_store(path, features=["nope"])
    with pytest.raises(HopeError, match="tiny-int8/patch_tokens: stored as int8; float16 tokens cannot be recovered"):
        pack_store(path, features=["tiny-int8"], feature_precision="float16")
    write_store(tmp_path / "plain", [5])
    with pytest.raises(HopeError, match="--features all: the store holds no cached features"):
        pack_store(tmp_path / "plain", features="all")


@pytest.mark.attack("`pack` while another writer holds the store's lock",
                    "fails at once naming the holder; the shards already there are untouched")
def test_pack_takes_the_store_lock(tmp_path):
    import fcntl
    import os

    write_store(tmp_path / "s", [12])
    pack_store(tmp_path / "s", clip_len=4, stride=4)
    before = {p: p.read_bytes() for p in (tmp_path / "s").rglob("*") if p.is_file() and p.name != ".hope.lock"}
    fd = os.open(tmp_path / "s" / ".hope.lock", os.O_RDWR | os.O_CREAT)
    try:
        os.write(fd, json.dumps({"purpose": "conversion", "pid": 4242, "host": "node7"}).encode())
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # another open file: conflicts even in this process
        with pytest.raises(HopeError, match="another writer holds this store: conversion by pid 4242 on node7"):
            pack_store(tmp_path / "s", clip_len=3, stride=1)
    finally:
        os.close(fd)
    after = {p: p.read_bytes() for p in (tmp_path / "s").rglob("*") if p.is_file() and p.name != ".hope.lock"}
    assert after == before


@pytest.mark.attack("a store chunk truncated after publishing, then packed",
                    "pack stops with one line naming the array; no index.json or pack.json, no temp shard; exit 1")
def test_packing_a_damaged_store_fails_cleanly(tmp_path, capsys):
    from converters.cli import main

    write_store(tmp_path / "s", [40])
    pack_store(tmp_path / "s", clip_len=4, stride=2)
    chunk = tmp_path / "s" / "frames.zarr" / "pressure" / "c" / "1" / "0"  # frames 16..31
    chunk.write_bytes(chunk.read_bytes()[:-7])
    with pytest.raises(HopeError) as e:
        pack_store(tmp_path / "s", clip_len=4, stride=2)
    assert "frames.zarr/pressure" in str(e.value) and "\n" not in str(e.value)
    wds_dir = tmp_path / "s" / "wds"
    assert not (wds_dir / "pack.json").exists() and not list(wds_dir.rglob("index.json"))
    assert not list(wds_dir.rglob("*.tmp"))
    with pytest.raises(HopeError, match="run `hope-convert pack` first"):
        ClipStream([tmp_path / "s"])
    capsys.readouterr()
    with pytest.raises(SystemExit) as code:
        main(["pack", str(tmp_path / "s"), "--clip-len", "4"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code.value.code == 1 and err[-1].startswith("error: ") and "frames.zarr/pressure" in err[-1]


def test_packing_single_frames_warns_and_says_why(tmp_path, capsys):
    from converters.cli import main

    write_store(tmp_path / "s", [1, 1, 1])
    with pytest.warns(UserWarning, match=r"pack wrote 0 clips: all 3 tracks are shorter than --clip-len 10 "
                                         r"\(the longest has 1 frame\(s\)\).*MOW.*--clip-len 1"):
        result = pack_store(tmp_path / "s")
    assert result["train"]["samples"] == 0 and result["train"]["shards"] == []
    assert result["train"]["tracks_too_short"] == ["trk0", "trk1", "trk2"]
    assert list(ClipStream([tmp_path / "s"])) == []
    capsys.readouterr()
    main(["pack", str(tmp_path / "s")])
    out, err = capsys.readouterr()
    assert "train: 0 clips in 0 shards" in out
    assert "warning: " in err and "pack wrote 0 clips: all 3 tracks are shorter than --clip-len 10" in err
    assert pack_store(tmp_path / "s", clip_len=1)["train"]["samples"] == 3


def test_pack_reports_progress_in_plain_lines_for_batch_logs(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("HOPE_PROGRESS", "lines")
    monkeypatch.setenv("HOPE_PROGRESS_SECONDS", "0")
    write_store(tmp_path / "s", [30, 10])
    n = len(expected_clips([30, 10], 4, 2))
    pack_store(tmp_path / "s", clip_len=4, stride=2)
    lines = capsys.readouterr().err.splitlines()
    assert "\r" not in "".join(lines) and len(lines) >= n
    assert lines[-1].startswith(f"pack s: {n}/{n} clip (100.0%)")

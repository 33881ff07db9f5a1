"""The training input pipeline: clips cut from per-block reads, the epoch order, cached features.

The reference for every clip is the obvious path: `Store.clip` of that window's frames and a
direct read of its cached tokens, converted by `clip_to_sample`.
"""
from __future__ import annotations

import re
from collections import Counter

import cv2
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, Dataset

from hope_data.errors import HopeError
from hope_data.features import dequantize
from hope_data.store import StoreWriter, Track, open_store
from hope_model.backbone import STANDIN_ID, extract_features, standin_tokens
from hope_model.data import (LABEL_FIELDS, MANO_FIELDS, MixtureSampler, StoreClips, clip_to_sample, decode_frames,
                             prepare_batch)

ATTRS = {"source": "synthetic", "source_release": "test", "pressure_unit": "kPa",
         "contact_rule": {"kind": "force", "threshold": 1.0, "unit": "kPa"}, "mano_origin": "ground_truth",
         "image_mode": "full", "licence": {"name": "test", "redistribution": "allowed"},
         "converter": {"name": "test", "version": "0"}}


def synthetic_track(i: int, n: int, rng, *, side: str = "right", split: str = "train") -> Track:
    """Random labels and MANO (10 % of frames without a hand) and a distinct small JPEG per frame."""
    f = Track.empty_labels(n)
    f["pressure_valid"][:, :200] = True
    f["pressure"][:, :200] = rng.random((n, 200), dtype=np.float32) * 3
    f["contact_valid"][:, :300] = True
    f["contact"][:, :200] = f["pressure"][:, :200] > 1.0
    valid = rng.random(n) > 0.1
    f["mano_valid"][:] = valid
    f["mano_hand_pose"][valid] = rng.normal(0, 0.3, (valid.sum(), 45))
    f["mano_global_orient"][valid] = rng.normal(0, 1, (valid.sum(), 3))
    f["mano_transl"][valid] = rng.normal(0, 0.05, (valid.sum(), 3)) + [0, 0, 0.5]
    f["mano_betas"][valid] = rng.normal(0, 0.5, (1, 10))
    f["camera_K"][:] = np.eye(3, dtype=np.float32)
    f["source_frame"] = np.arange(n, dtype=np.int64)
    images = [cv2.imencode(".jpg", rng.integers(0, 256, (24, 24, 3), dtype=np.uint8))[1].tobytes() for _ in range(n)]
    return Track(f"t{i:03d}", split, side, "0", f"seq{i:03d}", f, images)


def write_store(path, lengths, seed=0, attrs=None):
    rng = np.random.default_rng(seed)
    writer = StoreWriter(path, {**ATTRS, **(attrs or {})})
    for i, n in enumerate(lengths):
        writer.add_track(synthetic_track(i, n, rng, side="left" if i % 3 == 2 else "right"))
    writer.mark_unit_done("all", len(lengths))
    writer.publish()
    return path


@pytest.fixture(scope="module")
def feature_store(tmp_path_factory):
    """Tracks of 7 to 75 frames with stand-in tokens cached in float16."""
    path = write_store(tmp_path_factory.mktemp("data") / "store", [75, 7, 40, 23, 61])
    extract_features(path, backbone_id=STANDIN_ID, progress=False)
    return path


def reference_sample(store, path, window, *, use_rgb=True):
    """The obvious path: Store.clip of the window, its tokens read directly, clip_to_sample."""
    track, start, length, _ = window
    info = store.tracks[track]
    clip = store.clip(track, start, length, fields=list(LABEL_FIELDS + MANO_FIELDS), images=False)
    sample = clip_to_sample(clip, side=info.side)
    if use_rgb:
        first = info.start + start
        sample["patch_tokens"] = store.read(f"features/{STANDIN_ID}/patch_tokens", first, first + length)
    return sample


def test_clips_from_block_reads_equal_the_per_clip_path_for_every_window(feature_store):
    store = open_store(feature_store)
    # Small blocks so that tracks span several; every window, in the order the sampler gives.
    clips = StoreClips(feature_store, clip_len=10, stride=5, backbone_id=STANDIN_ID, block_frames=32)
    assert len(clips) == sum(len(range(0, n - 10 + 1, 5)) for n in (75, 40, 23, 61))
    order = list(MixtureSampler([clips], [1.0], seed=3, batch_size=4))
    assert sorted(order) == list(range(len(clips)))
    reads = []
    read = clips.store.read
    clips.store.read = lambda name, a, b: reads.append((name, a, b)) or read(name, a, b)
    for i in order:
        got, want = clips[i], reference_sample(store, feature_store, clips.windows[i])
        assert got["patch_tokens"].dtype == np.float16
        for key, value in want.items():
            np.testing.assert_array_equal(got[key], value, err_msg=key)
    # The sampler made the dataset read each block whole at its first window: once, every field in
    # one read, about one read per frame where the per-clip path reads each frame twice (stride T/2).
    blocks = set(clips.window_groups.tolist())
    assert clips.eager_blocks and clips.reads == {"blocks": len(blocks), "windows": 0}
    assert Counter(name for name, _, _ in reads) == {name: len(blocks) for name in clips.arrays.values()}
    lengths = {t.index: t.length for t in store.tracks}
    spans = sum(min(lengths[g >> 32], 32 * (g & 0xFFFF) + 41) - 32 * (g & 0xFFFF) for g in blocks)
    frames_read = sum(b - a for name, a, b in reads if name == "pressure")
    assert frames_read == spans < 1.2 * (75 + 40 + 23 + 61) < 10 * len(clips)


def test_unblocked_and_random_access_give_the_same_clips(feature_store):
    blocked = StoreClips(feature_store, backbone_id=STANDIN_ID, block_frames=16)
    plain = StoreClips(feature_store, backbone_id=STANDIN_ID, block_frames=0)
    rng = np.random.default_rng(0)
    for i in rng.permutation(len(plain)):
        a, b = blocked[i], plain[i]
        for key in b:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert plain.reads == {"blocks": 0, "windows": len(plain)}
    # Not ordered by a MixtureSampler: a block is read whole only when a second window asks for it.
    windows_per_block = Counter(blocked.window_groups.tolist())
    assert blocked.reads["windows"] >= len(windows_per_block)
    assert blocked.reads["blocks"] <= sum(1 for n in windows_per_block.values() if n > 1)
    # A sample is a copy: changing it leaves the cached block alone.
    i = int(np.argmax([w[0] == 0 for w in blocked.windows]))
    blocked[i]["hand_pose"][:] = 99
    assert not (blocked[i]["hand_pose"] == 99).any()


def test_a_block_larger_than_the_cache_is_read_window_by_window(feature_store):
    clips = StoreClips(feature_store, backbone_id=STANDIN_ID, block_frames=64, cache_mb=0.1)
    for i in range(len(clips)):
        clips[i]
    assert clips.reads == {"blocks": 0, "windows": len(clips)}


def test_sampler_gives_each_window_once_split_by_rank_and_worker_in_block_order():
    groups = np.repeat(np.arange(40), 12)  # 40 blocks of 12 windows

    class Source:
        window_groups = groups

        def __len__(self):
            return len(groups)

    world, workers, batch = 2, 3, 8
    orders = []
    for rank in range(world):
        s = MixtureSampler([Source()], [1.0], seed=1, rank=rank, world_size=world, batch_size=batch,
                           num_workers=workers, shuffle_blocks=2)
        order = s.order()
        assert len(order) == len(s) == len(groups) // world
        orders.append(order)
        # Worker w receives batches w, w + workers, ... (torch's round robin): its blocks.
        batches = [order[k : k + batch] for k in range(0, len(order), batch)]
        per_worker = [np.concatenate(batches[w::workers]) for w in range(workers)]
        blocks = [set(groups[idx].tolist()) for idx in per_worker]
        # Consecutive stretches of a plan of 2-block buffers: a cut shares at most 2 blocks.
        assert sum(len(b) for b in blocks) <= 40 / world + 2 * (workers - 1) + 2
        resumed = MixtureSampler([Source()], [1.0], seed=1, rank=rank, world_size=world, batch_size=batch,
                                 num_workers=workers, shuffle_blocks=2)
        resumed.set_epoch(0, start=3 * batch)
        assert list(resumed) == order[3 * batch :].tolist() and len(resumed) == len(order) - 3 * batch
    everything = np.concatenate(orders)
    assert sorted(everything.tolist()) == list(range(len(groups)))  # each window exactly once
    again = MixtureSampler([Source()], [1.0], seed=1, rank=0, world_size=world, batch_size=batch, num_workers=workers)
    again.set_epoch(1)
    assert not np.array_equal(again.order(), orders[0])


def test_sampler_draws_sources_by_weight_and_windows_without_replacement():
    lengths = [50, 3000]
    sampler = MixtureSampler(lengths, [0.8, 0.2], num_samples=2000, seed=0, batch_size=16, num_workers=2)
    order = sampler.order()
    small = order < 50
    # 2000 draws with p = 0.8: the count of the small source is within 4 standard deviations.
    assert abs(small.sum() - 1600) < 4 * np.sqrt(2000 * 0.8 * 0.2)
    # The small source cycles through whole passes over all readers together, so every window is
    # drawn equally often (to within one), and each worker's own draws start with a whole pass.
    counts = np.bincount(order[small], minlength=50)
    assert counts.max() - counts.min() <= 1
    batches = [order[k : k + 16] for k in range(0, len(order), 16)]
    worker0 = np.concatenate(batches[0::2])
    assert sorted(worker0[worker0 < 50][:50].tolist()) == list(range(50))
    big = order[~small]
    assert len(set(big.tolist())) == len(big)  # fewer draws than windows: never twice


def test_dataloader_sends_batch_j_to_worker_j_mod_workers():
    """The dispatch rule MixtureSampler's alignment relies on, checked on the installed torch."""

    class WorkerId(Dataset):
        def __len__(self):
            return 64

        def __getitem__(self, i):
            return torch.utils.data.get_worker_info().id

    loader = DataLoader(WorkerId(), batch_size=4, num_workers=2, sampler=range(64))
    assert [int(b[0]) for b in loader] == [j % 2 for j in range(16)]


def test_int8_cache_round_trips_within_half_a_step(tmp_path):
    path = write_store(tmp_path / "store", [30, 12], seed=5)
    extract_features(path, backbone_id=STANDIN_ID, precision="int8", progress=False)
    store = open_store(path)
    tokens = store.group[f"features/{STANDIN_ID}/patch_tokens"]
    assert tokens.dtype == np.int8
    assert store.manifest["features"][STANDIN_ID]["precision"] == "int8"
    clips = StoreClips(path, clip_len=10, stride=5, backbone_id=STANDIN_ID)
    assert clips.info.feature_precision == "int8" and clips.info.backbone_standin
    batch = torch.utils.data.default_collate([clips[i] for i in range(len(clips))])
    assert batch["patch_tokens"].dtype == torch.int8
    ready = prepare_batch(batch, poser=None, use_pose=False)
    assert "patch_scale" not in ready
    scale = batch["patch_scale"].numpy()
    for j, (track, start, length, _) in enumerate(clips.windows):
        first = store.tracks[track].start + start
        exact = standin_tokens(decode_frames(store.images(first, first + length)))
        error = np.abs(ready["patch_tokens"][j].numpy() - exact)
        assert (error <= scale[j][..., None] / 2 + 1e-6).all()
        np.testing.assert_allclose(ready["patch_tokens"][j].numpy(), dequantize(batch["patch_tokens"][j].numpy(),
                                                                               scale[j]), rtol=1e-6)
    # Half the bytes of float16, plus one float32 scale per token.
    assert tokens.nbytes + store.group[f"features/{STANDIN_ID}/patch_scale"].nbytes < 0.52 * tokens.size * 2


def test_source_info_says_whether_the_store_was_made_with_the_standin_hand(tmp_path):
    standin = write_store(tmp_path / "standin", [12], attrs={"mano_standin": True})
    plain = write_store(tmp_path / "plain", [12])  # no such attribute: not a stand-in
    assert StoreClips(standin, use_rgb=False).info.mano_standin is True
    assert StoreClips(plain, use_rgb=False).info.mano_standin is False


def test_mixed_precisions_or_channels_are_refused_before_training(feature_store, tmp_path):
    from hope_model.config import config_from_dict
    from hope_model.train import build_datasets

    int8 = write_store(tmp_path / "int8", [20], seed=2)
    extract_features(int8, backbone_id=STANDIN_ID, precision="int8", progress=False)
    cfg = config_from_dict({"model": {"patch_dim": 128}, "data": {"backbone_id": STANDIN_ID, "stores": [
        {"path": str(feature_store)}, {"path": str(int8)}]}})
    with pytest.raises(HopeError, match="cached features differ in precision"):
        build_datasets(cfg)
    cfg = config_from_dict({"data": {"backbone_id": STANDIN_ID, "stores": [{"path": str(feature_store)}]}})
    with pytest.raises(HopeError, match=f"patch_tokens' has 128 channels, model.patch_dim is 768"):
        build_datasets(cfg)


def test_shards_with_features_give_the_same_batches_as_zarr(feature_store, tmp_path):
    import shutil

    from hope_data.shards import pack_store
    from hope_model.data import StreamClips

    copy = tmp_path / "store"
    shutil.copytree(feature_store, copy)
    pack_store(copy, clip_len=10, stride=5, features=[STANDIN_ID], progress=False)
    streamed = list(StreamClips(copy, split="train", shuffle_buffer=0, backbone_id=STANDIN_ID))
    direct = StoreClips(copy, backbone_id=STANDIN_ID)
    assert len(streamed) == len(direct)
    by_key = {(s["hand_pose"].tobytes(), s["pressure"].tobytes()): s for s in streamed}
    for i in range(len(direct)):
        d = direct[i]
        s = by_key[(d["hand_pose"].tobytes(), d["pressure"].tobytes())]
        for key in d:
            if key in s and key not in ("track_index", "frame_mask"):
                np.testing.assert_array_equal(s[key], d[key], err_msg=key)
        assert s["patch_tokens"].dtype == d["patch_tokens"].dtype


def test_streamed_clips_need_tokens_of_the_configured_backbone(feature_store, tmp_path):
    import shutil

    from hope_data.shards import pack_store
    from hope_model.data import StreamClips

    copy = tmp_path / "store"
    shutil.copytree(feature_store, copy)
    pack_store(copy, clip_len=10, stride=5, progress=False)  # without features
    with pytest.raises(HopeError, match="the shards carry no 'patch_tokens' of 'standin-patchstats' .* "
                                        "and no data.backbone_weights"):
        StreamClips(copy, split="train", backbone_id=STANDIN_ID)
    frames = StreamClips(copy, split="train", shuffle_buffer=0, backbone_id=STANDIN_ID, decode_if_uncached=True)
    first = next(iter(frames))
    assert "patch_tokens" not in first and first["images"].shape == (10, 224, 224, 3)
    pack_store(copy, clip_len=10, stride=5, progress=False, features=[STANDIN_ID], feature_precision="int8")
    stream = StreamClips(copy, split="train", shuffle_buffer=0, backbone_id=STANDIN_ID)
    assert (stream.info.backbone_id, stream.info.backbone_standin, stream.info.feature_precision) == \
        (STANDIN_ID, True, "int8")
    sample = next(iter(stream))
    assert sample["patch_tokens"].dtype == np.int8 and sample["patch_scale"].shape == (10, 196)


def test_left_hands_are_posed_with_the_left_model_their_store_states(tmp_path, mano_dir):
    """A store whose left betas were fitted with the MANO left file as released (DexYCB, ARCTIC) is posed
    with that model; a store that says nothing, or "fixed", with the x-row fix (smplx issue 48)."""
    from hope_data.mano import get_layer, mano_vertices
    from hope_model.data import HandPoser

    poser = HandPoser(mano_dir)
    for left_model in ("as-released", "fixed", None):
        attrs = {"mano_left_model": left_model} if left_model else {}
        path = write_store(tmp_path / f"store_{left_model}", [5, 5, 5], attrs=attrs)
        ds = StoreClips(path, clip_len=5, use_rgb=False, cover_all=True)
        samples = [ds[i] for i in range(len(ds))]
        batch = prepare_batch(torch.utils.data.default_collate(samples), poser=poser)
        store = open_store(path)
        for i, s in enumerate(samples):
            side = store.tracks[i].side
            want_model = left_model or "fixed"
            assert bool(s["left_as_released"]) == (side == "left" and want_model == "as-released")
            zero = np.zeros((5, 3))
            expect = mano_vertices(get_layer(mano_dir, side, left_model=want_model), zero, s["hand_pose"],
                                   s["betas"], zero)
            np.testing.assert_allclose(batch["verts_local"][i].numpy(), expect, atol=2e-5)
            if side == "left":  # the two left models differ on these betas: the test can fail
                other = "fixed" if want_model == "as-released" else "as-released"
                wrong = mano_vertices(get_layer(mano_dir, side, left_model=other), zero, s["hand_pose"], s["betas"], zero)
                assert np.abs(wrong - expect).max() > 1e-3
    with pytest.raises(HopeError, match="attribute 'mano_left_model': expected one of fixed, as-released"):
        StoreClips(write_store(tmp_path / "bad", [5], attrs={"mano_left_model": "mirrored"}), clip_len=5, use_rgb=False)


def _photo_jpeg(rng, height: int, width: int) -> bytes:
    """A smooth colour image (a resize has work to do on it) as JPEG bytes."""
    noise = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    return cv2.imencode(".jpg", cv2.GaussianBlur(noise, (7, 7), 0))[1].tobytes()


def _store_with_images(path, images: list[bytes]):
    """One track whose frames carry the given JPEG bytes (the writer stores them as they are)."""
    track = synthetic_track(0, len(images), np.random.default_rng(3))
    track.images = list(images)
    writer = StoreWriter(path, ATTRS)
    writer.add_track(track)
    writer.mark_unit_done("all", 1)
    writer.publish()
    return path


def test_training_features_shards_and_predict_decode_a_jpeg_to_the_same_pixels(tmp_path, monkeypatch):
    """hope_data.images' one rule: the frames training decodes, the frames the backbone gets in
    `hope-features extract`, the shard reader's decoded frames at the model's size and hope-predict's
    frames of a video holding the same decoded image (lossless FFV1) are one array, and that array is
    training's rule written out: cv2.imdecode, an INTER_LINEAR resize to 224 x 224, BGR -> RGB."""
    import hope_model.backbone as backbone_module
    from hope_data.images import MODEL_INPUT_SIZE, decode_jpeg
    from hope_data.shards import ClipStream, pack_store
    from hope_model.predict import read_video

    rng = np.random.default_rng(11)
    # even sizes: OpenCV's video writer rounds a frame's width and height down to even numbers
    jpegs = [_photo_jpeg(rng, 62, 84), _photo_jpeg(rng, 300, 400), _photo_jpeg(rng, 224, 224)]
    path = _store_with_images(tmp_path / "store", jpegs)
    want = np.stack([cv2.resize(cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR), (224, 224),
                                interpolation=cv2.INTER_LINEAR)[:, :, ::-1] for j in jpegs])
    assert MODEL_INPUT_SIZE == 224

    training = StoreClips(path, clip_len=3, stride=3, decode_if_uncached=True, backbone_id=STANDIN_ID)[0]["images"]
    seen = []
    real = backbone_module.standin_tokens
    monkeypatch.setattr(backbone_module, "standin_tokens", lambda images: seen.append(images.copy()) or real(images))
    extract_features(path, backbone_id=STANDIN_ID, progress=False)
    features = np.concatenate(seen)
    pack_store(path, clip_len=3, stride=3, progress=False)
    shards = next(iter(ClipStream([path], decode_images=True, image_size=MODEL_INPUT_SIZE)))["images"]
    predicted = []
    for i, jpeg in enumerate(jpegs):
        bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        video = tmp_path / f"frame{i}.avi"
        writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"FFV1"), 10.0, (bgr.shape[1], bgr.shape[0]))
        writer.write(bgr)
        writer.release()
        predicted.append(read_video(video, size=MODEL_INPUT_SIZE)[1][0])
    for name, got in (("training", training), ("feature extraction", features), ("shards", shards),
                      ("hope-predict", np.stack(predicted)),
                      ("decode_jpeg", np.stack([decode_jpeg(j) for j in jpegs]))):
        assert got.dtype == np.uint8 and got.shape == (3, 224, 224, 3), name
        np.testing.assert_array_equal(got, want, err_msg=name)


@pytest.mark.attack("a stored frame's JPEG bytes are corrupt (start and end markers intact, the data garbage), "
                    "read for training, feature extraction or by the shard reader",
                    "HopeError naming the store, the track, the clip's frames and the frame: 'is not a decodable "
                    "JPEG'; nothing is decoded from it")
def test_a_corrupt_jpeg_is_refused_naming_the_sample(tmp_path):
    from hope_data.shards import ClipStream, pack_store

    rng = np.random.default_rng(12)
    corrupt = b"\xff\xd8" + b"\x11" * 200 + b"\xff\xd9"
    path = _store_with_images(tmp_path / "store", [_photo_jpeg(rng, 24, 24), corrupt, _photo_jpeg(rng, 24, 24)])
    clips = StoreClips(path, clip_len=3, stride=3, decode_if_uncached=True, backbone_id=STANDIN_ID)
    with pytest.raises(HopeError, match=rf"^{re.escape(str(path))} track t000 frames 0\+3: frame 1 is not a "
                                        r"decodable JPEG$"):
        clips[0]
    with pytest.raises(HopeError, match=rf"^{re.escape(str(path))} frames 0-2: frame 1 is not a decodable JPEG$"):
        extract_features(path, backbone_id=STANDIN_ID, progress=False)
    pack_store(path, clip_len=3, stride=3, progress=False)
    with pytest.raises(HopeError, match=r"^clip t000\+0: frame 1 is not a decodable JPEG$"):
        next(iter(ClipStream([path], decode_images=True, image_size=224)))
    with pytest.raises(HopeError, match=r"^sample 7: frame 0 is not a decodable JPEG$"):
        decode_frames([b""], where="sample 7")  # no bytes at all: nothing to decode either

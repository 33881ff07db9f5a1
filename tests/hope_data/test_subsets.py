"""hope_data.subsets (HACO's DexYCB and ARCTIC sample rules) and the training clips over them.

Each selection is checked against a computation another way: ARCTIC's from the raw release files (its
annotation rows, ioi_offset, image files and protocol_p2.json), DexYCB's frame by frame from the store's arrays,
and HACO's list indices against the dex-ycb-toolkit's enumeration written out as nested loops."""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from hope_data.errors import HopeError
from hope_data.store import open_store
from hope_data.store.tracks import TrackInfo
from hope_data.subsets import (
    CAMERAS,
    PAPER_FRAMES,
    S0_TRAIN_SEQUENCES,
    dexycb_list_selection,
    select_subset,
    subset_count_text,
)


@pytest.fixture(scope="module")
def stores(tmp_path_factory, mano_dir):
    from tests import paper_world

    root = tmp_path_factory.mktemp("subsets")
    size, plan = paper_world.SIZE, paper_world.PLAN
    paper_world.SIZE = replace(size, frames=32)
    paper_world.PLAN = dict(plan, dexycb=(6, None, ()), arctic=(3, ["train", "train", "val"], ()))
    try:
        out = paper_world.build_stores(root, mano_dir, sources=("dexycb", "arctic"), features=False)
    finally:
        paper_world.SIZE, paper_world.PLAN = size, plan
    return root, out


def _dexycb_by_frame(store) -> dict[int, list[int]]:
    """Frame by frame over whole arrays: s0 train, right, frame % 5 == 0, some vertex within 5 mm."""
    frame = store.read("source_frame")
    dist = store.read("object_distance_mm").astype(np.float64)
    out: dict[int, list[int]] = {}
    for t in store.tracks:
        for f in range(t.start, t.start + t.length):
            near = any(d < 5.0 for d in dist[f] if not np.isnan(d))
            if t.meta["splits"]["s0"] == "train" and t.side == "right" and frame[f] % 5 == 0 and near:
                out.setdefault(t.index, []).append(f - t.start)
    return out


def test_dexycb_haco_rule_selects_the_frames_found_frame_by_frame(stores):
    store = open_store(stores[1]["dexycb"])
    sub = select_subset(store, "haco")
    want = _dexycb_by_frame(store)
    assert want and any(t.side == "left" for t in store.tracks)  # the fixture exercises every condition
    assert {k: v.rows.tolist() for k, v in sub.tracks.items()} == want
    assert {v.step for v in sub.tracks.values()} == {5}


def _arctic_from_raw(root) -> tuple[dict[str, list[int]], int]:
    """Per right-hand view-0 train track id: the store rows whose image number is in [10, F - 10)."""
    data = root / "raw" / "arctic" / "arctic_data" / "data"
    misc = json.loads((data / "meta" / "misc.json").read_text())
    p2 = json.loads((data / "splits_json" / "protocol_p2.json").read_text())
    out, named = {}, 0
    for seq_file in sorted((data / "raw_seqs").glob("*/*.object.npy")):
        sid, seq = seq_file.parent.name, seq_file.name.split(".")[0]
        if f"{sid}/{seq}" in p2["val"] + p2["test"]:
            continue
        n_rows = len(np.load(seq_file, allow_pickle=False))
        ioi = misc[sid]["ioi_offset"]
        numbers = sorted(int(p.stem) for p in (data / "images" / sid / seq / "0").glob("*.jpg") if int(p.stem) >= ioi)
        out[f"{sid}/{seq}/0/right"] = [i for i, n in enumerate(numbers) if 10 <= n < n_rows - 10]
        named += n_rows - 20
    return out, named


def test_arctic_haco_rule_matches_the_raw_release(stores):
    root, paths = stores
    store = open_store(paths["arctic"])
    sub = select_subset(store, "haco")
    want, named = _arctic_from_raw(root)
    got = {store.tracks[k].track_id: v.rows.tolist() for k, v in sub.tracks.items()}
    assert got == want and len(want) == 2  # two train sequences; the val one and every left hand are out
    assert sub.named_frames == named and sub.frames == sum(len(v) for v in want.values())


def test_count_check_prints_the_count_and_warns_against_the_paper(stores, capsys):
    from converters.cli import app

    root, paths = stores
    want, _ = _arctic_from_raw(root)
    frames = sum(len(v) for v in want.values())
    app(args=["info", str(paths["arctic"]), "--subset", "haco"], standalone_mode=False)
    text = capsys.readouterr().out
    assert f"subset haco (arctic): {frames} frames in 2 tracks (HOPE paper / HACO: 187,050)" in text
    assert f"warning: {frames} frames, the paper's count is 187,050" in text
    assert "sequences: 2 (paper: 267)" in text
    dex = subset_count_text(paths["dexycb"], "haco")
    n = sum(len(v) for v in _dexycb_by_frame(open_store(paths["dexycb"])).values())
    assert f": {n} frames in " in dex and f"paper's count is {PAPER_FRAMES['dexycb']:,}" in dex


def _fake_s0_tracks(rng) -> tuple[list[TrackInfo], dict]:
    """Every s0 train track (shuffled, as a store may order them) with a random num_frames per sequence."""
    tracks, frames = [], {}
    for s, q in S0_TRAIN_SEQUENCES:
        frames[(s, q)] = int(rng.integers(40, 90))
    keys = [(s, q, c) for s, q in S0_TRAIN_SEQUENCES for c in range(CAMERAS)]
    start = 0
    for i, k in enumerate(rng.permutation(len(keys))):
        s, q, c = keys[k]
        meta = {"splits": {"s0": "train"}, "subject_index": s, "sequence_index": q, "serial_index": c}
        tracks.append(TrackInfo(i, f"{s}/{q}/{c}", f"{s}/{q}", "train", "right", str(c), start, frames[(s, q)], meta))
        start += frames[(s, q)]
    return tracks, frames


def test_haco_list_indices_decode_in_the_toolkits_order():
    rng = np.random.default_rng(0)
    tracks, frames = _fake_s0_tracks(rng)
    toolkit = []  # dex_ycb.py's mapping: sequence, then camera, then frame
    for s, q in S0_TRAIN_SEQUENCES:
        for c in range(CAMERAS):
            for f in range(frames[(s, q)]):
                toolkit.append((s, q, c, f))
    picked = np.sort(rng.choice(len(toolkit), 500, replace=False))
    got = dexycb_list_selection(tracks, picked, "list.json")
    by_key = {(t.meta["subject_index"], t.meta["sequence_index"], t.meta["serial_index"]): t.index for t in tracks}
    want: dict[int, list[int]] = {}
    for i in picked:
        s, q, c, f = toolkit[i]
        want.setdefault(by_key[(s, q, c)], []).append(f)
    assert {k: v.rows.tolist() for k, v in got.items()} == want
    with pytest.raises(HopeError, match="lacks 1"):
        dexycb_list_selection(tracks[1:], picked, "list.json")


def test_haco_list_file_is_checked(stores, tmp_path):
    store = open_store(stores[1]["dexycb"])
    bad = tmp_path / "train_s0_29k.json"
    bad.write_text(json.dumps(["00000030", "x"]))
    with pytest.raises(HopeError, match="entry 1 is 'x'"):
        select_subset(store, f"haco:{bad}")
    bad.write_text(json.dumps(["00000030"]))
    with pytest.raises(HopeError, match="s0 train tracks, the store lacks"):  # one subject, not the release
        select_subset(store, f"haco:{bad}")
    with pytest.raises(HopeError, match="key 'subset' is 'nope'"):
        select_subset(store, "nope")


def test_training_clips_take_the_subsets_step_and_count_only_its_labels(stores):
    from hope_model.data import StoreClips

    path = stores[1]["dexycb"]
    store = open_store(path)
    clips = StoreClips(path, clip_len=4, stride=2, split="train", use_rgb=False, subset="haco")
    sub = select_subset(store, "haco")
    counted: dict[int, set] = {}
    ts = store.read("timestamp_ns")
    for i, (track, start, length, _) in enumerate(clips.windows):
        sample = clips[i]
        t = store.tracks[track]
        rows = start + 5 * np.arange(length)  # every 5th frame of the track
        np.testing.assert_allclose(sample["time_s"], (ts[t.start + rows] - ts[t.start + rows[0]]) / 1e9, rtol=1e-6)
        labels = store.read("contact", t.start, t.start + t.length)[rows]
        np.testing.assert_array_equal(sample["contact"], labels)
        inside = np.isin(rows, sub.tracks[track].rows)
        assert not sample["contact_valid"][~inside].any()
        counted.setdefault(track, set()).update(rows[inside & sample["contact_valid"].any(1)].tolist())
    # a track's 32 frames hold 7 at step 5: clips of 4 at stride 2 start at grid 0 and 2, covering all 7
    assert {k: sorted(v) for k, v in counted.items()} == {k: v.rows.tolist() for k, v in sub.tracks.items()}


def test_contact_prior_counts_only_the_subsets_frames(stores):
    """model.contact_prior's start counts the frames the subset labels, not every frame of its tracks:
    checked against the selection's rows read one frame at a time."""
    from hope_model.data import StoreClips

    path = stores[1]["dexycb"]
    store = open_store(path)
    sub = select_subset(store, "haco")
    counts = StoreClips(path, clip_len=4, stride=2, split="train", use_rgb=False, subset="haco").contact_counts()
    hits, labelled, frames = np.zeros(778, np.int64), np.zeros(778, np.int64), 0
    for index, chosen in sub.tracks.items():
        t = store.tracks[index]
        for f in chosen.rows:
            row = t.start + int(f)
            if not store.read("mano_valid", row, row + 1)[0]:
                continue
            valid = store.read("contact_valid", row, row + 1)[0].astype(bool)
            hits += valid & store.read("contact", row, row + 1)[0].astype(bool)
            labelled += valid
            frames += 1
    assert 0 < frames < sum(store.tracks[i].length for i in sub.tracks)  # the subset is a strict part
    assert counts["frames"] == frames and counts["tracks"] == len(sub.tracks)
    np.testing.assert_array_equal(counts["hits"], hits)
    np.testing.assert_array_equal(counts["labelled"], labelled)
    assert hits.sum() > 0


def test_config_knows_the_subset_names():
    from hope_model.config import config_from_dict

    cfg = config_from_dict({"data": {"stores": [{"path": "s", "subset": "haco"}]}})
    assert cfg.data.stores[0].subset == "haco"
    with pytest.raises(HopeError, match=r"stores\[0\]: key 'subset' is 'hacoo'"):
        config_from_dict({"data": {"stores": [{"path": "s", "subset": "hacoo"}]}})
    with pytest.raises(HopeError, match=r"val_stores\[0\]: key 'subset'"):
        config_from_dict({"data": {"val_stores": [{"path": "s", "subset": "haco"}]}})

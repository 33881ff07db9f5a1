"""MOW under HACO's evaluation protocol: released per-image labels, and every listed image a sample."""
from __future__ import annotations

import numpy as np
import pytest

from converters.mow import convert as mow
from converters.conversion import run_conversion
from hope_data.errors import HopeError
from hope_data.store import open_store
from converters.synth_datasets import make_sequences
from converters.mow import synth as writer

FLIPS = 5


@pytest.fixture(scope="module")
def world(tmp_path_factory, mano_dir):
    seqs = make_sequences("mow", 3, 1, 5, mano_dir, render=False, width=160, height=120)
    root = tmp_path_factory.mktemp("mow_haco")
    records = writer.write(root, seqs, mano_dir=mano_dir, nan_hand_pose=True, absurd_object_translation=True,
                           haco_labels=True, haco_label_flips=FLIPS)
    return root, {r["case"] or r["image_id"]: r for r in records}, records


def frame(store, image_id):
    t = next(t for t in store.tracks if t.track_id == image_id)
    return t, store.track_frames(t.index)


def test_released_labels_are_used_where_present(world, mano_dir, tmp_path):
    root, by_case, records = world
    report = run_conversion(mow.MOWConverter(root, mano_dir), tmp_path / "store", progress=False)
    store = open_store(tmp_path / "store")
    labels = store.attrs["contact_labels"]
    assert labels["mode"] == "auto" and labels["haco_label_dirs"] == [str(root / "preprocessed_data/test/contact_data")]
    assert not report.failed and len(store.tracks) == len(records)  # every entry is a sample
    for r in records:
        t, fr = frame(store, r["image_id"])
        if r["haco_label"] is not None:  # the released file, not a recomputation
            assert t.meta["contact_source"] == "haco_released" and t.meta["haco_label"].endswith(f"{r['image_id']}.npy")
            np.testing.assert_array_equal(fr["contact"][0], r["haco_label"])
            assert fr["contact_valid"].all() and np.isnan(fr["object_distance_mm"]).all()
        else:  # the last clean entry is outside the split: no released label, computed by the rule
            assert t.meta["contact_source"] == "computed" and r["case"] == ""
            decided = np.abs(r["distance"] - writer.THRESHOLD) > 1e-5
            np.testing.assert_array_equal(fr["contact"][0][decided], r["contact"][decided])
    clean = next(r for r in records if r["case"] == "" and r["haco_label"] is not None)
    t, _ = frame(store, clean["image_id"])
    decided = np.abs(clean["distance"] - writer.THRESHOLD) > 1e-5
    assert decided[:FLIPS].all()
    assert t.meta["agreement_with_computed"] == pytest.approx(1 - FLIPS / 778)  # what the flips changed


def test_computed_mode_ignores_released_labels(world, mano_dir):
    root, by_case, records = world
    conv = mow.MOWConverter(root, mano_dir, contact_labels="computed")
    assert conv.haco_dirs == [] and conv.store_attrs()["contact_labels"]["mode"] == "computed"
    clean = next(r for r in records if r["case"] == "" and r["haco_label"] is not None)
    (track,) = conv.convert_unit(clean["image_id"])
    decided = np.abs(clean["distance"] - writer.THRESHOLD) > 1e-5
    np.testing.assert_array_equal(track.frames["contact"][0][decided], clean["contact"][decided])
    assert track.meta["contact_source"] == "computed" and np.isfinite(track.frames["object_distance_mm"]).all()


@pytest.mark.attack("poses.json entries with a NaN in hand_pose, and with an object translation of 1e9",
                    "each stays a frame (HACO scores every listed image): the NaN hand has no MANO and its contact "
                    "comes only from a released label; the far object leaves contact unlabelled unless released; "
                    "the field is named in the track meta")
def test_bad_pose_values_keep_the_sample(world, mano_dir):
    root, by_case, records = world
    for mode in ("auto", "computed"):
        conv = mow.MOWConverter(root, mano_dir, contact_labels=mode)
        (nan_hand,) = conv.convert_unit(by_case["nan_hand_pose"]["image_id"])
        (far_obj,) = conv.convert_unit(by_case["absurd_object_translation"]["image_id"])
        assert not nan_hand.frames["mano_valid"][0] and far_obj.frames["mano_valid"][0]
        assert nan_hand.meta["value_problems"] == ["field 'hand_pose' holds NaN or infinite values"]
        assert far_obj.meta["value_problems"] == ["field 't' holds 1e+09, beyond 1e+04"]
        for t, case in ((nan_hand, "nan_hand_pose"), (far_obj, "absurd_object_translation")):
            released = by_case[case]["haco_label"]
            if mode == "auto":
                assert t.meta["contact_source"] == "haco_released" and t.frames["contact_valid"].all()
                np.testing.assert_array_equal(t.frames["contact"][0], released)
            else:
                assert t.meta["contact_source"] == "none"
                assert not t.frames["contact_valid"].any() and not t.frames["contact"].any()
            assert np.isnan(t.frames["object_distance_mm"]).all() and len(t.images[0]) > 0


@pytest.mark.attack("--contact-labels haco with a label file missing, one of the wrong shape, one holding 0.5, "
                    "one pickled, and no label folder at all",
                    "the entry fails alone naming the file (or the run refuses to start); nothing is recomputed in its place")
def test_released_labels_are_checked(world, mano_dir, tmp_path):
    import shutil

    root, by_case, records = world
    copy = tmp_path / "mow"
    shutil.copytree(root, copy)
    folder = copy / "preprocessed_data" / "test" / "contact_data"
    missing = next(r for r in records if r["haco_label"] is None)
    conv = mow.MOWConverter(copy, mano_dir, contact_labels="haco")
    with pytest.raises(HopeError, match=f"{missing['image_id']}.npy: HACO contact label missing"):
        list(conv.convert_unit(missing["image_id"]))
    target = next(r for r in records if r["case"] == "" and r["haco_label"] is not None)["image_id"]
    for content, message in ((np.zeros((778, 1), np.float32), "shape \\(778, 1\\), expected 778 numbers"),
                             (np.full(778, 0.5, np.float32), "values other than 0 and 1"),
                             (np.array([None] * 778, dtype=object), "a pickled object array")):
        np.save(folder / f"{target}.npy", content, allow_pickle=True)
        with pytest.raises(HopeError, match=f"{target}.npy: HACO contact label .*{message}"):
            list(conv.convert_unit(target))
    shutil.rmtree(copy / "preprocessed_data")
    with pytest.raises(HopeError, match="--contact-labels haco, but no HACO label folder"):
        mow.MOWConverter(copy, mano_dir, contact_labels="haco")
    assert mow.MOWConverter(copy, mano_dir).haco_dirs == []  # auto: nothing released, every label computed
    with pytest.raises(HopeError, match="--haco-labels folder not found"):
        mow.MOWConverter(copy, mano_dir, haco_labels=copy / "nowhere")


def test_split_file_finds_haco_layout_beside_raw(world, mano_dir, tmp_path):
    """HACO's tree: data/MOW/data (RAW) beside data/MOW/preprocessed_data/<split>/contact_data."""
    import shutil

    root, by_case, records = world
    haco = tmp_path / "MOW"
    shutil.copytree(root, haco / "data")
    shutil.move(haco / "data" / "preprocessed_data", haco / "preprocessed_data")
    conv = mow.MOWConverter(haco / "data", mano_dir, split_file=haco / "data" / "splits" / "mow_test.npy")
    assert conv.split == "test" and conv.haco_dirs == [str(haco / "preprocessed_data" / "test" / "contact_data")]
    assert conv.store_attrs()["contact_labels"]["haco_label_dirs"] == conv.haco_dirs

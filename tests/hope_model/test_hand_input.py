"""Estimated MANO inputs per store (`hand_input`): read from estimates/<name>/, labels stay ground truth."""
from __future__ import annotations

import math

import numpy as np
import pytest
import zarr

from converters.attach import attach_mano
from hope_data.hand_estimates.hope_npz import write_hope_npz
from hope_data.errors import HopeError
from hope_data.store import open_store, republish
from hope_model.config import config_from_dict
from hope_model.data import MANO_INPUTS, StoreClips
from hope_model.train import build_datasets, load_checkpoint, train
from tests.hope_model.test_data import write_store

OFFSET = 0.05


@pytest.fixture()
def estimated_store(tmp_path):
    """A store with an estimate set 'est': ground truth + 0.05, missing on some frames, present on others."""
    path = write_store(tmp_path / "store", [30, 17, 24], seed=7)
    store = open_store(path)
    rng = np.random.default_rng(1)
    expected = {}
    for t in store.tracks:
        gt = store.track_frames(t.index, fields=list(MANO_INPUTS) + ["mano_valid"])
        valid = gt["mano_valid"] & (rng.random(t.length) > 0.2)
        valid[rng.integers(0, t.length)] = True
        est = {k: gt[k] + OFFSET for k in MANO_INPUTS}
        (tmp_path / "est" / t.sequence).mkdir(parents=True)
        write_hope_npz(tmp_path / "est" / t.sequence / f"camera_{t.camera}.npz", est["mano_global_orient"],
                       est["mano_hand_pose"], est["mano_betas"], est["mano_transl"], valid, t.side)
        expected[t.index] = {**est, "mano_valid": valid}
    attach_mano(path, tmp_path / "est", "hope", "est")
    return path, expected


def _config(path, out, mano_dir, **source):
    return config_from_dict({
        "model": {"dim": 16, "layers": 1, "heads": 2, "use_rgb": False, "max_frames": 10},
        "data": {"stores": [{"path": str(path), **source}], "clip_len": 10, "stride": 5, "mano_dir": str(mano_dir)},
        "train": {"batch_size": 2, "max_steps": 1, "out": str(out), "progress": False, "log_every": 1},
    })


def test_estimates_feed_the_inputs_and_mask_their_missing_frames(estimated_store):
    path, expected = estimated_store
    store = open_store(path)
    clips = StoreClips(path, use_rgb=False, hand_input="est", block_frames=16)
    assert clips.info.hand_input == "est"
    for i, (track, start, length, _) in enumerate(clips.windows):
        sample, want = clips[i], {k: v[start : start + length] for k, v in expected[track].items()}
        valid = want["mano_valid"]
        np.testing.assert_array_equal(sample["mano_valid"], valid)
        for key, name in (("hand_pose", "mano_hand_pose"), ("betas", "mano_betas"),
                          ("global_orient", "mano_global_orient"), ("transl", "mano_transl")):
            np.testing.assert_array_equal(sample[key][valid], want[name][valid])
            assert not sample[key][~valid].any()  # missing: zero input, masked, never ground truth
        gt = store.clip(track, start, length, fields=["pressure", "pressure_valid", "contact", "contact_valid"])
        np.testing.assert_array_equal(sample["pressure"], gt["pressure"])
        np.testing.assert_array_equal(sample["contact_valid"], gt["contact_valid"] & valid[:, None])
        np.testing.assert_array_equal(sample["pressure_valid"], gt["pressure_valid"] & valid[:, None])


@pytest.mark.attack("ground-truth MANO chunks overwritten with garbage, then a run on estimates",
                    "training on estimates never reads them: it trains; the same run on gt fails with a one-line error")
def test_training_on_estimates_never_reads_ground_truth_mano(estimated_store, mano_dir, tmp_path):
    path, _ = estimated_store
    rng = np.random.default_rng(0)
    corrupted = 0
    for name in ("mano_hand_pose", "mano_global_orient", "mano_transl", "mano_betas", "mano_valid"):
        for chunk in (path / "frames.zarr" / name).rglob("c/**/*"):
            if chunk.is_file():
                chunk.write_bytes(rng.integers(0, 256, chunk.stat().st_size, dtype=np.uint8).tobytes())
                corrupted += 1
    assert corrupted >= 5
    result = train(_config(path, tmp_path / "est_run", mano_dir, hand_input="est"))
    assert result["step"] == 1 and all(math.isfinite(r["loss"]) for r in result["history"])
    (source,) = load_checkpoint(result["checkpoint"])["sources"]
    assert source["hand_input"] == "est"
    with pytest.raises(HopeError, match="mano_"):
        train(_config(path, tmp_path / "gt_run", mano_dir))


def test_a_missing_estimate_set_is_refused_before_training(estimated_store, mano_dir, tmp_path):
    path, _ = estimated_store
    out = tmp_path / "run"
    with pytest.raises(HopeError, match=r"store/frames.zarr: field 'hand_input' names estimate set 'hawor', "
                                        r"which this store lacks \(attached: est"):
        train(_config(path, out, mano_dir, hand_input="hawor"))
    assert not (out / "checkpoint_last.pt").exists()


@pytest.mark.attack("an estimate set with 3 more rows than the store has frames",
                    "refused before training, naming the array and both shapes")
def test_estimates_for_another_number_of_frames_are_refused(estimated_store, mano_dir, tmp_path):
    path, _ = estimated_store
    n = open_store(path).num_frames

    def add_bad(group, manifest):
        sub = group.require_group("estimates").create_group("longer")
        for name, width in (("mano_hand_pose", 45), ("mano_global_orient", 3), ("mano_transl", 3), ("mano_betas", 10)):
            sub.create_array(name, shape=(n + 3, width), dtype="float32")[:] = 0
        sub.create_array("mano_valid", shape=(n + 3,), dtype="bool")[:] = True
        return {"change": "test: estimates of another video"}

    republish(path, add_bad)
    assert isinstance(open_store(path).group["estimates/longer/mano_hand_pose"], zarr.Array)
    out = tmp_path / "run"
    with pytest.raises(HopeError, match=rf"estimates/longer/mano_hand_pose: has shape \({n + 3}, 45\), "
                                        rf"expected \({n}, 45\)"):
        train(_config(path, out, mano_dir, hand_input="longer"))
    assert not (out / "checkpoint_last.pt").exists()


def test_estimates_from_shards_are_refused_clearly(estimated_store, mano_dir, tmp_path):
    from hope_data.shards import pack_store

    path, _ = estimated_store
    pack_store(path, clip_len=10, stride=5, progress=False)
    cfg = _config(path, tmp_path / "run", mano_dir, hand_input="est", format="wds")
    with pytest.raises(HopeError, match="field 'hand_input' is 'est' but webdataset shards carry only the store's own"):
        build_datasets(cfg)

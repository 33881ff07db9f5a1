"""The weight-free stand-in backbone: its descriptors by hand, caching, resume, and training on it."""
from __future__ import annotations

import math
import shutil

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

import hope_model.backbone as backbone_module
from hope_data.store import open_store
from hope_model.backbone import STANDIN_ID, app, extract_features, standin_tokens
from hope_model.config import config_from_dict
from hope_model.data import StoreClips, decode_frames
from hope_model.train import load_checkpoint, train
from tests.hope_model.test_data import write_store

COLOUR_MEAN, HIST16, POSITION = slice(60, 63), slice(98, 106), slice(122, 128)


def _smooth_frame(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return cv2.resize(rng.integers(0, 256, (14, 14, 3), dtype=np.uint8), (224, 224), interpolation=cv2.INTER_CUBIC)


def test_identical_frames_give_identical_tokens_and_a_changed_patch_changes_only_its_own():
    frame = _smooth_frame(0)
    edited = frame.copy()
    edited[5 * 16 : 6 * 16, 7 * 16 : 8 * 16] = [200, 40, 40]  # patch (row 5, column 7)
    tokens = standin_tokens(np.stack([frame, frame.copy(), edited]))
    assert tokens.shape == (3, 196, 128) and tokens.dtype == np.float32
    np.testing.assert_array_equal(tokens[0], tokens[1])
    changed = {int(p) for p in np.flatnonzero((tokens[0] != tokens[2]).any(-1))}
    # The patch itself, and its 4 neighbours only through the gradient at their shared border pixels.
    assert 5 * 14 + 7 in changed and changed <= {5 * 14 + 7, 4 * 14 + 7, 6 * 14 + 7, 5 * 14 + 6, 5 * 14 + 8}
    assert (tokens[0, 5 * 14 + 7, COLOUR_MEAN] != tokens[2, 5 * 14 + 7, COLOUR_MEAN]).all()


def test_descriptors_equal_values_computed_by_hand():
    frame = _smooth_frame(1)
    frame[:, 100:] = frame[:, 100:] // 2  # nothing special: any content
    step = np.full((224, 224, 3), 40, np.uint8)
    step[:, 120:] = 220  # a vertical edge inside patch column 7 (x 112..127)
    tokens = standin_tokens(np.stack([frame, step]))
    lab = cv2.cvtColor(frame, cv2.COLOR_RGB2Lab).astype(np.float64)
    for row, col in ((0, 0), (3, 5), (13, 13)):
        mean = lab[16 * row : 16 * row + 16, 16 * col : 16 * col + 16].reshape(-1, 3).mean(0)
        np.testing.assert_allclose(tokens[0, row * 14 + col, COLOUR_MEAN], (mean - [0, 128, 128]) / [255, 128, 128],
                                   atol=1e-5)
        r, c = (row + 0.5) / 7 - 1, (col + 0.5) / 7 - 1
        np.testing.assert_allclose(tokens[0, row * 14 + col, POSITION],
                                   [r, c, math.sin(math.pi * r), math.cos(math.pi * r), math.sin(math.pi * c),
                                    math.cos(math.pi * c)], atol=1e-6)
    # A vertical edge has a purely horizontal gradient: all of it in orientation bin 0.
    for row in range(14):
        np.testing.assert_allclose(tokens[1, row * 14 + 7, HIST16], [1, 0, 0, 0, 0, 0, 0, 0], atol=1e-5)
        assert not tokens[1, row * 14 + 3, HIST16].any()  # flat patch: no gradient at all


def test_extract_caches_standin_tokens_recorded_as_a_standin(tmp_path):
    path = write_store(tmp_path / "store", [20, 12], seed=3)
    result = CliRunner().invoke(app, ["extract", str(path), "--backbone", STANDIN_ID])
    assert result.exit_code == 0, result.output
    store = open_store(path)
    cached = store.group[f"features/{STANDIN_ID}/patch_tokens"]
    assert cached.shape == (32, 196, 128) and cached.dtype == np.float16
    expected = standin_tokens(decode_frames(store.images(0, 32))).astype(np.float16)
    np.testing.assert_array_equal(cached[:], expected)
    for record in (store.group[f"features/{STANDIN_ID}"].attrs["hope_features"], store.manifest["features"][STANDIN_ID]):
        assert record["standin"] is True and record["backbone_id"] == STANDIN_ID and record["precision"] == "float16"
    info = StoreClips(path, backbone_id=STANDIN_ID).info
    assert (info.backbone_id, info.backbone_standin, info.feature_channels) == (STANDIN_ID, True, 128)
    assert not (path / ".features-staging").exists()


def test_extract_without_weights_for_dinov3_or_an_unknown_backbone_fails_clearly(tmp_path):
    path = write_store(tmp_path / "store", [12], seed=3)
    runner = CliRunner()
    no_weights = runner.invoke(app, ["extract", str(path)])
    assert no_weights.exit_code == 1 and "--weights: backbone 'dinov3-vitb16' needs its local weights folder" in no_weights.output
    unknown = runner.invoke(app, ["extract", str(path), "--backbone", "resnet"])
    assert unknown.exit_code == 1 and "unknown backbone 'resnet'" in unknown.output
    bad_precision = runner.invoke(app, ["extract", str(path), "--backbone", STANDIN_ID, "--precision", "int4"])
    assert bad_precision.exit_code == 1 and "--precision: expected one of float16, int8" in bad_precision.output
    assert not open_store(path).has_group(f"features/{STANDIN_ID}")


@pytest.mark.attack("feature extraction killed after its first chunk of 64 frames",
                    "the store keeps its manifest and no features; a rerun computes only the remaining frames")
def test_an_interrupted_extraction_leaves_the_store_whole_and_resumes(tmp_path, monkeypatch):
    path = write_store(tmp_path / "store", [90, 60], seed=4)
    clean = tmp_path / "clean"
    shutil.copytree(path, clean)
    seen = []
    real = backbone_module.standin_tokens

    def dies_after_one_chunk(images):
        if sum(seen) >= 64:
            raise KeyboardInterrupt
        seen.append(len(images))
        return real(images)

    monkeypatch.setattr(backbone_module, "standin_tokens", dies_after_one_chunk)
    with pytest.raises(KeyboardInterrupt):
        extract_features(path, backbone_id=STANDIN_ID, batch_size=16, progress=False)
    store = open_store(path)  # still complete: the manifest was never removed
    assert not store.has_group(f"features/{STANDIN_ID}") and sum(seen) == 64
    seen.clear()
    monkeypatch.setattr(backbone_module, "standin_tokens", lambda images: seen.append(len(images)) or real(images))
    extract_features(path, backbone_id=STANDIN_ID, batch_size=16, progress=False)
    assert sum(seen) == 150 - 64
    extract_features(clean, backbone_id=STANDIN_ID, progress=False)
    np.testing.assert_array_equal(open_store(path).group[f"features/{STANDIN_ID}/patch_tokens"][:],
                                  open_store(clean).group[f"features/{STANDIN_ID}/patch_tokens"][:])


def test_training_on_standin_features_records_the_standin(tmp_path, mano_dir):
    path = write_store(tmp_path / "store", [24, 16], seed=6)
    extract_features(path, backbone_id=STANDIN_ID, progress=False)
    cfg = config_from_dict({
        "model": {"dim": 16, "layers": 1, "heads": 2, "use_rgb": True, "patch_dim": 128, "max_frames": 10},
        "data": {"stores": [{"path": str(path)}], "backbone_id": STANDIN_ID, "mano_dir": str(mano_dir)},
        "train": {"batch_size": 2, "max_steps": 1, "out": str(tmp_path / "run"), "progress": False},
    })
    result = train(cfg)
    assert math.isfinite(result["history"][-1]["loss"])
    (source,) = load_checkpoint(result["checkpoint"])["sources"]
    assert (source["backbone_id"], source["backbone_standin"], source["feature_precision"]) == (STANDIN_ID, True, "float16")

"""The MOW fixture writer: the release's layout and types, and MOW's own pipeline rebuilding the world."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
import trimesh

from converters.synth_datasets import make_sequences
from converters.mow import synth as writer

KEYS = {"image_id", "obj_name", "obj_url", "hand_pose", "trans", "hand_R", "hand_t", "hand_s", "R", "t", "s", "state",
        "queue_id"}


@pytest.fixture(scope="module")
def written(tmp_path_factory, mano_dir):
    seqs = make_sequences("mow", 2, 1, 11, mano_dir, render=False, width=160, height=120)
    root = tmp_path_factory.mktemp("mow_w")
    records = writer.write(root, seqs, mano_dir=mano_dir, missing_object_model=True, malformed_rotation=True,
                           undecodable_image=True)
    return seqs, root, records, json.loads((root / "poses.json").read_text())


def test_layout_keys_and_types(written):
    seqs, root, records, entries = written
    assert [e["image_id"] for e in entries] == [r["image_id"] for r in records] and len(entries) == 5
    for n, (e, r) in enumerate(zip(entries, records)):
        assert set(e) == KEYS and e["state"] == "done"
        assert e["obj_url"].split("/")[-1] == f"{e['image_id']}.obj"
        assert all(isinstance(x, float) for k in ("hand_pose", "trans", "hand_t", "t") for x in e[k])
        assert (len(e["hand_pose"]), len(e["trans"]), len(e["hand_t"]), len(e["t"])) == (48, 3, 3, 3)
        assert len(e["hand_R"]) == 9 and len(e["R"]) == (8 if r["case"] == "malformed_rotation" else 9)
        assert isinstance(e["s"], float) and isinstance(e["hand_s"], int if n == 0 else float)
        if r["case"] != "malformed_rotation":
            for key in ("R", "hand_R"):
                m = np.reshape(e[key], (3, 3))
                np.testing.assert_allclose(m.T @ m, np.eye(3), atol=1e-9)
                assert np.linalg.det(m) > 0
        assert (root / "models" / f"{e['image_id']}.obj").is_file() == (r["case"] != "missing_object_model")
        img = cv2.imread(str(root / "images" / f"{e['image_id']}.jpg"))
        assert (img is None) == (r["case"] == "undecodable_image")
        if img is not None:
            assert img.shape == (120, 160, 3)
    split = np.load(root / "splits" / "mow_test.npy", allow_pickle=False)
    assert split.dtype.kind == "U" and set(split.tolist()) == {r["image_id"] for r in records if r["in_split"]}
    assert records[1]["image_id"] not in split.tolist()  # the last clean entry is left out


def test_mow_pipeline_rebuilds_the_scaled_camera_frame_world(written, mano_dir):
    from hope_data.mano import get_layer, load_mano_arrays

    seqs, root, records, entries = written
    mean = load_mano_arrays(mano_dir, "right").hands_mean
    layer = get_layer(mano_dir, "right")
    for e, r in zip(entries, records):
        if r["case"] in ("malformed_rotation", "missing_object_model"):
            continue
        seq = seqs[r["index"]]
        W = np.asarray(seq.cameras[0].world_to_cam)
        k = float(e["hand_s"])
        # object: neural_renderer normalisation, centring, y flip, then s * (v @ R + t)
        model = trimesh.load(root / "models" / f"{e['image_id']}.obj", process=False, force="mesh")
        v = np.asarray(model.vertices)
        lo, hi = v.min(0), v.max(0)
        v = (v - (lo + hi) / 2) * (2 / (hi - lo).max())
        v = (v - v.mean(0)) * [1, -1, 1]
        obj = e["s"] * (v @ np.reshape(e["R"], (3, 3)) + e["t"])
        P = W @ seq.parts[0].part_to_world[0]
        np.testing.assert_allclose(obj, k * (seq.parts[0].vertices @ P[:3, :3].T + P[:3, 3]), atol=1e-7)
        # hand: MOW's mean-relative pose is the world's absolute pose; zero-shape hand in the camera, x k
        np.testing.assert_allclose(np.asarray(e["hand_pose"][3:]) + mean, seq.hand.hand_pose[0], atol=1e-9)
        f = lambda a: torch.tensor(np.asarray(a, np.float64)[None], dtype=torch.float32)  # noqa: E731
        with torch.no_grad():
            world0 = layer(f(seq.hand.global_orient[0]), f(seq.hand.hand_pose[0]), f(np.zeros(10)),
                           f(seq.hand.transl[0])).vertices[0].double().numpy()
            mow0 = layer(f(e["hand_pose"][:3]), f(np.asarray(e["hand_pose"][3:]) + mean), f(np.zeros(10)),
                         f(e["trans"])).vertices[0].double().numpy()
        placed = k * (mow0 @ np.reshape(e["hand_R"], (3, 3)) + e["hand_t"])
        np.testing.assert_allclose(placed, k * (world0 @ W[:3, :3].T + W[:3, 3]), atol=2e-5 * k)
        # the record's expected contact is HACO's rule on these meshes
        d = trimesh.proximity.closest_point(trimesh.Trimesh(obj, model.faces, process=False), placed)[1]
        sure = np.abs(d - writer.THRESHOLD) > 1e-5
        np.testing.assert_array_equal(r["contact"][sure], (d < writer.THRESHOLD)[sure])
    assert {r["rotated_hand"] for r in records} == {True, False}


def test_flags_parse_for_hope_synth(written):
    from converters.synthesize import parse_writer_flags

    flags = parse_writer_flags(["--malformed-rotation", "--no-split-file", "--seed", "3"], writer.write)
    assert flags == {"malformed_rotation": True, "split_file": False, "seed": 3}


def test_images_are_rendered_with_mows_intrinsics(tmp_path, mano_dir):
    """MOW's renderer has one rule (focal = principal point x 2 = the longer side, on the image padded
    bottom/right to a square): a 160x120 image has fx = fy = 160 and (cx, cy) = (80, 80), not the
    image centre. The world renders MOW sequences with it, and the writer refuses any other camera."""
    seqs = make_sequences("mow", 2, 1, 3, mano_dir, render=False, width=160, height=120)
    for seq in seqs:
        np.testing.assert_allclose(seq.cameras[0].K, [[160, 0, 80], [0, 160, 80], [0, 0, 1]], atol=1e-9)
    from hope_data.synth.world import make_sequence

    centred = make_sequence("box", "wrap", 1, 3, mano_dir, render=False, width=160, height=120)
    assert centred.cameras[0].K[1, 2] == pytest.approx(60.0, abs=1.0)
    with pytest.raises(ValueError, match=r"camera intrinsics .* MOW's renderer has .*160x120"):
        writer.write(tmp_path / "bad", [centred], mano_dir=mano_dir)
    assert not (tmp_path / "bad" / "poses.json").exists()
    with pytest.raises(Exception, match="field 'camera_K'"):
        make_sequence("box", "wrap", 1, 3, mano_dir, render=False, camera_K=np.eye(2))

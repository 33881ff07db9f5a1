"""The DexYCB fixture writer produces the released layout with the real conventions."""
from __future__ import annotations

import warnings

import cv2
import numpy as np
import pytest
import yaml

from hope_data.synth.world import make_sequence
from converters.dexycb import synth as writer


@pytest.fixture(scope="module")
def written(tmp_path_factory, mano_dir):
    seq = make_sequence("sphere", "wrap", 4, 2, mano_dir, num_cameras=2, render=False)
    root = tmp_path_factory.mktemp("dexycb_w")
    return seq, root, writer.write(root, [seq], mano_dir=mano_dir, sentinel_frames=(1,))


def test_layout_and_meta(written):
    seq, root, records = written
    seq_dir = root / records[0]["unit"]
    assert seq_dir.parent.name == "20200709-subject-01" and len(seq_dir.name) == 15 and seq_dir.name[8] == "_"
    meta = yaml.safe_load((seq_dir / "meta.yml").read_text())
    assert set(meta) == {"serials", "num_frames", "ycb_ids", "ycb_grasp_ind", "mano_sides", "mano_calib", "extrinsics"}
    assert meta["serials"] == writer.SERIALS[:2] and meta["num_frames"] == 4 and meta["mano_sides"] == [seq.hand.side]
    grasped = meta["ycb_ids"][meta["ycb_grasp_ind"]]
    assert grasped != meta["ycb_grasp_ind"]
    for cid in meta["ycb_ids"]:
        assert (root / "models" / writer.CLASS_NAMES[cid] / "textured_simple.obj").is_file()
    betas = yaml.safe_load((root / "calibration" / f"mano_{meta['mano_calib'][0]}" / "mano.yml").read_text())["betas"]
    np.testing.assert_allclose(betas, seq.hand.betas)
    ext = yaml.safe_load((root / "calibration" / f"extrinsics_{meta['extrinsics']}" / "extrinsics.yml").read_text())
    np.testing.assert_allclose(np.reshape(ext["extrinsics"][ext["master"]], (3, 4)), np.eye(4)[:3], atol=1e-12)
    for s in meta["serials"]:
        color = yaml.safe_load((root / "calibration" / "intrinsics" / f"{s}_640x480.yml").read_text())["color"]
        assert set(color) >= {"fx", "fy", "ppx", "ppy"}
        img = cv2.imread(str(seq_dir / s / "color_000000.jpg"))
        assert img.shape == (480, 640, 3)


def test_labels_follow_the_dexycb_conventions(written, mano_dir):
    from hope_data.mano import load_mano_arrays

    seq, root, records = written
    seq_dir = root / records[0]["unit"]
    meta = yaml.safe_load((seq_dir / "meta.yml").read_text())
    arrays = load_mano_arrays(mano_dir, seq.hand.side)
    for c, serial in enumerate(meta["serials"]):
        W = np.asarray(seq.cameras[c].world_to_cam)
        for f in range(4):
            with np.load(seq_dir / serial / f"labels_{f:06d}.npz") as z:
                lab = {k: z[k] for k in z.files}
            assert {k: (v.dtype, v.shape) for k, v in lab.items()} == {
                "seg": (np.uint8, (480, 640)), "pose_y": (np.float32, (2, 3, 4)), "pose_m": (np.float32, (1, 51)),
                "joint_3d": (np.float32, (1, 21, 3)), "joint_2d": (np.float32, (1, 21, 2))}
            assert set(np.unique(lab["seg"])) <= {0, *meta["ycb_ids"], 255}
            # object pose: model frame -> this camera's frame, metres
            Rt = lab["pose_y"][meta["ycb_grasp_ind"]].astype(np.float64)
            T = W @ seq.parts[0].part_to_world[f]
            np.testing.assert_allclose(Rt, T[:3], atol=1e-6)
            if f == 1:  # the no-hand sentinel
                assert not lab["pose_m"].any() and (lab["joint_3d"] == -1).all() and (lab["joint_2d"] == -1).all()
                continue
            pm = lab["pose_m"][0].astype(np.float64)
            np.testing.assert_allclose(arrays.hands_mean + pm[3:48] @ arrays.hands_components, seq.hand.hand_pose[f],
                                       atol=2e-5)
            np.testing.assert_allclose(lab["joint_3d"][0], seq.hand.joints[f] @ W[:3, :3].T + W[:3, 3], atol=1e-6)
            K = seq.cameras[c].K
            p = lab["joint_3d"][0].astype(np.float64)
            np.testing.assert_allclose(lab["joint_2d"][0], (p[:, :2] / p[:, 2:]) @ K[:2, :2].T + K[:2, 2], atol=1e-3)


def test_pca_projection_is_exact_for_any_pose(mano_dir):
    from hope_data.mano import load_mano_arrays

    arrays = load_mano_arrays(mano_dir, "right")
    pose = np.random.default_rng(0).normal(0, 0.4, (5, 45))
    c = writer.pca_coefficients(pose, arrays)
    np.testing.assert_allclose(arrays.hands_mean + c @ arrays.hands_components, pose, atol=1e-10)


def test_intrinsics_are_per_serial(tmp_path, mano_dir):
    """One intrinsics file per serial: sequences made with CAMERA_FOVS_DEG share it (and it is the K that
    rendered each of them); a sequence whose camera has another K is refused, not written with a wrong one."""
    make = lambda seed, fovs: make_sequence("box", "wrap", 3, seed, mano_dir, num_cameras=2, render=False,  # noqa: E731
                                            camera_fovs=fovs)
    a, b = make(0, writer.CAMERA_FOVS_DEG), make(1, writer.CAMERA_FOVS_DEG)
    writer.write(tmp_path / "ok", [a, b], mano_dir=mano_dir)
    for c, serial in enumerate(writer.SERIALS[:2]):
        color = yaml.safe_load((tmp_path / "ok" / "calibration" / "intrinsics" / f"{serial}_640x480.yml").read_text())["color"]
        for seq in (a, b):
            fx = seq.cameras[c].K[0, 0] * writer.WIDTH / seq.cameras[c].width
            assert color["fx"] == pytest.approx(fx, rel=1e-9)
        # the field of view it was asked for: fx = (W / 2) / tan(fov / 2)
        assert color["fx"] == pytest.approx(writer.WIDTH / 2 / np.tan(np.radians(writer.CAMERA_FOVS_DEG[c]) / 2), rel=1e-3)
    with pytest.raises(ValueError, match="serial 836212060125's are"):
        writer.write(tmp_path / "bad", [a, make(2, (40.0, 41.0))], mano_dir=mano_dir)


def test_left_hands_are_written_for_dexycbs_left_model(tmp_path, mano_dir):
    """A left hand made with DexYCB's left model (manopth's, without the shapedirs fix) is written so
    that the labels' pose_m, expanded and posed with that model, is the world's hand in the camera;
    a left hand made with the fixed model is written with a warning."""
    import torch

    from hope_data.mano import get_layer, load_mano_arrays

    model = writer.left_model()
    assert model == "as-released"
    seq = make_sequence("cylinder", "wrap", 3, 5, mano_dir, side="left", num_cameras=2, render=False, left_model=model)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        records = writer.write(tmp_path / "ok", [seq], mano_dir=mano_dir)
    seq_dir = tmp_path / "ok" / records[0]["unit"]
    arrays = load_mano_arrays(mano_dir, "left", model)
    layer = get_layer(mano_dir, "left", left_model=model)
    betas = yaml.safe_load(next((tmp_path / "ok" / "calibration").glob("mano_*/mano.yml")).read_text())["betas"]
    for c, serial in enumerate(writer.SERIALS[:2]):
        W = np.asarray(seq.cameras[c].world_to_cam)
        with np.load(seq_dir / serial / "labels_000001.npz") as z:
            pm = z["pose_m"][0].astype(np.float64)
        t = lambda a: torch.as_tensor(np.asarray(a, np.float64)[None])  # noqa: E731
        with torch.no_grad():
            verts = layer(t(pm[:3]), t(arrays.hands_mean + pm[3:48] @ arrays.hands_components), t(betas),
                          t(pm[48:51])).vertices[0].double().numpy()
        np.testing.assert_allclose(verts, seq.hand.vertices[1] @ W[:3, :3].T + W[:3, 3], atol=2e-5)
    fixed = make_sequence("cylinder", "wrap", 3, 5, mano_dir, side="left", num_cameras=2, render=False,
                          left_model="fixed")
    with pytest.warns(UserWarning, match="not posed with DexYCB's 'as-released' left MANO model"):
        writer.write(tmp_path / "fixed", [fixed], mano_dir=mano_dir)

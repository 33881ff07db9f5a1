"""The ContactPose fixture writer: the release's layout and conventions (rotated images, sensor intrinsics, MANO
fits in the object frame, maps in metres over models in millimetres, "not seen" zeros), its awkward cases, and
`hope-synth contactpose` end to end (registered here by monkeypatching the registry)."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from converters.contactpose import release as cp
from converters.contactpose import synth as writer
from hope_data.synth.world import make_sequence


@pytest.fixture(scope="module")
def written(tmp_path_factory, mano_dir):
    seq = make_sequence("cylinder", "wrap", 16, 4, mano_dir, num_cameras=3, render=False, width=160, height=90)
    root = tmp_path_factory.mktemp("contactpose_w")
    records = writer.write(root, [seq], mano_dir=mano_dir, mismatched_contact_map=True, null_mano_row=True,
                           missing_camera=True)
    return seq, root, records


def _pose(d) -> np.ndarray:
    w, x, y, z = d["rotation"]
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
    T[:3, 3] = d["translation"]
    return T


def test_layout_and_special_folders(written):
    seq, root, records = written
    r = records[0]
    grasp = root / cp.GRASPS_DIR / r["unit"]
    assert r["unit"] == "full1_use/apple" and [x["case"] for x in records] == ["", *writer.AWKWARD_CASES]
    for name in ("annotations.json", "mano_fits_15.json", "mano_fits_45.json", "apple.ply"):
        assert (grasp / name).is_file()
    for special in cp.SPECIAL_FOLDERS:
        assert [p.name for p in (grasp.parent / special).iterdir()] == ["annotations.json"]  # no map, no images
    for camera in cp.CAMERAS:
        pngs = sorted((grasp / "images_full" / camera / "color").glob("*.png"))
        dropped = r["dropped"].get(camera, [])
        assert [p.name for p in pngs] == [f"frame{k:03d}.png" for k in range(r["num_frames"]) if k not in dropped]
        img = cv2.imread(str(pngs[0]))
        assert (img.shape[1], img.shape[0]) == ((540, 960) if camera != "kinect2_middle" else (960, 540))


def test_images_are_rotated_as_get_A_says(written):
    """The sensor image's left third is tinted; get_A sends sensor-left to the top (left camera: v' = u), the bottom
    (right camera: v' = W - u) and the right (middle camera: u' = W - u) of the stored image."""
    seq, root, records = written
    grasp = root / cp.GRASPS_DIR / records[0]["unit"] / "images_full"
    tint = np.array([60, 90, 120])
    where = {"kinect2_left": lambda im: im[:100], "kinect2_right": lambda im: im[-100:],
             "kinect2_middle": lambda im: im[:, -100:]}
    for camera, part in where.items():
        img = cv2.imread(str(grasp / camera / "color" / "frame001.png")).astype(int)
        assert np.abs(part(img) - tint).max() <= 2, camera


def test_annotations_follow_the_release_conventions(written):
    seq, root, records = written
    r = records[0]
    ann = json.loads((root / cp.GRASPS_DIR / r["unit"] / "annotations.json").read_text())
    assert set(ann) == {"frames", "cameras", "hands"} and len(ann["frames"]) == r["num_frames"] >= 3
    assert ann["frames"][r["null_frame"]] is None
    assert [h["valid"] for h in ann["hands"]] == [seq.hand.side == "left", seq.hand.side == "right"]
    part = seq.parts[0]
    for c, camera in enumerate(cp.CAMERAS):
        cam = ann["cameras"][camera]
        assert cam["valid"] and set(cam["K"]) >= {"fx", "fy", "cx", "cy"}
        assert cam["K"]["fx"] == pytest.approx(seq.cameras[c].K[0, 0] * 960 / 160)
        wTc = _pose(cam["wTc"])
        for k, wf in enumerate(r["world_frames"]):
            if k == r["null_frame"]:
                continue
            cTo = np.linalg.inv(_pose(ann["frames"][k]["oTw"]) @ wTc)  # dataset.py
            np.testing.assert_allclose(cTo, np.asarray(seq.cameras[c].world_to_cam) @ part.part_to_world[wf], atol=1e-9)
    joints = np.asarray(ann["hands"][cp.HANDS.index(seq.hand.side)]["joints"])
    P = part.part_to_world[r["world_frames"][0]]
    np.testing.assert_allclose(joints @ P[:3, :3].T + P[:3, 3], seq.hand.joints[r["world_frames"][0]], atol=1e-6)


def test_hold_frames_keep_the_hand_rigid_on_the_object(written):
    seq, _, records = written
    frames = records[0]["world_frames"]
    local = [(seq.hand.vertices[f] - seq.parts[0].part_to_world[f][:3, 3]) @ seq.parts[0].part_to_world[f][:3, :3]
             for f in frames]
    assert max(np.abs(v - local[0]).max() for v in local) < 1e-6
    np.testing.assert_allclose(local[len(local) // 2], records[0]["hand_object_vertices"], atol=1e-9)


def test_mano_fits_rebuild_the_world_hand_through_the_pca_layer(written, mano_dir):
    """An independent posing: the MANO layer's own PCA (mean added), zero translation, then inv(mTc)."""
    from hope_data.mano import ManoLayer, load_mano_arrays

    seq, root, records = written
    r = records[0]
    h = cp.HANDS.index(r["side"])
    arrays = load_mano_arrays(mano_dir, r["side"], "as-released")
    for n in (45, 15):
        rows = json.loads((root / cp.GRASPS_DIR / r["unit"] / f"mano_fits_{n}.json").read_text())
        other = rows[1 - h]
        assert other["valid"] is False and len(rows) == 2
        row = rows[h]
        assert row["valid"] and len(row["pose"]) == 3 + n and len(row["betas"]) == 10
        pose = np.asarray(row["pose"])
        if n == 15:  # the least-squares projection: the residual is orthogonal to the 15 components
            rel = seq.hand.hand_pose[r["world_frames"][len(r["world_frames"]) // 2]] - arrays.hands_mean
            resid = rel - pose[3:] @ arrays.hands_components[:15]
            np.testing.assert_allclose(arrays.hands_components[:15] @ resid, 0, atol=1e-8)
            continue
        layer = ManoLayer(arrays, use_pca=True, num_pca_comps=45, flat_hand_mean=False).double()
        t = lambda a: torch.as_tensor(np.asarray(a, np.float64)[None])  # noqa: E731
        with torch.no_grad():
            v = layer(t(pose[:3]), t(pose[3:]), t(row["betas"]), t(np.zeros(3))).vertices[0].numpy()
        hTm = np.linalg.inv(_pose(row["mTc"]))
        np.testing.assert_allclose(v @ hTm[:3, :3].T + hTm[:3, 3], r["hand_object_vertices"], atol=3e-5)
        assert not np.allclose(hTm[:3, :3], np.eye(3), atol=0.05)  # a real rotation is exercised


def test_contact_map_in_metres_over_a_model_in_millimetres(written):
    seq, root, records = written
    r = records[0]
    cmap = trimesh.load(root / cp.GRASPS_DIR / r["unit"] / "apple.ply", process=False)
    model = trimesh.load(root / cp.OBJECT_MODELS_DIR / "apple.ply", process=False)
    np.testing.assert_allclose(np.asarray(model.vertices) / 1000.0, cmap.vertices, atol=1e-6)
    data = cmap.metadata["_ply_raw"]["vertex"]["data"]
    assert data["red"].dtype == np.uint8
    assert (data["red"] == data["green"]).all() and (data["red"] == data["blue"]).all()
    d = trimesh.proximity.closest_point(trimesh.Trimesh(seq.parts[0].vertices, seq.parts[0].faces, process=False),
                                        np.asarray(cmap.vertices))[1]
    assert d.max() < 1e-6  # the same surface, subdivided
    zero = data["red"] == 0
    near = np.linalg.norm(cmap.vertices[:, None] - r["hand_object_vertices"][None], axis=-1).min(1)
    assert zero.any() and near[zero].min() < 0.003  # "not seen" next to the hand
    assert data["red"][near < 0.001].max() > 200 and np.median(data["red"][near > 0.03]) < 30


def test_awkward_copies(written):
    seq, root, records = written
    by = {r["case"]: r for r in records}
    mism = trimesh.load(root / cp.GRASPS_DIR / by["mismatched_contact_map"]["unit"] / "apple.ply", process=False)
    model = trimesh.load(root / cp.OBJECT_MODELS_DIR / "apple.ply", process=False)
    assert len(mism.vertices) == len(model.vertices) - 1
    rows = json.loads((root / cp.GRASPS_DIR / by["null_mano_row"]["unit"] / "mano_fits_15.json").read_text())
    assert rows[cp.HANDS.index(seq.hand.side)] is None
    miss = root / cp.GRASPS_DIR / by["missing_camera"]["unit"]
    ann = json.loads((miss / "annotations.json").read_text())
    assert ann["cameras"]["kinect2_left"]["valid"] and not (miss / "images_full" / "kinect2_left").exists()


def test_splits_are_assigned_as_the_release_states_them():
    grasps, got = writer.assign_grasps(["train", "val", "test", "test", "test", "test"])
    assert got == ["train", "train", "test", "test", "test", "train"]
    assert [g[2] for g in grasps[2:5]] == ["mug", "pan", "wine_glass"] and all(g[0] % 10 == 5 for g in grasps[2:5])
    for (p, _, o), s in zip(grasps, got):
        assert cp.official_split("objects", p, o) == cp.official_split("participants", p, o) == s


@pytest.fixture
def registered(monkeypatch):
    from converters import registry, synth_datasets

    names = registry.NAMES + ("contactpose",)
    monkeypatch.setattr(registry, "NAMES", names)
    monkeypatch.setattr(synth_datasets, "NAMES", names)


def test_hope_synth_then_convert_validate_and_attach(registered, mano_dir, tmp_path):
    import typer
    from typer.testing import CliRunner

    from converters.attach import attach_mano
    from converters.contactpose import convert
    from converters.synthesize import app as synth_app
    from hope_data.store import open_store
    from hope_data.validate import validate_store

    raw = tmp_path / "raw"
    runner = CliRunner()
    got = runner.invoke(synth_app, ["contactpose", str(raw), "--sequences", "3", "--frames", "12", "--width", "160",
                                    "--height", "90", "--mano-dir", str(mano_dir)])
    assert got.exit_code == 0, got.output
    line = next(x.strip() for x in got.output.splitlines() if x.strip().startswith("hope-convert contactpose"))
    argv = line.split()[2:]
    assert "--mano-fits" in argv and argv[argv.index("--mano-fits") + 1] == "45"
    store = tmp_path / "store"
    argv[argv.index("stores/raw") if "stores/raw" in argv else 1] = str(store)
    app = typer.Typer()
    app.command("contactpose")(convert.command)  # the CLI as hope-convert registers it
    app.command("noop")(lambda: None)
    done = runner.invoke(app, ["contactpose", *argv])
    assert done.exit_code == 0, done.output
    assert validate_store(store) == []
    s = open_store(store)
    assert {t.split for t in s.tracks} <= {"train", "test"} and len({t.sequence for t in s.tracks}) == 3
    attach_mano(store, raw / "estimates", "hope", "hope", mano_dir=mano_dir)
    s = open_store(store)
    right = [t for t in s.tracks if t.side == "right"]
    assert right  # estimates are for the "fixed" left model: only right hands compare as they are
    for t in right:
        sl = slice(t.start, t.start + t.length)
        ok = s.read("mano_valid")[sl]
        for field in ("mano_global_orient", "mano_transl", "mano_hand_pose"):
            est = s.group["estimates/hope/" + field][sl]
            np.testing.assert_allclose(est[ok], s.read(field)[sl][ok], atol=2e-4)

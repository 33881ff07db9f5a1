"""The ARCTIC fixture writer produces the released layout with the real conventions."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import trimesh

from hope_data.safe_pickle import load_saved_dict
from hope_data.synth.world import make_sequence
from converters.arctic import synth as writer

N, IOI = 5, 4


@pytest.fixture(scope="module")
def written(tmp_path_factory, mano_dir):
    seq = make_sequence("articulated_box", "fingertip_press", N, 7, mano_dir, num_cameras=2,
                        camera_style="ego+orbit", render=False)
    root = tmp_path_factory.mktemp("arctic_w")
    return seq, root / "arctic_data" / "data", writer.write(root, [seq], mano_dir=mano_dir, ioi_offset=IOI,
                                                            shape_per_frame=True)


def test_raw_seqs_hold_the_real_keys_and_units(written, mano_dir):
    from hope_data.mano import load_mano_arrays

    seq, data, records = written
    sid, name = records[0]["unit"].split("/")
    mano = load_saved_dict(data / "raw_seqs" / sid / f"{name}.mano.npy")
    for side in ("right", "left"):
        d = mano[side]
        assert {k: d[k].shape for k in d} == {"rot": (N, 3), "pose": (N, 45), "trans": (N, 3), "shape": (N, 10),
                                               "fitting_err": (N,)}
    mean = load_mano_arrays(mano_dir, seq.hand.side).hands_mean
    np.testing.assert_allclose(mano[seq.hand.side]["pose"] + mean, seq.hand.hand_pose)  # mean-relative
    np.testing.assert_allclose(mano[seq.hand.side]["trans"], seq.hand.transl)  # metres
    obj = np.load(data / "raw_seqs" / sid / f"{name}.object.npy", allow_pickle=False)
    assert obj.shape == (N, 7)
    np.testing.assert_allclose(obj[:, 4:7], seq.parts[0].part_to_world[:, :3, 3] * 1000)  # millimetres
    np.testing.assert_allclose(obj[:, 0], seq.articulation)
    ego = load_saved_dict(data / "raw_seqs" / sid / f"{name}.egocam.dist.npy")
    assert ego["R_k_cam_np"].shape == (N, 3, 3) and ego["T_k_cam_np"].shape == (N, 3, 1)
    # the real file's marker names: a plain list of str beside the numeric arrays (read by pickle
    # itself, here as the oracle: we wrote this file)
    raw = np.load(data / "raw_seqs" / sid / f"{name}.egocam.dist.npy", allow_pickle=True).item()
    assert type(raw["ego_markers.label"]) is list and all(type(x) is str for x in raw["ego_markers.label"])
    assert ego["ego_markers.label"] == list(writer.EGO_MARKERS)
    assert ego["ego_markers.ref"].shape == (len(writer.EGO_MARKERS), 3)


def test_meta_templates_images_and_splits(written):
    seq, data, records = written
    sid, name = records[0]["unit"].split("/")
    misc = json.loads((data / "meta" / "misc.json").read_text())[sid]
    assert misc["ioi_offset"] == IOI != 0
    assert np.shape(misc["world2cam"]) == (8, 4, 4) and np.shape(misc["intris_mat"]) == (8, 3, 3)
    assert len(misc["image_size"]) == 9
    np.testing.assert_allclose(misc["world2cam"][0], seq.cameras[1].world_to_cam)
    tdir = data / "meta" / "object_vtemplates" / name.split("_")[0]
    mesh = trimesh.load(tdir / "mesh.obj", process=False, force="mesh")
    parts = np.asarray(json.loads((tdir / "parts.json").read_text()))
    assert parts.shape == (len(mesh.vertices),) and set(parts) == {0, 1}
    names = [p.name for p in seq.parts]
    np.testing.assert_allclose(mesh.vertices[parts == 0] / 1000, seq.parts[names.index("top")].vertices, atol=1e-6)
    np.testing.assert_allclose(mesh.vertices[parts == 1] / 1000, seq.parts[names.index("bottom")].vertices, atol=1e-6)
    for view in ("0", "1"):
        numbers = sorted(int(p.stem) for p in (data / "images" / sid / name / view).glob("*.jpg"))
        assert numbers == list(range(IOI - 2, N + IOI))  # two images before the first annotation row
    for protocol in ("p1", "p2"):
        lists = json.loads((data / "splits_json" / f"protocol_{protocol}.json").read_text())
        assert lists["train"] == [records[0]["unit"]] and lists["val"] == [] and lists["test"] == []


def test_a_subjects_sequences_share_its_allocentric_rig(tmp_path, mano_dir, monkeypatch):
    """misc.json holds one allocentric rig per subject: two sequences of one subject must have been made
    with one rig_seed (then misc.json holds the cameras that took both), else the writer refuses."""
    monkeypatch.setattr(writer, "SUBJECTS", ["s01"])  # every sequence is subject s01
    make = lambda seed, rig: make_sequence("articulated_box", "fingertip_press", 3, seed, mano_dir,  # noqa: E731
                                           num_cameras=2, camera_style="ego+orbit", render=False, rig_seed=rig)
    a, b = make(1, 0), make(2, 0)
    assert not np.allclose(a.cameras[0].world_to_cam, b.cameras[0].world_to_cam)  # the head camera is per sequence
    np.testing.assert_array_equal(a.cameras[1].world_to_cam, b.cameras[1].world_to_cam)
    records = writer.write(tmp_path / "ok", [a, b], mano_dir=mano_dir)
    assert [r["unit"].split("/")[0] for r in records] == ["s01", "s01"]
    misc = json.loads((tmp_path / "ok" / "arctic_data" / "data" / "meta" / "misc.json").read_text())["s01"]
    np.testing.assert_allclose(misc["world2cam"][0], b.cameras[1].world_to_cam)
    np.testing.assert_allclose(misc["intris_mat"][0], b.cameras[1].K)
    with pytest.raises(ValueError, match="allocentric cameras differ from subject s01's"):
        writer.write(tmp_path / "bad", [a, make(3, 1)], mano_dir=mano_dir)
    with pytest.raises(ValueError, match="allocentric cameras differ"):  # drawn per sequence: never one rig
        writer.write(tmp_path / "bad2", [make(4, None), make(5, None)], mano_dir=mano_dir)


def test_an_objects_sequences_share_its_template(tmp_path, mano_dir):
    """One template per object: with object_seed=object_index(i) the 12th sequence presses the same box as
    the 1st (and (subject, object) pairs stay distinct); another shape under one object name is refused."""
    n = len(writer.OBJECTS) + 1
    seqs = [make_sequence("articulated_box", "fingertip_press", 2, seed, mano_dir, num_cameras=1, camera_style="ego",
                          render=False, object_seed=writer.object_index(seed)) for seed in range(n)]
    records = writer.write(tmp_path / "ok", seqs, mano_dir=mano_dir)
    assert records[-1]["object"] == records[0]["object"] == writer.OBJECTS[0]
    assert len({r["unit"] for r in records}) == n
    np.testing.assert_array_equal(writer.object_arrays(seqs[-1])[1], writer.object_arrays(seqs[0])[1])
    mesh = trimesh.load(tmp_path / "ok" / "arctic_data" / "data" / "meta" / "object_vtemplates" / writer.OBJECTS[0] / "mesh.obj",
                        process=False)
    np.testing.assert_allclose(mesh.vertices, writer.object_arrays(seqs[0])[1] * 1000.0, atol=1e-3)  # mm
    assert not np.allclose(seqs[-1].hand.transl, seqs[0].hand.transl)  # a different press on the same box
    seqs[-1] = make_sequence("articulated_box", "fingertip_press", 2, n, mano_dir, num_cameras=1, camera_style="ego",
                             render=False, object_seed=99)
    with pytest.raises(ValueError, match="object 'box' has another shape"):
        writer.write(tmp_path / "bad", seqs, mano_dir=mano_dir)


# ---------------------------------------------------------------------------------------------- egocentric lens

def _dot_jpeg(width, height, centres, sigma=2.0):
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    img = sum(np.exp(-((u - cx) ** 2 + (v - cy) ** 2) / (2 * sigma ** 2)) for cx, cy in centres)
    img = np.clip(255 * img, 0, 255).astype(np.uint8)
    return cv2.imencode(".jpg", np.repeat(img[..., None], 3, axis=2), [cv2.IMWRITE_JPEG_QUALITY, 98])[1].tobytes()


def _centroids(jpeg):
    gray = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE).astype(np.float64)
    n, labels = cv2.connectedComponents((gray > 40).astype(np.uint8))
    v, u = np.mgrid[0:gray.shape[0], 0:gray.shape[1]]
    return np.array([[np.average(u[labels == k], weights=gray[labels == k]),
                      np.average(v[labels == k], weights=gray[labels == k])] for k in range(1, n)])


def test_egocam_dist8_is_a_real_wide_lens(written):
    _, data, records = written
    sid, name = records[0]["unit"].split("/")
    dist8 = load_saved_dict(data / "raw_seqs" / sid / f"{name}.egocam.dist.npy")["dist8"]
    assert dist8.shape == (8,) and np.isfinite(dist8).all()
    k1, k2, p1, p2 = dist8[:4]
    assert -0.3 <= k1 <= -0.1 and 0 < abs(p1) < 1e-2 and 0 < abs(p2) < 1e-2  # barrel, a little tangential
    np.testing.assert_array_equal(dist8, writer.EGO_DIST8)


@pytest.fixture(scope="module")
def lens(tmp_path_factory, mano_dir):
    """A sequence whose pinhole 'renders' show dots at the pinhole projection of known camera-frame points."""
    W, H = 200, 150
    seq = make_sequence("articulated_box", "fingertip_press", 2, 7, mano_dir, num_cameras=2, camera_style="ego+orbit",
                        width=W, height=H, render=False)
    K = np.asarray(seq.cameras[0].K, np.float64)
    X = np.array([[0.0, 0.0, 1.0], [0.45, 0.3, 1.0], [-0.5, -0.33, 1.0], [0.5, -0.35, 1.0], [-0.3, 0.35, 1.0]])
    pinhole = X[:, :2] @ K[:2, :2].T + K[:2, 2]
    for cam in seq.cameras:
        cam.images = [_dot_jpeg(W, H, pinhole)] * seq.num_frames
    return seq, X, K, tmp_path_factory.mktemp("arctic_lens")


def test_egocentric_frames_are_the_render_seen_through_the_lens(lens):
    """A camera-frame point drawn at its pinhole pixel lands at cv2.projectPoints(X, K, dist8) in the raw
    frame (the writer inverts the lens with cv2.undistortPoints: the check goes the other way)."""
    seq, X, K, tmp = lens
    records = writer.write(tmp / "d", [seq], ioi_offset=IOI, images_before=0)
    folder = tmp / "d/arctic_data/data/images" / records[0]["unit"]
    want = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K, np.asarray(writer.EGO_DIST8))[0][:, 0]
    got = _centroids((folder / "0" / f"{IOI:05d}.jpg").read_bytes())
    assert len(got) == len(X)
    err = np.array([np.linalg.norm(got - w, axis=1).min() for w in want])
    assert err.max() < 0.3, err
    pinhole = X[:, :2] @ K[:2, :2].T + K[:2, 2]
    assert np.linalg.norm(want - pinhole, axis=1).max() > 4.0  # the lens moves them by pixels
    assert (folder / "1" / f"{IOI:05d}.jpg").read_bytes() == seq.cameras[1].images[0]  # allocentric: as rendered


def test_a_pinhole_egocam_writes_the_render_unchanged(lens):
    seq, _, _, tmp = lens
    records = writer.write(tmp / "z", [seq], ioi_offset=IOI, images_before=0, ego_dist8=np.zeros(8))
    sid, name = records[0]["unit"].split("/")
    data = tmp / "z/arctic_data/data"
    assert not load_saved_dict(data / "raw_seqs" / sid / f"{name}.egocam.dist.npy")["dist8"].any()
    assert (data / "images" / sid / name / "0" / f"{IOI:05d}.jpg").read_bytes() == seq.cameras[0].images[0]


def test_cropped_images_are_arctics_resizes(lens):
    seq, X, K, tmp = lens
    records = writer.write(tmp / "c", [seq], ioi_offset=IOI, images_before=0, cropped_images=True)
    data = tmp / "c/arctic_data/data"
    unit = records[0]["unit"]
    for view, size in (("0", (int(200 * 0.3), int(150 * 0.3))), ("1", (1000, 1000))):
        full = sorted(p.name for p in (data / "images" / unit / view).glob("*.jpg"))
        assert sorted(p.name for p in (data / "cropped_images" / unit / view).glob("*.jpg")) == full
        img = cv2.imdecode(np.frombuffer((data / "cropped_images" / unit / view / full[0]).read_bytes(), np.uint8),
                           cv2.IMREAD_COLOR)
        assert (img.shape[1], img.shape[0]) == size
    # the egocentric crop is the whole distorted frame resized: dots at s (p + 0.5) - 0.5
    s = int(200 * 0.3) / 200
    want = s * (cv2.projectPoints(X, np.zeros(3), np.zeros(3), K, np.asarray(writer.EGO_DIST8))[0][:, 0] + 0.5) - 0.5
    got = _centroids((data / "cropped_images" / unit / "0" / f"{IOI:05d}.jpg").read_bytes())
    assert len(got) == len(X)
    assert max(np.linalg.norm(got - w, axis=1).min() for w in want) < 0.3


def test_left_hands_are_written_for_arctics_left_model(tmp_path, mano_dir):
    from converters.arctic.convert import LEFT_MODEL

    assert writer.left_model() == LEFT_MODEL == "as-released"  # the world's plan and the converter agree
    make = lambda model: make_sequence("articulated_box", "palm_press", 2, 4, mano_dir, num_cameras=1,  # noqa: E731
                                       camera_style="ego", two_hands=True, render=False, left_model=model)
    with pytest.warns(UserWarning, match="not posed with ARCTIC's 'as-released' left MANO model"):
        writer.write(tmp_path / "fixed", [make("fixed")], mano_dir=mano_dir)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        writer.write(tmp_path / "released", [make(LEFT_MODEL)], mano_dir=mano_dir)

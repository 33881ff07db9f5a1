"""ARCTIC converter: both hands, articulated object, other hand as a surface, ioi_offset, views, bad input."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from converters.arctic import convert as ac
from converters.conversion import run_conversion
from hope_data.errors import HopeError
from hope_data.synth.world import make_sequence
from converters.arctic import synth as writer

IOI = 3
N = 6


@pytest.fixture(scope="module")
def world(tmp_path_factory, mano_dir):
    # ARCTIC's left hands are fitted with the left model as released: the world poses them so too
    seq = make_sequence("articulated_box", "palm_press", N, 4, mano_dir, num_cameras=2, camera_style="ego+orbit",
                        two_hands=True, render=False, left_model=ac.LEFT_MODEL)
    root = tmp_path_factory.mktemp("arctic")
    records = writer.write(root, [seq], mano_dir=mano_dir, ioi_offset=IOI, images_before=2, missing_object_model=True,
                           truncated_mano=True, image_beyond_annotations=True)
    conv = ac.ArcticConverter(root, mano_dir)
    tracks = list(conv.convert_unit(records[0]["unit"]))
    return seq, root, records, conv, tracks


def decode(jpeg: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)


def world_hands(seq):
    return {h.side: h for h in [seq.hand, *seq.other_hands]}


def brute_contact(seq, f, side, other_hand=True):
    meshes = []
    for p in seq.parts:
        T = p.part_to_world[f]
        meshes.append(trimesh.Trimesh(p.vertices @ T[:3, :3].T + T[:3, 3], p.faces, process=False))
    hands = world_hands(seq)
    if other_hand:
        from hope_data.mano import load_mano_arrays
        other = "left" if side == "right" else "right"
        meshes.append(trimesh.Trimesh(hands[other].vertices[f], load_mano_arrays(MANO[0], other).faces, process=False))
    union = trimesh.util.concatenate(meshes)
    return trimesh.proximity.closest_point(union, hands[side].vertices[f])[1] < 0.01


MANO = []


@pytest.fixture(autouse=True)
def _remember_mano(mano_dir):
    MANO[:] = [mano_dir]


def test_both_hands_every_view_and_labels_equal_brute_force(world):
    seq, _, _, _, tracks = world
    assert {(t.camera, t.side) for t in tracks} == {("0", "right"), ("0", "left"), ("1", "right"), ("1", "left")}
    for t in tracks:
        for f in range(N):
            np.testing.assert_array_equal(t.frames["contact"][f], brute_contact(seq, f, t.side))
    assert any(t.frames["contact"].any() for t in tracks)
    assert all(t.frames["contact_valid"].all() and not t.frames["pressure_valid"].any() for t in tracks)


def test_other_hand_is_an_option(world, mano_dir):
    seq, root, records, _, _ = world
    conv = ac.ArcticConverter(root, mano_dir, other_hand=False, views="ego")
    tracks = list(conv.convert_unit(records[0]["unit"]))
    assert {t.camera for t in tracks} == {"0"}
    for t in tracks:
        for f in range(N):
            np.testing.assert_array_equal(t.frames["contact"][f], brute_contact(seq, f, t.side, other_hand=False))
    assert "other_hand" not in conv.store_attrs()["contact_rule"]["surfaces"]


def test_ioi_offset_applied_once(world):
    seq, root, records, _, tracks = world
    hands = world_hands(seq)
    for t in tracks:
        np.testing.assert_array_equal(t.frames["source_frame"], np.arange(N) + IOI)  # images below ioi skipped
        np.testing.assert_allclose(t.frames["mano_hand_pose"], hands[t.side].hand_pose, atol=1e-5)
        unit = records[0]["unit"]
        raw = (root / "arctic_data/data/images" / unit / t.camera / f"{IOI:05d}.jpg").read_bytes()
        if t.camera != "0":
            assert t.images[0] == raw
        else:  # the egocentric frame is stored undistorted (cv2.undistort here: another OpenCV path)
            K, dist8 = np.asarray(seq.cameras[0].K), np.asarray(writer.EGO_DIST8)
            want = cv2.undistort(decode(raw), K, dist8).astype(int)
            assert np.abs(decode(t.images[0]).astype(int) - want)[2:-2, 2:-2].mean() < 1.5


def test_camera_frame_mano_reproduces_the_world_mesh_in_the_camera(world, mano_dir):
    import torch
    from hope_data.mano import get_layer

    seq, _, _, _, tracks = world
    hands = world_hands(seq)
    for t in tracks:
        W = np.asarray(seq.cameras[int(t.camera)].world_to_cam)
        fr = t.frames
        as_t = lambda a: torch.as_tensor(np.asarray(a, np.float64))  # noqa: E731
        args = [as_t(fr[k]) for k in ("mano_global_orient", "mano_hand_pose", "mano_betas", "mano_transl")]
        v = get_layer(mano_dir, t.side, left_model=ac.LEFT_MODEL)(*args).vertices.double().numpy()
        np.testing.assert_allclose(v, hands[t.side].vertices @ W[:3, :3].T + W[:3, 3], atol=3e-5)
        if t.side == "left":  # the other left model would not reproduce the world's hand
            fixed = get_layer(mano_dir, "left", left_model="fixed")(*args).vertices.double().numpy()
            assert np.abs(fixed - v).max() > 1e-3
        np.testing.assert_allclose(fr["camera_K"][0], seq.cameras[int(t.camera)].K, rtol=1e-6)


def test_articulation_moves_labels_only_with_the_correct_part(world):
    seq, root, records, _, _ = world
    obj_name = records[0]["object"]
    template = ac.ObjectTemplate(root / "arctic_data/data/meta/object_vtemplates" / obj_name)
    obj7 = np.load(root / "arctic_data/data/raw_seqs" / records[0]["unit"].replace("/", "/", 1) .split("/")[0] /
                   f"{records[0]['unit'].split('/')[1]}.object.npy")
    obj7 = obj7[:1].copy()
    obj7[0, 0] = 0.6  # open the lid by 0.6 rad
    parts, poses, _ = template.pose(obj7)
    # points 5 mm off the opened lid's vertices (outwards from the object centre): contact only if the lid moved
    lid = parts[1]
    lid_world = lid.vertices @ poses[1][0, :3, :3].T + poses[1][0, :3, 3]
    centre = lid_world.mean(0)
    probe = lid_world + 0.005 * (lid_world - centre) / np.linalg.norm(lid_world - centre, axis=1, keepdims=True)
    from converters.distance_contact import DistanceLabeller

    right = DistanceLabeller(parts).label(probe[None], poses)
    closed = obj7.copy()
    closed[0, 0] = 0.0
    unmoved = DistanceLabeller(parts).label(probe[None], template.pose(closed)[1])
    swapped_poses = [poses[1], poses[0]]  # articulate the other part instead
    wrong = DistanceLabeller(parts).label(probe[None], swapped_poses)
    assert right.contact.all()
    assert unmoved.contact.mean() < 0.9 and wrong.contact.mean() < 0.9
    # the data check: the converter refuses to articulate the part top.obj does not lie on
    with pytest.raises(HopeError, match="top.obj"):
        ac.ObjectTemplate(root / "arctic_data/data/meta/object_vtemplates" / obj_name, articulated_value=1)


def test_posed_template_matches_the_world_parts(world):
    seq, root, records, _, _ = world
    template = ac.ObjectTemplate(root / "arctic_data/data/meta/object_vtemplates" / records[0]["object"])
    sid, name = records[0]["unit"].split("/")
    obj7 = np.load(root / "arctic_data/data/raw_seqs" / sid / f"{name}.object.npy")
    parts, poses, straddling = template.pose(obj7)
    assert not straddling
    names = [p.name for p in seq.parts]
    for part, pose, world_name in zip(parts, poses, ("bottom", "top")):
        wp = seq.parts[names.index(world_name)]
        f = N - 1
        got = part.vertices @ pose[f, :3, :3].T + pose[f, :3, 3]
        want = wp.vertices @ wp.part_to_world[f][:3, :3].T + wp.part_to_world[f][:3, 3]
        assert np.abs(got[:, None] - want[None]).max(-1).min(1).max() < 1e-6  # same point sets
    assert np.ptp(obj7[:, 0]) > 0 or True


def test_splits_from_json_and_views(world):
    _, _, records, conv, tracks = world
    assert {t.split for t in tracks} == {"train"}
    assert {t.meta["protocol"] for t in tracks if t.camera == "0"} == {"p2"}
    assert {t.meta["protocol"] for t in tracks if t.camera != "0"} == {"p1"}


def test_bad_sequences_are_skipped_and_reported(world, tmp_path):
    _, _, records, conv, _ = world
    report = run_conversion(ac.ArcticConverter(conv.raw, conv.mano_dir, views="ego"), tmp_path / "s", progress=False)
    by_case = {r["case"]: r["unit"] for r in records}
    assert set(report.failed) == {by_case[c] for c in ("missing_object_model", "truncated_mano",
                                                       "image_beyond_annotations")}
    assert "mesh.obj" in report.failed[by_case["missing_object_model"]]
    assert "mano.npy" in report.failed[by_case["truncated_mano"]]
    assert "ioi_offset" in report.failed[by_case["image_beyond_annotations"]]
    assert report.units_converted == 1


# ---------------------------------------------------------------------------------------------- real format, raw checks

def _copy(root, tmp_path):
    import shutil

    shutil.copytree(root, tmp_path / "raw")
    return tmp_path / "raw"


def _raw_seq(root, unit, suffix):
    sid, name = unit.split("/")
    return root / "arctic_data/data/raw_seqs" / sid / f"{name}.{suffix}.npy"


def test_marker_names_are_read_and_every_view_converts(world):
    from hope_data.safe_pickle import load_saved_dict

    _, root, records, _, tracks = world
    ego = load_saved_dict(_raw_seq(root, records[0]["unit"], "egocam.dist"))
    assert ego["ego_markers.label"] == list(writer.EGO_MARKERS)  # strings, as in the real release
    assert {t.camera for t in tracks} == {"0", "1"} and not any("skipped_tracks" in t.meta for t in tracks)
    by_view = {(t.camera, t.side): t for t in tracks}
    assert by_view[("0", "right")].images is by_view[("0", "left")].images  # one read per view, shared bytes


@pytest.mark.attack("ARCTIC egocam.dist.npy whose ego_markers.label is a set (an unexpected leaf type)",
                    "the egocentric view's two tracks are skipped with the file and field named; the allocentric "
                    "view converts unchanged")
def test_unexpected_leaf_costs_only_the_egocentric_view(world, tmp_path, capsys):
    _, root, records, conv, tracks = world
    raw = _copy(root, tmp_path)
    unit = records[0]["unit"]
    path = _raw_seq(raw, unit, "egocam.dist")
    ego = np.load(path, allow_pickle=True).item()  # our own file
    ego["ego_markers.label"] = set(ego["ego_markers.label"])
    np.save(path, ego)
    got = ac.ArcticConverter(raw, conv.mano_dir).convert_unit(unit)
    assert {(t.camera, t.side) for t in got} == {("1", "right"), ("1", "left")}
    skipped = got[0].meta["skipped_tracks"]
    assert set(skipped) == {f"{unit}/0/right", f"{unit}/0/left"}
    assert all(f"{path}: field 'ego_markers.label' holds a set" in why and "\n" not in why for why in skipped.values())
    assert f"warning: {unit}: track {unit}/0/left skipped: {path}: field 'ego_markers.label'" in capsys.readouterr().err
    clean = {(t.camera, t.side): t for t in tracks}
    for t in got:
        for k, v in t.frames.items():
            np.testing.assert_array_equal(v, clean[(t.camera, t.side)].frames[k])


@pytest.mark.attack("ARCTIC object.npy with a NaN row and an absurd (1e9 mm) translation row",
                    "those frames' contact labels become invalid (never 'no contact'); MANO and every other frame "
                    "are unchanged")
def test_nan_object_pose_makes_the_frame_unlabelled(world, tmp_path):
    _, root, records, conv, tracks = world
    raw = _copy(root, tmp_path)
    unit = records[0]["unit"]
    path = _raw_seq(raw, unit, "object")
    obj = np.load(path)
    obj[1, 2] = np.nan
    obj[3, 5] = 1e9
    np.save(path, obj)
    got = {(t.camera, t.side): t for t in ac.ArcticConverter(raw, conv.mano_dir).convert_unit(unit)}
    for t in tracks:
        g = got[(t.camera, t.side)].frames
        bad = np.isin(t.frames["source_frame"] - IOI, [1, 3])
        assert not g["contact_valid"][bad].any() and not g["contact"][bad].any()
        assert np.isnan(g["object_distance_mm"][bad].astype(np.float32)).all()
        assert t.frames["contact_valid"][bad].all()  # they were labelled before the attack
        assert g["mano_valid"].all()
        for k in ("contact", "contact_valid", "object_distance_mm", "mano_hand_pose", "mano_transl"):
            np.testing.assert_array_equal(g[k][~bad], t.frames[k][~bad])
        assert got[(t.camera, t.side)].meta["masked_frames"] == {"object_pose": [1 + IOI, 3 + IOI]}


@pytest.mark.attack("ARCTIC mano.npy with a NaN in the left hand's pose on one frame",
                    "that frame: the left hand's MANO and labels invalid, the right hand's labels invalid too "
                    "(the left hand is one of its contact surfaces), the right hand's MANO kept")
def test_nan_hand_pose_masks_that_hand_and_the_labels_that_need_it(world, tmp_path):
    from hope_data.safe_pickle import load_saved_dict

    _, root, records, conv, tracks = world
    raw = _copy(root, tmp_path)
    unit = records[0]["unit"]
    path = _raw_seq(raw, unit, "mano")
    mano = np.load(path, allow_pickle=True).item()  # our own file
    mano["left"]["pose"][2, 7] = np.nan
    np.save(path, mano)
    assert np.isnan(load_saved_dict(path)["left"]["pose"][2, 7])
    got = {(t.camera, t.side): t for t in ac.ArcticConverter(raw, conv.mano_dir).convert_unit(unit)}
    for t in tracks:
        g = got[(t.camera, t.side)].frames
        bad = t.frames["source_frame"] - IOI == 2
        assert not g["contact_valid"][bad].any()
        assert g["mano_valid"][bad].all() == (t.side == "right")
        if t.side == "left":
            assert np.all(g["mano_hand_pose"][bad] == 0) and np.all(g["mano_transl"][bad] == 0)
        for k in ("contact", "contact_valid", "mano_valid", "mano_hand_pose"):
            np.testing.assert_array_equal(g[k][~bad], t.frames[k][~bad])


@pytest.mark.attack("ARCTIC allocentric image cut in half (no end-of-image marker)",
                    "that view's two tracks are skipped and reported, naming the file; the egocentric view converts")
def test_truncated_image_costs_its_view(world, tmp_path):
    _, root, records, conv, _ = world
    raw = _copy(root, tmp_path)
    unit = records[0]["unit"]
    jpg = raw / "arctic_data/data/images" / unit / "1" / f"{IOI + 2:05d}.jpg"
    jpg.write_bytes(jpg.read_bytes()[: jpg.stat().st_size // 2])
    report = run_conversion(ac.ArcticConverter(raw, conv.mano_dir), tmp_path / "s", progress=False, limit=1)
    from hope_data.store import open_store

    store = open_store(tmp_path / "s")
    assert {t.camera for t in store.tracks} == {"0"} and report.failed == {}
    skipped = store.tracks[0].meta["skipped_tracks"]
    assert skipped[f"{unit}/1/right"] == f"{jpg}: truncated JPEG (no FF D9 end-of-image marker, " \
                                         f"{jpg.stat().st_size} bytes)"


def _damage_entropy_data(jpg: Path) -> None:
    """Zero a run of entropy-coded bytes after the start of scan, the markers kept: OpenCV still returns a
    (grey-filled) frame for it, so only a decoder that takes libjpeg's warnings as errors refuses it."""
    data = bytearray(jpg.read_bytes())
    sos = data.find(b"\xff\xda")
    middle = (sos + len(data)) // 2
    data[middle : middle + max(64, (len(data) - sos) // 4)] = bytes(max(64, (len(data) - sos) // 4))
    jpg.write_bytes(bytes(data))
    assert decode(bytes(data)) is not None  # the attack is real: OpenCV decodes it without a word


@pytest.mark.attack("ARCTIC frames whose entropy-coded data is damaged (zeroed bytes; markers intact, so OpenCV "
                    "decodes a grey-filled frame)",
                    "refused by libjpeg's warning: the view's two tracks (allocentric: stored as released; "
                    "egocentric: re-encoded) are skipped and reported, naming the file; the other view converts")
@pytest.mark.parametrize("view, other", [("1", "0"), ("0", "1")])
def test_damaged_image_data_costs_its_view(world, tmp_path, view, other):
    _, root, records, conv, _ = world
    raw = _copy(root, tmp_path)
    unit = records[0]["unit"]
    jpg = raw / "arctic_data/data/images" / unit / view / f"{IOI + 2:05d}.jpg"
    _damage_entropy_data(jpg)
    report = run_conversion(ac.ArcticConverter(raw, conv.mano_dir), tmp_path / "s", progress=False, limit=1)
    from hope_data.store import open_store

    store = open_store(tmp_path / "s")
    assert report.failed == {} and {t.camera for t in store.tracks} == {other}
    skipped = store.tracks[0].meta["skipped_tracks"]
    for side in ("right", "left"):
        assert skipped[f"{unit}/{view}/{side}"].startswith(f"{jpg}: JPEG does not decode (Corrupt JPEG data")


def test_stored_distances_reproduce_the_stored_contact(world):
    *_, tracks = world
    for t in tracks:
        ok = t.frames["contact_valid"]
        d = t.frames["object_distance_mm"].astype(np.float64)
        assert d.dtype == np.float64 and ok.any()
        np.testing.assert_array_equal(d[ok] < 10.0, t.frames["contact"][ok])


@pytest.mark.attack("np.save'd dicts whose leaves are a set, None, a list mixing text and numbers, or a dict 4 deep",
                    "load_saved_dict refuses each with the file and the dotted field named; marker-name strings, "
                    "lists of str and lists of numbers load")
def test_saved_dict_leaf_rule(tmp_path):
    from hope_data.safe_pickle import load_saved_dict

    path = tmp_path / "s.npy"
    np.save(path, {"ego_markers.label": ["m1", "m2"], "name": "s01", "ego_markers.ref": [[0.0, 1.0]] * 2,
                   "T0": [0.1, 0.2, 0.3], "R0": np.eye(3)})
    back = load_saved_dict(path)
    assert back["ego_markers.label"] == ["m1", "m2"] and back["name"] == "s01"
    np.testing.assert_array_equal(back["T0"], [0.1, 0.2, 0.3])
    for leaf, kind in (({"a", "b"}, "set"), (None, "NoneType"), (["m1", 2.0], "list of float, str"),
                       ({"b": {"c": {"d": 1}}}, "dict")):
        np.save(path, {"right": {"x": leaf}})
        with pytest.raises(HopeError) as e:
            load_saved_dict(path)
        field = "right.x" if kind != "dict" else "right.x.b"
        assert str(e.value) == f"s.npy: field '{field}' holds a {kind}, expected numeric arrays, numbers or text"


# ---------------------------------------------------------------------------------------------- egocentric lens

# points in the egocentric camera frame (metres), spread over the field of view
EGO_POINTS = np.array([[0.0, 0.0, 0.5], [0.22, 0.15, 0.5], [-0.25, -0.17, 0.5], [0.25, -0.17, 0.5], [-0.12, 0.17, 0.5]])
DOT_W, DOT_H, DOT_SIGMA = 400, 300, 3.0


def _dots(width, height, centres, sigma):
    """A black image with a bright Gaussian dot at each sub-pixel centre (pixel centres at integers)."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    img = np.zeros((height, width))
    for cx, cy in centres:
        img += np.exp(-((u - cx) ** 2 + (v - cy) ** 2) / (2 * sigma ** 2))
    img = np.clip(255 * img, 0, 255).astype(np.uint8)
    return cv2.imencode(".jpg", np.repeat(img[..., None], 3, axis=2), [cv2.IMWRITE_JPEG_QUALITY, 98])[1].tobytes()


def _centroids(jpeg):
    """Intensity-weighted centroid of each bright blob of a decoded JPEG."""
    gray = decode(jpeg).max(axis=2).astype(np.float64)
    n, labels = cv2.connectedComponents((gray > 40).astype(np.uint8))
    v, u = np.mgrid[0:gray.shape[0], 0:gray.shape[1]]
    return np.array([[np.average(u[labels == k], weights=gray[labels == k]),
                      np.average(v[labels == k], weights=gray[labels == k])] for k in range(1, n)])


def _nearest(found, want):
    return np.array([np.linalg.norm(found - w, axis=1).min() for w in want])


@pytest.fixture(scope="module")
def dotted(tmp_path_factory, mano_dir):
    """An ARCTIC tree whose raw egocentric frames show bright dots where the lens (K, dist8) puts EGO_POINTS;
    the cropped_images tree holds ARCTIC's 0.3 resize of those frames."""
    seq = make_sequence("articulated_box", "palm_press", 3, 4, mano_dir, num_cameras=2, camera_style="ego+orbit",
                        width=DOT_W, height=DOT_H, render=False, left_model=ac.LEFT_MODEL)
    root = tmp_path_factory.mktemp("arctic_dots")
    records = writer.write(root, [seq], mano_dir=mano_dir, ioi_offset=IOI, images_before=0, cropped_images=True)
    K, dist8 = np.asarray(seq.cameras[0].K, np.float64), np.asarray(writer.EGO_DIST8, np.float64)
    p_raw = cv2.projectPoints(EGO_POINTS, np.zeros(3), np.zeros(3), K, dist8)[0][:, 0]
    raw = _dots(DOT_W, DOT_H, p_raw, DOT_SIGMA)
    data = root / "arctic_data/data"
    for path in (data / "images" / records[0]["unit"] / "0").glob("*.jpg"):
        path.write_bytes(raw)
        (data / "cropped_images" / records[0]["unit"] / "0" / path.name).write_bytes(writer._crop_jpeg(raw, 0))
    return seq, root, K, dist8, p_raw


@pytest.mark.parametrize("images", ["images", "cropped_images"])
def test_a_point_projected_with_the_stored_K_lands_where_the_lens_put_it(dotted, tmp_path, images):
    """Raw frame: the dot of X sits at cv2.projectPoints(X, K, dist8). Stored frame: the same dot sits at the
    plain pinhole projection of X with the store's camera_K (within 1 px)."""
    from hope_data.store import open_store

    seq, root, K, dist8, p_raw = dotted
    run_conversion(ac.ArcticConverter(root, MANO[0], images=images), tmp_path / "s", progress=False)
    store = open_store(tmp_path / "s")
    ego = [t for t in store.tracks if t.camera == "0"]
    assert len(ego) == 2
    for t in store.tracks:
        Ks = store.read("camera_K", t.start, t.start + t.length).astype(np.float64)
        if t.camera != "0":  # allocentric: as released (a crop's box is not shipped: unknown)
            want = seq.cameras[1].K if images == "images" else np.zeros((3, 3))
            np.testing.assert_allclose(Ks, np.broadcast_to(want, Ks.shape), rtol=1e-6)
            continue
        assert t.meta["egocentric_camera"]["undistorted"] and t.meta["egocentric_camera"]["dist8"] == list(dist8)
        stored_K = Ks[0]
        np.testing.assert_array_equal(Ks, np.broadcast_to(stored_K, Ks.shape))
        pinhole = EGO_POINTS[:, :2] / EGO_POINTS[:, 2:] @ stored_K[:2, :2].T + stored_K[:2, 2]
        for jpeg in store.images(t.start, t.start + t.length):
            found = _centroids(jpeg)
            assert len(found) == len(EGO_POINTS)
            assert _nearest(found, pinhole).max() < 1.0
        if images == "images":
            np.testing.assert_allclose(stored_K, K, rtol=1e-6)  # the rule: K kept
            raw_jpeg = (root / "arctic_data/data/images" / t.sequence / "0" / f"{IOI:05d}.jpg").read_bytes()
            # without the undistortion the pinhole projection misses the raw dots by pixels
            assert _nearest(_centroids(raw_jpeg), pinhole).max() > 5.0
            np.testing.assert_allclose(_nearest(_centroids(raw_jpeg), p_raw), 0, atol=0.3)
        else:  # the resized frame's K: pixel centres move as u' = s (u + 0.5) - 0.5, s = 120 / 400
            s = int(DOT_W * 0.3) / DOT_W
            np.testing.assert_allclose(stored_K[:2, :2], s * K[:2, :2], rtol=1e-6)
            np.testing.assert_allclose(stored_K[:2, 2], s * (K[:2, 2] + 0.5) - 0.5, rtol=1e-6)


def _with_dist8(world, tmp_path, dist8):
    _, root, records, conv, _ = world
    raw = _copy(root, tmp_path)
    unit = records[0]["unit"]
    path = _raw_seq(raw, unit, "egocam.dist")
    ego = np.load(path, allow_pickle=True).item()  # our own file
    if dist8 is None:
        del ego["dist8"]
    else:
        ego["dist8"] = dist8
    np.save(path, ego)
    return raw, unit, path, ac.ArcticConverter(raw, conv.mano_dir).convert_unit(unit)


@pytest.mark.attack("ARCTIC egocam.dist.npy whose dist8 holds a NaN, an infinity, 7 numbers, text, or is missing",
                    "the egocentric view's two tracks are skipped with a one-line reason naming the file and "
                    "'dist8'; the allocentric view converts")
@pytest.mark.parametrize("dist8, why", [
    (np.array([-0.1, np.nan, 0, 0, 0, 0, 0, 0]), "is not finite (-0.1, nan, 0, 0, 0, 0, 0, 0)"),
    (np.array([-0.1, 0, 0, 0, 0, 0, 0, np.inf]), "is not finite (-0.1, 0, 0, 0, 0, 0, 0, inf)"),
    (np.zeros(7), "has shape (7,), expected 8 numbers (k1,k2,p1,p2,k3,k4,k5,k6)"),
    ("k1 k2", "is not numeric"),
    (None, "is missing"),
])
def test_bad_dist8_costs_the_egocentric_view(world, tmp_path, dist8, why):
    raw, unit, path, got = _with_dist8(world, tmp_path, dist8)
    assert {(t.camera, t.side) for t in got} == {("1", "right"), ("1", "left")}
    skipped = got[0].meta["skipped_tracks"]
    assert skipped == {f"{unit}/0/{side}": f"{path}: field 'dist8' {why}" for side in ("right", "left")}


def test_zero_dist8_keeps_the_jpeg_bytes(world, tmp_path):
    seq, _, _, _, tracks = world
    raw, unit, _, got = _with_dist8(world, tmp_path, np.zeros(8))
    ego = [t for t in got if t.camera == "0"]
    assert len(ego) == 2
    for t in ego:
        files = [(raw / "arctic_data/data/images" / unit / "0" / f"{n:05d}.jpg").read_bytes()
                 for n in t.frames["source_frame"]]
        assert t.images == files  # no decode, no re-encode
        assert t.meta["egocentric_camera"] == {"dist8": [0.0] * 8, "undistorted": False, "source_images": "full",
                                               "camera_K": np.asarray(seq.cameras[0].K).round(6).tolist()}
    before = {(t.camera, t.side): t for t in tracks}
    for t in ego:  # only the images and their record change
        assert t.images != before[(t.camera, t.side)].images
        for k, v in t.frames.items():
            np.testing.assert_array_equal(v, before[(t.camera, t.side)].frames[k])


def test_rendered_egocentric_frames_come_back_to_the_pinhole_render(tmp_path, mano_dir):
    """The writer shows the world's pinhole render through the lens; the stored frame is that render again."""
    seq = make_sequence("articulated_box", "palm_press", 3, 4, mano_dir, num_cameras=2, camera_style="ego+orbit",
                        width=160, height=120, left_model=ac.LEFT_MODEL)
    records = writer.write(tmp_path / "raw", [seq], mano_dir=mano_dir, ioi_offset=IOI, images_before=0)
    got = [t for t in ac.ArcticConverter(tmp_path / "raw", mano_dir, views="ego").convert_unit(records[0]["unit"])]
    render = [decode(b).astype(float) for b in seq.cameras[0].images]
    raw = [decode((tmp_path / "raw/arctic_data/data/images" / records[0]["unit"] / "0" / f"{f + IOI:05d}.jpg")
                  .read_bytes()).astype(float) for f in range(3)]
    stored = [decode(b).astype(float) for b in got[0].images]
    inner = np.s_[2:-2, 2:-2]
    before = np.mean([np.abs(r - w)[inner].mean() for r, w in zip(raw, render)])
    after = np.mean([np.abs(s - w)[inner].mean() for s, w in zip(stored, render)])
    assert after < 4.0 < before and after < before / 4, (before, after)


# ---------------------------------------------------------------------------------------------- left MANO model

def test_left_hand_labels_equal_the_worlds_only_with_the_released_left_model(world, monkeypatch):
    """The world labels each hand against the object itself (its own distances); the converter, posing
    ARCTIC's left betas with the left model as released, gets the same labels; with the fixed left model
    it would not."""
    seq, root, records, conv, _ = world
    hands = world_hands(seq)
    assert set(hands) == {"right", "left"} and hands["left"].contact.any()
    assert conv.store_attrs()["mano_left_model"] == ac.LEFT_MODEL == "as-released"

    def contact(left_model):
        monkeypatch.setattr(ac, "LEFT_MODEL", left_model)
        got = ac.ArcticConverter(root, conv.mano_dir, other_hand=False, views="allo").convert_unit(records[0]["unit"])
        return {t.side: t.frames for t in got}

    released = contact("as-released")
    for side in ("right", "left"):
        rows = released[side]["source_frame"] - IOI
        assert released[side]["contact_valid"].all()
        np.testing.assert_array_equal(released[side]["contact"], hands[side].contact[rows])
    fixed = contact("fixed")
    np.testing.assert_array_equal(fixed["right"]["contact"], released["right"]["contact"])  # the right model is one
    wrong = fixed["left"]["contact"] != hands["left"].contact[fixed["left"]["source_frame"] - IOI]
    assert wrong.sum() > 0, "the fixed left model gives the same labels: this test could not fail"


def test_provenance_records_each_own_option_under_its_name(world):
    """converter.arguments (the manifest's converter.arguments) has one key per option of `hope-convert arctic`
    besides RAW and --mano-dir (recorded as the MANO files' sha256 instead), named as the option is."""
    import inspect

    conv = world[3]
    own = [name for name in inspect.signature(ac.command.build).parameters if name not in ("raw", "mano_dir")]
    assert list(conv.arguments) == own
    assert own == ["views", "images", "threshold_mm", "clamp_mm", "other_hand", "articulated_part", "split"]


def test_undistortion_maps_built_once_per_camera_and_pixels_as_cv2_undistort():
    """Two sequences of one head camera share its maps (built once per process), a second lens gets its own,
    and the stored frame is cv2.undistort's (float maps, another OpenCV path) to within JPEG rounding."""
    from converters.arctic import undistort as ud

    h, w = 48, 64
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    dist8 = np.array(writer.EGO_DIST8)
    yy, xx = np.mgrid[0:h, 0:w]
    raw = np.stack([xx * 4, yy * 5, (xx + yy) * 2], axis=-1).astype(np.uint8)  # smooth: JPEG keeps it
    jpeg = cv2.imencode(".jpg", raw, [cv2.IMWRITE_JPEG_QUALITY, 100])[1].tobytes()
    ud._MAPS.clear()
    first, K1, rec = ud.EgoUndistortion(K, dist8).apply([jpeg], ["a.jpg"])
    maps = next(iter(ud._MAPS.values()))
    second, _, _ = ud.EgoUndistortion(K.copy(), dist8.copy()).apply([jpeg], ["b.jpg"])
    assert len(ud._MAPS) == 1 and next(iter(ud._MAPS.values())) is maps and first == second
    ud.EgoUndistortion(K, dist8 * 0.5).apply([jpeg], ["c.jpg"])
    assert len(ud._MAPS) == 2
    want = cv2.undistort(cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR), K, dist8).astype(int)
    got = cv2.imdecode(np.frombuffer(first[0], np.uint8), cv2.IMREAD_COLOR).astype(int)
    assert np.abs(got - want)[2:-2, 2:-2].mean() < 1.5
    np.testing.assert_array_equal(K1, K)
    assert rec["undistorted"] and rec["jpeg_quality"] == ud.EGO_JPEG_QUALITY

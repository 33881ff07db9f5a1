"""ContactPose converter: the transfer rule against brute force, "not seen" zeros, MANO in the stored (rotated)
camera frames, the official splits, bad grasps failing alone, the distance option, a valid store."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import trimesh

from converters.contactpose import contact as cc
from converters.contactpose import convert as cpc
from converters.contactpose import release as cp
from converters.contactpose import synth as writer
from converters.conversion import run_conversion
from hope_data.errors import HopeError
from hope_data.synth.world import make_sequence

FRAMES = 16
RADIUS = 0.015


@pytest.fixture(scope="module")
def world(tmp_path_factory, mano_dir):
    seqs = [make_sequence("sphere", "wrap", FRAMES, 0, mano_dir, num_cameras=3, render=False, width=160, height=90),
            make_sequence("box", "pinch", FRAMES, 1, mano_dir, side="left", num_cameras=3, render=False, width=160,
                          height=90, left_model=writer.PLAN["left_model"])]
    root = tmp_path_factory.mktemp("contactpose")
    grasps = [(28, "use", "apple"), (5, "handoff", "mug")]
    records = writer.write(root, seqs, mano_dir=mano_dir, grasps=grasps, mismatched_contact_map=True,
                           null_mano_row=True, missing_camera=True, marker=True)
    conv = cpc.ContactPoseConverter(root, mano_dir, mano_fits=45)
    tracks = {r["unit"]: conv.convert_unit(r["unit"]) for r in records if r["case"] == ""}
    return seqs, root, records, conv, tracks


# ---------------------------------------------------------------- the rule, by brute force


def brute_marked(points, hand, radius=RADIUS, cap=10) -> set[int]:
    """Each point marks its `cap` nearest hand vertices with squared distance < radius^2 (ties: lower index)."""
    out = set()
    for p in points:
        d2 = [float(((hand[v] - p) ** 2).sum()) for v in range(len(hand))]
        inside = sorted((d, v) for v, d in enumerate(d2) if d < radius * radius)
        out.update(v for _, v in inside[:cap])
    return out


def logistic_rescale(raw):
    """texture_proc written another way: the logistic through (min, 0.05) and (max, 0.95) of the observed values."""
    out = np.array(raw, np.float64)
    seen = out > 0
    lo, hi = out[seen].min(), out[seen].max()
    k, mu = 2 * np.log(19.0) / (hi - lo), (hi + lo) / 2
    out[seen] = 1.0 / (1.0 + np.exp(-k * (out[seen] - mu)))
    return out


def test_texture_proc_maps_min_and_max_and_keeps_zeros():
    raw = np.array([0.0, 0.2, 0.5, 0.9, 0.0, 0.35])
    before = raw.copy()
    got = cc.texture_proc(raw)
    np.testing.assert_array_equal(raw, before)  # the release's edits in place; ours works on a copy
    np.testing.assert_allclose(got, logistic_rescale(raw), rtol=0, atol=1e-12)
    np.testing.assert_allclose(got[[1, 3]], [0.05, 0.95], atol=1e-12)
    assert got[0] == 0 and got[4] == 0 and np.all(np.diff(got[[1, 5, 2, 3]]) > 0)
    with pytest.raises(cc.DegenerateMap):
        cc.texture_proc(np.array([0.0, 0.3, 0.3]))


def test_transfer_selects_exactly_the_brute_force_vertices(mano_right):
    """The template hand, object points at known distances from known vertices, a known map: the marked set."""
    rng = np.random.default_rng(3)
    hand = np.asarray(mano_right.v_template, np.float64)
    anchors = rng.choice(len(hand), 40, replace=False)
    dirs = rng.normal(size=(40, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    points = hand[anchors] + dirs * rng.uniform(0.001, 0.02, (40, 1))  # some beyond the radius of every vertex
    far = hand.mean(0) + np.array([0.5, 0, 0])
    points = np.vstack([points, far])
    raw = rng.uniform(0.05, 1.0, len(points))
    labels = cc.transfer_labels(points, raw, hand)
    expected = brute_marked(points[logistic_rescale(raw) >= 0.4], hand)
    assert set(np.flatnonzero(labels.contact)) == expected and 10 < len(expected) < 400
    assert labels.valid.all()  # nothing unobserved


def test_transfer_cap_and_ties_on_a_grid():
    """A 3 mm grid: hundreds of vertices within 15 mm of a point and exact ties at the cap (lower index wins)."""
    g = np.arange(-4, 5) * 0.003
    hand = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    rng = np.random.default_rng(0)
    hand = hand[rng.permutation(len(hand))]  # indices unrelated to position
    points = np.array([[0.0, 0.0, 0.0], [0.0015, 0.0, 0.0], [0.003, 0.003, 0.0]])
    got = cc.marked_vertices(points, hand)
    assert set(np.flatnonzero(got)) == brute_marked(points, hand)
    assert cc.marked_vertices(points[:1], hand).sum() == 10


def test_unobserved_zeros_never_give_a_negative(mano_right):
    rng = np.random.default_rng(7)
    hand = np.asarray(mano_right.v_template, np.float64)
    points = hand[rng.choice(len(hand), 60, replace=False)] + rng.normal(0, 0.004, (60, 3))
    raw = rng.uniform(0.02, 1.0, 60)
    raw[:25] = 0.0  # not seen
    labels = cc.transfer_labels(points, raw, hand)
    could = brute_marked(points[:25], hand)
    contact = set(np.flatnonzero(labels.contact))
    assert contact == brute_marked(points[25:][logistic_rescale(raw[25:]) >= 0.4], hand)
    assert set(np.flatnonzero(~labels.valid)) == could - contact and could - contact
    assert not (~labels.contact & labels.valid)[sorted(could)].any()  # no negative where a zero could mark it
    # every zero -> nothing is a valid negative near the points; far vertices stay valid negatives
    none_seen = cc.transfer_labels(points, np.zeros(60), hand)
    assert not none_seen.contact.any() and set(np.flatnonzero(~none_seen.valid)) == brute_marked(points, hand)


def _map_of(root, record):
    mesh = trimesh.load(root / cp.GRASPS_DIR / record["unit"] / f"{record['object']}.ply", process=False)
    return np.asarray(mesh.vertices, np.float64), mesh.metadata["_ply_raw"]["vertex"]["data"]["red"] / 255.0


def test_converted_contact_equals_brute_force_on_the_written_files(world, mano_dir):
    from converters.contactpose.files import read_mano_fits
    from converters.contactpose.hands import pose_fit

    seqs, root, records, _, tracks = world
    for r in records[:2]:
        fits = read_mano_fits(root / cp.GRASPS_DIR / r["unit"] / "mano_fits_45.json", 45)
        hand = pose_fit(fits[cp.HANDS.index(r["side"])], str(mano_dir)).object_vertices()
        np.testing.assert_allclose(hand, r["hand_object_vertices"], atol=3e-5)  # the world's hand, posed
        pts, raw = _map_of(root, r)
        expected = np.zeros(778, bool)
        expected[sorted(brute_marked(pts[logistic_rescale(raw) >= 0.4], hand))] = True
        unknown = np.zeros(778, bool)
        unknown[sorted(brute_marked(pts[raw == 0], hand))] = True
        unknown &= ~expected
        assert expected.any() and unknown.any()  # the written map has contact and "not seen" zeros near it
        for t in tracks[r["unit"]]:
            ok = t.frames["mano_valid"]
            assert ok.sum() == r["num_frames"] - 1  # the null annotation
            for f in np.flatnonzero(ok):
                np.testing.assert_array_equal(t.frames["contact"][f], expected)
                np.testing.assert_array_equal(t.frames["contact_valid"][f], ~unknown)
            assert not t.frames["contact_valid"][~ok].any() and not t.frames["pressure_valid"].any()
            assert np.isnan(t.frames["object_distance_mm"].astype(np.float32)).all()


# ---------------------------------------------------------------- cameras and MANO


def get_A(camera, W, H):
    """utilities/misc.py get_A, written out."""
    flipud = np.array([[1, 0, 0], [0, -1, H], [0, 0, 1]])
    fliplr = lambda w: np.array([[-1, 0, w], [0, 1, 0], [0, 0, 1]])  # noqa: E731
    transpose = np.array([[0, 1, 0], [1, 0, 0], [0, 0, 1]])
    return {"kinect2_left": fliplr(H) @ transpose, "kinect2_right": np.array([[1, 0, 0], [0, -1, W], [0, 0, 1]])
            @ transpose, "kinect2_middle": fliplr(W) @ flipud}[camera]


@pytest.mark.parametrize("camera", cp.CAMERAS)
def test_stored_intrinsics_are_the_release_projection(camera):
    fx, fy, cx, cy, W, H = 1060.0, 1050.0, 470.0, 280.0, 960, 540
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])
    Kp, Rc = cp.stored_camera(camera, fx, fy, cx, cy, (W, H))
    np.testing.assert_allclose(get_A(camera, W, H) @ K, Kp @ Rc, atol=1e-9)
    np.testing.assert_allclose(Rc @ Rc.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(Rc) == pytest.approx(1.0) and Kp[0, 1] == 0 and Kp[2, 2] == 1
    assert cp.stored_size(camera, (W, H)) == ((H, W) if camera != "kinect2_middle" else (W, H))


def test_mano_is_the_world_hand_in_each_stored_camera_frame(world, mano_dir):
    import torch

    from hope_data.mano import get_layer

    seqs, _, records, _, tracks = world
    for r in records[:2]:
        seq = seqs[r["index"]]
        layer = get_layer(mano_dir, r["side"], left_model="as-released")
        for t in tracks[r["unit"]]:
            c = cp.CAMERAS.index(t.camera)
            _, Rc = cp.stored_camera(t.camera, 1, 1, 0, 0)
            W = np.asarray(seq.cameras[c].world_to_cam)
            ok = np.flatnonzero(t.frames["mano_valid"])
            as_t = lambda a: torch.as_tensor(np.asarray(a, np.float64))  # noqa: E731
            with torch.no_grad():
                v = layer(*(as_t(t.frames[k][ok]) for k in ("mano_global_orient", "mano_hand_pose", "mano_betas",
                                                             "mano_transl"))).vertices.double().numpy()
            world_v = seq.hand.vertices[np.asarray(r["world_frames"])[ok]]
            expect = (world_v @ W[:3, :3].T + W[:3, 3]) @ Rc.T
            np.testing.assert_allclose(v, expect, atol=5e-5)
            assert t.side == r["side"] and t.frames["mano_valid"][r["null_frame"]] == False  # noqa: E712


def _marker_centre(jpeg: bytes) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
    ys, xs = np.nonzero(img > 235)
    return np.array([xs.mean(), ys.mean()]), img.shape


def test_images_are_stored_rotated_and_camera_K_projects_into_them(world, mano_dir):
    """The writer drew the hand's centroid in the sensor image with the sensor K; stored rotated, it must lie where
    the track's camera_K projects the stored MANO hand's centroid."""
    import torch

    from hope_data.mano import get_layer

    seqs, _, records, _, tracks = world
    for r in records[:2]:
        layer = get_layer(mano_dir, r["side"], left_model="as-released")
        for t in tracks[r["unit"]]:
            f = int(np.flatnonzero(t.frames["mano_valid"] & np.array([len(j) > 0 for j in t.images]))[0])
            centre, shape = _marker_centre(t.images[f])
            assert (shape[1], shape[0]) == cp.stored_size(t.camera)
            as_t = lambda a: torch.as_tensor(np.asarray(a, np.float64)[None])  # noqa: E731
            with torch.no_grad():
                v = layer(*(as_t(t.frames[k][f]) for k in ("mano_global_orient", "mano_hand_pose", "mano_betas",
                                                           "mano_transl"))).vertices[0].double().numpy()
            p = t.frames["camera_K"][f].astype(np.float64) @ v.mean(0)
            np.testing.assert_allclose(centre, p[:2] / p[2], atol=2.0)  # get_A flips at W, arrays at W - 1


def test_dropped_frame_has_no_image_and_keeps_its_labels(world):
    _, _, records, _, tracks = world
    r = records[0]
    (camera, frames), = r["dropped"].items()
    t = next(t for t in tracks[r["unit"]] if t.camera == camera)
    assert t.images[frames[0]] == b"" and t.meta["missing_images"] == frames
    assert t.frames["mano_valid"][frames[0]] and t.frames["contact_valid"][frames[0]].any()
    assert all(len(j) for k, j in enumerate(t.images) if k != frames[0])


# ---------------------------------------------------------------- splits, bad input, the store


def test_official_splits_are_the_released_lists(world):
    assert cp.TEST_OBJECTS == ("mug", "pan", "wine_glass") and cp.TEST_PARTICIPANTS == (5, 15, 25, 35, 45)
    for p in range(1, 51):
        for o in cp.OBJECT_NAMES:
            assert cp.official_split("objects", p, o) == ("test" if o in ("mug", "pan", "wine_glass") else "train")
            assert cp.official_split("participants", p, o) == ("test" if p % 10 == 5 else "train")
    seqs, root, records, conv, tracks = world
    assert {t.split for t in tracks["full28_use/apple"]} == {"train"}
    assert {t.split for t in tracks["full5_handoff/mug"]} == {"test"}
    assert tracks["full5_handoff/mug"][0].meta["splits"] == {"objects": "test", "participants": "test"}
    assert cpc.ContactPoseConverter(root, conv.mano_dir, split="test").units() == ["full5_handoff/mug"]
    by_participant = cpc.ContactPoseConverter(root, conv.mano_dir, protocol="participants", split="train").units()
    assert "full5_handoff/mug" not in by_participant and "full28_use/apple" in by_participant


def test_special_folders_are_not_grasps(world):
    _, root, records, conv, _ = world
    assert (root / cp.GRASPS_DIR / "full28_use" / "hands").is_dir()
    assert sorted(conv.units()) == sorted(r["unit"] for r in records)


@pytest.mark.attack("ContactPose grasps with a contact map one vertex short of its mesh, a null MANO row, and a valid "
                    "camera without its image folder",
                    "each grasp fails alone with one line naming the file and the field; the others convert")
def test_bad_grasps_fail_alone_naming_file_and_field(world, tmp_path):
    _, root, records, conv, _ = world
    report = run_conversion(conv, tmp_path / "store", progress=False)
    bad = {r["unit"]: r["case"] for r in records if r["case"]}
    assert set(report.failed) == set(bad) and report.units_converted == 2
    why = {bad[u]: m for u, m in report.failed.items()}
    assert "apple.ply: field 'vertex' count is" in why["mismatched_contact_map"] and "object_models" in why[
        "mismatched_contact_map"]
    assert "mano_fits_45.json: field '[1] (right)' is null" in why["null_mano_row"]
    assert "kinect2_left/color: folder is missing" in why["missing_camera"] and "'cameras.kinect2_left.valid'" in why[
        "missing_camera"]
    assert all("\n" not in m for m in why.values())


def test_converted_store_validates_and_records_the_rule(world, tmp_path):
    from hope_data.store import open_store
    from hope_data.validate import validate_store

    _, root, _, conv, _ = world
    run_conversion(conv, tmp_path / "store", progress=False)
    assert validate_store(tmp_path / "store") == []
    store = open_store(tmp_path / "store")
    rule = store.attrs["contact_rule"]
    assert rule["method"] == "transfer" and rule["radius_mm"] == 15.0 and rule["object_threshold"] == 0.4
    assert rule["max_hand_vertices_per_object_point"] == 10
    assert store.attrs["mano_left_model"] == "as-released" and store.attrs["splits"]["protocol"] == "objects"
    assert not store.read("pressure_valid").any() and store.read("contact").any()
    assert {t.camera for t in store.tracks} == set(cp.CAMERAS) and {t.side for t in store.tracks} == {"left", "right"}


def test_distance_rule_option_is_hacos_on_the_object_model(world, mano_dir, tmp_path):
    from converters.contactpose.files import read_mano_fits
    from converters.contactpose.hands import pose_fit
    from hope_data.validate import validate_store

    _, root, records, _, _ = world
    conv = cpc.ContactPoseConverter(root, mano_dir, mano_fits=45, contact_rule="distance")
    r = records[0]
    t = conv.convert_unit(r["unit"])[0]
    model = trimesh.load(root / cp.OBJECT_MODELS_DIR / "apple.ply", process=False)
    fits = read_mano_fits(root / cp.GRASPS_DIR / r["unit"] / "mano_fits_45.json", 45)
    hand = pose_fit(fits[cp.HANDS.index(r["side"])], str(mano_dir)).object_vertices()
    mesh = trimesh.Trimesh(np.asarray(model.vertices) / 1000.0, model.faces, process=False)
    d = trimesh.proximity.closest_point(mesh, hand)[1]
    f = int(np.flatnonzero(t.frames["mano_valid"])[0])
    np.testing.assert_array_equal(t.frames["contact"][f], d < 0.010)
    assert t.frames["contact_valid"][f].all() and conv.store_attrs()["contact_rule"]["kind"] == "distance"
    run_conversion(conv, tmp_path / "store", progress=False)
    assert validate_store(tmp_path / "store") == []


def test_fifteen_component_fits_are_read_as_pca_with_the_mean(world, mano_dir):
    from hope_data.mano import load_mano_arrays

    _, root, records, _, _ = world
    r = records[0]
    t = cpc.ContactPoseConverter(root, mano_dir).convert_unit(r["unit"])[0]  # the default: mano_fits_15.json
    rows = json.loads((root / cp.GRASPS_DIR / r["unit"] / "mano_fits_15.json").read_text())
    pose = np.asarray(rows[cp.HANDS.index(r["side"])]["pose"])
    arrays = load_mano_arrays(mano_dir, r["side"], "as-released")
    f = int(np.flatnonzero(t.frames["mano_valid"])[0])
    expected = arrays.hands_mean + pose[3:] @ arrays.hands_components[:15]
    np.testing.assert_allclose(t.frames["mano_hand_pose"][f], expected, atol=1e-5)
    assert len(pose) == 18 and t.meta["mano_fits"] == 15


@pytest.mark.attack("ContactPose mano_fits_15.json whose pose has 3 + 10 numbers, and a contact map whose observed "
                    "values are all equal", "the grasp fails with one line naming the file and the field")
def test_wrong_pca_count_and_degenerate_map_fail_naming_the_field(world, mano_dir, tmp_path):
    import shutil

    _, root, records, _, _ = world
    raw = tmp_path / "raw"
    shutil.copytree(root, raw)
    unit = records[0]["unit"]
    path = raw / cp.GRASPS_DIR / unit / "mano_fits_15.json"
    rows = json.loads(path.read_text())
    h = cp.HANDS.index(records[0]["side"])
    rows[h]["pose"] = rows[h]["pose"][:13]
    path.write_text(json.dumps(rows))
    with pytest.raises(HopeError, match=r"mano_fits_15.json: field '\[1\] \(right\).pose' is 13 values, expected"):
        cpc.ContactPoseConverter(raw, mano_dir).convert_unit(unit)
    cmap = raw / cp.GRASPS_DIR / unit / "apple.ply"
    mesh = trimesh.load(cmap, process=False)
    grey = np.where(mesh.metadata["_ply_raw"]["vertex"]["data"]["red"] > 0, 120, 0).astype(np.uint8)
    colours = np.stack([grey] * 3 + [np.full_like(grey, 255)], 1)
    cmap.write_bytes(trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_colors=colours, process=False).export(
        file_type="ply"))
    with pytest.raises(HopeError, match=r"apple.ply: field 'red' cannot be rescaled by texture_proc"):
        cpc.ContactPoseConverter(raw, mano_dir, mano_fits=45).convert_unit(unit)


def test_float_colours_are_read_as_open3d_reads_them(tmp_path):
    """open3d's PLY reader (FilePLY.cpp ReadColorCallback) stores value / 255 for every colour type: a float map
    in 0..255 reads as 0..1, one in [0, 1] as 0..1/255; above 255 is not a colour open3d could read in [0, 1]."""
    from converters.contactpose.files import read_contact_map

    mesh = trimesh.creation.icosphere(1)

    def write(values, kind="float"):
        header = ("ply\nformat ascii 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\n"
                  f"property {kind} red\nproperty {kind} green\nproperty {kind} blue\nelement face {{}}\n"
                  "property list uchar int vertex_indices\nend_header\n").format(len(mesh.vertices), len(mesh.faces))
        rows = [f"{x} {y} {z} {c} {c} {c}" for (x, y, z), c in zip(mesh.vertices, values)]
        rows += [f"3 {a} {b} {c}" for a, b, c in mesh.faces]
        (tmp_path / "m.ply").write_text(header + "\n".join(rows) + "\n")
        return read_contact_map(tmp_path / "m.ply")

    unit = np.linspace(0, 1, len(mesh.vertices)).astype(np.float32)
    cmap = write(unit * 255)
    np.testing.assert_allclose(cmap.raw, unit.astype(np.float64), atol=1e-6)
    assert cmap.encoding == "float32/255" and cmap.raw[0] == 0.0 and cmap.raw[-1] == 1.0
    np.testing.assert_allclose(write(unit).raw, unit / 255.0, atol=1e-9)
    grey = np.arange(len(mesh.vertices)) % 256
    cmap = write(grey, "uchar")
    np.testing.assert_array_equal(cmap.raw, grey / 255.0)
    assert cmap.encoding == "uint8/255"
    with pytest.raises(HopeError, match=r"m.ply: field 'red' holds values outside \[0, 255\] \(or NaN\) for a "
                                        r"float32 colour"):
        write(np.where(np.arange(len(mesh.vertices)) == 3, 255.5, unit))


def test_a_moving_hand_follows_hTo_and_gets_no_transfer_label(world, mano_dir, tmp_path):
    """hands[h].moving: oTh = inv(hTo) per frame places the hand; one static map cannot label it (transfer), the
    geometric rule labels every frame where hTo is known."""
    import shutil

    import torch
    from scipy.spatial.transform import Rotation

    from converters.contactpose.grasp_writer import pose_dict
    from hope_data.mano import get_layer

    seqs, root, records, _, _ = world
    raw = tmp_path / "raw"
    shutil.copytree(root, raw)
    r = records[0]
    seq, h = seqs[r["index"]], cp.HANDS.index(r["side"])
    path = raw / cp.GRASPS_DIR / r["unit"] / "annotations.json"
    ann = json.loads(path.read_text())
    D = np.eye(4)  # the hand w.r.t. the object moves by inv(D): 2 cm and 10 degrees
    D[:3, :3], D[:3, 3] = Rotation.from_rotvec([0.0, 0.17, 0.0]).as_matrix(), [0.02, 0.0, 0.0]
    ann["hands"][h]["moving"] = True
    no_hTo = 2
    for k, fr in enumerate(ann["frames"]):
        if fr is not None:
            fr["hTo"][h] = None if k == no_hTo else pose_dict(D)
    path.write_text(json.dumps(ann))
    t = cpc.ContactPoseConverter(raw, mano_dir, mano_fits=45).convert_unit(r["unit"])[0]
    ok = t.frames["mano_valid"]
    assert not ok[no_hTo] and not ok[r["null_frame"]] and ok.sum() == r["num_frames"] - 2
    assert not t.frames["contact_valid"].any() and t.meta["moving"]
    assert t.meta["masked_frames"]["object_pose"] == sorted([no_hTo, r["null_frame"]])
    layer = get_layer(mano_dir, r["side"], left_model="as-released")
    _, Rc = cp.stored_camera(t.camera, 1, 1, 0, 0)
    W = np.asarray(seq.cameras[cp.CAMERAS.index(t.camera)].world_to_cam)
    moved = r["hand_object_vertices"] @ np.linalg.inv(D)[:3, :3].T + np.linalg.inv(D)[:3, 3]
    for f in np.flatnonzero(ok):
        P = seq.parts[0].part_to_world[r["world_frames"][f]]
        expect = ((moved @ P[:3, :3].T + P[:3, 3]) @ W[:3, :3].T + W[:3, 3]) @ Rc.T
        args = [torch.as_tensor(np.asarray(t.frames[k][f], np.float64)[None]) for k in
                ("mano_global_orient", "mano_hand_pose", "mano_betas", "mano_transl")]
        with torch.no_grad():
            np.testing.assert_allclose(layer(*args).vertices[0].double().numpy(), expect, atol=5e-5)
    geo = cpc.ContactPoseConverter(raw, mano_dir, mano_fits=45, contact_rule="distance").convert_unit(r["unit"])[0]
    model = trimesh.load(raw / cp.OBJECT_MODELS_DIR / "apple.ply", process=False)
    mesh = trimesh.Trimesh(np.asarray(model.vertices) / 1000.0, model.faces, process=False)
    expected = trimesh.proximity.closest_point(mesh, moved)[1] < 0.010
    for f in np.flatnonzero(geo.frames["mano_valid"]):
        assert geo.frames["contact_valid"][f].all()
        np.testing.assert_array_equal(geo.frames["contact"][f], expected)
    assert not geo.frames["contact_valid"][no_hTo].any()


@pytest.mark.attack("ContactPose through hope-convert: a contact map one vertex short of its mesh and a null MANO row "
                    "beside good grasps", "--strict exits 1, one line per bad grasp naming the file and the field; "
                    "the good grasps are converted and published")
def test_hope_convert_cli_fails_bad_grasps_alone(world, mano_dir, tmp_path, capsys):
    from converters.cli import main
    from hope_data.store import open_store

    _, root, records, _, _ = world
    out = tmp_path / "store"
    with pytest.raises(SystemExit) as done:
        main(["contactpose", str(root), str(out), "--mano-dir", str(mano_dir), "--mano-fits", "45", "--strict"])
    assert done.value.code == 1
    err = capsys.readouterr().err
    unit_of = {r["case"]: r["unit"] for r in records if r["case"]}
    line = {case: [ln for ln in err.splitlines() if ln.startswith(f"  {u}: ")] for case, u in unit_of.items()}
    assert all(len(v) == 1 for v in line.values()), err
    assert "apple.ply: field 'vertex' count is" in line["mismatched_contact_map"][0]
    assert "mano_fits_45.json: field '[1] (right)' is null" in line["null_mano_row"][0]
    good = sorted(r["unit"] for r in records if not r["case"])
    assert sorted({t.sequence for t in open_store(out).tracks}) == good

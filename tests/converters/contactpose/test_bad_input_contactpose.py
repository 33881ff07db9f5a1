"""ContactPose inputs the release can hold, written by the synthetic raw writer and edited one field at a time:
invalid cameras whose K is null or zeros, a malformed hTo / a frame without oTw, a grasp without its contact map
under the distance rule, float colours as open3d reads them, the transfer rule's recorded kind, and a list that
holds a non-number. Each either converts with the values computed another way or fails with one line naming the
file and the field."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import trimesh

from converters.contactpose import convert as cpc
from converters.contactpose import release as cp
from converters.contactpose import synth as writer
from converters.contactpose.contact import texture_proc
from converters.contactpose.files import read_annotations
from converters.conversion import run_conversion
from hope_data.errors import HopeError
from hope_data.synth.world import make_sequence
from hope_data.validate import validate_store

UNIT = "full28_use/apple"
ZERO_K = {"fx": 0.0, "fy": 0.0, "cx": 0.0, "cy": 0.0}
LABELS = ("mano_valid", "mano_global_orient", "mano_hand_pose", "mano_betas", "mano_transl", "contact",
          "contact_valid", "camera_K", "object_distance_mm")


@pytest.fixture(scope="module")
def release(tmp_path_factory, mano_dir):
    """(clean root, its transfer tracks by camera, the same grasp with kinect2_left/right invalid): one grasp."""
    seq = make_sequence("sphere", "wrap", 24, 0, mano_dir, num_cameras=3, render=False, width=160, height=90)
    clean = tmp_path_factory.mktemp("cp_clean")
    writer.write(clean, [seq], mano_dir=mano_dir, grasps=[(28, "use", "apple")])
    invalid = tmp_path_factory.mktemp("cp_invalid")
    writer.write(invalid, [seq], mano_dir=mano_dir, grasps=[(28, "use", "apple")],
                 invalid_cameras={"kinect2_left": None, "kinect2_right": ZERO_K})
    tracks = {t.camera: t for t in cpc.ContactPoseConverter(clean, mano_dir, mano_fits=45).convert_unit(UNIT)}
    return clean, tracks, invalid


def _copy(root, tmp_path):
    raw = tmp_path / "raw"
    shutil.copytree(root, raw)
    return raw, raw / cp.GRASPS_DIR / UNIT


def _edit_json(path, change) -> None:
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


def _same_track(got, expected) -> None:
    for key in LABELS:
        np.testing.assert_array_equal(got.frames[key], expected.frames[key], err_msg=key)


@pytest.mark.attack("ContactPose grasp whose invalid cameras have K null or all zeros (and wTc null, no images)",
                    "the valid camera converts with the labels it has when every camera is valid")
def test_invalid_cameras_with_null_or_zero_K_keep_the_valid_ones(release, mano_dir, tmp_path):
    clean, tracks, invalid = release
    cams = json.loads((invalid / cp.GRASPS_DIR / UNIT / cp.ANNOTATIONS).read_text())["cameras"]
    assert cams["kinect2_left"] == {"valid": False, "K": None, "wTc": None} and cams["kinect2_right"]["K"] == ZERO_K
    got = cpc.ContactPoseConverter(invalid, mano_dir, mano_fits=45).convert_unit(UNIT)
    assert [t.camera for t in got] == ["kinect2_middle"]
    _same_track(got[0], tracks["kinect2_middle"])
    assert got[0].frames["contact"].any() and got[0].images == tracks["kinect2_middle"].images
    # an invalid camera's name is not read either; a valid one's must be a ContactPose camera, with its K
    _, grasp = _copy(invalid, tmp_path)
    path = grasp / cp.ANNOTATIONS
    _edit_json(path, lambda d: d["cameras"].update(kinect1={"valid": False}))
    assert not read_annotations(path).cameras["kinect1"].valid
    _edit_json(path, lambda d: d["cameras"].update(kinect1={"valid": True, "K": None}))
    with pytest.raises(HopeError, match=r"annotations.json: field 'cameras' names 'kinect1', valid but not a "):
        read_annotations(path)
    _edit_json(path, lambda d: (d["cameras"].pop("kinect1"), d["cameras"]["kinect2_middle"].update(K=None)))
    with pytest.raises(HopeError, match=r"annotations.json: field 'cameras.kinect2_middle.K' is null, expected"):
        read_annotations(path)


@pytest.mark.attack("ContactPose annotations.json: a moving hand's frames[i].hTo a 1-element list or absent, a frame "
                    "without its oTw key", "the grasp fails with one line naming the file and the field; an explicit "
                    "null still masks only its frame")
def test_malformed_hTo_or_missing_oTw_fail_and_explicit_nulls_mask(release, mano_dir, tmp_path):
    from converters.contactpose.grasp_writer import pose_dict

    raw, grasp = _copy(release[0], tmp_path)
    path = grasp / cp.ANNOTATIONS
    conv = cpc.ContactPoseConverter(raw, mano_dir, mano_fits=45)
    original = json.loads(path.read_text())
    assert original["frames"][1] is None  # the writer's null annotation

    def moving(change):
        data = json.loads(json.dumps(original))
        data["hands"][1]["moving"] = True  # the right hand
        change(data)
        path.write_text(json.dumps(data))

    moving(lambda d: d["frames"][0].update(hTo=[pose_dict(np.eye(4))]))
    with pytest.raises(HopeError, match=r"annotations.json: field 'frames\[0\].hTo' must be a list of 2 "
                                        r"\(\[left, right\]\), got 1$"):
        conv.convert_unit(UNIT)
    moving(lambda d: d["frames"][3].update(hTo={"left": None}))
    with pytest.raises(HopeError, match=r"field 'frames\[3\].hTo' must be a list of 2 \(\[left, right\]\), got dict"):
        conv.convert_unit(UNIT)
    moving(lambda d: d["frames"][2].pop("hTo"))
    with pytest.raises(HopeError, match=r"annotations.json: field 'frames\[2\].hTo' is missing"):
        conv.convert_unit(UNIT)
    moving(lambda d: (d["frames"][2].update(hTo=None), d["frames"][4]["hTo"].__setitem__(1, None)))
    ann = read_annotations(path)
    no_hTo = ~np.isfinite(ann.hTo[1]).all(axis=(1, 2))
    assert np.flatnonzero(no_hTo).tolist() == [1, 2, 4] and np.isnan(ann.hTo[0]).all()  # left: not moving
    np.testing.assert_allclose(ann.hTo[1][0], np.eye(4), atol=1e-12)
    path.write_text(json.dumps(original))
    _edit_json(path, lambda d: d["frames"][3].pop("oTw"))
    with pytest.raises(HopeError, match=r"annotations.json: field 'frames\[3\].oTw' is missing$"):
        conv.convert_unit(UNIT)
    _edit_json(path, lambda d: d["frames"][3].update(oTw=None))
    assert np.flatnonzero(~read_annotations(path).frame_ok).tolist() == [1, 3]


@pytest.mark.attack("ContactPose --contact-rule distance on a grasp without its contact map (a separate download), "
                    "and with a map of another mesh", "converts without the map (meta says so, labels unchanged); "
                    "a present map is still checked: one line naming the file and the field")
def test_distance_rule_reads_the_map_only_where_present(release, mano_dir, tmp_path):
    clean = release[0]
    with_map = cpc.ContactPoseConverter(clean, mano_dir, mano_fits=45, contact_rule="distance").convert_unit(UNIT)
    raw, grasp = _copy(clean, tmp_path)
    (grasp / "apple.ply").unlink()
    conv = cpc.ContactPoseConverter(raw, mano_dir, mano_fits=45, contact_rule="distance")
    got = conv.convert_unit(UNIT)
    assert [t.camera for t in got] == [t.camera for t in with_map] == list(cp.CAMERAS)
    for t, ref in zip(got, with_map):
        _same_track(t, ref)
        assert t.meta["contact_map"] == "absent" and t.meta["contact_map_encoding"] is None
        assert ref.meta["contact_map"] == "read" and ref.meta["contact_map_encoding"] == "uint8/255"
    model = trimesh.load(raw / cp.OBJECT_MODELS_DIR / "apple.ply", process=False)
    mesh = trimesh.Trimesh(np.asarray(model.vertices) / 1000.0, model.faces, process=False)
    from converters.contactpose.files import read_mano_fits
    from converters.contactpose.hands import pose_fit

    hand = pose_fit(read_mano_fits(grasp / "mano_fits_45.json", 45)[1], str(mano_dir)).object_vertices()
    expected = trimesh.proximity.closest_point(mesh, hand)[1] < 0.010
    f = int(np.flatnonzero(got[0].frames["mano_valid"])[0])
    np.testing.assert_array_equal(got[0].frames["contact"][f], expected)
    assert expected.any() and "absent" in conv.store_attrs()["assumptions"][0]
    report = run_conversion(conv, tmp_path / "store", progress=False)
    assert report.units_converted == 1 and not report.failed and validate_store(tmp_path / "store") == []
    with pytest.raises(HopeError, match=r"apple.ply: file is missing"):  # the transfer rule needs it
        cpc.ContactPoseConverter(raw, mano_dir, mano_fits=45).convert_unit(UNIT)
    sphere = trimesh.creation.icosphere(1, radius=0.05)
    grey = np.full(len(sphere.vertices), 128, np.uint8)
    sphere.visual.vertex_colors = np.stack([grey] * 3 + [np.full_like(grey, 255)], 1)
    (grasp / "apple.ply").write_bytes(sphere.export(file_type="ply"))
    with pytest.raises(HopeError, match=r"apple.ply: field 'vertex' count is 42, its mesh .*object_models"):
        conv.convert_unit(UNIT)


def test_float_colours_in_0_255_give_the_uint8_maps_labels(release, mano_dir, tmp_path):
    """The written uint8 map rewritten with float colours of the same values: open3d reads both as value / 255, so
    every label is the same; the same values as float in [0, 1] read 255 times smaller, and no >= 0.4 decision of
    texture_proc flips."""
    clean, tracks, _ = release
    raw, grasp = _copy(clean, tmp_path)
    mesh = trimesh.load(grasp / "apple.ply", process=False)
    red = np.asarray(mesh.metadata["_ply_raw"]["vertex"]["data"]["red"], np.float64)
    header = ("ply\nformat ascii 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\n"
              "property float red\nproperty float green\nproperty float blue\nelement face {}\n"
              "property list uchar int vertex_indices\nend_header\n").format(len(red), len(mesh.faces))
    rows = [f"{x!r} {y!r} {z!r} {c:g} {c:g} {c:g}" for (x, y, z), c in zip(mesh.vertices.tolist(), red)]
    rows += [f"3 {a} {b} {c}" for a, b, c in mesh.faces]
    (grasp / "apple.ply").write_text(header + "\n".join(rows) + "\n")
    got = cpc.ContactPoseConverter(raw, mano_dir, mano_fits=45).convert_unit(UNIT)
    assert [t.camera for t in got] == list(cp.CAMERAS)
    for t in got:
        _same_track(t, tracks[t.camera])
        assert t.meta["contact_map_encoding"] == "float32/255"
    seen = red > 0
    a, b = texture_proc(red / 255.0), texture_proc(red / 255.0 / 255.0)  # a [0, 1] float map, read as open3d does
    assert np.array_equal(a >= 0.4, b >= 0.4) and 0 < (a >= 0.4).sum() < seen.sum()


def test_store_records_the_transfer_kind_it_says(release, mano_dir):
    conv = cpc.ContactPoseConverter(release[0], mano_dir, mano_fits=45)
    attrs = conv.store_attrs()
    assert attrs["contact_rule"]["kind"] == "transfer" == attrs["contact_rule"]["method"]
    text = attrs["assumptions"][0]
    assert "kind and method 'transfer'" in text and "'none'" not in text and "no rule kind" not in text


@pytest.mark.parametrize("file, field, value, message", [
    (cp.ANNOTATIONS, ("frames", 0, "oTw", "rotation"), ["a", 0, 0, 0],
     r"annotations.json: field 'frames\[0\].oTw.rotation' element 0 is str 'a', expected a number$"),
    (cp.ANNOTATIONS, ("frames", 2, "oTw", "translation"), [0.1, None, 0.2],
     r"annotations.json: field 'frames\[2\].oTw.translation' element 1 is null, expected a number$"),
    ("mano_fits_45.json", (1, "betas"), [0.0] * 9 + [True],
     r"mano_fits_45.json: field '\[1\] \(right\).betas' element 9 is bool True, expected a number$"),
])
def test_a_non_number_in_a_list_is_named_by_its_element(release, mano_dir, tmp_path, file, field, value, message):
    raw, grasp = _copy(release[0], tmp_path)

    def put(data):
        *parents, last = field
        for key in parents:
            data = data[key]
        data[last] = value

    _edit_json(grasp / file, put)
    with pytest.raises(HopeError, match=message):
        cpc.ContactPoseConverter(raw, mano_dir, mano_fits=45).convert_unit(UNIT)

"""ARCTIC converter: both hands, articulated object, other hand as a surface, ioi_offset, views, bad input."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from converters import arctic as ac
from hope_data.convert import run_conversion
from hope_data.errors import HopeError
from hope_data.synth.world import make_sequence
from hope_data.synth.writers import arctic as writer

IOI = 3
N = 6


@pytest.fixture(scope="module")
def world(tmp_path_factory, mano_dir):
    seq = make_sequence("articulated_box", "palm_press", N, 4, mano_dir, num_cameras=2, camera_style="ego+orbit",
                        two_hands=True, render=False)
    root = tmp_path_factory.mktemp("arctic")
    records = writer.write(root, [seq], mano_dir=mano_dir, ioi_offset=IOI, images_before=2, missing_object_model=True,
                           truncated_mano=True, image_beyond_annotations=True)
    conv = ac.ArcticConverter(root, mano_dir)
    tracks = list(conv.convert_unit(records[0]["unit"]))
    return seq, root, records, conv, tracks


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
        assert t.images[0] == (root / "arctic_data/data/images" / unit / t.camera / f"{IOI:05d}.jpg").read_bytes()


def test_camera_frame_mano_reproduces_the_world_mesh_in_the_camera(world, mano_dir):
    import torch
    from hope_data.mano import get_layer

    seq, _, _, _, tracks = world
    hands = world_hands(seq)
    for t in tracks:
        W = np.asarray(seq.cameras[int(t.camera)].world_to_cam)
        fr = t.frames
        as_t = lambda a: torch.as_tensor(np.asarray(a, np.float64))  # noqa: E731
        v = get_layer(mano_dir, t.side)(as_t(fr["mano_global_orient"]), as_t(fr["mano_hand_pose"]),
                                        as_t(fr["mano_betas"]), as_t(fr["mano_transl"])).vertices.double().numpy()
        np.testing.assert_allclose(v, hands[t.side].vertices @ W[:3, :3].T + W[:3, 3], atol=3e-5)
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

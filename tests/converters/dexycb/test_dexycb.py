"""DexYCB converter: labels against brute force on the world's meshes, PCA pose, sentinels, left hand
(posed with DexYCB's own left MANO model), splits, bad input skipped and reported."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from converters.dexycb import convert as dx
from converters.conversion import run_conversion
from hope_data.store import open_store
from converters.dexycb.synth import PLAN as DEXYCB_PLAN
from hope_data.synth.world import make_sequence
from converters.dexycb import synth as writer

SENTINEL = 2


@pytest.fixture(scope="module")
def world(tmp_path_factory, mano_dir):
    seqs = [make_sequence("box", "wrap", 6, 0, mano_dir, num_cameras=2, render=False, camera_fovs=writer.CAMERA_FOVS_DEG),
            make_sequence("cylinder", "pinch", 6, 1, mano_dir, side="left", num_cameras=2, render=False,
                          camera_fovs=writer.CAMERA_FOVS_DEG, left_model=writer.left_model())]
    root = tmp_path_factory.mktemp("dexycb")
    records = writer.write(root, seqs, mano_dir=mano_dir, sentinel_frames=(SENTINEL,), missing_object_model=True,
                           no_mano_sides=True, truncated_npz=True, fewer_images=True)
    conv = dx.DexYCBConverter(root, mano_dir)
    tracks = {r["unit"]: list(conv.convert_unit(r["unit"])) for r in records if r["case"] == ""}
    return seqs, root, records, conv, tracks


def brute_contact(seq, f):
    """HACO's rule on the world meshes: trimesh closest point, world frame, strict < 10 mm."""
    part = seq.parts[0]
    T = part.part_to_world[f]
    mesh = trimesh.Trimesh(part.vertices @ T[:3, :3].T + T[:3, 3], part.faces, process=False)
    return trimesh.proximity.closest_point(mesh, seq.hand.vertices[f])[1] < 0.01


def test_labels_equal_brute_force_and_are_shared_by_cameras(world):
    seqs, _, records, _, tracks = world
    for r in records[:2]:
        seq, ts = seqs[r["index"]], tracks[r["unit"]]
        assert len(ts) == 2 and {t.camera for t in ts} == set(dx.SERIALS[:2])
        for f in range(seq.num_frames):
            if f == SENTINEL:
                continue
            expected = brute_contact(seq, f)
            for t in ts:
                np.testing.assert_array_equal(t.frames["contact"][f], expected)
        assert any(t.frames["contact"].any() for t in ts)
        np.testing.assert_array_equal(ts[0].frames["contact"], ts[1].frames["contact"])


def test_sentinel_frames_have_no_mano_and_no_labels(world):
    for ts in world[4].values():
        for t in ts:
            fr = t.frames
            assert not fr["mano_valid"][SENTINEL] and not fr["contact_valid"][SENTINEL].any()
            assert np.isnan(fr["object_distance_mm"][SENTINEL].astype(np.float32)).all()
            others = np.arange(6) != SENTINEL
            assert fr["mano_valid"][others].all() and fr["contact_valid"][others].all()
            assert not fr["pressure_valid"].any()


def test_pca_pose_expands_to_the_known_axis_angle(world, mano_dir):
    from hope_data.mano import load_mano_arrays

    seqs, root, records, _, tracks = world
    for r in records[:2]:
        seq, t = seqs[r["index"]], tracks[r["unit"]][1]
        arrays = load_mano_arrays(mano_dir, seq.hand.side)
        with np.load(root / r["unit"] / t.camera / "labels_000000.npz") as z:
            pca = z["pose_m"][0, 3:48].astype(np.float64)
        # independent expansion: mean + coefficients @ components (flat_hand_mean=False convention)
        np.testing.assert_allclose(arrays.hands_mean + pca @ arrays.hands_components, seq.hand.hand_pose[0], atol=2e-5)
        assert not np.allclose(pca, seq.hand.hand_pose[0] - arrays.hands_mean, atol=1e-3)  # really a PCA basis
        ok = t.frames["mano_valid"]
        np.testing.assert_allclose(t.frames["mano_hand_pose"][ok], seq.hand.hand_pose[ok], atol=2e-5)
        # the camera-frame orientation is the camera rotation composed with the world orientation
        R = np.asarray(seq.cameras[1].world_to_cam)[:3, :3]
        expect = Rotation.from_matrix(R @ Rotation.from_rotvec(seq.hand.global_orient[ok]).as_matrix())
        got = Rotation.from_rotvec(t.frames["mano_global_orient"][ok].astype(np.float64))
        assert np.all((expect.inv() * got).magnitude() < 1e-5)
        np.testing.assert_allclose(t.frames["mano_betas"][ok], np.broadcast_to(seq.hand.betas, (ok.sum(), 10)), atol=1e-6)


def test_left_hand_sequence_keeps_its_side_and_its_own_model(world, mano_dir):
    from hope_data.mano import get_layer
    import torch

    seqs, _, records, _, tracks = world
    t = tracks[records[1]["unit"]][0]
    assert t.side == "left" and seqs[1].hand.side == "left"
    fr = t.frames
    f = 0
    layer = get_layer(mano_dir, "left", left_model="as-released")
    as_t = lambda a: torch.as_tensor(np.asarray(a, np.float64)[None])  # noqa: E731
    verts = layer(as_t(fr["mano_global_orient"][f]), as_t(fr["mano_hand_pose"][f]), as_t(fr["mano_betas"][f]),
                  as_t(fr["mano_transl"][f])).vertices[0].double().numpy()
    W = np.asarray(seqs[1].cameras[0].world_to_cam)
    np.testing.assert_allclose(verts, seqs[1].hand.vertices[f] @ W[:3, :3].T + W[:3, 3], atol=2e-5)


LEFT_FRAMES = 14  # dex-ycb-toolkit issue 28 measured 438 of 10,892 (14 x 778) vertex-frames


@pytest.fixture(scope="module")
def left_world(tmp_path_factory, mano_dir):
    """A left-handed DexYCB sequence posed as DexYCB's annotations are (the world's DexYCB plan)."""
    seq = make_sequence("cylinder", "wrap", LEFT_FRAMES, 3, mano_dir, side="left", num_cameras=2, render=False,
                        camera_fovs=writer.CAMERA_FOVS_DEG, left_model=DEXYCB_PLAN["left_model"])
    root = tmp_path_factory.mktemp("dexycb_left")
    unit = writer.write(root, [seq], mano_dir=mano_dir)[0]["unit"]
    return seq, root, unit


def test_left_model_is_the_one_dexycb_was_fitted_with():
    # dex-ycb-toolkit issue 28: manopth's left model, without the shapedirs fix
    assert dx.LEFT_MODEL == "as-released" == DEXYCB_PLAN["left_model"] == writer.left_model()


def test_left_hand_labels_equal_the_worlds_and_the_fixed_model_disagrees(left_world, mano_dir, monkeypatch):
    """The converter's contact on a left hand equals the world's own labels (its distances to the
    object, computed when it built the sequence); posing the same annotations with the fixed left
    model moves vertices by millimetres and changes labels."""
    seq, root, unit = left_world
    assert seq.hand.side == "left"
    shown = np.asarray(seq.hand.present, bool)
    assert shown.sum() >= LEFT_FRAMES - 2 and seq.contact[shown].any()
    tracks = dx.DexYCBConverter(root, mano_dir).convert_unit(unit)
    for t in tracks:
        assert t.side == "left"
        np.testing.assert_array_equal(t.frames["contact_valid"], np.repeat(shown[:, None], 778, 1))
        np.testing.assert_array_equal(t.frames["contact"][shown], seq.contact[shown])
    monkeypatch.setattr(dx, "LEFT_MODEL", "fixed")
    fixed = dx.DexYCBConverter(root, mano_dir).convert_unit(unit)[0].frames["contact"]
    differ = int((fixed[shown] != seq.contact[shown]).sum())
    print(f"fixed left model: {differ} of {shown.sum() * 778} vertex-frames disagree with the world's labels")
    assert differ > 0


def test_track_fields_camera_and_frames(world, mano_dir):
    seqs, root, records, _, tracks = world
    t = tracks[records[0]["unit"]][0]
    K = seqs[0].cameras[0].K
    np.testing.assert_allclose(t.frames["camera_K"][0], K, rtol=1e-6)
    np.testing.assert_array_equal(t.frames["source_frame"], np.arange(6))
    assert t.images[0] == (root / records[0]["unit"] / t.camera / "color_000000.jpg").read_bytes()
    d = t.frames["object_distance_mm"].astype(np.float32)
    ok = t.frames["contact_valid"]
    assert np.all((d[ok] >= 0) & (d[ok] <= 50.0))


def test_official_split_rules():
    s = dx.dexycb_split
    assert [s("s0", 0, 3, 4), s("s0", 1, 0, 9), s("s0", 2, 0, 4), s("s0", 9, 7, 3)] == ["val", "val", "test", "train"]
    assert [s("s1", 6, 0, 0), s("s1", 7, 0, 0), s("s1", 8, 0, 0), s("s1", 9, 0, 0)] == ["val", "test", "test", "train"]
    assert [s("s2", 0, 6, 0), s("s2", 0, 7, 0), s("s2", 0, 5, 0)] == ["val", "test", "train"]
    assert [s("s3", 0, 0, 15), s("s3", 0, 0, 99), s("s3", 0, 0, 35), s("s3", 0, 0, 14)] == ["val", "val", "test", "train"]
    # counts per (subject, camera, sequence) sample, from the table in dex_ycb.py
    counts = {}
    for setup in dx.SETUPS:
        c = {"train": 0, "val": 0, "test": 0}
        for subj in range(10):
            for cam in range(8):
                for q in range(100):
                    c[s(setup, subj, cam, q)] += 1
        counts[setup] = c
    assert counts["s0"] == {"train": 6400, "val": 320, "test": 1280}
    assert counts["s1"] == {"train": 5600, "val": 800, "test": 1600}
    assert counts["s2"] == {"train": 6000, "val": 1000, "test": 1000}
    assert counts["s3"] == {"train": 6000, "val": 800, "test": 1200}


def test_bad_sequences_are_skipped_and_reported(world, tmp_path):
    _, root, records, conv, _ = world
    report = run_conversion(conv, tmp_path / "store", progress=False)
    failed = report.manifest["failed_units"] if "failed_units" in report.manifest else report.failed
    by_case = {r["case"]: r["unit"] for r in records}
    assert set(report.failed) == {by_case[c] for c in ("missing_object_model", "no_mano_sides", "truncated_npz",
                                                       "fewer_images")}
    assert "textured_simple.obj" in report.failed[by_case["missing_object_model"]]
    assert "'mano_sides'" in report.failed[by_case["no_mano_sides"]]
    assert "labels_000001.npz" in report.failed[by_case["truncated_npz"]]
    assert "fewer images than annotations" in report.failed[by_case["fewer_images"]]
    assert all("\n" not in m for m in failed.values())
    store = open_store(tmp_path / "store")
    assert len(store.tracks) == 4 and store.attrs["contact_rule"]["threshold_mm"] == 10.0
    assert store.attrs["pressure_unit"] == "kPa" and store.attrs["mano_origin"] == "ground_truth"
    assert store.attrs["mano_left_model"] == "as-released"
    json.dumps(store.attrs)


# ---------------------------------------------------------------------------------------------- raw checks

def _mutated(world, tmp_path, serials, frame, **changes):
    """A copy of the raw tree with labels_<frame>.npz of the first sequence changed in `serials`."""
    import shutil

    _, root, records, _, _ = world
    raw = tmp_path / "raw"
    shutil.copytree(root, raw)
    unit = records[0]["unit"]
    for serial in serials:
        path = raw / unit / serial / f"labels_{frame:06d}.npz"
        with np.load(path) as z:
            arrays = {k: z[k].copy() for k in z.files}
        for key, change in changes.items():
            change(arrays[key])
        np.savez_compressed(path, **arrays)
    return raw, unit


def _nan(a):
    a[...] = np.nan


@pytest.mark.attack("DexYCB labels npz whose grasped object's pose_y is NaN in every camera on one frame",
                    "that frame's contact is invalid in every camera (not a clamped 'no contact'); its MANO and "
                    "the other frames are unchanged")
def test_nan_object_pose_makes_the_frame_unlabelled(world, tmp_path, mano_dir):
    raw, unit = _mutated(world, tmp_path, dx.SERIALS[:2], 3, pose_y=lambda a: a.__setitem__(1, np.nan))
    clean = world[4][unit]
    got = dx.DexYCBConverter(raw, mano_dir).convert_unit(unit)
    for t, ref in zip(got, clean):
        assert ref.frames["contact_valid"][3].all()  # labelled before the attack
        assert not t.frames["contact_valid"][3].any() and not t.frames["contact"][3].any()
        assert np.isnan(t.frames["object_distance_mm"][3].astype(np.float32)).all()
        assert t.frames["mano_valid"][3] and t.meta["masked_frames"] == {"object_pose": [3]}
        others = np.arange(6) != 3
        for k in ("contact", "contact_valid", "object_distance_mm", "mano_valid", "mano_hand_pose"):
            np.testing.assert_array_equal(t.frames[k][others], ref.frames[k][others])


@pytest.mark.attack("DexYCB pose_y that is not a rotation (scaled by 2) in the reference camera only",
                    "the frame's labels come from the other camera, equal to the clean conversion")
def test_absurd_object_pose_in_one_camera_uses_another(world, tmp_path, mano_dir):
    raw, unit = _mutated(world, tmp_path, dx.SERIALS[:1], 3, pose_y=lambda a: a.__setitem__(1, 2 * a[1]))
    clean = world[4][unit]
    got = dx.DexYCBConverter(raw, mano_dir).convert_unit(unit)
    assert got[0].meta["label_camera"][3] == dx.SERIALS[1] and clean[0].meta["label_camera"][3] == dx.SERIALS[0]
    for t, ref in zip(got, clean):
        np.testing.assert_array_equal(t.frames["contact"], ref.frames["contact"])
        np.testing.assert_array_equal(t.frames["contact_valid"], ref.frames["contact_valid"])


@pytest.mark.attack("DexYCB pose_m with a NaN (and, in a second run, a 1e6 m translation) in one camera on one frame",
                    "that camera's frame loses its MANO and its labels; the other camera keeps both, labelled from "
                    "its own pose")
@pytest.mark.parametrize("change", [_nan, lambda a: a.__setitem__((0, 50), 1e6)])
def test_bad_hand_pose_masks_that_camera_frame(world, tmp_path, mano_dir, change):
    raw, unit = _mutated(world, tmp_path, dx.SERIALS[:1], 4, pose_m=change)
    clean = world[4][unit]
    got = dx.DexYCBConverter(raw, mano_dir).convert_unit(unit)
    bad, good = got
    assert not bad.frames["mano_valid"][4] and not bad.frames["contact_valid"][4].any()
    assert np.all(bad.frames["mano_hand_pose"][4] == 0) and bad.meta["masked_frames"] == {"mano": [4]}
    assert good.frames["mano_valid"][4] and good.meta["label_camera"][4] == dx.SERIALS[1]
    np.testing.assert_array_equal(good.frames["contact"], clean[1].frames["contact"])


@pytest.mark.attack("DexYCB colour image cut in half in one camera",
                    "that camera's track is skipped and reported with the file named; the other camera's track "
                    "converts with the same labels")
def test_truncated_image_costs_its_camera(world, tmp_path, mano_dir):
    raw, unit = _mutated(world, tmp_path, [], 0)
    jpg = raw / unit / dx.SERIALS[1] / "color_000002.jpg"
    jpg.write_bytes(jpg.read_bytes()[:1000])
    clean = world[4][unit]
    got = dx.DexYCBConverter(raw, mano_dir).convert_unit(unit)
    assert [t.camera for t in got] == [dx.SERIALS[0]]
    assert got[0].meta["skipped_tracks"] == {f"{unit}/{dx.SERIALS[1]}":
                                             f"{jpg}: truncated JPEG (no FF D9 end-of-image marker, 1000 bytes)"}
    for k, v in clean[0].frames.items():
        np.testing.assert_array_equal(got[0].frames[k], v)


def test_stored_distances_reproduce_the_stored_contact(world):
    for ts in world[4].values():
        for t in ts:
            ok = t.frames["contact_valid"]
            d = t.frames["object_distance_mm"].astype(np.float64)
            np.testing.assert_array_equal(d[ok] < 10.0, t.frames["contact"][ok])


def test_incomplete_subject_is_warned_once_before_the_workers(world, tmp_path, mano_dir, capfd, monkeypatch):
    from converters.conversion import run_conversion

    _, root, records, _, _ = world
    monkeypatch.setattr(dx, "_WARNED_SUBJECTS", set())
    run_conversion(dx.DexYCBConverter(root, mano_dir), tmp_path / "out", workers=2, progress=False)
    err = capfd.readouterr().err
    subjects = {r["unit"].split("/")[0] for r in records}
    lines = [line for line in err.splitlines() if "s0/s3 split indices assume the folder is complete" in line]
    assert len(lines) == len(subjects)  # one per subject, from the main process, not one per worker or sequence
    assert all(f"sequences, expected {dx.SEQUENCES_PER_SUBJECT}" in line for line in lines)


def test_provenance_records_each_own_option_under_its_name(world):
    """converter.arguments (the manifest's converter.arguments) has one key per option of `hope-convert dexycb`
    besides RAW and --mano-dir (recorded as the MANO files' sha256 instead), named as the option is."""
    import inspect

    conv = world[3]
    own = [name for name in inspect.signature(dx.command.build).parameters if name not in ("raw", "mano_dir")]
    assert list(conv.arguments) == own == ["setup", "threshold_mm", "clamp_mm", "all_objects", "split"]

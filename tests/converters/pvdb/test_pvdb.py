"""PVDB lifting: per-vertex kPa checked against PV's own image-space route (OpenCV homography + remap)."""
from __future__ import annotations

import json
import pickle

import cv2
import numpy as np
import pytest

from converters.conversion import run_conversion
from converters.pvdb import convert as pvdb
from hope_data import pad as pad_geometry
from hope_data.errors import HopeError
from hope_data.store import open_store
from converters.pvdb import synth as pvdb_synth
from converters.pvdb import synth as writer
from tests.converters.pvdb.test_synth_writer_pvdb import pad_sequence, rect_map


def opencv_reference(verts_cam, cal, kpa):
    """PV's route: foot of each vertex on the pad plane -> image (K, no distortion) -> H^-1 -> remap."""
    mv = np.array(cal["ModelViewMatrix"])
    R, t = mv[:3, :3], mv[:3, 3] / 1000
    K = np.array([[cal["fx"], 0, cal["cx"]], [0, cal["fy"], cal["cy"]], [0, 0, 1]])
    corners3 = np.float32([[0.149, -0.001, 0.251], [0.014, -0.001, 0.251], [0.014, -0.001, 0.016], [0.149, -0.001, 0.016]])
    corners2 = np.float32([[185, 0], [185, 105], [0, 105], [0, 0]])
    img, _ = cv2.projectPoints(corners3, cv2.Rodrigues(R)[0], t, K, np.array([]))
    H, _ = cv2.findHomography(corners2, img[:, 0, :])
    n = R @ np.array([0, 1.0, 0])
    p0 = R @ np.array([0, -0.001, 0]) + t
    foot = verts_cam - ((verts_cam - p0) @ n)[:, None] * n
    height = np.abs((verts_cam - p0) @ n)
    uv = foot @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    sens = cv2.perspectiveTransform(uv[None].astype(np.float64), np.linalg.inv(H))[0]  # (col, row)
    val = cv2.remap(kpa.astype(np.float32), sens[:, 0:1].astype(np.float32), sens[:, 1:2].astype(np.float32),
                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)[:, 0]
    return val, sens, height


def read_kpa(seq_dir, t):
    with open(seq_dir / "force" / f"{t:05d}.pkl", "rb") as f:
        return pickle.load(f) / 2.7125  # our own fixture file


@pytest.fixture(scope="module")
def converted(tmp_path_factory, mano_dir):
    raw = tmp_path_factory.mktemp("pvdb")
    seqs = [pad_sequence(mano_dir, frames=3, pressure=rect_map(3, (35, 70), (70, 115), 12.0), seq_id="flat"),
            pad_sequence(mano_dir, side="left", frames=3, tilt_deg=12.0, lift_m=0.002, seq_id="tilt")]
    records = writer.write(raw, seqs, split="test", missing_metadata=True, wrong_shape_force=True,
                           no_side_name=True, retake=True, excluded_sequence=True, nan_force=True, truncated_jpeg=True)
    estimates = raw / "estimates"
    names = [r["name"] for r in records]
    pvdb_synth.write_camera_estimates(estimates, [seqs[r["index"]] for r in records], fmt="hope", mano_dir=mano_dir, names=names,
                     missing_frames=(1,))
    out = raw / "store"
    conv = pvdb.PVDBConverter(raw, estimates=estimates, estimates_format="hope", mano_dir=mano_dir)
    report = run_conversion(conv, out, progress=False)
    return raw, seqs, records, out, report, conv


def test_counts_to_kpa():
    assert np.isclose(pvdb.counts_to_kpa(2.7125), 1.0)
    assert np.isclose(pvdb.counts_to_kpa(1736.0), 640.0)  # 1 N over one 1.25 mm sensel


def test_units_split_and_reports(converted):
    raw, seqs, records, out, report, conv = converted
    assert any("calibration" in u for u in conv.excluded) and not any("calibration" in u for u in conv.units())
    failed = report.failed
    assert any("metadata.json missing" in v for k, v in failed.items() if k.endswith("_nometa"))
    assert any("(185, 105)" in v and "00001.pkl" in v for k, v in failed.items() if k.endswith("_badforce"))
    assert any("no hand side in the sequence folder name" in v for k, v in failed.items() if "noside" in k)
    assert any("00001.pkl" in v and "not finite" in v for k, v in failed.items() if k.endswith("_nanforce"))
    store = open_store(out)
    assert not any(x in t.sequence for t in store.tracks for x in ("nometa", "badforce", "nanforce"))  # nothing half-published
    assert {t.split for t in store.tracks} == {"test"}
    assert any(t.sequence.endswith("_retake") for t in store.tracks)
    assert len(store.tracks) == 4 * 4  # flat, tilt, retake, badjpeg x 4 cameras
    assert store.attrs["contact_rule"] == {"kind": "force", "threshold": 1.0, "unit": "kPa"}
    assert store.attrs["pressure_unit"] == "kPa" and store.attrs["mano_origin"] == "hope"
    # PVDB's MANO is an estimate set: the reconstructors' left model
    assert store.attrs["mano_left_model"] == "fixed" == pvdb.LEFT_MODEL


def test_palm_side_is_recorded_and_bounds_the_labels(converted, mano_dir):
    """The store records, per side, the palm side its pressure is lifted onto; the recorded normal is
    the joints' cross product (computed here from J_regressor and the template), and every vertex
    with a pressure label is one of the recorded number of palm-side vertices."""
    from hope_data.mano import load_mano_arrays

    raw, seqs, records, out, report, conv = converted
    store = open_store(out)
    recorded = store.attrs["palm_side"]
    assert set(recorded) == {"right", "left"}
    labelled = {"right": np.zeros(778, bool), "left": np.zeros(778, bool)}
    for info in store.tracks:
        labelled[info.side] |= store.track_frames(info.index)["pressure_valid"].any(0)
    for side, rec in recorded.items():
        arrays = load_mano_arrays(mano_dir, side, left_model="fixed")
        J = np.asarray(arrays.J_regressor) @ arrays.v_template
        n = np.cross(J[1] - J[0], J[7] - J[0]) * (1 if side == "right" else -1)  # index / little MCP about the wrist
        np.testing.assert_allclose(rec["normal"], n / np.linalg.norm(n), atol=1e-6)
        assert rec["side"] == side and "joints" in rec["rule"]
        _, palmar, _, _ = pad_geometry.mano_for(str(mano_dir), side)
        assert rec["palmar_vertices"] == len(palmar) and 0 < len(palmar) < 778
        assert labelled[side].any() and not labelled[side][np.setdiff1d(np.arange(778), palmar)].any()
        # palm side: the recorded normal points from the hand's centre towards the palmar vertices
        centre = arrays.v_template.mean(0)
        assert (arrays.v_template[palmar] - centre).mean(0) @ rec["normal"] > 0


def test_flat_hand_values_match_pv_route(converted, mano_dir):
    raw, seqs, records, out, report, conv = converted
    store = open_store(out)
    layer, palmar, faces, arrays = pad_geometry.mano_for(str(mano_dir), "right")
    seq = seqs[0]
    seq_dir = raw / "data" / records[0]["unit"]
    meta = json.loads((seq_dir / "metadata.json").read_text())
    checked = 0
    for info in store.tracks:
        if not info.sequence.endswith(records[0]["name"]):
            continue
        c = info.camera
        fr = store.track_frames(info.index)
        cam = seq.cameras[int(c)]
        assert not fr["mano_valid"][1] and not fr["pressure_valid"][1].any() and not fr["contact_valid"][1].any()
        for t in (0, 2):
            verts_cam = seq.hand.vertices[t] @ cam.world_to_cam[:3, :3].T + cam.world_to_cam[:3, 3]
            ref, sens, height = opencv_reference(verts_cam, meta["camera_calibrations"][c], read_kpa(seq_dir, t))
            on = (sens[:, 0] >= 0) & (sens[:, 0] <= 185) & (sens[:, 1] >= 0) & (sens[:, 1] <= 105)
            expect_valid = np.zeros(778, bool)
            expect_valid[palmar] = on[palmar]
            assert np.array_equal(fr["pressure_valid"][t], expect_valid)
            v = fr["pressure_valid"][t]
            assert np.allclose(fr["pressure"][t][v], ref[v], atol=2e-3)
            # the known region (synthetic rows 35-69, cols 70-114 = PV rows 34.0-67.1, cols 68.9-112.2):
            # 12 kPa well inside it, 0 well outside
            deep = v & (sens[:, 1] > 35) & (sens[:, 1] < 66) & (sens[:, 0] > 70) & (sens[:, 0] < 111)
            far = v & ((sens[:, 1] < 33) | (sens[:, 1] > 69) | (sens[:, 0] < 67.5) | (sens[:, 0] > 114))
            assert deep.sum() > 20 and far.sum() > 20
            assert np.allclose(fr["pressure"][t][deep], 12.0, atol=1e-3) and np.all(fr["pressure"][t][far] == 0)
            assert np.array_equal(fr["contact"][t], v & (fr["pressure"][t] > 1.0))
            checked += 1
    assert checked == 8


def test_tilted_left_hand_and_max_height(converted, mano_dir, tmp_path):
    raw, seqs, records, out, report, conv = converted
    seq = seqs[1]
    rec = records[1]
    seq_dir = raw / "data" / rec["unit"]
    meta = json.loads((seq_dir / "metadata.json").read_text())
    conv_h = pvdb.PVDBConverter(raw, estimates=raw / "estimates", estimates_format="hope", mano_dir=mano_dir,
                                max_height_mm=8.0)
    tracks = list(conv_h.convert_unit(rec["unit"]))
    assert [t.side for t in tracks] == ["left"] * 4
    _, palmar, _, _ = pad_geometry.mano_for(str(mano_dir), "left")
    for tr in tracks:
        cam = seq.cameras[int(tr.camera)]
        verts_cam = seq.hand.vertices[0] @ cam.world_to_cam[:3, :3].T + cam.world_to_cam[:3, 3]
        ref, sens, height = opencv_reference(verts_cam, meta["camera_calibrations"][tr.camera], read_kpa(seq_dir, 0))
        on = (sens[:, 0] >= 0) & (sens[:, 0] <= 185) & (sens[:, 1] >= 0) & (sens[:, 1] <= 105) & (height <= 0.008)
        expect = np.zeros(778, bool)
        expect[palmar] = on[palmar]
        got = tr.frames["pressure_valid"][0]
        assert np.array_equal(got, expect)
        assert 0 < got.sum() < len(palmar)  # the tilt lifts part of the palm above 8 mm
        assert np.allclose(tr.frames["pressure"][0][got], ref[got], atol=2e-3)


def test_backprojection_reproduces_contact_region(converted, mano_dir):
    raw, seqs, records, out, report, conv = converted
    seq = pad_sequence(mano_dir, frames=1, seq_id="bp")  # smooth 20 kPa blob under the palm
    layer, palmar, faces, arrays = pad_geometry.mano_for(str(mano_dir), "right")
    kpa = writer.resample_to_pv_grid(seq.pad_pressure_kpa)[0]
    cam = seq.cameras[0]
    mv = writer.model_view_mm(cam.world_to_cam, writer.pv_world_from_synth(seq))
    pc = pad_geometry.PadCamera.from_extrinsics(writer.camera_intrinsics_out(cam), mv[:3, :3], mv[:3, 3] / 1000)
    verts = seq.hand.vertices[0] @ cam.world_to_cam[:3, :3].T + cam.world_to_cam[:3, 3]
    p, pv = pvdb.lift_pressure(verts[None], pc, pvdb.pad_maps_padded(kpa[None]), palmar, np.ones(1, bool))
    back = pad_geometry.backproject_to_pad(verts, p[0], faces, pc, pv[0])
    gt_c, bp_c = kpa > 1.0, back > 1.0
    iou = (gt_c & bp_c).sum() / (gt_c | bp_c).sum()
    assert iou >= 0.85, iou
    from hope_data.metrics import PadMapIoU

    m = PadMapIoU()
    m.update(back, kpa)
    assert m.compute()["pad_contact_iou"] == pytest.approx(iou)
    assert 0.8 < m.compute()["pad_volumetric_iou"] <= 1.0
    # splatting a constant reproduces the constant wherever the palmar surface covers the pad
    const = pad_geometry.backproject_to_pad(verts, np.full(778, 5.0), faces, pc, pv[0])
    assert np.allclose(const[const > 0], 5.0)


def test_pad_coords_of_known_sensels():
    R = cv2.Rodrigues(np.array([0.9, 0.2, -0.3]))[0]
    t = np.array([0.05, -0.02, 0.7])
    cam = pad_geometry.PadCamera.from_extrinsics(np.eye(3), R, t)
    r, c = np.array([0, 105, 30.5, 77.25]), np.array([0, 185, 100.0, 3.5])
    world = np.stack([0.149 - 0.135 * r / 105, np.full(4, -0.001 + 0.004), 0.016 + 0.235 * c / 185], 1)
    got = cam.pad_coords(world @ R.T + t)
    assert np.allclose(got[:, :2], np.stack([r, c], 1)) and np.allclose(np.abs(got[:, 2]), 0.004)
    # bilinear with index = coordinate, zero border beyond the last sensel
    m = np.arange(105 * 185, dtype=np.float32).reshape(1, 105, 185)
    pad = pvdb.pad_maps_padded(m)
    rows, cols = np.array([[10.25, 104.5, -0.5, 3.0]]), np.array([[20.5, 7.0, 4.0, 184.5]])
    got = pvdb.sample_bilinear(pad, rows, cols)[0]
    assert np.isclose(got[0], m[0, 10, 20] * 0.375 + m[0, 10, 21] * 0.375 + m[0, 11, 20] * 0.125 + m[0, 11, 21] * 0.125)
    assert np.isclose(got[1], 0.5 * m[0, 104, 7]) and np.isclose(got[2], 0.5 * m[0, 0, 4])
    assert np.isclose(got[3], 0.5 * m[0, 3, 184])


def test_force_pickle_with_other_class_is_refused(tmp_path):
    p = tmp_path / "00000.pkl"
    with open(p, "wb") as f:
        pickle.dump({"force": np.zeros((105, 185), np.float32)}, f)
    with pytest.raises(HopeError, match="dict"):
        pvdb.read_force(p)

    class Sneaky:
        def __reduce__(self):
            return (print, ("pwned",))

    with open(p, "wb") as f:
        pickle.dump(Sneaky(), f)
    with pytest.raises(HopeError, match="builtins.print"):
        pvdb.read_force(p)


def test_sequence_side_rules():
    side = pvdb.sequence_side
    assert side("test/9099_test_person/press_index_right") == "right"
    assert side("press_index_left_retake") == "left"
    assert side("test/9099_test_person/type_ipad_5x_both") == "left" and side("type_ipad_5x_both(2)") == "right"
    # the name has none: the whole relative path, as PV's sequence_to_handedness falls back to
    assert side("test/9098_lefty_lou/pinch_noside") == "left"
    assert side("right_hand/9099_test_person/pinch_noside") == "right"
    assert side("test/9097_wright_amy/press_index_left") == "left"  # the name comes first
    with pytest.raises(HopeError, match=r"^/x/seq: no hand side in the sequence folder name 'pinch_noside' nor in its "
                                        r"path 'test/9099_test_person/pinch_noside'"):
        side("test/9099_test_person/pinch_noside", "/x/seq")
    with pytest.raises(HopeError, match="sequence folder name 'left_then_right' holds both 'left' and 'right'"):
        side("test/9099_test_person/left_then_right")  # PV would take 'left'
    with pytest.raises(HopeError, match="path 'test/9097_wright_lefty/pinch' holds both"):
        side("test/9097_wright_lefty/pinch")
    with pytest.raises(HopeError, match="two-hand sequence"):
        side("test/9099_test_person/type_sentence_5x_both")


def test_side_only_in_a_parent_folder(converted, mano_dir, tmp_path):
    """A sequence folder whose name has no side converts with the side its participant folder's name
    gives, with the labels of the same left sequence under a side-bearing name."""
    raw, seqs, records, out, report, conv = converted
    root = tmp_path / "raw"
    participant = "9098_lefty_lou"  # not one of PVDB's 36: its fold is not checked
    written = writer.write(root, [seqs[1]], split="test", participant=participant, no_side_name=True)
    noside = next(r for r in written if r["case"] == "no_side")
    assert "left" not in noside["name"] and "right" not in noside["name"]
    pvdb_synth.write_camera_estimates(root / "estimates", [seqs[1]] * len(written), fmt="hope", mano_dir=mano_dir,
                     names=[r["name"] for r in written], participant=participant, missing_frames=(1,))
    c = pvdb.PVDBConverter(root, estimates=root / "estimates", estimates_format="hope", mano_dir=mano_dir)
    got = list(c.convert_unit(noside["unit"]))
    ref = list(conv.convert_unit(records[1]["unit"]))
    assert [t.side for t in got] == ["left"] * 4 and [t.side for t in ref] == ["left"] * 4
    for g, r in zip(got, ref):
        assert g.frames["pressure_valid"].any()
        for k in ("pressure", "pressure_valid", "contact", "mano_valid", "mano_transl"):
            np.testing.assert_array_equal(g.frames[k], r.frames[k])
    # the same folder under a participant whose name has no side either is refused, naming it
    bare = tmp_path / "bare"
    written = writer.write(bare, [seqs[1]], split="test", no_side_name=True)
    unit = next(r for r in written if r["case"] == "no_side")["unit"]
    pvdb_synth.write_camera_estimates(bare / "estimates", [seqs[1]] * len(written), fmt="hope", mano_dir=mano_dir,
                     names=[r["name"] for r in written])
    c = pvdb.PVDBConverter(bare, estimates=bare / "estimates", estimates_format="hope", mano_dir=mano_dir)
    with pytest.raises(HopeError, match=f"^{bare / 'data' / unit}: no hand side"):
        list(c.convert_unit(unit))


def test_estimates_of_wrong_length_fail_the_sequence(converted, mano_dir, tmp_path):
    raw, seqs, records, out, report, conv = converted
    est = tmp_path / "est"
    pvdb_synth.write_camera_estimates(est, [seqs[0]], fmt="hope", mano_dir=mano_dir, names=[records[0]["name"]], extra_frames=4)
    c = pvdb.PVDBConverter(raw, estimates=est, estimates_format="hope", mano_dir=mano_dir)
    with pytest.raises(HopeError, match="cover 7 frames, the video has 3"):
        list(c.convert_unit(records[0]["unit"]))


@pytest.mark.parametrize("fmt", ["hamer", "hawor"])
def test_reconstructor_formats_give_the_same_labels(converted, mano_dir, tmp_path, fmt):
    raw, seqs, records, out, report, conv = converted
    est = tmp_path / "est"
    pvdb_synth.write_camera_estimates(est, [seqs[1]], fmt=fmt, mano_dir=mano_dir, names=[records[1]["name"]])
    c = pvdb.PVDBConverter(raw, estimates=est, estimates_format=fmt, mano_dir=mano_dir)
    got = list(c.convert_unit(records[1]["unit"]))
    ref = list(conv.convert_unit(records[1]["unit"]))
    for g, r in zip(got, ref):
        both = g.frames["mano_valid"] & r.frames["mano_valid"]
        assert both.sum() == 2  # the reference estimates lack frame 1
        assert np.array_equal(g.frames["pressure_valid"][both], r.frames["pressure_valid"][both])
        assert np.allclose(g.frames["pressure"][both], r.frames["pressure"][both], atol=1e-3)
        assert np.allclose(g.frames["mano_transl"][both], r.frames["mano_transl"][both], atol=1e-5)


def test_attach_mano_adds_estimates_and_checksums(converted, mano_dir, tmp_path):
    import shutil

    from converters.attach import attach_mano
    from hope_data.store import file_checksums

    raw, seqs, records, out, report, conv = converted
    store_dir = tmp_path / "store"
    shutil.copytree(out, store_dir)
    manifest = attach_mano(store_dir, raw / "estimates", "hope", "copy", mano_dir=mano_dir)
    store = open_store(store_dir)
    g = store.group["estimates/copy"]
    # the attached per-camera estimates are exact here, so the fused hands equal them wherever the
    # store has one (a camera frame whose JPEG is unusable has no hand in the store)
    keep = store.read("mano_valid")
    assert np.array_equal(g["mano_valid"][:] & keep, keep) and (g["mano_valid"][:] & ~keep).sum() == 1
    assert np.allclose(g["mano_transl"][:][keep], store.read("mano_transl")[keep], atol=1e-5)
    assert manifest["estimates"]["copy"]["format"] == "hope"
    # reconstructor betas: the fixed left model, recorded with the set
    assert g.attrs["hope_estimates"]["mano_left_model"] == "fixed" == manifest["estimates"]["copy"]["mano_left_model"]
    assert manifest["files"] == file_checksums(store_dir, "frames.zarr") | {"README.md": manifest["files"]["README.md"]}
    with pytest.raises(HopeError, match="exists"):
        attach_mano(store_dir, raw / "estimates", "hope", "copy", mano_dir=mano_dir)


def test_eval_pad_projector_matches_direct_backprojection(converted, mano_dir):
    """hope-eval's PVDB hook poses the hand from the batch and splats through the track's camera."""
    import torch

    from hope_data.mano import get_layer
    from hope_model.data import StoreClips
    from hope_model.evaluate import evaluate_dataset

    raw, seqs, records, out, report, conv = converted
    ds = StoreClips(out, clip_len=3, split=None, use_rgb=False, cover_all=True)
    projector = pad_geometry.pad_projector(ds.store, str(mano_dir))
    i = next(k for k, w in enumerate(ds.windows) if ds.store.tracks[w[0]].sequence.endswith("flat_right"))
    sample = ds[i]
    batch = {k: torch.as_tensor(v)[None] for k, v in sample.items()}
    gt = np.where(sample["pressure_valid"], sample["pressure"], 0)[None]
    maps = projector(batch, gt)
    # Direct route: pose with the layer, camera from the track meta, backproject frame by frame.
    track = ds.store.tracks[int(sample["track_index"])]
    w2c = np.asarray(track.meta["world_to_camera_m"])
    K = ds.store.read("camera_K", track.start, track.start + 1)[0].astype(np.float64)
    cam = pad_geometry.PadCamera.from_extrinsics(K, w2c[:3, :3], w2c[:3, 3])
    layer, palmar, faces, _ = pad_geometry.mano_for(str(mano_dir), "right")
    verts = get_layer(str(mano_dir), "right")(torch.as_tensor(sample["global_orient"]), torch.as_tensor(sample["hand_pose"]),
                                               torch.as_tensor(sample["betas"]), torch.as_tensor(sample["transl"])).vertices
    mask = np.zeros(778, bool)
    mask[palmar] = True
    for t in range(3):
        direct = pad_geometry.backproject_to_pad(verts[t].detach().numpy(), gt[0, t], faces, cam, mask)
        np.testing.assert_allclose(maps[0, t], direct, atol=1e-4)
    assert (maps[0][sample["mano_valid"]] > 1.0).any()  # the 12 kPa press shows up on the pad
    # Scored against the measured maps (hope-eval's PVDB protocol), a perfect vertex predictor reaches the
    # store's recorded round-trip ceiling, not 1: the lift loses what the projection cannot give back.
    perfect = lambda b: {"contact_prob": b["contact"].float(), "pressure": b["pressure"]}  # noqa: E731
    zero = lambda b: {"contact_prob": torch.zeros_like(b["pressure"]), "pressure": torch.zeros_like(b["pressure"])}  # noqa: E731
    res = evaluate_dataset(ds, {"perfect": perfect, "zero": zero}, poser=None, use_pose=False, pad_projector=projector,
                           pad_truth=pad_geometry.pad_ground_truth(ds.store))
    ceiling = ds.store.manifest["pvdb"]["pad_roundtrip_ceiling"]
    assert res["perfect"]["pad_contact_iou"] == pytest.approx(ceiling["pad_contact_iou"], abs=2e-3)
    assert res["perfect"]["pad_volumetric_iou"] == pytest.approx(ceiling["pad_volumetric_iou"], abs=2e-3)
    assert res["perfect"]["pad_volumetric_iou"] < 1.0
    assert res["zero"]["pad_contact_iou"] == 0.0


@pytest.mark.attack("one camera's JPEG truncated to half its bytes",
                    "that camera's frame keeps no image bytes, no MANO and no labels (named in the track meta); "
                    "the other cameras' frames and the sequence convert")
def test_truncated_jpeg_masks_one_camera_frame(converted):
    raw, seqs, records, out, report, conv = converted
    bad = next(r for r in records if r["case"] == "truncated_jpeg")
    cam, frame = bad["truncated_jpeg"]
    assert len((raw / "data" / bad["unit"] / f"camera_{cam}" / f"{frame:05d}.jpg").read_bytes()) > 0
    store = open_store(out)
    tracks = [t for t in store.tracks if t.sequence.endswith(bad["name"])]
    assert len(tracks) == 4 and bad["unit"] not in report.failed
    for t in tracks:
        fr = store.track_frames(t.index, images=True)
        hit = t.camera == str(cam)
        assert (fr["images"][frame] == b"") == hit and bool(fr["mano_valid"][frame]) != hit
        assert fr["pressure_valid"][frame].any() != hit and fr["contact_valid"][frame].any() != hit
        assert fr["mano_valid"][0] and fr["images"][0]
        problems = t.meta["raw_value_checks"]["unusable_jpegs"]
        assert list(problems) == ([str(frame)] if hit else []) and all("truncated" in v for v in problems.values())


@pytest.mark.attack("force pickle with a NaN sensel", "the sequence is skipped, its file named in failed_units; "
                    "the other sequences convert")
def test_nan_force_skips_the_sequence(converted):
    raw, seqs, records, out, report, conv = converted
    bad = next(r for r in records if r["case"] == "nan_force")
    assert report.failed[bad["unit"]].endswith("force/00001.pkl: force array is not finite numbers (dtype float32)")
    assert not any(t.sequence.endswith(bad["name"]) for t in open_store(out).tracks)


@pytest.mark.parametrize("fmt, found", [("hawor", "holds 2 camera_<c>.npz file(s) (--estimates-format hope, hamer or wilor)"),
                                        ("hope", "holds 2 camera_<c>/ folder(s) (HaWoR's layout: --estimates-format hawor)")])
def test_wrong_estimates_format_names_what_the_folder_holds(tmp_path, mano_dir, fmt, found):
    est = tmp_path / "estimates" / "9099_p" / "seq"
    est.mkdir(parents=True)
    for c in range(2):
        if fmt == "hawor":
            (est / f"camera_{c}.npz").write_bytes(b"")
        else:
            (est / f"camera_{c}").mkdir()
    (tmp_path / "data").mkdir()
    with pytest.raises(HopeError) as e:
        pvdb.PVDBConverter(tmp_path, estimates=tmp_path / "estimates", estimates_format=fmt, mano_dir=mano_dir)
    assert str(e.value).startswith(f"{tmp_path / 'estimates'}: --estimates-format {fmt} reads ")
    assert str(e.value).endswith(found)


@pytest.mark.attack("PVDB input with implausible values: a force pickle of 3e38 counts, a calibration with fx 0, "
                    "--fps 0 and --fps nan", "a one-line error naming the file and field (the sequence fails, the "
                    "others convert) or the option; nothing becomes a 'valid' label or a zero-focal camera")
def test_implausible_pvdb_values_are_refused(tmp_path, mano_dir):
    import math

    force = tmp_path / "00000.pkl"
    bad = np.zeros((105, 185), np.float32)
    bad[3, 7] = 3e38
    force.write_bytes(pickle.dumps(bad))
    with pytest.raises(HopeError, match=r"00000.pkl: force array holds 3e\+38 counts at row 3, column 7 \(1.106e\+38 kPa\), "
                                         r"beyond any hand's 10000 kPa"):
        pvdb.read_force(force)
    ok = np.full((105, 185), 5.0 * pvdb.KPA_TO_COUNTS, np.float32)
    force.write_bytes(pickle.dumps(ok))
    np.testing.assert_allclose(pvdb.read_force(force) / 2.7125, 5.0, rtol=1e-6)  # PV's counts / 2.7125
    cal = {"ModelViewMatrix": np.eye(4).tolist(), "fx": 0, "fy": 1400.0, "cx": 960.0, "cy": 540.0}
    cal["ModelViewMatrix"][2][3] = 600.0
    with pytest.raises(HopeError, match=r"field 'fx'/'fy' is 0/1400, expected positive focal lengths"):
        pvdb.camera_from_calibration(cal, "metadata.json camera 0")
    (tmp_path / "est").mkdir()
    for fps in (0, -3.0, math.nan, math.inf):
        with pytest.raises(HopeError, match=r"--fps: expected a positive, finite frame rate"):
            pvdb.PVDBConverter(tmp_path, estimates=tmp_path / "est", mano_dir=mano_dir, fps=fps)

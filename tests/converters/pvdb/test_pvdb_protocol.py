"""PVDB, the paper's protocol: pad metrics against the measured maps, multi-view fusion, raw-value checks.

Values are computed another way: the measured maps from the force pickles, the cameras' disagreement
from the estimate files posed by hand, the perfect predictor's score through hope-eval's own hooks.
"""
from __future__ import annotations

import json

import pickle

import numpy as np
import pytest
import torch

from converters.conversion import run_conversion
from converters.pvdb import convert as pvdb
from hope_data import pad as pad_geometry
from hope_data.errors import HopeError
from hope_data.lock import LOCK_FILE
from hope_data.store import MANIFEST, open_store
from converters.pvdb import synth as writer
from hope_data.metrics import PadMapIoU
from tests.converters.pvdb.test_synth_writer_pvdb import pad_sequence

SMALL_NOISE = [(0.02, 0.004), (0.015, 0.003), (0.025, 0.005)]  # (rotation rad, translation m) per camera
OUTLIER = (0.3, 0.08)


def convert(raw, estimates, out, mano_dir, **args):
    return run_conversion(pvdb.PVDBConverter(raw, estimates=estimates, mano_dir=mano_dir, **args), out, progress=False)


def in_range_maps(seq, mano_dir) -> np.ndarray:
    """Pad maps that are exactly the splat of a per-vertex field on the true hand (a ramp along the
    pad's columns, 0 to 20 kPa): maps a lift can reproduce without loss."""
    _, palmar, faces, _ = pad_geometry.mano_for(str(mano_dir), seq.hand.side)
    T = writer.pv_world_from_synth(seq)
    verts = seq.hand.vertices @ T[:3, :3].T + T[:3, 3]
    cam = seq.cameras[0]
    mv = writer.model_view_mm(np.asarray(cam.world_to_cam), T)
    up = pad_geometry.PadCamera.from_extrinsics(np.eye(3), mv[:3, :3], mv[:3, 3] / 1000).up
    pad = pad_geometry.world_pad_coords(verts, up)
    mask = np.zeros(778, bool)
    mask[palmar] = True
    field = 20.0 * np.clip((pad[..., 1] - 70.0) / 50.0, 0.0, 1.0)
    return np.stack([pad_geometry.splat(*pad_geometry.pad_splat_weights(pad[t], faces, mask), field[t]) for t in range(len(pad))])


def perfect_predictor_pad_iou(out, mano_dir) -> dict:
    """The stored labels as predictions, through hope-eval's hooks: projected with `pad_projector`
    from the stored hands, scored against `pad_ground_truth` (the measured maps), pooled."""
    from hope_model.data import StoreClips

    ds = StoreClips(out, clip_len=3, split=None, use_rgb=False, cover_all=True)
    projector, truth = pad_geometry.pad_projector(ds.store, str(mano_dir)), pad_geometry.pad_ground_truth(ds.store)
    metric = PadMapIoU()
    for i, (_, start, _, _) in enumerate(ds.windows):
        sample = ds[i]
        batch = {k: torch.as_tensor(v)[None] for k, v in sample.items()}
        batch["clip_start"] = torch.tensor([start])
        pred = projector(batch, np.where(sample["pressure_valid"], sample["pressure"], 0)[None])
        keep = sample["frame_mask"]
        metric.update(pred[0][keep], truth(batch)[0][keep])
    return metric.compute()


@pytest.fixture(scope="module")
def ramp(tmp_path_factory, mano_dir):
    """One pad sequence whose measured maps are in the range of the splat, with exact and noisy estimates."""
    root = tmp_path_factory.mktemp("pvdb_ramp")
    seq = pad_sequence(mano_dir, frames=3, seq_id="ramp")
    records = writer.write(root / "raw", [seq], pv_grid_maps=[in_range_maps(seq, mano_dir)])
    name = records[0]["name"]
    writer.write_estimates(root / "exact", seq, name, mano_dir)
    writer.write_estimates(root / "noisy", seq, name, mano_dir, noise=SMALL_NOISE + [OUTLIER], seed=3)
    reports = {"exact_fit": convert(root / "raw", root / "exact", root / "exact_fit", mano_dir, lift="fit"),
               "noisy_fit": convert(root / "raw", root / "noisy", root / "noisy_fit", mano_dir, lift="fit"),
               "exact_sample": convert(root / "raw", root / "exact", root / "exact_sample", mano_dir)}
    return root, seq, records, reports


def test_perfect_predictor_scores_one_only_with_exact_hands(ramp, mano_dir):
    root, seq, records, reports = ramp
    exact, noisy = reports["exact_fit"], reports["noisy_fit"]
    got = perfect_predictor_pad_iou(root / "exact_fit", mano_dir)
    assert got["pad_maps"] == 12  # 4 cameras x 3 frames, each a sample as in PV
    # exact up to float32 storage of the maps and the MANO parameters
    assert got["pad_contact_iou"] == 1.0 and got["pad_volumetric_iou"] > 1 - 1e-5
    bad = perfect_predictor_pad_iou(root / "noisy_fit", mano_dir)  # fused (the default) from noisy views
    assert 0.3 < bad["pad_contact_iou"] < 0.99 and 0.3 < bad["pad_volumetric_iou"] < 0.99
    # the manifest's round-trip ceiling is that same score, computed by the converter
    for report, score in ((exact, got), (noisy, bad)):
        ceiling = report.manifest["pvdb"]["pad_roundtrip_ceiling"]
        assert ceiling["pad_maps"] == score["pad_maps"]
        assert ceiling["pad_contact_iou"] == pytest.approx(score["pad_contact_iou"], abs=2e-3)
        assert ceiling["pad_volumetric_iou"] == pytest.approx(score["pad_volumetric_iou"], abs=2e-3)
    assert exact.manifest["pvdb"]["lift"] == "fit" and open_store(root / "exact_fit").attrs["pad_lift"]["mode"] == "fit"


def test_sampling_lift_is_lossy_even_with_exact_hands(ramp, mano_dir):
    """The default (PV's route) samples the map at the vertices: the splat of those samples does not
    give the map back, so even exact hands score below 1, and the manifest says by how much."""
    root, seq, records, reports = ramp
    report = reports["exact_sample"]
    got = perfect_predictor_pad_iou(root / "exact_sample", mano_dir)
    assert 0.5 < got["pad_volumetric_iou"] < 0.999
    ceiling = report.manifest["pvdb"]["pad_roundtrip_ceiling"]
    assert ceiling["pad_volumetric_iou"] == pytest.approx(got["pad_volumetric_iou"], abs=2e-3)
    assert report.manifest["pvdb"]["lift"] == "sample"


def test_measured_maps_are_stored_for_every_camera(ramp, mano_dir):
    from hope_data.validate import validate_store

    root, seq, records, reports = ramp
    out = root / "exact_fit"
    store = open_store(out)
    seq_dir = root / "raw" / "data" / records[0]["unit"]
    kpa = []
    for t in range(3):
        with open(seq_dir / "force" / f"{t:05d}.pkl", "rb") as f:
            kpa.append(pickle.load(f) / 2.7125)  # our own fixture file
    assert len(store.tracks) == 4
    for track in store.tracks:
        maps = pad_geometry.measured_pad_maps(store, track.start, track.start + track.length)
        assert maps.dtype == np.float32 and maps.shape == (3, 105, 185)
        np.testing.assert_allclose(maps, np.stack(kpa), rtol=1e-6, atol=1e-6)
    arr = store.group[pad_geometry.PAD_ARRAY]
    assert tuple(arr.metadata.dimension_names) == ("frame", "pad_row", "pad_col")
    assert validate_store(out) == []  # the added groups are checksummed in the manifest
    # nothing kept beside the store: no spool, no staging
    assert {p.name for p in out.iterdir()} == {LOCK_FILE, "README.md", "frames.zarr", MANIFEST}
    # written with the frames, published with them: the store never looked complete without them
    assert "history" not in store.manifest
    assert any(k.startswith("frames.zarr/pad/pressure_kpa/c/") for k in store.manifest["files"])
    assert store.manifest["pvdb"]["pad_roundtrip_ceiling"]["pad_maps"] == 12


def test_plain_run_conversion_writes_the_pad_maps_and_fusion_arrays(tmp_path, mano_dir):
    """No finishing step: `run_conversion` alone, with a worker pool, stores every track's measured maps,
    disagreement and views (the per-frame arrays the converter declares), checksummed and summarised."""
    from hope_data.validate import validate_store

    seqs = [pad_sequence(mano_dir, frames=3, seq_id=f"w{i}", n_cams=2) for i in range(2)]
    raw = tmp_path / "raw"
    maps = [np.random.default_rng(i).uniform(0, 9, (3, 105, 185)).astype(np.float32) for i in range(2)]
    records = writer.write(raw, seqs, pv_grid_maps=maps)
    for seq, r in zip(seqs, records):
        writer.write_estimates(tmp_path / "est", seq, r["name"], mano_dir, nan_frames={0: (1,)})
    conv = pvdb.PVDBConverter(raw, estimates=tmp_path / "est", mano_dir=mano_dir, views="per-camera")
    assert sorted(conv.frame_arrays()) == sorted(pvdb.EXTRA_ARRAYS)
    report = run_conversion(conv, tmp_path / "out", workers=2, progress=False)
    store = open_store(tmp_path / "out")
    assert len(store.tracks) == 4 and validate_store(tmp_path / "out") == []
    for name, (dtype, tail, dims, fill, chunk) in pvdb.EXTRA_ARRAYS.items():
        arr = store.group[name]
        assert arr.dtype == np.dtype(dtype) and arr.shape == (12, *tail) and arr.chunks == (chunk, *tail)
        assert tuple(arr.metadata.dimension_names) == dims
        assert any(k.startswith(f"frames.zarr/{name}/c/") for k in store.manifest["files"])
    for t in store.tracks:
        r = next(r for r in records if t.sequence.endswith(r["name"]))
        seq_dir = raw / "data" / r["unit"]
        kpa = []
        for f in range(3):
            with open(seq_dir / "force" / f"{f:05d}.pkl", "rb") as fh:
                kpa.append(pickle.load(fh) / 2.7125)  # our own fixture file
        got = pad_geometry.measured_pad_maps(store, t.start, t.start + t.length)
        np.testing.assert_allclose(got, np.stack(kpa), rtol=1e-6, atol=1e-6)
        views = store.read(pvdb.VIEWS_ARRAY, t.start, t.start + t.length)  # per camera: its own estimate or none
        assert views.tolist() == ([1, 0, 1] if t.camera == "0" else [1, 1, 1])
        disagreement = store.read(pvdb.DISAGREEMENT_ARRAY, t.start, t.start + t.length)
        assert np.isnan(disagreement[1]) and np.isfinite(disagreement[[0, 2]]).all()  # two views needed
    fusion = report.manifest["pvdb"]["fusion"]
    assert fusion["frames"] == 6 and fusion["disagreement_before_mm"]["frames"] == 4
    assert report.manifest["pvdb"]["views"] == "per-camera"
    assert report.manifest["pvdb"]["pad_roundtrip_ceiling"]["pad_maps"] == 12


def test_fusion_rejects_the_outlier_camera_and_labels_once(ramp, mano_dir):
    from hope_data.mano import get_layer, transform_mano_to_frame, rest_wrist_joint, load_mano_arrays

    root, seq, records, reports = ramp
    out, report = root / "noisy_fit", reports["noisy_fit"]
    store = open_store(out)
    fr = [store.track_frames(t.index) for t in store.tracks]
    for key in ("pressure", "pressure_valid", "contact", "contact_valid"):
        assert all(np.array_equal(fr[0][key], f[key]) for f in fr[1:]), key
    assert fr[0]["contact"].any() and fr[0]["mano_valid"].all()
    # every camera's stored hand is the same hand in the pad's world frame
    layer = get_layer(mano_dir, "right")
    arrays = load_mano_arrays(mano_dir, "right")
    T = writer.pv_world_from_synth(seq)
    truth = seq.hand.vertices @ T[:3, :3].T + T[:3, 3]

    def world_verts(frames, w2c):
        with torch.no_grad():
            v = layer(*(torch.as_tensor(frames[k]) for k in ("mano_global_orient", "mano_hand_pose", "mano_betas",
                                                               "mano_transl"))).vertices.double().numpy()
        return (v - w2c[:3, 3]) @ w2c[:3, :3]

    fused = [world_verts(f, np.asarray(t.meta["world_to_camera_m"])) for f, t in zip(fr, store.tracks)]
    for v in fused[1:]:
        assert np.abs(v - fused[0]).max() < 1e-5
    # each camera's own estimate, posed by hand from its file and moved to the world frame
    own = []
    for c, t in enumerate(store.tracks):
        e = np.load(root / "noisy" / "9099_test_person" / records[0]["name"] / f"camera_{c}.npz")
        w2c = np.asarray(t.meta["world_to_camera_m"])
        go, tr = transform_mano_to_frame(e["global_orient"], e["transl"], w2c[:3, :3].T, -w2c[:3, :3].T @ w2c[:3, 3],
                                         rest_wrist_joint(arrays, e["betas"].astype(np.float64)))
        with torch.no_grad():
            own.append(layer(torch.as_tensor(go).float(), torch.as_tensor(e["hand_pose"]),
                             torch.as_tensor(e["betas"]), torch.as_tensor(tr).float()).vertices.double().numpy())
    err = lambda v: np.linalg.norm(v - truth, axis=-1).mean() * 1000  # noqa: E731
    assert err(fused[0]) < np.mean([err(v) for v in own[:3]]) and err(own[3]) > 40  # the outlier is left out
    pairs = [(a, b) for a in range(4) for b in range(a + 1, 4)]
    before = np.mean([np.linalg.norm(own[a] - own[b], axis=-1).mean(-1) * 1000 for a, b in pairs], axis=0)
    t0 = store.tracks[0]
    np.testing.assert_allclose(store.read(pvdb.DISAGREEMENT_ARRAY, t0.start, t0.start + 3), before, rtol=1e-3)
    assert np.array_equal(store.read(pvdb.VIEWS_ARRAY, t0.start, t0.start + 3), [3, 3, 3])
    fusion = report.manifest["pvdb"]["fusion"]
    assert fusion["frames"] == 3 and fusion["frames_multi_view"] == 3 and fusion["views_rejected"] == 3
    assert fusion["disagreement_before_mm"]["mean"] == pytest.approx(before.mean(), rel=1e-3) and before.mean() > 20
    assert fusion["disagreement_after_max_mm"] < 1e-3
    assert fusion["contact_label_disagreement"] == {"frames": 3, "mean_fraction": 0.0}


def test_per_camera_lifting_is_a_recorded_option(ramp, mano_dir):
    root, seq, records, reports = ramp
    conv = pvdb.PVDBConverter(root / "raw", estimates=root / "noisy", mano_dir=mano_dir, views="per-camera")
    tracks = list(conv.convert_unit(records[0]["unit"]))
    for c, t in enumerate(tracks):  # each track keeps its own estimate
        e = np.load(root / "noisy" / "9099_test_person" / records[0]["name"] / f"camera_{c}.npz")
        np.testing.assert_allclose(t.frames["mano_transl"], e["transl"], atol=1e-6)
    differ = any(not np.array_equal(tracks[0].frames["contact"], t.frames["contact"]) for t in tracks[1:])
    summary = tracks[0].meta["fusion"]
    assert differ and summary["views"] == "per-camera" and summary["contact_label_disagreement"]["mean_fraction"] > 0
    assert summary["disagreement_after_mm"]["mean"] == pytest.approx(summary["disagreement_before_mm"]["mean"], rel=1e-3)
    assert conv.store_attrs()["views"]["mode"] == "per-camera"
    with pytest.raises(HopeError, match="--views: expected one of fused, per-camera"):
        pvdb.PVDBConverter(root / "raw", estimates=root / "noisy", mano_dir=mano_dir, views="mean")


def test_fuse_views_rule():
    """Medoid, outlier distance, two inliers needed, single views kept, rotations averaged (hand-made views)."""
    from scipy.spatial.transform import Rotation

    C, n = 3, 4
    base = np.zeros((778, 3))
    transl = np.zeros((C, n, 3))
    transl[2, 0] = [0.05, 0, 0]  # frame 0: view 2 is 50 mm off
    transl[:, 1] = [[0.001, 0, 0], [0.002, 0, 0], [0.003, 0, 0]]  # frame 1: all within 2 mm
    transl[1, 2] = [0.1, 0, 0]  # frame 2: two views 100 mm apart, view 2 missing
    valid = np.ones((C, n), bool)
    valid[2, 2] = False
    valid[1:, 3] = False  # frame 3: one view
    go = np.zeros((C, n, 3))
    go[:, 1] = [[0, 0, 0.1], [0, 0, 0.2], [0, 0, 0.3]]
    hp = np.zeros((C, n, 45))
    betas = np.zeros((C, n, 10))
    betas[:, 1, 0] = [0.0, 0.3, 0.6]
    verts = base + transl[:, :, None, :]
    hand = pvdb.fuse_views(go, hp, betas, transl, valid, verts, lambda b: np.zeros((*np.shape(b)[:-1], 3)), 30.0)
    assert hand.valid.tolist() == [True, True, False, True]
    assert hand.views.tolist() == [2, 3, 0, 1] and hand.rejected.tolist() == [1, 0, 2, 0]
    assert hand.disagree.tolist() == [False, False, True, False]
    np.testing.assert_allclose(hand.transl[0], 0.0, atol=1e-12)  # the two agreeing views
    np.testing.assert_allclose(hand.transl[1], [0.002, 0, 0], atol=1e-12)
    np.testing.assert_allclose(hand.global_orient[1], [0, 0, 0.2], atol=1e-9)  # mean of 0.1, 0.2, 0.3 rad about z
    assert hand.betas[1, 0] == pytest.approx(0.3)
    assert np.all(hand.transl[2] == 0) and np.all(hand.global_orient[2] == 0)
    np.testing.assert_allclose(Rotation.from_rotvec(hand.global_orient[3]).as_rotvec(), 0.0, atol=1e-12)


@pytest.mark.attack("NaN and implausible (10 km) hand estimates in some cameras' frames, and NaN in every camera for one frame",
                    "a bad estimate is no view: the frame's hand is fused from the others; a frame with no good "
                    "view has no MANO and no labels in any camera; the bad frames are listed in the track meta")
def test_bad_estimate_frames_are_masked_not_used(tmp_path, mano_dir):
    seq = pad_sequence(mano_dir, frames=3, seq_id="bad")
    raw = tmp_path / "raw"
    records = writer.write(raw, [seq])
    est = tmp_path / "est"
    writer.write_estimates(est, seq, records[0]["name"], mano_dir, implausible_frames={0: (1,)},
                           nan_frames={0: (2,), 1: (1, 2), 2: (2,), 3: (2,)})
    conv = pvdb.PVDBConverter(raw, estimates=est, mano_dir=mano_dir)
    tracks = list(conv.convert_unit(records[0]["unit"]))
    for t in tracks:
        assert t.frames["mano_valid"].tolist() == [True, True, False]
        assert t.frames["pressure_valid"][1].any() and not t.frames["pressure_valid"][2].any()
        assert not t.frames["contact_valid"][2].any() and np.all(t.frames["mano_transl"][2] == 0)
    assert tracks[0].meta["raw_value_checks"]["implausible_estimate_frames"] == [1]
    assert any("NaN" in note for note in tracks[1].meta["estimates_notes"])
    per = pvdb.PVDBConverter(raw, estimates=est, mano_dir=mano_dir, views="per-camera")
    own = list(per.convert_unit(records[0]["unit"]))
    assert own[0].frames["mano_valid"].tolist() == [True, False, False]
    assert own[2].frames["mano_valid"].tolist() == [True, True, False]
    assert not own[0].frames["pressure_valid"][1].any() and own[2].frames["pressure_valid"][1].any()


@pytest.mark.attack("a PVDB store without its measured maps (the pad group and its manifest entries removed), and a "
                    "clip past its track",
                    "hope-eval's ground truth refuses with a one-line error naming the array, never a zero map")
def test_ground_truth_refuses_what_it_cannot_read(ramp, mano_dir, tmp_path):
    import shutil

    root, seq, records, reports = ramp
    shutil.copytree(root / "exact_sample", tmp_path / "plain")
    shutil.rmtree(tmp_path / "plain" / "frames.zarr" / "pad")  # a store converted before the maps were kept
    manifest_path = tmp_path / "plain" / "manifest.json"  # ... and a manifest that does not list it
    manifest = json.loads(manifest_path.read_text())
    manifest["files"] = {k: v for k, v in manifest["files"].items() if not k.startswith("frames.zarr/pad/")}
    manifest_path.write_text(json.dumps(manifest))
    store = open_store(tmp_path / "plain")
    with pytest.raises(HopeError, match="array 'pad/pressure_kpa' missing"):
        pad_geometry.measured_pad_maps(store, 0, 2)
    good = open_store(root / "exact_sample")
    truth = pad_geometry.pad_ground_truth(good)
    batch = {"track_index": torch.tensor([1]), "clip_start": torch.tensor([1]), "pressure": torch.zeros(1, 2, 778)}
    t1 = good.tracks[1]
    np.testing.assert_array_equal(truth(batch)[0], good.read(pad_geometry.PAD_ARRAY, t1.start + 1, t1.start + 3))
    batch["clip_start"] = torch.tensor([2])
    with pytest.raises(HopeError, match="clip 2\\+2 outside track"):
        truth(batch)


@pytest.mark.attack("a conversion killed after its first sequence, then run again with --resume",
                    "the resumed store is complete and carries the measured maps of the sequences converted "
                    "before the crash")
def test_resume_after_a_crash_keeps_the_measured_maps(tmp_path, mano_dir):
    seqs = [pad_sequence(mano_dir, frames=2, seq_id=f"r{i}", n_cams=2) for i in range(2)]
    raw = tmp_path / "raw"
    records = writer.write(raw, seqs, pv_grid_maps=[np.full((2, 105, 185), 3.0 * (i + 1), np.float32) for i in range(2)])
    for seq, r in zip(seqs, records):
        writer.write_estimates(tmp_path / "est", seq, r["name"], mano_dir)
    args = {"estimates": tmp_path / "est", "mano_dir": mano_dir}

    class Killed(pvdb.PVDBConverter):
        def convert_unit(self, unit):
            if unit == records[1]["unit"]:
                raise KeyboardInterrupt  # not an Exception: the run dies as it would under SIGINT
            yield from super().convert_unit(unit)

    with pytest.raises(KeyboardInterrupt):
        run_conversion(Killed(raw, **args), tmp_path / "out", progress=False)
    assert not (tmp_path / "out" / "manifest.json").exists()
    report = run_conversion(pvdb.PVDBConverter(raw, **args), tmp_path / "out", resume=True, progress=False)
    assert report.units_skipped_resume == 1
    store = open_store(tmp_path / "out")
    for t in store.tracks:
        value = 3.0 if t.sequence.endswith(records[0]["name"]) else 6.0
        np.testing.assert_allclose(pad_geometry.measured_pad_maps(store, t.start, t.start + t.length), value, rtol=1e-6)
    assert report.manifest["pvdb"]["fusion"]["frames"] == 4  # the summary covers both sequences' frames


def test_cli_records_the_options(ramp, mano_dir, tmp_path, capsys):
    from typer.testing import CliRunner

    from converters.cli import app, main

    root, seq, records, reports = ramp
    out = tmp_path / "cli"
    result = CliRunner().invoke(app, ["pvdb", str(root / "raw"), str(out), "--estimates", str(root / "noisy"),
                                      "--mano-dir", str(mano_dir), "--views", "per-camera", "--lift", "fit",
                                      "--jpeg-check", "header"])
    assert result.exit_code == 0, result.output
    store = open_store(out)
    assert store.attrs["views"]["mode"] == "per-camera" and store.attrs["pad_lift"]["mode"] == "fit"
    assert store.attrs["raw_value_checks"]["jpeg"] == "header"
    assert store.manifest["pvdb"]["views"] == "per-camera" and store.has_group(pad_geometry.PAD_ARRAY)
    with pytest.raises(SystemExit) as exit_info:
        main(["pvdb", str(root / "raw"), str(tmp_path / "x"), "--estimates", str(root / "noisy"),
              "--mano-dir", str(mano_dir), "--lift", "nearest"])
    assert exit_info.value.code == 1
    assert capsys.readouterr().err.strip() == "error: --lift: expected one of sample, fit, got 'nearest'"
    assert not (tmp_path / "x").exists()

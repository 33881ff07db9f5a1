"""The EgoPressure converter on raw files in the release's layout (converters/egopressure/synth.py): the
conventions checked on a hand at a known pose, UV pressure against values computed another way, validity,
splits, bad input, the CLI, and `validate` on the converted store."""
from __future__ import annotations

import json

import numpy as np
import pytest

from converters.conversion import run_conversion
from converters.egopressure import synth
from converters.egopressure.convert import EgoPressureConverter, command
from converters.egopressure.uv import read_mano_uv, sample_vertex_pressure
from hope_data.errors import HopeError
from hope_data.store import open_store


# ---------------------------------------------------------------- a hand at a known pose
def _jpeg(w=64, h=48):
    import cv2

    return cv2.imencode(".jpg", np.full((h, w, 3), 120, np.uint8))[1].tobytes()


def _rot(axis, deg):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.radians(deg) * np.asarray(axis, float)).as_matrix()


def known_sequence(root, mano_dir, *, side="right", z=-0.03, mean_pose=False, mvm_in_metres=False,
                   gesture="press_palm_low_x5", participant="p_001", num_frames=3, map_rest=0.0):
    """`num_frames` frames (1..n, default 3), frame 1 unannotated; camera 1 drops frame 2; the ego camera moves
    per frame."""
    from hope_data.mano import get_layer, load_mano_arrays, mano_vertices

    arrays = load_mano_arrays(mano_dir, side, "as-released")
    n = num_frames
    pose = np.zeros((n, 48))
    pose[:, :3] = [np.pi / 2, 0, 0]
    pose[:, 3:] = np.linspace(0, 0.3, 45)
    betas = np.tile(np.linspace(-0.5, 0.5, 10), (n, 1))
    transl = np.tile([0.01, 0.02, z], (n, 1))
    hand_pose = pose[:, 3:] + (arrays.hands_mean if mean_pose else 0)
    verts = mano_vertices(get_layer(mano_dir, side, left_model="as-released"), pose[:, :3], hand_pose, betas, transl)
    ego = np.tile(np.eye(4), (n, 1, 1))
    for f in range(n):
        ego[f, :3, :3] = _rot([1, 0, 0], 20 + 10 * (f % 3))  # three poses in turn, however long
        ego[f, :3, 3] = [0.0, 0.1 * (f % 3), 0.6]
    static = np.eye(4)
    static[:3, :3] = _rot([0, 0, 1], 30)
    static[:3, 3] = [0.05, -0.02, 0.5]
    mvm = static.copy()
    if mvm_in_metres:
        mvm[:3, 3] /= 1000.0  # the writer multiplies by 1000: stored metres would look like this
    annotated = np.arange(1, n + 1) != 1
    hand = {"frames": np.arange(1, n + 1), "annotated": annotated, "side": side,
            "vertices": verts, "normals": np.zeros_like(verts), "displacement": np.zeros((n, 778)), "betas": betas,
            "full_pose": pose, "transl": transl, "ego_w2c": ego}
    counts = np.zeros((n, 105, 185))
    counts[:, 40:60, 80:100] = 27.125  # 10 kPa
    pmap = np.zeros((n, 224, 224))
    pmap[:, :, :112] = 0.5  # the palmar chart (u < 0.5) at half the maximum
    pmap[:, :, 112:] = map_rest  # the rest of the hand
    pressure = {"force": counts, "map": pmap, "map_max": np.full(n, 2.7125 * 8),
                "map_min": np.where(np.arange(n) == 1, -0.25, 0.0), "has_map": annotated.copy()}
    K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    static_frames = np.setdiff1d(np.arange(1, n + 1), [2])
    cams = [{"token": "d", "K": K, "size": (64, 48), "frames": np.arange(1, n + 1), "jpegs": [_jpeg()] * n},
            {"token": "1", "K": K, "size": (64, 48), "w2c": mvm, "frames": static_frames,
             "jpegs": [_jpeg()] * len(static_frames)}]
    for side_ in ("right", "left"):
        synth.write_mano_uv(root / "mano_uv" / f"MANO_UV_{side_}.obj", load_mano_arrays(mano_dir, side_, "as-released"))
    unit = synth.write_sequence_files(root, participant, f"{participant}_{gesture}_{side}", hand, pressure, cams)
    return unit, {"verts": verts, "ego": ego, "static": static, "K": K, "pose": pose, "betas": betas}


def _convert(raw, mano_dir, out, **kw):
    conv = EgoPressureConverter(raw, mano_dir, mano_uv=raw / "mano_uv", **kw)
    return run_conversion(conv, out, progress=False)


@pytest.mark.parametrize("side", ["right", "left"])
def test_known_pose_lands_where_the_conventions_say(tmp_path, mano_dir, side):
    from hope_data.mano import get_layer, mano_vertices

    unit, truth = known_sequence(tmp_path / "raw", mano_dir, side=side)
    report = _convert(tmp_path / "raw", mano_dir, tmp_path / "out")
    assert not report.failed and report.tracks == 2
    store = open_store(tmp_path / "out")
    layer = get_layer(mano_dir, side, left_model="as-released")
    for t in store.tracks:
        fr = {k: store.read(k, t.start, t.start + t.length) for k in
              ("mano_valid", "mano_global_orient", "mano_hand_pose", "mano_betas", "mano_transl", "source_frame",
               "camera_K", "timestamp_ns")}
        refined = store.read("egopressure/vertices_refined", t.start, t.start + t.length)
        w2c = store.read("egopressure/world_to_camera", t.start, t.start + t.length)
        frames = fr["source_frame"]
        assert frames.tolist() == ([1, 2, 3] if t.camera == "cam-d" else [1, 3])  # joined on `frame`, from 1
        assert fr["mano_valid"].tolist() == [f != 1 for f in frames]  # frame 1 has no annotation
        np.testing.assert_array_equal(fr["timestamp_ns"], np.round((frames - 1) * 1e9 / 30))
        for i, f in enumerate(frames):
            # world -> camera: the ego pose of that frame (metres), the static ModelViewMatrix (mm -> m)
            expect = truth["ego"][f - 1] if t.camera == "cam-d" else truth["static"]
            np.testing.assert_allclose(w2c[i], expect, atol=1e-9)
            if f == 1:
                assert np.isnan(refined[i]).all()
                continue
            cam_verts = truth["verts"][f - 1] @ expect[:3, :3].T + expect[:3, 3]
            np.testing.assert_allclose(refined[i], cam_verts, atol=2e-6)
            # flat-hand axis-angle, no PCA: posing the stored camera-frame inputs gives the same hand
            posed = mano_vertices(layer, fr["mano_global_orient"][i:i + 1], fr["mano_hand_pose"][i:i + 1],
                                  fr["mano_betas"][i], fr["mano_transl"][i:i + 1])[0]
            np.testing.assert_allclose(posed, cam_verts, atol=2e-5)
            np.testing.assert_allclose(fr["mano_hand_pose"][i], truth["pose"][f - 1, 3:], atol=1e-6)
            # the pinhole projection of a vertex with the stored K
            x = cam_verts[0]
            uv = fr["camera_K"][i] @ (x / x[2])
            np.testing.assert_allclose(uv[:2], [50 * x[0] / x[2] + 32, 50 * x[1] / x[2] + 24], atol=1e-4)


def test_mean_pose_convention_is_refused(tmp_path, mano_dir):
    known_sequence(tmp_path / "raw", mano_dir, mean_pose=True)
    with pytest.raises(HopeError, match=r"annotation.parquet: field 'full_pose' posed flat-hand .* another pose"):
        list(EgoPressureConverter(tmp_path / "raw", mano_dir, mano_uv=tmp_path / "raw/mano_uv").convert_unit(
            "p_001/p_001_press_palm_low_x5_right"))


def test_hand_below_the_pad_is_refused(tmp_path, mano_dir):
    known_sequence(tmp_path / "raw", mano_dir, z=0.08)  # +z is down through the pad: this hand is under it
    with pytest.raises(HopeError, match=r"field 'vertices' has median z \+0\.\d+ m.*\+z points down"):
        list(EgoPressureConverter(tmp_path / "raw", mano_dir, mano_uv=tmp_path / "raw/mano_uv").convert_unit(
            "p_001/p_001_press_palm_low_x5_right"))


def test_static_extrinsic_in_metres_is_refused(tmp_path, mano_dir):
    known_sequence(tmp_path / "raw", mano_dir, mvm_in_metres=True)
    with pytest.raises(HopeError, match=r"p_001_press_palm_low_x5_right.json: field 'camera_calibrations.1.Model"
                                        r"ViewMatrix' puts the camera .* not in millimetres"):
        list(EgoPressureConverter(tmp_path / "raw", mano_dir, mano_uv=tmp_path / "raw/mano_uv").convert_unit(
            "p_001/p_001_press_palm_low_x5_right"))


# ---------------------------------------------------------------- UV pressure, computed another way
def _corners_from_obj(path):
    """{vertex: [(u, v), ...]} read line by line (independent of converters.egopressure.uv)."""
    vt, corners = [], {}
    for line in path.read_text().splitlines():
        if line.startswith("vt "):
            vt.append(tuple(map(float, line.split()[1:3])))
        elif line.startswith("f "):
            for c in line.split()[1:]:
                v, t = (int(x) - 1 for x in c.split("/")[:2])
                corners.setdefault(v, set()).add(vt[t])
    return corners


def test_linear_uv_map_gives_the_linear_value_at_each_vertex_max_over_seams(tmp_path, mano_dir, mano_right):
    path = synth.write_mano_uv(tmp_path / "MANO_UV_right.obj", mano_right)
    uv = read_mano_uv(path)
    assert uv.seam_vertices > 20  # the stand-in chart has a seam between its two charts
    rows, cols = np.mgrid[0:224, 0:224].astype(np.float64)
    maps = np.stack([0.3 * cols / 223 + 0.7 * rows / 223, 1 - cols / 223])  # exact under bilinear sampling
    got = sample_vertex_pressure(maps.astype(np.float32), uv)
    corners = _corners_from_obj(path)
    for k, fn in enumerate((lambda u, v: 0.3 * u + 0.7 * (1 - v), lambda u, v: 1 - u)):
        expect = np.array([max(fn(u, v) for u, v in corners[i]) for i in range(778)])
        np.testing.assert_allclose(got[k], expect, atol=1e-5)


def test_known_pressure_map_gives_known_vertex_kpa_and_contact(tmp_path, mano_dir):
    unit, _ = known_sequence(tmp_path / "raw", mano_dir)
    _convert(tmp_path / "raw", mano_dir, tmp_path / "out")
    store = open_store(tmp_path / "out")
    t = next(t for t in store.tracks if t.camera == "cam-d")
    uv_kpa = store.read("egopressure/uv_pressure_kpa", t.start, t.start + t.length)
    corners = _corners_from_obj(tmp_path / "raw/mano_uv/MANO_UV_right.obj")
    # map 0.5 on the palmar chart (u < 0.5), 0 elsewhere; range max 8 x 2.7125 counts -> 0.5 x 8 = 4 kPa
    palmar_chart_only = np.array([all(u < 0.5 for u, _ in corners[v]) for v in range(778)])
    on_seam = np.array([any(u < 0.5 for u, _ in corners[v]) and any(u > 0.5 for u, _ in corners[v])
                        for v in range(778)])
    np.testing.assert_allclose(uv_kpa[1:, palmar_chart_only], 4.0, atol=1e-4)
    np.testing.assert_allclose(uv_kpa[1:, on_seam], 4.0, atol=1e-4)  # max over the seam's corners
    np.testing.assert_allclose(uv_kpa[1:, ~(palmar_chart_only | on_seam)], 0.0, atol=1e-4)
    assert np.isnan(uv_kpa[0]).all()  # frame 1: no annotation, no map
    pressure, valid, contact = (store.read(k, t.start, t.start + t.length)
                                for k in ("pressure", "pressure_valid", "contact"))
    assert not valid[0].any() and valid[1:].any()
    np.testing.assert_array_equal(contact, valid & (pressure > 1.0))
    np.testing.assert_allclose(pressure[valid], uv_kpa[valid])
    assert store.attrs["contact_rule"] == {"kind": "force", "threshold": 1.0, "unit": "kPa"}


def test_pressure_the_pad_cannot_sense_is_counted_not_lost(tmp_path, mano_dir):
    """The map presses every vertex (4 kPa on the palmar chart, 2 on the rest): what lands on vertices the pad
    cannot sense (not palmar, or off its interior) is not stored, and the track and the manifest count it."""
    known_sequence(tmp_path / "raw", mano_dir, map_rest=0.25)
    _convert(tmp_path / "raw", mano_dir, tmp_path / "out")
    store = open_store(tmp_path / "out")
    t = next(t for t in store.tracks if t.camera == "cam-d")
    valid = store.read("pressure_valid", t.start, t.start + t.length)
    corners = _corners_from_obj(tmp_path / "raw/mano_uv/MANO_UV_right.obj")
    kpa = np.array([4.0 if any(u < 0.5 for u, _ in corners[v]) else 2.0 for v in range(778)])  # max over corners
    per_frame = np.zeros(valid.shape)
    per_frame[1:] = kpa  # frame 1 has no map
    dropped = (per_frame > 0) & ~valid
    labels = t.meta["labels"]
    assert 0 < dropped.sum() < (per_frame > 0).sum()
    assert labels["vertex_frames_pressed_not_sensed"] == labels["vertex_frames_in_contact_not_sensed"] == dropped.sum()
    np.testing.assert_allclose(labels["map_kpa_sum"], per_frame.sum(), rtol=1e-5)
    np.testing.assert_allclose(labels["map_kpa_sum_not_sensed"], per_frame[dropped].sum(), rtol=1e-5)
    np.testing.assert_allclose(store.manifest["egopressure"]["map_pressure_share_not_sensed"],
                               per_frame[dropped].sum() / per_frame.sum(), rtol=1e-5)
    # pressure_map_range[0] plays no part in the kPa (the release's own de-normalisation) and is recorded
    assert labels["frames_with_range_min_nonzero"] == 1 and labels["range_min_extremes"] == [-0.25, 0.0]


# ---------------------------------------------------------------- the synthetic world, end to end
@pytest.fixture(scope="module")
def world(tmp_path_factory, mano_dir):
    from hope_data.synth.world import make_sequences

    root = tmp_path_factory.mktemp("ego_world")
    seqs = make_sequences(synth.PLAN, 2, 10, 3, mano_dir, constraints=synth.release_constraints, render=False,
                          num_cameras=3)
    records = synth.write(root / "raw", seqs, mano_dir=mano_dir, participants=["p_001", "p_005"],
                          truncated_parquet=True, null_mano_row=True)
    report = _convert(root / "raw", mano_dir, root / "out")
    return seqs, records, report, root


def test_world_converts_and_validates(world, mano_dir):
    from hope_data.validate import validate_store

    seqs, records, report, root = world
    assert report.units_converted == 2 and report.tracks == 6
    assert validate_store(root / "out", mano_dir=mano_dir) == []
    summary = report.manifest["egopressure"]
    assert summary["split_of_participant"] == {"p_001": "train", "p_005": "test"}
    check = summary["pad_cross_check"]
    assert check["vertex_frames"] > 0 and check["pearson"] > 0.8 and check["contact_iou"] > 0.5
    assert 0 < summary["nominal_to_released_mean_mm"] < 1.0


def test_bad_input_fails_its_sequence_with_file_and_field(world):
    _, records, report, _ = world
    by_case = {r["case"]: r["unit"] for r in records}
    assert set(report.failed) == {by_case["truncated_parquet"], by_case["null_mano_row"]}
    trunc = report.failed[by_case["truncated_parquet"]]
    assert trunc.endswith(")") and "annotation.parquet: field 'footer': truncated" in trunc and "\n" not in trunc
    assert report.failed[by_case["null_mano_row"]].endswith(
        "annotation.parquet: field 'full_pose' is null at frame 2 where has_annotation is true")


def test_world_labels_match_the_ground_truth(world):
    seqs, records, report, root = world
    store = open_store(root / "out")
    for r in records:
        if r["case"]:
            continue
        seq = seqs[r["index"]]
        for t in (t for t in store.tracks if t.sequence == r["unit"]):
            frames = store.read("source_frame", t.start, t.start + t.length)
            p = store.read("pressure", t.start, t.start + t.length)
            v = store.read("pressure_valid", t.start, t.start + t.length)
            gt = seq.pressure_kpa[frames - 1]
            assert v.any()
            err = np.abs(p[v] - gt[v])
            assert err.mean() < 0.05 * max(gt[v].max(), 1.0), (t.track_id, err.mean())
            assert not v[frames == 1].any()  # frame 1 written without annotation
            if t.camera != "cam-d":
                assert len(frames) < seq.num_frames  # the static cameras drop frames


def test_images_are_the_released_jpeg_bytes(world):
    import pyarrow.parquet as pq

    _, records, _, root = world
    store = open_store(root / "out")
    t = next(t for t in store.tracks if t.camera == "cam-1")
    released = pq.read_table(root / "raw/data" / t.sequence / "cam-1.color.parquet")
    frames = store.read("source_frame", t.start, t.start + t.length)
    assert frames.tolist() == released.column("frame").to_pylist()
    released_bytes = released.column("image").combine_chunks().field("bytes").to_pylist()
    assert store.images(t.start, t.start + t.length) == released_bytes


# ---------------------------------------------------------------- validity, splits, CLI
def test_edge_and_underside_vertices_are_not_valid():
    from converters.egopressure.labels import sensed

    pts = np.array([[[0.0, 0.0, -0.001],     # on the top surface: sensed
                     [0.0, 0.0, 0.02],       # under the top surface (a thumb under the pad): not
                     [0.118, 0.0, 0.001],    # at the edge (grasp-edge fingers): not
                     [0.2, 0.0, 0.01],       # beyond the pad, below its top plane (wrist over the edge): not
                     [0.2, 0.0, -0.03]]])    # in the air beyond the pad: nothing to touch, a valid zero
    assert sensed(pts.repeat(1, 0), np.ones(5, bool)).tolist() == [[True, False, False, False, True]]
    assert sensed(pts, np.array([False] * 5)).sum() == 0  # only palmar vertices carry labels


def test_default_split_by_participant_and_split_file(tmp_path, mano_dir):
    from converters.egopressure.release import default_split

    assert [default_split(p) for p in ("p_001", "p_005", "p_007", "p_021", "p_013")] == \
        ["train", "test", "val", "val", "train"]
    known_sequence(tmp_path / "raw", mano_dir)
    known_sequence(tmp_path / "raw", mano_dir, participant="p_002")
    split = tmp_path / "split.json"
    split.write_text(json.dumps({"train": ["p_002"], "test": ["p_001"]}))
    conv = EgoPressureConverter(tmp_path / "raw", mano_dir, mano_uv=tmp_path / "raw/mano_uv", split_file=split)
    assert {u: conv.split_for(u) for u in conv.units()} == {"p_001/p_001_press_palm_low_x5_right": "test",
                                                            "p_002/p_002_press_palm_low_x5_right": "train"}
    only = EgoPressureConverter(tmp_path / "raw", mano_dir, mano_uv=tmp_path / "raw/mano_uv", split_file=split,
                                split="test")
    assert only.units() == ["p_001/p_001_press_palm_low_x5_right"]
    split.write_text(json.dumps({"train": ["p_002"]}))
    with pytest.raises(HopeError, match=r"split.json: participant p_001 .* is in no split"):
        EgoPressureConverter(tmp_path / "raw", mano_dir, mano_uv=tmp_path / "raw/mano_uv", split_file=split)


def test_summary_lists_every_split_of_a_participant():
    """A per-sequence split file can put one participant's sequences in two splits: the manifest says both."""
    from types import SimpleNamespace

    from converters.egopressure.converter import written_summary

    def track(participant, sequence, split):
        return SimpleNamespace(meta={"participant": participant}, sequence=sequence, split=split)

    tracks = [track("p_001", "p_001/a", "train"), track("p_001", "p_001/a", "train"),
              track("p_001", "p_001/b", "test"), track("p_002", "p_002/a", "val")]
    assert written_summary(tracks)["split_of_participant"] == {"p_001": ["test", "train"], "p_002": "val"}


def test_cli_converts_one_static_camera_and_the_head_camera(tmp_path, mano_dir):
    import typer
    from typer.testing import CliRunner

    known_sequence(tmp_path / "raw", mano_dir)
    app = typer.Typer()
    app.command("egopressure")(command)
    app.command("other")(lambda: None)
    result = CliRunner().invoke(app, ["egopressure", str(tmp_path / "raw"), str(tmp_path / "out"), "--mano-dir",
                                      str(mano_dir), "--mano-uv", str(tmp_path / "raw/mano_uv"), "--cameras", "d,1"])
    assert result.exit_code == 0, result.output
    store = open_store(tmp_path / "out")
    assert sorted(t.camera for t in store.tracks) == ["cam-1", "cam-d"]
    assert store.attrs["converter"]["arguments"]["cameras"] == "d,1"
    missing = CliRunner().invoke(app, ["egopressure", str(tmp_path / "raw"), str(tmp_path / "o2"), "--mano-dir",
                                       str(mano_dir)])
    assert missing.exit_code != 0 and "--mano-uv: required" in str(missing.exception or missing.output)


def test_hope_synth_writes_a_convertible_dataset(tmp_path, mano_dir, monkeypatch):
    from converters import registry, synth_datasets

    monkeypatch.setattr(registry, "NAMES", (*registry.NAMES, "egopressure"))
    monkeypatch.setattr(synth_datasets, "NAMES", registry.NAMES)
    seqs = synth_datasets.make_sequences("egopressure", 3, 4, 0, mano_dir, render=False, num_cameras=2)
    ds = synth_datasets.write_dataset("egopressure", tmp_path / "raw", seqs, mano_dir, estimates=None)
    assert ds.splits == {"train": 1, "val": 1, "test": 1}
    argv = ds.commands(tmp_path / "out")[0]
    conv = command.build(raw=tmp_path / "raw", mano_dir=mano_dir, mano_uv=tmp_path / "raw/mano_uv", split_file=None,
                         cameras=None, jpeg_check="header", split=None)
    assert argv[:2] == ["egopressure", str(tmp_path / "raw")] and "--mano-uv" in argv
    report = run_conversion(conv, tmp_path / "out", progress=False)
    assert not report.failed and {t.split for t in open_store(tmp_path / "out").tracks} == {"train", "val", "test"}


@pytest.mark.attack("EgoPressure through hope-convert: a truncated annotation.parquet and a null full_pose row beside "
                    "two good sequences", "--strict exits 1, one line per bad sequence naming the file and the "
                    "field; the good sequences are converted and published")
def test_hope_convert_cli_fails_bad_sequences_alone(world, mano_dir, tmp_path, capsys):
    from converters.cli import main
    from hope_data.store import open_store

    _, records, _, root = world
    out = tmp_path / "store"
    with pytest.raises(SystemExit) as done:
        main(["egopressure", str(root / "raw"), str(out), "--mano-dir", str(mano_dir), "--mano-uv",
              str(root / "raw/mano_uv"), "--strict"])
    assert done.value.code == 1
    err = capsys.readouterr().err
    by_case = {r["case"]: r["unit"] for r in records}
    lines = {u: [ln for ln in err.splitlines() if ln.startswith(f"  {u}: ")] for u in by_case.values()}
    assert len(lines[by_case["truncated_parquet"]]) == 1 and len(lines[by_case["null_mano_row"]]) == 1
    assert "annotation.parquet: field 'footer': truncated" in lines[by_case["truncated_parquet"]][0]
    assert lines[by_case["null_mano_row"]][0].endswith("field 'full_pose' is null at frame 2 where has_annotation "
                                                       "is true")
    assert lines[by_case[""]] == []
    store = open_store(out)
    assert sorted({t.sequence for t in store.tracks}) == sorted(r["unit"] for r in records if not r["case"])

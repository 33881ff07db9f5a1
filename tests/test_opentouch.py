"""OpenTouch converter: values recomputed independently from the bridge and smoothing definitions."""
from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from converters import opentouch as ot
from converters.opentouch_lift import GRID, load_layout, load_subdiv_vertices
from hope_data.errors import HopeError
from hope_data.synth.writers import opentouch as writer
from hope_data.synth.writers.opentouch import press_sequence as toy_sequence


def make_converter(info, mano_dir, **kw):
    return ot.OpenTouchConverter(info["raw"], mano_dir=mano_dir, layout=info["layout"],
                                 subdiv_mesh=info["subdiv_mesh"], **kw)


@pytest.fixture(scope="module")
def world(tmp_path_factory, mano_dir):
    seqs = [toy_sequence(mano_dir, frames=10, seed=i, seq_id=f"s{i}") for i in range(4)]
    out = tmp_path_factory.mktemp("ot")
    info = writer.write(out, seqs, mano_dir=mano_dir, left_hand=True)
    conv = make_converter(info, mano_dir)
    return info, seqs, conv


def expected_bridge(info, mano_dir) -> np.ndarray:
    """W from the writer's own subdivision provenance (not the converter's closest-point search)."""
    w = np.zeros((256, 778))
    for t, ids in enumerate(info["ids_per_cell"]):
        for s in ids:
            for corner, weight in zip(info["sub_src"][s], info["sub_bary"][s]):
                w[t, corner] += weight if weight > 1e-6 else 0.0
    return w


def brute_force_smoothing(mano_dir, sigma=0.005, iterations=2) -> np.ndarray:
    from hope_data.mano import load_mano_arrays

    a = load_mano_arrays(mano_dir, "right")
    v, f = a.v_template, a.faces
    n = len(v)
    g = np.zeros((n, n))
    for tri in f:  # every edge, with its length, one face at a time
        for i, j in ((0, 1), (1, 2), (2, 0)):
            d = np.linalg.norm(v[tri[i]] - v[tri[j]])
            g[tri[i], tri[j]] = g[tri[j], tri[i]] = d
    dist = dijkstra(sp.csr_matrix(g), directed=False)
    k = np.where(dist <= 3 * sigma, np.exp(-dist ** 2 / (2 * sigma ** 2)), 0.0)
    k /= k.sum(1, keepdims=True)
    return np.linalg.matrix_power(k, iterations)


def expected_pressure(raw_grid, w, s, live, baseline=3072.0):
    """Eq. 1 by loops: each vertex's coverage-weighted mean over live taxels, then S^K."""
    raw = raw_grid.reshape(raw_grid.shape[0], 256).astype(np.float64)
    dead = live & (raw.max(0) == 0)
    mask = live & ~dead
    q = np.clip((baseline - raw) / baseline, 0, 1) * mask
    p0 = np.zeros((raw.shape[0], 778))
    for v in range(778):
        cover = np.flatnonzero((w[:, v] > 0) & mask)
        if cover.size:
            p0[:, v] = (q[:, cover] * w[cover, v]).sum(1) / w[cover, v].sum()
    covered = np.array([((w[:, v] > 0) & mask).any() for v in range(778)])
    return p0 @ s.T, (s[:, covered].sum(1) > 0)


def test_bridge_matches_writer_provenance(world, mano_dir):
    info, _, conv = world
    np.testing.assert_allclose(conv.lifter.w.toarray(), expected_bridge(info, mano_dir), atol=1e-6)


def test_smoothing_matches_geodesic_gaussian(world, mano_dir):
    _, _, conv = world
    np.testing.assert_allclose(conv.lifter.smoothing.toarray(), brute_force_smoothing(mano_dir), atol=1e-9)


def test_lifted_pressure_exact(world, mano_dir):
    info, seqs, conv = world
    (track, left) = list(conv.convert_unit("office_ml_p1::demo_000"))
    raw = info["clips"]["office_ml_p1::demo_000"]["raw"]
    n = track.frames["pressure"].shape[0]
    assert n == raw.shape[0] - 1  # landmarks were one frame short: trimmed to the minimum length
    assert track.meta["trimmed_from"]["right_hand_landmarks"] == n
    w = expected_bridge(info, mano_dir)
    s = brute_force_smoothing(mano_dir)
    expect, support = expected_pressure(raw[:n], w, s, conv.layout.live)
    np.testing.assert_allclose(track.frames["pressure"], np.where(support, expect, 0), atol=1e-5)
    assert np.array_equal(track.frames["pressure_valid"], np.repeat(support[None], n, 0))
    assert np.array_equal(track.frames["contact"], support & (expect > 0.05))
    assert np.array_equal(track.frames["contact_valid"], track.frames["pressure_valid"])
    # the left glove carries the same readings through its wiring: the same vertex pressures
    assert left.side == "left"
    np.testing.assert_allclose(left.frames["pressure"], track.frames["pressure"], atol=1e-6)


def test_support_threshold(world, mano_dir):
    info, _, conv = world
    from converters.opentouch_lift import LiftingOperator

    lifter = LiftingOperator(conv.lifter.w, conv.lifter.smoothing, support_min_weight=0.5)
    s = brute_force_smoothing(mano_dir)
    covered = (expected_bridge(info, mano_dir)[conv.layout.live] > 0).any(0)
    _, support = lifter.operator(conv.layout.live)
    assert np.array_equal(support, s[:, covered].sum(1) > 0.5)
    assert 0 < support.sum() < conv.lifter.operator(conv.layout.live)[1].sum()


def test_pressure_tracks_the_truth(world):
    info, seqs, conv = world
    (track, _) = list(conv.convert_unit("fablab_ml_p1::demo_00"))
    truth = seqs[0].pressure_kpa / info["p_max_kpa"]
    pv = track.frames["pressure_valid"]
    got = track.frames["pressure"][pv]
    assert np.corrcoef(got, truth[: len(track.frames["pressure"])][pv])[0, 1] > 0.85


def test_dead_and_erased_cells_give_no_pressure(world):
    _, _, conv = world
    raw = np.full((3, 256), 3072.0)
    raw[:, ~conv.layout.live] = 0.0  # erased cells at 0 would read as full pressure if unmasked
    dead = np.flatnonzero(conv.layout.live)[:3]
    raw[:, dead] = 0.0
    q, ok, meta = conv.taxel_pressure(raw, "x")
    assert ok.all() and np.all(q == 0)
    assert sorted(meta["dead_taxels"]) == sorted(f"{i // GRID}-{i % GRID}" for i in dead)
    lifted, _ = conv.lifter.lift(q, meta["_mask"])
    assert np.all(lifted == 0)


def test_baseline_and_kpa_scale(world, mano_dir):
    info, _, conv = world
    r, c = map(int, writer.LOW_REST_TAXEL.split("-"))
    raw = info["clips"]["fablab_ml_p1::demo_00"]["raw"].reshape(-1, 256).astype(np.float64)
    i = r * GRID + c
    q_fixed, _, _ = conv.taxel_pressure(raw, "x")
    assert q_fixed[:, i].min() == pytest.approx((3072 - 2900) / 3072)  # a low rest level reads as pressure
    conv_pct = make_converter(info, mano_dir, baseline="percentile", baseline_percentile=99.0, kpa_scale=30.0)
    q_pct, _, _ = conv_pct.taxel_pressure(raw, "x")
    b = np.percentile(raw[:, i], 99.0)
    np.testing.assert_allclose(q_pct[:, i], 30.0 * np.clip((b - raw[:, i]) / b, 0, 1))
    assert q_pct[:, i].min() == 0.0
    attrs = conv_pct.store_attrs()
    assert attrs["pressure_unit"] == "kPa" and attrs["contact_rule"] == {"kind": "force", "threshold": 1.0, "unit": "kPa"}
    assert "30.0 x relative" in attrs["assumptions"][0]


def test_stale_and_nan_frames_flagged(world, mano_dir):
    info, _, _ = world
    conv = make_converter(info, mano_dir, fit_keypoints=True, fit_iterations=150)
    (track, _) = list(conv.convert_unit("fablab_ml_p1::demo_00"))
    clip = info["clips"]["fablab_ml_p1::demo_00"]
    assert track.meta["stale_landmark_frames"] == clip["stale_frames"] and clip["stale_frames"]
    assert track.meta["nan_landmark_frames"] == clip["nan_frames"] and clip["nan_frames"]
    bad = clip["stale_frames"] + clip["nan_frames"]
    assert not track.frames["mano_valid"][bad].any()
    assert track.frames["mano_valid"].sum() == len(track.frames["mano_valid"]) - len(bad)
    assert conv.store_attrs()["mano_origin"] == "keypoint_fit"
    assert track.meta["trimmed_from"]["rgb_images_jpeg"] == 11


def test_labels_join_by_key_then_timestamp(world):
    _, _, conv = world
    assert conv.label_join["fablab_ml_p1::demo_00"] == "scene::clip"
    assert conv.label_join["fablab_ml_p1::demo_01"].startswith("timestamp overlap with fablab_ml_p1_p3_p4_merged_by_ts")
    assert conv.labels["fablab_ml_p1::demo_01"]["action"] == "pressing"
    assert conv.label_join["office_ml_p1::demo_001"] == "unlabelled"
    assert conv.extra_manifest()["unlabelled_clips"] == ["office_ml_p1::demo_001"]
    (track, _) = list(conv.convert_unit("office_ml_p1::demo_001"))
    assert track.meta["labels"] is None  # unlabelled clips are kept


def test_keypoint_fit_recovers_known_pose(mano_dir):
    import torch

    from converters.keypoint_fit import check_joint_order, fit_keypoints
    from hope_data.mano import get_layer

    layer = get_layer(mano_dir, "right")
    rng = np.random.default_rng(3)
    b = 6
    go = rng.normal(0, 0.6, (b, 3))
    pose = rng.normal(0, 0.25, (b, 45))
    betas = np.tile(rng.normal(0, 0.5, 10), (b, 1))
    transl = rng.normal([0, 0, 0.4], 0.05, (b, 3))
    with torch.no_grad():
        truth = layer(*(torch.tensor(x, dtype=torch.float32) for x in (go, pose, betas, transl))).joints.double().numpy()
    with torch.no_grad():  # the fit's joints-only forward is the layer's own joints
        fast = layer.joints(*(torch.tensor(x, dtype=torch.float32) for x in (go, pose, betas, transl)))
    np.testing.assert_allclose(fast.double().numpy(), truth, atol=1e-6)
    assert check_joint_order(truth, np.ones(b, bool)) is None
    fit = fit_keypoints(layer, truth, iterations=400)
    assert np.nanmean(fit.error_m) < 0.005
    err = np.linalg.norm(fit.joints - truth, axis=-1).mean()
    assert err < 0.005
    # the MPS order (fingertips first, wrist at 5) is caught
    mps = truth[:, [4, 8, 12, 16, 20, 0, 1, 2, 3, 5, 6, 7, 9, 10, 11, 13, 14, 15, 17, 18, 19]]
    assert check_joint_order(mps, np.ones(b, bool)) is not None


def test_estimates_attached(world, mano_dir, tmp_path):
    from converters.estimates.hope_npz import write_hope_npz

    info, _, _ = world
    rng = np.random.default_rng(1)
    n = 10
    params = [rng.normal(0, 0.3, (n, k)).astype(np.float32) for k in (3, 45, 10, 3)]
    valid = np.arange(n) % 4 != 1
    (tmp_path / "fablab_ml_p1").mkdir()
    write_hope_npz(tmp_path / "fablab_ml_p1" / "demo_00.npz", *params, valid=valid, side="right")
    conv = make_converter(info, mano_dir, estimates=tmp_path, estimates_format="hope", fit_keypoints=True)
    assert conv.store_attrs()["mano_origin"] == "hope"
    (right, left) = list(conv.convert_unit("fablab_ml_p1::demo_00"))
    for name, value in zip(("mano_global_orient", "mano_hand_pose", "mano_betas", "mano_transl"), params):
        np.testing.assert_allclose(right.frames[name], np.where(valid[:, None], value, 0), atol=1e-6)
    assert np.array_equal(right.frames["mano_valid"], valid)
    assert not left.frames["mano_valid"].any() and "no estimates" in left.meta["mano_note"]


def test_full_images_unchanged_and_crop_intrinsics(world, mano_dir):
    import cv2

    info, seqs, conv = world
    (track, _) = list(conv.convert_unit("fablab_ml_p1::demo_00"))
    with h5py.File(info["raw"] / "data" / "fablab_ml_p1.hdf5") as f:
        src = [bytes(x) for x in f["data/demo_00/rgb_images_jpeg"][:10]]
    assert track.images == src
    crop = make_converter(info, mano_dir, image_mode="crop")
    (ctrack, _) = list(crop.convert_unit("fablab_ml_p1::demo_00"))
    img = cv2.imdecode(np.frombuffer(ctrack.images[0], np.uint8), cv2.IMREAD_GRAYSCALE)
    assert img.shape == (224, 224)
    # the writer drew the joints as white dots: the adjusted K projects them onto bright pixels
    clip = info["clips"]["fablab_ml_p1::demo_00"]
    j = seqs[0].hand.joints[0]
    pc = j @ clip["world_to_cam"][:3, :3].T + clip["world_to_cam"][:3, 3]
    k = ctrack.frames["camera_K"][0].astype(np.float64)
    uv = (pc @ k.T)[:, :2] / pc[:, 2:]
    vals = [img[int(round(v)), int(round(u))] for u, v in uv if 0 <= u < 223.5 and 0 <= v < 223.5]
    assert len(vals) >= 15 and np.median(vals) > 150
    s = k[0, 0] / clip["K"][0, 0]
    assert k[1, 1] == pytest.approx(s * clip["K"][1, 1], rel=1e-5)
    assert crop.store_attrs()["image_mode"] == "crop"


def test_splits_deterministic_and_file(tmp_path, world, mano_dir):
    keys = [f"scene_{i % 3}::demo_{i:03d}" for i in range(100)]
    a = ot.default_splits(keys)
    assert a == ot.default_splits(list(reversed(keys)))
    counts = {s: sum(v == s for v in a.values()) for s in ("train", "val", "test")}
    assert counts == {"train": 80, "val": 10, "test": 10}
    import random

    order = sorted(keys)
    random.Random(42).shuffle(order)
    assert all(a[k] == "val" for k in order[:10]) and all(a[k] == "test" for k in order[10:20])
    info, _, _ = world
    split_file = tmp_path / "split.json"
    split_file.write_text(json.dumps({"train": ["fablab_ml_p1::demo_0"], "test": [["office_ml_p1", "demo_000"]]}))
    conv = make_converter(info, mano_dir, split_file=split_file, only_split="test")
    assert conv.splits["fablab_ml_p1::demo_00"] == "train"  # numeric suffix resolves demo_0 -> demo_00
    assert conv.units() == ["office_ml_p1::demo_000"]


# ---------------------------------------------------------------------------------------------- bad input

def test_missing_layout_and_mesh(world, mano_dir, tmp_path):
    info, _, _ = world
    with pytest.raises(HopeError, match="nope.json: layout file not found"):
        ot.OpenTouchConverter(info["raw"], mano_dir=mano_dir, layout=tmp_path / "nope.json",
                              subdiv_mesh=info["subdiv_mesh"])
    with pytest.raises(HopeError, match="nope.obj: subdivided mesh not found"):
        ot.OpenTouchConverter(info["raw"], mano_dir=mano_dir, layout=info["layout"], subdiv_mesh=tmp_path / "nope.obj")


def test_layout_out_of_range_ids(world, tmp_path):
    info, _, _ = world
    doc = json.loads(info["layout"].read_text())
    doc["positions"]["12-3"]["mano_vid"].append(10 ** 6)
    bad = tmp_path / "layout.json"
    bad.write_text(json.dumps(doc))
    n = load_subdiv_vertices(info["subdiv_mesh"]).shape[0]
    with pytest.raises(HopeError, match=r"layout.json: field 'positions.12-3.mano_vid' has vertex id 1000000"):
        load_layout(bad, n)


def test_mesh_off_the_template_is_refused(world, mano_dir, tmp_path):
    info, _, _ = world
    lines = info["subdiv_mesh"].read_text().splitlines()
    scaled = [" ".join(["v"] + [f"{1.02 * float(x):.9f}" for x in ln.split()[1:]]) if ln.startswith("v ") else ln
              for ln in lines]
    bad = tmp_path / "other.obj"
    bad.write_text("\n".join(scaled) + "\n")
    with pytest.raises(HopeError, match=r"other.obj: vertex \d+ lies .* mm off the flat zero-shape MANO template"):
        ot.OpenTouchConverter(info["raw"], mano_dir=mano_dir, layout=info["layout"], subdiv_mesh=bad)


def test_bad_files_are_reported_and_strict_fails(tmp_path, mano_dir, capsys):
    from hope_data.cli import main
    from hope_data.store import open_store

    seqs = [toy_sequence(mano_dir, frames=6, seed=i, seq_id=f"b{i}") for i in range(3)]
    info = writer.write(tmp_path / "raw", seqs, mano_dir=mano_dir, truncated_jpeg=True, empty_clip=True)
    with h5py.File(info["raw"] / "data" / "home_bedroom.hdf5", "w") as f:
        f.create_group("calibration")  # a scene file without `data`
    args = ["opentouch", str(info["raw"]), str(tmp_path / "out"), "--mano-dir", str(mano_dir),
            "--layout", str(info["layout"]), "--subdiv-mesh", str(info["subdiv_mesh"])]
    with pytest.raises(SystemExit) as e:
        main(args + ["--strict"])
    assert e.value.code == 1
    err = capsys.readouterr().err
    assert "home_bedroom.hdf5: no 'data' group" in err
    empty = info["empty_clip"]
    assert f"fablab_ml_p1.hdf5: clip {empty.split('::')[1]}: field 'timestamps' has 0 frames" in err
    trunc = [k for k, c in info["clips"].items() if c["truncated_frame"] is not None][0]
    scene, clip = trunc.split("::")
    assert f"{scene}.hdf5: clip {clip} field 'rgb_images_jpeg' frame {info['clips'][trunc]['truncated_frame']}: " \
           f"truncated JPEG" in err
    main(args + ["--overwrite"])  # without --strict: exit 0, the other clips converted
    store = open_store(tmp_path / "out")
    assert sorted(t.sequence for t in store.tracks) == ["fablab_ml_p1/demo_00", "fablab_ml_p1/demo_01"]
    assert sorted(store.manifest["failed_units"]) == sorted(["home_bedroom", empty, trunc])
    assert store.attrs["pressure_unit"] == "relative" and store.attrs["mano_origin"] == "none"
    assert store.attrs["opentouch"]["bridge"]["live_taxels"] == 169
    first = store.tracks[0]
    p = store.read("pressure", first.start, first.start + first.length)
    track = next(iter(ot.OpenTouchConverter(info["raw"], mano_dir=mano_dir, layout=info["layout"],
                                            subdiv_mesh=info["subdiv_mesh"]).convert_unit("fablab_ml_p1::demo_00")))
    np.testing.assert_array_equal(p, track.frames["pressure"])


@pytest.mark.parametrize("mutation, message", [
    ("polarity", r"field 'right_pressure': median taxel peak .* polarity"),
    ("microseconds", r"field 'timestamps': median frame step is 33333, expected nanoseconds"),
    ("mps_order", r"field 'right_hand_landmarks': median distances of landmarks 1,5,9,13,17"),
    ("flattened", None),
])
def test_format_facts_checked_on_the_data(world, mano_dir, tmp_path, mutation, message):
    import shutil

    info, _, _ = world
    raw = tmp_path / "raw"
    shutil.copytree(info["raw"] / "data", raw)
    with h5py.File(raw / "fablab_ml_p1.hdf5", "r+") as f:
        g = f["data/demo_00"]
        if mutation == "polarity":
            p = g["right_pressure"][()]
            g["right_pressure"][...] = np.where(p > 0, 3072 - p, 0)
        elif mutation == "microseconds":
            g["timestamps"][...] = g["timestamps"][()] // 1000
        elif mutation == "mps_order":
            lm = g["right_hand_landmarks"][()]
            g["right_hand_landmarks"][...] = lm[:, [4, 8, 12, 16, 20, 0, 1, 2, 3, 5, 6, 7, 9, 10, 11, 13, 14, 15, 17, 18, 19]]
        else:  # a flattened grid with the grid_shape attribute the official readers look for
            p = g["right_pressure"][()]
            del g["right_pressure"]
            g["right_pressure"] = p.reshape(-1, 256)
            g["right_pressure"].attrs["grid_shape"] = [16, 16]
    conv = ot.OpenTouchConverter(raw, mano_dir=mano_dir, layout=info["layout"], subdiv_mesh=info["subdiv_mesh"],
                                 fit_keypoints=mutation == "mps_order")
    if message is None:
        (track, _) = list(conv.convert_unit("fablab_ml_p1::demo_00"))
        (ref, _) = list(make_converter(info, mano_dir).convert_unit("fablab_ml_p1::demo_00"))
        np.testing.assert_array_equal(track.frames["pressure"], ref.frames["pressure"])
        return
    with pytest.raises(HopeError, match=r"fablab_ml_p1.hdf5: clip demo_00 " + message):
        list(conv.convert_unit("fablab_ml_p1::demo_00"))

"""MOW converter: contact against brute force rebuilt by hand from the files (smplx hand with MOW's own
layer settings, trimesh per-pair distances), MANO folding, watertight, splits, bad entries, HACO metrics."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh
from typer.testing import CliRunner

from converters.mow import convert as mow
from converters.conversion import run_conversion
from hope_data.errors import HopeError
from hope_data.store import open_store
from converters.synth_datasets import make_sequences
from converters.mow import synth as writer

THR = 0.035


@pytest.fixture(scope="module")
def world(tmp_path_factory, mano_dir):
    seqs = make_sequences("mow", 3, 1, 5, mano_dir, render=False, width=200, height=150)
    root = tmp_path_factory.mktemp("mow_raw")
    records = writer.write(root, seqs, mano_dir=mano_dir, missing_object_model=True, malformed_rotation=True,
                           undecodable_image=True)
    out = tmp_path_factory.mktemp("mow_store") / "store"
    report = run_conversion(mow.MOWConverter(root, mano_dir), out, progress=False)
    return root, records, report, open_store(out)


@pytest.fixture(scope="module")
def smplx_right(tmp_path_factory):
    """PyPI smplx MANO exactly as MOW/HACO build it (full pose, mean added), on a chumpy-free stand-in copy."""
    smplx = pytest.importorskip("smplx")
    from hope_data.standin import mano_pickle_bytes, standin_arrays

    d = tmp_path_factory.mktemp("mano_clean")
    (d / "MANO_RIGHT.pkl").write_bytes(mano_pickle_bytes(standin_arrays(0)[0], chumpy_style=False))
    return smplx.MANO(str(d / "MANO_RIGHT.pkl"), is_rhand=True, use_pca=False, flat_hand_mean=False,
                      dtype=torch.float64)


def _frame(store, track, field):
    return store.read(field, track.start, track.start + 1)[0]


def rebuild_from_files(root, entry, smplx_right):
    """Hand and object in MOW units, by hand from the raw files (no converter code)."""
    p = np.asarray(entry["hand_pose"], np.float64)
    with torch.no_grad():
        out = smplx_right(global_orient=torch.tensor(p[None, :3]), hand_pose=torch.tensor(p[None, 3:]),
                          betas=torch.zeros(1, 10, dtype=torch.float64), transl=torch.tensor([entry["trans"]]))
    hand = out.vertices[0].numpy()
    hand = entry["hand_s"] * (hand @ np.reshape(entry["hand_R"], (3, 3)) + np.asarray(entry["hand_t"]))
    model = trimesh.load(root / "models" / f"{entry['image_id']}.obj", process=False, force="mesh")
    v = np.asarray(model.vertices, np.float64)
    lo, hi = v.min(0), v.max(0)
    v = (v - (lo + hi) / 2) * (2.0 / (hi - lo).max())  # longest side to [-1, 1], box-centred
    v = (v - v.mean(0)) * [1.0, -1.0, 1.0]
    obj = entry["s"] * (v @ np.reshape(entry["R"], (3, 3)) + np.asarray(entry["t"]))
    return hand, obj, np.asarray(model.faces)


def brute_distance(points, verts, faces):
    """Exact unsigned distance: trimesh's per-pair closest point over every (point, triangle) pair."""
    tris = verts[faces]
    P, T = len(points), len(tris)
    closest = trimesh.triangles.closest_point(np.repeat(tris, P, axis=0), np.tile(points, (T, 1)))
    d = np.linalg.norm(closest - np.tile(points, (T, 1)), axis=1).reshape(T, P)
    return d.min(axis=0)


@pytest.mark.filterwarnings("ignore:Please import `csc_matrix`:DeprecationWarning")
def test_contact_matches_brute_force_rebuilt_from_files(world, smplx_right):
    root, records, report, store = world
    entries = {e["image_id"]: e for e in json.loads((root / "poses.json").read_text())}
    clean = [r for r in records if r["case"] == ""]
    assert sorted(t.track_id for t in store.tracks) == sorted(r["image_id"] for r in clean)
    for rec in clean:
        track = next(t for t in store.tracks if t.track_id == rec["image_id"])
        hand, obj, faces = rebuild_from_files(root, entries[rec["image_id"]], smplx_right)
        d = brute_distance(hand, obj, faces)
        decided = np.abs(d - THR) > 1e-6
        contact = _frame(store, track, "contact")
        assert 20 < contact.sum() < 700  # a real grasp: some vertices in contact, most not
        np.testing.assert_array_equal(contact[decided], (d < THR)[decided])
        # and the world's own placement (the writer's record) agrees
        np.testing.assert_array_equal(contact[decided], rec["contact"][decided])
        stored = _frame(store, track, "object_distance_mm").astype(np.float64)  # MOW units here
        np.testing.assert_allclose(stored, np.minimum(d, 0.05), atol=4e-5)
        assert _frame(store, track, "contact_valid").all() and not _frame(store, track, "pressure_valid").any()


def test_mano_fields_are_the_hand_divided_by_hand_s(world, smplx_right, mano_dir):
    from hope_data.mano import get_layer, load_mano_arrays

    root, records, _, store = world
    entries = {e["image_id"]: e for e in json.loads((root / "poses.json").read_text())}
    mean = load_mano_arrays(mano_dir, "right").hands_mean
    layer = get_layer(mano_dir, "right")
    assert {r["rotated_hand"] for r in records if r["case"] == ""} == {True, False}  # both placements
    for track in store.tracks:
        e = entries[track.track_id]
        hand, _, _ = rebuild_from_files(root, e, smplx_right)
        f = {k: _frame(store, track, k) for k in ("mano_global_orient", "mano_hand_pose", "mano_transl", "mano_betas")}
        assert _frame(store, track, "mano_valid")
        np.testing.assert_allclose(f["mano_hand_pose"], np.asarray(e["hand_pose"][3:]) + mean, atol=1e-6)
        assert not f["mano_betas"].any()
        with torch.no_grad():
            v = layer(*(torch.tensor(f[k][None]) for k in ("mano_global_orient", "mano_hand_pose", "mano_betas",
                                                            "mano_transl"))).vertices[0].double().numpy()
        np.testing.assert_allclose(v * e["hand_s"], hand, atol=2e-5)
        assert track.meta["scene_scale"] == e["hand_s"] and track.split == "all" and track.side == "right"
        # MOW's camera: f = max(H, W) px, principal point at its half; the folded hand projects as the MOW one
        K = _frame(store, track, "camera_K").astype(np.float64)
        w, h = track.meta["image_size"]
        np.testing.assert_allclose(K, [[max(w, h), 0, max(w, h) / 2], [0, max(w, h), max(w, h) / 2], [0, 0, 1]])
        uv = lambda p: (p[:, :2] / p[:, 2:]) @ K[:2, :2].T + K[:2, 2]  # noqa: E731
        np.testing.assert_allclose(uv(v), uv(hand), atol=1e-3)


def test_bad_entries_reported_per_entry(world):
    root, records, report, store = world
    failed = report.manifest["failed_units"]
    by_case = {r["case"]: r["image_id"] for r in records if r["case"]}
    assert set(failed) == set(by_case.values()) and report.units_converted == 3
    assert "field 'R' has 8 values, expected 9" in failed[by_case["malformed_rotation"]]
    assert "poses.json[4]" in failed[by_case["malformed_rotation"]]
    assert "models/" in failed[by_case["missing_object_model"]] and "missing" in failed[by_case["missing_object_model"]]
    assert "does not decode" in failed[by_case["undecodable_image"]] and ".jpg" in failed[by_case["undecodable_image"]]
    assert all("\n" not in m for m in failed.values())


def test_store_attributes_and_validation(world):
    from hope_data.validate import validate_store

    _, _, report, store = world
    rule = store.attrs["contact_rule"]
    assert (rule["kind"], rule["threshold"], rule["unit"], rule["comparison"]) == ("distance", THR, "mow_units", "<")
    assert store.attrs["distance_unit"] == "mow_units" and store.attrs["distance_clamp"] == 0.05
    assert "distance_clamp_mm" not in store.attrs  # no mm claim for a non-metric source
    assert validate_store(report.out) == []


def test_split_file_restricts_and_names_the_split(world, mano_dir, tmp_path):
    root, records, _, _ = world
    split = root / "splits" / "mow_test.npy"
    listed = set(np.load(split, allow_pickle=False).tolist())
    conv = mow.MOWConverter(root, mano_dir, split_file=split)
    assert set(conv.units()) == listed and len(listed) == len(records) - 1
    tracks = [t for u in sorted(listed) if not any(r["image_id"] == u and r["case"] for r in records)
              for t in conv.convert_unit(u)]
    assert {t.split for t in tracks} == {"test"} and len(tracks) == 2
    # an id the split lists but poses.json lacks fails alone
    extra = tmp_path / "mow_test.npy"
    np.save(extra, np.array(sorted(listed) + ["not_in_poses_frame000001"]))
    conv = mow.MOWConverter(root, mano_dir, split_file=extra)
    with pytest.raises(HopeError, match="not_in_poses_frame000001.*no entry"):
        list(conv.convert_unit("not_in_poses_frame000001"))
    pickled = tmp_path / "pickled.npy"
    np.save(pickled, np.array(["a", 1], dtype=object), allow_pickle=True)
    with pytest.raises(HopeError, match="pickled object array"):
        mow.read_split_file(pickled)
    assert mow.split_name(None) == "all" and mow.split_name(root / "mow_train.npy") == "train"


def _entry(**over):
    e = {"image_id": "cup_v_x_frame000001", "obj_url": "http://h/models/cup_v_x_frame000001.obj", "obj_name": "cup",
         "hand_pose": [0.1] * 48, "trans": [0, 0, 0], "hand_R": [1, 0, 0, 0, 1, 0, 0, 0, 1], "hand_t": [0, 0, 1],
         "hand_s": 2, "R": [1, 0, 0, 0, 1, 0, 0, 0, 1], "t": [0, 0, 5], "s": 0.3, "state": "done", "queue_id": "q"}
    e.update(over)
    return {k: v for k, v in e.items() if v is not None}


def test_parse_entry_checks_every_field():
    e = mow.parse_entry(_entry(), 0, "poses.json[0]")
    assert e.hand_s == 2.0 and e.obj_instance == "cup_v_x_frame000001" and e.R.shape == (3, 3)
    np.testing.assert_array_equal(mow.parse_entry(_entry(R=list(range(9))), 0, "p").R, np.arange(9).reshape(3, 3))
    cases = [
        (dict(R=[1] * 8), "field 'R' has 8 values, expected 9"),
        (dict(hand_R=[[1, 0, 0]] * 3), "field 'hand_R' has 3 values, expected 9"),
        (dict(hand_pose=[0.0] * 45), "field 'hand_pose' has 45 values, expected 48"),
        (dict(t=[0, "1", 0]), "field 't' holds a value that is not a number"),
        (dict(s=True), "field 's' is True"),
        (dict(hand_s="2"), "field 'hand_s' is '2'"),
        (dict(trans=None), "field 'trans' is missing"),
        (dict(image_id="bad id"), "field 'image_id'"),
        (dict(obj_url=5), "field 'obj_url'"),
    ]
    for over, message in cases:
        with pytest.raises(HopeError, match=message.replace("(", r"\(")):
            mow.parse_entry(_entry(**over), 3, "poses.json[3]")
    assert mow.parse_entry(_entry(obj_url=None), 0, "p").obj_instance == "cup_v_x_frame000001"
    # values (not structure): listed per part, the entry still parses
    values = [(dict(hand_s=-1.0), "hand", "field 'hand_s' is -1.0"),
              (dict(hand_pose=[float("nan")] + [0.0] * 47), "hand", "field 'hand_pose' holds NaN"),
              (dict(trans=[0, 0, 3e5]), "hand", "field 'trans' holds 3e+05, beyond 1e+04"),
              (dict(hand_pose=[20.0] + [0.0] * 47), "hand", "field 'hand_pose' holds a rotation of 20 rad"),
              (dict(t=[0, float("inf"), 0]), "object", "field 't' holds NaN or infinite"),
              (dict(s=0), "object", "field 's' is 0.0")]
    for over, part, message in values:
        e = mow.parse_entry(_entry(**over), 3, "poses.json[3]")
        problems = {"hand": e.hand_problems, "object": e.object_problems}
        assert [message in p for p in problems[part]] == [True] and not problems["object" if part == "hand" else "hand"]
    assert not mow.parse_entry(_entry(), 0, "p").hand_problems and not mow.parse_entry(_entry(), 0, "p").object_problems


def test_duplicate_and_unusable_ids_fail_alone(tmp_path, mano_dir):
    (tmp_path / "poses.json").write_text(json.dumps([_entry(), _entry(), {"image_id": 7}]))
    conv = mow.MOWConverter(tmp_path, mano_dir)
    assert conv.units() == ["cup_v_x_frame000001", "entry-0001", "entry-0002"]
    with pytest.raises(HopeError, match=r"poses.json\[1\]: field 'image_id' 'cup_v_x_frame000001' repeats entry 0"):
        list(conv.convert_unit("entry-0001"))
    with pytest.raises(HopeError, match=r"poses.json\[2\]: field 'image_id' is 7"):
        list(conv.convert_unit("entry-0002"))


def test_obj_reader_follows_neural_renderer(tmp_path):
    path = tmp_path / "m.obj"
    # a pentagon (fan-triangulated), texture/normal indices, a relative index, a 4th coordinate ignored
    path.write_text("v 0 0 0\nv 4 0 0\nv 4 2 0\nv 2 3 0 0.5\nv 0 2 1\nvt 0 0\n"
                    "f 1/1 2/1 3/1 4/1 5/1\nf -1 -2 -3\n")
    v, f = mow.read_obj_like_neural_renderer(path)
    np.testing.assert_array_equal(f, [[0, 1, 2], [0, 2, 3], [0, 3, 4], [4, 3, 2]])
    n = mow.normalise_like_neural_renderer(v, "m.obj")
    # longest side (x: 4) spans [-1, 1]; the others keep the ratio, centred on the box centre
    np.testing.assert_allclose(n.min(0), [-1, -0.75, -0.25])
    np.testing.assert_allclose(n.max(0), [1, 0.75, 0.25])
    c, fc = mow.center_vertices(n, f)
    np.testing.assert_allclose(c.mean(0), 0, atol=1e-12)
    np.testing.assert_allclose(c[:, 1], -(n[:, 1] - n[:, 1].mean()))
    np.testing.assert_array_equal(fc, f[:, ::-1])
    for bad, msg in (("v 0 0 0\n", "0 faces"), ("v 0 0 0\nv 1 0 0\nf 1 2 3\n", "refers to vertex 3"),
                     ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", "valid vertex indices")):
        path.write_text(bad)
        with pytest.raises(HopeError, match=msg):
            mow.read_obj_like_neural_renderer(path)


def test_watertight_options(tmp_path):
    box = trimesh.creation.box((1.0, 2.0, 0.5))
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    assert mow.make_watertight(v, f)[2] == "already_watertight"
    open_box = mow.make_watertight(v, f[1:])  # one triangle missing: a 3-edge hole
    assert open_box[2] == "trimesh_fill_holes" and len(open_box[1]) == 12
    sphere = trimesh.creation.icosphere(2)
    keep = sphere.vertices[sphere.faces].mean(1)[:, 2] < 0.5  # a cap cut away: a large hole
    vv, ff, method = mow.make_watertight(np.asarray(sphere.vertices), np.asarray(sphere.faces)[keep])
    assert method == "trimesh_convex_hull" and trimesh.Trimesh(vv, ff).is_watertight
    # HACO's shipped watertight_models/ win over the rebuild
    (tmp_path / "models").mkdir()
    (tmp_path / mow.WATERTIGHT_DIR).mkdir()
    lines = [f"v {x} {y} {z}" for x, y, z in v] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f[1:]]
    (tmp_path / "models" / "m.obj").write_text("\n".join(lines) + "\n")
    shipped = trimesh.creation.box((2.0, 1.0, 1.0))
    shipped.export(tmp_path / mow.WATERTIGHT_DIR / "m.obj")
    rv, rf, method = mow.object_rest_mesh(tmp_path, "m", watertight=True)
    assert method == "haco_watertight_models"
    np.testing.assert_allclose(np.ptp(rv, axis=0), [2.0, 1.0, 1.0])
    rv, rf, method = mow.object_rest_mesh(tmp_path, "m", watertight=False)
    assert method == "as_released" and len(rf) == 11
    np.testing.assert_allclose(np.ptp(rv, axis=0), [1.0, 2.0, 0.5])  # longest side 2 -> already [-1, 1]


def test_cli_with_watertight_and_threshold(world, mano_dir, tmp_path):
    from converters.cli import app

    root = world[0]
    out = tmp_path / "cli_store"
    result = CliRunner().invoke(app, ["mow", str(root), str(out), "--mano-dir", str(mano_dir), "--watertight",
                                      "--threshold", "0.02", "--split-file", str(root / "splits" / "mow_test.npy")])
    assert result.exit_code == 0, result.output
    store = open_store(out)
    assert store.attrs["contact_rule"]["threshold"] == 0.02 and "watertight" in store.attrs["contact_rule"]["object_mesh"]
    assert {t.meta["object_mesh"] for t in store.tracks} <= {"already_watertight", "trimesh_fill_holes", "trimesh_convex_hull"}
    assert len(store.tracks) == 2 and {t.split for t in store.tracks} == {"test"}


def test_provenance_records_each_own_option_under_its_name(world):
    """The manifest's converter.arguments has one key per option of `hope-convert mow` besides RAW and --mano-dir
    (recorded as the MANO file's sha256 instead), named as the option is, then the run's part and limit."""
    import inspect

    own = [name for name in inspect.signature(mow.command.build).parameters if name not in ("raw", "mano_dir")]
    assert own == ["split_file", "threshold", "clamp", "watertight", "contact_labels", "haco_labels"]
    assert list(world[3].attrs["converter"]["arguments"]) == [*own, "part", "limit"]


# ---- HACO metrics -------------------------------------------------------------------------------


def haco_by_hand(gt_rows, pred_rows):
    """HACO's compute_contact_metrics per image (None when a denominator is 0), then the mean with None -> 0."""
    per = []
    for gt, pred in zip(gt_rows, pred_rows):
        tp = sum(1 for g, p in zip(gt, pred) if g and p)
        npred, ngt = sum(pred), sum(gt)
        p = tp / npred if npred > 0 else None
        r = tp / ngt if ngt > 0 else None
        f = 2 * p * r / (p + r) if p is not None and r is not None and p + r > 0 else None
        per.append([0.0 if x is None else x for x in (p, r, f)])
    return np.mean(per, axis=0)


def test_haco_per_image_metrics_hand_computed():
    from hope_data.metrics import ContactPressureMetrics

    gt = np.array([[1, 1, 1, 0, 0, 0], [0, 0, 0, 0, 0, 0], [1, 1, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0]], bool)
    prob = np.array([[0.9, 0.6, 0.1, 0.7, 0.2, 0.5], [0.9, 0.1, 0.1, 0.1, 0.1, 0.1],
                     [0.1, 0.2, 0.3, 0.4, 0.1, 0.0], [0.2, 0.8, 0.1, 0.1, 0.1, 0.1]])
    # image 0: pred {0,1,3,5} (0.5 counts), tp 2 -> P 1/2, R 2/3, F1 4/7
    # image 1: no GT -> R None, F1 None -> 0; P = 0/1 = 0
    # image 2: nothing predicted -> P None, F1 None -> 0; R = 0
    # image 3: pred {1}, tp 0 -> P 0, R 0, P + R = 0 -> F1 None -> 0
    expected = np.array([0.5, 2 / 3, 4 / 7]) / 4
    np.testing.assert_allclose(haco_by_hand(gt, prob >= 0.5), expected)
    m = ContactPressureMetrics()
    z = np.zeros(gt.shape)
    m.update(prob, z, gt, np.ones_like(gt), z, np.zeros_like(gt))
    r = m.compute()
    np.testing.assert_allclose([r["haco_precision"], r["haco_recall"], r["haco_f1"]], expected)
    # pooled vertices: tp 2; fp 4 (image 0: v3, v5; image 1: v0; image 3: v1); fn 4 (0: v2; 2: v0, v1; 3: v0)
    assert r["vertex_precision"] == pytest.approx(1 / 3) and r["vertex_recall"] == pytest.approx(1 / 3)


def test_evaluation_on_a_mow_store_is_per_image(world):
    """hope-eval's scoring loop on the MOW store: C-Pre/C-Rec/C-F1 per image (None -> 0) and pooled vertices."""
    from hope_model.data import StoreClips
    from hope_model.evaluate import evaluate_dataset, markdown_report

    _, _, report, store = world
    gts = [_frame(store, t, "contact") for t in store.tracks]
    smallest = int(np.argmin([g.sum() for g in gts]))

    def rule(gt: np.ndarray, nothing: bool) -> np.ndarray:  # half the true contacts, plus 10 false ones
        pred = np.zeros_like(gt)
        if not nothing:
            idx = np.flatnonzero(gt)
            pred[idx[: len(idx) // 2]] = True
            pred[np.flatnonzero(~gt)[:10]] = True
        return pred

    def predictor(batch):
        c = batch["contact"].numpy()
        prob = np.zeros(c.shape, np.float32)
        for b in range(c.shape[0]):
            for t in range(c.shape[1]):
                nothing = bool(np.array_equal(c[b, t], gts[smallest]))
                prob[b, t] = rule(c[b, t], nothing)
        return {"contact_prob": torch.from_numpy(prob), "pressure": torch.zeros(c.shape)}

    data = StoreClips(report.out, clip_len=10, use_rgb=False, cover_all=True)
    res = evaluate_dataset(data, {"rule": predictor}, poser=None, use_pose=False, batch_size=2)["rule"]
    preds = [rule(g, i == smallest) for i, g in enumerate(gts)]
    np.testing.assert_allclose([res["haco_precision"], res["haco_recall"], res["haco_f1"]], haco_by_hand(gts, preds))
    tp = sum((g & p).sum() for g, p in zip(gts, preds))
    assert res["vertex_precision"] == pytest.approx(tp / sum(p.sum() for p in preds))
    assert res["vertex_recall"] == pytest.approx(tp / sum(g.sum() for g in gts))
    assert res["contact_samples"] == len(gts)
    table = markdown_report({"checkpoint": "x", "checkpoint_step": 0, "stores": [
        {"store": str(report.out), "source": "mow", "pressure_unit": "kPa", "clips": len(data), "results": {"rule": res}}]})
    assert all(k in table for k in ("haco_precision", "haco_recall", "haco_f1", "vertex_precision", "vertex_f1"))

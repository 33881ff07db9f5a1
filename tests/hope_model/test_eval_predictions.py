"""`hope-eval --predictions FILE STORE`: any method's per-vertex contact and pressure scored with hope-eval's
protocol. The store's own labels score F1 1 and MAE 0; labels plus a known offset on every pressure-labelled
vertex score exactly that MAE; predicting nothing scores what the all-zero baseline scores."""
from __future__ import annotations

import json

import numpy as np
import pytest

from tests.paper_world import build_stores  # noqa: E402


@pytest.fixture(scope="module")
def pvdb_store(tmp_path_factory, mano_dir):
    root = tmp_path_factory.mktemp("pred")
    return build_stores(root, mano_dir, sources=("pvdb",), features=False)["pvdb"]


def _labels(store_path):
    from hope_data.store import open_store

    s = open_store(store_path)
    return (s.read("contact").astype(bool), s.read("pressure").astype(np.float32),
            s.read("pressure_valid").astype(bool), s.read("contact_valid").astype(bool), s)


def _run(tmp_path, store, arrays, *extra):
    from hope_model.evaluate import main

    path = tmp_path / "pred.npz"
    np.savez(path, **arrays)
    try:
        main(["-", str(store), "--predictions", str(path), "--split", "all", "--out", str(tmp_path / "ev"), *extra])
    except SystemExit as e:
        assert e.code in (0, None)
    res = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    return res["stores"][0]["results"]


def test_the_labels_themselves_score_perfectly(tmp_path, pvdb_store):
    contact, pressure, pvalid, cvalid, _ = _labels(pvdb_store)
    assert (contact & cvalid).any()
    got = _run(tmp_path, pvdb_store, {"contact_prob": contact.astype(np.float32), "pressure": pressure})["predictions"]
    assert got["vertex_f1"] == pytest.approx(1.0) and got["frame_f1"] == pytest.approx(1.0)
    assert got["mae_all"] == pytest.approx(0.0, abs=1e-6) and got["rmse_all"] == pytest.approx(0.0, abs=1e-6)


def test_a_known_offset_gives_that_mae_and_subsets_count_missing_frames_as_nothing(tmp_path, pvdb_store):
    contact, pressure, pvalid, cvalid, store = _labels(pvdb_store)
    got = _run(tmp_path, pvdb_store, {"contact_prob": contact.astype(np.float32), "pressure": pressure + 0.25})
    assert got["predictions"]["mae_all"] == pytest.approx(0.25, abs=1e-5)
    assert got["predictions"]["rmse_all"] == pytest.approx(0.25, abs=1e-5)
    # only the first track's frames given: the rest score as no contact, zero pressure (computed here directly)
    t0 = store.tracks[0]
    rows = np.arange(t0.start, t0.start + t0.length)
    sub = _run(tmp_path, pvdb_store, {"contact_prob": contact[rows].astype(np.float32), "pressure": pressure[rows],
                                      "frame": rows})["predictions"]
    pred_p = np.zeros_like(pressure)
    pred_p[rows] = pressure[rows]
    want_mae = float(np.abs(pred_p - pressure)[pvalid].mean())
    assert sub["mae_all"] == pytest.approx(want_mae, rel=1e-5)
    tp = int((contact & cvalid)[rows].sum())
    fn = int((contact & cvalid).sum()) - tp
    want_f1 = 2 * tp / (2 * tp + fn) if tp + fn else None
    assert sub["vertex_f1"] == pytest.approx(want_f1)


def test_a_file_of_the_wrong_shape_is_refused_with_one_line(tmp_path, pvdb_store, capsys):
    from hope_model.evaluate import main

    path = tmp_path / "bad.npz"
    np.savez(path, contact_prob=np.zeros((3, 10), np.float32))
    with pytest.raises(SystemExit) as e:
        main(["-", str(pvdb_store), "--predictions", str(path), "--split", "all", "--out", str(tmp_path / "ev")])
    assert e.value.code == 1
    assert "contact_prob" in capsys.readouterr().err

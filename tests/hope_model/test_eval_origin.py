"""hope-eval names each store's MANO input by where it came from (issue 33, item 11), says n/a where there is
nothing to measure (item 7) and picks its device as training does (item 15)."""
from __future__ import annotations

import inspect
import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from hope_data.errors import HopeError
from hope_model.evaluate import app as eval_app
from hope_model.evaluate import cli as eval_cli
from hope_model.evaluate import evaluate_checkpoint, mano_input_label, write_report
from hope_model.train import train
from tests.hope_model.test_train import mano, plane_track, tiny_config, write_store  # noqa: F401  (mano: a fixture)
from tests.hope_model.test_train_mixture import attach_offset_estimates


def write_origin_store(path, tracks, mano_origin, source="pvdb"):
    """A kPa store whose own MANO came from `mano_origin` (PVDB's converter records the estimates' format)."""
    return write_store(path, tracks, source=source, mano_origin=mano_origin)


@pytest.fixture(scope="module")
def pvdb_like(mano, tmp_path_factory):
    """A PVDB-like store (MANO from HaWoR, no ground-truth hand) with an estimate set 'mine' of format
    'hope', a test split without any contact vertex, and a checkpoint trained on it with the estimates."""
    root = tmp_path_factory.mktemp("origin")
    rng = np.random.default_rng(21)
    free = plane_track(mano, "f0", "right", 12, rng, split="test")[0]
    free.frames["contact"][:] = False
    free.frames["pressure"][:] = 0
    store = write_origin_store(root / "pvdb", [plane_track(mano, "a0", "right", 23, rng)[0],
                                              plane_track(mano, "a1", "left", 12, rng)[0], free], "hawor")
    attach_offset_estimates(store, root / "est", name="mine")
    cfg = tiny_config(store, root / "run", max_steps=2, epochs=1)
    cfg.data.stores[0].hand_input = "mine"
    return store, train(cfg)["checkpoint"], free


def test_the_mano_input_is_named_by_its_origin_never_gt(pvdb_like, tmp_path):
    store, ckpt, _ = pvdb_like
    own = evaluate_checkpoint(ckpt, [store], split="train", hand_input="gt", baselines=False, device="cpu")
    entry = own["stores"][0]
    assert (entry["hand_input"], entry["mano_origin"]) == ("gt", "hawor")  # the store's attribute, not "gt"
    assert own["trained_on"] == [{"name": "pvdb", "path": str(store), "weight": 1.0, "hand_input": "mine",
                                  "mano_origin": "hope"}]
    write_report(own, tmp_path / "own")
    md = (tmp_path / "own" / "metrics.md").read_text()
    assert "MANO input: hawor (the store's own mano_*)" in md and "hand input: gt" not in md
    tables = (tmp_path / "own" / "tables.md").read_text()
    assert "| source | MANO input | method |" in tables and "| pvdb | hawor | vertexformer |" in tables
    assert "| `" + ckpt + "` | pvdb(hope (estimates/mine)) |" in tables
    assert "| gt |" not in tables and "(gt)" not in tables

    estimated = evaluate_checkpoint(ckpt, [store], split="train", baselines=False, device="cpu")["stores"][0]
    assert (estimated["hand_input"], estimated["mano_origin"]) == ("mine", "hope")  # the set's format
    assert mano_input_label(estimated) == "hope (estimates/mine)"
    assert mano_input_label({"hand_input": "hawor", "mano_origin": "hawor"}) == "hawor"
    assert mano_input_label({"hand_input": "gt"}) == "gt"  # results written before origins were recorded


def test_a_split_without_contact_reports_na_and_a_real_zero_stays_zero(pvdb_like, tmp_path):
    store, ckpt, free = pvdb_like
    results = evaluate_checkpoint(ckpt, [store], split="test", device="cpu")
    scores = results["stores"][0]["results"]
    zero = scores["baseline_zero"]
    # labelled pressure is 0 on every vertex: the all-zero baseline's error is a measured 0 ...
    assert zero["mae_all"] == 0.0 and zero["pressure_vertices_all"] == 12 * 778
    # ... but there is no contact vertex to score: n/a, for every predictor
    for metrics in scores.values():
        assert metrics["mae_contact"] is None and metrics["rmse_contact"] is None
        assert metrics["vertex_recall"] is None and metrics["vertex_f1"] is None and metrics["haco_f1"] is None
    assert zero["vertex_precision"] is None  # it predicts no contact at all
    model = scores["vertexformer"]
    predicted = model["vertex_precision"]
    assert predicted is None or predicted == 0.0  # any predicted contact is a false alarm
    write_report(results, tmp_path)
    data = json.loads((tmp_path / "metrics.json").read_text())
    assert data["stores"][0]["results"]["baseline_zero"]["mae_contact"] is None  # null in JSON
    row = next(line for line in (tmp_path / "metrics.md").read_text().splitlines() if line.startswith("| baseline_zero |"))
    header = next(line for line in (tmp_path / "metrics.md").read_text().splitlines() if line.startswith("| predictor |"))
    cells = dict(zip([c.strip() for c in header.split("|")[1:-1]], [c.strip() for c in row.split("|")[1:-1]]))
    assert (cells["vertex_f1"], cells["mae_contact"], cells["mae_all"]) == ("n/a", "n/a", "0.0000")


def test_device_defaults_to_auto_like_training(pvdb_like):
    store, ckpt, _ = pvdb_like
    assert inspect.signature(eval_cli).parameters["device"].default == "auto"
    assert inspect.signature(evaluate_checkpoint).parameters["device"].default == "auto"
    help_text = CliRunner().invoke(eval_app, ["--help"], terminal_width=200).output
    assert "auto (CUDA when available" in help_text
    if torch.cuda.is_available():
        return
    auto = evaluate_checkpoint(ckpt, [store], split="train", baselines=False)  # auto = cpu here
    cpu = evaluate_checkpoint(ckpt, [store], split="train", baselines=False, device="cpu")
    assert auto["stores"][0]["results"] == cpu["stores"][0]["results"]
    with pytest.raises(HopeError, match=r"--device: 'cuda' asked for but CUDA is not available \(use auto or cpu\)"):
        evaluate_checkpoint(ckpt, [store], device="cuda")

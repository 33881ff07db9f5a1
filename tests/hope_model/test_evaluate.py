"""hope-eval's scoring rules and tables against hand-computed values."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from hope_data.errors import HopeError
from hope_model.data import InMemoryClips
from hope_model.evaluate import PRESSURE_METRICS, evaluate_dataset, paper_tables, read_results, write_report

V = 778


def _sample(contact_frames, has_input, pressure=None):
    t = len(has_input)
    contact = np.zeros((t, V), bool)
    for f, verts in contact_frames.items():
        contact[f, verts] = True
    labelled = np.ones((t, V), bool)
    inp = np.asarray(has_input, bool)
    p = np.zeros((t, V), np.float32) if pressure is None else pressure
    return {"hand_pose": np.zeros((t, 45), np.float32), "betas": np.zeros((t, 10), np.float32),
            "global_orient": np.zeros((t, 3), np.float32), "transl": np.zeros((t, 3), np.float32),
            "mano_valid": inp, "pressure": p, "contact": contact,
            # training masks drop frames without input; evaluation keeps the label masks too
            "pressure_valid": labelled & inp[:, None], "contact_valid": labelled & inp[:, None],
            "label_pressure_valid": labelled, "label_contact_valid": labelled,
            "is_left": np.asarray(False), "source": np.asarray(0), "frame_mask": np.ones(t, bool),
            "verts_local": np.zeros((t, V, 3), np.float32)}


def oracle(batch):
    """Predicts the labels exactly wherever it is asked."""
    return {"contact_prob": batch["contact"].float(), "pressure": batch["pressure"].float()}


def test_frames_without_hand_input_count_as_predicting_nothing():
    # 4 frames, 10 contact vertices each; the estimator missed frames 1 and 3
    p = np.zeros((4, V), np.float32)
    p[:, :10] = 3.0
    data = InMemoryClips([_sample({f: slice(0, 10) for f in range(4)}, [True, False, True, False], p)])
    r = evaluate_dataset(data, {"oracle": oracle}, poser=None, use_pose=True, batch_size=1)["oracle"]
    assert r["frames_without_input"] == 2
    assert (r["vertex_precision"], r["vertex_recall"]) == (1.0, 0.5)  # 20 of 40 true contacts found
    assert r["contact_samples"] == 4 and r["haco_f1"] == pytest.approx(0.5)  # two perfect samples, two zeros
    assert r["mae_contact"] == pytest.approx(1.5)  # |0 - 3| on the 20 unpredicted of 40 contact vertices


def test_tables_follow_the_results_and_say_na_for_contact_only(tmp_path):
    metrics = {"frame_precision": 1.0, "frame_recall": 0.5, "frame_f1": 2 / 3, "vertex_precision": 0.25,
               "vertex_recall": 0.125, "vertex_f1": 1 / 6, "haco_precision": 0.3, "haco_recall": 0.2, "haco_f1": 0.24,
               "contact_samples": 7, "frames_without_input": 1, "mae_all": 0.75, "rmse_all": 1.0, "mae_contact": 2.0,
               "mae_non_contact": 0.5}
    contact_only = {**metrics, **{k: None for k in PRESSURE_METRICS}}
    results = {"checkpoint": "run/ckpt.pt", "checkpoint_step": 3, "split": "test",
               "model": {"use_rgb": False, "use_pose": True, "use_temporal": True},
               "trained_on": [{"name": "pvdb", "hand_input": "hawor"}],
               "stores": [{"store": "s/pvdb", "source": "pvdb", "pressure_unit": "kPa", "has_pressure": True,
                           "hand_input": "hawor", "clips": 2, "results": {"vertexformer": metrics}},
                          {"store": "s/dexycb", "source": "dexycb", "pressure_unit": None, "has_pressure": False,
                           "hand_input": "gt", "mano_origin": "ground_truth", "clips": 2,
                           "results": {"vertexformer": contact_only}}]}
    other = {**results, "checkpoint": "run2/ckpt.pt", "model": {"use_rgb": True, "use_pose": False, "use_temporal": True}}
    write_report(results, tmp_path)
    text = (tmp_path / "tables.md").read_text()
    assert "| pvdb | hawor | vertexformer | 1.0000 | 0.5000 | 0.6667 | 0.2500 | 0.1250 | 0.1667 |" in text
    assert "| pvdb | kPa | hawor | vertexformer | 0.7500 | 1.0000 | 2.0000 | 0.5000 | n/a | n/a |" in text
    assert "| dexycb | contact only" not in text  # contact-only stores have no Table 2 row
    # the MANO input is named by its origin (the store's mano_origin), not by the hand_input setting "gt"
    assert "| dexycb | ground_truth | vertexformer | 0.3000 | 0.2000 | 0.2400 | 7 | 1 |" in text
    assert "Not run (pass `--robustness`" in text
    assert "pressure unit: contact only" in (tmp_path / "metrics.md").read_text()
    assert read_results(tmp_path / "metrics.json")["stores"][1]["results"]["vertexformer"]["mae_all"] is None
    both = paper_tables(results, [other])
    # Tables 3/4: one row per run; columns dexycb, pvdb (vertex F1) then dexycb, pvdb (MAE)
    assert "| `run/ckpt.pt` | pvdb(hawor) | True | False | True | 0.1667 | 0.1667 | n/a | 0.7500 |" in both
    assert "| `run2/ckpt.pt` | pvdb(hawor) | False | True | True | 0.1667 | 0.1667 | n/a | 0.7500 |" in both


def test_compare_refuses_what_hope_eval_did_not_write(tmp_path):
    (tmp_path / "x.json").write_text('{"a": 1}')
    with pytest.raises(HopeError, match="field 'stores' missing"):
        read_results(tmp_path / "x.json")


def test_model_package_imports_no_converter_but_the_demos_and_the_estimate_importer():
    """DESIGN: hope_model depends only on the store reader. Its imports of `converters`, read from the
    source: only the demo (which builds raw datasets) and hope-predict's estimate importer; evaluation
    takes PVDB's pad geometry from hope_data.pad."""
    import ast
    from pathlib import Path

    package = Path(__file__).resolve().parents[2] / "hope_model"
    found = set()
    for path in sorted(package.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            found.update((path.name, n) for n in names if n.split(".")[0] == "converters")
    assert found == set()

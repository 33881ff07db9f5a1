"""The two newest sources (issue 34) as a user meets them: hope-synth's dataset converted with the printed
hope-convert commands, validated, packed, trained on in one mixture (EgoPressure's kPa pressure beside
ContactPose's contact-only labels) and scored by hope-eval.

Expected values come from the stores themselves: the all-zero baseline's pressure error is the mean
stored pressure over the evaluated frames' labelled vertices, and its count is the number of those
vertex-frames; a contact-only store has no pressure to score (n/a, not 0).
"""
from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from converters import synth_datasets
from converters.cli import app as convert_app
from hope_data.store import open_store
from hope_data.validate import validate_store
from hope_model.config import config_from_dict
from hope_model.evaluate import evaluate_checkpoint
from hope_model.train import train


def _convert(source: str, root, mano_dir, sequences: int, frames: int):
    seqs = synth_datasets.make_sequences(source, sequences, frames, 3, mano_dir, render=True, width=64, height=36)
    ds = synth_datasets.write_dataset(source, root / f"raw_{source}", seqs, mano_dir, estimates=None)
    store = root / source
    for argv in ds.commands(store):
        result = CliRunner().invoke(convert_app, argv)
        assert result.exit_code == 0, (argv, result.output)
    return store


@pytest.fixture(scope="module")
def stores(tmp_path_factory, mano_dir):
    root = tmp_path_factory.mktemp("new_sources")
    return {"egopressure": _convert("egopressure", root, mano_dir, 4, 24),
            "contactpose": _convert("contactpose", root, mano_dir, 6, 40)}


def test_each_validates_and_packs(stores):
    for source, path in stores.items():
        assert validate_store(path) == [], source  # the list of defects
        result = CliRunner().invoke(convert_app, ["pack", str(path), "--clip-len", "4", "--stride", "4"])
        assert result.exit_code == 0, result.output
        assert sum(int(n.split()[1]) for n in result.output.splitlines() if " clips in " in n) > 0, result.output


def _labelled_mean(path, split: str) -> tuple[float, int]:
    """Mean stored pressure over the pressure-labelled vertex-frames of a split, and their count."""
    store = open_store(path)
    total, n = 0.0, 0
    for t in store.tracks:
        if t.split != split:
            continue
        f = store.track_frames(t.index, fields=["pressure", "pressure_valid"])
        total += float(np.abs(f["pressure"][f["pressure_valid"]].astype(np.float64)).sum())
        n += int(f["pressure_valid"].sum())
    return total / max(n, 1), n


def test_a_mixture_of_both_trains_and_hope_eval_scores_each(stores, mano_dir, tmp_path):
    cfg = config_from_dict({
        "model": {"dim": 16, "layers": 1, "heads": 2, "use_rgb": False, "max_frames": 4},
        "data": {"stores": [{"path": str(stores["egopressure"]), "weight": 1.0, "split": "train"},
                            {"path": str(stores["contactpose"]), "weight": 1.0, "split": "train"}],
                 "clip_len": 4, "stride": 4, "mano_dir": str(mano_dir)},
        "train": {"batch_size": 2, "epochs": 1, "lr": 3e-3, "out": str(tmp_path / "run"), "log_every": 1,
                  "progress": False},
    })
    train(cfg)
    results = evaluate_checkpoint(tmp_path / "run" / "checkpoint_last.pt",
                                  [stores["egopressure"], stores["contactpose"]], split="test", device="cpu")
    ego, cp = (entry["results"] for entry in results["stores"])
    mean, n = _labelled_mean(stores["egopressure"], "test")
    assert n > 0 and ego["baseline_zero"]["pressure_vertices_all"] == n
    assert ego["baseline_zero"]["mae_all"] == pytest.approx(mean, rel=1e-4)
    assert ego["vertexformer"]["mae_all"] is not None and 0.0 <= ego["vertexformer"]["mae_all"] < 1e3
    for metrics in cp.values():  # contact only: no pressure to score
        assert metrics["mae_all"] is None
    f1 = cp["vertexformer"]["vertex_f1"]
    assert f1 is None or 0.0 <= f1 <= 1.0
    assert cp["baseline_zero"]["vertex_precision"] is None  # it predicts no contact at all

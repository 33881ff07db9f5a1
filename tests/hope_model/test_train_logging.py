"""What a training run logs (issue 33, items 5 and 7): n/a, never 0, where a validation store has nothing to
measure (CSV "n/a", JSON null, nothing in TensorBoard); the config as TensorBoard hparams with the final
validation; an optional Weights & Biases run; optional TensorBoard figures of one validation clip."""
from __future__ import annotations

import csv
import json
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from hope_data.errors import HopeError
from hope_model.config import StoreSource
from hope_model.train import format_summary, train
from tests.hope_model.test_train import mano, plane_track, tiny_config, write_store  # noqa: F401  (mano: a fixture)


class FakeWandb(types.ModuleType):
    """Records what hope-train hands to `wandb` (init, log, summary, Image, finish)."""

    def __init__(self):
        super().__init__("wandb")
        self.inits, self.logs, self.finished = [], [], 0
        self.summary = {}

    def init(self, **kwargs):
        self.inits.append(kwargs)
        fake = self

        class Run:
            id = "run123"
            summary = fake.summary

            def log(self, values, step=None):
                fake.logs.append((step, dict(values)))

            def finish(self):
                fake.finished += 1

        return Run()

    class Image:
        def __init__(self, path):
            self.path = path


@pytest.fixture(scope="module")
def logged_run(mano, tmp_path_factory):
    """4 steps on a kPa store, validated every 2 steps on a contact-only store (pressure unlabelled) and on
    a split without a contact vertex; W&B on (a recording stand-in for the package), figures every
    validation."""
    root = tmp_path_factory.mktemp("logged")
    rng = np.random.default_rng(11)
    train_store = write_store(root / "train", [plane_track(mano, "t0", "right", 23, rng)[0],
                                               plane_track(mano, "t1", "left", 12, rng)[0]])
    contact_only = plane_track(mano, "c0", "right", 14, rng, split="val")[0]
    contact_only.frames["pressure"][:] = 0
    contact_only.frames["pressure_valid"][:] = False
    no_contact = plane_track(mano, "n0", "left", 11, rng, split="val")[0]
    no_contact.frames["contact"][:] = False
    no_contact.frames["pressure"][:] = 0  # labelled everywhere, and 0: a real 0 for the all-zero baseline
    write_store(root / "conly", [contact_only])
    write_store(root / "free", [no_contact])
    cfg = tiny_config(train_store, root / "run", max_steps=4, val_every=2, wandb=True, wandb_mode="offline",
                      tb_figures_every=1)
    cfg.data.val_stores = [StoreSource(path=str(root / "conly"), split="val"),
                           StoreSource(path=str(root / "free"), split="val")]
    fake = FakeWandb()
    saved = sys.modules.get("wandb")
    sys.modules["wandb"] = fake
    try:
        result = train(cfg)
    finally:
        if saved is None:
            sys.modules.pop("wandb", None)
        else:
            sys.modules["wandb"] = saved
    return result, fake, cfg, no_contact


def _events(out):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(out), size_guidance={"images": 0, "scalars": 0})
    events.Reload()
    return events


def test_nothing_to_measure_is_na_in_every_log(logged_run):
    result, _, _, no_contact = logged_run
    out = result["out"]
    rows = list(csv.DictReader(open(f"{out}/val_metrics.csv")))
    conly = [r for r in rows if r["store"] == "conly-val"]
    free = [r for r in rows if r["store"] == "free-val"]
    assert [int(r["step"]) for r in conly] == [2, 4] and len(free) == 2
    for r in conly:  # contact-only: every pressure number is n/a; contact is scored
        assert (r["mae_all"], r["mae_contact"], r["rmse_all"], r["pressure_vertices_all"]) == ("n/a",) * 4
        assert 0.0 <= float(r["vertex_f1"]) <= 1.0 and int(r["contact_samples"]) == 14
    for r in free:  # no contact vertex: F1, recall and mae_contact are n/a; mae_all is measured
        assert (r["vertex_f1"], r["vertex_recall"], r["mae_contact"], r["haco_f1"]) == ("n/a",) * 4
        assert int(r["pressure_vertices_all"]) == 11 * 778 and float(r["mae_all"]) >= 0.0
    summary = json.loads(open(f"{out}/summary.json").read())
    final = summary["final_validation"]
    assert final["conly-val"]["mae_all"] is None and final["free-val"]["vertex_f1"] is None
    assert final["free-val"]["mae_non_contact"] == pytest.approx(final["free-val"]["mae_all"])  # every vertex non-contact
    # the best checkpoint follows the only store that measures vertex_f1
    assert summary["best"]["value"] == max(float(r["vertex_f1"]) for r in conly)
    text = format_summary(summary)
    assert "  conly-val: vertex_f1 " in text and "mae_all n/a" in text and "  free-val: vertex_f1 n/a, mae_all " in text
    events = _events(out)
    tags = set(events.Tags()["scalars"])
    assert "val/conly-val/vertex_f1" in tags and "val/free-val/mae_all" in tags
    assert not {"val/conly-val/mae_all", "val/conly-val/rmse_all", "val/free-val/vertex_f1",
                "val/free-val/mae_contact"} & tags
    assert [e.value for e in events.Scalars("val/free-val/mae_all")] == pytest.approx([float(r["mae_all"]) for r in free])


def test_hparams_hold_the_flattened_config_and_the_final_validation(logged_run):
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader
    from tensorboard.plugins.hparams.plugin_data_pb2 import HParamsPluginData

    result, _, cfg, _ = logged_run
    out = result["out"]
    final = result["summary"]["final_validation"]
    start = None
    for path in Path(out).glob("events.out.tfevents.*"):
        for event in EventFileLoader(str(path)).Load():
            for value in event.summary.value:
                if value.metadata.plugin_data.plugin_name == "hparams":
                    data = HParamsPluginData.FromString(value.metadata.plugin_data.content)
                    if data.HasField("session_start_info"):
                        start = data.session_start_info
    assert start is not None
    hp = start.hparams
    assert hp["model.dim"].number_value == 16 and hp["train.lr"].number_value == pytest.approx(3e-3)
    assert hp["train.val_metric"].string_value == "vertex_f1" and hp["train.max_steps"].number_value == 4
    assert json.loads(hp["data.val_stores"].string_value)[0]["path"] == cfg.data.val_stores[0].path
    assert hp["model.force_scale"].number_value == pytest.approx(result["summary"]["force_scale"])  # the resolved value
    scalars = _events(out)
    assert scalars.Scalars("hparams/conly-val/vertex_f1")[-1].value == pytest.approx(final["conly-val"]["vertex_f1"])
    assert scalars.Scalars("hparams/free-val/mae_all")[-1].value == pytest.approx(final["free-val"]["mae_all"])
    assert "hparams/free-val/vertex_f1" not in scalars.Tags()["scalars"]  # n/a is not a metric value


def test_wandb_gets_the_same_numbers_and_the_figures(logged_run):
    result, fake, cfg, _ = logged_run
    out = result["out"]
    (init,) = fake.inits
    assert (init["mode"], init["project"], init["name"], init["dir"]) == ("offline", "hope", "run", out)
    assert init["config"]["train"]["max_steps"] == 4 and fake.finished == 1
    train_rows = list(csv.DictReader(open(f"{out}/metrics.csv")))
    logged = {step: values for step, values in fake.logs if "train/loss" in values}
    assert {s: v["train/loss"] for s, v in logged.items()} == pytest.approx({int(r["step"]): float(r["loss"])
                                                                             for r in train_rows})
    val_rows = list(csv.DictReader(open(f"{out}/val_metrics.csv")))
    val_logged = {step: values for step, values in fake.logs if any(k.startswith("val/") and "labels" not in k
                                                                     for k in values)}
    for r in val_rows:
        for key in ("vertex_f1", "mae_all"):
            tag = f"val/{r['store']}/{key}"
            if r[key] == "n/a":
                assert tag not in val_logged[int(r["step"])]
            else:
                assert val_logged[int(r["step"])][tag] == pytest.approx(float(r[key]))
    assert fake.summary["final/conly-val/vertex_f1"] == pytest.approx(result["summary"]["final_validation"]["conly-val"]["vertex_f1"])
    assert Path(out, "wandb_run_id.txt").read_text() == "run123"  # a resumed run continues this W&B run
    # figures: one per validation, of the first validation store, in TensorBoard and W&B
    images = [(s, v) for s, v in fake.logs if "val/conly-val/labels_and_prediction" in v]
    assert [s for s, _ in images] == [2, 4]
    assert sorted(p.name for p in Path(out, "figures").iterdir()) == \
        ["conly-val_step0000002.png", "conly-val_step0000004.png"]
    tb_images = _events(out).Images("val/conly-val/labels_and_prediction")
    assert [e.step for e in tb_images] == [2, 4] and tb_images[0].width > 100


def test_a_missing_wandb_package_is_one_line_before_anything_is_written(mano, tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from hope_model.train import app

    monkeypatch.setitem(sys.modules, "wandb", None)  # import wandb -> ImportError
    config = tmp_path / "c.yaml"
    config.write_text(json.dumps({"model": {"dim": 8, "layers": 1, "heads": 2, "use_rgb": False},
                                  "data": {"stores": ["stores/none"]},
                                  "train": {"out": str(tmp_path / "run"), "wandb": True}}))
    result = CliRunner().invoke(app, [str(config)])
    assert result.exit_code == 1
    assert result.output == ("error: train.wandb: the wandb package is not installed (pip install wandb, or set "
                             "train.wandb=false)\n")
    assert not (tmp_path / "run").exists()
    cfg = tiny_config("stores/none", tmp_path / "run", wandb=True, wandb_mode="sometimes")
    with pytest.raises(HopeError, match="train.wandb_mode: 'sometimes', expected one of online, offline, disabled"):
        train(cfg)

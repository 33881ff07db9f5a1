"""`make demo` without its pictures, video and robustness sweep: four synthetic sources through their
real converters, training, evaluation and the report; the trained model beats the trivial
baselines on the held-out split (the same data and training as `make demo`, so the same numbers)."""
from __future__ import annotations

import numpy as np
import pytest

from hope_model import demo


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    return out, demo.run_demo(out, "check", seed=0)


def test_every_source_converts_and_the_report_has_its_tables(demo_run):
    out, result = demo_run
    assert [r.source for r in result["results"] if r.ok] == list(demo.SOURCES)
    for r in result["results"]:
        assert r.info["splits"].get("test", [0])[0] >= 1, r.source  # each source holds out a track
        assert r.info["shards"] >= 1 and r.command.startswith("hope-convert " + r.source)
    text = (out / "report.md").read_text()
    assert "## Held-out split: model against the trivial baselines" in text
    for name in ("| vertexformer |", "| baseline_zero |", "| baseline_prior |", "vertex_f1", "mae_all", "haco_f1"):
        assert name in text
    for source in demo.SOURCES:
        assert f"### {source} — `" in text  # hope-eval's table for every store
    assert (out / "eval" / "metrics.json").is_file()


def test_model_beats_the_trivial_baselines_on_vertex_f1(demo_run):
    _, result = demo_run
    checks = [c for c in demo.baseline_checks(result["evaluation"]["pooled"]) if c["metric"] == "vertex_f1"]
    assert len(checks) == 2 and all(c["ok"] for c in checks), checks


def test_model_beats_the_all_zero_baseline_on_pressure_mae(demo_run):
    _, result = demo_run
    checks = [c for c in demo.baseline_checks(result["evaluation"]["pooled"]) if c["metric"] == "mae_all"]
    assert len(checks) == 2 and all(c["ok"] for c in checks), checks


def test_zero_baseline_matches_the_stores(demo_run):
    """baseline_zero's pressure MAE is the mean labelled pressure over the held-out frames with MANO."""
    from hope_data.store import open_store

    _, result = demo_run
    total, count = 0.0, 0
    for r in result["results"]:
        store = open_store(r.store)
        for t in store.tracks:
            if t.split != "test":
                continue
            p = store.read("pressure", t.start, t.start + t.length)
            valid = store.read("pressure_valid", t.start, t.start + t.length)
            valid &= store.read("mano_valid", t.start, t.start + t.length)[:, None]
            total += float(np.abs(p[valid]).sum())
            count += int(valid.sum())
    zero = result["evaluation"]["pooled"]["baseline_zero"]
    assert count > 0 and zero["pressure_vertices_all"] == count
    assert zero["mae_all"] == pytest.approx(total / count, rel=1e-6)

"""Mixtures carry every per-store setting (issue 33, items 1 and 3): `hope-convert mix` records split,
format, hand input and unit scale; hope-train takes them from it, refuses a mixture that would change
a setting the config gives, records what it used; a store changed since mixing is re-recorded in place."""
from __future__ import annotations

import hashlib
import json
import os
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from converters.attach import attach_mano
from hope_data.hand_estimates.hope_npz import write_hope_npz
from hope_data.errors import HopeError
from hope_data.mixture import load_mixture, write_mixture
from hope_data.store import open_store
from hope_model.config import StoreSource, load_config
from hope_model.data import MANO_INPUTS
from hope_model.train import app as train_app
from hope_model.train import load_checkpoint, store_sources, train
from tests.hope_model.test_train import mano, plane_track, tiny_config, write_store  # noqa: F401  (mano: a fixture)

OFFSET = 0.05


def attach_offset_estimates(path, root, name="est"):
    """Attach an estimate set `name` (format "hope"): every track's ground-truth MANO + OFFSET."""
    store = open_store(path)
    for t in store.tracks:
        gt = store.track_frames(t.index, fields=list(MANO_INPUTS) + ["mano_valid"])
        est = {k: gt[k] + OFFSET for k in MANO_INPUTS}
        (root / t.sequence).mkdir(parents=True, exist_ok=True)
        write_hope_npz(root / t.sequence / f"camera_{t.camera}.npz", est["mano_global_orient"], est["mano_hand_pose"],
                       est["mano_betas"], est["mano_transl"], gt["mano_valid"], t.side)
    attach_mano(path, root, "hope", name)


@pytest.fixture(scope="module")
def stores(mano, tmp_path_factory):
    """A kPa store with estimates 'est' attached, and a relative store of another source."""
    root = tmp_path_factory.mktemp("mixstores")
    rng = np.random.default_rng(5)
    kpa = write_store(root / "kpa", [plane_track(mano, "k0", "right", 23, rng)[0],
                                     plane_track(mano, "k1", "left", 12, rng)[0]])
    attach_offset_estimates(kpa, root / "est_files")
    rel = write_store(root / "rel", [plane_track(mano, "r0", "right", 20, rng, unit="relative")[0]], unit="relative")
    return kpa, rel


def mix_cli(*args):
    from converters.cli import app

    return CliRunner().invoke(app, ["mix", *map(str, args)])


def test_mix_records_every_setting_and_training_uses_it_exactly(stores, tmp_path):
    kpa, rel = stores
    mixture = tmp_path / "mix" / "m.json"
    result = mix_cli(mixture, "--store", kpa, "--weight", 3, "--store", rel, "--weight", 1,
                     "--hand-input", "est", "--hand-input", "gt", "--unit-scale", "learned")
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    where = {p: os.path.relpath(p, mixture.parent) for p in (kpa, rel)}  # paths relative to the mixture file
    assert lines[0] == f"0.750  {where[kpa]}  (plane_kPa, split train, zarr, hand input est, pressure kPa)"
    assert lines[1] == f"0.250  {where[rel]}  (plane_relative, split train, zarr, hand input gt, pressure relative -> kPa learned)"
    entries = {e["source"]: e for e in json.loads(mixture.read_text())["stores"]}
    assert json.loads(mixture.read_text())["version"] == 2 and json.loads(mixture.read_text())["pressure_unit"] == "kPa"
    assert [(e["hand_input"], e["unit_scale"], e["split"], e["format"]) for e in entries.values()] == \
        [("est", None, "train", "zarr"), ("gt", "learned", "train", "zarr")]

    # the same run written out by hand in data.stores: the mixture run must be the same run, step for step
    explicit = tiny_config(kpa, tmp_path / "explicit", max_steps=3, epochs=1)
    explicit.data.stores = [StoreSource(path=str(kpa), weight=0.75, hand_input="est"),
                            StoreSource(path=str(rel), weight=0.25, unit_scale="learned")]
    by_hand = train(explicit)
    mixed_cfg = tiny_config(kpa, tmp_path / "mixed", max_steps=3, epochs=1)
    mixed_cfg.data.stores, mixed_cfg.data.mixture = [], str(mixture)
    mixed = train(mixed_cfg)
    assert [r["loss"] for r in mixed["history"]] == [r["loss"] for r in by_hand["history"]]
    ckpt = load_checkpoint(mixed["checkpoint"])
    assert [(s["name"], s["hand_input"], s["mano_origin"]) for s in ckpt["sources"]] == \
        [("plane_kPa", "est", "hope"), ("plane_relative", "gt", "ground_truth")]
    assert ckpt["unit_reconciliation"]["plane_relative"]["how"] == "learned"
    assert ckpt["unit_reconciliation"]["plane_relative"]["initial"] == \
        load_checkpoint(by_hand["checkpoint"])["unit_reconciliation"]["plane_relative"]["initial"]

    # the run folder's config.yaml says what each store used, and runs again as it is
    recorded = load_config(tmp_path / "mixed" / "config.yaml")
    assert recorded.data.mixture == str(mixture)
    assert [(s.path, s.weight, s.hand_input, s.unit_scale) for s in recorded.data.stores] == \
        [(str(kpa.resolve()), 0.75, "est", None), (str(rel.resolve()), 0.25, "gt", "learned")]
    assert [(e.hand_input, e.unit_scale) for e in store_sources(recorded)] == [("est", None), ("gt", "learned")]


def test_a_mixture_that_would_change_a_config_setting_is_refused_in_one_line(stores, tmp_path):
    kpa, rel = stores
    mixture = tmp_path / "m.json"
    write_mixture(mixture, [str(kpa), str(rel)], [1, 1], unit_scales=["learned"])  # kpa: hand input gt
    config = tmp_path / "paper_like.yaml"
    config.write_text(json.dumps({  # JSON is YAML: paper.yaml's shape, hand input on every store
        "model": {"dim": 16, "layers": 1, "heads": 2, "use_rgb": False, "max_frames": 10},
        "data": {"stores": [{"path": str(kpa), "hand_input": "est"},
                            {"path": str(rel), "unit_scale": "learned"}], "mano_dir": str(tiny_config(kpa, "x").data.mano_dir)},
        "train": {"batch_size": 2, "max_steps": 1, "out": str(tmp_path / "run"), "progress": False}}))
    result = CliRunner().invoke(train_app, [str(config), f"data.mixture={mixture}"])
    assert result.exit_code == 1
    assert result.output == (f"error: data.stores[0]: {kpa} has hand_input 'est' but data.mixture ({mixture}) records "
                             "'gt'; re-run hope-convert mix with --hand-input est for it or pass \"data.stores=[]\" to "
                             "train on the mixture as it is written\n")
    assert not (tmp_path / "run").exists()

    cfg = load_config(config, [f"data.mixture={mixture}", "data.stores=[{path: " + str(kpa) + "}, {path: " + str(rel)
                               + ", unit_scale: 40.0}]"])
    with pytest.raises(HopeError, match=r"data.stores\[1\]: .*rel has unit_scale 40.0 but .* records 'learned'"):
        store_sources(cfg)
    cfg.data.stores = cfg.data.stores[:1]  # the mixture would add a store the config does not list
    with pytest.raises(HopeError, match=r"mixes .*rel, which data.stores does not list"):
        store_sources(cfg)
    cfg.data.stores = [StoreSource(path=str(kpa)), StoreSource(path=str(rel), unit_scale="learned")]
    assert [(e.path, e.weight) for e in store_sources(cfg)] == [(str(kpa.resolve()), 0.5), (str(rel.resolve()), 0.5)]


def test_mix_refuses_what_training_could_not_use_and_says_how(stores, tmp_path):
    kpa, rel = stores
    m = str(tmp_path / "m.json")
    with pytest.raises(HopeError, match=r"kPa and relative pressure cannot be mixed silently: give each relative store "
                                        r"a unit scale \(hope-convert mix ... --unit-scale learned"):
        write_mixture(m, [str(kpa), str(rel)])
    with pytest.raises(HopeError, match=r"kpa: field 'unit_scale' is 'learned', but its pressure is already in kPa"):
        write_mixture(m, [str(kpa), str(rel)], unit_scales=["learned", "learned"])
    with pytest.raises(HopeError, match=r"names estimate set 'hawor', which the store lacks \(attached: est; or gt\)"):
        write_mixture(m, [str(kpa)], hand_inputs=["hawor"])
    with pytest.raises(HopeError, match=r"field 'split' is 'val', but the store has no track in it \(splits: train"):
        write_mixture(m, [str(kpa)], splits=["val"])
    with pytest.raises(HopeError, match=r"format' is 'wds' but the store has no shards .*hope-convert pack"):
        write_mixture(m, [str(kpa)], formats=["wds"])
    with pytest.raises(HopeError, match="learned' for every pressure-labelled store; a learned scale needs a kPa store"):
        write_mixture(m, [str(rel)], unit_scales=["learned"])
    assert not (tmp_path / "m.json").exists()
    # a recorded conversion is a number, and a relative store alone trains in its own unit without one
    fixed = write_mixture(m, [str(kpa), str(rel)], unit_scales=["none", "40"])
    assert [s["unit_scale"] for s in fixed["stores"]] == [None, 40.0] and fixed["pressure_unit"] == "kPa"
    assert write_mixture(m, [str(rel)])["pressure_unit"] == "relative"
    result = mix_cli(m, "--store", kpa, "--store", rel, "--unit-scale", "-2")
    assert result.exit_code == 1 and "field 'unit_scale' is '-2'; expected none, learned or a positive number" in result.output


def test_a_changed_store_is_named_and_refresh_re_records_it_in_place(stores, tmp_path):
    kpa = shutil.copytree(stores[0], tmp_path / "kpa")
    mixture = tmp_path / "m.json"
    assert mix_cli(mixture, "--store", kpa, "--hand-input", "est", "--split", "all").exit_code == 0
    before = json.loads(mixture.read_text())["stores"][0]
    attach_offset_estimates(kpa, tmp_path / "more", name="est2")  # what attach-mano / hope-features extract do
    now = hashlib.sha256((kpa / "manifest.json").read_bytes()).hexdigest()
    assert now != before["manifest_sha256"]
    with pytest.raises(HopeError) as err:
        load_mixture(mixture)
    assert str(err.value) == (f"{mixture}: store {kpa.resolve()}: field 'manifest_sha256' no longer matches its "
                              f"manifest.json (recorded {before['manifest_sha256'][:12]}, now {now[:12]}: the store "
                              "changed since mixing, e.g. by hope-features extract or attach-mano); re-record it with "
                              f"`hope-convert mix {mixture} --refresh` (keeps weights and settings) or re-run your mix command")
    check = mix_cli(mixture, "--check")
    assert check.exit_code == 1 and f"changed  {kpa.resolve()}" in check.output
    assert mix_cli(mixture, "--refresh", "--store", kpa).exit_code == 1  # refresh keeps what the file records

    refreshed = mix_cli(mixture, "--refresh")
    assert refreshed.exit_code == 0, refreshed.output
    assert refreshed.output.splitlines()[0].startswith(f"re-recorded  {kpa.name}  (manifest "
                                                       f"{before['manifest_sha256'][:12]} -> {now[:12]}")
    after = load_mixture(mixture)["stores"][0]  # checks again, and passes
    assert after["manifest_sha256"] == now
    assert (after["weight"], after["hand_input"], after["split"], after["unit_scale"]) == (1.0, "est", None, None)
    assert mix_cli(mixture, "--check").output == f"{mixture}: all 1 store(s) unchanged since mixing\n"
    again = mix_cli(mixture, "--store", kpa)  # re-running a mix command replaces the file
    assert again.exit_code == 0 and again.output.endswith(f"replaced {mixture}\n")
    assert load_mixture(mixture)["stores"][0]["hand_input"] == "gt"


def test_a_version_1_mixture_still_reads_with_what_it_meant(stores, tmp_path):
    kpa, _ = stores
    mixture = tmp_path / "old.json"
    written = write_mixture(mixture, [str(kpa)])
    old = {**written, "version": 1, "stores": [{k: v for k, v in written["stores"][0].items()
                                                if k not in ("split", "format", "hand_input", "unit_scale")}]}
    mixture.write_text(json.dumps(old))
    entry = load_mixture(mixture)["stores"][0]
    assert (entry["split"], entry["format"], entry["hand_input"], entry["unit_scale"]) == ("train", "zarr", "gt", None)
    mixture.write_text(json.dumps({**old, "version": 2}))  # a version-2 entry must say every setting
    with pytest.raises(HopeError, match="lacks field 'split'"):
        load_mixture(mixture)

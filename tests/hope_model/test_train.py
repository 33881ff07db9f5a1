"""Data from stores, training, checkpoints and resume, DDP on CPU, hope-eval end to end.

Data: a stand-in hand hovering over the plane y = 0; pressure = K x (10 mm - height)+ in kPa and
contact by the store's 1 kPa force rule, so contact is (almost) "vertex below 10 mm".
"""
from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from hope_data.errors import HopeError
from hope_data.mano import get_layer
from hope_data.store import StoreWriter, Track
from hope_model.config import ModelConfig, StoreSource, config_from_dict
from hope_model.data import HandPoser, StoreClips, check_units, cover_windows, prepare_batch
from hope_model.evaluate import evaluate_checkpoint, perturb, write_report
from hope_model.train import app as train_app
from hope_model.train import compute_loss, load_checkpoint, model_from_checkpoint, sync_unit_scale_grads, train

K_KPA_PER_M = 2000.0
MANO: list = []  # the module's MANO directory, for configs built outside fixtures


@pytest.fixture(scope="module")
def mano(request, tmp_path_factory):
    try:
        d = request.getfixturevalue("mano_dir")  # tests/conftest.py's stand-in, when present
        MANO[:] = [d]
        return d
    except pytest.FixtureLookupError:
        from hope_data.standin import write_standin_mano

        d = tmp_path_factory.mktemp("mano")
        write_standin_mano(d)
        MANO[:] = [d]
        return d


def plane_track(mano_dir, track_id, side, n, rng, *, unit="kPa", pressure_labelled=True, split="train"):
    layer = get_layer(mano_dir, side)
    t = np.arange(n)
    pose = (rng.normal(0, 0.1, (1, 45)) + 0.05 * np.sin(t[:, None] / 3.0 + rng.uniform(0, 6, 45))).astype(np.float32)
    betas = np.repeat(rng.normal(0, 0.5, (1, 10)), n, 0).astype(np.float32)
    orient = (np.array([0.0, rng.uniform(-3, 3), 0.0]) + rng.normal(0, 0.05, (n, 3))).astype(np.float32)
    transl = np.stack([rng.uniform(-0.05, 0.05) + 0 * t, 0.012 + 0.01 * np.sin(t / 4.0), 0.5 + 0 * t], 1).astype(np.float32)
    with torch.no_grad():
        verts = layer(torch.from_numpy(orient), torch.from_numpy(pose), torch.from_numpy(betas), torch.from_numpy(transl)).vertices.numpy()
    height = verts[..., 1]
    f = Track.empty_labels(n)
    pressure = (K_KPA_PER_M * np.clip(0.01 - height, 0, None)).astype(np.float32)
    if unit == "relative":
        pressure = np.clip(pressure / 40.0, 0, 1).astype(np.float32)
    threshold = 1.0 if unit == "kPa" else 0.025
    if pressure_labelled:
        f["pressure"], f["pressure_valid"][:] = pressure, True
        f["contact"] = pressure > threshold
        f["contact_valid"][:] = True
    f.update(mano_hand_pose=pose, mano_global_orient=orient, mano_transl=transl, mano_betas=betas)
    f["mano_valid"][:] = True
    f["camera_K"][:] = np.eye(3, dtype=np.float32)
    f["source_frame"] = t.astype(np.int64)
    f["timestamp_ns"] = np.round(t * 1e9 / 30).astype(np.int64)
    return Track(track_id, split, side, "cam0", track_id, f, [b""] * n), verts


def write_store(path, tracks, unit="kPa", source=None, mano_origin="ground_truth"):
    threshold = 1.0 if unit == "kPa" else 0.025
    attrs = {"source": source or f"plane_{unit}", "source_release": "test", "pressure_unit": unit,
             "contact_rule": {"kind": "force", "threshold": threshold, "unit": unit}, "mano_origin": mano_origin,
             "image_mode": "none", "licence": {"name": "test", "redistribution": "allowed"},
             "converter": {"name": "test", "version": "0"}}
    writer = StoreWriter(path, attrs)
    for track in tracks:
        writer.add_track(track)
    writer.mark_unit_done("all", len(tracks))
    writer.publish()
    return path


@pytest.fixture(scope="module")
def plane_store(mano, tmp_path_factory):
    rng = np.random.default_rng(0)
    right, right_world = plane_track(mano, "r0", "right", 23, rng)
    left, left_world = plane_track(mano, "l0", "left", 12, rng)
    path = write_store(tmp_path_factory.mktemp("stores") / "plane", [right, left])
    return path, {"r0": (right, right_world), "l0": (left, left_world)}


def tiny_config(store, out, **train):
    return config_from_dict({
        "model": {"dim": 16, "layers": 1, "heads": 2, "use_rgb": False, "max_frames": 10},
        "data": {"stores": [{"path": str(store), "weight": 1.0, "split": "train"}], "clip_len": 10, "stride": 5,
                 "mano_dir": str(MANO[0])},
        "train": {"batch_size": 2, "epochs": 3, "lr": 3e-3, "out": str(out), "log_every": 1, "progress": False, **train},
    })


def test_store_windows_and_hand_local_vertices(plane_store, mano):
    path, tracks = plane_store
    ds = StoreClips(path, clip_len=10, stride=5, use_rgb=False)
    assert [(w[0], w[1]) for w in ds.windows] == [(0, 0), (0, 5), (0, 10), (1, 0)]  # 23 and 12 frames
    cover = cover_windows(ds.tracks, 10)
    assert sum(length - first for _, _, length, first in cover) == 23 + 12  # every frame exactly once
    poser = HandPoser(mano)
    for i, name in ((2, "r0"), (3, "l0")):
        track, world = tracks[name]
        sample = ds[i]
        start = ds.windows[i][1]
        np.testing.assert_array_equal(sample["pressure"], track.frames["pressure"][start : start + 10])
        assert bool(sample["is_left"]) == (name == "l0")
        batch = {k: torch.as_tensor(v)[None] for k, v in sample.items()}
        local = prepare_batch(batch, poser=poser)["verts_local"][0].double().numpy()
        # Undo the global transform by hand: MANO rotates about the root joint j0 of the local mesh.
        layer = get_layer(mano, track.side)
        with torch.no_grad():
            j0 = layer(torch.zeros(10, 3), batch["hand_pose"][0], batch["betas"][0], torch.zeros(10, 3)).joints[:, 0].double().numpy()
        rot = Rotation.from_rotvec(sample["global_orient"].astype(np.float64)).as_matrix()
        expected = np.einsum("tij,tvj->tvi", rot, local - j0[:, None]) + j0[:, None] + sample["transl"][:, None]
        np.testing.assert_allclose(expected, world[start : start + 10], atol=2e-5)


def test_pressure_units_are_never_mixed_silently(plane_store, mano, tmp_path):
    path, _ = plane_store
    rng = np.random.default_rng(1)
    rel = write_store(tmp_path / "rel", [plane_track(mano, "x", "right", 12, rng, unit="relative")[0]], unit="relative")
    contact_only = write_store(
        tmp_path / "contact_only", [plane_track(mano, "y", "right", 12, rng, unit="relative", pressure_labelled=False)[0]],
        unit="relative")
    infos = [StoreClips(p, use_rgb=False).info for p in (path, rel, contact_only)]
    with pytest.raises(HopeError, match="pressure_unit.*differs"):
        check_units(infos[:2], allow_mixed=False)
    assert check_units([infos[0], infos[2]], allow_mixed=False) == "kPa"  # contact-only: unit irrelevant
    assert check_units(infos[:2], allow_mixed=True) is None


def test_train_checkpoint_and_resume_give_the_same_next_losses(plane_store, tmp_path):
    path, _ = plane_store
    full = train(tiny_config(path, tmp_path / "full", max_steps=5))
    part = train(tiny_config(path, tmp_path / "part", max_steps=3))
    resumed = train(tiny_config(path, tmp_path / "part", max_steps=5), resume=part["checkpoint"])
    losses = {r["step"]: r["loss"] for r in full["history"]}
    assert [r["step"] for r in resumed["history"]] == [4, 5]
    for r in resumed["history"]:
        assert r["loss"] == pytest.approx(losses[r["step"]], rel=1e-6, abs=1e-7)

    ckpt = load_checkpoint(full["checkpoint"])  # torch.load(weights_only=True) inside
    assert ckpt["step"] == 5 and ckpt["schema_version"].startswith("2.")
    import hashlib

    assert ckpt["sources"][0]["manifest_sha256"] == hashlib.sha256((path / "manifest.json").read_bytes()).hexdigest()
    assert ckpt["config"]["model"]["dim"] == 16 and ckpt["pressure_unit"] == "kPa"
    model, cfg = model_from_checkpoint(ckpt)
    again = torch.load(full["checkpoint"], weights_only=True)["model"]
    for key, value in model.state_dict().items():
        torch.testing.assert_close(value, again[key], rtol=0, atol=0)
    rows = (tmp_path / "full" / "metrics.csv").read_text().splitlines()
    assert rows[0].startswith("step,epoch,loss") and len(rows) == 6


def test_prior_and_evaluation_report(plane_store, tmp_path):
    path, tracks = plane_store
    result = train(tiny_config(path, tmp_path / "run", max_steps=2, epochs=1))  # one epoch = the 4 windows once
    ckpt = load_checkpoint(result["checkpoint"])
    ds = StoreClips(path, use_rgb=False)
    contact = sum(ds[i]["contact"].astype(np.float64).sum(0) for i in range(len(ds)))
    np.testing.assert_allclose(ckpt["vertex_prior"]["contact"].numpy(), contact)
    assert float(ckpt["vertex_prior"]["contact_n"][0]) == 40.0

    results = evaluate_checkpoint(result["checkpoint"], [path], split="train", robustness=True)
    json_path, md_path = write_report(results, tmp_path / "eval")
    entry = json.loads(json_path.read_text())["stores"][0]
    zero = entry["results"]["baseline_zero"]
    all_p = np.concatenate([tracks[n][0].frames["pressure"] for n in ("r0", "l0")])
    assert zero["mae_all"] == pytest.approx(all_p.mean(), rel=1e-5)  # every frame scored once
    assert zero["rmse_all"] == pytest.approx(math.sqrt((all_p.astype(np.float64) ** 2).mean()), rel=1e-5)
    assert zero["vertex_recall"] == 0.0 and zero["contact_samples"] == 35
    assert set(entry["robustness"]) == {"translation_mm", "orientation_deg", "joint_pose_deg", "shape_std"}
    assert list(entry["robustness"]["translation_mm"]) == ["10", "20", "50", "100"]
    assert "| baseline_prior |" in md_path.read_text()


def test_robustness_noise_has_the_stated_magnitude():
    rng = np.random.default_rng(0)
    g = torch.Generator().manual_seed(0)
    batch = {"transl": torch.randn(3, 4, 3, generator=g), "global_orient": torch.randn(3, 4, 3, generator=g),
             "hand_pose": torch.randn(3, 4, 45, generator=g) * 0.3, "betas": torch.zeros(3, 4, 10)}
    moved = perturb(batch, "translation_mm", 20, rng)["transl"] - batch["transl"]
    np.testing.assert_allclose(moved.norm(dim=-1).numpy(), 0.02, rtol=1e-4)

    def angles(a, b):
        ra, rb = Rotation.from_rotvec(a.reshape(-1, 3).double().numpy()), Rotation.from_rotvec(b.reshape(-1, 3).double().numpy())
        return np.rad2deg((rb * ra.inv()).magnitude())

    np.testing.assert_allclose(angles(batch["global_orient"], perturb(batch, "orientation_deg", 10, rng)["global_orient"]), 10, atol=1e-3)
    np.testing.assert_allclose(angles(batch["hand_pose"], perturb(batch, "joint_pose_deg", 5, rng)["hand_pose"]), 5, atol=1e-3)
    shape = perturb(batch, "shape_std", 2.0, np.random.default_rng(1))["betas"]
    assert torch.equal(shape[:, 0], shape[:, 3])  # one shape error per clip
    big = perturb({"betas": torch.zeros(400, 2, 10)}, "shape_std", 2.0, np.random.default_rng(2))["betas"]
    assert float(big.std()) == pytest.approx(2.0, rel=0.05)


def _ddp_worker(rank, world, init_file, batch, out):
    import torch.distributed as dist
    from torch.nn.parallel import DistributedDataParallel

    from hope_model.model import VertexFormer

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    cfg = _ddp_config()
    torch.manual_seed(0)
    model = DistributedDataParallel(VertexFormer(cfg.model))
    scales = _ddp_scales()
    half = {k: v[rank::world] for k, v in batch.items()}
    compute_loss(model, half, cfg, world, scales)["loss"].backward()
    sync_unit_scale_grads(scales, world)
    if rank == 0:
        torch.save({**{n: p.grad for n, p in model.module.named_parameters()}, "unit_scale": scales.log_scale.grad}, out)
    # tear down together, with no DDP reducer left holding gloo work: a rank that destroys the group
    # while its peer still talks to it can abort (SIGABRT) at exit
    dist.barrier()
    del model
    dist.destroy_process_group()
    # gloo's threads can still abort in the C++ teardown at interpreter exit ("terminate called without an active
    # exception", SIGABRT, about one full suite in five here): the work is done and saved, so leave without it
    os._exit(0)


def _ddp_config():
    return config_from_dict({"model": {"dim": 8, "layers": 1, "heads": 2, "use_rgb": True, "patch_dim": 6, "max_frames": 4}})


def _ddp_scales():
    from hope_model.losses import UnitScales

    return UnitScales(["native", "learned"], [1.0, 3.0], groups=[0, 1])  # source 1: a learned kPa scale


def test_two_process_ddp_gradients_equal_single_process(tmp_path):
    from hope_model.model import VertexFormer

    g = torch.Generator().manual_seed(1)
    batch = {
        "verts_local": torch.randn(4, 2, 778, 3, generator=g) * 0.05, "global_orient": torch.randn(4, 2, 3, generator=g),
        "transl": torch.randn(4, 2, 3, generator=g), "patch_tokens": torch.randn(4, 2, 5, 6, generator=g),
        "contact": torch.rand(4, 2, 778, generator=g) > 0.5, "pressure": torch.rand(4, 2, 778, generator=g),
        "contact_valid": torch.rand(4, 2, 778, generator=g) > 0.3,
        "pressure_valid": torch.zeros(4, 2, 778, dtype=torch.bool),
    }
    batch["pressure_valid"][0] = True  # rank 0's half holds most pressure labels: counts differ per rank
    batch["pressure_valid"][1, 1, :50] = True  # rank 1: one frame with 50 labelled vertices, one without
    batch["contact_valid"][1, 0] = False  # and a frame without any contact label
    batch["source"] = torch.tensor([0, 1, 1, 0])
    cfg = _ddp_config()  # the paper's per-frame normalisation (the default)
    assert cfg.train.loss_normalisation == "frame"
    torch.manual_seed(0)
    model = VertexFormer(cfg.model)
    scales = _ddp_scales()
    compute_loss(model, batch, cfg, world=1, unit_scales=scales)["loss"].backward()
    out = tmp_path / "grads.pt"
    mp.spawn(_ddp_worker, args=(2, str(tmp_path / "init"), batch, str(out)), nprocs=2, join=True)
    grads = torch.load(out, weights_only=True)
    for name, p in model.named_parameters():
        torch.testing.assert_close(grads[name], p.grad, rtol=1e-4, atol=1e-6)
    assert float(scales.log_scale.grad[1]) != 0.0
    torch.testing.assert_close(grads["unit_scale"], scales.log_scale.grad, rtol=1e-4, atol=1e-7)


def test_cli_trains_and_reports_bad_input(plane_store, tmp_path):
    path, _ = plane_store
    cfg_path = tmp_path / "cfg.yaml"
    cfg_path.write_text(
        f"model: {{dim: 8, layers: 1, heads: 2, use_rgb: false}}\n"
        f"data: {{stores: [{{path: '{path}', weight: 1.0}}], mano_dir: '{MANO[0]}'}}\n"
        "train: {batch_size: 2, progress: false}\n"
    )
    runner = CliRunner()
    result = runner.invoke(train_app, [str(cfg_path), "train.max_steps=1", "--out", str(tmp_path / "o")])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "o" / "checkpoint_last.pt").is_file()
    bad = runner.invoke(train_app, [str(cfg_path), "model.nonsense=1"])
    assert bad.exit_code == 1 and "unknown key 'nonsense'" in bad.output
    missing = runner.invoke(train_app, [str(cfg_path), "--resume", str(tmp_path / "nope.pt")])
    assert missing.exit_code == 1 and "nope.pt: checkpoint not found" in missing.output


def test_shards_stream_the_same_clips_and_train(plane_store, tmp_path):
    import shutil

    from hope_data.shards import pack_store
    from hope_model.data import StreamClips

    path, _ = plane_store
    copy = tmp_path / "plane"
    shutil.copytree(path, copy)
    pack_store(copy, clip_len=10, stride=5, progress=False)
    streamed = list(StreamClips(copy, split="train", shuffle_buffer=0, use_rgb=False))
    direct = StoreClips(copy, use_rgb=False)
    assert len(streamed) == len(direct) == 4
    by_first_pose = {s["hand_pose"][0].tobytes(): s for s in streamed}  # order-free match
    assert len(by_first_pose) == 4
    for i in range(len(direct)):
        d = direct[i]
        s = by_first_pose[d["hand_pose"][0].tobytes()]
        assert bool(s["is_left"]) == bool(d["is_left"])
        for key in ("pressure", "contact_valid", "hand_pose", "betas", "time_s"):
            np.testing.assert_array_equal(s[key], d[key])
        np.testing.assert_allclose(d["time_s"], np.arange(10) / 30, atol=1e-6)  # model.motion_input's clock
    assert StreamClips(copy, split="train", use_rgb=False).info.pressure_unit == "kPa"
    cfg = tiny_config(copy, tmp_path / "run", max_steps=2)
    cfg.data.stores[0].format = "wds"
    result = train(cfg)
    assert result["step"] == 2 and math.isfinite(result["history"][-1]["loss"])


# ------------------------------------------------------------------------------------------------
# units, stand-in hands, validation, the run folder, the force head


@pytest.mark.attack("a relative-unit store in a kPa training config, without a unit_scale",
                    "HopeError naming the store and 'pressure_unit'; no run folder, nothing trained")
def test_relative_store_in_a_kpa_config_is_refused_before_anything_is_written(plane_store, mano, tmp_path):
    path, _ = plane_store
    rel = write_store(tmp_path / "rel", [plane_track(mano, "x", "right", 12, np.random.default_rng(1), unit="relative")[0]],
                      unit="relative")
    cfg = tiny_config(path, tmp_path / "run", max_steps=1)
    cfg.data.stores.append(StoreSource(path=str(rel), split="train"))
    with pytest.raises(HopeError, match=rf"{rel}: field 'pressure_unit' is 'relative' but the model trains in kPa"):
        train(cfg)
    assert not (tmp_path / "run").exists()
    cfg.data.stores[1].unit_scale = "nonsense"
    with pytest.raises(HopeError, match="unit_scale is 'nonsense'"):
        train(cfg)
    cfg.data.stores[1].unit_scale, cfg.data.stores[0].unit_scale = "learned", 2.0
    with pytest.raises(HopeError, match="already 'kPa'; drop its unit_scale"):
        train(cfg)
    cfg.data.stores = cfg.data.stores[1:]  # a learned scale with nothing in kPa to anchor it
    with pytest.raises(HopeError, match="needs at least one kPa store"):
        train(cfg)
    assert not (tmp_path / "run").exists()


def test_clip_longer_than_every_track_names_the_lengths(plane_store, tmp_path):
    path, _ = plane_store  # tracks of 23 and 12 frames
    cfg = tiny_config(path, tmp_path / "run", max_steps=1)
    cfg.data.clip_len = 30
    with pytest.raises(HopeError) as e:
        train(cfg)
    assert str(e.value) == (f"data.clip_len is 30, but no training track is that long (longest per store: {path} 23 "
                            "frames): set data.clip_len=23 or lower (and data.stride), or convert longer sequences")


def _contact_medians(store_path, windows, clip_len=10):
    """Median label over contact vertices of the given (track, start) windows, straight from the store."""
    from hope_data.store import open_store

    store = open_store(store_path)
    values = []
    for track, start in windows:
        clip = store.clip(track, start, clip_len, fields=["pressure", "contact", "contact_valid", "pressure_valid"])
        at = clip["contact"] & clip["contact_valid"] & clip["pressure_valid"]
        values.append(clip["pressure"][at])
    return float(np.median(np.concatenate(values)))


def test_learned_unit_scale_is_recorded_and_reported(plane_store, mano, tmp_path):
    path, _ = plane_store
    rng = np.random.default_rng(2)
    rel = write_store(tmp_path / "rel", [plane_track(mano, "x", "right", 15, rng, unit="relative")[0]], unit="relative")
    cfg = tiny_config(path, tmp_path / "run", max_steps=2)
    cfg.data.stores.append(StoreSource(path=str(rel), split="train", unit_scale="learned"))
    result = train(cfg)
    kpa_median = _contact_medians(path, [(0, 0), (0, 5), (0, 10), (1, 0)])
    rel_median = _contact_medians(rel, [(0, 0), (0, 5)])
    ckpt = load_checkpoint(result["checkpoint"])
    assert ckpt["pressure_unit"] == "kPa" and ckpt["config"]["model"]["force_scale"] == pytest.approx(kpa_median, rel=1e-6)
    how = ckpt["unit_reconciliation"]["plane_relative"]
    assert how["how"] == "learned" and how["store_unit"] == "relative" and how["model_unit"] == "kPa"
    assert how["initial"] == pytest.approx(kpa_median / rel_median, rel=1e-5)
    assert ckpt["unit_scales"]["plane_relative"] == pytest.approx(how["scale"]) and ckpt["unit_scales"]["plane_kPa"] == 1.0
    assert ckpt["unit_scales"]["plane_relative"] != pytest.approx(how["initial"], rel=1e-9)  # it moved (2 steps)
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["unit_scales"] == pytest.approx(ckpt["unit_scales"]) and summary["mano_standin"] is True
    assert ckpt["mano_standin"] is True  # trained with the stand-in hand (data.mano_dir)

    # hope-eval scores the relative store in its own unit: the model's kPa divided by the learned scale
    results = evaluate_checkpoint(result["checkpoint"], [rel], split="train", mano_dir=mano)
    entry = results["stores"][0]
    assert entry["pressure_unit"] == "relative" and "scale" in entry["notes"][0]
    model, cfg2 = model_from_checkpoint(ckpt)
    ds, poser, err, n = StoreClips(rel, clip_len=cfg2.data.clip_len, use_rgb=False, cover_all=True), HandPoser(mano), 0.0, 0
    for i in range(len(ds)):
        b = prepare_batch({k: torch.as_tensor(v)[None] for k, v in ds[i].items()}, poser=poser)
        with torch.no_grad():
            pred = model(b)["pressure"][0].numpy() / ckpt["unit_scales"]["plane_relative"]
        keep = b["pressure_valid"][0].numpy() & b["frame_mask"][0].numpy()[:, None]
        err, n = err + np.abs(pred - b["pressure"][0].numpy())[keep].sum(), n + keep.sum()
    assert entry["results"]["vertexformer"]["mae_all"] == pytest.approx(err / n, rel=1e-4)


@pytest.mark.attack("training stores made with the stand-in hand mixed with stores made with MANO",
                    "HopeError naming both groups and 'mano_standin'; nothing trained")
def test_standin_and_mano_stores_do_not_mix(tmp_path):
    from hope_model.data import InMemoryClips, SourceInfo

    standin, real = SourceInfo(name="a", path="stores/a"), SourceInfo(name="b", path="stores/b")
    standin.mano_standin, real.mano_standin = True, False
    cfg = config_from_dict({"model": {"dim": 8, "layers": 1, "heads": 2, "use_rgb": False},
                            "train": {"out": str(tmp_path / "run"), "progress": False}})
    with pytest.raises(HopeError, match="field 'mano_standin' is true for stores/a and false for stores/b"):
        train(cfg, datasets=[InMemoryClips([], standin), InMemoryClips([], real)])
    assert not (tmp_path / "run").exists()


def test_mixture_replaces_the_stores_and_max_steps_beats_epochs(plane_store, tmp_path):
    from hope_data.mixture import write_mixture
    from hope_model.train import store_sources

    path, _ = plane_store
    mixture = tmp_path / "mix.json"
    write_mixture(mixture, [str(path)], [1.0])
    cfg = tiny_config("stores/not-there", tmp_path / "run", max_steps=7, epochs=1)  # one epoch = 2 steps
    cfg.data.mixture = str(mixture)
    with pytest.raises(HopeError, match=r"data.stores\[0\]: stores/not-there is not in data.mixture"):
        store_sources(cfg)  # a config store the mixture would drop is named, never dropped silently
    cfg.data.stores = []
    entries = store_sources(cfg)
    assert [Path(e.path).resolve() for e in entries] == [Path(path).resolve()]
    result = train(cfg)
    assert result["step"] == 7 and result["epoch"] == 3


def test_validation_equals_hope_eval_and_the_run_folder_is_complete(plane_store, mano, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from hope_model.config import load_config

    path, _ = plane_store
    rng = np.random.default_rng(3)
    val = write_store(tmp_path / "val", [plane_track(mano, "v0", "right", 14, rng, split="val")[0],
                                         plane_track(mano, "v1", "left", 9, rng, split="val")[0]])
    cfg = tiny_config(path, tmp_path / "run", max_steps=4, val_every=2)
    cfg.data.val_stores = [StoreSource(path=str(val), split="val")]
    result = train(cfg)
    out = tmp_path / "run"
    rows = list(csv.DictReader(open(out / "val_metrics.csv")))
    assert [int(r["step"]) for r in rows] == [2, 4] and {r["store"] for r in rows} == {"val-val"}
    again = evaluate_checkpoint(result["checkpoint"], [val], split="val", robustness=False, baselines=False,
                                batch_size=cfg.train.val_batch_size)["stores"][0]["results"]["vertexformer"]
    for key in ("vertex_f1", "frame_f1", "mae_all", "mae_contact", "rmse_all"):
        assert float(rows[-1][key]) == pytest.approx(again[key], rel=1e-9, abs=1e-12), key
    assert int(rows[-1]["contact_samples"]) == 14 + 9  # every validation frame once
    summary = json.loads((out / "summary.json").read_text())
    best_step = max((r for r in rows), key=lambda r: float(r["vertex_f1"]))["step"]
    assert summary["best"]["step"] == int(best_step) and summary["steps"] == 4 and summary["clips_per_s"] > 0
    assert (out / "checkpoint_best.pt").is_file() and load_checkpoint(out / "checkpoint_best.pt")["step"] == int(best_step)
    assert load_config(out / "config.yaml").to_dict() == load_checkpoint(result["checkpoint"])["config"]
    events = EventAccumulator(str(out))
    events.Reload()
    losses = {int(e.step): e.value for e in events.Scalars("train/loss")}
    assert losses == pytest.approx({r["step"]: r["loss"] for r in result["history"]}, rel=1e-6)
    assert [e.step for e in events.Scalars("val/val-val/vertex_f1")] == [2, 4]
    assert events.Scalars("val/val-val/mae_all")[-1].value == pytest.approx(again["mae_all"], rel=1e-6)


@pytest.mark.attack("a validation store that is the training store and split", "HopeError before training")
def test_validating_on_the_training_split_is_refused(plane_store, tmp_path):
    path, _ = plane_store
    cfg = tiny_config(path, tmp_path / "run", max_steps=1)
    cfg.data.val_stores = [StoreSource(path=str(path), split="train")]
    with pytest.raises(HopeError, match="split 'train' is also a training store"):
        train(cfg)


def test_paper_config_and_one_config_per_ablation_row():
    import yaml

    from hope_model.config import load_config

    root = Path(__file__).resolve().parents[2] / "configs"
    paper = load_config(root / "paper.yaml")
    stores = {Path(s.path).name: s for s in paper.data.stores}
    assert set(stores) == {"opentouch", "pvdb", "dexycb", "arctic"}
    assert stores["opentouch"].unit_scale == "learned" and all(s.unit_scale is None for n, s in stores.items() if n != "opentouch")
    assert all(s.hand_input == "hawor" for s in paper.data.stores + paper.data.val_stores)
    assert paper.train.loss_normalisation == "frame" and (paper.model.dim, paper.model.layers, paper.model.heads) == (64, 2, 4)
    # the paper's stated setting is the paper config's default; our additions are options, off here
    assert (paper.train.force_gradient, paper.train.grad_clip, paper.train.bf16) == ("all", None, False)
    assert paper.model.vertex_pixel_sample is False  # eq. 2 as written
    base = yaml.safe_load((root / "paper.yaml").read_text())
    no_ev = {"use_pose": False, "use_global_transform": False}  # only e_v: the paper's RGB only / Video
    expected = {
        "table3_ot": ({"opentouch"}, {}), "table3_ot_pv": ({"opentouch", "pvdb"}, {}),
        "table3_ot_pv_hoi": (set(stores), {}),
        "table3_pv": ({"pvdb"}, {}), "table3_pv_hoi": ({"pvdb", "dexycb", "arctic"}, {}),  # not paper rows, kept
        "table4_pose_only": (set(stores), {"use_rgb": False, "use_temporal": False}),
        "table4_rgb_only": (set(stores), {**no_ev, "use_temporal": False}),
        "table4_rgb_pose_no_temporal": (set(stores), {"use_temporal": False}),
        "table4_pose_sequence": (set(stores), {"use_rgb": False}),
        "table4_video": (set(stores), no_ev),
        "table4_rgb_pose_temporal": (set(stores), {}),
        "table4_full_pixel_sample": (set(stores), {"vertex_pixel_sample": True}),  # the paper's text beside eq. 2
    }
    # beyond the paper (issue 34): OT+PV+HOI with EgoPressure's store beside PVDB's, everything else the same
    ego = yaml.safe_load((root / "ablations" / "table3_ot_pv_ego_hoi.yaml").read_text())
    load_config(root / "ablations" / "table3_ot_pv_ego_hoi.yaml")
    hoi = yaml.safe_load((root / "ablations" / "table3_ot_pv_hoi.yaml").read_text())
    for key in ("stores", "val_stores"):
        assert [s for s in ego["data"][key] if Path(s["path"]).name != "egopressure"] == hoi["data"][key]
        assert [Path(s["path"]).name for s in ego["data"][key]].count("egopressure") == 1
    assert ego["model"] == hoi["model"] and ego["train"] == {**hoi["train"], "out": "runs/table3_ot_pv_ego_hoi"}
    # beyond the paper (issue 34): OT+PV+HOI with ContactPose's contact-only store added to the HOI part (train only)
    cp = yaml.safe_load((root / "ablations" / "table3_ot_pv_hoi_cp.yaml").read_text())
    load_config(root / "ablations" / "table3_ot_pv_hoi_cp.yaml")
    assert [s for s in cp["data"]["stores"] if Path(s["path"]).name != "contactpose"] == hoi["data"]["stores"]
    assert [s for s in cp["data"]["stores"] if Path(s["path"]).name == "contactpose"] == [
        {"path": "stores/contactpose", "weight": 967, "split": "train", "hand_input": "hawor"}]
    assert cp["data"]["val_stores"] == hoi["data"]["val_stores"]  # ContactPose has no val split
    assert cp["model"] == hoi["model"] and cp["train"] == {**hoi["train"], "out": "runs/table3_ot_pv_hoi_cp"}
    assert sorted(p.stem for p in (root / "ablations").glob("*.yaml")) == sorted(
        [*expected, "table3_ot_pv_ego_hoi", "table3_ot_pv_hoi_cp"])
    for name, (names, flags) in expected.items():
        raw = yaml.safe_load((root / "ablations" / f"{name}.yaml").read_text())
        load_config(root / "ablations" / f"{name}.yaml")  # valid
        assert {Path(s["path"]).name for s in raw["data"]["stores"]} == names
        # a relative-only run (OT) trains in relative units: no learned scale without a kPa store
        want = [{k: v for k, v in s.items() if not (names == {"opentouch"} and k == "unit_scale")}
                for s in base["data"]["stores"] if Path(s["path"]).name in names]
        assert raw["data"]["stores"] == want
        assert raw["data"]["val_stores"] == [s for s in base["data"]["val_stores"] if Path(s["path"]).name in names]
        assert raw["model"] == {**base["model"], **flags} and raw["train"] == {**base["train"], "out": f"runs/{name}"}
        assert {k: v for k, v in raw["data"].items() if k not in ("stores", "val_stores")} == \
            {k: v for k, v in base["data"].items() if k not in ("stores", "val_stores")}
    # the paper's val parts: every source that has one, OpenTouch's included
    assert {Path(s.path).name for s in paper.data.val_stores} == {"opentouch", "pvdb", "dexycb", "arctic"}
    # the Makefile's rows are the paper's (Table 3's OT+PV+HOI and Table 4's Full are runs/paper)
    make = (root.parent / "Makefile").read_text()
    rows = make.split("ABLATION_ROWS ?=")[1].split("\nTRAIN_ARGS")[0].replace("\\", " ").split()
    assert rows == ["table3_ot", "table3_ot_pv", "table4_pose_only", "table4_rgb_only", "table4_rgb_pose_no_temporal",
                    "table4_pose_sequence", "table4_video", "table4_full_pixel_sample"]


def test_force_head_rises_toward_the_labels_instead_of_collapsing(tmp_path):
    """The bench's pressing world (benchmarks/bench_force_head.py): with the defaults the force at
    contact vertices climbs toward (and past) the labels; under the loss's plain gradient it collapses."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "bench_force_head", Path(__file__).resolve().parents[2] / "benchmarks" / "bench_force_head.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    samples = bench.pressing_world(64, 2)
    remedy = bench.run_variant("remedy", samples, 25, tmp_path, batch=4)
    force = [r["force_contact"] for r in remedy]
    assert force[0] > 0.5 * remedy[0]["label_contact"]  # force_scale: it starts at the labels' scale
    assert force[-1] > 1.3 * force[0] and force[-1] > 0.8 * np.mean([r["label_contact"] for r in remedy])
    conditional = bench.run_variant("conditional", samples, 25, tmp_path / "conditional", batch=4)
    label = np.mean([r["label_contact"] for r in conditional])
    # the force fits the labels at contact vertices: it neither collapses nor overshoots by 1/gate
    assert 0.7 * label < conditional[-1]["force_contact"] < 1.3 * label, (conditional[-1], label)
    assert abs(conditional[-1]["force_contact"] - label) < abs(conditional[0]["force_contact"] - label)
    plain = bench.run_variant("plain", samples, 10, tmp_path, batch=4)
    assert plain[0]["force_contact"] < 0.05 * plain[0]["label_contact"]  # softplus near 1 kPa against tens
    assert plain[-1]["force_contact"] < 0.01 * plain[-1]["label_contact"] and plain[-1]["force_contact"] < 0.2 * plain[0]["force_contact"]


@pytest.mark.attack("a relative-unit validation store whose source has no unit_scale in the training stores",
                    "HopeError naming the store and 'pressure_unit' before training (never scored as kPa)")
def test_relative_validation_store_without_a_scale_is_refused(plane_store, mano, tmp_path):
    path, _ = plane_store
    rel = write_store(tmp_path / "rel", [plane_track(mano, "x", "right", 12, np.random.default_rng(4), unit="relative",
                                                     split="val")[0]], unit="relative")
    cfg = tiny_config(path, tmp_path / "run", max_steps=1)
    cfg.data.val_stores = [StoreSource(path=str(rel), split="val")]
    with pytest.raises(HopeError, match=rf"{rel}: field 'pressure_unit' is 'relative', the model trains in 'kPa'"):
        train(cfg)
    assert not (tmp_path / "run").exists()


def test_lr_schedule_warms_up_then_decays_to_a_tenth():
    from types import SimpleNamespace

    from hope_model.train import lr_factor

    tc = SimpleNamespace(warmup_steps=10, lr_schedule="cosine")
    assert [lr_factor(s, 110, tc) for s in (0, 4, 9)] == pytest.approx([0.1, 0.5, 1.0])
    assert lr_factor(10, 110, tc) == pytest.approx(1.0)
    assert lr_factor(60, 110, tc) == pytest.approx(0.55)  # half way: 0.1 + 0.9 * (1 + cos(pi / 2)) / 2
    assert lr_factor(110, 110, tc) == pytest.approx(0.1) and lr_factor(500, 110, tc) == pytest.approx(0.1)
    constant = SimpleNamespace(warmup_steps=0, lr_schedule="constant")
    assert {lr_factor(s, 110, constant) for s in (0, 50, 109)} == {1.0}


def test_unknown_lr_schedule_is_refused_before_training(plane_store, tmp_path):
    path, _ = plane_store
    cfg = tiny_config(path, tmp_path / "run", max_steps=1)
    cfg.train.lr_schedule = "step"
    with pytest.raises(HopeError, match="train.lr_schedule: 'step', expected one of constant, cosine"):
        train(cfg)


def test_source_embedding_predicts_each_sources_labels_on_the_same_input(mano, tmp_path):
    """Two stores hold the same hand frames: "pressed" labels contact (10 kPa) on vertices 0-99 of
    every frame, "quiet" labels none. One input cannot give both answers unless the model is told
    the source (model.source_embedding): then each source gets its own labels, and hope-eval scores
    each store with its own source's vector (F1 1.0 on "pressed")."""
    import copy

    from hope_model.model import source_token_ids

    track, _ = plane_track(mano, "r0", "right", 23, np.random.default_rng(3))
    for name, value in (("contact", True), ("pressure", 10.0)):
        track.frames[name][:] = 0
        track.frames[name][:, :100] = value
    quiet = copy.deepcopy(track)
    quiet.frames["contact"][:], quiet.frames["pressure"][:] = False, 0.0
    pressed_path = write_store(tmp_path / "pressed", [track], source="pressed")
    quiet_path = write_store(tmp_path / "quiet", [quiet], source="quiet")
    clips = StoreClips(str(pressed_path), clip_len=2, split="train", use_rgb=False, cover_all=True)
    batch = torch.utils.data.default_collate([clips[i] for i in range(len(clips))])

    def run(embedding: bool, out: str):
        cfg = tiny_config(pressed_path, tmp_path / out, max_steps=150, lr=1e-2)
        cfg.data.clip_len = cfg.data.stride = 2  # the labels do not depend on time: short clips, quick steps
        cfg.data.stores.append(StoreSource(path=str(quiet_path), weight=1.0, split="train"))
        cfg.model.source_embedding = embedding
        checkpoint = train(cfg)["checkpoint"]
        scores = evaluate_checkpoint(checkpoint, [pressed_path, quiet_path], split="train", mano_dir=mano, baselines=False)
        model, cfg = model_from_checkpoint(load_checkpoint(checkpoint))
        probs = {}
        for name in ("pressed", "quiet"):
            b = prepare_batch(batch, poser=HandPoser(mano), source_tokens=source_token_ids(cfg.model, [name], "test"))
            with torch.no_grad():
                probs[name] = torch.sigmoid(model(b)["contact_logit"])
        return cfg, {e["source"]: e["results"]["vertexformer"]["vertex_f1"] for e in scores["stores"]}, probs

    cfg, f1, probs = run(True, "embedding")
    assert cfg.model.sources == ["pressed", "quiet"]  # the stores' source names, sorted, in the checkpoint
    assert probs["pressed"][..., :100].min() > 0.6 and probs["pressed"][..., 100:].max() < 0.05
    assert probs["quiet"].max() < 0.05
    assert f1["pressed"] == 1.0
    _, blend_f1, blend = run(False, "blend")
    torch.testing.assert_close(blend["pressed"], blend["quiet"])  # no source: one answer for both stores
    assert blend_f1["pressed"] < 0.5


@pytest.mark.attack("a store of a source the model has no source vector for, and hope-predict without --source",
                    "HopeError naming the source and the model's sources (never scored with another source's vector)")
def test_source_embedding_refuses_an_unknown_source(tmp_path):
    from hope_model.model import VertexFormer, source_token_ids

    cfg = ModelConfig(dim=16, layers=1, heads=2, use_rgb=False, source_embedding=True, sources=["arctic", "pvdb"])
    assert source_token_ids(cfg, ["pvdb", "arctic", "pvdb"], "x").tolist() == [1, 0, 1]
    with pytest.raises(HopeError, match=r"stores/dexycb: source 'dexycb' has no source embedding.*arctic, pvdb"):
        source_token_ids(cfg, ["dexycb"], "stores/dexycb")
    assert source_token_ids(ModelConfig(), ["anything"], "x") is None  # the paper's model: no source vector
    with pytest.raises(ValueError, match="model.sources"):
        VertexFormer(ModelConfig(dim=16, heads=2, use_rgb=False, source_embedding=True))


def test_streamed_training_resumes_mid_epoch_with_the_same_next_losses(plane_store, tmp_path):
    """Webdataset shards cannot seek: a resume replays the interrupted epoch's first batches without
    training on them, so steps 4 and 5 after a stop at step 3 (mid-epoch: 2 batches per epoch) have
    the losses of an uninterrupted run."""
    import shutil

    from hope_data.shards import pack_store

    path, _ = plane_store
    copy = tmp_path / "plane"
    shutil.copytree(path, copy)
    pack_store(copy, clip_len=10, stride=5, progress=False)

    def cfg(out, steps):
        c = tiny_config(copy, tmp_path / out, max_steps=steps)
        c.data.stores[0].format = "wds"
        return c

    full = train(cfg("full", 5))
    part = train(cfg("part", 3))
    assert load_checkpoint(part["checkpoint"])["batch_in_epoch"] == 1  # stopped mid-epoch
    resumed = train(cfg("part", 5), resume=part["checkpoint"])
    losses = {r["step"]: r["loss"] for r in full["history"]}
    assert [r["step"] for r in resumed["history"]] == [4, 5]
    for r in resumed["history"]:
        assert r["loss"] == pytest.approx(losses[r["step"]], rel=1e-6, abs=1e-7)
    epochs = [r["epoch"] for r in full["history"]]
    assert epochs == [0, 0, 1, 1, 2]


def test_vertex_motion_is_the_posed_meshes_velocity(mano):
    """model.motion_input's velocities equal finite differences of the full MANO mesh (global
    rotation about the rest wrist, translation), for either side and uneven frame times; a frame
    without a hand and a repeated timestamp give no velocity (flag 0), never a made-up one."""
    from hope_model.model import vertex_motion

    rng = np.random.default_rng(5)
    n = 6
    time_s = np.array([0.0, 1 / 30, 2 / 30, 2 / 30, 0.2, 0.25])  # frames 2-3 share a timestamp
    valid = np.array([True, True, True, True, False, True])
    for side in ("right", "left"):
        pose = rng.normal(0, 0.3, (n, 45)).astype(np.float32)
        betas = np.repeat(rng.normal(0, 0.5, (1, 10)), n, 0).astype(np.float32)
        orient = rng.normal(0, 1.0, (n, 3)).astype(np.float32)
        transl = rng.normal(0, 0.1, (n, 3)).astype(np.float32)
        with torch.no_grad():
            world = get_layer(mano, side)(*(torch.from_numpy(a) for a in (orient, pose, betas, transl))).vertices.double()
        poser = HandPoser(mano)
        as_t = lambda a: torch.as_tensor(a)[None]  # noqa: E731
        is_left = torch.tensor([side == "left"])
        local = poser(as_t(pose), as_t(betas), is_left)
        motion = vertex_motion(local, poser.rest_wrist(as_t(betas), is_left), as_t(orient), as_t(transl),
                               as_t(time_s).float(), as_t(valid))[0].double()
        expected = (world[1:] - world[:-1]) / torch.as_tensor(np.diff(time_s)).clamp_min(1e-9)[:, None, None]
        has = torch.tensor([True, True, False, False, False])  # 0-1, 1-2 measured; 2-3 same time; 3-4, 4-5 no hand
        torch.testing.assert_close(motion[1:, :, 0:3][has], expected[has], atol=2e-4, rtol=1e-4)  # m/s
        torch.testing.assert_close(motion[:-1, :, 3:6][has], expected[has], atol=2e-4, rtol=1e-4)
        assert motion[:, 0, 6].tolist() == [0, 1, 1, 0, 0, 0] and motion[:, 0, 7].tolist() == [1, 1, 0, 0, 0, 0]
        assert motion[..., :6][motion[..., 6:].sum(-1) == 0].abs().max() == 0


def _held_or_moving_track(mano_dir, track_id, split, rng, n=48):
    """A fixed hand shape that alternates between standing still and moving at 0.15 m/s (30 fps) at
    random places; contact on every vertex exactly in the frames where it stands still."""
    track, _ = plane_track(mano_dir, track_id, "right", n, rng, split=split)
    f = track.frames
    f["mano_hand_pose"][:] = f["mano_hand_pose"][:1]
    f["mano_global_orient"][:] = f["mano_global_orient"][:1]
    still = (np.arange(n) // 8) % 2 == 0
    step = np.where(still[:, None], 0.0, rng.normal(0, 1, (n, 3)))
    step = 0.15 / 30 * step / np.maximum(np.linalg.norm(step, axis=1, keepdims=True), 1e-9)
    f["mano_transl"][:] = rng.uniform(-0.1, 0.1, 3) + np.array([0, 0, 0.5]) + np.cumsum(step, 0)
    held = still  # the hand has not moved since the previous frame
    f["contact"][:], f["contact"][held] = False, True
    f["pressure"][:], f["pressure_valid"][:] = 0.0, False  # contact only (as DexYCB and ARCTIC): the BCE alone
    return track


def test_motion_input_learns_when_the_hand_presses(mano, tmp_path):
    """Contact when the hand stands still, none while it moves, same hand shape throughout: with
    model.motion_input a held-out track (other places, other directions) is scored almost
    perfectly; from the per-frame inputs of eq. 1 alone, with the same training, no better than
    saying contact everywhere. The video path (hope-predict's windows, times from the frame rate)
    gives the evaluation's output."""
    from types import SimpleNamespace

    from hope_model.predict import run_model

    rng = np.random.default_rng(11)
    tracks = [_held_or_moving_track(mano, f"t{i}", "train", rng) for i in range(3)]
    held_out = _held_or_moving_track(mano, "held_out", "test", rng)
    store = write_store(tmp_path / "timing", tracks + [held_out], source="timing")

    def run(motion: bool, out: str):
        cfg = tiny_config(store, tmp_path / out, max_steps=80, lr=1e-2)
        cfg.data.clip_len, cfg.data.stride = 8, 2
        cfg.model.motion_input = motion
        checkpoint = train(cfg)["checkpoint"]
        scores = evaluate_checkpoint(checkpoint, [store], split="test", mano_dir=mano, baselines=False)
        return checkpoint, scores["stores"][0]["results"]["vertexformer"]["vertex_f1"]

    checkpoint, f1 = run(True, "motion")
    assert f1 > 0.9
    _, f1_paper = run(False, "paper")
    rate = held_out.frames["contact"].mean()  # every vertex of a held frame is in contact
    always = 2 * rate / (1 + rate)  # the F1 of "contact on every vertex of every frame"
    assert f1_paper < always + 0.05

    model, cfg = model_from_checkpoint(load_checkpoint(checkpoint))
    clips = StoreClips(str(store), clip_len=8, split="test", use_rgb=False, cover_all=True)
    batch = prepare_batch(torch.utils.data.default_collate([clips[i] for i in range(len(clips))]), poser=HandPoser(mano))
    with torch.no_grad():
        prob = torch.sigmoid(model(batch)["contact_logit"]).numpy()
    expected = np.concatenate([p[first:] for p, (_, _, _, first) in zip(prob, clips.windows)])
    held = clips.store.track_frames(clips.tracks[0].index)
    est = SimpleNamespace(hand_pose=held["mano_hand_pose"], betas=held["mano_betas"], global_orient=held["mano_global_orient"],
                          transl=held["mano_transl"], side="right", num_frames=len(held["mano_valid"]), valid=held["mano_valid"])
    got, _ = run_model(model, cfg, est, HandPoser(mano), None, None, time_s=np.arange(est.num_frames) / 30.0)
    np.testing.assert_allclose(got, expected, atol=1e-5)


def test_motion_input_needs_the_pose_and_the_frame_times():
    from hope_model.model import VertexFormer

    with pytest.raises(HopeError, match="model.motion_input needs model.use_pose"):
        config_from_dict({"model": {"motion_input": True, "use_pose": False}})
    model = VertexFormer(ModelConfig(dim=16, layers=1, heads=2, use_rgb=False, motion_input=True))
    batch = {"verts_local": torch.zeros(1, 2, 778, 3), "global_orient": torch.zeros(1, 2, 3), "transl": torch.zeros(1, 2, 3),
             "rest_wrist": torch.zeros(1, 2, 3), "mano_valid": torch.ones(1, 2, dtype=torch.bool)}
    with pytest.raises(HopeError, match="the batch lacks time_s"):
        model(batch)


def test_contact_prior_starts_at_each_sources_training_contact_rates(mano, tmp_path):
    """model.contact_prior starts, per source, at each vertex's contact log-odds over the training
    frames (plus ln of the BCE's contact weight), counted here from the written arrays: a frame
    without a hand and the test split do not count, and a vertex the source never labels starts
    where a labelled vertex that never touches does, not higher."""
    from hope_model.model import source_token_ids

    def labelled(track_id, split, contact_rows, rng):
        track, _ = plane_track(mano, track_id, "right", 23, rng, split=split)
        f = track.frames
        f["contact"][:] = False
        f["contact"][contact_rows] = True
        f["contact_valid"][:, 700:] = False  # vertices 700-777 never labelled
        f["contact"][:, 700:] = False
        f["pressure"][:] = np.where(f["contact"], 10.0, 0.0)
        f["pressure_valid"][:] = f["contact_valid"]
        return track

    rng = np.random.default_rng(4)
    tapping = labelled("a0", "train", (slice(0, None, 4), slice(0, 10)), rng)  # frames 0, 4, ..., 20 on vertices 0-9
    tapping.frames["contact"][5, 30] = True  # frame 5 has no hand: its label must not count
    tapping.frames["pressure"][5, 30] = 10.0
    tapping.frames["mano_valid"][5] = False
    for name in ("mano_hand_pose", "mano_global_orient", "mano_transl", "mano_betas"):
        tapping.frames[name][5] = 0
    everywhere = labelled("a1", "test", (slice(None), slice(0, 700)), rng)  # the test split: not counted
    quiet = labelled("b0", "train", (slice(0, 0), slice(None)), rng)
    a = write_store(tmp_path / "a", [tapping, everywhere], source="tapping")
    b = write_store(tmp_path / "b", [quiet], source="quiet")
    cfg = tiny_config(a, tmp_path / "run", max_steps=1, lr=1e-9, contact_pos_weight=5.0)
    cfg.data.clip_len = cfg.data.stride = 2
    cfg.data.stores.append(StoreSource(path=str(b), weight=1.0, split="train"))
    cfg.model.source_embedding = cfg.model.contact_prior = True
    checkpoint = load_checkpoint(train(cfg)["checkpoint"])
    prior = checkpoint["model"]["contact_prior"].double()
    rows = source_token_ids(model_from_checkpoint(checkpoint)[1].model, ["tapping", "quiet"], "test").tolist()

    def logit(hits, frames, track_frames, overall):  # one track's worth of frames at the source's rate
        rate = (hits + track_frames * overall) / (frames + track_frames)
        return np.log(5.0 * rate / (1 - rate))

    tapping_rate = (6 * 10 + 0.5) / (22 * 700 + 1)  # one track: 22 frames with a hand, 700 labelled vertices
    quiet_rate = 0.5 / (23 * 700 + 1)
    expected = np.empty((2, 778))
    expected[rows[0]] = logit(0, 22, 22, tapping_rate)  # never in contact, labelled or not
    expected[rows[0], :10] = logit(6, 22, 22, tapping_rate)
    expected[rows[1]] = logit(0, 23, 23, quiet_rate)
    torch.testing.assert_close(prior, torch.from_numpy(expected), atol=1e-5, rtol=0)
    assert torch.sigmoid(prior[:, 10:]).max() < 0.01
    # a source without a store behind it (a stream) is counted clip by clip: one whole-track clip
    # each gives the store's counts
    from hope_model.data import InMemoryClips
    from hope_model.train import contact_prior_logits

    whole = [StoreClips(str(p), clip_len=n, split="train", use_rgb=False) for p, n in ((a, 23), (b, 23))]
    streamed = contact_prior_logits([InMemoryClips([w[0]]) for w in whole], rows, 2, 5.0)
    torch.testing.assert_close(streamed.double(), torch.from_numpy(expected), atol=1e-5, rtol=0)
    # each source's row is added to its logits (the source vectors start at zero and have not moved)
    model, cfg = model_from_checkpoint(checkpoint)
    clips = StoreClips(str(a), clip_len=2, split="train", use_rgb=False, cover_all=True)
    batch = torch.utils.data.default_collate([clips[i] for i in range(len(clips))])
    with torch.no_grad():
        logits = [model(prepare_batch(batch, poser=HandPoser(mano), source_tokens=source_token_ids(cfg.model, [name], "test")))
                  ["contact_logit"].double() for name in ("tapping", "quiet")]
    torch.testing.assert_close(logits[0] - logits[1], (prior[rows[0]] - prior[rows[1]]).expand_as(logits[0]), atol=1e-4, rtol=0)


def test_configs_are_found_from_any_folder(tmp_path, monkeypatch):
    """A reader in a fresh folder runs `hope-train configs/cpu_small.yaml`: the toolkit's own copy is used; a
    local configs/ file wins; an unknown name lists the shipped ones."""
    from hope_model.config import TOOLKIT_CONFIGS, load_config

    monkeypatch.chdir(tmp_path)
    assert load_config("configs/cpu_small.yaml").model.dim == 32
    (tmp_path / "configs").mkdir()
    (tmp_path / "configs" / "cpu_small.yaml").write_text("model: {dim: 8}\n")
    assert load_config("configs/cpu_small.yaml").model.dim == 8
    with pytest.raises(HopeError, match=r"configs/nope.yaml: config file not found \(the toolkit's own: .*configs/paper.yaml"):
        load_config("configs/nope.yaml")
    assert (TOOLKIT_CONFIGS / "paper.yaml").is_file()

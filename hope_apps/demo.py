"""`make demo` (`python -m hope_apps.demo --out demo_out`): the whole toolkit on synthetic data.

Writes the stand-in hand, synthesises small raw datasets in the four source layouts (the
synthetic world and each source's fixture writer), converts each with its real converter through
`hope-convert`, packs and verifies webdataset shards, mixes the stores, trains VertexFormer with
the small CPU config, scores it and the trivial baselines on the held-out split, runs
`hope-predict` on a held-out video, and writes `OUT/report.md` with tables and pictures.

No backbone weights can be downloaded here, so the demo caches the weight-free stand-in
backbone's patch tokens in every store (`hope-features extract --backbone standin-patchstats`)
and trains with `model.use_rgb=true` on them and the MANO inputs; see the report's "Backbone"
section. `OUT/summary.json` holds the held-out numbers and the issue-18 targets; `--ablation`
adds MANO-only and image-only models (Table 4 in miniature). A source that fails to synthesise or
convert is reported and skipped; the run exits non-zero only when training or evaluation fails.
"""
from __future__ import annotations

import json
import math
import os
import platform
import shutil
import sys
import time
import traceback
from dataclasses import asdict, dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from hope_data.errors import HopeError
from hope_data.mano import left_model_of

SOURCES = ("pvdb", "opentouch", "dexycb", "arctic")
# (kind, grasp, options) cycled per source. The pressure sources perform scripted presses (as
# PVDB's participants do): the same pressing fingers, firm presses, and the press direction set by
# the hand's shape (flat on the palm normal, the fingertip on its pulp: press_direction="scripted"),
# so that which vertices carry pressure follows from the hand's shape and motion, which the model
# is given. A drawn direction tilts a palm press by ~5 degrees, 8 mm across the palm and more than
# the press depth, so that the tilt, which the pose does not show, decides which part touches.
SCRIPTED_PRESS = {"depth_m": (0.003, 0.005), "press_direction": "scripted"}  # firm: hold depth range (m)
PLANS = {
    "pvdb": [("pad", "palm_press", SCRIPTED_PRESS), ("pad", "fingertip_press", {"fingers": (1,), **SCRIPTED_PRESS})],
    "opentouch": [("box", "fingertip_press", {"fingers": (1,), **SCRIPTED_PRESS}), ("box", "palm_press", SCRIPTED_PRESS)],
    # whole-hand wraps: contact on the palm and the fingers' inner sides, shaped by the object's size
    "dexycb": [("box", "wrap"), ("sphere", "wrap"), ("cylinder", "wrap")],
    # palm presses on the articulated box convert about 10x slower (many vertices near both parts and
    # the other hand), so the demo keeps ARCTIC to scripted index-fingertip presses
    "arctic": [("articulated_box", "fingertip_press", {"fingers": (1,), **SCRIPTED_PRESS})],
}
CAMERA_STYLE = {"pvdb": "orbit", "opentouch": "ego", "dexycb": "orbit", "arctic": "ego+orbit"}
# Contact covers 1-3 % of the labelled vertex-frames here; with plain BCE a short CPU training often
# ends predicting no contact at all. Weighting the contact vertices is the usual cure, and the
# pressure gate is shifted back by ln(weight) so that it stays the calibrated contact probability.
CONTACT_POS_WEIGHT = 5.0


# train.force_gradient of the demo (docs/training.md): see the report's "Force head" section
FORCE_GRADIENT = "conditional"
# A few hundred CPU steps: a higher rate with warm-up and cosine decay, and windows shuffled over the
# whole (small) store rather than within a few blocks (data.shuffle_blocks), which feeds each batch
# from many tracks (the block order exists for I/O on big stores; these fit in memory).
DEMO_TRAIN = {"lr": 1e-2, "warmup_steps": 30, "lr_schedule": "cosine", "force_gradient": FORCE_GRADIENT}
DEMO_SHUFFLE_BLOCKS = 100_000
# model.source_embedding (a named deviation from eq. 1): the four sources label contact by different
# rules (smoothed glove taxels, a pad's pressure, a 10 mm distance) on the same kind of input; told
# the source, the model stops predicting one source's labels from another's habits (two training
# seeds: vertex F1 0.375 and 0.386 against 0.358 and 0.349 without; MAE over all vertices 12 % and
# 11 % under all-zero against 5 %, docs/training.md)
SOURCE_EMBEDDING = True
# model.motion_input (a named deviation from eq. 1): each vertex token also gets its camera-frame
# velocity. The hand stands still on the object while it presses and moves while it approaches, but
# from metre-scale translations alone the model predicted contact in nearly every frame of a track
# that touches at all (ARCTIC: 17716 false positives in frames without contact, docs/training.md)
MOTION_INPUT = True
# model.contact_prior (a named deviation from eq. 1): a learned (source, vertex) bias on the contact
# logit, started at the training labels' per-vertex log-odds. Which vertices a source's contact covers
# varies little (that per-vertex rate alone, told how many vertices touch, ranks DexYCB's 51 % right),
# but 400 steps from a zero bias left the model below it (33 %); with it, vertex F1 0.502 and 0.505
# (two seeds) against 0.443 and 0.422 (docs/training.md)
CONTACT_PRIOR = True


def _device() -> str:
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"  # the demo uses a GPU when there is one


@dataclass
class DemoSize:
    train_sequences: int = 20  # per source (DexYCB: 19 sequence folders at most, test included)
    test_sequences: int = 4  # per source
    frames: int = 30
    cameras: int = 2  # per sequence (OpenTouch: always 1, the head camera)
    width: int = 160
    height: int = 120
    clip_len: int = 10
    stride: int = 5
    steps: int = 400
    batch_size: int = 8
    dim: int = 32
    use_rgb: bool = True  # cross-attend to the stand-in backbone's cached patch tokens
    ablation: bool = False  # Table 4 in miniature: also train MANO-only and image-only models (--ablation)
    robustness: bool = True
    predict_video: bool = True
    pictures: bool = True


SIZES = {
    "full": DemoSize(),
    # the test suite's run: the same data and training as "full", without the pictures, the video
    # and the robustness sweep, so its held-out numbers are those of `make demo`
    "check": DemoSize(robustness=False, predict_video=False, pictures=False),
    # a quick look at the plumbing: tiny data, a short training (too short to beat the baselines)
    "tiny": DemoSize(train_sequences=3, test_sequences=1, frames=20, cameras=1, width=64, height=48, clip_len=5,
                     stride=3, steps=60, batch_size=8, dim=16, robustness=False, predict_video=False, pictures=False),
}


@dataclass
class Stage:
    name: str
    seconds: float
    ok: bool = True
    note: str = ""


@dataclass
class SourceResult:
    source: str
    ok: bool = False
    store: str | None = None
    command: str = ""
    error: str = ""
    sequences: int = 0
    info: dict = field(default_factory=dict)


class Timer:
    def __init__(self):
        self.stages: list[Stage] = []

    def run(self, name: str, fn, *args, critical: bool = False, **kwargs):
        """Run a stage; a failure of a non-critical stage is recorded and returns None."""
        t0 = time.perf_counter()
        try:
            value = fn(*args, **kwargs)
        except (Exception, SystemExit) as e:  # noqa: BLE001 - every failure is reported in the report
            self.stages.append(Stage(name, time.perf_counter() - t0, False, _one_line(e)))
            print(f"[demo] {name}: FAILED: {_one_line(e)}", file=sys.stderr, flush=True)
            if critical:
                raise
            return None
        self.stages.append(Stage(name, time.perf_counter() - t0))
        print(f"[demo] {name}: {self.stages[-1].seconds:.1f} s", flush=True)
        return value


def _one_line(e: BaseException) -> str:
    if isinstance(e, SystemExit):
        return f"exit code {e.code}"
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0] if text else ''}"


def cli_run(argv: list) -> None:
    """Run `hope-convert ARGS` in this process; raise on a non-zero exit (HopeError passes through)."""
    from converters.cli import app

    rc = app(args=[str(a) for a in argv], standalone_mode=False)
    if isinstance(rc, int) and rc:
        raise HopeError(f"hope-convert {argv[0]} exited with code {rc}")


def shell_line(prog: str, argv: list, root: Path) -> str:
    def show(a):
        s = str(a)
        return os.path.relpath(s, root) if os.path.isabs(s) else s

    return " ".join([prog] + [show(a) for a in argv])


# ------------------------------------------------------------------------------------------------
# synthesis + conversion per source


def make_world(source: str, n: int, size: DemoSize, seed: int, mano_dir: Path) -> list:
    from converters.synth_datasets import release_constraints
    from hope_data.synth.world import make_sequence

    plan = PLANS[source]
    cameras = 1 if source == "opentouch" else size.cameras
    rng = np.random.default_rng([seed, 17])
    out = []
    for i in range(n):
        kind, grasp, *options = plan[i % len(plan)]
        side = "left" if source in ("pvdb", "dexycb") and rng.uniform() < 0.25 else "right"
        out.append(make_sequence(kind, grasp, size.frames, int(rng.integers(2**31)), mano_dir, side=side,
                                 num_cameras=cameras, width=size.width, height=size.height,
                                 two_hands=(source == "arctic" and i % 2 == 1), camera_style=CAMERA_STYLE[source],
                                 sequence_id=f"{source}_{seed}_{i:03d}_{kind}_{grasp}",
                                 **release_constraints(source, i), **(options[0] if options else {})))
    return out


def source_split_sizes(source: str, size: DemoSize) -> tuple[int, int]:
    """(train, test) sequence counts within what each layout's writer can hold."""
    from converters.dexycb.convert import dexycb_split
    from converters.dexycb.synth import SUBJECT as DEXYCB_SUBJECT
    from converters.arctic import synth as arctic_writer
    from converters.dexycb import synth as dexycb_writer

    n_train, n_test = size.train_sequences, size.test_sequences
    if source == "dexycb":
        # one sequence folder per grasped YCB class; DexYCB's s0 rule holds out index 4 of every 5
        total = min(max(n_train + n_test, 5 * n_test), dexycb_writer.MAX_SEQUENCES)
        n_test = sum(dexycb_split("s0", DEXYCB_SUBJECT, 0, i) == "test" for i in range(total))
        return total - n_test, n_test
    if source == "arctic":  # one sequence per (subject, object) pair
        n_train = min(n_train, len(arctic_writer.SUBJECTS) * len(arctic_writer.OBJECTS) - n_test)
    return n_train, n_test


def write_raw(source: str, raw: Path, train: list, test: list, mano_dir: Path) -> list:
    """The source's raw layout with its splits (converters.synth_datasets); returns the convert argv.

    PVDB and OpenTouch take a hand reconstructor's estimates (here: the synthetic ground truth) as
    their MANO input; DexYCB and ARCTIC ship ground-truth MANO, which the demo trains on."""
    from converters.opentouch.synth import FULL_SCALE_KPA as OPENTOUCH_FULL_SCALE_KPA
    from converters.synth_datasets import write_dataset

    estimates = "hope" if source in ("pvdb", "opentouch") else None
    ds = write_dataset(source, raw, train + test, mano_dir, estimates=estimates,
                       splits=["train"] * len(train) + ["test"] * len(test))
    argv = ds.commands("STORE")[0]
    if source == "opentouch":  # the recorded conversion that lets OpenTouch train with PVDB's kPa
        argv += ["--kpa-scale", f"{OPENTOUCH_FULL_SCALE_KPA:g}"]
    return argv


def build_source(source: str, root: Path, size: DemoSize, mano_dir: Path, seed: int, timer: Timer) -> tuple:
    result = SourceResult(source)
    raw, store = root / "raw" / source, root / "stores" / source
    shutil.rmtree(raw, ignore_errors=True)
    n_train, n_test = source_split_sizes(source, size)
    seqs = timer.run(f"{source}: synthesise", make_world, source, n_train + n_test, size, seed, mano_dir)
    if seqs is None:
        result.error = timer.stages[-1].note
        return result, None
    train, test = seqs[:n_train], seqs[n_train:]
    result.sequences = len(seqs)
    argv = timer.run(f"{source}: write raw layout", write_raw, source, raw, train, test, mano_dir)
    if argv is None:
        result.error = timer.stages[-1].note
        return result, None
    argv = [store if a == "STORE" else a for a in argv] + ["--overwrite"]
    result.command = shell_line("hope-convert", argv, root)
    steps = [("convert", cli_run, argv)]
    if size.use_rgb:  # before packing: a store's manifest changes with its features, and shards carry them
        steps.append(("stand-in image features", extract_standin_features, store))
    steps += [("pack shards", cli_run, ["pack", store, "--clip-len", size.clip_len, "--stride", size.stride]),
              ("verify shards", cli_run, ["verify", store])]
    for name, fn, arg in steps:
        if timer.run(f"{source}: {name}", fn, arg) is None and not timer.stages[-1].ok:
            result.error = timer.stages[-1].note
            return result, None
    result.ok, result.store = True, str(store)
    result.info = store_summary(store)
    return result, test


def extract_standin_features(store: Path) -> None:
    from hope_model.backbone import STANDIN_ID, extract_features

    extract_features(store, backbone_id=STANDIN_ID, progress=False)


def store_summary(store: Path) -> dict:
    from hope_data.store import open_store

    s = open_store(store)
    splits = {}
    for t in s.tracks:
        splits.setdefault(t.split, [0, 0])
        splits[t.split][0] += 1
        splits[t.split][1] += t.length
    pack = json.loads((store / "wds" / "pack.json").read_text()) if (store / "wds" / "pack.json").is_file() else {}
    shards = sum(len(json.loads(p.read_text()).get("shards", [])) for p in (store / "wds").glob("*/index.json"))
    return {"frames": int(s.num_frames), "tracks": len(s.tracks), "splits": splits,
            "pressure_unit": s.attrs.get("pressure_unit") if s.manifest.get("counts", {}).get("vertex_frames_pressure_valid")
            else "contact only", "contact_rule": s.attrs.get("contact_rule"),
            "mano_origin": s.attrs.get("mano_origin"), "shards": shards, "pack": bool(pack) or shards > 0,
            "failed_units": s.manifest.get("failed_units", {})}


# ------------------------------------------------------------------------------------------------
# training, evaluation


def train_model(root: Path, stores: list[str], size: DemoSize, mano_dir: Path, *, use_rgb: bool | None = None,
                use_pose: bool = True, run: str = "run") -> dict:
    import torch
    import yaml

    from hope_model.backbone import BACKBONES, STANDIN_ID
    from hope_model.config import config_from_dict
    from hope_model.train import train

    use_rgb = size.use_rgb if use_rgb is None else use_rgb
    torch.manual_seed(0)
    mixture = root / "mixture.json"
    cli_run(["mix", mixture] + sum((["--store", s] for s in stores), []))
    raw = yaml.safe_load((Path(__file__).resolve().parent.parent / "configs" / "cpu_small.yaml").read_text()) \
        if (Path(__file__).resolve().parent.parent / "configs" / "cpu_small.yaml").is_file() else {}
    raw.setdefault("model", {}).update(dim=size.dim, use_rgb=use_rgb, use_pose=use_pose, pressure_gate_shift=math.log(CONTACT_POS_WEIGHT),
                                       source_embedding=SOURCE_EMBEDDING, motion_input=MOTION_INPUT and use_pose,
                                       contact_prior=CONTACT_PRIOR)
    raw.setdefault("data", {}).update(stores=[], mixture=str(mixture), mano_dir=str(mano_dir), clip_len=size.clip_len,
                                      stride=size.stride, num_workers=0, shuffle_blocks=DEMO_SHUFFLE_BLOCKS)
    if use_rgb:
        raw["model"]["patch_dim"] = BACKBONES[STANDIN_ID]["hidden_size"]
        raw["data"]["backbone_id"] = STANDIN_ID
    raw.setdefault("train", {}).update(out=str(root / run), max_steps=size.steps, epochs=10_000, progress=False,
                                       batch_size=size.batch_size, device=_device(), log_every=10,
                                       contact_pos_weight=CONTACT_POS_WEIGHT, **DEMO_TRAIN)
    cfg = config_from_dict(raw, where="demo config")
    (root / run).mkdir(parents=True, exist_ok=True)
    (root / run / "config.yaml").write_text(yaml.safe_dump(cfg.to_dict(), sort_keys=False))
    return train(cfg)


def evaluate_model(checkpoint: str, stores: list[str], size: DemoSize, mano_dir: Path, root: Path) -> dict:
    """hope-eval's tables per store, and the pooled held-out split (every test track of every store)."""
    from hope_data.store import open_store
    from hope_model.evaluate import evaluate_checkpoint, write_report

    stores = [s for s in stores if any(t.split == "test" for t in open_store(s).tracks)]
    per_store = evaluate_checkpoint(checkpoint, stores, split="test", mano_dir=mano_dir, robustness=size.robustness)
    write_report(per_store, root / "eval")
    return {"per_store": per_store, **evaluate_pooled(checkpoint, stores, mano_dir)}


def evaluate_pooled(checkpoint: str, stores: list[str], mano_dir: Path) -> dict:
    """The model and the trivial baselines on every test track of every store, pooled."""
    from torch.utils.data import ConcatDataset

    from hope_data.store import open_store
    from hope_model.data import HandPoser, StoreClips
    from hope_model.evaluate import evaluate_dataset, model_predictor, prior_predictor, zero_predictor
    from hope_model.model import source_token_ids
    from hope_model.train import load_checkpoint, model_from_checkpoint

    stores = [s for s in stores if any(t.split == "test" for t in open_store(s).tracks)]
    ckpt = load_checkpoint(checkpoint)
    model, cfg = model_from_checkpoint(ckpt)
    parts = [StoreClips(s, clip_len=cfg.data.clip_len, split="test", use_rgb=cfg.model.use_rgb,
                         backbone_id=cfg.data.backbone_id, cover_all=True) for s in stores]
    parts = [p for p in parts if len(p)]
    for i, part in enumerate(parts):
        part.source_index = i
    pooled = ConcatDataset(parts)
    tokens = source_token_ids(cfg.model, [p.info.name for p in parts], "demo held-out split")
    predictors = {"vertexformer": model_predictor(model), "baseline_zero": zero_predictor,
                  "baseline_prior": prior_predictor(ckpt["vertex_prior"])}
    pooled_metrics = evaluate_dataset(pooled, predictors, poser=HandPoser(mano_dir), use_pose=cfg.model.use_pose,
                                      source_tokens=tokens)
    return {"pooled": pooled_metrics, "pooled_clips": len(pooled)}


def _n(value, spec: str) -> str:
    """A number as `spec`, or n/a where there was nothing to measure (None)."""
    return "n/a" if value is None else format(value, spec)


def _verdict(ok, yes: str, no: str) -> str:
    return "n/a (nothing to measure)" if ok is None else yes if ok else no


def baseline_checks(pooled: dict) -> list[dict]:
    model = pooled["vertexformer"]
    checks = []
    for metric, better in (("vertex_f1", "higher"), ("mae_all", "lower")):
        for base in ("baseline_zero", "baseline_prior"):
            m, b = model[metric], pooled[base][metric]
            if m is None or b is None:  # n/a: nothing to measure on this split (no contact, no pressure label)
                checks.append({"metric": metric, "baseline": base, "model": m, "value": b, "better": better, "ok": None})
                continue
            ok = m > b if better == "higher" else m < b
            checks.append({"metric": metric, "baseline": base, "model": m, "value": b, "better": better, "ok": bool(ok)})
    return checks


# The issue's bar for the demo model on the held-out split (issue 18); check_targets says which hold.
TARGETS = {"vertex_f1": 0.6, "mae_contact_vs_zero": 0.5, "peak_force_ratio": (0.5, 1.5)}


def held_out_peak_forces(checkpoint: str, store_paths: list, mano_dir: Path) -> list[dict]:
    """Peak normal force on every held-out track of each pressure store: labels vs model, both summed
    over the track's pressure-labelled vertices on its posed mesh (N when the store is kPa). `load` is
    the track's summed labelled pressure (kPa x vertex-frames), which picks the store's fallback track."""
    from hope_data import render as R
    from hope_data.store import open_store
    from hope_model.train import load_checkpoint, model_from_checkpoint

    model, cfg = model_from_checkpoint(load_checkpoint(checkpoint))
    out = []
    for path in store_paths:
        store = open_store(path)
        unit = store.attrs.get("pressure_unit", "relative")
        for t in store.tracks:
            if t.split != "test":
                continue
            pr = track_predictions(model, cfg, store, t.index, mano_dir)
            fr = pr["frames"]
            ok = np.asarray(fr["mano_valid"], bool)
            if not ok.any():
                continue
            posed = R.posed_vertices(mano_dir, t.side, fr, left_model_of(store.attrs))
            faces = R.faces_for(mano_dir, t.side)
            labelled = np.where(fr["pressure_valid"], fr["pressure"], 0.0)
            gt = R.frame_forces(labelled, posed, faces, unit)
            pred = R.frame_forces(np.where(fr["pressure_valid"], pr["pressure"], 0.0), posed, faces, unit)
            peak_gt, peak_pred = float(gt[ok].max()), float(pred[ok].max())
            out.append({"source": str(store.attrs.get("source")), "track_id": t.track_id, "load": float(labelled.sum()),
                        "peak_force_gt_n": peak_gt, "peak_force_pred_n": peak_pred,
                        "ratio": peak_pred / peak_gt if peak_gt > 0 else None,
                        "unit": "N" if unit == "kPa" else f"{unit} x m^2"})
    return out


def within_peak_bar(ratio) -> bool:
    lo, hi = TARGETS["peak_force_ratio"]
    return ratio is not None and lo <= ratio <= hi


def check_targets(summary: dict) -> list[dict]:
    f1 = summary["vertex_f1"]
    rows = [{"target": f"vertex contact F1 >= {TARGETS['vertex_f1']:g}", "value": f1,
             "ok": None if f1 is None else f1 >= TARGETS["vertex_f1"]}]
    if summary.get("mae_contact") is not None and summary.get("baseline_zero_mae_contact"):
        ratio = summary["mae_contact"] / summary["baseline_zero_mae_contact"]
        rows.append({"target": f"MAE on contact vertices <= {TARGETS['mae_contact_vs_zero']:g} x all-zero baseline's",
                     "value": ratio, "ok": ratio <= TARGETS["mae_contact_vs_zero"]})
    if summary.get("peak_force_gt_n"):
        ratio = summary["peak_force_pred_n"] / summary["peak_force_gt_n"]
        rows.append({"target": f"held-out peak force within +-50 % of the labels ({summary['peak_force_from']})",
                     "value": ratio, "ok": within_peak_bar(ratio)})
    return rows


def make_summary(evaluation: dict, peaks: list[dict], prediction: dict | None, seconds: float, size_name: str) -> dict:
    m, zero = evaluation["pooled"]["vertexformer"], evaluation["pooled"]["baseline_zero"]
    out = {"size": size_name, "seconds": round(seconds, 1), "vertex_f1": m["vertex_f1"], "mae_contact": m["mae_contact"],
           "baseline_zero_mae_contact": zero["mae_contact"], "mae_all": m["mae_all"],
           "baseline_zero_mae_all": zero["mae_all"], "pooled_clips": evaluation["pooled_clips"]}
    if prediction:  # hope-predict on the held-out video against the synthetic world's pressure
        out.update(peak_force_pred_n=prediction["peak_force_pred"], peak_force_gt_n=prediction["peak_force_gt"],
                   peak_force_from=f"hope-predict on held-out video {prediction['sequence']}")
    elif any(p["source"] == "pvdb" for p in peaks):  # no video: the held-out PVDB track with the most load
        peak = max((p for p in peaks if p["source"] == "pvdb"), key=lambda p: p["load"])
        out.update(peak_force_pred_n=peak["peak_force_pred_n"], peak_force_gt_n=peak["peak_force_gt_n"],
                   peak_force_from=f"held-out store track {peak['track_id']}")
    if peaks:  # every held-out pressure track, so that one track's figure can be read against the rest
        out["peak_force_tracks"] = [{k: p[k] for k in ("source", "track_id", "peak_force_gt_n", "peak_force_pred_n", "ratio", "unit")}
                                    for p in peaks]
        out["peak_force_tracks_within_50pct"] = sum(within_peak_bar(p["ratio"]) for p in peaks)
    out["targets"] = check_targets(out)
    return out


ABLATION_ROWS = (("MANO only", {"use_rgb": False}), ("image only", {"use_pose": False}), ("MANO + image", {}))


def run_ablation(root: Path, stores: list[str], size: DemoSize, mano_dir: Path, main: dict | None,
                 timer: Timer) -> list[dict]:
    """Table 4 in miniature: the same data, steps and seed with each input; "MANO + image" is the
    demo's model itself. The image-only row keeps the global orientation and translation (as the
    paper's), and feeds the flat template instead of the posed vertices."""
    rows = []
    for name, inputs in ABLATION_ROWS:
        if not inputs and main is not None:
            rows.append({"input": name, **main})
            continue
        run = "ablation_" + name.replace(" ", "_").replace("+", "and")
        trained = timer.run(f"ablation: train {name}", train_model, root, stores, size, mano_dir, run=run,
                            use_rgb=inputs.get("use_rgb", size.use_rgb), use_pose=inputs.get("use_pose", True))
        pooled = trained and timer.run(f"ablation: evaluate {name}", evaluate_pooled, trained["checkpoint"], stores, mano_dir)
        if pooled:
            rows.append({"input": name, "checkpoint": trained["checkpoint"], **pooled["pooled"]["vertexformer"]})
    return rows


# ------------------------------------------------------------------------------------------------
# pictures


def track_predictions(model, cfg, store, track_index: int, mano_dir) -> dict:
    """Ground truth and model output for every frame of one track (the hope-predict windowing)."""
    from types import SimpleNamespace

    from hope_model.data import HandPoser
    from hope_model.model import source_token_ids
    from hope_model.predict import run_model

    info = store.tracks[track_index]
    fields = ["pressure", "pressure_valid", "contact", "contact_valid", "mano_global_orient", "mano_hand_pose",
              "mano_betas", "mano_transl", "mano_valid", "camera_K", "timestamp_ns"]
    frames = store.clip(track_index, 0, info.length, fields=fields, images=True)
    backbone = images = None
    if cfg.model.use_rgb:  # the weight-free stand-in recomputes the cached tokens from the stored frames
        from hope_model.backbone import load_backbone
        from hope_model.data import decode_frames

        backbone = load_backbone(cfg.data.backbone_id)
        images = decode_frames(frames["images"], where=f"{store.path} track {track_index}")
    est = SimpleNamespace(hand_pose=frames["mano_hand_pose"], betas=frames["mano_betas"],
                          global_orient=frames["mano_global_orient"], transl=frames["mano_transl"], side=info.side,
                          num_frames=info.length, valid=frames["mano_valid"])
    tokens = source_token_ids(cfg.model, [str(store.attrs.get("source"))], str(store.path))
    time_s = (frames["timestamp_ns"] - frames["timestamp_ns"][0]) / 1e9
    prob, pressure = run_model(model, cfg, est, HandPoser(mano_dir), backbone, images, tokens=tokens, time_s=time_s)
    return {"frames": frames, "prob": prob, "pressure": pressure, "info": info}


def pick_track(store, split: str = "test") -> int | None:
    """The held-out track with the most labelled contact (a picture worth looking at)."""
    best, best_score = None, -1.0
    for t in store.tracks:
        if t.split != split:
            continue
        c = store.read("contact", t.start, t.start + t.length) & store.read("contact_valid", t.start, t.start + t.length)
        score = float(c.sum())
        if score > best_score:
            best, best_score = t.index, score
    return best


def make_pictures(root: Path, results: list[SourceResult], checkpoint: str, mano_dir: Path, history: list[dict]) -> dict:
    from hope_data import render as R
    from hope_data.store import open_store
    from hope_model.train import load_checkpoint, model_from_checkpoint

    pics = root / "pictures"
    pics.mkdir(parents=True, exist_ok=True)
    verts, faces, joints = R.template_mesh(mano_dir)
    out: dict = {"sources": {}}
    stores = {r.source: open_store(r.store) for r in results if r.ok}
    out["coverage"] = R.coverage_figure(pics / "coverage.png", verts, faces,
                                        {s: R.store_coverage(st) for s, st in stores.items()}, joints=joints)
    if history:
        steps = np.array([h["step"] for h in history], float)
        out["loss"] = R.force_figure(pics / "training_loss.png",
                                     {k: (steps, np.array([h[k] for h in history])) for k in ("loss", "loss_contact", "loss_pressure")},
                                     ylabel="loss", xlabel="step", title="training loss (BCE contact + L1 pressure)")
        rows = [h for h in history if h.get("force_contact") is not None]
        if rows:
            at = np.array([h["step"] for h in rows], float)
            out["force_head"] = R.force_figure(
                pics / "force_head.png",
                {name: (at, np.array([h[key] for h in rows], float)) for name, key in
                 (("force head", "force_contact"), ("predicted pressure", "pressure_contact"), ("label", "label_contact"))},
                ylabel="kPa (mean over contact vertices)", xlabel="step",
                title=f"force head during training (train.force_gradient={FORCE_GRADIENT})")
    ckpt = load_checkpoint(checkpoint)
    model, cfg = model_from_checkpoint(ckpt)
    for source, store in stores.items():
        idx = pick_track(store)
        if idx is None:
            continue
        p = track_predictions(model, cfg, store, idx, mano_dir)
        fr, info = p["frames"], p["info"]
        unit = store.attrs.get("pressure_unit", "relative")
        has_p = bool(np.any(fr["pressure_valid"]))
        load = np.where(fr["pressure_valid"], fr["pressure"], 0.0).sum(1)
        touching = (fr["contact"] & fr["contact_valid"]).sum(1)
        peak = int(np.argmax(load)) if has_p and load.max() > 0 else int(np.argmax(touching))
        vmax = float(max(np.max(np.where(fr["pressure_valid"], fr["pressure"], 0.0)), p["pressure"][peak].max(), 1e-6))
        gt = {"name": "ground truth", "contact": fr["contact"][peak], "contact_valid": fr["contact_valid"][peak]}
        pred = {"name": "VertexFormer", "contact": p["prob"][peak] >= 0.5}
        if has_p:
            gt.update(pressure=fr["pressure"][peak], pressure_valid=fr["pressure_valid"][peak])
            pred.update(pressure=p["pressure"][peak], pressure_valid=np.ones(778, bool))
        entry = {"track": idx, "track_id": info.track_id, "frame": peak}
        entry["labels"] = R.label_figure(pics / f"{source}_labels.png", verts, faces, [gt, pred], joints=joints,
                                         pressure_unit=unit, vmax=vmax,
                                         title=f"{source}, held-out track {idx} ({info.side} hand), frame {peak}")
        t = (fr["timestamp_ns"] - fr["timestamp_ns"][0]) / 1e9
        ok = np.asarray(fr["mano_valid"], bool)
        if ok.any():
            posed = R.posed_vertices(mano_dir, info.side, fr, left_model_of(store.attrs))
            side_faces = R.faces_for(mano_dir, info.side)
            if has_p:
                gt_force = R.frame_forces(np.where(fr["pressure_valid"], fr["pressure"], 0.0), posed, side_faces, unit)
                pred_force = R.frame_forces(np.where(fr["pressure_valid"], p["pressure"], 0.0), posed, side_faces, unit)
                entry["force"] = R.force_figure(pics / f"{source}_force.png",
                                                {"ground truth": (t, np.where(ok, gt_force, np.nan)),
                                                 "VertexFormer": (t, np.where(ok, pred_force, np.nan))},
                                                ylabel=R.force_label(unit),
                                                title=f"{source}, held-out track {idx}: force over the labelled vertices")
            else:
                entry["force"] = R.force_figure(pics / f"{source}_contact_count.png",
                                                {"ground truth": (t, touching.astype(float)),
                                                 "VertexFormer": (t, ((p["prob"] >= 0.5) & fr["contact_valid"]).sum(1).astype(float))},
                                                ylabel="vertices in contact", title=f"{source}, held-out track {idx}: contact")
            if fr["images"]:
                picks = np.unique(np.clip([peak - 6, peak, peak + 6], 0, info.length - 1))
                picks = [i for i in picks if ok[i]]
                images, titles = [], []
                for label, frame_of in (("ground truth", lambda i: {k: fr[k][i] for k in ("contact", "contact_valid", "pressure", "pressure_valid")}),
                                        ("VertexFormer", lambda i: {"contact": p["prob"][i] >= 0.5, "contact_valid": np.ones(778, bool),
                                                                    "pressure": p["pressure"][i], "pressure_valid": np.full(778, has_p)})):
                    for i in picks:
                        rgb = R.decode_rgb(fr["images"][i], f"{source} frame {i}")
                        images.append(R.overlay_mesh(rgb, posed[i], side_faces, R.vertex_colors_for(frame_of(i), unit, vmax), fr["camera_K"][i]))
                        titles.append(f"{label}, frame {i}")
                entry["overlay"] = R.image_grid_figure(pics / f"{source}_overlay.png", images, titles, columns=len(picks),
                                                       title=f"{source}, held-out track {idx}: labels on the projected mesh")
        out["sources"][source] = entry
    return out


def predict_on_video(root: Path, test_seqs: list, checkpoint: str, mano_dir: Path) -> dict:
    """Write a held-out PVDB camera's frames as an mp4 and run hope-predict on it."""
    import cv2

    from hope_data.synth.estimates_writer import hand_in_camera, write_hope
    from hope_model import predict
    from hope_model.train import load_checkpoint

    seq = max(test_seqs, key=lambda s: float(s.pressure_kpa.sum()))
    cam = seq.cameras[0]
    folder = root / "predict"
    folder.mkdir(parents=True, exist_ok=True)
    video = folder / "input.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), seq.fps, (cam.width, cam.height))
    for jpeg in cam.images:
        writer.write(cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR))
    writer.release()
    estimates = folder / "input_estimates.npz"
    write_hope(estimates, hand_in_camera(seq.hand, np.asarray(cam.world_to_cam, np.float64), mano_dir))
    K = cam.K
    argv = [video, "--estimates", estimates, "--estimates-format", "hope", "--checkpoint", checkpoint,
            "--mano-dir", mano_dir, "--out", folder / "out", "--intrinsics", f"{K[0, 0]:.3f},{K[1, 1]:.3f},{K[0, 2]:.3f},{K[1, 2]:.3f}"]
    if load_checkpoint(checkpoint)["config"]["model"].get("source_embedding"):
        argv += ["--source", "pvdb"]  # the video is a PVDB camera's: predict PVDB's labels
    predict.main([str(a) for a in argv])
    with np.load(folder / "out" / "predictions.npz", allow_pickle=False) as z:
        force = z["force"]
    areas_gt = _gt_force(seq, mano_dir)
    return {"command": shell_line("hope-predict", argv, root), "out": folder / "out", "sequence": seq.sequence_id,
            "peak_force_pred": float(np.nanmax(force)), "peak_force_gt": float(np.max(areas_gt)),
            "frames": int(len(force))}


def _gt_force(seq, mano_dir) -> np.ndarray:
    from hope_data import render as R

    return R.frame_forces(seq.pressure_kpa, seq.hand.vertices, R.faces_for(mano_dir, seq.hand.side), "kPa")


# ------------------------------------------------------------------------------------------------
# report


COLUMNS = ("vertex_f1", "vertex_precision", "vertex_recall", "frame_f1", "haco_f1", "mae_all", "rmse_all", "mae_contact",
           "mae_non_contact")


def _f(v) -> str:
    return "n/a" if v is None else f"{v:.4f}" if isinstance(v, float) else str(v)


def write_report(root: Path, *, size_name: str, size: DemoSize, timer: Timer, results: list[SourceResult],
                 training: dict | None, evaluation: dict | None, pictures: dict | None, prediction: dict | None,
                 total_s: float, ablation: list | None = None, summary: dict | None = None) -> Path:
    from hope_model.backbone import STANDIN_ID as STANDIN
    from hope_model.evaluate import markdown_report

    rel = lambda p: os.path.relpath(p, root)  # noqa: E731
    L = ["# HOPE demo report", "",
         f"Generated {datetime.now(timezone.utc).isoformat(timespec='seconds')} on {platform.node() or 'this machine'} "
         f"({os.cpu_count()} CPU cores, Python {platform.python_version()}); size `{size_name}`; "
         f"total {total_s:.0f} s.", "",
         "Everything here is synthetic: a procedurally generated **stand-in hand** in MANO's array layout "
         "(`mano/`, not MANO), a synthetic world of hand-object grasps with exact contact and pressure, written in each "
         "source's real raw file layout and converted by that source's real converter. Numbers say that the pipeline "
         "works end to end, not how well HOPE works on real data.", "",
         "The pressure sources (PVDB, OpenTouch) perform scripted presses, as PVDB's participants do: a flat-hand press "
         "or an index-fingertip press, 3-5 mm deep, pressed straight (along the palm normal, on the fingertip's pulp: "
         "`press_direction=\"scripted\"`), the pressing fingers arriving a little straighter and settling "
         "into the press shape as the load comes on. Which vertices carry pressure then follows from the hand's shape "
         "and motion, together with the images (see \"Backbone\"). ARCTIC's sequences share one allocentric camera "
         "rig per subject and one shape per object, as the release's misc.json and object templates do.", ""]
    if summary:
        L += ["## Targets (issue 18) on the pooled held-out split", "",
              "| target | value | result |", "|---|---|---|"]
        for t in summary["targets"]:
            L.append(f"| {t['target']} | {_n(t['value'], '.3f')} | {_verdict(t['ok'], 'met', '**not met**')} |")
        L += ["", f"Machine-readable: `summary.json` (vertex_f1 {_n(summary['vertex_f1'], '.3f')}, mae_contact "
              f"{_n(summary['mae_contact'], '.3f')} kPa against the all-zero baseline's "
              f"{_n(summary['baseline_zero_mae_contact'], '.3f')}"
              + (f", peak force {summary['peak_force_pred_n']:.3g} N against {summary['peak_force_gt_n']:.3g} N"
                 if summary.get("peak_force_gt_n") else "") + ").", ""]
        if summary.get("peak_force_tracks"):
            tracks = summary["peak_force_tracks"]
            L += ["### Peak force on every held-out pressure track", "",
                  "The peak-force target reads one video: the held-out PVDB sequence with the most load. Here is the "
                  "same figure for every held-out PVDB and OpenTouch track, from the store's hand (not the video's "
                  f"estimates), over its pressure-labelled vertices: {summary['peak_force_tracks_within_50pct']} of the "
                  f"{sum(p['ratio'] is not None for p in tracks)} with a labelled load within +-50 % of the labels.", "",
                  "| source | track | labelled peak | predicted peak | predicted / labelled |", "|---|---|---|---|---|"]
            for p in tracks:
                ratio = "n/a" if p["ratio"] is None else f"{p['ratio']:.2f}" + ("" if within_peak_bar(p["ratio"]) else " (outside)")
                L.append(f"| {p['source']} | `{p['track_id']}` | {p['peak_force_gt_n']:.3g} {p['unit']} | "
                         f"{p['peak_force_pred_n']:.3g} {p['unit']} | {ratio} |")
            L.append("")
    L += ["## Data", "", "| source | status | sequences | tracks (train / test) | frames | pressure unit | contact rule | shards |",
          "|---|---|---|---|---|---|---|---|"]
    for r in results:
        if r.ok:
            sp = r.info["splits"]
            L.append(f"| {r.source} | converted | {r.sequences} | {sp.get('train', [0])[0]} / {sp.get('test', [0])[0]} | "
                     f"{r.info['frames']} | {r.info['pressure_unit']} | `{json.dumps(r.info['contact_rule'])}` | {r.info['shards']} |")
        else:
            L.append(f"| {r.source} | **FAILED**: {r.error} | {r.sequences} | | | | | |")
    L += ["", "Commands run (paths relative to this folder):", "", "```"]
    L += [r.command for r in results if r.command] + ["```", ""]
    if any(r.ok and r.source == "opentouch" for r in results):
        from converters.opentouch.synth import FULL_SCALE_KPA as OPENTOUCH_FULL_SCALE_KPA

        L += [f"OpenTouch ships relative pressure; the demo converts it with `--kpa-scale {OPENTOUCH_FULL_SCALE_KPA:g}` (the "
              "synthetic glove's full scale, recorded in the store) so that it trains together with PVDB's kPa.", ""]
    if pictures and pictures.get("coverage"):
        L += ["### Which vertices each source supervises", "", f"![label coverage]({rel(pictures['coverage'])})", ""]

    L += ["## Training", ""]
    if training:
        inputs = (f"MANO inputs and the stand-in backbone's patch tokens (`model.use_rgb=true`, `{STANDIN}`)"
                  if size.use_rgb else "MANO inputs only (`model.use_rgb=false`)")
        L += [f"VertexFormer (d = {size.dim}, 1 layer, 2 heads, T = {size.clip_len}) on {inputs}, "
              f"{training['step']} steps of batch {size.batch_size} on the mixture `mixture.json` of "
              f"{', '.join(r.source for r in results if r.ok)} (equal weights); contact BCE with "
              f"`train.contact_pos_weight={CONTACT_POS_WEIGHT:g}` and the pressure gate shifted back by its log "
              f"(`model.pressure_gate_shift`); learning rate {DEMO_TRAIN['lr']:g} with {DEMO_TRAIN['warmup_steps']} "
              f"warm-up steps and cosine decay (`train.lr_schedule`); config `run/config.yaml`, checkpoint "
              f"`{rel(training['checkpoint'])}`.", "",
              *([f"`model.source_embedding=true` (a deviation from the paper's eq. 1, named in the config): a learned "
                 "vector per source is added to every vertex token, because the sources label contact by different "
                 "rules on the same kind of input (OpenTouch's smoothed glove taxels, PVDB's pad pressure, DexYCB's "
                 "and ARCTIC's 10 mm distance). hope-eval scores each store with its own source's vector and the "
                 "video below is predicted with `--source pvdb`.", ""] if SOURCE_EMBEDDING else []),
              *(["`model.motion_input=true` (a deviation from eq. 1, named in the config): each vertex token also "
                 "gets the vertex's camera-frame velocity to the previous and the next frame (m/s, from the frames' "
                 "timestamps), because a hand pressing stands still and a hand approaching moves, which the "
                 "per-frame inputs of eq. 1 leave to temporal attention over metre-scale translations.", ""]
                if MOTION_INPUT else []),
              *(["`model.contact_prior=true` (a deviation from eq. 1, named in the config): a learned bias per "
                 "source and vertex on the contact logit, which hope-train starts at the training labels' contact "
                 "log-odds of each vertex (plus ln of the contact weight), so the model starts as the per-vertex "
                 "prior and learns what the hand and the image change about it.", ""]
                if CONTACT_PRIOR else []),
              "### Force head", "",
              f"`train.force_gradient={FORCE_GRADIENT}` (an option named in the config, docs/training.md): the loss "
              "value is the paper's (BCE + L1 on sigmoid(c) x force, per-frame normalisation), but the force head's "
              "gradient is that of |force - label| at contact vertices, so the force learns the pressure given "
              "contact while the contact head is still uncertain, instead of being inflated by 1/sigmoid(c) (or, under "
              "the plain gradient, driven to zero). The curves: mean force-head output, predicted pressure and "
              "label over the contact vertices of each logged batch (`run/metrics.csv`).", ""]
        if pictures and pictures.get("force_head"):
            L += [f"![force head]({rel(pictures['force_head'])})", ""]
        if pictures and pictures.get("loss"):
            L += [f"![training loss]({rel(pictures['loss'])})", ""]
    else:
        L += ["**Training failed** (see the stage table).", ""]

    L += ["## Held-out split: model against the trivial baselines", ""]
    if evaluation:
        pooled = evaluation["pooled"]
        L += [f"Every frame of every `test` track of every store, pooled ({evaluation['pooled_clips']} clips). "
              "`baseline_zero`: no contact and zero pressure everywhere; `baseline_prior`: each vertex's training-set "
              "contact rate (as a probability) and mean pressure. Contact at probability >= 0.5; pressure in kPa.", "",
              "| predictor | " + " | ".join(COLUMNS) + " |", "|---" * (len(COLUMNS) + 1) + "|"]
        for name, m in pooled.items():
            L.append(f"| {name} | " + " | ".join(_f(m.get(c)) for c in COLUMNS) + " |")
        L += ["", "| check | model | baseline | result |", "|---|---|---|---|"]
        for c in baseline_checks(pooled):
            L.append(f"| {c['metric']} ({c['better']} is better) vs {c['baseline']} | {_n(c['model'], '.4f')} | "
                     f"{_n(c['value'], '.4f')} | {_verdict(c['ok'], 'beats it', '**does not beat it**')} |")
        L += ["", "### Every metric hope-eval produces, per store", "",
              "The same as `hope-eval run/checkpoint_last.pt stores/<source> --split test` (also in `eval/metrics.md` "
              "and `eval/metrics.json`). Pad IoUs are absent: hope-eval computes them only when given a pad projector.", ""]
        body = markdown_report(evaluation["per_store"]).splitlines()
        L += ["#" + line if line.startswith("## ") else line for line in body[1:]]
    else:
        L += ["**Evaluation failed** (see the stage table).", ""]

    if ablation:
        cols = ("vertex_f1", "vertex_precision", "vertex_recall", "mae_all", "mae_contact")
        L += ["## Which input contributes (Table 4 in miniature)", "",
              f"The same data, {size.steps} steps and seed, scored on the pooled held-out split. MANO only: "
              "`model.use_rgb=false`; image only: `model.use_pose=false` (the flat template instead of the posed "
              "vertices; global orientation and translation kept, as in the paper's image-only row; without "
              "`model.motion_input`, which needs the pose); MANO + image: the demo's model. All three have "
              "`model.contact_prior`, which is not an input.", "",
              "| input | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
        for row in ablation:
            L.append(f"| {row['input']} | " + " | ".join(_f(row.get(c)) for c in cols) + " |")
        L.append("")
    if pictures and pictures.get("sources"):
        L += ["## Pictures of held-out tracks", "",
              "Hand-mesh views are on the flat template (palmar: palm side; dorsal: back); grey vertices have no label "
              "in that source. Overlays project the posed mesh into the stored frame with the stored intrinsics.", ""]
        for source, e in pictures["sources"].items():
            L += [f"### {source}: track {e['track']} (`{e['track_id']}`)", ""]
            for key in ("labels", "overlay", "force"):
                if e.get(key):
                    L += [f"![{source} {key}]({rel(e[key])})", ""]
    if prediction:
        L += ["## hope-predict on a held-out video", "", "```", prediction["command"], "```", "",
              f"Sequence `{prediction['sequence']}` ({prediction['frames']} frames). Peak predicted normal force "
              f"{prediction['peak_force_pred']:.3g} N; ground truth (all vertices) {prediction['peak_force_gt']:.3g} N. "
              f"Outputs in `{rel(prediction['out'])}`: `predictions.npz`, `force.csv`, `overlay.mp4`.", "",
              f"![predicted force]({rel(Path(prediction['out']) / 'force.png')})", ""]
    L += ["## Backbone", "",
          "The paper's model cross-attends to frozen DINOv3 ViT-B/16 patch tokens. No DINOv3 weights can be "
          f"downloaded here, so the demo uses the weight-free **stand-in backbone** `{STANDIN}`: per 16x16 patch of "
          "the 224x224 frame, colour statistics and gradient histograms (OpenCV), 196 tokens of 128 channels per "
          "frame, the same token grid as DINOv3 ViT-B/16. They are computed once per store "
          f"(`hope-features extract STORE --backbone {STANDIN}`), cached in the store like DINOv3's and packed into "
          "its shards; features, checkpoint and this report record them as a stand-in. The synthetic renderer draws "
          "the objects and load-dependent skin blanching, so the frames carry evidence of contact and pressure. "
          "With your own weights: `hope-features extract STORE --weights DINOV3_DIR`, then train "
          "`configs/paper.yaml` (DINOv3 is its default).", ""]
    L += ["## Stages", "", "| stage | seconds | status |", "|---|---|---|"]
    for s in timer.stages:
        L.append(f"| {s.name} | {s.seconds:.1f} | {'ok' if s.ok else 'FAILED: ' + s.note} |")
    L += ["", f"Demo size: `{json.dumps(asdict(size))}`", ""]
    path = root / "report.md"
    path.write_text("\n".join(L) + "\n")
    return path


# ------------------------------------------------------------------------------------------------


def run_demo(out: str | Path, size_name: str = "full", seed: int = 0, ablation: bool | None = None) -> dict:
    """The whole demo; returns what the report shows. Raises when training or evaluation fails.
    `ablation` (default: the size's) adds the MANO-only and image-only trainings (Table 4)."""
    import torch

    from hope_data.standin import write_standin_mano
    from hope_model.backbone import STANDIN_ID

    size = SIZES[size_name]
    if ablation is not None:
        size = replace(size, ablation=bool(ablation))
    root = Path(out).resolve()
    root.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    torch.set_num_threads(max(1, os.cpu_count() or 1))
    timer = Timer()
    mano_dir = root / "mano"
    timer.run("stand-in hand", write_standin_mano, mano_dir, critical=True)
    results, test_seqs = [], {}
    for k, source in enumerate(SOURCES):
        result, test = build_source(source, root, size, mano_dir, seed * 100 + k, timer)
        results.append(result)
        if test:
            test_seqs[source] = test
    stores = [r.store for r in results if r.ok]
    training = evaluation = pictures = prediction = ablation_rows = summary = None
    peaks: list[dict] = []
    error = None
    try:
        if not stores:
            raise HopeError("no source converted; nothing to train on")
        training = timer.run("train", train_model, root, stores, size, mano_dir, critical=True)
        evaluation = timer.run("evaluate", evaluate_model, training["checkpoint"], stores, size, mano_dir, root,
                               critical=True)
        if size.pictures:
            pictures = timer.run("pictures", make_pictures, root, results, training["checkpoint"], mano_dir,
                                 training["history"])
        if size.predict_video and "pvdb" in test_seqs:
            prediction = timer.run("hope-predict on a video", predict_on_video, root, test_seqs["pvdb"],
                                   training["checkpoint"], mano_dir)
        pressure_stores = [r.store for r in results if r.ok and r.source in ("pvdb", "opentouch")]
        if pressure_stores:
            peaks = timer.run("peak force per held-out track", held_out_peak_forces, training["checkpoint"],
                              pressure_stores, mano_dir) or []
        if size.ablation:
            main = {"checkpoint": training["checkpoint"], **evaluation["pooled"]["vertexformer"]}
            ablation_rows = run_ablation(root, stores, size, mano_dir, main, timer)
    except (Exception, SystemExit) as e:  # noqa: BLE001 - reported, then re-raised below
        error = e
        if not isinstance(e, HopeError):
            traceback.print_exc()
    if evaluation is not None:
        summary = make_summary(evaluation, peaks, prediction, time.perf_counter() - t_start, size_name)
        summary.update(backbone=STANDIN_ID if size.use_rgb else None, device=_device(),
                       force_gradient=FORCE_GRADIENT, contact_pos_weight=CONTACT_POS_WEIGHT,
                       source_embedding=SOURCE_EMBEDDING, motion_input=MOTION_INPUT,
                       contact_prior=CONTACT_PRIOR)
        (root / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    report = write_report(root, size_name=size_name, size=size, timer=timer, results=results, training=training,
                          evaluation=evaluation, pictures=pictures, prediction=prediction, ablation=ablation_rows,
                          summary=summary, total_s=time.perf_counter() - t_start)
    if error is not None:
        raise HopeError(f"demo failed at stage '{timer.stages[-1].name}': {_one_line(error)} (report: {report})")
    return {"report": report, "results": results, "training": training, "evaluation": evaluation,
            "pictures": pictures, "prediction": prediction, "ablation": ablation_rows, "summary": summary,
            "stages": timer.stages}


app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)


@app.command()
def cli(
    out: Annotated[Path, typer.Option("--out", help="Output folder (raw data, stores, run, report.md).")] = Path("demo_out"),
    size: Annotated[str, typer.Option("--size", help="full (the make demo run) | check (full without pictures, video and robustness sweep; the tests') | tiny (plumbing only).")] = "full",
    seed: Annotated[int, typer.Option("--seed", help="Seed of the synthetic world.")] = 0,
    ablation: Annotated[bool, typer.Option("--ablation", help="Also train MANO-only and image-only models with the same data and steps, and add the Table 4-style comparison to the report (about 2 x the training time).")] = False,
) -> None:
    """Synthesise four source layouts, convert, pack, train VertexFormer, evaluate, and write OUT/report.md."""
    if size not in SIZES:
        raise HopeError(f"--size: expected one of {', '.join(SIZES)}, got {size!r}")
    t0 = time.perf_counter()
    result = run_demo(out, size, seed, ablation=ablation or None)
    failed = [r.source for r in result["results"] if not r.ok]
    if failed:
        typer.echo(f"sources that failed (reported): {', '.join(failed)}", err=True)
    if result["evaluation"]:
        for c in baseline_checks(result["evaluation"]["pooled"]):
            typer.echo(f"{c['metric']}: model {_n(c['model'], '.4f')} vs {c['baseline']} {_n(c['value'], '.4f')} "
                       f"-> {_verdict(c['ok'], 'beats it', 'DOES NOT beat it')}")
    for t in (result["summary"] or {}).get("targets", []):
        typer.echo(f"target: {t['target']}: {_n(t['value'], '.3f')} -> {_verdict(t['ok'], 'met', 'NOT met')}")
    typer.echo(f"wrote {result['report']} and summary.json in {time.perf_counter() - t0:.0f} s")


def main(argv: list[str] | None = None) -> None:
    from hope_data.cli_runner import run_app

    run_app(app, argv, prog_name="python -m hope_apps.demo")


if __name__ == "__main__":
    main()

"""The whole demo, stage after stage: the stand-in hand, every source's store, training, evaluation, the
pictures, hope-predict on a video, the held-out peak forces, the ablation, summary.json and the report."""
from __future__ import annotations

import json
import os
import time
import traceback
from dataclasses import replace
from pathlib import Path

from converters import registry
from hope_apps.demo.config import DemoConfig, DemoSize, load_config
from hope_apps.demo.evaluation import evaluate_model, held_out_peak_forces, make_summary
from hope_apps.demo.pictures import make_pictures
from hope_apps.demo.predictions import predict_on_video
from hope_apps.demo.report import write_report
from hope_apps.demo.stages import SourceResult, Timer, device, one_line
from hope_apps.demo.stores import build_source
from hope_apps.demo.training import run_ablation, train_model
from hope_data.errors import HopeError


def run_demo(out: str | Path, size_name: str = "full", seed: int = 0, ablation: bool | None = None,
             config: DemoConfig | None = None) -> dict:
    """The whole demo; returns what the report shows. Raises when training or evaluation fails.
    `ablation` (default: the size's) adds the MANO-only and image-only trainings (Table 4);
    `config` (default: configs/demo.yaml) is the demo's policy."""
    import torch

    from hope_data.standin import write_standin_mano
    from hope_model.backbone import STANDIN_ID

    config = config or load_config()
    size = config.sizes[size_name]
    if ablation is not None:
        size = replace(size, ablation=bool(ablation))
    root = Path(out).resolve()
    root.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    torch.set_num_threads(max(1, os.cpu_count() or 1))
    timer = Timer()
    mano_dir = root / "mano"
    timer.run("stand-in hand", write_standin_mano, mano_dir, critical=True)
    results, test_seqs = build_sources(root, size, mano_dir, seed, timer, config)
    stages: dict = {"training": None, "evaluation": None, "pictures": None, "prediction": None, "ablation": None,
                    "peaks": []}
    error = None
    try:
        model_stages(root, size, mano_dir, timer, config, results, test_seqs, stages)
    except (Exception, SystemExit) as e:  # noqa: BLE001 - reported, then re-raised below
        error = e
        if not isinstance(e, HopeError):
            traceback.print_exc()
    summary = None
    if stages["evaluation"] is not None:
        summary = make_summary(stages["evaluation"], stages["peaks"], stages["prediction"],
                               time.perf_counter() - t_start, size_name, video_source=config.video_source)
        summary.update(backbone=STANDIN_ID if size.use_rgb else None, device=device(),
                       force_gradient=config.train.force_gradient, contact_pos_weight=config.train.contact_pos_weight,
                       source_embedding=config.model.source_embedding, motion_input=config.model.motion_input,
                       contact_prior=config.model.contact_prior)
        (root / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    report = write_report(root, size_name=size_name, size=size, timer=timer, results=results,
                          training=stages["training"], evaluation=stages["evaluation"], pictures=stages["pictures"],
                          prediction=stages["prediction"], ablation=stages["ablation"], summary=summary,
                          total_s=time.perf_counter() - t_start, config=config)
    if error is not None:
        raise HopeError(f"demo failed at stage '{timer.stages[-1].name}': {one_line(error)} (report: {report})")
    return {"report": report, "results": results, "training": stages["training"], "evaluation": stages["evaluation"],
            "pictures": stages["pictures"], "prediction": stages["prediction"], "ablation": stages["ablation"],
            "summary": summary, "stages": timer.stages}


def build_sources(root: Path, size: DemoSize, mano_dir: Path, seed: int, timer: Timer,
                  config: DemoConfig) -> tuple[list[SourceResult], dict]:
    """Every source's store, in the config's order (the k-th with world seed seed x 100 + k), and each
    source's held-out sequences."""
    results, test_seqs = [], {}
    for k, source in enumerate(config.sources):
        result, test = build_source(source, root, size, mano_dir, seed * 100 + k, timer, config)
        results.append(result)
        if test:
            test_seqs[source] = test
    return results, test_seqs


def model_stages(root: Path, size: DemoSize, mano_dir: Path, timer: Timer, config: DemoConfig,
                 results: list[SourceResult], test_seqs: dict, out: dict) -> None:
    """Train, evaluate, and what follows from the model; each stage's outcome goes into ``out`` as it ends
    (so that the report shows what ran before a failure), a critical stage's failure is raised."""
    stores = [r.store for r in results if r.ok]
    if not stores:
        raise HopeError("no source converted; nothing to train on")
    training = out["training"] = timer.run("train", train_model, root, stores, size, mano_dir, critical=True,
                                           config=config)
    evaluation = out["evaluation"] = timer.run("evaluate", evaluate_model, training["checkpoint"], stores, size,
                                               mano_dir, root, critical=True)
    if size.pictures:
        out["pictures"] = timer.run("pictures", make_pictures, root, results, training["checkpoint"], mano_dir,
                                    training["history"], config.train.force_gradient)
    if size.predict_video and config.video_source in test_seqs:
        out["prediction"] = timer.run("hope-predict on a video", predict_on_video, root, test_seqs[config.video_source],
                                      training["checkpoint"], mano_dir, config.video_source)
    pressure_stores = [r.store for r in results if r.ok and registry.source(r.source).labels == "pressure"]
    if pressure_stores:
        out["peaks"] = timer.run("peak force per held-out track", held_out_peak_forces, training["checkpoint"],
                                 pressure_stores, mano_dir) or []
    if size.ablation:
        main = {"checkpoint": training["checkpoint"], **evaluation["pooled"]["vertexformer"]}
        out["ablation"] = run_ablation(root, stores, size, mano_dir, main, timer, config)

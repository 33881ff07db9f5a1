"""`hope-train CONFIG`: VertexFormer on HOPE stores/shards; single process or torchrun + DDP.

`train(cfg)` is the Python entry point (the demo calls it). Checkpoints are plain dicts of
tensors and JSON-like values, so `torch.load(weights_only=True)` reads them back. The run folder
(`train.out`) holds `config.yaml` (the resolved config), `metrics.csv` (training), `val_metrics.csv`
(validation), TensorBoard event files, `checkpoint_last.pt`, `checkpoint_best.pt` (best validation)
and `summary.json`. See docs/training.md.

This module is the loop; the run is built in hope_model.run (data, model, optimiser, logs), started
from the labels in hope_model.label_init, and checkpointed by hope_model.checkpoint.
"""
from __future__ import annotations

import itertools
import json
import time
from pathlib import Path
from typing import Annotated, Optional

import torch
import torch.distributed as dist
import typer

from hope_data.errors import HopeError
from hope_data.progress import progress
from hope_model.checkpoint import (
    CHECKPOINT_FORMAT,
    load_checkpoint,
    model_from_checkpoint,
    save_checkpoint,
    schema_version,
)
from hope_model.config import Config, load_config
from hope_model.data import prepare_batch
from hope_model.devices import distributed_context, resolve_device
from hope_model.label_init import contact_prior_logits, initial_scales, label_statistics
from hope_model.optim import LR_SCHEDULES, compute_loss, lr_factor, sync_unit_scale_grads
from hope_model.predictors import VertexPrior
from hope_model.run import Run, RunState, build_run
from hope_model.run_log import WANDB_MODES, RunLog, check_loggers, flat_config
from hope_model.sources import (
    MIXTURE_SETTINGS,
    build_datasets,
    check_clip_length,
    check_mano_standin,
    mixture_sources,
    source_records,
    store_sources,
)
from hope_model.units import UnitPlan, plan_units
from hope_model.validation import higher_is_better, keep_if_best, validate, validation_figure, validation_sets

# Every public name hope_model.train held before the run's parts moved to their own modules, importable
# here still for its callers (tests, the demo, benchmarks, hope-predict).
__all__ = [
    "CHECKPOINT_FORMAT", "LR_SCHEDULES", "MIXTURE_SETTINGS", "WANDB_MODES", "RunLog", "UnitPlan", "VertexPrior", "app",
    "build_datasets", "check_clip_length", "check_loggers", "check_mano_standin", "cli", "compute_loss",
    "contact_prior_logits", "distributed_context", "flat_config", "format_summary", "higher_is_better",
    "initial_scales", "label_statistics", "load_checkpoint", "lr_factor", "main", "mixture_sources",
    "model_from_checkpoint", "plan_units", "resolve_device", "save_checkpoint", "schema_version", "source_records",
    "store_sources", "sync_unit_scale_grads", "train", "validate", "validation_figure", "validation_sets",
]


def train(cfg: Config, *, datasets: list | None = None, resume: str | Path | None = None,
          val_datasets: list | None = None) -> dict:
    """Train; returns {'checkpoint', 'best_checkpoint', 'step', 'epoch', 'history', 'validation', 'summary', 'out'}.

    `datasets` (objects with an `.info` SourceInfo, e.g. InMemoryClips) replace data.stores (their
    unit_scale is data.stores[i].unit_scale when data.stores has one entry per dataset);
    `val_datasets`: (name, dataset) pairs that replace data.val_stores.
    Every check of the inputs runs before the run folder is written or a step is taken.
    """
    started = time.perf_counter()
    run, state = build_run(cfg, datasets=datasets, resume=resume, val_datasets=val_datasets)
    cfg = run.cfg
    bar = progress(total=run.total_steps, initial=state.step, disable=run.rank != 0 or not cfg.train.progress,
                   unit="step", desc="train")
    state.tick, state.tick_step = time.perf_counter(), state.step
    start_epoch = state.start[0]
    epochs = itertools.count(start_epoch) if cfg.train.max_steps is not None else range(start_epoch, cfg.train.epochs)
    for epoch in epochs:
        if state.done:
            break
        train_epoch(run, state, epoch, bar)
    bar.close()
    if state.last_validated != state.step:
        run_validation(run, state)
    save(run, state, run.out / "checkpoint_last.pt")
    return finish(run, state, started)


def epoch_batches(run: Run, epoch: int, consumed: int):
    """The batches of `epoch` after its first `consumed` (those a resumed run already trained on)."""
    data = run.data
    if data.sampler is not None:
        data.sampler.set_epoch(epoch, start=consumed * data.local_batch)
    else:
        for source in data.sources:
            source.set_epoch(epoch)
        data.loader.dataset.set_epoch(epoch)  # the StreamMixture
    batches = iter(data.loader)
    if data.sampler is None and consumed:
        # a stream cannot seek: replay the epoch's first batches (the same, for its seed and
        # epoch) without training on them, so that a resume continues where the run stopped
        for _ in itertools.islice(batches, consumed):
            pass
    return batches


def train_epoch(run: Run, state: RunState, epoch: int, bar) -> None:
    """One epoch (or its rest, on resume): step, log, save and validate as the config says."""
    tc = run.cfg.train
    consumed = state.start[1] if epoch == state.start[0] else 0
    batches = epoch_batches(run, epoch, consumed)
    batch_start = time.perf_counter()
    for batch in batches:
        consumed += 1
        losses = train_step(run, state, batch)
        state.clips_seen += tc.batch_size
        state.position = (epoch, consumed)
        bar.update(1)
        if state.step % tc.log_every == 0 or state.step == 1 or state.step == tc.max_steps:
            log_step(run, state, losses, epoch, bar)
        if tc.save_every and state.step % tc.save_every == 0:
            save(run, state, run.out / "checkpoint_last.pt")
        if tc.max_steps is not None and state.step >= tc.max_steps:
            state.done = True
        if tc.val_every and state.step % tc.val_every == 0 and not state.done:
            state.train_time += time.perf_counter() - batch_start
            run_validation(run, state)
            batch_start = state.tick = time.perf_counter()
            state.tick_step = state.step
        if state.done:
            break
    state.train_time += time.perf_counter() - batch_start
    if not state.done:
        state.position = (epoch + 1, 0)
        if not tc.val_every:
            run_validation(run, state)


def train_step(run: Run, state: RunState, batch: dict) -> dict[str, torch.Tensor]:
    """One optimiser update on `batch`; returns its losses."""
    cfg = run.cfg
    batch = prepare_batch(batch, poser=run.poser, backbone=run.backbone, device=run.device, use_pose=cfg.model.use_pose,
                          source_tokens=run.tokens)
    state.prior.update(batch, run.unit_scales(batch["source"]))
    with torch.autocast(device_type=run.device.type, dtype=torch.bfloat16, enabled=run.use_autocast):
        losses = compute_loss(run.ddp_model, batch, cfg, run.world, run.unit_scales)
    run.optimizer.zero_grad(set_to_none=True)
    losses["loss"].backward()
    sync_unit_scale_grads(run.unit_scales, run.world)
    if cfg.train.grad_clip:
        torch.nn.utils.clip_grad_norm_(run.ddp_model.parameters(), cfg.train.grad_clip)
    for group in run.optimizer.param_groups:
        group["lr"] = group["initial_lr"] * lr_factor(state.step, run.total_steps, cfg.train)
    run.optimizer.step()
    state.step += 1
    return losses


def log_step(run: Run, state: RunState, losses: dict[str, torch.Tensor], epoch: int, bar) -> None:
    """metrics.csv's row of this step (loss terms and diagnostics summed over ranks)."""
    values = torch.cat([torch.stack([losses[k].detach().double() for k in ("loss", "loss_contact", "loss_pressure")]),
                        losses["diagnostics"]])
    if run.world > 1:
        dist.all_reduce(values)  # loss terms: per-rank parts sum to the joined batch's; diagnostics: sums
    now = time.perf_counter()
    n_at = float(values[6])
    row = {
        "step": state.step, "epoch": epoch, "loss": float(values[0]), "loss_contact": float(values[1]),
        "loss_pressure": float(values[2]), "lr": run.optimizer.param_groups[0]["lr"],
        "clips_per_s": run.cfg.train.batch_size * (state.step - state.tick_step) / max(now - state.tick, 1e-9),
        "force_contact": float(values[3]) / n_at if n_at else None,
        "pressure_contact": float(values[4]) / n_at if n_at else None,
        "label_contact": float(values[5]) / n_at if n_at else None,
    }
    state.tick, state.tick_step = now, state.step
    state.history.append(row)
    if run.log is not None:
        run.log.train(row)
        bar.set_postfix(loss=f"{row['loss']:.4f}")


def run_validation(run: Run, state: RunState) -> None:
    """Validate on rank 0, keep checkpoint_best.pt; every rank takes part in the save."""
    state.last_validated = state.step
    improved = torch.zeros(1, dtype=torch.int64)
    if run.rank == 0 and run.val_sets:
        results = validate(run.model, run.val_sets, cfg=run.cfg, poser=run.poser, backbone=run.backbone,
                           device=run.device, scale_of=run.unit_record()[0])
        run.log.validation(state.step, results)
        state.validation.append({"step": state.step, "results": results})
        state.validations += 1
        draw_figure(run, state)
        if keep_if_best(state.best, state.step, results, run.cfg.train.val_metric):
            improved[0] = 1
    if run.world > 1:
        dist.broadcast(improved, 0)
    if improved.item():
        save(run, state, run.out / "checkpoint_best.pt")


def draw_figure(run: Run, state: RunState) -> None:
    """train.tb_figures_every: one validation clip's labels and prediction, every N validations."""
    every = run.cfg.train.tb_figures_every
    if not every or state.validations % every or run.poser is None or not run.val_sets:
        return
    name, dataset = run.val_sets[0]
    scale = run.unit_record()[0].get(dataset.info.name, 1.0) if dataset.info.has_pressure else 1.0
    path = validation_figure(run.model, name, dataset, run.out / "figures" / f"{name}_step{state.step:07d}.png",
                             cfg=run.cfg, poser=run.poser, backbone=run.backbone, device=run.device, scale=scale,
                             mano_dir=run.mano_dir, step=state.step)
    if path is not None:
        run.log.figure(state.step, f"val/{name}/labels_and_prediction", path)


def save(run: Run, state: RunState, path: Path) -> None:
    """A checkpoint of the run at this step (checkpoint_last.pt or checkpoint_best.pt), written by rank 0."""
    extra = run.checkpoint_extra(state.best)
    totals = state.prior.totals(run.world)  # collective: every rank takes part
    if run.rank == 0:
        save_checkpoint(
            path, model=run.ddp_model, optimizer=run.optimizer, cfg=run.cfg, step=state.step, epoch=state.position[0],
            batch_in_epoch=state.position[1], sources=run.data.records, prior={k: v.float() for k, v in totals.items()},
            unit=run.unit, extra=extra,
        )
    if run.world > 1:
        dist.barrier()


def finish(run: Run, state: RunState, started: float) -> dict:
    """summary.json and the logs' last records (rank 0); train's result."""
    ckpt_path, best_path = run.out / "checkpoint_last.pt", run.out / "checkpoint_best.pt"
    scales, how = run.unit_record()
    best, validation, history = state.best, state.validation, state.history
    summary = {
        "steps": state.step, "epochs": state.position[0], "time_s": time.perf_counter() - started,
        "train_time_s": state.train_time,
        "clips_per_s": state.clips_seen / state.train_time if state.train_time > 0 else None, "pressure_unit": run.unit,
        "force_scale": run.cfg.model.force_scale, "unit_scales": scales, "unit_reconciliation": how,
        "mano_standin": bool(run.mano_standin), "loss_normalisation": run.cfg.train.loss_normalisation,
        "best": best, "final_validation": validation[-1]["results"] if validation else None,
        "final_train": history[-1] if history else None,
        "checkpoint": str(ckpt_path), "best_checkpoint": str(best_path) if best["step"] is not None else None,
    }
    if run.log is not None:
        run.log.finish(run.cfg, state.step, summary["final_validation"], best)
        run.log.close()
        (run.out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    return {"checkpoint": str(ckpt_path), "best_checkpoint": summary["best_checkpoint"], "step": state.step,
            "epoch": state.position[0], "history": history, "validation": validation, "summary": summary,
            "out": str(run.out)}


def _fmt(value) -> str:
    """A metric for people: n/a where there was nothing to measure."""
    return "n/a" if value is None else f"{value:.4f}"


def format_summary(summary: dict) -> str:
    """The end-of-run lines hope-train prints."""
    lines = [f"trained {summary['steps']} steps in {summary['time_s']:.1f} s"
             + (f" ({summary['clips_per_s']:.1f} clips/s)" if summary.get("clips_per_s") else "")]
    best = summary.get("best") or {}
    if best.get("step") is not None:
        lines.append(f"best validation {best['metric']} = {best['value']:.4f} at step {best['step']}")
        for store, m in best["metrics"].items():
            lines.append(f"  {store}: vertex_f1 {_fmt(m.get('vertex_f1'))}, mae_all {_fmt(m.get('mae_all'))}")
    elif summary.get("final_validation"):
        metric = best.get("metric", "vertex_f1")
        lines.append(f"no best checkpoint: validation {metric} is n/a on every validation store (nothing to measure)")
    for name, rec in (summary.get("unit_reconciliation") or {}).items():
        if rec["how"] != "native":
            lines.append(f"unit scale {name}: {rec['scale']:.6g} {rec['model_unit']} per {rec['store_unit']} unit ({rec['how']})")
    if summary.get("force_scale") is not None:
        lines.append(f"force scale: {summary['force_scale']:.4g} {summary.get('pressure_unit') or ''}".rstrip())
    return "\n".join(lines)


app = typer.Typer(add_completion=False)


@app.command()
def cli(
    config: Annotated[Path, typer.Argument(help="YAML config (e.g. configs/paper.yaml).")],
    overrides: Annotated[Optional[list[str]], typer.Argument(help="section.key=value overrides, e.g. train.lr=1e-3")] = None,
    resume: Annotated[Optional[Path], typer.Option(help="Checkpoint to continue from.")] = None,
    out: Annotated[Optional[Path], typer.Option(help="Output directory (overrides train.out).")] = None,
) -> None:
    """Train VertexFormer; writes config.yaml, metrics.csv, val_metrics.csv, TensorBoard events, checkpoints
    and summary.json into train.out. Multi-GPU or multi-node: torchrun ... -m hope_model.train CONFIG
    (docs/training.md)."""
    try:
        extra = list(overrides or [])
        if out is not None:
            extra.append(f"train.out={out}")
        cfg = load_config(config, extra)
        result = train(cfg, resume=resume)
    except HopeError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    distributed = dist.is_available() and dist.is_initialized()
    if not distributed or dist.get_rank() == 0:
        typer.echo(format_summary(result["summary"]))
        typer.echo(f"checkpoint: {result['checkpoint']} (step {result['step']}); run folder {result['out']}")
    if distributed:
        dist.destroy_process_group()


def main(argv: list[str] | None = None) -> None:
    from hope_data.cli_runner import run_app

    run_app(app, argv, prog_name="hope-train")


if __name__ == "__main__":
    main()

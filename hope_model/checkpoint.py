"""Checkpoints: plain dicts of tensors and JSON-like values, so `torch.load(weights_only=True)` reads
them back. Written by hope-train (checkpoint_last.pt, checkpoint_best.pt), read by hope-eval,
hope-predict and a resumed run."""
from __future__ import annotations

import os
from pathlib import Path

import torch
from torch.nn.parallel import DistributedDataParallel

from hope_data.errors import HopeError
from hope_model.config import Config, config_from_dict
from hope_model.losses import UnitScales
from hope_model.model import VertexFormer

CHECKPOINT_FORMAT = 1


def schema_version() -> str:
    try:
        from hope_data.schema import SCHEMA_VERSION

        return SCHEMA_VERSION
    except ImportError:  # pragma: no cover - the foundation module is always there in a full checkout
        return "1.0.0"


def save_checkpoint(path: Path, *, model, optimizer, cfg: Config, step, epoch, batch_in_epoch, sources, prior, unit,
                    extra: dict | None = None):
    raw_model = model.module if isinstance(model, DistributedDataParallel) else model
    state = {
        "format": CHECKPOINT_FORMAT,
        "config": cfg.to_dict(),
        "schema_version": schema_version(),
        "sources": sources,
        "pressure_unit": unit,
        "model": raw_model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "step": step,
        "epoch": epoch,
        "batch_in_epoch": batch_in_epoch,
        "vertex_prior": prior,
        **(extra or {}),
    }
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise HopeError(f"{path}: checkpoint not found")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # an unreadable or unsafe file
        raise HopeError(f"{path}: not a HOPE checkpoint readable with weights_only=True ({type(exc).__name__})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise HopeError(f"{path}: field 'format' is not {CHECKPOINT_FORMAT}; not a HOPE checkpoint")
    return ckpt


def model_from_checkpoint(ckpt: dict, device="cpu") -> tuple[VertexFormer, Config]:
    cfg = config_from_dict(ckpt["config"], where="checkpoint config")
    model = VertexFormer(cfg.model)
    model.load_state_dict(ckpt["model"])
    return model.to(device).eval(), cfg


def resume_from_checkpoint(ckpt: dict, *, model, optimizer, unit_scales: UnitScales, cfg: Config) -> dict:
    """Load a run's model, optimiser and unit scales from `ckpt` in place; returns where it stopped:
    {"step", "epoch", "batch_in_epoch", "vertex_prior" (None in old checkpoints), "best" (None when none)}."""
    model.load_state_dict(ckpt["model"])
    optimizer.load_state_dict(ckpt["optimizer"])
    for group, lr in zip(optimizer.param_groups, [cfg.train.lr, cfg.train.unit_scale_lr or cfg.train.lr]):
        group.setdefault("initial_lr", lr)  # checkpoints from before schedules
    if "unit_scales_state" in ckpt:
        unit_scales.load_state_dict(ckpt["unit_scales_state"])
    return {"step": int(ckpt["step"]), "epoch": int(ckpt["epoch"]), "batch_in_epoch": int(ckpt["batch_in_epoch"]),
            "vertex_prior": ckpt.get("vertex_prior"), "best": ckpt.get("best")}

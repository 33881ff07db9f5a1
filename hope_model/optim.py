"""The parts of an optimisation step: the loss whose DDP-averaged gradient is the single-process one,
the learned unit scales' gradient sync, the learning-rate schedule, and AdamW over the model and the
learned unit scales."""
from __future__ import annotations

import math

import torch
import torch.distributed as dist

from hope_model.config import Config
from hope_model.losses import UnitScales, hope_loss, loss_denominators

LR_SCHEDULES = ("constant", "cosine")


def lr_factor(step: int, total_steps: int | None, tc) -> float:
    """Multiplier of train.lr for the update after `step` updates (a function of the step alone, so a
    resumed run continues the same schedule)."""
    if tc.warmup_steps and step < tc.warmup_steps:
        return (step + 1) / tc.warmup_steps
    if tc.lr_schedule == "cosine" and total_steps:
        done = min(max(step - tc.warmup_steps, 0) / max(total_steps - tc.warmup_steps, 1), 1.0)
        return 0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * done))
    return 1.0


def compute_loss(model, batch: dict, cfg: Config, world: int, unit_scales: UnitScales | None = None) -> dict[str, torch.Tensor]:
    """Loss whose DDP-averaged gradient equals the single-process gradient on the joined batch.

    Each rank divides its sums by the denominators of the joined batch (frames with a non-empty
    Omega_t for the paper's per-frame mean, labelled vertices for "pooled"), all-reduced and divided
    by the world size because DDP averages the ranks' gradients. `diagnostics` holds sums over the
    contact-labelled pressure vertices (force head output, pressure, label in kPa, count).
    """
    normaliser = loss_denominators(batch, cfg.train.loss_normalisation)
    if world > 1:
        dist.all_reduce(normaliser)
        normaliser = normaliser / world
    outputs = model(batch)
    label_scale = unit_scales(batch["source"]) if unit_scales is not None else None
    losses = hope_loss(outputs, batch, cfg.train.lambda_c, cfg.train.lambda_p, normalisation=cfg.train.loss_normalisation,
                       normaliser=normaliser, contact_pos_weight=cfg.train.contact_pos_weight, label_scale=label_scale,
                       force_gradient=cfg.train.force_gradient)
    with torch.no_grad():
        at = batch["contact"] & batch["pressure_valid"]
        label = batch["pressure"].float()
        if label_scale is not None:
            label = label * label_scale.detach().float().reshape(-1, 1, 1)
        losses["diagnostics"] = torch.stack([outputs["force"].float()[at].sum(), outputs["pressure"].float()[at].sum(),
                                             label[at].sum(), at.sum().float()]).double()
    return losses


def sync_unit_scale_grads(unit_scales: UnitScales, world: int) -> None:
    """The unit scales live outside DDP: average their gradients over ranks as DDP does the model's."""
    grad = unit_scales.log_scale.grad
    if world > 1 and grad is not None:
        dist.all_reduce(grad)
        grad /= world


def build_optimizer(cfg: Config, model, unit_scales: UnitScales) -> torch.optim.AdamW:
    """AdamW over the model and, when any is learned, the unit scales (no weight decay; train.unit_scale_lr
    or train.lr). Each group keeps its `initial_lr`, which the schedule multiplies."""
    param_groups = [{"params": list(model.parameters())}]
    if unit_scales.learned.any():
        param_groups.append({"params": [unit_scales.log_scale], "weight_decay": 0.0,
                             "lr": cfg.train.unit_scale_lr or cfg.train.lr})
    optimizer = torch.optim.AdamW(param_groups, lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
    for group in optimizer.param_groups:
        group["initial_lr"] = group["lr"]
    return optimizer

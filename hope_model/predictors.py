"""Predictors (a batch in, per-vertex contact probability and pressure out): VertexFormer's, its
pressure in another unit, and the trivial baselines, with the per-vertex training prior the prior
baseline predicts."""
from __future__ import annotations

from typing import Callable

import torch
import torch.distributed as dist

from hope_model.model import NUM_VERTICES

# predictor(batch) -> {"contact_prob": (B,T,778), "pressure": (B,T,778)}
Predictor = Callable[[dict], dict]


def model_predictor(model) -> Predictor:
    @torch.no_grad()
    def predict(batch: dict) -> dict:
        out = model(batch)
        return {"contact_prob": torch.sigmoid(out["contact_logit"]), "pressure": out["pressure"]}

    return predict


def rescaled_pressure(predict: Predictor, factor: float) -> Predictor:
    """Pressure of `predict` times `factor` (model unit -> a store's unit); contact unchanged."""
    if factor == 1.0:
        return predict

    def rescaled(batch: dict) -> dict:
        out = dict(predict(batch))
        out["pressure"] = out["pressure"] * factor
        return out

    return rescaled


def zero_predictor(batch: dict) -> dict:
    """Baseline: no contact, zero pressure everywhere."""
    shape = batch["contact"].shape
    return {"contact_prob": torch.zeros(shape), "pressure": torch.zeros(shape)}


def prior_predictor(prior: dict) -> Predictor:
    """Baseline: the training set's per-vertex contact rate and mean pressure, for every frame."""
    rate = (prior["contact"] / prior["contact_n"].clamp_min(1)).float()
    mean_p = (prior["pressure"] / prior["pressure_n"].clamp_min(1)).float()

    def predict(batch: dict) -> dict:
        shape = batch["contact"].shape
        return {"contact_prob": rate.expand(shape), "pressure": mean_p.expand(shape)}

    return predict


class VertexPrior:
    """Per-vertex training-set contact rate and mean pressure (the trivial baseline), pressure in the
    model's unit: a relative source's labels enter at its unit scale of the step they were seen at."""

    def __init__(self, base: dict | None = None):
        self.sums = {k: torch.zeros(NUM_VERTICES, dtype=torch.float64) for k in ("contact", "contact_n", "pressure", "pressure_n")}
        self.base = {k: torch.as_tensor(v, dtype=torch.float64) for k, v in (base or {}).items() if k in self.sums}

    def update(self, batch: dict, label_scale: torch.Tensor | None = None) -> None:
        cv, pv = batch["contact_valid"].reshape(-1, NUM_VERTICES), batch["pressure_valid"].reshape(-1, NUM_VERTICES)
        self.sums["contact"] += (batch["contact"].reshape(-1, NUM_VERTICES) & cv).sum(0).double().cpu()
        self.sums["contact_n"] += cv.sum(0).double().cpu()
        pressure = batch["pressure"]
        if label_scale is not None:  # (B,) model units per label unit
            pressure = pressure * label_scale.detach().reshape(-1, *([1] * (pressure.dim() - 1))).to(pressure.dtype)
        self.sums["pressure"] += (pressure.reshape(-1, NUM_VERTICES) * pv).sum(0).double().cpu()
        self.sums["pressure_n"] += pv.sum(0).double().cpu()

    def totals(self, world: int) -> dict:
        out = {}
        for k, v in self.sums.items():
            v = v.clone()
            if world > 1:
                dist.all_reduce(v)
            out[k] = v + self.base.get(k, 0)
        return out

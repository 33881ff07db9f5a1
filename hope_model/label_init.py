"""What a run starts from its training labels, once per run (a resumed run takes them from its
checkpoint): the force head's scale and each learned unit scale (median contact pressures), and
model.contact_prior (each vertex's contact log-odds)."""
from __future__ import annotations

import itertools

import numpy as np
import torch

from hope_model.config import Config
from hope_model.model import NUM_VERTICES
from hope_model.units import UnitPlan


def label_statistics(sources, max_clips: int = 32) -> list[dict]:
    """Per source, from up to `max_clips` evenly spread clips: the median pressure label over contact
    vertices, in the source's own unit (None without such labels)."""
    stats = []
    for source in sources:
        if hasattr(source, "__len__"):
            n = len(source)
            picks = (source[int(i)] for i in np.unique(np.linspace(0, n - 1, min(n, max_clips)).astype(int))) if n else ()
        else:
            picks = itertools.islice(iter(source), max_clips)
        pressures = [np.asarray(s["pressure"])[np.asarray(s["contact"], bool) & np.asarray(s["contact_valid"], bool)
                                               & np.asarray(s["pressure_valid"], bool)] for s in picks]
        values = np.concatenate(pressures) if pressures else np.zeros(0)
        stats.append({"contact_pressure_median": float(np.median(values)) if values.size else None})
    return stats


def contact_prior_logits(sources, rows: list[int], n_rows: int, pos_weight: float = 1.0,
                         max_clips: int = 1024) -> torch.Tensor:
    """model.contact_prior's start, (n_rows, 778): per row (model.sources; several stores may share
    one), each vertex's contact log-odds over the training frames of its stores, plus ln(pos_weight)
    (where the class-weighted BCE is least). A store counts every frame of its tracks; a stream (or
    another dataset) its first `max_clips` clips, each counted as a track.

    The rate of vertex v is (hits_v + m * r) / (n_v + m): its labelled frames n_v, and one track's
    worth of frames m (the mean track length) at the row's overall contact rate r, because a
    track's frames are not independent draws. A vertex the row never labels (PVDB's back of the
    hand) is never reported in contact: n_v is then every frame with a hand input, as for a labelled
    vertex that never touches, so neither starts above the other."""
    shape = (n_rows, NUM_VERTICES)
    hits, labelled = np.zeros(shape), np.zeros(shape)
    frames, tracks = np.zeros((n_rows, 1)), np.zeros((n_rows, 1))
    for source, row in zip(sources, rows):
        if hasattr(source, "contact_counts"):
            counts = source.contact_counts()
            hits[row] += counts["hits"]
            labelled[row] += counts["labelled"]
            frames[row] += counts["frames"]
            tracks[row] += counts["tracks"]
            continue
        for clip in itertools.islice(iter(source), max_clips):
            valid = np.asarray(clip["contact_valid"], bool).reshape(-1, NUM_VERTICES)
            hits[row] += (np.asarray(clip["contact"], bool).reshape(-1, NUM_VERTICES) & valid).sum(0)
            labelled[row] += valid.sum(0)
            frames[row] += np.asarray(clip["mano_valid"], bool).sum()
            tracks[row] += 1
    overall = (hits.sum(1, keepdims=True) + 0.5) / (labelled.sum(1, keepdims=True) + 1.0)
    m = np.maximum(frames / np.maximum(tracks, 1), 1.0)
    n = np.where(labelled > 0, labelled, frames)
    rate = (hits + m * overall) / (n + m)
    return torch.as_tensor(np.log(pos_weight * rate / (1.0 - rate)), dtype=torch.float32)


def initial_scales(plan: UnitPlan, stats: list[dict]) -> tuple[float, dict[int, float]]:
    """(force_scale in the model's unit, learned group -> initial model units per label unit).

    force_scale: the median contact pressure over the sources already in the model's unit (recorded
    conversions applied). A learned scale starts where the source's median contact pressure meets
    that one (an assumption that training then corrects through what the sources share).
    """
    anchored = [s["contact_pressure_median"] * plan.fixed.get(g, 1.0)
                for s, k, g in zip(stats, plan.kinds, plan.groups)
                if k in ("native", "fixed") and s["contact_pressure_median"]]
    force_scale = float(np.median(anchored)) if anchored else 1.0
    learned = {}
    for s, k, g in zip(stats, plan.kinds, plan.groups):
        if k == "learned" and g not in learned:
            median = s["contact_pressure_median"]
            learned[g] = force_scale / median if median else 1.0
    return force_scale, learned


def start_scales(cfg: Config, plan: UnitPlan, sources, ckpt: dict | None) -> dict[int, float]:
    """Set cfg.model.force_scale (from the labels, unless the config gives it; a resumed run's from its
    checkpoint) and return each learned unit-scale group's starting value."""
    learned_init: dict[int, float] = {}
    if ckpt is not None:
        cfg.model.force_scale = ckpt["config"]["model"].get("force_scale")
        recorded = ckpt.get("unit_reconciliation") or {}
        learned_init = {g: recorded[n]["initial"] for g, n in enumerate(plan.names) if "initial" in recorded.get(n, {})}
    elif cfg.model.force_scale is None or "learned" in plan.kinds:
        force_scale, learned_init = initial_scales(plan, label_statistics(sources))
        if cfg.model.force_scale is None:
            cfg.model.force_scale = force_scale
    return learned_init


def start_contact_prior(model, sources, tokens: torch.Tensor | None, pos_weight: float) -> None:
    """model.contact_prior from the training stores' contact rates (each store counts toward its
    source's row; one row without model.source_embedding)."""
    rows = tokens.tolist() if tokens is not None else [0] * len(sources)
    with torch.no_grad():
        model.contact_prior.copy_(contact_prior_logits(sources, rows, model.contact_prior.shape[0], pos_weight))

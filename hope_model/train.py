"""`hope-train CONFIG`: VertexFormer on HOPE stores/shards; single process or torchrun + DDP.

`train(cfg)` is the Python entry point (the demo calls it). Checkpoints are plain dicts of
tensors and JSON-like values, so `torch.load(weights_only=True)` reads them back. The run folder
(`train.out`) holds `config.yaml` (the resolved config), `metrics.csv` (training), `val_metrics.csv`
(validation), TensorBoard event files, `checkpoint_last.pt`, `checkpoint_best.pt` (best validation)
and `summary.json`. See docs/training.md.
"""
from __future__ import annotations

import copy
import csv
import itertools
import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import torch
import torch.distributed as dist
import typer
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import ConcatDataset, DataLoader

from hope_data.errors import HopeError
from hope_data.progress import progress
from hope_model.config import Config, StoreSource, config_from_dict, load_config
from hope_model.data import (
    HandPoser,
    MixtureSampler,
    StoreClips,
    StreamClips,
    StreamMixture,
    describe_sources,
    prepare_batch,
)
from hope_model.losses import FORCE_GRADIENTS, UnitScales, hope_loss, loss_denominators
from hope_model.model import NUM_VERTICES, VertexFormer, source_token_ids

CHECKPOINT_FORMAT = 1


def schema_version() -> str:
    try:
        from hope_data.schema import SCHEMA_VERSION

        return SCHEMA_VERSION
    except ImportError:  # pragma: no cover - the foundation module is always there in a full checkout
        return "1.0.0"


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise HopeError(f"train.device: {name!r} asked for but CUDA is not available")
    return torch.device(name)


def distributed_context() -> tuple[int, int]:
    """(rank, world size); initialises the process group when launched by torchrun."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1:
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        dist.init_process_group(backend=backend)
        if torch.cuda.is_available():
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def _mano_dir_or_none(cfg: Config):
    return cfg.data.mano_dir or os.environ.get("HOPE_MANO_DIR")


MIXTURE_SETTINGS = ("split", "format", "hand_input", "unit_scale")


def _store_key(path: str) -> str:
    return str(path) if "://" in str(path) else str(Path(path).resolve())


def mixture_sources(cfg: Config) -> list[StoreSource]:
    """The stores of data.mixture with every per-store setting the mixture records (weight, split,
    format, hand_input, unit_scale). When data.stores is not empty too, it must name the same stores
    with the same settings (the weights come from the mixture): a mixture never changes a setting the
    config gives without a word."""
    from hope_data.mixture import load_mixture

    where = f"data.mixture ({cfg.data.mixture})"
    entries = [StoreSource(path=s["path"], weight=float(s["weight"]), **{k: s[k] for k in MIXTURE_SETTINGS})
               for s in load_mixture(cfg.data.mixture)["stores"]]
    if not cfg.data.stores:
        return entries
    escape = 'or pass "data.stores=[]" to train on the mixture as it is written'
    by_key: dict[str, list[StoreSource]] = {}
    for e in entries:
        by_key.setdefault(_store_key(e.path), []).append(e)
    matched: set[int] = set()
    for i, given in enumerate(cfg.data.stores):
        candidates = by_key.get(_store_key(given.path), [])
        if not candidates:
            listing = ", ".join(e.path for e in entries)
            raise HopeError(f"data.stores[{i}]: {given.path} is not in {where}, which mixes {listing}; add it to the "
                            f"mixture (hope-convert mix ... --store {given.path}) {escape}")
        entry = next((e for e in candidates if e.split == given.split), candidates[0])
        matched.add(id(entry))
        for key in MIXTURE_SETTINGS:
            mine, theirs = getattr(given, key), getattr(entry, key)
            if mine != theirs:
                option = {"split": "--split", "format": "--format", "hand_input": "--hand-input",
                          "unit_scale": "--unit-scale"}[key]
                shown = "none" if mine is None else mine
                raise HopeError(f"data.stores[{i}]: {given.path} has {key} {mine!r} but {where} records {theirs!r}; "
                                f"re-run hope-convert mix with {option} {shown} for it {escape}")
    extra = [e.path for e in entries if id(e) not in matched]
    if extra:
        raise HopeError(f"{where}: mixes {', '.join(extra)}, which data.stores does not list; list it in data.stores "
                        f"{escape}")
    return entries


def store_sources(cfg: Config) -> list[StoreSource]:
    """The training stores: data.stores, or the stores of data.mixture with the settings it records."""
    if cfg.data.mixture:
        return mixture_sources(cfg)
    return list(cfg.data.stores)


def check_clip_length(sources, clip_len: int) -> None:
    """Say which tracks are too short before a sampler says only that no clip exists."""
    if any(len(s) > 0 for s in sources):
        return
    longest = {s.path: max((t.length for t in s.tracks), default=0) for s in sources}
    if not any(longest.values()):
        raise HopeError("data.stores: no store has a track in the split given (split: train, val, test; "
                        "see hope-convert info STORE)")
    raise HopeError(f"data.clip_len is {clip_len}, but no training track is that long (longest per store: "
                    + ", ".join(f"{p} {n}" for p, n in longest.items())
                    + f" frames): set data.clip_len={max(max(longest.values()), 1)} or lower (and data.stride), "
                    "or convert longer sequences")


def build_datasets(cfg: Config, entries: list[StoreSource] | None = None) -> list:
    """Datasets of `entries` (default: the training stores, store_sources(cfg)), one per store.

    Each store feeds the MANO input its entry's `hand_input` names ("gt" or an estimate set);
    with images, cached tokens must match model.patch_dim and share one precision.
    """
    sources = []
    decode = bool(cfg.data.backbone_weights)
    for i, src in enumerate(store_sources(cfg) if entries is None else entries):
        if src.format == "wds":
            sources.append(StreamClips(src.path, split=src.split, use_rgb=cfg.model.use_rgb, source_index=i,
                                       weight=src.weight, seed=cfg.train.seed, backbone_id=cfg.data.backbone_id,
                                       decode_if_uncached=decode, hand_input=src.hand_input))
        elif src.format == "zarr":
            sources.append(
                StoreClips(
                    src.path, clip_len=cfg.data.clip_len, stride=cfg.data.stride, split=src.split,
                    use_rgb=cfg.model.use_rgb, backbone_id=cfg.data.backbone_id,
                    decode_if_uncached=decode, source_index=i, weight=src.weight, hand_input=src.hand_input,
                    block_frames=cfg.data.block_frames, cache_mb=cfg.data.block_cache_mb,
                )
            )
        else:
            raise HopeError(f"data.stores[{i}]: field 'format' is {src.format!r}, expected 'zarr' or 'wds'")
    if not sources:
        raise HopeError("data.stores: no store given")
    if cfg.model.use_rgb:
        from hope_model.data import check_features

        check_features([s.info for s in sources], cfg.model.patch_dim)
    return sources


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


# ------------------------------------------------------------------------------------------------
# units, label statistics, stand-in hands

@dataclass
class UnitPlan:
    """How every training source's pressure labels meet the unit the model predicts."""

    model_unit: str | None
    kinds: list[str]  # per source: "native" (already the model's unit), "fixed", "learned", "none" (no pressure)
    groups: list[int]  # per source: index into names (0 = the native sources, scale 1)
    names: list[str]  # per group: the source name (names[0] = "native")
    group_kinds: list[str]  # per group: "native", "fixed" or "learned"
    fixed: dict[int, float] = field(default_factory=dict)  # group -> recorded model units per label unit


def plan_units(infos, unit_scales: list) -> UnitPlan:
    """Refuse every silent mix of units; say which store and field to change."""
    kinds, fixed_of_name, kind_of_name = [], {}, {}
    for info, spec in zip(infos, unit_scales):
        where = info.path or info.name
        if not info.has_pressure:
            kinds.append("none")
            continue
        if spec is None:
            kinds.append("native")
            continue
        if info.pressure_unit == "kPa":
            raise HopeError(f"{where}: field 'pressure_unit' is already 'kPa'; drop its unit_scale ({spec!r})")
        if spec == "learned":
            kind = "learned"
        elif isinstance(spec, (int, float)) and not isinstance(spec, bool) and math.isfinite(spec) and spec > 0:
            kind = "fixed"
            if fixed_of_name.setdefault(info.name, float(spec)) != float(spec):
                raise HopeError(f"{where}: unit_scale {spec} differs from another store of source {info.name!r} "
                                f"({fixed_of_name[info.name]})")
        else:
            raise HopeError(f"{where}: unit_scale is {spec!r}; expected null, 'learned' or a positive number (kPa per unit)")
        if kind_of_name.setdefault(info.name, kind) != kind:
            raise HopeError(f"{where}: source {info.name!r} is given both a learned and a recorded unit_scale")
        kinds.append(kind)
    native = [(i, info) for i, (info, k) in enumerate(zip(infos, kinds)) if k == "native"]
    reconciled = any(k in ("fixed", "learned") for k in kinds)
    if reconciled or any(info.pressure_unit == "kPa" for _, info in native):
        model_unit = "kPa"
        anchors = [info for _, info in native if info.pressure_unit == "kPa"] + [
            info for info, k in zip(infos, kinds) if k == "fixed"]
        for _, info in native:
            if info.pressure_unit != "kPa":
                raise HopeError(
                    f"{info.path or info.name}: field 'pressure_unit' is {info.pressure_unit!r} but the model trains in kPa "
                    "here; give this store unit_scale: learned (one learned kPa scale) or a number (kPa per unit, "
                    "a recorded conversion)")
        if "learned" in kinds and not anchors:
            raise HopeError("data.stores: a learned unit_scale needs at least one kPa store (or a recorded unit_scale) "
                            "to fix what a kPa is; none is given")
    else:
        units = sorted({str(info.pressure_unit) for _, info in native})
        if len(units) > 1:
            listing = ", ".join(f"{info.path or info.name}={info.pressure_unit}" for _, info in native)
            raise HopeError(f"data.stores: field 'pressure_unit' differs between sources ({listing}); "
                            "give the non-kPa stores a unit_scale")
        model_unit = native[0][1].pressure_unit if native else None
    names, group_kinds, groups, fixed = ["native"], ["native"], [], {}
    for info, kind in zip(infos, kinds):
        if kind in ("fixed", "learned"):
            if info.name not in names:
                names.append(info.name)
                group_kinds.append(kind)
            g = names.index(info.name)
            if kind == "fixed":
                fixed[g] = fixed_of_name[info.name]
            groups.append(g)
        else:
            groups.append(0)
    return UnitPlan(model_unit, kinds, groups, names, group_kinds, fixed)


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


def source_records(sources) -> list[dict]:
    """checkpoint['sources']: each source's SourceInfo and `mano_origin`, where its MANO input came from
    (the store's mano_origin attribute for hand_input gt, the estimate set's format otherwise)."""
    from hope_model.evaluate import mano_origin_of

    records = describe_sources([s.info for s in sources])
    for record, source in zip(records, sources):
        store = getattr(source, "store", None)
        record["mano_origin"] = mano_origin_of(store, record.get("hand_input") or "gt") if store is not None else None
    return records


def check_mano_standin(infos) -> bool:
    """True when the sources were made with the stand-in hand; a mix with real MANO is refused."""
    flags = {(i.path or i.name): bool(getattr(i, "mano_standin", False)) for i in infos}
    if len(set(flags.values())) > 1:
        standin = ", ".join(k for k, v in flags.items() if v)
        real = ", ".join(k for k, v in flags.items() if not v)
        raise HopeError(f"data.stores: field 'mano_standin' is true for {standin} and false for {real}; "
                        "a stand-in hand and MANO do not mix (convert every store with the same MANO files)")
    return any(flags.values())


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


# ------------------------------------------------------------------------------------------------
# checkpoints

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


# ------------------------------------------------------------------------------------------------
# validation and the run folder

def validation_sets(cfg: Config, training: list[StoreSource], *, with_backbone: bool) -> list[tuple[str, StoreClips]]:
    """(name, dataset) per data.val_stores entry: every frame of its split once, as hope-eval reads it."""
    train_keys = {(str(Path(e.path).resolve()), e.split) for e in training}
    out, names = [], set()
    for i, entry in enumerate(cfg.data.val_stores):
        where = f"data.val_stores[{i}]"
        if entry.format != "zarr":
            raise HopeError(f"{where}: field 'format' is {entry.format!r}; validation reads zarr stores (every frame once)")
        if (str(Path(entry.path).resolve()), entry.split) in train_keys:
            raise HopeError(f"{where}: {entry.path} split {entry.split!r} is also a training store; validate on another split")
        kwargs = {} if entry.hand_input == "gt" else {"hand_input": entry.hand_input}
        dataset = StoreClips(
            entry.path, clip_len=cfg.data.clip_len, split=entry.split, use_rgb=cfg.model.use_rgb,
            backbone_id=cfg.data.backbone_id, decode_if_uncached=with_backbone, cover_all=True, **kwargs,
        )
        if len(dataset) == 0:
            raise HopeError(f"{where}: {entry.path} has no track in split {entry.split!r}")
        name = Path(entry.path).name + (f"-{entry.split}" if entry.split else "")
        while name in names:
            name += "_"
        names.add(name)
        out.append((name, dataset))
    return out


def higher_is_better(metric: str) -> bool:
    return not metric.startswith(("mae", "rmse"))


WANDB_MODES = ("online", "offline", "disabled")


def check_loggers(cfg: Config) -> None:
    """Refuse a logger that cannot start, before anything is written: a missing tensorboard or wandb
    package (each optional), an unknown wandb mode."""
    if cfg.train.tensorboard:
        try:
            import tensorboard  # noqa: F401
        except ImportError:
            raise HopeError("train.tensorboard: the tensorboard package is not installed "
                            "(pip install tensorboard, or set train.tensorboard=false)") from None
    if cfg.train.tb_figures_every is not None and cfg.train.tb_figures_every < 1:
        raise HopeError(f"train.tb_figures_every: {cfg.train.tb_figures_every}, expected a positive number of "
                        "validations or null")
    if not cfg.train.wandb:
        return
    if cfg.train.wandb_mode is not None and cfg.train.wandb_mode not in WANDB_MODES:
        raise HopeError(f"train.wandb_mode: {cfg.train.wandb_mode!r}, expected one of {', '.join(WANDB_MODES)} or null")
    try:
        import wandb  # noqa: F401
    except ImportError:
        raise HopeError("train.wandb: the wandb package is not installed (pip install wandb, or set "
                        "train.wandb=false)") from None


def flat_config(d: dict, prefix: str = "") -> dict:
    """{"model.dim": 64, "data.stores": "[...]", ...}: the config as TensorBoard hparams take it (numbers,
    booleans and strings; lists as JSON; null as "null")."""
    out = {}
    for key, value in d.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flat_config(value, name + "."))
        elif isinstance(value, (bool, int, float, str)):
            out[name] = value
        else:
            out[name] = json.dumps(value, default=str)
    return out


def _csv_value(v):
    return "n/a" if v is None else v


class RunLog:
    """metrics.csv (training), val_metrics.csv (validation), TensorBoard events and, optionally, a Weights &
    Biases run, on rank 0. A metric with nothing to measure (None) is "n/a" in the CSV files and is not
    logged to TensorBoard or W&B."""

    TRAIN_FIELDS = ["step", "epoch", "loss", "loss_contact", "loss_pressure", "lr", "clips_per_s",
                    "force_contact", "pressure_contact", "label_contact"]
    VAL_FIELDS = ["step", "store", "vertex_f1", "vertex_precision", "vertex_recall", "frame_f1", "haco_f1",
                  "mae_all", "mae_contact", "mae_non_contact", "rmse_all", "contact_samples", "pressure_vertices_all"]

    def __init__(self, out: Path, *, append: bool, tensorboard: bool, cfg: Config | None = None):
        self.out = out
        self.files, self.writers = [], {}
        for name, fields in (("metrics.csv", self.TRAIN_FIELDS), ("val_metrics.csv", self.VAL_FIELDS)):
            path = out / name
            fresh = not (append and path.exists())
            f = open(path, "w" if fresh else "a", newline="")
            writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
            if fresh:
                writer.writeheader()
            self.files.append(f)
            self.writers[name] = (writer, f)
        self.tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                raise HopeError("train.tensorboard: the tensorboard package is not installed "
                                "(pip install tensorboard, or set train.tensorboard=false)") from None
            self.tb = SummaryWriter(log_dir=str(out))
        self.wandb = None
        if cfg is not None and cfg.train.wandb:
            self.wandb = self._start_wandb(cfg, append)

    def _start_wandb(self, cfg: Config, append: bool):
        try:
            import wandb
        except ImportError:
            raise HopeError("train.wandb: the wandb package is not installed (pip install wandb, or set "
                            "train.wandb=false)") from None
        id_file = self.out / "wandb_run_id.txt"
        run_id = id_file.read_text().strip() if append and id_file.is_file() else None
        mode = cfg.train.wandb_mode or os.environ.get("WANDB_MODE") or "online"
        run = wandb.init(project=cfg.train.wandb_project, name=cfg.train.wandb_name or self.out.resolve().name,
                         dir=str(self.out), mode=mode, config=cfg.to_dict(), id=run_id,
                         resume="allow" if run_id else None)
        if getattr(run, "id", None):
            id_file.write_text(str(run.id))
        return run

    def _row(self, name: str, row: dict) -> None:
        writer, f = self.writers[name]
        writer.writerow({k: _csv_value(v) for k, v in row.items()})
        f.flush()

    def train(self, row: dict) -> None:
        self._row("metrics.csv", row)
        values = {f"train/{key}": row[key] for key in self.TRAIN_FIELDS[2:] if row.get(key) is not None}
        if self.tb is not None:
            for key, value in values.items():
                self.tb.add_scalar(key, value, row["step"])
        if self.wandb is not None:
            self.wandb.log({**values, "epoch": row["epoch"]}, step=row["step"])

    def validation(self, step: int, results: dict[str, dict]) -> None:
        values = {}
        for store, metrics in results.items():
            self._row("val_metrics.csv", {"step": step, "store": store, **metrics})
            values.update({f"val/{store}/{key}": metrics[key] for key in self.VAL_FIELDS[2:]
                           if metrics.get(key) is not None})
        if self.tb is not None:
            for key, value in values.items():
                self.tb.add_scalar(key, value, step)
            self.tb.flush()
        if self.wandb is not None and values:
            self.wandb.log(values, step=step)

    def figure(self, step: int, tag: str, path: Path) -> None:
        """A picture written by hope_data.render (PNG) as a TensorBoard image and a W&B image."""
        if self.tb is not None:
            import cv2

            image = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if image is not None:
                self.tb.add_image(tag, image[:, :, ::-1].copy(), step, dataformats="HWC")
                self.tb.flush()
        if self.wandb is not None:
            import wandb

            self.wandb.log({tag: wandb.Image(str(path))}, step=step)

    def finish(self, cfg: Config, step: int, final: dict[str, dict] | None, best: dict) -> None:
        """The run's config as hparams with the final validation metrics (TensorBoard's HPARAMS tab:
        `hparams/<store>/<metric>`), and the same in the W&B run's summary."""
        metrics = {f"hparams/{store}/{key}": float(m[key]) for store, m in (final or {}).items()
                   for key in self.VAL_FIELDS[2:] if m.get(key) is not None}
        if best.get("value") is not None:
            metrics[f"hparams/best_{best['metric']}"] = float(best["value"])
        if self.tb is not None:
            from torch.utils.tensorboard.summary import hparams

            experiment, start, end = hparams(flat_config(cfg.to_dict()), metrics)
            writer = self.tb._get_file_writer()
            for summary in (experiment, start, end):
                writer.add_summary(summary, step)
            for key, value in metrics.items():
                self.tb.add_scalar(key, value, step)
            self.tb.flush()
        if self.wandb is not None:
            self.wandb.summary.update({k.replace("hparams/", "final/", 1): v for k, v in metrics.items()})

    def close(self) -> None:
        for f in self.files:
            f.close()
        if self.tb is not None:
            self.tb.close()
        if self.wandb is not None:
            self.wandb.finish()


def validate(model, val_sets, *, cfg: Config, poser, backbone, device, scale_of: dict[str, float]) -> dict[str, dict]:
    """hope-eval's metrics (evaluate_dataset) of `model` on each validation set, in that store's unit."""
    from hope_model.evaluate import PRESSURE_METRICS, evaluate_dataset, model_predictor, rescaled_pressure

    was_training = model.training
    model.eval()
    results = {}
    for name, dataset in val_sets:
        predict = model_predictor(model)
        scale = scale_of.get(dataset.info.name, 1.0) if dataset.info.has_pressure else 1.0
        predict = rescaled_pressure(predict, 1.0 / scale)  # model units -> the store's
        results[name] = evaluate_dataset(dataset, {"model": predict}, poser=poser, backbone=backbone, device=device,
                                         use_pose=cfg.model.use_pose, batch_size=cfg.train.val_batch_size,
                                         source_tokens=source_token_ids(cfg.model, [dataset.info.name], name))["model"]
        if not dataset.info.has_pressure:  # a contact-only store has no pressure to score: n/a, as hope-eval says
            results[name].update({k: None for k in PRESSURE_METRICS})
    model.train(was_training)
    return results


def _val_score(results: dict[str, dict], metric: str) -> float | None:
    """The mean of `metric` over the validation stores that measure it (None: n/a on every store)."""
    values = [m[metric] for m in results.values() if m.get(metric) is not None]
    return float(np.mean(values)) if values else None


def validation_figure(model, name: str, dataset, path: Path, *, cfg: Config, poser, backbone, device, scale: float,
                      mano_dir, step: int) -> Path | None:
    """label_figure of one frame of a validation set (the labelled frame with the most contact vertices in
    its first clips): labels and prediction (contact = probability >= 0.5; pressure in the store's unit)
    on the template hand. None when no frame has a contact label."""
    from hope_data.render import label_figure, template_mesh
    from hope_model.evaluate import model_predictor, rescaled_pressure

    picked = None
    for i in range(min(len(dataset), 8)):
        sample = dataset[i]
        counts = (np.asarray(sample["contact"], bool) & np.asarray(sample["contact_valid"], bool)).sum(-1)
        labelled = np.asarray(sample["contact_valid"], bool).any(-1)
        if labelled.any():
            t = int(np.argmax(np.where(labelled, counts, -1)))
            if picked is None or counts[t] > picked[2]:
                picked = (i, sample, int(counts[t]), t)
    if picked is None:
        return None
    i, sample, _, t = picked
    batch = {k: torch.as_tensor(np.asarray(v))[None] for k, v in sample.items() if isinstance(v, np.ndarray)}
    batch = prepare_batch(batch, poser=poser, backbone=backbone, device=device, use_pose=cfg.model.use_pose,
                          source_tokens=source_token_ids(cfg.model, [dataset.info.name], name))
    was_training = model.training
    model.eval()
    pred = rescaled_pressure(model_predictor(model), 1.0 / scale)(batch)
    model.train(was_training)
    prob = pred["contact_prob"][0, t].float().cpu().numpy()
    pressure = pred["pressure"][0, t].float().cpu().numpy()
    has_p = bool(dataset.info.has_pressure)
    pvalid = np.asarray(sample["pressure_valid"][t], bool)
    cvalid = np.asarray(sample["contact_valid"][t], bool)
    rows = [{"name": "label", "contact": np.asarray(sample["contact"][t], bool), "contact_valid": cvalid,
             **({"pressure": np.asarray(sample["pressure"][t], np.float64), "pressure_valid": pvalid} if has_p else {})},
            {"name": "prediction", "contact": prob >= 0.5, "contact_valid": cvalid,
             **({"pressure": pressure.astype(np.float64), "pressure_valid": pvalid} if has_p else {})}]
    verts, faces, joints = template_mesh(mano_dir, "right")
    unit = dataset.info.pressure_unit or "kPa"
    return label_figure(path, verts, faces, rows, joints=joints, pressure_unit=unit,
                        title=f"{name}: clip {i}, frame {t}, step {step}")


# ------------------------------------------------------------------------------------------------
# training

def train(cfg: Config, *, datasets: list | None = None, resume: str | Path | None = None,
          val_datasets: list | None = None) -> dict:
    """Train; returns {'checkpoint', 'best_checkpoint', 'step', 'epoch', 'history', 'validation', 'summary', 'out'}.

    `datasets` (objects with an `.info` SourceInfo, e.g. InMemoryClips) replace data.stores (their
    unit_scale is data.stores[i].unit_scale when data.stores has one entry per dataset);
    `val_datasets`: (name, dataset) pairs that replace data.val_stores.
    Every check of the inputs runs before the run folder is written or a step is taken.
    """
    started = time.perf_counter()
    cfg = copy.deepcopy(cfg)  # the resolved copy (force_scale from the data) is what the run folder records
    if cfg.data.allow_mixed_units:
        raise HopeError("data.allow_mixed_units: removed; give each non-kPa store a unit_scale ('learned' or kPa per unit)")
    if cfg.train.loss_normalisation not in ("frame", "pooled"):
        raise HopeError(f"train.loss_normalisation: {cfg.train.loss_normalisation!r}, expected 'frame' or 'pooled'")
    if cfg.train.lr_schedule not in LR_SCHEDULES:
        raise HopeError(f"train.lr_schedule: {cfg.train.lr_schedule!r}, expected one of {', '.join(LR_SCHEDULES)}")
    if cfg.train.force_gradient not in FORCE_GRADIENTS:
        raise HopeError(f"train.force_gradient: {cfg.train.force_gradient!r}, expected one of {', '.join(FORCE_GRADIENTS)}")
    check_loggers(cfg)
    rank, world = distributed_context()
    device = resolve_device(cfg.train.device)
    torch.manual_seed(cfg.train.seed)
    np.random.seed(cfg.train.seed)
    out = Path(cfg.train.out)

    entries = store_sources(cfg)
    if cfg.data.mixture:  # the run folder's config.yaml records every store and setting the mixture gave
        cfg.data.stores = copy.deepcopy(entries)
    sources = datasets if datasets is not None else build_datasets(cfg, entries)
    infos = [s.info for s in sources]
    records = source_records(sources)
    specs = [e.unit_scale for e in entries] if len(entries) == len(sources) else [None] * len(sources)
    plan = plan_units(infos, specs)
    unit = plan.model_unit
    mano_standin = check_mano_standin(infos)
    if cfg.train.batch_size % world:
        raise HopeError(f"train.batch_size: {cfg.train.batch_size} is not divisible by {world} processes")
    local_batch = cfg.train.batch_size // world
    streaming = any(isinstance(s, StreamClips) for s in sources)
    if streaming:
        if not all(isinstance(s, StreamClips) for s in sources):
            raise HopeError("data.stores: mix either zarr stores or webdataset shards, not both")
        sampler = None
        dataset = StreamMixture(sources, [i.weight for i in infos], seed=cfg.train.seed + rank)
    else:
        check_clip_length(sources, cfg.data.clip_len)
        dataset = ConcatDataset(sources)
        # given the datasets (not their lengths), the sampler orders windows by block: each track block is
        # read once per epoch (docs/data_pipeline.md)
        sampler = MixtureSampler(
            sources, [i.weight for i in infos], cfg.data.samples_per_epoch, seed=cfg.train.seed, rank=rank,
            world_size=world, batch_size=local_batch, num_workers=cfg.data.num_workers,
            shuffle_blocks=cfg.data.shuffle_blocks,
        )
    loader = DataLoader(dataset, batch_size=local_batch, sampler=sampler, num_workers=cfg.data.num_workers)

    mano_dir = _mano_dir_or_none(cfg)
    poser = HandPoser(mano_dir, device=device) if mano_dir else None
    if poser is not None:
        from hope_data.mano import load_mano_arrays, resolve_mano_dir

        mano_standin = mano_standin or load_mano_arrays(resolve_mano_dir(mano_dir), "right").is_standin
    backbone = None
    if cfg.model.use_rgb and cfg.data.backbone_weights:
        from hope_model.backbone import load_backbone

        backbone = load_backbone(cfg.data.backbone_id, cfg.data.backbone_weights, device=device)
    val_sets = val_datasets if val_datasets is not None else (
        validation_sets(cfg, entries, with_backbone=backbone is not None) if rank == 0 else [])
    for name, dataset in val_sets:
        vinfo = dataset.info
        if unit is not None and vinfo.has_pressure and vinfo.pressure_unit != unit and vinfo.name not in plan.names[1:]:
            raise HopeError(f"{vinfo.path or name}: field 'pressure_unit' is {vinfo.pressure_unit!r}, the model trains in "
                            f"{unit!r}, and no training store of source {vinfo.name!r} gives it a unit_scale (data.val_stores)")
    if not cfg.model.use_pose and poser is None:
        raise HopeError("data.mano_dir: model.use_pose=false needs MANO for the canonical template")

    ckpt = load_checkpoint(resume) if resume is not None else None
    # the force head's scale and the learned unit scales start from the labels, once per run
    learned_init: dict[int, float] = {}
    if ckpt is not None:
        cfg.model.force_scale = ckpt["config"]["model"].get("force_scale")
        recorded = ckpt.get("unit_reconciliation") or {}
        learned_init = {g: recorded[n]["initial"] for g, n in enumerate(plan.names) if "initial" in recorded.get(n, {})}
    elif cfg.model.force_scale is None or "learned" in plan.kinds:
        force_scale, learned_init = initial_scales(plan, label_statistics(sources))
        if cfg.model.force_scale is None:
            cfg.model.force_scale = force_scale
    if cfg.model.source_embedding:
        if ckpt is not None:
            cfg.model.sources = ckpt["config"]["model"].get("sources")
        elif not cfg.model.sources:
            cfg.model.sources = sorted({i.name for i in infos})
    tokens = source_token_ids(cfg.model, [i.name for i in infos], "data.stores")
    for name, dataset in val_sets:  # a validation store of a source the model has no vector for: refused now
        source_token_ids(cfg.model, [dataset.info.name], f"data.val_stores ({name})")
    model = VertexFormer(cfg.model)
    if cfg.model.contact_prior and ckpt is None:  # a resumed run has its learned prior in the checkpoint
        rows = tokens.tolist() if tokens is not None else [0] * len(sources)
        with torch.no_grad():
            model.contact_prior.copy_(contact_prior_logits(sources, rows, model.contact_prior.shape[0],
                                                           cfg.train.contact_pos_weight))
    if poser is not None:
        model.set_canonical_vertices(poser.canonical_vertices())
    model.to(device)
    values = [plan.fixed.get(g, learned_init.get(g, 1.0)) for g in range(len(plan.names))]
    unit_scales = UnitScales(plan.group_kinds, values, plan.groups).to(device)
    param_groups = [{"params": list(model.parameters())}]
    if unit_scales.learned.any():
        param_groups.append({"params": [unit_scales.log_scale], "weight_decay": 0.0,
                             "lr": cfg.train.unit_scale_lr or cfg.train.lr})
    optimizer = torch.optim.AdamW(param_groups, lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
    for group in optimizer.param_groups:
        group["initial_lr"] = group["lr"]

    step = start_epoch = skip = 0
    prior_base = None
    best = {"step": None, "metric": cfg.train.val_metric, "value": None, "metrics": None}
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        for group, lr in zip(optimizer.param_groups, [cfg.train.lr, cfg.train.unit_scale_lr or cfg.train.lr]):
            group.setdefault("initial_lr", lr)  # checkpoints from before schedules
        if "unit_scales_state" in ckpt:
            unit_scales.load_state_dict(ckpt["unit_scales_state"])
        step, start_epoch, skip = int(ckpt["step"]), int(ckpt["epoch"]), int(ckpt["batch_in_epoch"])
        prior_base = ckpt.get("vertex_prior")
        best = ckpt.get("best") or best
    prior = VertexPrior(prior_base)
    ddp_model = DistributedDataParallel(model) if world > 1 else model
    ddp_model.train()

    log = None
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        import yaml

        (out / "config.yaml").write_text(yaml.safe_dump(cfg.to_dict(), sort_keys=False))
        log = RunLog(out, append=resume is not None, tensorboard=cfg.train.tensorboard, cfg=cfg)

    def unit_record() -> tuple[dict, dict]:
        """checkpoint['unit_scales'][source] (model units per label unit) and how each was reconciled."""
        per_group = unit_scales.per_group().detach().cpu().double().tolist()
        scales, how = {}, {}
        for info, k, g in zip(infos, plan.kinds, plan.groups):
            if k == "none":
                continue
            scales[info.name] = per_group[g]
            how[info.name] = {"store_unit": info.pressure_unit, "model_unit": unit,
                              "how": {"native": "native", "fixed": "recorded", "learned": "learned"}[k],
                              "scale": per_group[g], **({"initial": values[g]} if k == "learned" else {})}
        return scales, how

    def checkpoint_extra() -> dict:
        scales, how = unit_record()
        return {"unit_scales": scales, "unit_reconciliation": how, "unit_scales_state": unit_scales.state_dict(),
                "mano_standin": bool(mano_standin), "best": best}

    use_autocast = device.type == "cuda" and cfg.train.bf16
    history: list[dict] = []
    validation: list[dict] = []
    steps_per_epoch = len(loader) if sampler is not None else None
    total_steps = cfg.train.max_steps or (steps_per_epoch * cfg.train.epochs if steps_per_epoch else None)
    bar = progress(total=total_steps, initial=step, disable=rank != 0 or not cfg.train.progress, unit="step", desc="train")
    ckpt_path, best_path = out / "checkpoint_last.pt", out / "checkpoint_best.pt"
    position = (start_epoch, skip)  # (epoch, batches of it consumed): where a resume continues
    done = cfg.train.max_steps is not None and step >= cfg.train.max_steps
    last_validated = None
    train_time, clips_seen = 0.0, 0
    validations = 0

    def draw_figure() -> None:
        """train.tb_figures_every: one validation clip's labels and prediction, every N validations."""
        every = cfg.train.tb_figures_every
        if not every or validations % every or poser is None or not val_sets:
            return
        name, dataset = val_sets[0]
        scale = unit_record()[0].get(dataset.info.name, 1.0) if dataset.info.has_pressure else 1.0
        path = validation_figure(model, name, dataset, out / "figures" / f"{name}_step{step:07d}.png", cfg=cfg,
                                 poser=poser, backbone=backbone, device=device, scale=scale, mano_dir=mano_dir,
                                 step=step)
        if path is not None:
            log.figure(step, f"val/{name}/labels_and_prediction", path)

    def run_validation() -> None:
        """Validate on rank 0, keep checkpoint_best.pt; every rank takes part in the save."""
        nonlocal last_validated, validations
        last_validated = step
        improved = torch.zeros(1, dtype=torch.int64)
        if rank == 0 and val_sets:
            results = validate(model, val_sets, cfg=cfg, poser=poser, backbone=backbone, device=device,
                               scale_of=unit_record()[0])
            log.validation(step, results)
            validation.append({"step": step, "results": results})
            validations += 1
            draw_figure()
            score = _val_score(results, cfg.train.val_metric)
            if score is not None and (best["value"] is None or (score > best["value"] if higher_is_better(cfg.train.val_metric)
                                                               else score < best["value"])):
                best.update(step=step, value=score, metrics=results)
                improved[0] = 1
        if world > 1:
            dist.broadcast(improved, 0)
        if improved.item():
            _save(best_path, ddp_model, optimizer, cfg, step, *position, records, prior, unit, rank, world, checkpoint_extra())

    tick, tick_step = time.perf_counter(), step
    epochs = itertools.count(start_epoch) if cfg.train.max_steps is not None else range(start_epoch, cfg.train.epochs)
    for epoch in epochs:
        if done:
            break
        consumed = skip if epoch == start_epoch else 0
        if sampler is not None:
            sampler.set_epoch(epoch, start=consumed * local_batch)
        else:
            for source in sources:
                source.set_epoch(epoch)
            loader.dataset.set_epoch(epoch)  # the StreamMixture
        batches = iter(loader)
        if sampler is None and consumed:
            # a stream cannot seek: replay the epoch's first batches (the same, for its seed and
            # epoch) without training on them, so that a resume continues where the run stopped
            for _ in itertools.islice(batches, consumed):
                pass
        batch_start = time.perf_counter()
        for batch in batches:
            consumed += 1
            batch = prepare_batch(batch, poser=poser, backbone=backbone, device=device, use_pose=cfg.model.use_pose,
                                  source_tokens=tokens)
            prior.update(batch, unit_scales(batch["source"]))
            with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=use_autocast):
                losses = compute_loss(ddp_model, batch, cfg, world, unit_scales)
            optimizer.zero_grad(set_to_none=True)
            losses["loss"].backward()
            sync_unit_scale_grads(unit_scales, world)
            if cfg.train.grad_clip:
                torch.nn.utils.clip_grad_norm_(ddp_model.parameters(), cfg.train.grad_clip)
            for group in optimizer.param_groups:
                group["lr"] = group["initial_lr"] * lr_factor(step, total_steps, cfg.train)
            optimizer.step()
            step += 1
            clips_seen += cfg.train.batch_size
            position = (epoch, consumed)
            bar.update(1)
            if step % cfg.train.log_every == 0 or step == 1 or step == cfg.train.max_steps:
                values_ = torch.cat([torch.stack([losses[k].detach().double() for k in ("loss", "loss_contact", "loss_pressure")]),
                                     losses["diagnostics"]])
                if world > 1:
                    dist.all_reduce(values_)  # loss terms: per-rank parts sum to the joined batch's; diagnostics: sums
                now = time.perf_counter()
                n_at = float(values_[6])
                row = {
                    "step": step, "epoch": epoch, "loss": float(values_[0]), "loss_contact": float(values_[1]),
                    "loss_pressure": float(values_[2]), "lr": optimizer.param_groups[0]["lr"],
                    "clips_per_s": cfg.train.batch_size * (step - tick_step) / max(now - tick, 1e-9),
                    "force_contact": float(values_[3]) / n_at if n_at else None,
                    "pressure_contact": float(values_[4]) / n_at if n_at else None,
                    "label_contact": float(values_[5]) / n_at if n_at else None,
                }
                tick, tick_step = now, step
                history.append(row)
                if log is not None:
                    log.train(row)
                    bar.set_postfix(loss=f"{row['loss']:.4f}")
            if cfg.train.save_every and step % cfg.train.save_every == 0:
                _save(ckpt_path, ddp_model, optimizer, cfg, step, *position, records, prior, unit, rank, world, checkpoint_extra())
            if cfg.train.max_steps is not None and step >= cfg.train.max_steps:
                done = True
            if cfg.train.val_every and step % cfg.train.val_every == 0 and not done:
                train_time += time.perf_counter() - batch_start
                run_validation()
                batch_start = tick = time.perf_counter()
                tick_step = step
            if done:
                break
        train_time += time.perf_counter() - batch_start
        if not done:
            position = (epoch + 1, 0)
            if not cfg.train.val_every:
                run_validation()
    bar.close()
    if last_validated != step:
        run_validation()
    _save(ckpt_path, ddp_model, optimizer, cfg, step, *position, records, prior, unit, rank, world, checkpoint_extra())
    scales, how = unit_record()
    summary = {
        "steps": step, "epochs": position[0], "time_s": time.perf_counter() - started, "train_time_s": train_time,
        "clips_per_s": clips_seen / train_time if train_time > 0 else None, "pressure_unit": unit,
        "force_scale": cfg.model.force_scale, "unit_scales": scales, "unit_reconciliation": how,
        "mano_standin": bool(mano_standin), "loss_normalisation": cfg.train.loss_normalisation,
        "best": best, "final_validation": validation[-1]["results"] if validation else None,
        "final_train": history[-1] if history else None,
        "checkpoint": str(ckpt_path), "best_checkpoint": str(best_path) if best["step"] is not None else None,
    }
    if log is not None:
        log.finish(cfg, step, summary["final_validation"], best)
        log.close()
        (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    return {"checkpoint": str(ckpt_path), "best_checkpoint": summary["best_checkpoint"], "step": step,
            "epoch": position[0], "history": history, "validation": validation, "summary": summary, "out": str(out)}


def _save(path, model, optimizer, cfg, step, epoch, batch_in_epoch, records, prior, unit, rank, world, extra=None):
    totals = prior.totals(world)  # collective: every rank takes part
    if rank == 0:
        save_checkpoint(
            path, model=model, optimizer=optimizer, cfg=cfg, step=step, epoch=epoch, batch_in_epoch=batch_in_epoch,
            sources=records, prior={k: v.float() for k, v in totals.items()}, unit=unit, extra=extra,
        )
    if world > 1:
        dist.barrier()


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

"""Building a training run from its config: the checks that run before anything is written, the
training data and its loader, the hand and image inputs, the validation sets, the model (started from
the labels, or from the checkpoint a run resumes), the optimiser and the run folder's logs.

`build_run` returns the parts that stay fixed (Run) and the state the loop changes (RunState)."""
from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import ConcatDataset, DataLoader

from hope_data.errors import HopeError
from hope_model.checkpoint import load_checkpoint, resume_from_checkpoint
from hope_model.config import Config, StoreSource
from hope_model.data import HandPoser, MixtureSampler, StreamClips, StreamMixture
from hope_model.devices import distributed_context, resolve_device
from hope_model.label_init import start_contact_prior, start_scales
from hope_model.losses import FORCE_GRADIENTS, UnitScales
from hope_model.model import VertexFormer, source_token_ids
from hope_model.optim import LR_SCHEDULES, build_optimizer
from hope_model.predictors import VertexPrior
from hope_model.run_log import RunLog, check_loggers
from hope_model.sources import (
    build_datasets,
    check_clip_length,
    check_mano_standin,
    mano_dir_or_none,
    source_records,
    store_sources,
)
from hope_model.units import UnitPlan, plan_units, unit_record
from hope_model.validation import validation_sets


def check_train_options(cfg: Config) -> None:
    """Refuse a removed or unknown training option, and a logger that cannot start."""
    if cfg.data.allow_mixed_units:
        raise HopeError("data.allow_mixed_units: removed; give each non-kPa store a unit_scale ('learned' or kPa per unit)")
    if cfg.train.loss_normalisation not in ("frame", "pooled"):
        raise HopeError(f"train.loss_normalisation: {cfg.train.loss_normalisation!r}, expected 'frame' or 'pooled'")
    if cfg.train.lr_schedule not in LR_SCHEDULES:
        raise HopeError(f"train.lr_schedule: {cfg.train.lr_schedule!r}, expected one of {', '.join(LR_SCHEDULES)}")
    if cfg.train.force_gradient not in FORCE_GRADIENTS:
        raise HopeError(f"train.force_gradient: {cfg.train.force_gradient!r}, expected one of {', '.join(FORCE_GRADIENTS)}")
    check_loggers(cfg)


# ------------------------------------------------------------------------------------------------
# the training data

@dataclass
class TrainingData:
    """The training stores as datasets, how their pressure units meet the model's, and the loader."""

    entries: list[StoreSource]  # the training stores as configured (data.stores, or data.mixture's)
    sources: list  # one dataset per store
    infos: list  # each dataset's SourceInfo
    records: list[dict]  # checkpoint['sources']
    plan: UnitPlan
    mano_standin: bool  # the stores were made with the stand-in hand
    local_batch: int  # clips per batch on this process
    loader: DataLoader
    sampler: MixtureSampler | None  # None for shards, which are streamed and cannot seek


def training_loader(cfg: Config, sources, rank: int, world: int,
                    local_batch: int) -> tuple[DataLoader, MixtureSampler | None]:
    """A StreamMixture over shards, or a MixtureSampler over zarr stores (never both)."""
    infos = [s.info for s in sources]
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
    return DataLoader(dataset, batch_size=local_batch, sampler=sampler, num_workers=cfg.data.num_workers), sampler


def build_training_data(cfg: Config, datasets: list | None, rank: int, world: int) -> TrainingData:
    """The training stores (or `datasets`, which replace them), their unit plan and the loader."""
    entries = store_sources(cfg)
    if cfg.data.mixture:  # the run folder's config.yaml records every store and setting the mixture gave
        cfg.data.stores = copy.deepcopy(entries)
    sources = datasets if datasets is not None else build_datasets(cfg, entries)
    infos = [s.info for s in sources]
    records = source_records(sources)
    specs = [e.unit_scale for e in entries] if len(entries) == len(sources) else [None] * len(sources)
    plan = plan_units(infos, specs)
    mano_standin = check_mano_standin(infos)
    if cfg.train.batch_size % world:
        raise HopeError(f"train.batch_size: {cfg.train.batch_size} is not divisible by {world} processes")
    local_batch = cfg.train.batch_size // world
    loader, sampler = training_loader(cfg, sources, rank, world, local_batch)
    return TrainingData(entries=entries, sources=sources, infos=infos, records=records, plan=plan,
                        mano_standin=mano_standin, local_batch=local_batch, loader=loader, sampler=sampler)


# ------------------------------------------------------------------------------------------------
# the inputs beside the stores: hand, image backbone, validation

def hand_is_standin(mano_dir) -> bool:
    """Whether the MANO files in `mano_dir` are the generated stand-in hand."""
    from hope_data.mano import load_mano_arrays, resolve_mano_dir

    return load_mano_arrays(resolve_mano_dir(mano_dir), "right").is_standin


def training_backbone(cfg: Config, device):
    """The image backbone that decodes frames without cached tokens (model.use_rgb with
    data.backbone_weights), else None."""
    if not (cfg.model.use_rgb and cfg.data.backbone_weights):
        return None
    from hope_model.backbone import load_backbone

    return load_backbone(cfg.data.backbone_id, cfg.data.backbone_weights, device=device)


def check_validation_units(val_sets, plan: UnitPlan) -> None:
    """A validation store is scored in its own unit: refused when no training store gives it a scale."""
    unit = plan.model_unit
    for name, dataset in val_sets:
        vinfo = dataset.info
        if unit is not None and vinfo.has_pressure and vinfo.pressure_unit != unit and vinfo.name not in plan.names[1:]:
            raise HopeError(f"{vinfo.path or name}: field 'pressure_unit' is {vinfo.pressure_unit!r}, the model trains in "
                            f"{unit!r}, and no training store of source {vinfo.name!r} gives it a unit_scale (data.val_stores)")


# ------------------------------------------------------------------------------------------------
# the model, its optimiser and the loop's starting state

def source_tokens(cfg: Config, infos, val_sets, ckpt: dict | None) -> torch.Tensor | None:
    """The training stores' source ids (None without model.source_embedding), after setting model.sources
    (a resumed run's from its checkpoint; else the training sources unless the config lists them). A
    validation store of a source the model has no vector for is refused now."""
    if cfg.model.source_embedding:
        if ckpt is not None:
            cfg.model.sources = ckpt["config"]["model"].get("sources")
        elif not cfg.model.sources:
            cfg.model.sources = sorted({i.name for i in infos})
    tokens = source_token_ids(cfg.model, [i.name for i in infos], "data.stores")
    for name, dataset in val_sets:
        source_token_ids(cfg.model, [dataset.info.name], f"data.val_stores ({name})")
    return tokens


def build_model(cfg: Config, sources, tokens, poser: HandPoser | None, ckpt: dict | None, device) -> VertexFormer:
    model = VertexFormer(cfg.model)
    if cfg.model.contact_prior and ckpt is None:  # a resumed run has its learned prior in the checkpoint
        start_contact_prior(model, sources, tokens, cfg.train.contact_pos_weight)
    if poser is not None:
        model.set_canonical_vertices(poser.canonical_vertices())
    return model.to(device)


@dataclass
class RunState:
    """What the training loop changes."""

    best: dict  # the best validation: {"step", "metric", "value", "metrics"}
    prior: VertexPrior  # the per-vertex training prior, summed over the batches trained on
    step: int = 0
    start: tuple[int, int] = (0, 0)  # (epoch, batches of it consumed) where this run starts
    position: tuple[int, int] = (0, 0)  # (epoch, batches of it consumed): where a resume continues
    done: bool = False  # train.max_steps reached
    history: list[dict] = field(default_factory=list)  # metrics.csv's rows
    validation: list[dict] = field(default_factory=list)  # {"step", "results"} per validation
    validations: int = 0
    last_validated: int | None = None
    train_time: float = 0.0  # seconds spent training (validation excluded)
    clips_seen: int = 0
    tick: float = 0.0  # time and step of the last logged row (clips_per_s)
    tick_step: int = 0


def start_state(cfg: Config, ckpt: dict | None, *, model, optimizer, unit_scales: UnitScales) -> RunState:
    """Step 0, or where the checkpoint of a resumed run stopped (its model, optimiser and unit scales loaded)."""
    best = {"step": None, "metric": cfg.train.val_metric, "value": None, "metrics": None}
    if ckpt is None:
        state = RunState(best=best, prior=VertexPrior(None))
    else:
        stopped = resume_from_checkpoint(ckpt, model=model, optimizer=optimizer, unit_scales=unit_scales, cfg=cfg)
        start = (stopped["epoch"], stopped["batch_in_epoch"])
        state = RunState(best=stopped["best"] or best, prior=VertexPrior(stopped["vertex_prior"]),
                         step=stopped["step"], start=start, position=start)
    state.done = cfg.train.max_steps is not None and state.step >= cfg.train.max_steps
    return state


# ------------------------------------------------------------------------------------------------
# the run

@dataclass
class Run:
    """What a training run is built from; fixed once built (the model's and the optimiser's tensors train)."""

    cfg: Config  # the resolved copy the run folder records
    rank: int
    world: int
    device: torch.device
    out: Path
    data: TrainingData
    mano_dir: str | None
    poser: HandPoser | None
    backbone: object
    val_sets: list  # (name, dataset), on rank 0
    mano_standin: bool
    tokens: torch.Tensor | None  # the training stores' source ids
    model: VertexFormer
    ddp_model: torch.nn.Module  # the model, wrapped in DistributedDataParallel when world > 1
    unit_scales: UnitScales
    initial_unit_scales: list[float]  # per unit-scale group
    optimizer: torch.optim.Optimizer
    log: RunLog | None  # rank 0 only
    total_steps: int | None  # the lr schedule's length (None: a stream without train.max_steps)

    @property
    def unit(self) -> str | None:
        return self.data.plan.model_unit

    @property
    def use_autocast(self) -> bool:
        return self.device.type == "cuda" and self.cfg.train.bf16

    def unit_record(self) -> tuple[dict, dict]:
        """checkpoint['unit_scales'][source] (model units per label unit) and how each was reconciled."""
        return unit_record(self.data.plan, self.data.infos, self.unit_scales, self.initial_unit_scales)

    def checkpoint_extra(self, best: dict) -> dict:
        """What a checkpoint holds beside the model, optimiser and position: the unit scales and their
        record, the stand-in flag and the best validation so far."""
        scales, how = self.unit_record()
        return {"unit_scales": scales, "unit_reconciliation": how, "unit_scales_state": self.unit_scales.state_dict(),
                "mano_standin": bool(self.mano_standin), "best": best}


def open_run_folder(cfg: Config, out: Path, rank: int, *, resumed: bool) -> RunLog | None:
    """On rank 0: config.yaml (the resolved config) and the logs (appended to by a resumed run)."""
    if rank != 0:
        return None
    out.mkdir(parents=True, exist_ok=True)
    import yaml

    (out / "config.yaml").write_text(yaml.safe_dump(cfg.to_dict(), sort_keys=False))
    return RunLog(out, append=resumed, tensorboard=cfg.train.tensorboard, cfg=cfg)


def build_run(cfg: Config, *, datasets: list | None = None, resume: str | Path | None = None,
              val_datasets: list | None = None) -> tuple[Run, RunState]:
    """The run of `cfg` (arguments as train's). Every check of the inputs runs before the run folder is
    written."""
    cfg = copy.deepcopy(cfg)  # the resolved copy (force_scale from the data) is what the run folder records
    check_train_options(cfg)
    rank, world = distributed_context()
    device = resolve_device(cfg.train.device)
    torch.manual_seed(cfg.train.seed)
    np.random.seed(cfg.train.seed)
    data = build_training_data(cfg, datasets, rank, world)
    mano_dir = mano_dir_or_none(cfg)
    poser = HandPoser(mano_dir, device=device) if mano_dir else None
    mano_standin = data.mano_standin or (poser is not None and hand_is_standin(mano_dir))
    backbone = training_backbone(cfg, device)
    val_sets = val_datasets if val_datasets is not None else (
        validation_sets(cfg, data.entries, with_backbone=backbone is not None) if rank == 0 else [])
    check_validation_units(val_sets, data.plan)
    if not cfg.model.use_pose and poser is None:
        raise HopeError("data.mano_dir: model.use_pose=false needs MANO for the canonical template")

    ckpt = load_checkpoint(resume) if resume is not None else None
    # the force head's scale and the learned unit scales start from the labels, once per run
    learned_init = start_scales(cfg, data.plan, data.sources, ckpt)
    tokens = source_tokens(cfg, data.infos, val_sets, ckpt)
    model = build_model(cfg, data.sources, tokens, poser, ckpt, device)
    plan = data.plan
    initial = [plan.fixed.get(g, learned_init.get(g, 1.0)) for g in range(len(plan.names))]
    unit_scales = UnitScales(plan.group_kinds, initial, plan.groups).to(device)
    optimizer = build_optimizer(cfg, model, unit_scales)
    state = start_state(cfg, ckpt, model=model, optimizer=optimizer, unit_scales=unit_scales)
    ddp_model = DistributedDataParallel(model) if world > 1 else model
    ddp_model.train()

    out = Path(cfg.train.out)
    log = open_run_folder(cfg, out, rank, resumed=resume is not None)
    steps_per_epoch = len(data.loader) if data.sampler is not None else None
    total_steps = cfg.train.max_steps or (steps_per_epoch * cfg.train.epochs if steps_per_epoch else None)
    run = Run(cfg=cfg, rank=rank, world=world, device=device, out=out, data=data, mano_dir=mano_dir, poser=poser,
              backbone=backbone, val_sets=val_sets, mano_standin=mano_standin, tokens=tokens, model=model,
              ddp_model=ddp_model, unit_scales=unit_scales, initial_unit_scales=initial, optimizer=optimizer, log=log,
              total_steps=total_steps)
    return run, state

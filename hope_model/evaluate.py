"""`hope-eval CHECKPOINT STORE... --out DIR`: the paper's metrics, baselines and Table 5a noise.

Every frame of the chosen split is scored exactly once (see data.cover_windows). Metrics are in
the store's own pressure unit; a store whose unit differs from the checkpoint's is refused.
Robustness noise is applied to the MANO inputs before posing: translation and rotations get a
perturbation of exactly the stated magnitude in a uniformly random direction, independently per
frame (orientation composed in the camera frame, each of the 15 joints in its parent frame);
shape gets Gaussian noise with the stated standard deviation per beta, fixed over the clip.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Callable, Optional

import numpy as np
import torch
import typer
from scipy.spatial.transform import Rotation
from torch.utils.data import DataLoader

from hope_data.errors import HopeError
from hope_model.data import HandPoser, StoreClips, length_grouped_batches, prepare_batch
from hope_model.model import source_token_ids
from hope_data.metrics import ContactPressureMetrics, PadMapIoU
from hope_model.train import load_checkpoint, model_from_checkpoint, resolve_device

ROBUSTNESS_LEVELS = {
    "translation_mm": (10, 20, 50, 100),
    "orientation_deg": (5, 10, 20, 40),
    "joint_pose_deg": (2, 5, 10, 20),
    "shape_std": (0.5, 1, 2),
}
TABLE_COLUMNS = (
    "frame_f1", "frame_precision", "frame_recall", "vertex_f1", "vertex_precision", "vertex_recall",
    "haco_f1", "haco_precision", "haco_recall", "mae_all", "rmse_all", "mae_contact", "mae_non_contact",
    "pad_contact_iou", "pad_volumetric_iou",
)

# predictor(batch) -> {"contact_prob": (B,T,778), "pressure": (B,T,778)}
Predictor = Callable[[dict], dict]
# pad_projector(batch, per-vertex pressure (B,T,778) numpy) -> pad maps (B,T,H,W) numpy
PadProjector = Callable[[dict, np.ndarray], np.ndarray]
# pad_truth(batch) -> the measured pad maps (B,T,H,W) of the batch's frames
PadTruth = Callable[[dict], np.ndarray]


def _random_unit(shape, rng) -> np.ndarray:
    v = rng.normal(size=(*shape, 3))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _rotate(axis_angle: np.ndarray, degrees: float, rng) -> np.ndarray:
    """Compose each rotation with a rotation of exactly `degrees` about a random axis."""
    flat = axis_angle.reshape(-1, 3).astype(np.float64)
    noise = Rotation.from_rotvec(_random_unit(flat.shape[:1], rng) * np.deg2rad(degrees))
    return (noise * Rotation.from_rotvec(flat)).as_rotvec().reshape(axis_angle.shape).astype(np.float32)


def perturb(batch: dict, kind: str, level: float, rng: np.random.Generator) -> dict:
    """Table 5a test-time noise on the MANO inputs of a CPU batch (returns a new dict)."""
    out = dict(batch)
    if kind == "translation_mm":
        t = batch["transl"].numpy()
        out["transl"] = torch.from_numpy((t + _random_unit(t.shape[:-1], rng) * level / 1000.0).astype(np.float32))
    elif kind == "orientation_deg":
        out["global_orient"] = torch.from_numpy(_rotate(batch["global_orient"].numpy(), level, rng))
    elif kind == "joint_pose_deg":
        pose = batch["hand_pose"].numpy()
        out["hand_pose"] = torch.from_numpy(_rotate(pose.reshape(*pose.shape[:-1], 15, 3), level, rng).reshape(pose.shape))
    elif kind == "shape_std":
        b = batch["betas"].numpy()
        noise = rng.normal(scale=level, size=(b.shape[0], 1, b.shape[2]))  # one shape error per clip
        out["betas"] = torch.from_numpy((b + noise).astype(np.float32))
    else:
        raise ValueError(f"unknown noise kind {kind!r}")
    return out


def model_predictor(model) -> Predictor:
    @torch.no_grad()
    def predict(batch: dict) -> dict:
        out = model(batch)
        return {"contact_prob": torch.sigmoid(out["contact_logit"]), "pressure": out["pressure"]}

    return predict


def _weight_free(backbone_id: str) -> bool:
    from hope_model.backbone import BACKBONES

    return bool(BACKBONES.get(backbone_id, {}).get("standin"))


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


class Scorer:
    """One predictor's metrics over a pass. The frames scored are `frame_mask`; the ground-truth
    validity is `label_contact_valid` / `label_pressure_valid` when the batch carries them (labels
    whatever the hand input), else `contact_valid` / `pressure_valid`. A labelled frame whose hand
    input is missing (`mano_valid` false: no estimate) has no prediction: it scores as predicting
    no contact and zero pressure instead of being dropped (HACO's rule: every sample counts)."""

    def __init__(self, pad_projector: PadProjector | None, pad_truth: PadTruth | None = None):
        self.contact = ContactPressureMetrics()
        self.pad = PadMapIoU() if pad_projector is not None else None
        self.pad_projector, self.pad_truth = pad_projector, pad_truth
        self.frames_without_input = 0

    def update(self, pred: dict, batch: dict) -> None:
        frames = batch["frame_mask"].cpu().numpy().astype(bool)
        keep = frames[..., None]
        has_input = batch["mano_valid"].cpu().numpy().astype(bool)[..., None]
        prob = np.where(has_input, pred["contact_prob"].float().cpu().numpy(), 0.0)
        pressure = np.where(has_input, pred["pressure"].float().cpu().numpy(), 0.0)
        cvalid = batch.get("label_contact_valid", batch["contact_valid"]).cpu().numpy() & keep
        pvalid = batch.get("label_pressure_valid", batch["pressure_valid"]).cpu().numpy() & keep
        self.frames_without_input += int((frames & ~has_input[..., 0] & cvalid.any(-1)).sum())
        gt_p = batch["pressure"].cpu().numpy()
        self.contact.update(prob, pressure, batch["contact"].cpu().numpy(), cvalid, gt_p, pvalid, samples=frames)
        if self.pad is not None:
            pred_maps = self.pad_projector(batch, np.where(pvalid, pressure, 0.0))
            # PressureVision's protocol: against the measured map; re-projected labels only where a caller
            # has no measured map (then reconstruction error cancels: a test hook, not the protocol)
            gt_maps = self.pad_truth(batch) if self.pad_truth is not None else \
                self.pad_projector(batch, np.where(pvalid, gt_p, 0.0))
            frames = batch["frame_mask"].cpu().numpy()
            self.pad.update(pred_maps[frames], gt_maps[frames])

    def compute(self) -> dict:
        out = self.contact.compute()
        out["frames_without_input"] = self.frames_without_input
        if self.pad is not None:
            out.update(self.pad.compute())
        return out


def evaluate_dataset(
    dataset,
    predictors: dict[str, Predictor],
    *,
    poser: HandPoser | None,
    backbone=None,
    device="cpu",
    use_pose: bool = True,
    batch_size: int = 8,
    noise: tuple[str, float] | None = None,
    pad_projector: PadProjector | None = None,
    pad_truth: PadTruth | None = None,
    seed: int = 0,
    progress_desc: str | None = None,
    source_tokens=None,
) -> dict[str, dict]:
    """One pass over `dataset`, scoring every predictor on the same (optionally noised) batches.

    `progress_desc`: show progress (a bar on a terminal, plain lines in a log) under that name."""
    from hope_data.progress import progress

    lengths = [w[2] for w in dataset.windows] if hasattr(dataset, "windows") else [len(s["mano_valid"]) for s in dataset]
    batches = length_grouped_batches(lengths, batch_size)
    loader = DataLoader(dataset, batch_sampler=batches)
    rng = np.random.default_rng(seed)
    scorers = {name: Scorer(pad_projector, pad_truth) for name in predictors}
    for batch in progress(loader, total=len(batches), desc=progress_desc or "", unit="batch",
                          disable=progress_desc is None):
        if noise is not None:
            batch = perturb(batch, noise[0], noise[1], rng)
        batch = prepare_batch(batch, poser=poser, backbone=backbone, device=device, use_pose=use_pose,
                              source_tokens=source_tokens)
        for name, predict in predictors.items():
            scorers[name].update(predict(batch), batch)
    return {name: s.compute() for name, s in scorers.items()}


PRESSURE_METRICS = ("mae_all", "rmse_all", "mae_contact", "rmse_contact", "mae_non_contact", "rmse_non_contact",
                    "pressure_vertices_all", "pressure_vertices_contact", "pressure_vertices_non_contact")

# What each reported number means; printed with every report so a reader can compare it with a paper.
PROTOCOL = (
    "Every frame of the chosen split is scored exactly once (non-overlapping T-frame windows; a track's tail "
    "window is shifted back and only its new frames count).",
    "vertex_precision/recall/f1: pooled over every contact-labelled (frame, vertex); contact = probability >= 0.5.",
    "n/a (null in metrics.json) means nothing to measure, never a score: precision where nothing is predicted in "
    "contact, recall and F1 where nothing is labelled in contact (F1 is 0 where labelled contact is all missed), "
    "mae/rmse over an empty set of pressure labels (contact-only sources, or no contact vertex for mae_contact).",
    "frame_precision/recall/f1: one decision per contact-labelled frame: is any vertex in contact.",
    "haco_precision/recall/f1 (C-Pre/C-Rec/C-F1): HACO's per-sample values (None -> 0) averaged over every "
    "scored frame, frames without a hand or without a labelled vertex included (they score 0); n/a when no "
    "scored frame has labelled contact.",
    "MANO input: where the hand parameters fed to the model came from (the store's mano_origin, e.g. "
    "ground_truth, hawor, keypoint_fit; or the attached estimate set's format), not whether they are ground truth.",
    "mae/rmse: pooled over the pressure-labelled vertices (Omega^p) in the store's unit, all / contact / "
    "non-contact by the contact label; n/a for contact-only sources.",
    "pad_contact_iou / pad_volumetric_iou (PVDB): PressureVision's pooled pixel IoUs of the predicted pressure "
    "projected onto the pad against the measured pad map, contact = > 1 kPa.",
    "A labelled frame whose hand input is missing (no estimate) counts as predicting no contact and zero "
    "pressure (frames_without_input counts them); labels are always the store's ground truth.",
)


def mano_origin_of(store, hand_input: str = "gt") -> str:
    """Where a store's MANO input came from: for hand_input "gt" the store's `mano_origin` attribute
    ("ground_truth", "hawor", "keypoint_fit", ...: PVDB's own MANO is an estimate, never ground truth);
    for an attached estimate set, the format it was attached from (e.g. "hawor", "hope")."""
    if hand_input == "gt":
        return str(store.attrs.get("mano_origin") or "unknown")
    manifests = store.manifest.get("parts", [store.manifest])
    formats = {str(((m.get("estimates") or {}).get(hand_input) or {}).get("format") or hand_input) for m in manifests}
    return "+".join(sorted(formats))


def mano_input_label(entry: dict) -> str:
    """What a report prints for a store's MANO input: its origin, and the estimate set's name where that
    differs (e.g. "hawor", "ground_truth", "hope (estimates/mine)"). Old results without an origin: the
    hand input as recorded."""
    hand_input = entry.get("hand_input") or "gt"
    origin = entry.get("mano_origin")
    if not origin:
        return hand_input
    return origin if hand_input in ("gt", origin) else f"{origin} (estimates/{hand_input})"


def checkpoint_hand_inputs(ckpt: dict) -> dict[str, str]:
    """{source name: hand input} the checkpoint was trained with (recorded per source)."""
    out: dict[str, str] = {}
    for info in ckpt.get("sources", []):
        out.setdefault(str(info.get("name")), str(info.get("hand_input") or "gt"))
    return out


def _store_source_name(store_path) -> str:
    from hope_data.store import open_store

    return str(open_store(store_path).attrs.get("source"))


PREDICTIONS_LAYOUT = (
    "A predictions file is one .npz per store (`hope-eval --predictions FILE STORE`): `pressure` float (N, 778) in "
    "the store's pressure unit and `contact_prob` float (N, 778) in [0, 1] (or `contact` bool (N, 778)), row i for "
    "the store's frame i (N = the store's frame count; frame i is `frames.zarr` row i, tracks in the store's order); "
    "or the same arrays for a subset of frames with `frame` int (M,) giving each row's store frame. A frame without "
    "a row, or a row with NaN, counts as predicting no contact and zero pressure (HACO's rule: every sample counts). "
    "`pressure` may be left out for a contact-only method (pressure n/a)."
)


def predictions_predictor(path: str | Path, store) -> tuple[Predictor, bool]:
    """(predictor over StoreClips batches, whether the file has pressure) for a predictions .npz (PREDICTIONS_LAYOUT).

    Every labelled frame of the chosen split is scored, whether or not the store holds a hand input for it."""
    path = Path(path)
    try:
        data = dict(np.load(path, allow_pickle=False))
    except (OSError, ValueError) as e:
        raise HopeError(f"{path}: not a readable .npz ({type(e).__name__})") from None
    n = int(store.num_frames)
    if "contact_prob" in data:
        prob = np.asarray(data["contact_prob"], dtype=np.float32)
    elif "contact" in data:
        prob = np.asarray(data["contact"]).astype(np.float32)
    else:
        raise HopeError(f"{path}: field 'contact_prob' (or 'contact') missing")
    has_pressure = "pressure" in data
    pressure = np.asarray(data["pressure"], dtype=np.float32) if has_pressure else np.zeros_like(prob)
    rows = np.asarray(data["frame"], dtype=np.int64) if "frame" in data else np.arange(len(prob))
    for name, a in (("contact_prob", prob), ("pressure", pressure)):
        if a.ndim != 2 or a.shape[1] != 778 or len(a) != len(rows):
            raise HopeError(f"{path}: field '{name}' has shape {a.shape}, expected ({len(rows)}, 778)")
    if "frame" not in data and len(prob) != n:
        raise HopeError(f"{path}: {len(prob)} rows but the store has {n} frames; give 'frame' for a subset")
    if len(rows) and (rows.min() < 0 or rows.max() >= n):
        raise HopeError(f"{path}: field 'frame' holds indices outside the store's {n} frames")
    full_p, full_c = np.zeros((n, 778), np.float32), np.zeros((n, 778), np.float32)
    ok = np.isfinite(prob).all(1) & np.isfinite(pressure).all(1)
    full_c[rows[ok]], full_p[rows[ok]] = np.clip(prob[ok], 0.0, 1.0), pressure[ok]
    starts = np.array([t.start for t in store.tracks], dtype=np.int64)

    def predict(batch: dict) -> dict:
        ti = batch["track_index"].cpu().numpy().reshape(-1)
        cs = batch["clip_start"].cpu().numpy().reshape(-1)
        t = batch["contact"].shape[1]
        frames = starts[ti][:, None] + cs[:, None] + np.arange(t)[None, :]
        batch["mano_valid"] = torch.ones_like(batch["mano_valid"])  # a method's own inputs: every frame counts
        return {"contact_prob": torch.from_numpy(full_c[frames]), "pressure": torch.from_numpy(full_p[frames])}

    return predict, has_pressure


def evaluate_predictions(files: list[str | Path], stores: list[str | Path], *, split: str | None = "test",
                         batch_size: int = 8, clip_len: int = 10, method: str = "predictions",
                         baselines: bool = True) -> dict:
    """Score prediction files (one per store, PREDICTIONS_LAYOUT) with hope-eval's protocol: same windows,
    same metrics, same report. No model, hand or backbone is needed."""
    from hope_data.store import open_store

    if len(files) != len(stores):
        raise HopeError(f"--predictions: {len(files)} file(s) for {len(stores)} store(s); give one per store, in order")
    results = {"checkpoint": f"predictions: {', '.join(str(f) for f in files)}", "checkpoint_step": 0, "split": split,
               "model": {}, "trained_on": [], "mano_standin": False, "backbone": {"id": None, "standin": False},
               "protocol": list(PROTOCOL) + [PREDICTIONS_LAYOUT], "stores": [], "method": method}
    for file, spec in zip(files, stores):
        store_path, store_split = parse_store_spec(spec, split)
        dataset = StoreClips(store_path, clip_len=clip_len, split=store_split, use_rgb=False, cover_all=True,
                             hand_input="gt")
        if len(dataset) == 0:
            raise HopeError(f"{store_path}: no track in split {store_split!r}")
        info = dataset.info
        predict, file_pressure = predictions_predictor(file, open_store(store_path))
        predictors = {method: predict}
        if baselines:
            predictors["baseline_zero"] = zero_predictor
        scores = evaluate_dataset(dataset, predictors, poser=None, use_pose=False, batch_size=batch_size)
        pressure_scored = info.has_pressure and file_pressure
        if not pressure_scored:
            for metrics in scores.values():
                metrics.update({k: None for k in PRESSURE_METRICS})
        results["stores"].append({
            "store": str(store_path), "source": info.name, "split": store_split,
            "pressure_unit": info.pressure_unit if info.has_pressure else None, "has_pressure": info.has_pressure,
            "pressure_scoring": "the file's values, in the store's unit" if pressure_scored else None,
            "hand_input": "gt", "mano_origin": "the method's own", "clips": len(dataset), "results": scores,
            "mano_standin": bool(info.mano_standin), "notes": [f"predictions from {file}"]})
    return results


def parse_store_spec(spec, default_split: str | None) -> tuple[Path, str | None]:
    """`PATH` or `PATH@SPLIT` (a per-store split: ARCTIC has no released test subject, so `stores/arctic@val`);
    `@all` scores every track. Returns (path, split or None for all)."""
    text = str(spec)
    if "@" in text and not Path(text).exists():
        path, _, split = text.rpartition("@")
        if not path or not split or "/" in split:
            raise HopeError(f"{text}: expected STORE or STORE@SPLIT (e.g. stores/arctic@val)")
        return Path(path), None if split == "all" else split
    return Path(text), default_split


def evaluate_checkpoint(
    checkpoint: str | Path,
    stores: list[str | Path],
    *,
    split: str | None = "test",
    mano_dir=None,
    device: str = "auto",
    batch_size: int | None = None,
    robustness: bool = False,
    baselines: bool = True,
    pad_projector: PadProjector | None = None,
    backbone_weights: str | None = None,
    hand_input: str | None = None,
    progress: bool = False,
    allow_unscaled: bool = True,
) -> dict:
    """Metrics per store: model, baselines (zero, per-vertex prior) and, optionally, the robustness sweep.

    `hand_input`: "gt" or an estimate-set name for every store; None takes, per store, the input the
    checkpoint was trained with for that source (ground truth where it had none).
    `device`: "auto" (CUDA when available, as training), "cpu", "cuda" or "cuda:N"."""
    try:
        device = resolve_device(str(device))
    except HopeError:
        raise HopeError(f"--device: {device!r} asked for but CUDA is not available (use auto or cpu)") from None
    ckpt = load_checkpoint(checkpoint)
    model, cfg = model_from_checkpoint(ckpt, device=device)
    batch_size = batch_size or cfg.train.val_batch_size  # the batches validation used: identical numbers
    poser = HandPoser(mano_dir or cfg.data.mano_dir, device=device) if (cfg.model.use_pose or robustness) else None
    backbone = None
    weights = backbone_weights or cfg.data.backbone_weights
    if cfg.model.use_rgb and (weights or _weight_free(cfg.data.backbone_id)):
        from hope_model.backbone import load_backbone

        backbone = load_backbone(cfg.data.backbone_id, weights, device=device)
    trained_inputs = checkpoint_hand_inputs(ckpt)
    results = {"checkpoint": str(checkpoint), "checkpoint_step": int(ckpt["step"]), "split": split,
               "model": {k: cfg.model.__dict__[k] for k in ("use_rgb", "use_pose", "use_temporal", "use_global_transform")},
               "trained_on": [{"name": s.get("name"), "path": s.get("path"), "weight": s.get("weight"),
                               "hand_input": s.get("hand_input") or trained_inputs.get(str(s.get("name")), "gt"),
                               "mano_origin": s.get("mano_origin")}
                              for s in ckpt.get("sources", [])],
               "mano_standin": bool(ckpt.get("mano_standin", False)),
               "backbone": {"id": cfg.data.backbone_id if cfg.model.use_rgb else None,
                            "standin": any(bool(s.get("backbone_standin")) for s in ckpt.get("sources", []))},
               "protocol": list(PROTOCOL), "stores": []}
    for spec in stores:
        store_path, store_split = parse_store_spec(spec, split)
        chosen = hand_input or trained_inputs.get(_store_source_name(store_path), "gt")
        dataset = StoreClips(
            store_path, clip_len=cfg.data.clip_len, split=store_split, use_rgb=cfg.model.use_rgb,
            backbone_id=cfg.data.backbone_id, decode_if_uncached=backbone is not None, cover_all=True,
            hand_input=chosen, block_frames=cfg.data.block_frames, cache_mb=cfg.data.block_cache_mb,
        )
        info = dataset.info
        to_store_unit, notes = 1.0, []
        pressure_scored, pressure_scoring = info.has_pressure, "native"
        if info.has_pressure and ckpt.get("pressure_unit") and info.pressure_unit != ckpt["pressure_unit"]:
            scale = (ckpt.get("unit_scales") or {}).get(info.name)
            if scale:
                # predictions are in the model's unit: scored in the store's through the scale training recorded
                to_store_unit = 1.0 / float(scale)
                how = (ckpt.get("unit_reconciliation") or {}).get(info.name, {}).get("how", "recorded")
                pressure_scoring = f"{how} scale"
                notes.append(f"pressure scored in the store's unit {info.pressure_unit!r}: predictions divided by the "
                             f"checkpoint's {how} scale {float(scale):.6g} {ckpt['pressure_unit']} per {info.pressure_unit}")
            elif not allow_unscaled:
                raise HopeError(f"{store_path}: field 'pressure_unit' is {info.pressure_unit!r}, the checkpoint predicts "
                                f"{ckpt['pressure_unit']!r} and has no unit scale for source {info.name!r}")
            else:  # a model that never met this source's unit: contact is scored, pressure is n/a (never a guess)
                pressure_scored, pressure_scoring = False, "not scored (no unit scale)"
                notes.append(f"pressure not scored: the store is {info.pressure_unit!r}, the checkpoint predicts "
                             f"{ckpt['pressure_unit']!r} and recorded no scale for source {info.name!r} (it did not "
                             "train on it); contact is scored")
        if len(dataset) == 0:
            raise HopeError(f"{store_path}: no track in split {store_split!r}")
        predictors = {"vertexformer": rescaled_pressure(model_predictor(model), to_store_unit)}
        if baselines:
            predictors["baseline_zero"] = zero_predictor
            if ckpt.get("vertex_prior"):
                predictors["baseline_prior"] = rescaled_pressure(prior_predictor(ckpt["vertex_prior"]), to_store_unit)
        projector, truth = pad_projector, None
        if projector is None and dataset.store.attrs.get("source") == "pvdb":
            from hope_data.pad import PAD_ARRAY, pad_ground_truth
            from hope_data.pad import pad_projector as pvdb_pad_projector

            if dataset.store.has_group(PAD_ARRAY):
                projector = pvdb_pad_projector(dataset.store, mano_dir or cfg.data.mano_dir)
                truth = pad_ground_truth(dataset.store)
                ceiling = dataset.store.manifest.get("pvdb", {}).get("pad_roundtrip_ceiling")
                if ceiling is not None:
                    notes.append(f"pad IoU ceiling of this store (its labels projected back through its hands): {ceiling}")
            else:
                notes.append(f"no measured pad maps ('{PAD_ARRAY}'): pad IoUs not scored; convert the store again")
        common = dict(poser=poser, backbone=backbone, device=device, use_pose=cfg.model.use_pose,
                      batch_size=batch_size, pad_projector=projector, pad_truth=truth,
                      source_tokens=source_token_ids(cfg.model, [info.name], str(store_path)))
        where = f"eval {info.name}"
        scores = evaluate_dataset(dataset, predictors, progress_desc=where if progress else None, **common)
        if not pressure_scored:  # a contact-only source has no pressure to score: n/a, not 0
            for metrics in scores.values():
                metrics.update({k: None for k in PRESSURE_METRICS})
        entry = {"store": str(store_path), "source": info.name, "split": store_split,
                 "pressure_unit": info.pressure_unit if info.has_pressure else None,
                 "has_pressure": info.has_pressure, "pressure_scoring": pressure_scoring if info.has_pressure else None,
                 "hand_input": chosen,
                 "mano_origin": mano_origin_of(dataset.store, chosen), "clips": len(dataset), "results": scores,
                 "mano_standin": bool(info.mano_standin), "notes": notes}
        if robustness:
            entry["robustness"] = {}
            for kind, levels in ROBUSTNESS_LEVELS.items():
                entry["robustness"][kind] = {}
                for level in levels:
                    m = evaluate_dataset(dataset, {"vertexformer": predictors["vertexformer"]}, noise=(kind, float(level)),
                                         progress_desc=f"{where} {kind}={level}" if progress else None, **common)
                    if not pressure_scored:
                        m["vertexformer"].update({k: None for k in PRESSURE_METRICS})
                    entry["robustness"][kind][str(level)] = m["vertexformer"]
        results["stores"].append(entry)
    return results


def _fmt(value) -> str:
    return "n/a" if value is None else f"{value:.4f}" if isinstance(value, float) else str(value)


def _unit(entry: dict) -> str:
    return entry["pressure_unit"] if entry.get("has_pressure", True) and entry.get("pressure_unit") else "contact only"


def _table(header: list[str], rows: list[list]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + [
        "| " + " | ".join(_fmt(v) for v in row) + " |" for row in rows]


def _src(entry: dict, results: dict) -> str:
    """A store's source name, with its split where it differs from the run's (ARCTIC: val)."""
    split = entry.get("split", results.get("split"))
    return entry["source"] if split == results.get("split") else f"{entry['source']} ({split or 'all'} split)"


def paper_tables(results: dict, compare: list[dict] | None = None) -> str:
    """The paper's table layouts: Table 1 (contact), Table 2 (pressure, PVDB pad IoUs), HACO's
    C-Pre/C-Rec/C-F1 (MOW's protocol), Tables 3/4 (one row per run: training data and inputs;
    `compare` adds other runs' results) and Table 5a (robustness), from one evaluation."""
    stores = results["stores"]
    L = [f"# HOPE tables for `{results['checkpoint']}` (step {results['checkpoint_step']}, split {results.get('split')})", ""]
    L += _standin_lines(results)
    L += ["Protocol of every number:", ""] + [f"- {line}" for line in results.get("protocol", PROTOCOL)] + [""]
    L += ["## Table 1 — contact estimation", ""]
    L += _table(["source", "MANO input", "method", "frame P", "frame R", "frame F1", "vertex P", "vertex R", "vertex F1"],
                [[_src(e, results), mano_input_label(e), name] + [m.get(f"{lvl}_{k}") for lvl in ("frame", "vertex")
                                                                   for k in ("precision", "recall", "f1")]
                 for e in stores for name, m in e["results"].items()]) + [""]
    L += ["## Table 2 — pressure estimation", ""]
    rows = []
    for e in stores:
        if not e.get("has_pressure", True):
            continue
        for name, m in e["results"].items():
            rows.append([_src(e, results), _unit(e), mano_input_label(e), name, m.get("mae_all"), m.get("rmse_all"),
                         m.get("mae_contact"), m.get("mae_non_contact"), m.get("pad_contact_iou"), m.get("pad_volumetric_iou")])
    L += (_table(["source", "unit", "MANO input", "method", "MAE", "RMSE", "MAE contact", "MAE non-contact",
                  "pad contact IoU", "pad volumetric IoU"], rows) if rows else ["No pressure-labelled store was scored."]) + [""]
    L += ["## HACO metrics (MOW protocol: per-sample C-Pre / C-Rec / C-F1)", ""]
    L += _table(["source", "MANO input", "method", "C-Pre", "C-Rec", "C-F1", "samples", "without input"],
                [[_src(e, results), mano_input_label(e), name, m.get("haco_precision"), m.get("haco_recall"),
                  m.get("haco_f1"), m.get("contact_samples"), m.get("frames_without_input")]
                 for e in stores for name, m in e["results"].items()]) + [""]
    runs = [results] + list(compare or [])
    sources = sorted({e["source"] for r in runs for e in r["stores"]})
    L += ["## Tables 3 and 4 — training data and input modality (one row per run)", ""]
    header = ["run", "trained on", "MANO", "image", "temporal"] + [f"{s} vertex F1" for s in sources] + \
        [f"{s} MAE" for s in sources]
    rows = []
    for r in runs:
        per = {e["source"]: e["results"].get("vertexformer", {}) for e in r["stores"]}
        model = r.get("model", {})
        trained = ", ".join(f"{t['name']}({mano_input_label(t)})" for t in r.get("trained_on", [])) or "?"
        rows.append([f"`{r['checkpoint']}`", trained, model.get("use_pose"), model.get("use_rgb"), model.get("use_temporal")]
                    + [per.get(s, {}).get("vertex_f1") for s in sources] + [per.get(s, {}).get("mae_all") for s in sources])
    L += _table(header, rows) + [""]
    swept = [e for e in stores if "robustness" in e]
    L += ["## Table 5a — robustness to hand-input noise (test-time, VertexFormer)", ""]
    if swept:
        rows = []
        for kind, levels in ROBUSTNESS_LEVELS.items():
            for level in levels:
                row = [kind, level]
                for e in swept:
                    m = e["robustness"][kind][str(level)]
                    row += [m.get("vertex_f1"), m.get("mae_all")]
                rows.append(row)
        clean = ["none", 0] + [v for e in swept for v in (e["results"]["vertexformer"].get("vertex_f1"),
                                                          e["results"]["vertexformer"].get("mae_all"))]
        L += _table(["noise", "level"] + [f"{e['source']} {k}" for e in swept for k in ("vertex F1", "MAE")], [clean] + rows)
    else:
        L += ["Not run (pass `--robustness` to hope-eval: 15 extra passes over the data)."]
    return "\n".join(L) + "\n"


def _standin_lines(results: dict) -> list[str]:
    out = []
    if results.get("mano_standin") or any(e.get("mano_standin") for e in results.get("stores", [])):
        out.append("**Made with the generated STAND-IN hand, not MANO**: numbers do not transfer to MANO.")
    if (results.get("backbone") or {}).get("standin"):
        out.append(f"**Image features from the weight-free stand-in backbone `{results['backbone']['id']}`, not DINOv3.**")
    return out + [""] if out else []


def _mano_input_detail(entry: dict) -> str:
    hand_input = entry.get("hand_input") or "gt"
    if not entry.get("mano_origin"):
        return hand_input
    where = "the store's own mano_*" if hand_input == "gt" else f"estimates/{hand_input}"
    return f"{entry['mano_origin']} ({where})"


def markdown_report(results: dict) -> str:
    lines = [f"# HOPE evaluation of `{results['checkpoint']}` (step {results['checkpoint_step']})", ""]
    lines += _standin_lines(results)
    if results.get("protocol"):
        lines += ["Protocol:", ""] + [f"- {line}" for line in results["protocol"]] + [""]
    for entry in results["stores"]:
        cols = [c for c in TABLE_COLUMNS if any(c in r for r in entry["results"].values())]
        lines += [f"## {entry['source']} — `{entry['store']}` (pressure unit: {_unit(entry)}, MANO input: "
                  f"{_mano_input_detail(entry)}, clips: {entry['clips']})", ""]
        lines += ["| predictor | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
        for name, metrics in entry["results"].items():
            lines.append(f"| {name} | " + " | ".join(_fmt(metrics.get(c)) for c in cols) + " |")
        lines += [""] + [f"Note: {n}" for n in entry.get("notes", [])] if entry.get("notes") else []
        if "robustness" in entry:
            lines += ["", "Robustness (Table 5a protocol, test-time input noise):", ""]
            lines += ["| noise | level | " + " | ".join(cols) + " |", "|---" * (len(cols) + 2) + "|"]
            for kind, levels in entry["robustness"].items():
                for level, metrics in levels.items():
                    lines.append(f"| {kind} | {level} | " + " | ".join(_fmt(metrics.get(c)) for c in cols) + " |")
        lines.append("")
    return "\n".join(lines)


def write_report(results: dict, out: str | Path, compare: list[dict] | None = None) -> tuple[Path, Path]:
    """metrics.json, metrics.md (every metric per store) and tables.md (the paper's layouts)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    json_path, md_path = out / "metrics.json", out / "metrics.md"
    json_path.write_text(json.dumps(results, indent=2))
    md_path.write_text(markdown_report(results))
    (out / "tables.md").write_text(paper_tables(results, compare))
    return json_path, md_path


def read_results(path: str | Path) -> dict:
    """A metrics.json that hope-eval wrote (for --compare)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise HopeError(f"{path}: not a hope-eval metrics.json ({type(e).__name__})") from None
    if not isinstance(data, dict) or not isinstance(data.get("stores"), list) or "checkpoint" not in data:
        raise HopeError(f"{path}: field 'stores' missing: not a hope-eval metrics.json")
    return data


app = typer.Typer(add_completion=False)


@app.command()
def cli(
    checkpoint: Annotated[Path, typer.Argument(help="Checkpoint written by hope-train.")],
    stores: Annotated[list[Path], typer.Argument(help="One or more HOPE stores to score.")],
    out: Annotated[Path, typer.Option(help="Directory for metrics.json and metrics.md.")] = Path("eval_out"),
    split: Annotated[str, typer.Option(help="Track split to score ('all' for every track).")] = "test",
    mano_dir: Annotated[Optional[Path], typer.Option(help="MANO directory (else the config's, else HOPE_MANO_DIR).")] = None,
    device: Annotated[str, typer.Option(help="auto (CUDA when available, as hope-train's train.device), cpu, cuda "
                                        "or cuda:N.")] = "auto",
    batch_size: Annotated[Optional[int], typer.Option(help="Clips per batch (default: the checkpoint's "
                                                      "train.val_batch_size).")] = None,
    robustness: Annotated[bool, typer.Option(help="Also run the Table 5a noise sweep (15 extra passes).")] = False,
    baselines: Annotated[bool, typer.Option(help="Also score the all-zero and per-vertex-prior baselines.")] = True,
    hand_input: Annotated[Optional[str], typer.Option(help="MANO input for every store: 'gt' or an estimate set "
                                                      "(estimates/NAME); default: what the checkpoint trained with "
                                                      "for that source, else gt.")] = None,
    compare: Annotated[Optional[list[Path]], typer.Option(help="Another run's metrics.json: adds its row to "
                                                          "tables.md's Tables 3/4 (repeatable).")] = None,
    progress: Annotated[bool, typer.Option(help="Show progress.")] = True,
    predictions: Annotated[Optional[list[Path]], typer.Option(help="Score a method's predictions instead of "
                                                              "CHECKPOINT (pass '-' as CHECKPOINT): one .npz per "
                                                              "STORE, in order (layout: docs/training.md).")] = None,
) -> None:
    """Score CHECKPOINT on each STORE: contact F1/P/R (frame, vertex, HACO), pressure MAE/RMSE, pad IoUs.

    Writes OUT/metrics.json, OUT/metrics.md and OUT/tables.md (the paper's table layouts)."""
    try:
        others = [read_results(p) for p in compare or []]
        if predictions:
            results = evaluate_predictions(predictions, stores, split=None if split == "all" else split,
                                           batch_size=batch_size or 8, baselines=baselines)
        else:
            results = evaluate_checkpoint(
                checkpoint, stores, split=None if split == "all" else split, mano_dir=mano_dir, device=device,
                batch_size=batch_size, robustness=robustness, baselines=baselines, hand_input=hand_input,
                progress=progress,
            )
        json_path, md_path = write_report(results, out, others)
    except HopeError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    typer.echo(md_path.read_text())
    typer.echo(f"wrote {json_path}, {md_path} and {md_path.parent / 'tables.md'}")


def main(argv: list[str] | None = None) -> None:
    from hope_data.cli_runner import run_app

    run_app(app, argv, prog_name="hope-eval")


if __name__ == "__main__":
    main()

"""One pass over a dataset scoring predictors on the same batches: the paper's metrics per predictor
(contact F1/P/R, pressure MAE/RMSE, PVDB pad IoUs) and Table 5a's test-time noise on the MANO inputs.

Robustness noise is applied to the MANO inputs before posing: translation and rotations get a
perturbation of exactly the stated magnitude in a uniformly random direction, independently per
frame (orientation composed in the camera frame, each of the 15 joints in its parent frame);
shape gets Gaussian noise with the stated standard deviation per beta, fixed over the clip.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch
from scipy.spatial.transform import Rotation
from torch.utils.data import DataLoader

from hope_data.metrics import ContactPressureMetrics, PadMapIoU
from hope_model.data import HandPoser, length_grouped_batches, prepare_batch
from hope_model.predictors import Predictor

ROBUSTNESS_LEVELS = {
    "translation_mm": (10, 20, 50, 100),
    "orientation_deg": (5, 10, 20, 40),
    "joint_pose_deg": (2, 5, 10, 20),
    "shape_std": (0.5, 1, 2),
}
# pressure metrics: n/a (None) for a store without pressure labels
PRESSURE_METRICS = ("mae_all", "rmse_all", "mae_contact", "rmse_contact", "mae_non_contact", "rmse_non_contact",
                    "pressure_vertices_all", "pressure_vertices_contact", "pressure_vertices_non_contact")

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

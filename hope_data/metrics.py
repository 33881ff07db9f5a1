"""The paper's metrics as streaming accumulators over (frame, vertex) arrays.

Convention: a number with nothing to measure is None ("n/a" in tables, null in JSON, empty in CSV),
never a plausible 0.0. Precision is None when nothing was predicted in contact, recall and F1 when
nothing is labelled in contact (with labelled contact, F1 is 0 when none of it is found);
mae/rmse are None over an empty set of pressure labels. HACO's per-sample means keep HACO's own
rule (an undefined per-sample value counts 0) and are None only when no scored sample has any
labelled contact. The accompanying counts show how large each set was.

Which frames count (the protocol each number follows, also printed by hope-eval):
- vertex_*: pooled counts over every contact-labelled (frame, vertex) of the scored frames.
- frame_*: one decision per frame that has at least one contact-labelled vertex (any vertex in
  contact, predicted vs labelled).
- haco_*: HACO's C-Pre/C-Rec/C-F1 (`compute_contact_metrics` + `test.py`): per-sample values,
  None -> 0, averaged over EVERY scored sample (frame), including frames without a hand or
  without any labelled vertex, which count 0 (they are not dropped).
- mae_*/rmse_*: pooled over the pressure-labelled (frame, vertex) entries (Omega^p), split by
  the contact label.
"""
from __future__ import annotations

import numpy as np


def _ratio(num: float, den: float) -> float | None:
    """num / den, or None where the denominator is empty (nothing to measure)."""
    return float(num) / float(den) if den > 0 else None


def precision_recall_f1(tp: float, fp: float, fn: float) -> dict[str, float | None]:
    """Pooled scores; None where undefined: precision without a predicted positive, recall and F1
    without a labelled positive. With labelled positives and none found, F1 is 0 (a miss, not n/a)."""
    p, r = _ratio(tp, tp + fp), _ratio(tp, tp + fn)
    if r is None:
        f1 = None
    elif p is None or p + r == 0:
        f1 = 0.0
    else:
        f1 = 2 * p * r / (p + r)
    return {"precision": p, "recall": r, "f1": f1}


def haco_sample_prf(gt: np.ndarray, pred: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Per-sample precision, recall, F1 as HACO's compute_contact_metrics (None -> 0): (S, 3)."""
    gt, pred = gt & valid, pred & valid
    tp = (gt & pred).sum(-1).astype(np.float64)
    n_pred, n_gt = pred.sum(-1), gt.sum(-1)
    p = np.divide(tp, n_pred, out=np.zeros_like(tp), where=n_pred > 0)
    r = np.divide(tp, n_gt, out=np.zeros_like(tp), where=n_gt > 0)
    defined = (n_pred > 0) & (n_gt > 0) & (p + r > 0)
    f1 = np.divide(2 * p * r, p + r, out=np.zeros_like(tp), where=defined)
    return np.stack([p, r, f1], axis=-1)


class ContactPressureMetrics:
    """Frame-level, pooled vertex-level and HACO per-sample contact scores; pressure MAE/RMSE.

    update() takes (F, 778) arrays (any leading shape is flattened to frames): predicted contact
    probability and pressure, ground-truth contact/pressure and their validity masks, and
    `samples` (F,): the frames HACO's mean runs over (default: every frame given). A frame
    counts for the frame-level score only when it has at least one contact-valid vertex; for
    HACO every sample counts, one without any valid vertex as (0, 0, 0).
    """

    def __init__(self, threshold: float = 0.5):
        self.threshold = threshold
        self.frame_counts = np.zeros(3)  # tp, fp, fn
        self.vertex_counts = np.zeros(3)
        self.haco_sum = np.zeros(3)
        self.haco_samples = 0
        self.haco_positives = 0  # labelled contact vertices over the HACO samples
        self.frames_labelled = 0
        # pressure: [all, contact, non_contact] x (count, abs sum, sq sum)
        self.pressure = np.zeros((3, 3))

    def update(self, prob, pressure_pred, contact, contact_valid, pressure, pressure_valid, samples=None) -> None:
        v = np.shape(prob)[-1]
        prob = np.asarray(prob, dtype=np.float64).reshape(-1, v)
        pressure_pred = np.asarray(pressure_pred, dtype=np.float64).reshape(-1, v)
        contact = np.asarray(contact, dtype=bool).reshape(-1, v)
        cvalid = np.asarray(contact_valid, dtype=bool).reshape(-1, v)
        pressure = np.asarray(pressure, dtype=np.float64).reshape(-1, v)
        pvalid = np.asarray(pressure_valid, dtype=bool).reshape(-1, v)

        pred = (prob >= self.threshold) & cvalid
        gt = contact & cvalid
        self.vertex_counts += [(pred & gt).sum(), (pred & ~gt).sum(), (~pred & gt).sum()]
        labelled = cvalid.any(-1)
        frame_pred, frame_gt = pred.any(-1)[labelled], gt.any(-1)[labelled]
        self.frames_labelled += int(labelled.sum())
        self.frame_counts += [
            (frame_pred & frame_gt).sum(), (frame_pred & ~frame_gt).sum(), (~frame_pred & frame_gt).sum()
        ]
        samples = np.ones(len(prob), bool) if samples is None else np.asarray(samples, dtype=bool).reshape(-1)
        # HACO: every sample counts; one without a hand or without labelled vertices scores 0
        self.haco_sum += haco_sample_prf(gt[samples], pred[samples], cvalid[samples]).sum(0)
        self.haco_samples += int(samples.sum())
        self.haco_positives += int(gt[samples].sum())

        err = pressure_pred - pressure
        for row, mask in enumerate((pvalid, pvalid & contact, pvalid & ~contact)):
            e = err[mask]
            self.pressure[row] += [e.size, np.abs(e).sum(), (e * e).sum()]

    def compute(self) -> dict[str, float | None]:
        out: dict[str, float | None] = {}
        for name, counts in (("frame", self.frame_counts), ("vertex", self.vertex_counts)):
            for key, value in precision_recall_f1(*counts).items():
                out[f"{name}_{key}"] = value
        if self.haco_samples and self.haco_positives:
            haco = self.haco_sum / self.haco_samples
            out.update(haco_precision=float(haco[0]), haco_recall=float(haco[1]), haco_f1=float(haco[2]))
        else:  # no labelled contact in any sample: HACO's mean would be 0 whatever was predicted
            out.update(haco_precision=None, haco_recall=None, haco_f1=None)
        out["contact_samples"] = self.haco_samples
        out["contact_frames_labelled"] = self.frames_labelled
        for row, name in enumerate(("all", "contact", "non_contact")):
            n, abs_sum, sq_sum = self.pressure[row]
            out[f"mae_{name}"] = _ratio(abs_sum, n)
            out[f"rmse_{name}"] = float(np.sqrt(sq_sum / n)) if n > 0 else None
            out[f"pressure_vertices_{name}"] = int(n)
        return out


def pad_map_terms(pred_maps, gt_maps, contact_threshold: float = 1.0) -> np.ndarray:
    """The sums PressureVision's evaluator pools, per map: (..., 4) = contact intersection, contact
    union (pixels > threshold kPa, strict), sum of min(pred, gt), sum of max(pred, gt)."""
    pred = np.asarray(pred_maps, dtype=np.float64)
    gt = np.asarray(gt_maps, dtype=np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"pad maps differ in shape: {pred.shape} vs {gt.shape}")
    pc, gc = pred > contact_threshold, gt > contact_threshold
    axes = (-2, -1)
    return np.stack([(pc & gc).sum(axes), (pc | gc).sum(axes), np.minimum(pred, gt).sum(axes),
                     np.maximum(pred, gt).sum(axes)], axis=-1).astype(np.float64)


class PadMapIoU:
    """PressureVision's pooled pixel contact IoU (> threshold kPa, strict) and volumetric IoU.

    Both are one ratio over every pixel of every evaluated map (not a mean of per-map IoUs), so a
    map with no pressure on either side adds nothing. Where nothing at all was pressed (0 / 0)
    PV's evaluator returns NaN; here the IoU is None ("n/a"), never a plausible 0 or 1.
    """

    def __init__(self, contact_threshold: float = 1.0):
        self.contact_threshold = contact_threshold
        self.sums = np.zeros(4)  # see pad_map_terms
        self.maps = 0

    def update(self, pred_maps, gt_maps) -> None:
        terms = pad_map_terms(pred_maps, gt_maps, self.contact_threshold)
        self.sums += terms.reshape(-1, 4).sum(0)
        self.maps += int(np.prod(terms.shape[:-1]))

    def add_terms(self, sums, maps: int) -> None:
        """Pool sums computed elsewhere (e.g. a store's recorded round-trip ceiling)."""
        self.sums += np.asarray(sums, dtype=np.float64)
        self.maps += int(maps)

    def compute(self) -> dict:
        inter, union, vmin, vmax = self.sums
        return {
            "pad_contact_iou": float(inter / union) if union > 0 else None,
            "pad_volumetric_iou": float(vmin / vmax) if vmax > 0 else None,
            "pad_maps": self.maps,
        }

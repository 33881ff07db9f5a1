"""Evaluation: hope-eval's tables per store, the model and the trivial baselines on the pooled held-out split,
the held-out peak forces, and the issue-18 targets and summary.json built from them."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from hope_apps.demo.config import DemoSize
from hope_apps.demo.predictions import track_predictions
from hope_data.mano import left_model_of


def evaluate_model(checkpoint: str, stores: list[str], size: DemoSize, mano_dir: Path, root: Path) -> dict:
    """hope-eval's tables per store, and the pooled held-out split (every test track of every store)."""
    from hope_data.store import open_store
    from hope_model.evaluate import evaluate_checkpoint, write_report

    stores = [s for s in stores if any(t.split == "test" for t in open_store(s).tracks)]
    per_store = evaluate_checkpoint(checkpoint, stores, split="test", mano_dir=mano_dir, robustness=size.robustness)
    write_report(per_store, root / "eval")
    return {"per_store": per_store, **evaluate_pooled(checkpoint, stores, mano_dir)}


def evaluate_pooled(checkpoint: str, stores: list[str], mano_dir: Path) -> dict:
    """The model and the trivial baselines on every test track of every store, pooled."""
    from torch.utils.data import ConcatDataset

    from hope_data.store import open_store
    from hope_model.data import HandPoser, StoreClips
    from hope_model.evaluate import evaluate_dataset, model_predictor, prior_predictor, zero_predictor
    from hope_model.model import source_token_ids
    from hope_model.train import load_checkpoint, model_from_checkpoint

    stores = [s for s in stores if any(t.split == "test" for t in open_store(s).tracks)]
    ckpt = load_checkpoint(checkpoint)
    model, cfg = model_from_checkpoint(ckpt)
    parts = [StoreClips(s, clip_len=cfg.data.clip_len, split="test", use_rgb=cfg.model.use_rgb,
                         backbone_id=cfg.data.backbone_id, cover_all=True) for s in stores]
    parts = [p for p in parts if len(p)]
    for i, part in enumerate(parts):
        part.source_index = i
    pooled = ConcatDataset(parts)
    tokens = source_token_ids(cfg.model, [p.info.name for p in parts], "demo held-out split")
    predictors = {"vertexformer": model_predictor(model), "baseline_zero": zero_predictor,
                  "baseline_prior": prior_predictor(ckpt["vertex_prior"])}
    pooled_metrics = evaluate_dataset(pooled, predictors, poser=HandPoser(mano_dir), use_pose=cfg.model.use_pose,
                                      source_tokens=tokens)
    return {"pooled": pooled_metrics, "pooled_clips": len(pooled)}


def _n(value, spec: str) -> str:
    """A number as `spec`, or n/a where there was nothing to measure (None)."""
    return "n/a" if value is None else format(value, spec)


def _verdict(ok, yes: str, no: str) -> str:
    return "n/a (nothing to measure)" if ok is None else yes if ok else no


def baseline_checks(pooled: dict) -> list[dict]:
    model = pooled["vertexformer"]
    checks = []
    for metric, better in (("vertex_f1", "higher"), ("mae_all", "lower")):
        for base in ("baseline_zero", "baseline_prior"):
            m, b = model[metric], pooled[base][metric]
            check = {"metric": metric, "baseline": base, "model": m, "value": b, "better": better}
            if m is None or b is None:  # n/a: nothing to measure on this split (no contact, no pressure label)
                checks.append({**check, "ok": None})
                continue
            ok = m > b if better == "higher" else m < b
            checks.append({**check, "ok": bool(ok)})
    return checks


# The bar for the demo model on the held-out split (issue 18); check_targets says which hold.
TARGETS = {"vertex_f1": 0.6, "mae_contact_vs_zero": 0.5, "peak_force_ratio": (0.5, 1.5)}


def held_out_peak_forces(checkpoint: str, store_paths: list, mano_dir: Path) -> list[dict]:
    """Peak normal force on every held-out track of each pressure store: labels vs model, both summed
    over the track's pressure-labelled vertices on its posed mesh (N when the store is kPa). `load` is
    the track's summed labelled pressure (kPa x vertex-frames), which picks the store's fallback track."""
    from hope_data import pictures as R
    from hope_data.store import open_store
    from hope_model.train import load_checkpoint, model_from_checkpoint

    model, cfg = model_from_checkpoint(load_checkpoint(checkpoint))
    out = []
    for path in store_paths:
        store = open_store(path)
        unit = store.attrs.get("pressure_unit", "relative")
        for t in store.tracks:
            if t.split != "test":
                continue
            pr = track_predictions(model, cfg, store, t.index, mano_dir)
            fr = pr["frames"]
            ok = np.asarray(fr["mano_valid"], bool)
            if not ok.any():
                continue
            posed = R.posed_vertices(mano_dir, t.side, fr, left_model_of(store.attrs))
            faces = R.faces_for(mano_dir, t.side)
            labelled = np.where(fr["pressure_valid"], fr["pressure"], 0.0)
            gt = R.frame_forces(labelled, posed, faces, unit)
            pred = R.frame_forces(np.where(fr["pressure_valid"], pr["pressure"], 0.0), posed, faces, unit)
            peak_gt, peak_pred = float(gt[ok].max()), float(pred[ok].max())
            out.append({"source": str(store.attrs.get("source")), "track_id": t.track_id, "load": float(labelled.sum()),
                        "peak_force_gt_n": peak_gt, "peak_force_pred_n": peak_pred,
                        "ratio": peak_pred / peak_gt if peak_gt > 0 else None,
                        "unit": "N" if unit == "kPa" else f"{unit} x m^2"})
    return out


def within_peak_bar(ratio) -> bool:
    lo, hi = TARGETS["peak_force_ratio"]
    return ratio is not None and lo <= ratio <= hi


def check_targets(summary: dict) -> list[dict]:
    f1 = summary["vertex_f1"]
    rows = [{"target": f"vertex contact F1 >= {TARGETS['vertex_f1']:g}", "value": f1,
             "ok": None if f1 is None else f1 >= TARGETS["vertex_f1"]}]
    if summary.get("mae_contact") is not None and summary.get("baseline_zero_mae_contact"):
        ratio = summary["mae_contact"] / summary["baseline_zero_mae_contact"]
        rows.append({"target": f"MAE on contact vertices <= {TARGETS['mae_contact_vs_zero']:g} x all-zero baseline's",
                     "value": ratio, "ok": ratio <= TARGETS["mae_contact_vs_zero"]})
    if summary.get("peak_force_gt_n"):
        ratio = summary["peak_force_pred_n"] / summary["peak_force_gt_n"]
        rows.append({"target": f"held-out peak force within +-50 % of the labels ({summary['peak_force_from']})",
                     "value": ratio, "ok": within_peak_bar(ratio)})
    return rows


def make_summary(evaluation: dict, peaks: list[dict], prediction: dict | None, seconds: float, size_name: str, *,
                 video_source: str) -> dict:
    """summary.json: the pooled held-out numbers, the peak force (hope-predict on the held-out video, else the
    held-out ``video_source`` track with the most load), every held-out pressure track's, and the targets."""
    m, zero = evaluation["pooled"]["vertexformer"], evaluation["pooled"]["baseline_zero"]
    out = {"size": size_name, "seconds": round(seconds, 1), "vertex_f1": m["vertex_f1"],
           "mae_contact": m["mae_contact"], "baseline_zero_mae_contact": zero["mae_contact"], "mae_all": m["mae_all"],
           "baseline_zero_mae_all": zero["mae_all"], "pooled_clips": evaluation["pooled_clips"]}
    if prediction:  # hope-predict on the held-out video against the synthetic world's pressure
        out.update(peak_force_pred_n=prediction["peak_force_pred"], peak_force_gt_n=prediction["peak_force_gt"],
                   peak_force_from=f"hope-predict on held-out video {prediction['sequence']}")
    elif any(p["source"] == video_source for p in peaks):  # no video: that source's held-out track with the most load
        peak = max((p for p in peaks if p["source"] == video_source), key=lambda p: p["load"])
        out.update(peak_force_pred_n=peak["peak_force_pred_n"], peak_force_gt_n=peak["peak_force_gt_n"],
                   peak_force_from=f"held-out store track {peak['track_id']}")
    if peaks:  # every held-out pressure track, so that one track's figure can be read against the rest
        keys = ("source", "track_id", "peak_force_gt_n", "peak_force_pred_n", "ratio", "unit")
        out["peak_force_tracks"] = [{k: p[k] for k in keys} for p in peaks]
        out["peak_force_tracks_within_50pct"] = sum(within_peak_bar(p["ratio"]) for p in peaks)
    out["targets"] = check_targets(out)
    return out

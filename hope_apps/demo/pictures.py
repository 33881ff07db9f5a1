"""The report's pictures: which vertices each source supervises, the training curves, and per source its
held-out track with the most contact (labels against the model on the hand, force over time, overlays)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hope_apps.demo.predictions import pick_track, track_predictions
from hope_apps.demo.stages import SourceResult
from hope_data.mano import left_model_of


def make_pictures(root: Path, results: list[SourceResult], checkpoint: str, mano_dir: Path, history: list[dict],
                  force_gradient: str) -> dict:
    from hope_data import pictures as R
    from hope_data.store import open_store
    from hope_model.train import load_checkpoint, model_from_checkpoint

    pics = root / "pictures"
    pics.mkdir(parents=True, exist_ok=True)
    mesh = R.template_mesh(mano_dir)
    verts, faces, joints = mesh
    out: dict = {"sources": {}}
    stores = {r.source: open_store(r.store) for r in results if r.ok}
    out["coverage"] = R.coverage_figure(pics / "coverage.png", verts, faces,
                                        {s: R.store_coverage(st) for s, st in stores.items()}, joints=joints)
    if history:
        out.update(training_figures(pics, history, force_gradient))
    ckpt = load_checkpoint(checkpoint)
    model, cfg = model_from_checkpoint(ckpt)
    for source, store in stores.items():
        idx = pick_track(store)
        if idx is None:
            continue
        track = held_out_track(source, store, idx, track_predictions(model, cfg, store, idx, mano_dir))
        out["sources"][source] = track_figures(pics, track, store, mano_dir, mesh)
    return out


def training_figures(pics: Path, history: list[dict], force_gradient: str) -> dict:
    """The training loss and, where logged, the force head's curves (run/metrics.csv)."""
    from hope_data import pictures as R

    out = {}
    steps = np.array([h["step"] for h in history], float)
    curves = {k: (steps, np.array([h[k] for h in history])) for k in ("loss", "loss_contact", "loss_pressure")}
    out["loss"] = R.force_figure(pics / "training_loss.png", curves, ylabel="loss", xlabel="step",
                                 title="training loss (BCE contact + L1 pressure)")
    rows = [h for h in history if h.get("force_contact") is not None]
    if rows:
        at = np.array([h["step"] for h in rows], float)
        out["force_head"] = R.force_figure(
            pics / "force_head.png",
            {name: (at, np.array([h[key] for h in rows], float)) for name, key in
             (("force head", "force_contact"), ("predicted pressure", "pressure_contact"), ("label", "label_contact"))},
            ylabel="kPa (mean over contact vertices)", xlabel="step",
            title=f"force head during training (train.force_gradient={force_gradient})")
    return out


@dataclass
class HeldOutTrack:
    """One held-out track's labels and model output, and the frame the pictures show (its peak)."""

    source: str
    index: int
    pred: dict  # track_predictions
    unit: str
    has_pressure: bool
    touching: np.ndarray  # vertices in labelled contact, per frame
    peak: int
    vmax: float

    @property
    def frames(self) -> dict:
        return self.pred["frames"]


def held_out_track(source: str, store, idx: int, p: dict) -> HeldOutTrack:
    fr = p["frames"]
    unit = store.attrs.get("pressure_unit", "relative")
    has_p = bool(np.any(fr["pressure_valid"]))
    load = np.where(fr["pressure_valid"], fr["pressure"], 0.0).sum(1)
    touching = (fr["contact"] & fr["contact_valid"]).sum(1)
    peak = int(np.argmax(load)) if has_p and load.max() > 0 else int(np.argmax(touching))
    vmax = float(max(np.max(np.where(fr["pressure_valid"], fr["pressure"], 0.0)), p["pressure"][peak].max(), 1e-6))
    return HeldOutTrack(source, idx, p, unit, has_p, touching, peak, vmax)


def track_figures(pics: Path, track: HeldOutTrack, store, mano_dir: Path, mesh) -> dict:
    """The labels at the peak frame on the template, and where the track has MANO, force over time and overlays."""
    from hope_data import pictures as R

    verts, faces, joints = mesh
    fr, p, info, peak, source, idx = track.frames, track.pred, track.pred["info"], track.peak, track.source, track.index
    gt = {"name": "ground truth", "contact": fr["contact"][peak], "contact_valid": fr["contact_valid"][peak]}
    pred = {"name": "VertexFormer", "contact": p["prob"][peak] >= 0.5}
    if track.has_pressure:
        gt.update(pressure=fr["pressure"][peak], pressure_valid=fr["pressure_valid"][peak])
        pred.update(pressure=p["pressure"][peak], pressure_valid=np.ones(778, bool))
    entry = {"track": idx, "track_id": info.track_id, "frame": peak}
    entry["labels"] = R.label_figure(pics / f"{source}_labels.png", verts, faces, [gt, pred], joints=joints,
                                     pressure_unit=track.unit, vmax=track.vmax,
                                     title=f"{source}, held-out track {idx} ({info.side} hand), frame {peak}")
    ok = np.asarray(fr["mano_valid"], bool)
    if ok.any():
        posed = R.posed_vertices(mano_dir, info.side, fr, left_model_of(store.attrs))
        side_faces = R.faces_for(mano_dir, info.side)
        entry["force"] = force_figure(pics, track, posed, side_faces, ok)
        if fr["images"]:
            entry["overlay"] = overlay_figure(pics, track, posed, side_faces, ok)
    return entry


def force_figure(pics: Path, track: HeldOutTrack, posed: np.ndarray, side_faces: np.ndarray, ok: np.ndarray) -> Path:
    """Force over the labelled vertices over time (a contact-only source: vertices in contact)."""
    from hope_data import pictures as R

    fr, p, source, idx, unit = track.frames, track.pred, track.source, track.index, track.unit
    t = (fr["timestamp_ns"] - fr["timestamp_ns"][0]) / 1e9
    if track.has_pressure:
        gt_force = R.frame_forces(np.where(fr["pressure_valid"], fr["pressure"], 0.0), posed, side_faces, unit)
        pred_force = R.frame_forces(np.where(fr["pressure_valid"], p["pressure"], 0.0), posed, side_faces, unit)
        return R.force_figure(pics / f"{source}_force.png",
                              {"ground truth": (t, np.where(ok, gt_force, np.nan)),
                               "VertexFormer": (t, np.where(ok, pred_force, np.nan))},
                              ylabel=R.force_label(unit),
                              title=f"{source}, held-out track {idx}: force over the labelled vertices")
    return R.force_figure(pics / f"{source}_contact_count.png",
                          {"ground truth": (t, track.touching.astype(float)),
                           "VertexFormer": (t, ((p["prob"] >= 0.5) & fr["contact_valid"]).sum(1).astype(float))},
                          ylabel="vertices in contact", title=f"{source}, held-out track {idx}: contact")


def overlay_figure(pics: Path, track: HeldOutTrack, posed: np.ndarray, side_faces: np.ndarray, ok: np.ndarray) -> Path:
    """Labels and model output on the projected mesh, around the peak frame."""
    from hope_data import pictures as R

    fr, p, source, idx, has_p = track.frames, track.pred, track.source, track.index, track.has_pressure
    picks = np.unique(np.clip([track.peak - 6, track.peak, track.peak + 6], 0, p["info"].length - 1))
    picks = [i for i in picks if ok[i]]
    def labelled(i):
        return {k: fr[k][i] for k in ("contact", "contact_valid", "pressure", "pressure_valid")}

    def predicted(i):
        return {"contact": p["prob"][i] >= 0.5, "contact_valid": np.ones(778, bool), "pressure": p["pressure"][i],
                "pressure_valid": np.full(778, has_p)}

    images, titles = [], []
    for label, frame_of in (("ground truth", labelled), ("VertexFormer", predicted)):
        for i in picks:
            rgb = R.decode_rgb(fr["images"][i], f"{source} frame {i}")
            colors = R.vertex_colors_for(frame_of(i), track.unit, track.vmax)
            images.append(R.overlay_mesh(rgb, posed[i], side_faces, colors, fr["camera_K"][i]))
            titles.append(f"{label}, frame {i}")
    return R.image_grid_figure(pics / f"{source}_overlay.png", images, titles, columns=len(picks),
                               title=f"{source}, held-out track {idx}: labels on the projected mesh")

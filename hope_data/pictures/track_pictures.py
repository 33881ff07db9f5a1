"""`hope-convert render STORE --track N`: every picture of one track (labels, force, overlays, coverage; with
--video an mp4, with --rerun a Rerun recording)."""
from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import typer

from hope_data.pictures.figures import coverage_figure, force_figure, image_grid_figure, label_figure
from hope_data.pictures.hand_meshes import template_mesh
from hope_data.pictures.rerun_recording import _rerun, write_rerun
from hope_data.pictures.track_labels import _curve, _overlay_frame, _times, load_track, store_coverage
from hope_data.pictures.video import render_video


def render_track(store_path, track: int, out, *, mano_dir=None, overlay_frames: int = 4, video: bool = False,
                 rerun: bool = False, notes: list[str] | None = None) -> list[Path]:
    """Pictures of one track's labels: hand-mesh views at its most loaded frame, overlays on frames
    (cropped around the hand), force (or contact count) over time, the store's label coverage; with
    ``video`` the whole track as an mp4, with ``rerun`` as a Rerun recording. Returns the files
    written; what was skipped and why is appended to ``notes``."""
    from hope_data.mano import resolve_mano_dir

    notes = notes if notes is not None else []
    if rerun:
        _rerun()  # before anything is written
    mano_dir = resolve_mano_dir(mano_dir)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t = load_track(store_path, track, mano_dir)
    fr, info, source, peak = t.frames, t.info, t.source, t.peak
    stem = f"{source}_track{track:04d}"
    verts_t, faces, joints_t = template_mesh(mano_dir)
    written = []

    row = {"name": f"frame {peak}", "contact": fr["contact"][peak], "contact_valid": fr["contact_valid"][peak],
           "pressure": fr["pressure"][peak], "pressure_valid": fr["pressure_valid"][peak]}
    which = "most loaded frame" if t.has_pressure else "frame with the most contact"
    written.append(label_figure(out / f"{stem}_labels.png", verts_t, faces, [row], joints=joints_t,
                                title=f"{source} track {track} ({info.track_id}, {info.side} hand): labels at its "
                                      f"{which}",
                                pressure_unit=t.unit, vmax=t.vmax))
    if not t.has_pressure:
        notes.append(f"track {track} has no pressure labels: contact only")

    values, ylabel, word = _curve(t)
    name = "force" if t.has_pressure and t.posed is not None else "contact_count"
    written.append(force_figure(out / f"{stem}_{name}.png", {"ground truth": (_times(t), values)}, ylabel=ylabel,
                                title=f"{t.name()}: {word}"))
    if t.has_pressure and t.posed is None:
        notes.append(f"force curve skipped: no MANO for track {track}, so no vertex areas; showing contact instead")

    if t.overlay_skipped:
        notes.append(f"overlay skipped: {t.overlay_skipped}")
    else:
        ok = np.flatnonzero(t.overlay_ok)
        picks = np.unique(ok[np.linspace(0, len(ok) - 1, min(overlay_frames, len(ok))).round().astype(int)])
        picks = np.unique(np.append(picks[:-1], peak if peak in ok else picks[-1]))
        images, titles = [], []
        for i in picks:
            img, cropped, behind = _overlay_frame(t, int(i), f"{store_path} track {track} frame {i}", height=360,
                                                  around_hand=True)
            images.append(np.concatenate([img, behind], axis=1))
            titles.append(f"frame {i}" + (" (around the hand)" if cropped else " (hand outside the image)")
                          + " | its far side")
        written.append(image_grid_figure(out / f"{stem}_overlay.png", images, titles, columns=2,
                                         title=f"{t.name()}: labels on the MANO mesh projected into the frames, and "
                                               "the mesh seen from behind (the side that touches)",
                                         legend="pressure" if t.has_pressure else "contact", pressure_unit=t.unit,
                                         vmax=t.vmax))
    written.append(coverage_figure(out / f"{source}_coverage.png", verts_t, faces, {source: store_coverage(t.store)},
                                   joints=joints_t))
    if video:
        written.append(render_video(t, out / f"{stem}.mp4", mano_dir, notes=notes))
    if rerun:
        written.append(write_rerun(t, out / f"{stem}.rrd", mano_dir))
    return written


def render_command(
    store: Annotated[str, typer.Argument(help="A HOPE store (path or URL).")],
    track: Annotated[int, typer.Option("--track", min=0, help="Track index (list them with "
                                       "`hope-convert info STORE --tracks`).")] = 0,
    out: Annotated[Path, typer.Option("--out", help="Folder for the PNG (and mp4) files.")] = Path("render_out"),
    mano_dir: Annotated[Optional[Path], typer.Option("--mano-dir", help="Folder with MANO_RIGHT.pkl / MANO_LEFT.pkl "
                                                     "(or set HOPE_MANO_DIR).", show_default=False)] = None,
    overlay_frames: Annotated[int, typer.Option("--overlay-frames", min=1, help="Frames to overlay.")] = 4,
    video: Annotated[bool, typer.Option("--video", help="Also write the whole track as an mp4: the frame with the "
                                        "mesh, the mesh coloured by its labels, the force curve.")] = False,
    rerun: Annotated[bool, typer.Option("--rerun", help="Also write the track as a Rerun recording (.rrd: frames, "
                                        "mesh, force curve over time; open with `rerun FILE`). Needs the optional "
                                        "rerun-sdk (pip install 'hope-toolkit[viewer]').")] = False,
) -> None:
    """Render a track's labels: hand-mesh views, overlays on its frames, force over time, label coverage."""
    notes: list[str] = []
    for path in render_track(store, track, out, mano_dir=mano_dir, overlay_frames=overlay_frames, video=video,
                             rerun=rerun, notes=notes):
        typer.echo(f"wrote {path}" + (f" (open it with: rerun {path})" if Path(path).suffix == ".rrd" else ""))
    for note in notes:
        typer.echo(f"note: {note}", err=True)

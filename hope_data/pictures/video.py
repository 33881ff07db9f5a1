"""A whole track as an mp4: the frame with the translucent labelled mesh, the template coloured by that frame's
labels and the force (or contact) curve with a cursor."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from hope_data.errors import HopeError
from hope_data.pictures.colors import CONTACT_LEGEND, PRESSURE_CMAP, vertex_colors_for
from hope_data.pictures.figures import _figure, _figure_rgb, _from_zero
from hope_data.pictures.hand_meshes import template_mesh
from hope_data.pictures.mesh_views import render_colored_mesh, template_views
from hope_data.pictures.track_labels import TrackLabels, _curve, _even_width, _overlay_frame, _times


def _fit_height(image: np.ndarray, height: int) -> np.ndarray:
    interpolation = cv2.INTER_AREA if image.shape[0] > height else cv2.INTER_CUBIC
    return cv2.resize(image, (_even_width(image, height), height), interpolation=interpolation)


def _curve_strip(t: TrackLabels, width: int, height: int):
    """The curve (and the colour key) as an RGB strip, and a function time -> cursor column."""
    times = _times(t)
    values, ylabel, word = _curve(t)
    fig = _figure(width / 100.0, height / 100.0)
    ax = fig.add_axes([0.07, 0.2, 0.62 if t.has_pressure else 0.7, 0.68])
    ax.plot(times, values, color="tab:blue", linewidth=1.5)
    ax.set_xlim(times[0], max(times[-1], times[0] + 1e-3))
    _from_zero(ax, values)
    ax.set_xlabel("time (s)", fontsize=8)
    ax.set_ylabel(ylabel, fontsize=8)
    ax.set_title(f"{t.name()}: {word}", fontsize=9)
    ax.tick_params(labelsize=7)
    ax.grid(alpha=0.3)
    from matplotlib.patches import Patch

    handles = [Patch(facecolor=rgb, edgecolor="0.3", label=name) for name, rgb in CONTACT_LEGEND]
    if t.has_pressure:
        from matplotlib import cm, colors

        cax = fig.add_axes([0.74, 0.25, 0.015, 0.6])
        fig.colorbar(cm.ScalarMappable(norm=colors.Normalize(0.0, t.vmax), cmap=PRESSURE_CMAP), cax=cax,
                     label=f"pressure ({t.unit})").ax.tick_params(labelsize=7)
        fig.legend(handles=handles[1:], loc="center left", bbox_to_anchor=(0.84, 0.55), fontsize=7, frameon=False,
                   title="unloaded / unlabelled", title_fontsize=7)
    else:
        fig.legend(handles=handles, loc="center left", bbox_to_anchor=(0.8, 0.55), fontsize=8, frameon=False)
    strip = _figure_rgb(fig)
    if strip.shape[:2] != (height, width):
        strip = cv2.resize(strip, (width, height))
    (x0, _), (x1, _) = ax.transData.transform([(times[0], 0.0), (ax.get_xlim()[1], 0.0)])
    fig_w, fig_h = fig.canvas.get_width_height()
    sx, sy = width / fig_w, height / fig_h
    box = ax.get_window_extent()  # display pixels, origin at the bottom
    rows = (int(round((fig_h - box.y1) * sy)), int(round((fig_h - box.y0) * sy)))
    span = max(ax.get_xlim()[1] - times[0], 1e-9)

    def column(time_s: float) -> int:
        return int(round((x0 + (time_s - times[0]) / span * (x1 - x0)) * sx))

    return strip, column, rows


def _label(image: np.ndarray, text: str) -> None:
    cv2.putText(image, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(image, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)


def render_video(track: TrackLabels, path, mano_dir, *, panel: int = 320, fps: float | None = None,
                 notes: list[str] | None = None) -> Path:
    """The whole track as an mp4: the frame with the translucent labelled mesh, the template hand
    coloured by that frame's labels (palmar and dorsal), and the force (or contact) curve with a
    cursor at the current frame. Frames without MANO show the image alone and say so."""
    t = track
    fr, n = t.frames, t.info.length
    verts_t, faces_t, joints_t = template_mesh(mano_dir)
    views = template_views(verts_t, faces_t, joints_t, panel)
    times = _times(t)
    if fps is None:
        steps = np.diff(times)
        fps = float(1.0 / np.median(steps)) if steps.size and np.median(steps) > 0 else 30.0
    with_image = set(range(n)) if t.read_image is not None else \
        {i for i in range(n) if fr["images"] and fr["images"][i]}
    first = t.rgb(min(with_image), f"{t.store.path} track {t.index}") if with_image \
        else np.full((panel, panel * 4 // 3, 3), 40, np.uint8)
    blank = np.full_like(first, 40)
    frame_w = _fit_height(first, panel).shape[1]
    width = frame_w + 2 * panel
    strip, column, (row0, row1) = _curve_strip(t, width, 200)
    values, ylabel, _ = _curve(t)
    path = Path(path)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, panel + strip.shape[0]))
    if not writer.isOpened():
        raise HopeError(f"{path}: OpenCV cannot write an mp4 here (no mp4v encoder)")
    missing = 0
    try:
        for i in range(n):
            where = f"{t.store.path} track {t.index} frame {i}"
            drawn = _overlay_frame(t, i, where, height=panel)
            if drawn is None:
                missing += 1
                image = _fit_height(t.rgb(i, where) if i in with_image else blank, panel)
                _label(image, f"frame {i}: no MANO or camera, no overlay")
            else:
                image = drawn[0]
                value = f"  {ylabel} {values[i]:.3g}" if np.isfinite(values[i]) else ""
                _label(image, f"frame {i}  t = {times[i]:.2f} s{value}")
            frame = {k: fr[k][i] for k in ("contact", "contact_valid", "pressure", "pressure_valid")}
            colors = vertex_colors_for(frame, t.unit, t.vmax)
            meshes = [render_colored_mesh(verts_t, faces_t, colors, v) for v in views]
            for m, v in zip(meshes, views):
                cv2.putText(m, v.name, (8, panel - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (60, 60, 60), 1, cv2.LINE_AA)
            top = np.concatenate([image[:, :frame_w]] + meshes, axis=1)
            bottom = strip.copy()
            x = int(np.clip(column(times[i]), 0, width - 1))
            cv2.line(bottom, (x, row0), (x, row1), (220, 30, 30), 2)
            writer.write(np.ascontiguousarray(np.concatenate([top, bottom], axis=0)[:, :, ::-1]))
    finally:
        writer.release()
    if missing and notes is not None:
        notes.append(f"video: {missing} of {n} frames have no MANO or no camera_K and show the image without the mesh")
    return path

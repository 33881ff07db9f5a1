"""Figures through matplotlib's Agg canvas (no display, no pyplot state): labels on the hand mesh, label
coverage per source, force over time and grids of images."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from hope_data.pictures.colors import CONTACT_LEGEND, PRESSURE_CMAP, contact_colors, fraction_colors, pressure_colors
from hope_data.pictures.mesh_views import render_colored_mesh, template_views


def _figure(width_in: float, height_in: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    return path


def _colorbar(fig, ax, cmap: str, vmax: float, label: str) -> None:
    from matplotlib import cm, colors

    mappable = cm.ScalarMappable(norm=colors.Normalize(0.0, vmax), cmap=cmap)
    fig.colorbar(mappable, ax=ax, fraction=0.04, pad=0.02, label=label)


def _contact_legend(fig, title: str = "contact panels") -> None:
    """What the contact colours mean, below the panels."""
    from matplotlib.patches import Patch

    handles = [Patch(facecolor=rgb, edgecolor="0.3", label=name) for name, rgb in CONTACT_LEGEND]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8, frameon=False, title=title,
               title_fontsize=8, bbox_to_anchor=(0.5, -0.02))


def label_figure(path, verts: np.ndarray, faces: np.ndarray, rows: list[dict], *, title: str = "",
                 pressure_unit: str = "kPa", vmax: float | None = None, joints: np.ndarray | None = None,
                 size: int = 256) -> Path:
    """Hand-mesh pictures of per-vertex labels, one row per label set (e.g. ground truth, prediction).

    Each row dict: name, contact (V,) bool, optional contact_valid, pressure (V,), pressure_valid.
    Columns: contact palmar, contact dorsal, and (when any row has pressure) pressure palmar/dorsal.
    """
    views = template_views(verts, faces, joints, size)
    with_pressure = any(r.get("pressure") is not None and np.any(r.get("pressure_valid", True)) for r in rows)
    if vmax is None:
        peaks = [np.max(np.where(r.get("pressure_valid", True), r["pressure"], 0.0)) for r in rows
                 if r.get("pressure") is not None]
        vmax = max([p for p in peaks if p > 0] or [1.0])
    ncol = 4 if with_pressure else 2
    fig = _figure(2.4 * ncol + (0.8 if with_pressure else 0), 2.5 * len(rows) + 0.4)
    axes = fig.subplots(len(rows), ncol, squeeze=False)
    for r, row in enumerate(rows):
        panels = [("contact", contact_colors(row["contact"], row.get("contact_valid")))]
        if with_pressure:
            pressure = row.get("pressure")
            valid = row.get("pressure_valid")
            if pressure is None:
                pressure, valid = np.zeros(len(verts)), np.zeros(len(verts), bool)
            panels.append(("pressure", pressure_colors(pressure, vmax, valid)))
        c = 0
        for label, colors in panels:
            for view in views:
                ax = axes[r, c]
                ax.imshow(render_colored_mesh(verts, faces, colors, view))
                ax.set_title(f"{row['name']}: {label}, {view.name}", fontsize=8)
                ax.set_axis_off()
                c += 1
    if with_pressure:
        _colorbar(fig, axes[:, -1].tolist(), PRESSURE_CMAP, vmax, f"pressure ({pressure_unit}); grey: no label")
    _contact_legend(fig)
    if title:
        fig.suptitle(title, fontsize=9)
    return _save(fig, path)


def coverage_figure(path, verts: np.ndarray, faces: np.ndarray, coverage: dict[str, dict[str, np.ndarray]], *,
                    joints: np.ndarray | None = None, size: int = 200) -> Path:
    """Which vertices each source supervises: per-vertex fraction of frames with a contact label and
    with a pressure label, one row per source (grey: never labelled)."""
    views = template_views(verts, faces, joints, size)
    fig = _figure(2.0 * 4 + 0.8, 2.1 * max(len(coverage), 1) + 0.4)
    axes = fig.subplots(max(len(coverage), 1), 4, squeeze=False)
    for r, (source, cov) in enumerate(coverage.items()):
        c = 0
        for kind in ("contact", "pressure"):
            colors = fraction_colors(cov[kind])
            for view in views:
                ax = axes[r, c]
                ax.imshow(render_colored_mesh(verts, faces, colors, view))
                labelled = int((np.asarray(cov[kind]) > 0).sum())
                ax.set_title(f"{source}: {kind} ({labelled}/778), {view.name}", fontsize=7)
                ax.set_axis_off()
                c += 1
    _colorbar(fig, axes[:, -1].tolist(), "viridis", 1.0, "fraction of frames labelled")
    fig.suptitle("label coverage per source (grey: vertex never labelled)", fontsize=9)
    return _save(fig, path)


def force_figure(path, series: dict[str, tuple[np.ndarray, np.ndarray]], *, ylabel: str, title: str = "",
                 xlabel: str = "time (s)") -> Path:
    """Force over time: {label: (t (F,), force (F,))}."""
    fig = _figure(6.0, 2.8)
    ax = fig.subplots()
    for label, (t, f) in series.items():
        ax.plot(t, f, label=label, linewidth=1.5)
    _from_zero(ax, np.concatenate([np.asarray(f, np.float64).ravel() for _, f in series.values()]))
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    if len(series) > 1:
        ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    return _save(fig, path)


def image_grid_figure(path, images: list[np.ndarray], titles: list[str], *, title: str = "", columns: int = 4,
                      legend: str | None = None, pressure_unit: str = "kPa", vmax: float = 1.0,
                      panel_inches: float = 3.6) -> Path:
    """RGB images side by side (e.g. overlays of several frames), each ``panel_inches`` wide.

    ``legend``: "contact" adds the contact colours, "pressure" adds them and the pressure colour bar.
    """
    n = max(len(images), 1)
    cols = min(columns, n)
    rows = -(-n // cols)
    aspect = images[0].shape[0] / images[0].shape[1] if images else 0.75
    fig = _figure(panel_inches * cols + (0.9 if legend == "pressure" else 0), panel_inches * aspect * rows + 0.9)
    axes = fig.subplots(rows, cols, squeeze=False)
    for i, ax in enumerate(axes.ravel()):
        ax.set_axis_off()
        if i < len(images):
            ax.imshow(images[i])
            ax.set_title(titles[i], fontsize=8)
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.12 if legend else 0.02, top=0.86, wspace=0.04, hspace=0.15)
    if legend == "pressure":
        _colorbar(fig, axes[:, -1].tolist(), PRESSURE_CMAP, vmax, f"pressure ({pressure_unit})")
    if legend in ("contact", "pressure"):
        _contact_legend(fig, "mesh colours (cyan line: the mesh's outline)" if legend == "contact"
                        else "where pressure is not labelled (cyan line: the mesh's outline)")
    if title:
        fig.suptitle(title, fontsize=9)
    return _save(fig, path)


def _figure_rgb(fig) -> np.ndarray:
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[:, :, :3].copy()


def _from_zero(ax, values) -> None:
    """A force or a count starts at zero: flat noise must not look like a curve."""
    finite = np.asarray(values, np.float64)[np.isfinite(values)]
    top = float(finite.max()) if finite.size else 0.0
    ax.set_ylim(min(0.0, float(finite.min()) if finite.size else 0.0), top * 1.08 if top > 0 else 1.0)

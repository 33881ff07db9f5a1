"""Pictures of per-vertex labels: the hand mesh coloured by contact and pressure (palmar and
dorsal views, ground truth beside prediction), the coloured mesh projected onto frames, label
coverage per source, and force over time; plus `hope-convert render STORE --track N`.

Rendering is headless: meshes go through the project's numpy z-buffer rasteriser
(hope_data.synth.render), figures through matplotlib's Agg canvas (no display, no pyplot state).
Label pictures are drawn on the flat, zero-shape right template, where every vertex is visible
from one of the two views; vertex v is the same anatomical point on either hand side.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Optional

import cv2
import numpy as np
import typer

from hope_data import geometry
from hope_data.errors import HopeError
from hope_data.synth import render as rnd

CONTACT_RGB = np.array([0.86, 0.08, 0.10])  # contact vertices
NO_CONTACT_RGB = np.array([0.80, 0.84, 0.90])  # labelled, not in contact
UNLABELLED_RGB = np.array([0.45, 0.45, 0.45])  # no label at this vertex (outside the validity mask)
PRESSURE_CMAP = "YlOrRd"  # light at zero, so unloaded skin stays readable next to the grey of "no label"


# ------------------------------------------------------------------------------------------------
# colours


def contact_colors(contact: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """(V,) bool contact (and optional validity) -> (V, 3) RGB in [0, 1]."""
    contact = np.asarray(contact, bool)
    out = np.where(contact[:, None], CONTACT_RGB, NO_CONTACT_RGB)
    if valid is not None:
        out[~np.asarray(valid, bool)] = UNLABELLED_RGB
    return out


def pressure_colors(pressure: np.ndarray, vmax: float, valid: np.ndarray | None = None,
                    cmap: str = PRESSURE_CMAP) -> np.ndarray:
    """(V,) pressure -> (V, 3) RGB through a colour map over [0, vmax]; unlabelled vertices grey."""
    from matplotlib import colormaps

    x = np.clip(np.asarray(pressure, np.float64) / max(float(vmax), 1e-12), 0.0, 1.0)
    out = colormaps[cmap](x)[:, :3]
    if valid is not None:
        out[~np.asarray(valid, bool)] = UNLABELLED_RGB
    return out


def fraction_colors(fraction: np.ndarray, cmap: str = "viridis") -> np.ndarray:
    """(V,) value in [0, 1] (e.g. label coverage) -> (V, 3) RGB; exactly 0 is grey (never labelled)."""
    from matplotlib import colormaps

    f = np.clip(np.asarray(fraction, np.float64), 0.0, 1.0)
    out = colormaps[cmap](f)[:, :3]
    out[f <= 0] = UNLABELLED_RGB
    return out


# ------------------------------------------------------------------------------------------------
# views and rasterising


@dataclass
class View:
    name: str
    K: np.ndarray  # (3, 3)
    world_to_cam: np.ndarray  # (4, 4)
    width: int
    height: int


def template_views(verts: np.ndarray, faces: np.ndarray, joints: np.ndarray | None = None,
                   size: int = 256) -> list[View]:
    """Palmar and dorsal cameras framing a flat-hand mesh, fingers up.

    The palm normal comes from the mesh (geometry.estimate_palm_normal); "up" runs from the wrist
    joint (joints[0], else the vertex nearest the mean of the lowest-variance end) to the centroid.
    """
    verts = np.asarray(verts, np.float64)
    normal = geometry.estimate_palm_normal(verts, faces)
    centre = 0.5 * (verts.min(0) + verts.max(0))
    wrist = np.asarray(joints[0], np.float64) if joints is not None else verts[np.argmin(verts @ _long_axis(verts))]
    up = verts.mean(0) - wrist
    up -= (up @ normal) * normal
    up /= np.linalg.norm(up)
    distance = 1.0
    views = []
    for name, sign in (("palmar", 1.0), ("dorsal", -1.0)):
        eye = centre + sign * normal * distance
        w2c = rnd.look_at(eye, centre, up)
        pc = rnd.to_camera(verts, w2c)
        extent = np.abs(pc[:, :2] / pc[:, 2:]).max()
        f = 0.46 * size / extent
        K = np.array([[f, 0.0, (size - 1) / 2], [0.0, f, (size - 1) / 2], [0.0, 0.0, 1.0]])
        views.append(View(name, K, w2c, size, size))
    return views


def _long_axis(verts: np.ndarray) -> np.ndarray:
    c = verts - verts.mean(0)
    return np.linalg.eigh(c.T @ c)[1][:, -1]


def _shaded(verts, faces, colors, light_dir) -> np.ndarray:
    op = rnd.vertex_normal_operator(faces, len(verts))
    return rnd.shade(np.asarray(colors, np.float64), rnd.vertex_normals(verts, faces, op), light_dir, ambient=0.55)


def render_colored_mesh(verts: np.ndarray, faces: np.ndarray, colors: np.ndarray, view: View, *,
                        shade: bool = True, background: int = 255) -> np.ndarray:
    """(H, W, 3) uint8 RGB of the mesh with per-vertex colours, lit from the camera when ``shade``."""
    verts = np.asarray(verts, np.float64)
    if shade:
        eye = -view.world_to_cam[:3, :3].T @ view.world_to_cam[:3, 3]
        colors = _shaded(verts, faces, colors, eye - verts.mean(0))
    bg = np.full((view.height, view.width, 3), background, np.uint8)
    return rnd.render_mesh(verts, faces, colors, view.K, view.world_to_cam, view.width, view.height, bg)


def overlay_mesh(image_rgb: np.ndarray, verts_cam: np.ndarray, faces: np.ndarray, colors: np.ndarray,
                 K: np.ndarray, *, alpha: float = 0.65, shade: bool = True) -> np.ndarray:
    """Blend the coloured mesh (vertices in the image's camera frame) over an RGB frame."""
    image = np.asarray(image_rgb, np.uint8)
    h, w = image.shape[:2]
    verts_cam = np.asarray(verts_cam, np.float64)
    faces = np.asarray(faces, np.int64)
    colors = np.asarray(colors, np.float64)
    if shade:
        colors = _shaded(verts_cam, faces, colors, -verts_cam.mean(0))
    z = verts_cam[:, 2]
    front = np.all(z[faces] > rnd.NEAR_M, axis=1)
    zs = np.where(z > rnd.NEAR_M, z, 1.0)
    xy = np.stack([K[0, 0] * verts_cam[:, 0] / zs + K[0, 1] * verts_cam[:, 1] / zs + K[0, 2],
                   K[1, 1] * verts_cam[:, 1] / zs + K[1, 2]], -1)
    pix, face, l1, l2 = rnd.rasterize(xy, 1.0 / zs, faces, w, h, keep=front)
    out = image.reshape(-1, 3).astype(np.float64)
    if pix.size:
        rgb = np.clip(rnd.interpolate(colors, faces, face, l1, l2), 0.0, 1.0) * 255.0
        out[pix] = alpha * rgb + (1.0 - alpha) * out[pix]
    return (out + 0.5).clip(0, 255).astype(np.uint8).reshape(h, w, 3)


# ------------------------------------------------------------------------------------------------
# forces


def frame_forces(pressure: np.ndarray, verts: np.ndarray, faces: np.ndarray, pressure_unit: str) -> np.ndarray:
    """(F,) aggregate normal force: sum over vertices of pressure x vertex area on the posed mesh.

    kPa -> newtons (kPa x 1000 x m^2); any other unit gives the same sum in that unit x m^2
    (relative), which orders frames but is no force.
    """
    pressure = np.asarray(pressure, np.float64)
    verts = np.asarray(verts, np.float64)
    areas = np.stack([geometry.vertex_areas(v, faces) for v in verts])  # (F, V) m^2
    scale = 1000.0 if pressure_unit == "kPa" else 1.0
    return (pressure * areas).sum(1) * scale


def force_label(pressure_unit: str) -> str:
    return "normal force (N)" if pressure_unit == "kPa" else f"sum of pressure x area ({pressure_unit} m^2, relative)"


# ------------------------------------------------------------------------------------------------
# figures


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
        _colorbar(fig, axes[:, -1].tolist(), PRESSURE_CMAP, vmax, f"pressure ({pressure_unit})")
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
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    if len(series) > 1:
        ax.legend(fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    return _save(fig, path)


def image_grid_figure(path, images: list[np.ndarray], titles: list[str], *, title: str = "", columns: int = 4) -> Path:
    """RGB images side by side (e.g. overlays of several frames)."""
    n = max(len(images), 1)
    cols = min(columns, n)
    rows = -(-n // cols)
    aspect = images[0].shape[0] / images[0].shape[1] if images else 0.75
    fig = _figure(3.0 * cols, 3.0 * aspect * rows + 0.4)
    axes = fig.subplots(rows, cols, squeeze=False)
    for i, ax in enumerate(axes.ravel()):
        ax.set_axis_off()
        if i < len(images):
            ax.imshow(images[i])
            ax.set_title(titles[i], fontsize=8)
    if title:
        fig.suptitle(title, fontsize=9)
    return _save(fig, path)


# ------------------------------------------------------------------------------------------------
# stores


def template_mesh(mano_dir, side: str = "right") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(verts, faces, joints) of the flat, zero-shape template of the right hand (for label pictures)."""
    import torch

    from hope_data.mano import get_layer

    layer = get_layer(mano_dir, side)
    with torch.no_grad():
        out = layer(torch.zeros(1, 3), torch.zeros(1, 45), torch.zeros(1, 10), torch.zeros(1, 3))
    return out.vertices[0].double().numpy(), layer.faces.numpy(), out.joints[0].double().numpy()


def posed_vertices(mano_dir, side: str, frames: dict) -> np.ndarray:
    """(F, 778, 3) camera-frame vertices from schema MANO fields (mano_global_orient, ...)."""
    import torch

    from hope_data.mano import get_layer

    layer = get_layer(mano_dir, side)
    t = lambda k: torch.as_tensor(np.asarray(frames[k], np.float32))  # noqa: E731
    with torch.no_grad():
        out = layer(t("mano_global_orient"), t("mano_hand_pose"), t("mano_betas"), t("mano_transl"))
    return out.vertices.double().numpy()


def store_coverage(store) -> dict[str, np.ndarray]:
    """Per-vertex fraction of frames with a contact / pressure label, from the manifest's counts."""
    manifests = store.manifest.get("parts", [store.manifest])
    n = np.array([m["counts"]["frames"] for m in manifests], np.float64)[:, None]
    out = {}
    for kind in ("contact", "pressure"):
        cov = np.array([m["counts"][f"coverage_{kind}"] for m in manifests], np.float64)
        out[kind] = (cov * n).sum(0) / max(n.sum(), 1.0)
    return out


def decode_rgb(jpeg: bytes, where: str) -> np.ndarray:
    bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise HopeError(f"{where}: not a decodable JPEG")
    return bgr[:, :, ::-1].copy()


def vertex_colors_for(frame: dict, pressure_unit: str, vmax: float) -> np.ndarray:
    """Pressure colours where pressure is labelled, else contact colours (one frame's labels)."""
    colors = contact_colors(frame["contact"], frame["contact_valid"])
    pv = np.asarray(frame["pressure_valid"], bool)
    if pv.any():
        colors[pv] = pressure_colors(frame["pressure"], vmax)[pv]
        colors[pv & np.asarray(frame["contact"], bool) & (frame["pressure"] <= 0)] = CONTACT_RGB
    return colors


def render_track(store_path, track: int, out, *, mano_dir=None, overlay_frames: int = 4) -> list[Path]:
    """Pictures of one track's labels: hand-mesh views at its most loaded frame, overlays on frames,
    force (or contact count) over time, and the store's label coverage. Returns the files written."""
    from hope_data.mano import resolve_mano_dir
    from hope_data.store import open_store

    store = open_store(store_path)
    if not 0 <= track < len(store.tracks):
        raise HopeError(f"{store_path}: --track {track} out of range (the store has {len(store.tracks)} tracks)")
    info = store.tracks[track]
    mano_dir = resolve_mano_dir(mano_dir)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    fields = ["pressure", "pressure_valid", "contact", "contact_valid", "mano_global_orient", "mano_hand_pose",
              "mano_betas", "mano_transl", "mano_valid", "camera_K", "timestamp_ns"]
    frames = store.clip(track, 0, info.length, fields=fields, images=True)
    unit = store.attrs.get("pressure_unit", "relative")
    source = store.attrs.get("source", "store")
    stem = f"{source}_track{track:04d}"
    verts_t, faces, joints_t = template_mesh(mano_dir)
    written = []

    load = np.where(frames["pressure_valid"], frames["pressure"], 0.0).sum(1)
    touching = (frames["contact"] & frames["contact_valid"]).sum(1)
    peak = int(np.argmax(load)) if load.max() > 0 else int(np.argmax(touching))
    vmax = float(max(np.max(np.where(frames["pressure_valid"], frames["pressure"], 0.0)), 1e-6))
    row = {"name": f"frame {peak}", "contact": frames["contact"][peak], "contact_valid": frames["contact_valid"][peak],
           "pressure": frames["pressure"][peak], "pressure_valid": frames["pressure_valid"][peak]}
    written.append(label_figure(out / f"{stem}_labels.png", verts_t, faces, [row], joints=joints_t,
                                title=f"{source} track {track} ({info.track_id}, {info.side} hand): labels at its most "
                                      f"loaded frame", pressure_unit=unit, vmax=vmax))

    t = (frames["timestamp_ns"] - frames["timestamp_ns"][0]) / 1e9
    mano_ok = np.asarray(frames["mano_valid"], bool)
    posed = posed_vertices(mano_dir, info.side, frames) if mano_ok.any() else None
    if posed is not None and np.any(frames["pressure_valid"]):
        force = np.where(mano_ok, frame_forces(np.where(frames["pressure_valid"], frames["pressure"], 0.0), posed,
                                               faces_for(mano_dir, info.side), unit), np.nan)
        written.append(force_figure(out / f"{stem}_force.png", {"ground truth": (t, force)}, ylabel=force_label(unit),
                                    title=f"{source} track {track}: aggregate normal force"))
    else:
        written.append(force_figure(out / f"{stem}_contact_count.png", {"ground truth": (t, touching.astype(float))},
                                    ylabel="vertices in contact", title=f"{source} track {track}: contact over time"))

    if posed is not None and frames["images"]:
        candidates = np.flatnonzero(mano_ok)
        picks = np.unique(candidates[np.linspace(0, len(candidates) - 1, min(overlay_frames, len(candidates))).round().astype(int)])
        picks = np.unique(np.append(picks[:-1], peak if mano_ok[peak] else picks[-1]))
        side_faces = faces_for(mano_dir, info.side)
        images, titles = [], []
        for i in picks:
            frame = {k: frames[k][i] for k in ("contact", "contact_valid", "pressure", "pressure_valid")}
            rgb = decode_rgb(frames["images"][i], f"{store_path} track {track} frame {i}")
            images.append(overlay_mesh(rgb, posed[i], side_faces, vertex_colors_for(frame, unit, vmax), frames["camera_K"][i]))
            titles.append(f"frame {i}")
        written.append(image_grid_figure(out / f"{stem}_overlay.png", images, titles,
                                         title=f"{source} track {track}: labels on the MANO mesh projected into the frames"))
    written.append(coverage_figure(out / f"{source}_coverage.png", verts_t, faces, {source: store_coverage(store)},
                                   joints=joints_t))
    return written


def faces_for(mano_dir, side: str) -> np.ndarray:
    from hope_data.mano import get_layer

    return get_layer(mano_dir, side).faces.numpy()


def render_command(
    store: Annotated[str, typer.Argument(help="A HOPE store (path or URL).")],
    track: Annotated[int, typer.Option("--track", min=0, help="Track index (see `hope-convert info`).")] = 0,
    out: Annotated[Path, typer.Option("--out", help="Folder for the PNG files.")] = Path("render_out"),
    mano_dir: Annotated[Optional[Path], typer.Option("--mano-dir", help="Folder with MANO_RIGHT.pkl / MANO_LEFT.pkl "
                                                     "(or set HOPE_MANO_DIR).", show_default=False)] = None,
    overlay_frames: Annotated[int, typer.Option("--overlay-frames", min=1, help="Frames to overlay.")] = 4,
) -> None:
    """Render a track's labels: hand-mesh views, overlays on its frames, force over time, label coverage."""
    for path in render_track(store, track, out, mano_dir=mano_dir, overlay_frames=overlay_frames):
        typer.echo(f"wrote {path}")

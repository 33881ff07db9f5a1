"""Pictures of per-vertex labels: the hand mesh coloured by contact and pressure (palmar and
dorsal views, ground truth beside prediction), the coloured mesh projected onto frames, label
coverage per source, force over time, and a whole-track video (the frame with the translucent
mesh, the mesh coloured by its labels, the force curve with a cursor); plus
`hope-convert render STORE --track N [--video]`.

Rendering is headless: meshes go through the project's numpy z-buffer rasteriser
(hope_data.raster), figures through matplotlib's Agg canvas (no display, no pyplot state).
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
from hope_data import raster

CONTACT_RGB = np.array([0.86, 0.08, 0.10])  # contact vertices
NO_CONTACT_RGB = np.array([0.80, 0.84, 0.90])  # labelled, not in contact
UNLABELLED_RGB = np.array([0.45, 0.45, 0.45])  # no label at this vertex (outside the validity mask)
PRESSURE_CMAP = "YlOrRd"  # light at zero, so unloaded skin stays readable next to the grey of "no label"
OVERLAY_ALPHA = 0.45  # translucent: the image's hand shows through
OUTLINE_RGB = (40, 220, 255)  # the projected mesh's silhouette: a colour no label uses
CONTACT_LEGEND = (("contact", CONTACT_RGB), ("no contact", NO_CONTACT_RGB), ("no label", UNLABELLED_RGB))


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
                   size: int = 256, palm_normal: np.ndarray | None = None) -> list[View]:
    """Palmar and dorsal cameras framing the flat right template, fingers up.

    The palm normal is ``palm_normal``, else the right-hand rule on the wrist, index and little MCP
    joints of ``joints`` (21, OpenPose order), as `mano.palm_side` does, never the mesh's shape;
    "up" runs from the wrist joint (joints[0], else the vertex nearest the mean of the
    lowest-variance end) to the centroid.
    """
    verts = np.asarray(verts, np.float64)
    if palm_normal is None:
        if joints is None:
            raise ValueError("template_views: pass the template's joints or its palm_normal")
        palm_normal = geometry.palm_normal_from_joints(joints[0], joints[5], joints[17], "right")
    normal = np.asarray(palm_normal, np.float64) / np.linalg.norm(palm_normal)
    centre = 0.5 * (verts.min(0) + verts.max(0))
    wrist = np.asarray(joints[0], np.float64) if joints is not None else verts[np.argmin(verts @ _long_axis(verts))]
    up = verts.mean(0) - wrist
    up -= (up @ normal) * normal
    up /= np.linalg.norm(up)
    distance = 1.0
    views = []
    for name, sign in (("palmar", 1.0), ("dorsal", -1.0)):
        eye = centre + sign * normal * distance
        w2c = raster.look_at(eye, centre, up)
        pc = raster.to_camera(verts, w2c)
        extent = np.abs(pc[:, :2] / pc[:, 2:]).max()
        f = 0.46 * size / extent
        K = np.array([[f, 0.0, (size - 1) / 2], [0.0, f, (size - 1) / 2], [0.0, 0.0, 1.0]])
        views.append(View(name, K, w2c, size, size))
    return views


def _long_axis(verts: np.ndarray) -> np.ndarray:
    c = verts - verts.mean(0)
    return np.linalg.eigh(c.T @ c)[1][:, -1]


def _shaded(verts, faces, colors, light_dir) -> np.ndarray:
    op = raster.vertex_normal_operator(faces, len(verts))
    return raster.shade(np.asarray(colors, np.float64), raster.vertex_normals(verts, faces, op), light_dir, ambient=0.55)


def render_colored_mesh(verts: np.ndarray, faces: np.ndarray, colors: np.ndarray, view: View, *,
                        shade: bool = True, background: int = 255) -> np.ndarray:
    """(H, W, 3) uint8 RGB of the mesh with per-vertex colours, lit from the camera when ``shade``."""
    verts = np.asarray(verts, np.float64)
    if shade:
        eye = -view.world_to_cam[:3, :3].T @ view.world_to_cam[:3, 3]
        colors = _shaded(verts, faces, colors, eye - verts.mean(0))
    bg = np.full((view.height, view.width, 3), background, np.uint8)
    return raster.render_mesh(verts, faces, colors, view.K, view.world_to_cam, view.width, view.height, bg)


def overlay_mesh(image_rgb: np.ndarray, verts_cam: np.ndarray, faces: np.ndarray, colors: np.ndarray,
                 K: np.ndarray, *, alpha: float = OVERLAY_ALPHA, shade: bool = True,
                 outline: tuple[int, int, int] | None = OUTLINE_RGB) -> np.ndarray:
    """Blend the coloured mesh (vertices in the image's camera frame) over an RGB frame; at the default
    alpha the image's own hand shows through the colours, and ``outline`` draws the mesh's silhouette
    (one pixel) so that its registration with the image's hand can be judged."""
    image = np.asarray(image_rgb, np.uint8)
    h, w = image.shape[:2]
    verts_cam = np.asarray(verts_cam, np.float64)
    faces = np.asarray(faces, np.int64)
    colors = np.asarray(colors, np.float64)
    if shade:
        colors = _shaded(verts_cam, faces, colors, -verts_cam.mean(0))
    z = verts_cam[:, 2]
    front = np.all(z[faces] > raster.NEAR_M, axis=1)
    zs = np.where(z > raster.NEAR_M, z, 1.0)
    xy = np.stack([K[0, 0] * verts_cam[:, 0] / zs + K[0, 1] * verts_cam[:, 1] / zs + K[0, 2],
                   K[1, 1] * verts_cam[:, 1] / zs + K[1, 2]], -1)
    pix, face, l1, l2 = raster.rasterize(xy, 1.0 / zs, faces, w, h, keep=front)
    out = image.reshape(-1, 3).astype(np.float64)
    if pix.size:
        rgb = np.clip(raster.interpolate(colors, faces, face, l1, l2), 0.0, 1.0) * 255.0
        out[pix] = alpha * rgb + (1.0 - alpha) * out[pix]
        if outline is not None:
            mask = np.zeros(h * w, np.uint8)
            mask[pix] = 1
            mask = mask.reshape(h, w)
            edge = (mask - cv2.erode(mask, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0))
            out[np.flatnonzero(edge.ravel())] = outline
    return (out + 0.5).clip(0, 255).astype(np.uint8).reshape(h, w, 3)


def hand_box(verts_cam: np.ndarray, K: np.ndarray, width: int, height: int, *, margin: float = 0.35,
             min_side: int = 48) -> tuple[int, int, int, int] | None:
    """Square (x0, y0, x1, y1) around the projected hand, grown by ``margin``, inside the image; None when
    the hand is behind the camera or outside the image."""
    z = verts_cam[:, 2]
    if not np.any(z > raster.NEAR_M):
        return None
    v = verts_cam[z > raster.NEAR_M]
    u = K[0, 0] * v[:, 0] / v[:, 2] + K[0, 1] * v[:, 1] / v[:, 2] + K[0, 2]
    w = K[1, 1] * v[:, 1] / v[:, 2] + K[1, 2]
    lo, hi = np.array([u.min(), w.min()]), np.array([u.max(), w.max()])
    if hi[0] < 0 or hi[1] < 0 or lo[0] >= width or lo[1] >= height:
        return None
    side = int(min(max((hi - lo).max() * (1.0 + 2.0 * margin), min_side), width, height))
    cx, cy = (lo + hi) / 2
    x0 = int(np.clip(round(cx - side / 2), 0, width - side))
    y0 = int(np.clip(round(cy - side / 2), 0, height - side))
    return x0, y0, x0 + side, y0 + side


def resample_view(image: np.ndarray, K: np.ndarray, box, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """The box (x0, y0, x1, y1) of ``image`` resampled to width x height, and the intrinsics of the result:
    small frames and hands are enlarged before the mesh is drawn, so that it stays sharp."""
    x0, y0, x1, y1 = box
    sx, sy = width / (x1 - x0), height / (y1 - y0)
    out = cv2.resize(np.ascontiguousarray(image[y0:y1, x0:x1]), (width, height),
                     interpolation=cv2.INTER_CUBIC if sx > 1 else cv2.INTER_AREA)
    K2 = np.asarray(K, np.float64).copy()
    K2[0] *= sx
    K2[1] *= sy
    # pixel centres: x' + 0.5 = (x + 0.5 - x0) * s
    K2[0, 2] = (K[0, 2] + 0.5 - x0) * sx - 0.5
    K2[1, 2] = (K[1, 2] + 0.5 - y0) * sy - 0.5
    return out, K2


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


def posed_vertices(mano_dir, side: str, frames: dict, left_model: str = "fixed") -> np.ndarray:
    """(F, 778, 3) camera-frame vertices from schema MANO fields (mano_global_orient, ...); ``left_model``:
    the store's (`mano.left_model_of(store.attrs)`)."""
    import torch

    from hope_data.mano import get_layer

    layer = get_layer(mano_dir, side, left_model=left_model)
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


TRACK_FIELDS = ["pressure", "pressure_valid", "contact", "contact_valid", "mano_global_orient", "mano_hand_pose",
                "mano_betas", "mano_transl", "mano_valid", "camera_K", "timestamp_ns"]


@dataclass
class TrackLabels:
    """One track's frames and what the pictures of it need."""

    store: object
    index: int
    info: object
    frames: dict
    source: str
    unit: str
    has_pressure: bool  # this track has pressure labels (a contact-only store never does)
    peak: int  # the most loaded (or most touching) frame
    vmax: float
    posed: np.ndarray | None  # (F, 778, 3) camera-frame vertices where MANO is valid
    faces: np.ndarray  # of the track's hand side
    overlay_ok: np.ndarray  # (F,) frames with MANO, an image and a known camera_K
    overlay_skipped: str | None  # why no frame can be overlaid, or None
    read_image: object = None  # i -> RGB frame i, for frames not held as JPEG bytes (hope-predict's video)
    title: str | None = None  # what the pictures call it (default "<source> track <index>")

    def name(self) -> str:
        return self.title or f"{self.source} track {self.index}"

    def rgb(self, i: int, where: str) -> np.ndarray:
        return self.read_image(i) if self.read_image is not None else decode_rgb(self.frames["images"][i], where)


def load_track(store_path, track: int, mano_dir) -> TrackLabels:
    from hope_data.store import open_store

    store = open_store(store_path)
    if not 0 <= track < len(store.tracks):
        raise HopeError(f"{store_path}: --track {track} out of range (the store has {len(store.tracks)} tracks; "
                        f"list them with `hope-convert info {store_path} --tracks`)")
    info = store.tracks[track]
    fr = store.clip(track, 0, info.length, fields=TRACK_FIELDS, images=True)
    has_pressure = bool(np.any(fr["pressure_valid"]))
    pressure = np.where(fr["pressure_valid"], fr["pressure"], 0.0)
    touching = (fr["contact"] & fr["contact_valid"]).sum(1)
    load = pressure.sum(1) if has_pressure and pressure.max() > 0 else touching.astype(np.float64)
    peak = int(np.argmax(load))
    mano_ok = np.asarray(fr["mano_valid"], bool)
    from hope_data.mano import left_model_of

    posed = posed_vertices(mano_dir, info.side, fr, left_model_of(store.attrs)) if mano_ok.any() else None
    has_image = np.array([len(b) > 0 for b in fr["images"]], bool).reshape(info.length)
    known_k = np.any(fr["camera_K"].reshape(info.length, -1) != 0, axis=1)
    ok = mano_ok & has_image & known_k
    skipped = None
    if not mano_ok.any():
        skipped = f"no frame of track {track} has MANO parameters (mano_valid is false everywhere)"
    elif not has_image.any():
        skipped = f"the store holds no images for track {track}"
    elif not known_k.any():
        skipped = f"camera_K of track {track} is unknown (stored as zeros, e.g. ARCTIC's cropped images)"
    elif not ok.any():
        skipped = f"no frame of track {track} has MANO, an image and camera_K together"
    return TrackLabels(store, track, info, fr, store.attrs.get("source", "store"), store.attrs.get("pressure_unit", "relative"),
                       has_pressure, peak, float(max(pressure.max(), 1e-6)), posed, faces_for(mano_dir, info.side),
                       ok, skipped)


def _overlay_frame(t: TrackLabels, i: int, where: str, *, height: int, around_hand: bool = False):
    """(frame i enlarged to ``height`` rows with the translucent labelled mesh drawn at that size, whether it
    is cropped around the hand), or None when frame i cannot be overlaid."""
    if not t.overlay_ok[i]:
        return None
    frame = {k: t.frames[k][i] for k in ("contact", "contact_valid", "pressure", "pressure_valid")}
    rgb = t.rgb(i, where)
    h, w = rgb.shape[:2]
    K = np.asarray(t.frames["camera_K"][i], np.float64)
    box = hand_box(t.posed[i], K, w, h) if around_hand else None
    if box is not None:
        rgb, K = resample_view(rgb, K, box, height, height)
    else:
        rgb, K = resample_view(rgb, K, (0, 0, w, h), _even_width(rgb, height), height)
    colors = vertex_colors_for(frame, t.unit, t.vmax)
    return overlay_mesh(rgb, t.posed[i], t.faces, colors, K), box is not None, far_side(t.posed[i], t.faces, colors, K,
                                                                                      rgb.shape[1], rgb.shape[0])


def far_side(verts_cam: np.ndarray, faces: np.ndarray, colors: np.ndarray, K: np.ndarray, width: int,
             height: int) -> np.ndarray:
    """The posed mesh alone seen from the other side (the camera turned 180 degrees about the image's vertical
    axis through the hand's centre): the side that touches a pad or an object, hidden in the frame itself."""
    c = verts_cam.mean(0)
    turn = np.diag([-1.0, 1.0, -1.0])  # a rotation (det +1): the view from behind, not a mirror image
    w2c = np.eye(4)
    w2c[:3, :3], w2c[:3, 3] = turn, c - turn @ c
    return render_colored_mesh(verts_cam, faces, colors, View("far side", np.asarray(K, np.float64), w2c, width, height),
                               background=235)


def _times(t: TrackLabels) -> np.ndarray:
    return (t.frames["timestamp_ns"] - t.frames["timestamp_ns"][0]) / 1e9


def _curve(t: TrackLabels) -> tuple[np.ndarray, str, str]:
    """(per-frame values, y label, title word): the normal force where pressure is labelled, else contact vertices."""
    ok = np.asarray(t.frames["mano_valid"], bool)
    if t.has_pressure and t.posed is not None:
        force = frame_forces(np.where(t.frames["pressure_valid"], t.frames["pressure"], 0.0), t.posed, t.faces, t.unit)
        return np.where(ok, force, np.nan), force_label(t.unit), "aggregate normal force"
    touching = (t.frames["contact"] & t.frames["contact_valid"]).sum(1).astype(float)
    return touching, "vertices in contact", "contact over time"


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
                                title=f"{source} track {track} ({info.track_id}, {info.side} hand): labels at its {which}",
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


# ------------------------------------------------------------------------------------------------
# video


def _even_width(image: np.ndarray, height: int) -> int:
    """Width of the image scaled to ``height`` rows, even (video encoders want even sizes)."""
    h, w = image.shape[:2]
    return max(2, int(round(w * height / h / 2)) * 2)


def _fit_height(image: np.ndarray, height: int) -> np.ndarray:
    interpolation = cv2.INTER_AREA if image.shape[0] > height else cv2.INTER_CUBIC
    return cv2.resize(image, (_even_width(image, height), height), interpolation=interpolation)


def _figure_rgb(fig) -> np.ndarray:
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[:, :, :3].copy()


def _from_zero(ax, values) -> None:
    """A force or a count starts at zero: flat noise must not look like a curve."""
    finite = np.asarray(values, np.float64)[np.isfinite(values)]
    top = float(finite.max()) if finite.size else 0.0
    ax.set_ylim(min(0.0, float(finite.min()) if finite.size else 0.0), top * 1.08 if top > 0 else 1.0)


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
    with_image = set(range(n)) if t.read_image is not None else {i for i in range(n) if fr["images"] and fr["images"][i]}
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


def _rerun():
    try:
        import rerun
    except ImportError:
        raise HopeError("--rerun needs the optional Rerun SDK: pip install 'hope-toolkit[viewer]' "
                        "(or pip install rerun-sdk)") from None
    return rerun


def write_rerun(track: TrackLabels, path, mano_dir) -> Path:
    """The track as a Rerun recording (`rerun FILE.rrd` opens it; the viewer LeRobot uses): on the
    `frame` and `time` timelines, the stored frames in a pinhole camera, the labelled posed mesh in
    that camera's frame (so the viewer also projects it onto the image), the flat template hand
    coloured by the same labels, and the force (or contact) curve. Needs the optional rerun-sdk."""
    rr = _rerun()
    t = track
    fr, n = t.frames, t.info.length
    verts_t, faces_t, _ = template_mesh(mano_dir)
    values, ylabel, _ = _curve(t)
    times = _times(t)
    path = Path(path)
    rec = rr.RecordingStream("hope_toolkit", recording_id=f"{t.source}-track{t.index}")
    rec.save(path)
    rec.log("scene", rr.ViewCoordinates.RDF, static=True)  # the camera frame: x right, y down, z forward
    rec.log("curve", rr.SeriesLines(names=[ylabel]), static=True)
    size = None
    for i in range(n):
        rec.set_time("frame", sequence=i)
        rec.set_time("time", duration=float(times[i]))
        frame = {k: fr[k][i] for k in ("contact", "contact_valid", "pressure", "pressure_valid")}
        rgb = np.round(vertex_colors_for(frame, t.unit, t.vmax) * 255).astype(np.uint8)
        if fr["images"] and fr["images"][i]:
            if size is None:
                h, w = decode_rgb(fr["images"][i], f"{t.store.path} track {t.index} frame {i}").shape[:2]
                size = [w, h]
            rec.log("scene/camera/image", rr.EncodedImage(contents=fr["images"][i], media_type="image/jpeg"))
        K = np.asarray(fr["camera_K"][i], np.float64)
        if size is not None and np.any(K):
            rec.log("scene/camera", rr.Pinhole(image_from_camera=K, resolution=size))
        if t.posed is not None and fr["mano_valid"][i]:
            rec.log("scene/hand", rr.Mesh3D(vertex_positions=t.posed[i], triangle_indices=t.faces, vertex_colors=rgb))
        else:
            rec.log("scene/hand", rr.Clear(recursive=False))
        rec.log("template/hand", rr.Mesh3D(vertex_positions=verts_t, triangle_indices=faces_t, vertex_colors=rgb))
        if np.isfinite(values[i]):
            rec.log("curve", rr.Scalars(float(values[i])))
    rec.flush()
    rec.disconnect()
    return path


def faces_for(mano_dir, side: str) -> np.ndarray:
    from hope_data.mano import get_layer

    return get_layer(mano_dir, side).faces.numpy()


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

"""One track's labels as the pictures need them (`TrackLabels`, `load_track`): its frames, most loaded frame,
posed hand and which frames can be overlaid; one frame's overlay and the track's force (or contact) curve."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from hope_data.errors import HopeError
from hope_data.pictures.colors import vertex_colors_for
from hope_data.pictures.hand_meshes import faces_for, force_label, frame_forces, posed_vertices
from hope_data.pictures.mesh_views import far_side, hand_box, overlay_mesh, resample_view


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
    return TrackLabels(store, track, info, fr, store.attrs.get("source", "store"),
                       store.attrs.get("pressure_unit", "relative"), has_pressure, peak,
                       float(max(pressure.max(), 1e-6)), posed, faces_for(mano_dir, info.side), ok, skipped)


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


def _even_width(image: np.ndarray, height: int) -> int:
    """Width of the image scaled to ``height`` rows, even (video encoders want even sizes)."""
    h, w = image.shape[:2]
    return max(2, int(round(w * height / h / 2)) * 2)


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

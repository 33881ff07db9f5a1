"""The planar pressure pad's geometry (PressureVisionDB's Sensel Morph): pad coordinates, the
splat of per-vertex values onto the pad, and hope-eval's hooks that project predicted vertex
pressure onto the pad and read the measured maps a PVDB store keeps (`pad/pressure_kpa`).

It lives beside the store reader, not in the PVDB converter, because evaluation needs it and the
model package depends only on hope_data (DESIGN: never on a source's raw format). What the
converter reads from PVDB's own files (metadata.json's camera calibrations, force pickles) stays
in converters/pvdb/convert.py; the track meta `world_to_camera_m` and the per-frame `camera_K` that the
hooks use are store fields.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hope_data.errors import HopeError

PAD_ROWS, PAD_COLS = 105, 185
# PV's pad rectangle in its world frame (metres): columns run along world Z, rows against world X.
PAD_EXTENT_Z, PAD_EXTENT_X = 0.235, 0.135
PAD_ORIGIN_Z, PAD_ORIGIN_X, PAD_PLANE_Y = 0.016, 0.014, -0.001
PAD_ARRAY = "pad/pressure_kpa"  # a PVDB store's measured maps, (frame, 105, 185) kPa


# -- pad coordinates------------------------------------------------------------------------------
def _world_to_pad(up: float) -> tuple[np.ndarray, np.ndarray]:
    """(S, o) with (row, col, height above the pad) = S @ X_world + o, from PV's corner correspondences:
    row = 105 (0.149 - X) / 0.135, col = 185 (Z - 0.016) / 0.235, height = up (Y + 0.001)."""
    S = np.array([[-PAD_ROWS / PAD_EXTENT_X, 0, 0], [0, 0, PAD_COLS / PAD_EXTENT_Z], [0, up, 0]])
    o = np.array([PAD_ROWS * (PAD_ORIGIN_X + PAD_EXTENT_X) / PAD_EXTENT_X, -PAD_COLS * PAD_ORIGIN_Z / PAD_EXTENT_Z,
                  -up * PAD_PLANE_Y])
    return S, o


def world_pad_coords(points_world: np.ndarray, up: float) -> np.ndarray:
    """(..., 3) PV-world points (metres) -> (..., 3) = (row, col, height above the pad in metres)."""
    S, o = _world_to_pad(up)
    return np.asarray(points_world, dtype=np.float64) @ S.T + o


@dataclass
class PadCamera:
    """One calibrated PVDB camera and the affine map from its frame to pad coordinates."""

    K: np.ndarray  # (3, 3)
    R: np.ndarray  # (3, 3) world -> camera
    t: np.ndarray  # (3,) metres
    up: float  # +1 / -1: which world-Y side of the pad plane holds the camera
    to_pad: np.ndarray  # (3, 3): camera point -> (row, col, height)
    to_pad_offset: np.ndarray  # (3,)

    @classmethod
    def from_extrinsics(cls, K, R, t_m) -> "PadCamera":
        K, R, t = (np.asarray(a, dtype=np.float64) for a in (K, R, t_m))
        centre = -R.T @ t
        up = 1.0 if centre[1] - PAD_PLANE_Y > 0 else -1.0
        S, o = _world_to_pad(up)
        A = S @ R.T  # world = R^T (cam - t)
        return cls(K=K, R=R, t=t, up=up, to_pad=A, to_pad_offset=o - A @ t)

    def pad_coords(self, points_cam: np.ndarray) -> np.ndarray:
        """(..., 3) camera-frame points -> (..., 3) = (row, col, height above the pad in metres)."""
        return points_cam @ self.to_pad.T + self.to_pad_offset

    def to_world(self, points_cam: np.ndarray) -> np.ndarray:
        """(..., 3) camera-frame points -> PV world (row vectors: R^T (p - t))."""
        return (np.asarray(points_cam, dtype=np.float64) - self.t) @ self.R

    def corners_in_image(self) -> np.ndarray:
        """The four pad corners projected into the image (no distortion, as PV does), (4, 2)."""
        world = np.array([[PAD_ORIGIN_X + PAD_EXTENT_X, PAD_PLANE_Y, PAD_ORIGIN_Z + PAD_EXTENT_Z],
                          [PAD_ORIGIN_X, PAD_PLANE_Y, PAD_ORIGIN_Z + PAD_EXTENT_Z],
                          [PAD_ORIGIN_X, PAD_PLANE_Y, PAD_ORIGIN_Z],
                          [PAD_ORIGIN_X + PAD_EXTENT_X, PAD_PLANE_Y, PAD_ORIGIN_Z]])
        cam = world @ self.R.T + self.t
        uv = cam @ self.K.T
        return uv[:, :2] / uv[:, 2:]


def pad_splat_weights(pad: np.ndarray, faces: np.ndarray, vertex_mask: np.ndarray | None = None):
    """Which projected triangle each sensel sees and its barycentric weights: (pix, vidx, w).

    `pad` (V, 3) holds each vertex's (row, col, height). Every triangle whose three vertices are in
    `vertex_mask` is projected orthogonally onto the pad; a sensel (index = coordinate) inside it
    takes the barycentric interpolation of its vertices, and where triangles overlap the one
    nearest the pad wins (the touching surface), as the synthetic world draws its pad maps.
    pix (P,) are flat sensel indices (row * 185 + col), vidx (P, 3) the winning triangle's
    vertices, w (P, 3) their weights. The splat of vertex values p is then
    map.flat[pix] = (w * p[vidx]).sum(1); the `fit` lift inverts exactly this.
    """
    from hope_data.mesh_rasterizer import rasterize  # the project's vectorised z-buffer

    pad = np.asarray(pad, dtype=np.float64)
    faces = np.asarray(faces)
    keep = None if vertex_mask is None else np.asarray(vertex_mask, bool)[faces].all(axis=1)
    pix, face, l1, l2 = rasterize(pad[:, [1, 0]], -pad[:, 2], faces, PAD_COLS, PAD_ROWS, keep=keep)
    l1, l2 = l1.astype(np.float64), l2.astype(np.float64)
    return pix, faces[face], np.stack([1.0 - l1 - l2, l1, l2], axis=1)


def splat(pix: np.ndarray, vidx: np.ndarray, w: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Per-vertex values -> a (105, 185) map through `pad_splat_weights`' output (0 where nothing covers)."""
    out = np.zeros(PAD_ROWS * PAD_COLS, np.float32)
    if pix.size:
        out[pix] = (w * np.asarray(values, dtype=np.float64)[vidx]).sum(1)
    return out.reshape(PAD_ROWS, PAD_COLS)


def backproject_to_pad(vertices_cam: np.ndarray, pressure: np.ndarray, faces: np.ndarray, camera: PadCamera,
                       vertex_mask: np.ndarray | None = None) -> np.ndarray:
    """Per-vertex pressure -> a (105, 185) pad map by splatting the projected surface (`pad_splat_weights`).

    Batched: (N, 778, 3) and (N, 778) give (N, 105, 185); `vertex_mask` (778,) or (N, 778).
    """
    if vertices_cam.ndim == 3:
        masks = [None] * len(vertices_cam) if vertex_mask is None or vertex_mask.ndim == 1 else vertex_mask
        if vertex_mask is not None and vertex_mask.ndim == 1:
            masks = [vertex_mask] * len(vertices_cam)
        return np.stack([backproject_to_pad(v, p, faces, camera, m) for v, p, m in zip(vertices_cam, pressure, masks)])
    weights = pad_splat_weights(camera.pad_coords(np.asarray(vertices_cam, dtype=np.float64)), faces, vertex_mask)
    return splat(*weights, pressure)


_MANO_CACHE: dict = {}


def mano_for(mano_dir, side: str):
    """(layer, palmar vertex indices, faces, arrays) per process, built once."""
    key = (str(mano_dir), side)
    if key not in _MANO_CACHE:
        from hope_data.mano import get_layer, load_mano_arrays, palm_side

        arrays = load_mano_arrays(mano_dir, side)
        palmar = np.flatnonzero(palm_side(arrays).palmar)
        _MANO_CACHE[key] = (get_layer(mano_dir, side), palmar, np.asarray(arrays.faces), arrays)
    return _MANO_CACHE[key]


# -- evaluation hooks (hope-eval) ------------------------------------------------------------
def measured_pad_maps(store, start: int, stop: int) -> np.ndarray:
    """The measured pad maps of store frames start..stop-1: (n, 105, 185) float32 kPa."""
    try:
        return np.asarray(store.read(PAD_ARRAY, start, stop), dtype=np.float32)
    except KeyError:
        raise HopeError(f"{store.path}: array '{PAD_ARRAY}' missing: the store has no measured pad maps (converted "
                        "before they were kept, or without pvdb.convert); convert it again") from None


def pad_ground_truth(store):
    """hope-eval's PVDB ground truth: (batch) -> the measured maps (B, T, 105, 185) of the batch's frames.

    Needs batch["track_index"] (B,) and batch["clip_start"] (B,): the clip's first frame within its
    track; T is the clip length of batch["pressure"].
    """
    def maps(batch: dict) -> np.ndarray:
        tracks, starts = _numpy(batch["track_index"]).reshape(-1), _numpy(batch["clip_start"]).reshape(-1)
        length = int(np.shape(batch["pressure"])[1])
        out = np.empty((len(tracks), length, PAD_ROWS, PAD_COLS), np.float32)
        for i, (ti, s) in enumerate(zip(tracks.tolist(), starts.tolist())):
            info = store.tracks[ti]
            if s < 0 or s + length > info.length:
                raise HopeError(f"{store.path}: clip {s}+{length} outside track {info.track_id} of {info.length} frames")
            out[i] = measured_pad_maps(store, info.start + s, info.start + s + length)
        return out

    return maps


def _numpy(x) -> np.ndarray:
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def pad_projector(store, mano_dir):
    """hope-eval's PVDB hook: (batch, per-vertex pressure (B,T,778)) -> pad maps (B,T,105,185).

    The hand is posed in the camera frame from the batch's MANO inputs and splatted onto the pad
    through each track's calibrated camera (the track meta the PVDB converter writes), with the kernel the
    `fit` lift inverts (`pad_splat_weights`, palmar triangles).
    """
    import torch

    cameras: dict[int, PadCamera] = {}

    def camera(track_index: int) -> PadCamera:
        if track_index not in cameras:
            t = store.tracks[track_index]
            w2c = np.asarray(t.meta["world_to_camera_m"], dtype=np.float64)
            K = store.read("camera_K", t.start, t.start + 1)[0].astype(np.float64)
            cameras[track_index] = PadCamera.from_extrinsics(K, w2c[:3, :3], w2c[:3, 3])
        return cameras[track_index]

    def project(batch: dict, pressure: np.ndarray) -> np.ndarray:
        b, t = pressure.shape[:2]
        maps = np.zeros((b, t, PAD_ROWS, PAD_COLS), np.float32)
        tracks = _numpy(batch["track_index"]).reshape(-1)
        for i in range(b):
            side = "left" if bool(batch["is_left"][i]) else "right"
            layer, palmar, faces, _ = mano_for(mano_dir, side)
            with torch.no_grad():
                out = layer(torch.as_tensor(batch["global_orient"][i]).float().cpu(),
                            torch.as_tensor(batch["hand_pose"][i]).float().cpu(),
                            torch.as_tensor(batch["betas"][i]).float().cpu(),
                            torch.as_tensor(batch["transl"][i]).float().cpu())
            mask = np.zeros(pressure.shape[-1], bool)
            mask[palmar] = True
            maps[i] = backproject_to_pad(out.vertices.numpy(), pressure[i], faces, camera(int(tracks[i])), mask)
        return maps

    return project

"""Headless, deterministic rasterisation of triangle meshes (hand-object scenes, pad projections).

A vectorised numpy z-buffer rasteriser, written by hand because pyrender is not a project
dependency and an OpenGL/EGL context differs per driver: this one is bit-identical on every
machine, needs no display, and is fast enough for meshes of a few thousand triangles.

Conventions: OpenCV pinhole camera (x right, y down, z forward); pixel centres sit at integer
coordinates, so a point projecting to (u, v) lands in pixel (round(v), round(u)).
"""
from __future__ import annotations

import cv2
import numpy as np
import scipy.sparse as sp

NEAR_M = 0.01

def to_camera(points: np.ndarray, world_to_cam: np.ndarray) -> np.ndarray:
    return points @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]


def project_points(points: np.ndarray, K: np.ndarray, world_to_cam: np.ndarray) -> np.ndarray:
    """Pixel coordinates (N, 2) of world points (N, 3); points behind the camera give NaN."""
    pc = to_camera(np.asarray(points, dtype=np.float64), np.asarray(world_to_cam, dtype=np.float64))
    z = np.where(pc[:, 2] > 1e-9, pc[:, 2], np.nan)
    return np.stack([K[0, 0] * pc[:, 0] / z + K[0, 1] * pc[:, 1] / z + K[0, 2], K[1, 1] * pc[:, 1] / z + K[1, 2]], -1)


def rasterize(xy: np.ndarray, inv_depth: np.ndarray, faces: np.ndarray, width: int, height: int, keep=None):
    """Visible fragments of screen-space triangles.

    xy (V, 2) pixel coordinates, inv_depth (V,) larger = nearer (1/z for perspective; any
    affine-in-screen nearness for orthographic views), keep (T,) optional face mask.
    Returns (pixel_index (N,), face (N,), l1 (N,), l2 (N,)): one winning fragment per covered
    pixel, with barycentric weights of corners 1 and 2 (corner 0 has 1 - l1 - l2).
    """
    tri = xy[faces].astype(np.float64)  # (T, 3, 2)
    x0, y0 = tri[:, 0, 0], tri[:, 0, 1]
    ex1, ey1 = tri[:, 1, 0] - x0, tri[:, 1, 1] - y0
    ex2, ey2 = tri[:, 2, 0] - x0, tri[:, 2, 1] - y0
    area2 = ex1 * ey2 - ex2 * ey1
    xmin = np.ceil(tri[..., 0].min(1)).clip(0, width - 1)
    xmax = np.floor(tri[..., 0].max(1)).clip(0, width - 1)
    ymin = np.ceil(tri[..., 1].min(1)).clip(0, height - 1)
    ymax = np.floor(tri[..., 1].max(1)).clip(0, height - 1)
    ok = np.isfinite(area2) & (np.abs(area2) > 1e-12) & (xmax >= xmin) & (ymax >= ymin)
    ok &= (tri[..., 0].max(1) >= 0) & (tri[..., 0].min(1) <= width - 1)
    ok &= (tri[..., 1].max(1) >= 0) & (tri[..., 1].min(1) <= height - 1)
    if keep is not None:
        ok &= keep
    tid = np.flatnonzero(ok)
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32), np.zeros(0, np.float32))
    if tid.size == 0:
        return empty
    xmin, ymin = xmin[tid].astype(np.int64), ymin[tid].astype(np.int64)
    bw = xmax[tid].astype(np.int64) - xmin + 1
    counts = bw * (ymax[tid].astype(np.int64) - ymin + 1)
    # Per-triangle affine maps pixel -> (l1, l2, nearness), evaluated on every bbox pixel at once.
    inv_a = 1.0 / area2[tid]
    a1, b1 = ey2[tid] * inv_a, -ex2[tid] * inv_a
    a2, b2 = -ey1[tid] * inv_a, ex1[tid] * inv_a
    c1 = -(a1 * x0[tid] + b1 * y0[tid])
    c2 = -(a2 * x0[tid] + b2 * y0[tid])
    iz = inv_depth[faces[tid]].astype(np.float64)
    dz1, dz2 = iz[:, 1] - iz[:, 0], iz[:, 2] - iz[:, 0]
    az, bz, cz = a1 * dz1 + a2 * dz2, b1 * dz1 + b2 * dz2, iz[:, 0] + c1 * dz1 + c2 * dz2
    a1, b1, c1, a2, b2, c2, az, bz, cz = (x.astype(np.float32) for x in (a1, b1, c1, a2, b2, c2, az, bz, cz))

    n = int(counts.sum())
    owner = np.repeat(np.arange(tid.size, dtype=np.int32), counts)
    local = np.arange(n, dtype=np.int32) - np.repeat((np.cumsum(counts) - counts).astype(np.int32), counts)
    bw_o = bw.astype(np.int32)[owner]
    row = local // bw_o
    px = (xmin.astype(np.int32)[owner] + local - row * bw_o).astype(np.float32)
    py = (ymin.astype(np.int32)[owner] + row).astype(np.float32)
    l1 = a1[owner] * px + b1[owner] * py + c1[owner]
    l2 = a2[owner] * px + b2[owner] * py + c2[owner]
    eps = np.float32(-1e-6)
    inside = np.flatnonzero((l1 >= eps) & (l2 >= eps) & (l1 + l2 <= 1 - eps))
    owner, l1, l2, px, py = owner[inside], l1[inside], l2[inside], px[inside], py[inside]
    near = az[owner] * px + bz[owner] * py + cz[owner]
    pix = py.astype(np.int64) * width + px.astype(np.int64)
    zbuf = np.full(width * height, -np.inf, dtype=np.float32)
    np.maximum.at(zbuf, pix, near)
    win = np.flatnonzero(near >= zbuf[pix])
    pix, owner, l1, l2 = pix[win], owner[win], l1[win], l2[win]
    # Exact depth ties (shared edges through a pixel centre) keep the first fragment.
    pix, first = np.unique(pix, return_index=True)
    return pix, tid[owner[first]], l1[first], l2[first]


def interpolate(attr: np.ndarray, faces: np.ndarray, face: np.ndarray, l1: np.ndarray, l2: np.ndarray) -> np.ndarray:
    """Barycentric interpolation of per-vertex attributes (V, C) at fragments."""
    a = attr[faces[face]]  # (N, 3, C)
    return a[:, 0] + l1[:, None] * (a[:, 1] - a[:, 0]) + l2[:, None] * (a[:, 2] - a[:, 0])


def rasterize_layer(vertices, faces, vertex_colors, K, world_to_cam, width, height, cull_backfaces=False):
    """A mesh's visible fragments: (pixel index (N,), nearness 1/z (N,) float32, rgb (N, 3) float32),
    one per covered pixel. Layers of separately drawn meshes combine with ``composite``."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    colors = np.asarray(vertex_colors)
    colors = colors.astype(np.float32) / 255.0 if colors.dtype == np.uint8 else colors.astype(np.float32)
    pc = to_camera(vertices, np.asarray(world_to_cam, dtype=np.float64))
    z = pc[:, 2]
    front = np.all(z[faces] > NEAR_M, axis=1)
    if cull_backfaces:
        tri = pc[faces]
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        front &= np.einsum("ij,ij->i", normal, tri[:, 0]) < 0
    zs = np.where(z > NEAR_M, z, 1.0)
    xy = np.stack([K[0, 0] * pc[:, 0] / zs + K[0, 1] * pc[:, 1] / zs + K[0, 2], K[1, 1] * pc[:, 1] / zs + K[1, 2]], -1)
    inv_z = 1.0 / zs
    pix, face, l1, l2 = rasterize(xy, inv_z, faces, width, height, keep=front)
    near = interpolate(inv_z[:, None].astype(np.float32), faces, face, l1, l2)[:, 0]
    return pix, near, interpolate(colors, faces, face, l1, l2)


def composite(layers, width, height, background=None, near=None) -> np.ndarray:
    """Nearest fragment per pixel over the background -> (H, W, 3) uint8.

    ``near`` (H*W,) float32, optional: nearness already in ``background`` (e.g. pre-drawn static
    parts); it is updated in place with the layers' winners.
    """
    out = np.zeros((height * width, 3), np.uint8) if background is None else np.array(background, np.uint8).reshape(-1, 3)
    near = np.full(width * height, -np.inf, np.float32) if near is None else near
    for pix, layer_near, rgb in layers:
        win = layer_near > near[pix]
        idx = pix[win]
        near[idx] = layer_near[win]
        out[idx] = (np.clip(rgb[win], 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    return out.reshape(height, width, 3)


def render_mesh(vertices, faces, vertex_colors, K, world_to_cam, width, height, background=None,
                cull_backfaces=False) -> np.ndarray:
    """Render a triangle mesh with per-vertex RGB colours (float in [0, 1] or uint8) -> (H, W, 3) uint8 RGB.

    Colours are interpolated across faces as given (shade them first, e.g. with ``shade``).
    ``background`` is an (H, W, 3) uint8 image, black when None.
    """
    layer = rasterize_layer(vertices, faces, vertex_colors, K, world_to_cam, width, height, cull_backfaces)
    return composite([layer], width, height, background)


def vertex_normal_operator(faces: np.ndarray, num_vertices: int) -> sp.csr_matrix:
    """Sparse (V, F) incidence: vertex normals = normalise(op @ area-weighted face normals)."""
    rows = np.asarray(faces, np.int64).ravel()
    cols = np.repeat(np.arange(len(faces)), 3)
    return sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(num_vertices, len(faces)))


def vertex_normals(vertices: np.ndarray, faces: np.ndarray, op: sp.csr_matrix) -> np.ndarray:
    tri = vertices[faces]
    n = op @ np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def shade(base_rgb: np.ndarray, normals: np.ndarray, light_dir: np.ndarray, ambient: float = 0.38) -> np.ndarray:
    """Lambert plus ambient, two-sided (a normal facing away is lit as if flipped)."""
    lam = np.abs(normals @ (light_dir / np.linalg.norm(light_dir)))
    return base_rgb * (ambient + (1.0 - ambient) * lam)[:, None]


def encode_jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return buf.tobytes()


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """World-to-camera (4, 4) for an OpenCV camera at ``eye`` looking at ``target``."""
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:  # looking along up: pick any perpendicular
        x = np.cross(z, np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ eye
    return T


def intrinsics(width: int, height: int, fov_deg: float) -> np.ndarray:
    f = 0.5 * width / np.tan(np.radians(fov_deg) / 2)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])

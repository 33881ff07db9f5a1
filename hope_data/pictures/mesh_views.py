"""The coloured hand mesh drawn through the project's rasteriser: palmar and dorsal views of the template,
the mesh over a frame (translucent, outlined), seen from its far side, and crops around the hand."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from hope_data import geometry
from hope_data import mesh_rasterizer as raster
from hope_data.pictures.colors import OUTLINE_RGB, OVERLAY_ALPHA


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
    return raster.shade(np.asarray(colors, np.float64), raster.vertex_normals(verts, faces, op), light_dir,
                        ambient=0.55)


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


def far_side(verts_cam: np.ndarray, faces: np.ndarray, colors: np.ndarray, K: np.ndarray, width: int,
             height: int) -> np.ndarray:
    """The posed mesh alone seen from the other side (the camera turned 180 degrees about the image's vertical
    axis through the hand's centre): the side that touches a pad or an object, hidden in the frame itself."""
    c = verts_cam.mean(0)
    turn = np.diag([-1.0, 1.0, -1.0])  # a rotation (det +1): the view from behind, not a mirror image
    w2c = np.eye(4)
    w2c[:3, :3], w2c[:3, 3] = turn, c - turn @ c
    view = View("far side", np.asarray(K, np.float64), w2c, width, height)
    return render_colored_mesh(verts_cam, faces, colors, view, background=235)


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

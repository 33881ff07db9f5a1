"""Primitive objects of the synthetic world: watertight meshes plus exact analytic signed distances.

Every primitive lives in its own part frame (metres). ``sdf(points)`` is negative inside, positive
outside and exact for the analytic shape; the mesh approximates it (boxes exactly, sphere and
cylinder to a fraction of a millimetre). Meshes come from trimesh; the SDFs are three lines each.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh

PAD_ROWS = 105
PAD_COLS = 185
PAD_PITCH_M = 0.00125  # Sensel Morph sensel pitch


@dataclass
class Primitive:
    kind: str  # "box" | "sphere" | "cylinder" | "pad"
    params: dict  # shape parameters, metres (JSON-able)
    vertices: np.ndarray  # (V, 3) watertight mesh, part frame
    faces: np.ndarray  # (F, 3) int64, outward winding
    _render: tuple | None = field(default=None, repr=False)

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """Exact signed distance of ``points`` (N, 3) in the part frame: < 0 inside."""
        p = np.asarray(points, dtype=np.float64)
        if self.kind in ("box", "pad"):
            return box_sdf(p, np.asarray(self.params["center"]), np.asarray(self.params["half_extents"]))
        if self.kind == "sphere":
            return np.linalg.norm(p, axis=-1) - self.params["radius"]
        if self.kind == "cylinder":
            return cylinder_sdf(p, self.params["radius"], self.params["half_height"])
        raise ValueError(f"unknown primitive kind {self.kind!r}")

    def render_mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(vertices, faces, normals) for shading: subdivided, split at sharp edges, part frame."""
        if self._render is None:
            self._render = _crease_split(self.vertices, self.faces, max_edge=0.015)
        return self._render


def box_sdf(points: np.ndarray, center: np.ndarray, half_extents: np.ndarray) -> np.ndarray:
    q = np.abs(points - center) - half_extents
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(q.max(axis=-1), 0.0)
    return outside + inside


def cylinder_sdf(points: np.ndarray, radius: float, half_height: float) -> np.ndarray:
    """Capped cylinder along the part z axis, centred at the origin."""
    d = np.stack([np.linalg.norm(points[..., :2], axis=-1) - radius, np.abs(points[..., 2]) - half_height], -1)
    return np.minimum(d.max(axis=-1), 0.0) + np.linalg.norm(np.maximum(d, 0.0), axis=-1)


def _mesh_arrays(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    assert mesh.is_watertight and mesh.volume > 0, "primitive mesh must be closed and outward"
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


def make_box(half_extents, center=(0.0, 0.0, 0.0)) -> Primitive:
    h = np.asarray(half_extents, dtype=np.float64)
    c = np.asarray(center, dtype=np.float64)
    v, f = _mesh_arrays(trimesh.creation.box(bounds=np.stack([c - h, c + h])))
    return Primitive("box", {"center": c.tolist(), "half_extents": h.tolist()}, v, f)


def make_sphere(radius: float) -> Primitive:
    v, f = _mesh_arrays(trimesh.creation.icosphere(subdivisions=3, radius=float(radius)))
    return Primitive("sphere", {"radius": float(radius)}, v, f)


def make_cylinder(radius: float, half_height: float) -> Primitive:
    mesh = trimesh.creation.cylinder(radius=float(radius), height=2.0 * float(half_height), sections=48)
    v, f = _mesh_arrays(mesh)
    return Primitive("cylinder", {"radius": float(radius), "half_height": float(half_height)}, v, f)


def make_articulated_box(length: float, width: float, height: float, lid_thickness: float) -> tuple[Primitive, Primitive]:
    """A box body and its hinged lid, both in one canonical frame (ARCTIC's convention).

    The hinge is the canonical z axis through the origin. The body spans x in [-length, 0],
    y in [-height, 0]; the lid sits on top (y in [0, lid_thickness]). Articulating by angle a
    rotates the lid by axis-angle a * (0, 0, -1), which lifts its free edge (x = -length) to +y.
    """
    half_w = width / 2.0
    bottom = make_box((length / 2, height / 2, half_w), center=(-length / 2, -height / 2, 0.0))
    top = make_box((length / 2, lid_thickness / 2, half_w), center=(-length / 2, lid_thickness / 2, 0.0))
    return bottom, top


def make_pad(border: float = 0.006, thickness: float = 0.004) -> Primitive:
    """The pressure pad in its pad frame: sensing surface is z = 0 over the 185 x 105 sensel area.

    Origin at sensel (0, 0), x along the 185 columns, y along the 105 rows, z the outward normal.
    """
    sx, sy = PAD_COLS * PAD_PITCH_M, PAD_ROWS * PAD_PITCH_M
    half = np.array([sx / 2 + border, sy / 2 + border, thickness / 2])
    center = np.array([sx / 2, sy / 2, -thickness / 2])
    prim = make_box(half, center)
    prim.kind = "pad"
    return prim


def rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _crease_split(vertices, faces, max_edge: float, crease_deg: float = 35.0):
    """Subdivide, then give every face corner the area-weighted normal of the incident faces within
    the crease angle of its own face, so box edges stay sharp while curved sides shade smoothly."""
    v, f = trimesh.remesh.subdivide_to_size(vertices, faces, max_edge=max_edge)
    mesh = trimesh.Trimesh(v, f, process=True)
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    fn = np.asarray(mesh.face_normals)
    area = np.asarray(mesh.area_faces)
    vf = np.asarray(mesh.vertex_faces)  # (V, max valence), -1 padded
    inc = vf[f]  # (F, 3, K) faces incident to each corner
    valid = inc >= 0
    inc_safe = np.where(valid, inc, 0)
    cos_angle = np.einsum("fkj,fj->fk", fn[inc_safe].reshape(-1, inc.shape[2], 3), np.repeat(fn, 3, 0)).reshape(inc.shape)
    weight = valid & (cos_angle > np.cos(np.radians(crease_deg)))
    normals = (fn[inc_safe] * (area[inc_safe] * weight)[..., None]).sum(axis=2)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    return v[f].reshape(-1, 3), np.arange(3 * len(f), dtype=np.int64).reshape(-1, 3), normals.reshape(-1, 3)

"""Primitive objects of the synthetic world: watertight meshes plus exact analytic signed distances.

Every primitive lives in its own part frame (metres). ``sdf(points)`` is negative inside, positive
outside and exact for the analytic shape; the mesh approximates it (boxes exactly, sphere and
cylinder to a fraction of a millimetre). Meshes come from trimesh; the SDFs are three lines each.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import trimesh

PAD_ROWS = 105
PAD_COLS = 185
PAD_PITCH_M = 0.00125  # Sensel Morph sensel pitch


@dataclass
class Primitive:
    """A primitive shape; its mesh is built on first use (size searches only evaluate the SDF)."""

    kind: str  # "box" | "sphere" | "cylinder" | "pad"
    params: dict  # shape parameters, metres (JSON-able)

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """Exact signed distance of ``points`` (..., 3) in the part frame: < 0 inside."""
        p = np.asarray(points, dtype=np.float64)
        if self.kind in ("box", "pad"):
            return box_sdf(p, np.asarray(self.params["center"]), np.asarray(self.params["half_extents"]))
        if self.kind == "sphere":
            return np.linalg.norm(p, axis=-1) - self.params["radius"]
        if self.kind == "cylinder":
            return cylinder_sdf(p, self.params["radius"], self.params["half_height"])
        raise ValueError(f"unknown primitive kind {self.kind!r}")

    @cached_property
    def _mesh(self) -> tuple[np.ndarray, np.ndarray]:
        if self.kind in ("box", "pad"):
            c, h = np.asarray(self.params["center"]), np.asarray(self.params["half_extents"])
            mesh = trimesh.creation.box(bounds=np.stack([c - h, c + h]))
        elif self.kind == "sphere":
            mesh = trimesh.creation.icosphere(subdivisions=3, radius=self.params["radius"])
        else:
            mesh = _cylinder_mesh(self.params["radius"], self.params["half_height"])
        assert mesh.is_watertight and mesh.volume > 0, "primitive mesh must be closed and outward"
        return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)

    @property
    def vertices(self) -> np.ndarray:
        """(V, 3) watertight mesh in the part frame."""
        return self._mesh[0]

    @property
    def faces(self) -> np.ndarray:
        """(F, 3) int64, outward winding."""
        return self._mesh[1]

    @cached_property
    def _render(self):
        return _crease_split(self.vertices, self.faces, max_edge=0.015)

    def render_mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(vertices, faces, normals) for shading: subdivided, split at sharp edges, part frame."""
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


def make_box(half_extents, center=(0.0, 0.0, 0.0)) -> Primitive:
    h = [float(x) for x in half_extents]
    return Primitive("box", {"center": [float(x) for x in center], "half_extents": h})


def make_sphere(radius: float) -> Primitive:
    return Primitive("sphere", {"radius": float(radius)})


def make_cylinder(radius: float, half_height: float) -> Primitive:
    """Capped cylinder along the part z axis, centred at the origin."""
    return Primitive("cylinder", {"radius": float(radius), "half_height": float(half_height)})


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


def make_pad(border: float = 0.006, thickness: float = 0.01) -> Primitive:
    """The pressure pad in its pad frame: sensing surface is z = 0 over the 185 x 105 sensel area.

    Origin at sensel (0, 0), x along the 185 columns, y along the 105 rows, z the outward normal.
    """
    sx, sy = PAD_COLS * PAD_PITCH_M, PAD_ROWS * PAD_PITCH_M
    half = np.array([sx / 2 + border, sy / 2 + border, thickness / 2])
    center = np.array([sx / 2, sy / 2, -thickness / 2])
    return Primitive("pad", {"center": center.tolist(), "half_extents": half.tolist()})


def _cylinder_mesh(radius: float, half_height: float, step: float = 0.01, sections: int = 48) -> trimesh.Trimesh:
    """Revolved profile with rings every ``step`` along the side and caps: no long sliver faces,
    which keep point-to-mesh queries fast and shading even."""
    ns, nc = max(2, int(np.ceil(2 * half_height / step))), max(1, int(np.ceil(radius / step)))
    profile = np.concatenate([
        np.stack([np.linspace(0, radius, nc + 1), np.full(nc + 1, -half_height)], 1),
        np.stack([np.full(ns + 1, radius), np.linspace(-half_height, half_height, ns + 1)], 1)[1:],
        np.stack([np.linspace(radius, 0, nc + 1), np.full(nc + 1, half_height)], 1)[1:],
    ])
    return trimesh.creation.revolve(profile, sections=sections)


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

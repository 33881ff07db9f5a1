"""Distance-based contact labels (HACO protocol), shared by the distance sources (DexYCB, ARCTIC, MOW).

A hand vertex is in contact when its unsigned point-to-triangle distance to the other surface is
strictly below ``threshold_mm`` (HACO: 10 mm). The distance itself is kept, clamped at
``clamp_mm`` (default 50 mm: every vertex farther than that stores exactly 50.0), so a lab can
re-threshold anywhere below the clamp without reconverting.

Speed by design: each rigid object part gets its acceleration structure once (in its own frame);
per frame only the 778 hand vertices are moved into each part's frame, and all frames of a unit
go through one ``query_within`` call, which skips exact work for points beyond the clamp.
Surfaces that deform per frame (the other hand, triangles straddling two parts) are queried per
frame.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

DEFAULT_THRESHOLD_MM = 10.0
DEFAULT_CLAMP_MM = 50.0


@dataclass
class RigidPart:
    """One rigid piece of the other surface: a mesh in its own frame (metres)."""

    name: str
    vertices: np.ndarray  # (Vo, 3)
    faces: np.ndarray  # (Fo, 3) int


@dataclass
class DeformingSurface:
    """A surface given in world coordinates per frame (the other hand, straddling triangles)."""

    name: str
    vertices: np.ndarray  # (F, Vs, 3) world frame, metres
    faces: np.ndarray  # (Fs, 3) int


@dataclass
class DistanceLabels:
    distance_mm: np.ndarray  # (F, N) float32, clamped at clamp_mm; NaN on frames not labelled
    contact: np.ndarray  # (F, N) bool, distance_mm < threshold_mm
    valid: np.ndarray  # (F,) bool: the frame was labelled


def _query_distance(engine, points: np.ndarray, bound: float) -> np.ndarray:
    result = engine.query_within(points, bound)
    distance = result[0] if isinstance(result, tuple) else result
    return np.minimum(np.asarray(distance, dtype=np.float64), bound)


def _point_mesh(vertices: np.ndarray, faces: np.ndarray):
    from hope_data.geometry import PointMeshDistance

    return PointMeshDistance(np.asarray(vertices, np.float64), np.asarray(faces, np.int64))


def rigid_inverse_apply(points: np.ndarray, part_to_world: np.ndarray) -> np.ndarray:
    """World points (F, N, 3) into each frame's part frame, given part_to_world (F, 4, 4) rigid."""
    rot = part_to_world[:, :3, :3]
    trans = part_to_world[:, :3, 3]
    # R^T (p - t) written for row vectors
    return np.einsum("fnj,fjk->fnk", points - trans[:, None, :], rot)


class DistanceLabeller:
    """Unsigned hand-vertex to surface distances and contact, for many frames at once.

    ``parts``: the rigid parts of the object; their structures are built here, once.
    """

    def __init__(
        self,
        parts: Sequence[RigidPart],
        *,
        threshold_mm: float = DEFAULT_THRESHOLD_MM,
        clamp_mm: float = DEFAULT_CLAMP_MM,
    ):
        if not (0 < threshold_mm <= clamp_mm):
            raise ValueError(f"need 0 < threshold_mm ({threshold_mm}) <= clamp_mm ({clamp_mm})")
        self.parts = list(parts)
        self.threshold_mm = float(threshold_mm)
        self.clamp_mm = float(clamp_mm)
        self._engines = [_point_mesh(p.vertices, p.faces) for p in self.parts if len(p.faces)]
        self._engine_parts = [i for i, p in enumerate(self.parts) if len(p.faces)]

    def rule(self, surfaces: Sequence[str] = ("object",)) -> dict:
        """The store's ``contact_rule`` for these settings."""
        return {
            "kind": "distance",
            "threshold_mm": self.threshold_mm,
            "comparison": "<",
            "distance": "unsigned point-to-triangle, hand vertex to other surface",
            "surfaces": list(surfaces),
            "clamp_mm": self.clamp_mm,
        }

    def distance_m(
        self,
        points: np.ndarray,
        part_to_world: Sequence[np.ndarray] | np.ndarray,
        *,
        deforming: Sequence[DeformingSurface] = (),
    ) -> np.ndarray:
        """Clamped distance in metres (F, N) from world points (F, N, 3) to the union of surfaces.

        ``part_to_world[i]`` is (F, 4, 4) for ``parts[i]``.
        """
        points = np.asarray(points, dtype=np.float64)
        n_frames, n_points = points.shape[:2]
        bound = self.clamp_mm / 1000.0
        best = np.full((n_frames, n_points), bound)
        if len(part_to_world) != len(self.parts):
            raise ValueError(f"{len(part_to_world)} part poses for {len(self.parts)} parts")
        for engine, index in zip(self._engines, self._engine_parts):
            local = rigid_inverse_apply(points, np.asarray(part_to_world[index], np.float64))
            d = _query_distance(engine, local.reshape(-1, 3), bound).reshape(n_frames, n_points)
            np.minimum(best, d, out=best)
        for surface in deforming:
            if len(surface.faces) == 0:
                continue
            for f in range(n_frames):
                engine = _point_mesh(surface.vertices[f], surface.faces)
                np.minimum(best[f], _query_distance(engine, points[f], bound), out=best[f])
        return best

    def label(
        self,
        points: np.ndarray,
        part_to_world: Sequence[np.ndarray] | np.ndarray,
        *,
        valid: np.ndarray | None = None,
        deforming: Sequence[DeformingSurface] = (),
    ) -> DistanceLabels:
        """Distances (mm) and contact for the frames where ``valid`` (default: all) is true."""
        points = np.asarray(points, dtype=np.float64)
        n_frames, n_points = points.shape[:2]
        valid = np.ones(n_frames, bool) if valid is None else np.asarray(valid, bool)
        distance_mm = np.full((n_frames, n_points), np.nan, np.float32)
        contact = np.zeros((n_frames, n_points), bool)
        rows = np.flatnonzero(valid)
        if len(rows):
            sub_deforming = [DeformingSurface(s.name, np.asarray(s.vertices)[rows], s.faces) for s in deforming]
            d_m = self.distance_m(points[rows], [np.asarray(p)[rows] for p in part_to_world], deforming=sub_deforming)
            d_mm = d_m * 1000.0
            contact[rows] = d_mm < self.threshold_mm
            distance_mm[rows] = np.minimum(d_mm, self.clamp_mm)
        return DistanceLabels(distance_mm=distance_mm, contact=contact, valid=valid)


def pose_matrix(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """(F, 4, 4) rigid transforms from rotation matrices (F, 3, 3) and translations (F, 3)."""
    rotation = np.asarray(rotation, np.float64)
    out = np.zeros(rotation.shape[:-2] + (4, 4))
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out

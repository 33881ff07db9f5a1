"""The MANO UV chart (`MANO_UV_{left,right}.obj`, from the MANO website, passed with --mano-uv) and per-vertex
pressure sampled from a released UV pressure map.

Sampling (formats/egopressure.md 6, the toolkit's own drawing of the chart): texel column = u (W - 1), row =
(1 - v)(H - 1), bilinear between the four nearest texels, clamped at the map's border. Seam rule: a vertex on a
UV seam has several (u, v) (one per chart it borders); its pressure is the MAX over them, the conservative
choice (a seam vertex touching the pad shows its load on at least one chart; the other side of the seam may be
an unloaded texel of another chart)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from converters.egopressure.release import NUM_VERTS
from hope_data.errors import HopeError

SEAM_RULE = "max over the vertex's (u, v) corners; bilinear, col = u (W-1), row = (1-v) (H-1), clamped at the border"


@dataclass
class ManoUV:
    path: Path
    face_v: np.ndarray  # (F, 3) vertex index of each face corner
    face_vt: np.ndarray  # (F, 3) texture-coordinate index of each face corner
    vt: np.ndarray  # (T, 2) (u, v)
    corner_vertex: np.ndarray  # (K,) the vertex of each distinct (vertex, vt) pair
    corner_uv: np.ndarray  # (K, 2) its (u, v)

    @property
    def seam_vertices(self) -> int:
        return int(np.count_nonzero(np.bincount(self.corner_vertex, minlength=NUM_VERTS) > 1))


def read_mano_uv(path: Path) -> ManoUV:
    """Parse an OBJ with `v`, `vt` and `f v/vt[/vn]` lines; HopeError naming the field that breaks it."""
    path = Path(path)
    if not path.is_file():
        raise HopeError(f"{path}: --mano-uv file is missing")
    n_v, vt, fv, fvt = 0, [], [], []
    for line in path.read_text(errors="replace").splitlines():
        head, _, rest = line.partition(" ")
        if head == "v":
            n_v += 1
        elif head == "vt":
            vt.append([float(x) for x in rest.split()[:2]])
        elif head == "f":
            corners = [c.split("/") for c in rest.split()]
            if len(corners) != 3 or any(len(c) < 2 or not c[1] for c in corners):
                raise HopeError(f"{path}: field 'f' line {line!r} is not a triangle with v/vt indices")
            fv.append([int(c[0]) - 1 for c in corners])
            fvt.append([int(c[1]) - 1 for c in corners])
    if n_v != NUM_VERTS:
        raise HopeError(f"{path}: field 'v' has {n_v} vertices, expected MANO's {NUM_VERTS}")
    face_v, face_vt, vt = np.array(fv, np.int64), np.array(fvt, np.int64), np.array(vt, np.float64)
    if not len(face_v) or face_vt.max() >= len(vt) or face_vt.min() < 0 or face_v.min() < 0:
        raise HopeError(f"{path}: field 'f' indexes outside the {len(vt)} vt entries or {n_v} vertices")
    if not ((vt >= -1e-6) & (vt <= 1 + 1e-6)).all():
        raise HopeError(f"{path}: field 'vt' holds coordinates outside [0, 1]")
    pairs = np.unique(np.stack([face_v.ravel(), face_vt.ravel()], 1), axis=0)
    if np.unique(pairs[:, 0]).size != NUM_VERTS:
        raise HopeError(f"{path}: field 'f': {NUM_VERTS - np.unique(pairs[:, 0]).size} vertices have no (u, v)")
    return ManoUV(path, face_v, face_vt, vt, pairs[:, 0], vt[pairs[:, 1]])


def check_faces(uv: ManoUV, mano_faces: np.ndarray, mano_path) -> None:
    """The UV file's triangles must be the MANO file's (as vertex sets, winding aside): else its vertex order
    is not MANO's and every sampled pressure would land on another vertex."""
    ours = {tuple(sorted(f)) for f in uv.face_v.tolist()}
    theirs = {tuple(sorted(f)) for f in np.asarray(mano_faces).tolist()}
    if ours != theirs:
        raise HopeError(f"{uv.path}: field 'f': {len(ours ^ theirs)} triangles differ from {mano_path}'s: the UV "
                        "file's vertex order is not this MANO model's")


def sample_vertex_pressure(maps: np.ndarray, uv: ManoUV) -> np.ndarray:
    """(n, H, W) maps -> (n, 778) per-vertex values by the seam rule (module docstring)."""
    n, h, w = maps.shape
    col = np.clip(uv.corner_uv[:, 0] * (w - 1), 0, w - 1)
    row = np.clip((1.0 - uv.corner_uv[:, 1]) * (h - 1), 0, h - 1)
    c0 = np.minimum(np.floor(col).astype(np.int64), w - 2)
    r0 = np.minimum(np.floor(row).astype(np.int64), h - 2)
    fc, fr = (col - c0).astype(np.float32), (row - r0).astype(np.float32)
    flat = maps.reshape(n, -1)
    base = r0 * w + c0
    top = flat[:, base] * (1 - fc) + flat[:, base + 1] * fc
    bottom = flat[:, base + w] * (1 - fc) + flat[:, base + w + 1] * fc
    corner = top * (1 - fr) + bottom * fr  # (n, K)
    starts = np.flatnonzero(np.r_[True, np.diff(uv.corner_vertex) != 0])  # corners sorted by vertex, each has one
    return np.maximum.reduceat(corner, starts, axis=1).astype(np.float32)

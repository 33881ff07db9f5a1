"""A MOW object model as MOW's and HACO's code see it: read and normalised as neural_renderer's ``load_obj``,
optionally made watertight (HACO), centred on its vertex mean with y negated and the winding reversed (MOW's
``center_vertices``)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from hope_data.errors import HopeError

WATERTIGHT_DIR = "watertight_models"  # HACO's download ships these beside images/ and models/


def read_obj_like_neural_renderer(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Every 'v' line (x y z) and every 'f' line fan-triangulated (v0, vi, vi+1), as neural_renderer's
    load_obj reads them. Hand-written: the normalisation below needs the raw vertex list, which mesh
    loaders reorder or duplicate (texture seams, merging)."""
    verts, faces = [], []
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise HopeError(f"{path}: object model unreadable ({e})") from None
    for n, line in enumerate(text.splitlines(), 1):
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "v":
            try:
                verts.append([float(x) for x in tok[1:4]])
            except ValueError:
                raise HopeError(f"{path}: line {n}: vertex is not three numbers") from None
            if len(verts[-1]) != 3:
                raise HopeError(f"{path}: line {n}: vertex is not three numbers")
        elif tok[0] == "f":
            try:
                given = [int(x.split("/")[0]) for x in tok[1:]]
            except ValueError:
                raise HopeError(f"{path}: line {n}: face index is not an integer") from None
            # OBJ's relative (negative) indices count back from the last vertex read so far
            idx = [i - 1 if i > 0 else len(verts) + i for i in given]
            if len(idx) < 3 or 0 in given or min(idx) < 0:
                raise HopeError(f"{path}: line {n}: face needs three or more valid vertex indices")
            faces += [(idx[0], idx[k], idx[k + 1]) for k in range(1, len(idx) - 1)]
    if not verts or not faces:
        raise HopeError(f"{path}: object model has {len(verts)} vertices and {len(faces)} faces, expected both")
    v, f = np.asarray(verts, np.float64), np.asarray(faces, np.int64)
    if f.max() >= len(v):
        raise HopeError(f"{path}: a face refers to vertex {f.max() + 1}, the model has {len(v)}")
    if not np.all(np.isfinite(v)):
        raise HopeError(f"{path}: object model has NaN or infinite vertices")
    return v, f


def normalise_like_neural_renderer(v: np.ndarray, where: str) -> np.ndarray:
    """neural_renderer load_obj(normalization=True): longest bounding-box side to [-1, 1], box-centred."""
    v = v - v.min(axis=0)
    extent = float(np.abs(v).max())
    if not extent > 0:
        raise HopeError(f"{where}: object model is a single point (zero extent)")
    v = 2.0 * v / extent
    return v - v.max(axis=0) / 2.0


def center_vertices(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MOW's center_vertices: subtract the vertex mean, negate y, reverse the face winding."""
    v = v - v.mean(axis=0)
    v[:, 1] *= -1.0
    return v, f[:, ::-1].copy()


def make_watertight(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, str]:
    """trimesh stand-in for HACO's point_cloud_utils.make_mesh_watertight: merge seams, fill small
    holes; if still open, fall back to the convex hull. Returns the method used."""
    import trimesh

    mesh = trimesh.Trimesh(v, f, process=False)
    if mesh.is_watertight:
        return v, f, "already_watertight"
    mesh = trimesh.Trimesh(v, f, process=True)  # merge duplicate vertices so seams close
    trimesh.repair.fill_holes(mesh)
    if mesh.is_watertight:
        return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64), "trimesh_fill_holes"
    hull = mesh.convex_hull
    return np.asarray(hull.vertices, np.float64), np.asarray(hull.faces, np.int64), "trimesh_convex_hull"


def load_haco_watertight(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """HACO's shipped watertight model (already normalised), re-loaded and repaired as HACO does."""
    import trimesh

    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as e:  # trimesh raises many types for a broken file
        raise HopeError(f"{path}: watertight model unreadable ({type(e).__name__}: {e})") from None
    trimesh.repair.fix_normals(mesh)
    trimesh.repair.fix_inversion(mesh)
    trimesh.repair.fill_holes(mesh)
    if len(mesh.faces) == 0:
        raise HopeError(f"{path}: watertight model has no faces")
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)


def object_rest_mesh(raw: Path, instance: str, watertight: bool) -> tuple[np.ndarray, np.ndarray, str]:
    """The object in MOW's rest frame (normalised, optionally watertight, centred, y negated)."""
    path = raw / "models" / f"{instance}.obj"
    if not path.is_file():
        raise HopeError(f"{path}: object model is missing (poses.json field 'obj_url')")
    v, f = read_obj_like_neural_renderer(path)
    v = normalise_like_neural_renderer(v, str(path))
    method = "as_released"
    if watertight:
        shipped = raw / WATERTIGHT_DIR / f"{instance}.obj"
        if shipped.is_file():
            (v, f), method = load_haco_watertight(shipped), "haco_watertight_models"
        else:
            v, f, method = make_watertight(v, f)
    # HACO centres the watertight mesh on its own vertex mean (it calls center_vertices after repair)
    v, f = center_vertices(v, f)
    return v, f, method

"""Mesh basics: input checks, triangle and vertex areas (numpy or torch), vertex normals and edges."""
from __future__ import annotations

import sys

import numpy as np
import scipy.sparse as sp


def _check_mesh(verts, faces) -> tuple[np.ndarray, np.ndarray]:
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces)
    if verts.ndim != 2 or verts.shape[1] != 3:
        raise ValueError(f"verts must have shape (V, 3), got {verts.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"faces must be an integer array of shape (F, 3), got {faces.dtype} {faces.shape}")
    faces = faces.astype(np.int64, copy=False)
    if faces.size and (faces.min() < 0 or faces.max() >= len(verts)):
        raise ValueError(f"faces index vertices outside 0..{len(verts) - 1}")
    return verts, faces


def _is_torch(x) -> bool:
    torch = sys.modules.get("torch")  # never import torch just to find out
    return torch is not None and isinstance(x, torch.Tensor)


def triangle_areas(verts, faces):
    """Area of each triangle, (..., F), for verts (..., V, 3) numpy or torch."""
    if _is_torch(verts):
        import torch

        f = torch.as_tensor(np.asarray(faces), dtype=torch.long, device=verts.device)
        tri = verts[..., f, :]
        return 0.5 * torch.linalg.vector_norm(
            torch.linalg.cross(tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :]), dim=-1
        )
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    tri = verts[..., faces, :]
    return 0.5 * np.linalg.norm(np.cross(tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :]), axis=-1)


def vertex_areas(verts, faces):
    """One third of the incident triangle areas per vertex [m^2]: (V,) for (V, 3), (B, V) for (B, V, 3).

    Accepts numpy or torch (differentiable) vertices. The areas sum to the mesh's surface area,
    so an aggregate force is ``sum(pressure_kpa * 1000 * vertex_areas)`` in newtons.
    """
    faces_np = np.asarray(faces.cpu() if _is_torch(faces) else faces, dtype=np.int64)
    areas = triangle_areas(verts, faces_np)  # (..., F)
    n_verts = verts.shape[-2]
    if _is_torch(verts):
        import torch

        corner = torch.as_tensor(faces_np.reshape(-1), dtype=torch.long, device=verts.device)
        per_corner = (areas / 3.0).unsqueeze(-1).expand(*areas.shape, 3).reshape(*areas.shape[:-1], -1)
        out = torch.zeros(*areas.shape[:-1], n_verts, dtype=areas.dtype, device=verts.device)
        return out.index_add_(out.dim() - 1, corner, per_corner)
    incidence = sp.csr_matrix(
        (np.full(faces_np.size, 1.0 / 3.0), (faces_np.reshape(-1), np.repeat(np.arange(len(faces_np)), 3))),
        shape=(n_verts, len(faces_np)),
    )
    flat = areas.reshape(-1, areas.shape[-1])  # (B, F)
    return np.asarray(incidence @ flat.T).T.reshape(*areas.shape[:-1], n_verts)


def vertex_normals(verts, faces) -> np.ndarray:
    """Unit area-weighted vertex normals (V, 3) following the face winding; zero for unused vertices."""
    verts, faces = _check_mesh(verts, faces)
    tri = verts[faces]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = 2 * area: area weighting
    normals = np.zeros_like(verts)
    for k in range(3):
        np.add.at(normals, faces[:, k], face_n)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)


def mesh_edges(faces) -> np.ndarray:
    """Unique undirected edges (E, 2), each as (low, high) vertex index."""
    faces = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e.sort(axis=1)
    return np.unique(e, axis=0)

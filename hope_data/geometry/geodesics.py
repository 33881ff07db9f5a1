"""Edge-graph geodesic distances and the sparse Gaussian smoothing operator built from them (OpenTouch lifting)."""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from hope_data.geometry.meshes import _check_mesh, mesh_edges


def _edge_graph(verts: np.ndarray, faces: np.ndarray) -> sp.csr_matrix:
    edges = mesh_edges(faces)
    length = np.linalg.norm(verts[edges[:, 0]] - verts[edges[:, 1]], axis=1)
    # a zero weight would read as "no edge" in a sparse graph; coincident vertices stay joined
    length = np.maximum(length, np.finfo(np.float64).tiny)
    n = len(verts)
    return sp.csr_matrix((length, (edges[:, 0], edges[:, 1])), shape=(n, n))


def geodesic_distances(verts, faces, max_distance: float, *, chunk_entries: int = 4_000_000) -> sp.csr_matrix:
    """Shortest-path distances along mesh edges [m], as a symmetric (V, V) csr matrix.

    Only pairs within ``max_distance`` are stored; an absent entry means "farther". The diagonal
    (distance 0) is stored as explicit zeros, so do not call ``eliminate_zeros`` on the result.
    Paths run along triangle edges only (Dijkstra on the edge graph), so they overestimate the
    true surface geodesic: exact along an edge chain, up to about 8% on a well-shaped triangle
    mesh (up to sqrt(2) in the worst direction of a regular grid split by parallel diagonals).
    Vertices that are only coincident, not joined by a face, are not connected.
    """
    verts, faces = _check_mesh(verts, faces)
    if not max_distance >= 0:
        raise ValueError(f"max_distance must be >= 0, got {max_distance}")
    graph = _edge_graph(verts, faces)
    n = len(verts)
    step = max(1, chunk_entries // max(n, 1))  # bounds the dense (step, V) Dijkstra block
    indptr = [np.zeros(1, dtype=np.int64)]
    indices, data = [], []
    for start in range(0, n, step):
        rows = np.arange(start, min(n, start + step))
        block = dijkstra(graph, directed=False, indices=rows, limit=max_distance)
        r, c = np.nonzero(np.isfinite(block))
        indices.append(c)
        data.append(block[r, c])
        indptr.append(indptr[-1][-1] + np.cumsum(np.bincount(r, minlength=len(rows))))
    return sp.csr_matrix(
        (np.concatenate(data), np.concatenate(indices), np.concatenate(indptr)), shape=(n, n)
    )


def gaussian_smoothing_operator(
    verts, faces, sigma: float = 0.005, iterations: int = 2, truncate: float = 3.0
) -> sp.csr_matrix:
    """Sparse (V, V) smoothing operator S: smoothing a per-vertex field x (V,) or (V, N) is ``S @ x``.

    One pass is the row-normalised Gaussian of the edge-graph geodesic distance,
    ``w_ij = exp(-d_ij^2 / (2 sigma^2))`` for ``d_ij <= truncate * sigma``; ``iterations`` passes
    are the operator's power. Rows sum to 1, so a constant field is preserved. Build it once per
    mesh (template) and reuse it for every frame.
    """
    if not sigma > 0:
        raise ValueError(f"sigma must be > 0, got {sigma}")
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    dist = geodesic_distances(verts, faces, truncate * sigma)
    weights = dist.copy()
    weights.data = np.exp(-0.5 * (dist.data / sigma) ** 2)
    one_pass = sp.diags(1.0 / np.asarray(weights.sum(axis=1)).ravel()) @ weights
    operator = sp.identity(dist.shape[0], format="csr")
    for _ in range(iterations):
        operator = operator @ one_pass
    return sp.csr_matrix(operator)

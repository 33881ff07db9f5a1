"""Geometry kernels shared by the converters, the model and the renderer.

Everything is in metres. Meshes are ``verts (V, 3)`` float and ``faces (F, 3)`` int arrays.

- ``vertex_areas``: a third of the incident triangle areas, so force [N] = sum(kPa * 1000 * m^2).
- ``geodesic_distances`` / ``gaussian_smoothing_operator``: edge-graph geodesics and the sparse
  Gaussian smoothing operator built from them (OpenTouch lifting, sigma = 5 mm, K = 2).
- ``palmar_vertex_mask``: palm-side vertices of a flat-hand template from its own normals.
- ``PointMeshDistance`` / ``point_triangle_distance``: exact unsigned point-to-triangle distance
  (the HACO contact rule), with an acceleration structure built once per mesh (libigl's compiled
  AABB tree when installed, else a numpy search) and, for clamped queries, a lattice of bounds.
"""
from __future__ import annotations

import itertools
import sys

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

__all__ = [
    "triangle_areas",
    "vertex_areas",
    "vertex_normals",
    "mesh_edges",
    "geodesic_distances",
    "gaussian_smoothing_operator",
    "palm_normal_from_joints",
    "palmar_vertex_mask",
    "point_triangle_distance",
    "PointMeshDistance",
]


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


# ----------------------------------------------------------------------------------------------
# Areas and normals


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


# ----------------------------------------------------------------------------------------------
# Geodesics and smoothing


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


# ----------------------------------------------------------------------------------------------
# Palm side


def _outward_sign(verts: np.ndarray, faces: np.ndarray) -> float:
    """+1 if the winding's normals point out of the enclosed volume, -1 if inward."""
    tri = verts[faces] - verts.mean(axis=0)
    volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum()
    return -1.0 if volume < 0 else 1.0


def palm_normal_from_joints(wrist, index_mcp, pinky_mcp, side: str = "right") -> np.ndarray:
    """Unit palm normal (out of the palm) from three joint positions of a flat hand.

    A right palm seen face-on with the fingers up has the index side on the right, so the normal
    towards the viewer is (index - wrist) x (pinky - wrist); a left hand is the mirror image.
    """
    wrist = np.asarray(wrist, dtype=np.float64)
    n = np.cross(np.asarray(index_mcp, dtype=np.float64) - wrist, np.asarray(pinky_mcp, dtype=np.float64) - wrist)
    if side == "left":
        n = -n
    elif side != "right":
        raise ValueError(f"side must be 'right' or 'left', got {side!r}")
    return n / np.linalg.norm(n)


def palmar_vertex_mask(verts, faces, palm_normal, *, min_cosine: float = 0.0) -> np.ndarray:
    """Boolean (V,) mask of palm-side vertices of a flat-hand template.

    A vertex is palmar when its outward unit normal n satisfies ``n . palm_normal > min_cosine``.
    Normals follow the face winding, flipped as a whole if the mesh's signed volume is negative
    (inward winding), so the mask does not depend on the winding convention (left files reverse
    it). ``palm_normal`` points out of the palm in the template's frame: take it from the joints
    (``hope_data.mano.palm_side``), never from the mesh's shape (a skew statistic that is right on the
    stand-in points out of the back of the real MANO template). Compute it once on the template and
    index any posed frame with it.
    """
    verts, faces = _check_mesh(verts, faces)
    palm_normal = np.asarray(palm_normal, dtype=np.float64)
    palm_normal = palm_normal / np.linalg.norm(palm_normal)
    normals = vertex_normals(verts, faces) * _outward_sign(verts, faces)
    return normals @ palm_normal > min_cosine


# ----------------------------------------------------------------------------------------------
# Point-to-triangle distance
#
# Arrays are laid out component-first, (k, M), so every per-pair quantity is contiguous.
# Triangles are packed once as 16 rows: a (3), ab (3), ac (3), |ab|^2, |ac|^2, ab.ac,
# 1/|ab|^2, 1/|ac|^2, 1/|bc|^2, 1/|ab x ac|^2. In Ericson's region test (Real-Time Collision
# Detection, 5.1.5) every denominator is one of these per-triangle constants, so per pair only
# ap.ab, ap.ac and ap.ap are computed.

_AA, _BB, _ABAC, _INV_AA, _INV_BB, _INV_BC, _INV_CROSS = range(9, 16)


def _pack_triangles(tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(16, F) packed triangles and a (F,) mask of degenerate (near zero-area) ones."""
    a = tris[:, 0]
    ab = tris[:, 1] - a
    ac = tris[:, 2] - a
    aa = np.einsum("ij,ij->i", ab, ab)
    bb = np.einsum("ij,ij->i", ac, ac)
    abac = np.einsum("ij,ij->i", ab, ac)
    bc2 = aa + bb - 2.0 * abac
    cross = np.cross(ab, ac)
    cross2 = np.einsum("ij,ij->i", cross, cross)
    longest2 = np.maximum(np.maximum(aa, bb), bc2)
    # a near-zero area makes the interior formula unstable: such triangles are measured as segments
    degenerate = cross2 <= 1e-14 * longest2**2

    def inv(x):
        return np.divide(1.0, x, out=np.zeros_like(x), where=x > 0)

    packed = np.vstack([a.T, ab.T, ac.T, aa, bb, abac, inv(aa), inv(bb), inv(bc2), inv(cross2)])
    packed[_INV_CROSS, degenerate] = 0.0
    return np.ascontiguousarray(packed), degenerate


def _barycentric_vw(d1, d2, t):
    """Ericson's closest point as a + v*ab + w*ac, for ap.ab = d1, ap.ac = d2 and packed t (16, M)."""
    d3, d4 = d1 - t[_AA], d2 - t[_ABAC]  # bp.ab, bp.ac
    d5, d6 = d1 - t[_ABAC], d2 - t[_BB]  # cp.ab, cp.ac
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    # interior, then the regions from lowest to highest priority, so the first region that holds wins
    v = vb * t[_INV_CROSS]
    w = vc * t[_INV_CROSS]
    m = (va <= 0) & (d4 >= d3) & (d5 >= d6)  # edge BC
    s = (d4 - d3) * t[_INV_BC]
    v = np.where(m, 1.0 - s, v)
    w = np.where(m, s, w)
    m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)  # edge AC
    v = np.where(m, 0.0, v)
    w = np.where(m, d2 * t[_INV_BB], w)
    m = (d6 >= 0) & (d5 <= d6)  # vertex C
    v = np.where(m, 0.0, v)
    w = np.where(m, 1.0, w)
    m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)  # edge AB
    v = np.where(m, d1 * t[_INV_AA], v)
    w = np.where(m, 0.0, w)
    m = (d3 >= 0) & (d4 <= d3)  # vertex B
    v = np.where(m, 1.0, v)
    w = np.where(m, 0.0, w)
    m = (d1 <= 0) & (d2 <= 0)  # vertex A
    v = np.where(m, 0.0, v)
    w = np.where(m, 0.0, w)
    return v, w


def _closest_on_segments(p: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Closest points (3, M) on the three edges of degenerate triangles, i.e. on the triangles."""
    a = t[0:3]
    b = a + t[3:6]
    c = a + t[6:9]
    best, best_sq = None, None
    for s0, s1 in ((a, b), (a, c), (b, c)):
        d = s1 - s0
        dd = (d * d).sum(axis=0)
        u = np.divide(((p - s0) * d).sum(axis=0), dd, out=np.zeros_like(dd), where=dd > 0)
        q = s0 + np.clip(u, 0.0, 1.0) * d
        sq = ((p - q) ** 2).sum(axis=0)
        if best is None:
            best, best_sq = q, sq
        else:
            closer = sq < best_sq
            best = np.where(closer, q, best)
            best_sq = np.where(closer, sq, best_sq)
    return best


def _closest_points(p: np.ndarray, t: np.ndarray, degenerate: np.ndarray) -> np.ndarray:
    """Closest point (3, M) on triangle t[:, i] to point p[:, i]."""
    ap = p - t[0:3]
    d1 = ap[0] * t[3] + ap[1] * t[4] + ap[2] * t[5]
    d2 = ap[0] * t[6] + ap[1] * t[7] + ap[2] * t[8]
    v, w = _barycentric_vw(d1, d2, t)
    closest = t[0:3] + v * t[3:6] + w * t[6:9]
    if degenerate.any():
        closest[:, degenerate] = _closest_on_segments(p[:, degenerate], t[:, degenerate])
    return closest


def _squared_distances(p: np.ndarray, t: np.ndarray, degenerate: np.ndarray) -> np.ndarray:
    """Squared distance (M,) from p[:, i] to triangle t[:, i], without forming the closest point."""
    ap = p - t[0:3]
    d1 = ap[0] * t[3] + ap[1] * t[4] + ap[2] * t[5]
    d2 = ap[0] * t[6] + ap[1] * t[7] + ap[2] * t[8]
    v, w = _barycentric_vw(d1, d2, t)
    sq = (ap * ap).sum(axis=0) - 2.0 * (v * d1 + w * d2) + v * (v * t[_AA] + 2.0 * w * t[_ABAC]) + w * w * t[_BB]
    if degenerate.any():
        q = _closest_on_segments(p[:, degenerate], t[:, degenerate])
        sq[degenerate] = ((p[:, degenerate] - q) ** 2).sum(axis=0)
    return np.maximum(sq, 0.0)


def point_triangle_distance(points, tris, *, return_closest: bool = False):
    """Exact unsigned distance from points (..., 3) to the paired triangles (..., 3, 3).

    Ericson's region-based closest point; degenerate (zero-area) triangles are measured as the
    segments or point they collapse to, never NaN. Returns distance (...,), and with
    ``return_closest`` also the closest points (..., 3).
    """
    points = np.asarray(points, dtype=np.float64)
    tris = np.asarray(tris, dtype=np.float64)
    points, tris = np.broadcast_arrays(points[..., None, :], tris)
    shape = points.shape[:-2]
    p = np.ascontiguousarray(points[..., 0, :].reshape(-1, 3).T)
    packed, degenerate = _pack_triangles(tris.reshape(-1, 3, 3))
    closest = _closest_points(p, packed, degenerate)
    distance = np.sqrt(((p - closest) ** 2).sum(axis=0)).reshape(shape)
    if return_closest:
        return distance, closest.T.reshape(*shape, 3)
    return distance


def _split_to_radius(tris: np.ndarray, target: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bisect triangles at their longest edge until every piece's bounding radius is <= target.

    Returns (parent face, centroid, radius) per piece. Pieces are only search proxies: distances
    are always measured to the whole parent triangle.
    """
    parent = np.arange(len(tris))
    out_parent, out_centroid, out_radius = [], [], []
    while len(tris):
        centroid = tris.mean(axis=1)
        radius = np.linalg.norm(tris - centroid[:, None, :], axis=2).max(axis=1)
        small = radius <= target
        out_parent.append(parent[small])
        out_centroid.append(centroid[small])
        out_radius.append(radius[small])
        tris, parent = tris[~small], parent[~small]
        if not len(tris):
            break
        edge = np.linalg.norm(tris[:, [1, 2, 0]] - tris, axis=2)  # edges 01, 12, 20
        order = (np.argmax(edge, axis=1)[:, None] + np.arange(3)) % 3  # longest edge -> corners 0, 1
        t = np.take_along_axis(tris, order[:, :, None], axis=1)
        mid = 0.5 * (t[:, 0] + t[:, 1])
        tris = np.concatenate([np.stack([t[:, 0], mid, t[:, 2]], axis=1), np.stack([mid, t[:, 1], t[:, 2]], axis=1)])
        parent = np.concatenate([parent, parent])
    return np.concatenate(out_parent), np.concatenate(out_centroid), np.concatenate(out_radius)


# Engine choice, measured on a 10k-face torus with 778 points (benchmarks/bench_geometry.py):
# libigl's compiled AABB tree answers an exact query in about 1-2 us per point, 10-25x faster than
# the numpy proxy search below, which stays as the fallback and the reference. A per-cell
# candidate list (CSR over a lattice) was measured and rejected: with 2 mm cells a point 0-50 mm
# from the surface still needs ~80 candidate faces (~160 at 4 mm), so the lists for the ~1e6 cells
# within a 50 mm clamp would hold ~1e8 entries. What does pay is the list-free half of that idea,
# ``_ClampGrid``: lower bounds at lattice nodes decide most far points with no search at all.

_GRID_NODES = 1 << 17  # lattice size cap: bounds the clamp grid's build (~0.1-0.3 s) and memory
_GRID_MIN_POINTS = 512  # a query_within call this large (one hand) builds the grid for its bound
_CHUNK_POINTS = 1024  # measured: libigl takes ~1.5x longer per point in calls of 1e5 points


def _load_igl():
    try:
        import igl
    except ImportError:
        return None
    return igl if hasattr(igl, "AABB") else None


class _IglEngine:
    """Exact closest points with libigl's AABB tree.

    libigl measures an exactly collinear triangle through a division by its zero area (errors of
    ~1e-8 m seen), so the faces ``_pack_triangles`` marks degenerate go into a second tree as
    their three edges, which are the whole of such a triangle.
    """

    def __init__(self, igl, verts: np.ndarray, faces: np.ndarray, degenerate: np.ndarray):
        self._verts = np.ascontiguousarray(verts, dtype=np.float64)
        self._parts = []  # (tree, elements, parent face of each element)
        good = np.flatnonzero(~degenerate)
        bad = np.flatnonzero(degenerate)
        edges = np.concatenate([faces[bad][:, [0, 1]], faces[bad][:, [1, 2]], faces[bad][:, [2, 0]]])
        for elements, parent in ((faces[good], good), (edges, np.tile(bad, 3))):
            if len(elements):
                elements = np.ascontiguousarray(elements, dtype=np.int64)
                tree = igl.AABB()
                tree.init(self._verts, elements)
                self._parts.append((tree, elements, parent))

    def closest(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(squared distance (N,), closest point (N, 3), face (N,)) for points p (N, 3)."""
        best = None
        for tree, elements, parent in self._parts:
            sq, index, point = tree.squared_distance(self._verts, elements, p)
            if best is None:
                best = [sq, point, parent[index]]
            else:
                closer = sq < best[0]
                best[0][closer], best[1][closer], best[2][closer] = sq[closer], point[closer], parent[index[closer]]
        return best[0], best[1], best[2]


class _ClampGrid:
    """Lower bounds L_n <= d(x_n) of the distance at lattice nodes x_n, capped at clamp + reach.

    The unsigned distance is 1-Lipschitz, so a point p whose nearest node gives
    ``L_n - |p - x_n| >= bound`` is at least ``bound`` from the mesh and needs no search; only the
    others get the exact query. Any bound <= ``clamp`` can use the grid. The lattice covers the
    mesh's box dilated by the clamp (beyond it the box test decides). Cheap node bounds first:
    with k the distance to the nearest search-proxy centroid (a point on the surface) and R the
    largest proxy radius, ``k - R <= d <= k``. Only nodes in the band where that leaves the
    decision open get an exact value; nodes whose points must be searched anyway
    (``k + reach < clamp``) keep the cheap bound.
    """

    def __init__(self, pmd: "PointMeshDistance", clamp: float):
        lo, hi = pmd._box
        size = hi - lo + 2.0 * clamp
        self.clamp = clamp
        self.step = max(clamp / 12.0, float(np.prod(size) / _GRID_NODES) ** (1.0 / 3.0), 1e-12)
        self.shape = tuple(int(s) for s in np.ceil(size / self.step).astype(np.int64) + 1)
        self.origin = lo - clamp
        reach = self.step * np.sqrt(3.0) / 2.0  # farthest a point of the lattice's box is from its nearest node
        cap = clamp + reach
        axes = [self.origin[a] + self.step * np.arange(self.shape[a]) for a in range(3)]
        nodes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        self.value = np.full(len(nodes), cap)
        gap = np.maximum(np.maximum(lo - nodes, nodes - hi), 0.0)
        near = np.flatnonzero(np.einsum("ij,ij->i", gap, gap) < cap * cap)
        tree, radius = pmd._proxy_search()
        k = tree.query(nodes[near], distance_upper_bound=cap + radius)[0]  # inf: no proxy in reach
        lower = np.minimum(np.maximum(k - radius, 0.0), cap)
        band = np.flatnonzero((lower < cap) & (k + reach >= clamp))
        # the numpy engine (~30 us a point) only pays for exact values where k - R is looser than
        # the lattice itself (R > reach: coarse meshes, whose queries are cheap anyway)
        if len(band) and (pmd._igl is not None or radius > reach):
            lower[band] = np.minimum(pmd._exact(nodes[near[band]], cap)[0], cap)
        self.value[near] = lower

    def undecided(self, p: np.ndarray, bound: float) -> np.ndarray:
        """Mask of points (N, 3) the node bounds cannot prove to be at least ``bound`` away."""
        index = np.rint((p - self.origin) * (1.0 / self.step)).astype(np.intp)
        flat = np.ravel_multi_index(index.T, self.shape, mode="clip")  # clipped: |p - x_n| still bounds it
        node = self.origin + self.step * np.stack(np.unravel_index(flat, self.shape), axis=1)
        off = p - node
        return self.value[flat] - np.sqrt(np.einsum("ij,ij->i", off, off)) < bound


class PointMeshDistance:
    """Exact unsigned distance from many points to one triangle mesh.

    Built once per mesh (pose the query points into the mesh's frame rather than rebuilding for
    a rigidly moving object). ``engine``: "igl" (libigl's compiled AABB tree), "numpy" (the
    pure-numpy search below, the reference) or "auto" (igl when installed). Both are exact.

    numpy search: each triangle, bisected where it is much larger than the typical one (slivers
    and huge faces would otherwise loosen every bound), is a centroid with a bounding radius r in
    one KD-tree. A point's distance is at most u = its distance to the nearest proxy centroid
    (which lies on a face), and a face can only be closer if one of its proxies' centroids lies
    within u + r. Those faces pass a second, tighter bound (distance to the face's plane combined
    with the in-plane distance to its bounding disc) before the exact kernel, nearest first, so u
    keeps shrinking.

    ``query_within`` first rejects points whose distance to the mesh's bounding box already
    proves them farther than the bound, then (for calls of a hand's size or more) those a lattice
    of distance lower bounds proves farther (``_ClampGrid``, built once per mesh and clamp), and
    searches exactly only the rest.
    """

    def __init__(self, verts, faces, *, neighbours: int = 16, max_proxies_per_face: float = 3.0, engine: str = "auto"):
        verts, faces = _check_mesh(verts, faces)
        if len(faces) == 0:
            raise ValueError("PointMeshDistance needs at least one face")
        if engine not in ("auto", "igl", "numpy"):
            raise ValueError(f"engine must be 'auto', 'igl' or 'numpy', got {engine!r}")
        igl = None if engine == "numpy" else _load_igl()
        if engine == "igl" and igl is None:
            raise ValueError("engine='igl' needs the libigl package (pip install libigl)")
        self._tris = verts[faces]
        self._packed, self._degenerate = _pack_triangles(self._tris)
        self._igl = None if igl is None else _IglEngine(igl, verts, faces, self._degenerate)
        self._neighbours = int(neighbours)
        self._max_proxies_per_face = float(max_proxies_per_face)
        self._proxies = None  # the numpy search structures: built now for that engine, else on first need
        if self._igl is None:
            self._proxy_search()
        self._clamp_grid: _ClampGrid | None = None
        used = verts[np.unique(faces)]
        self._box = (used.min(axis=0), used.max(axis=0))

    @property
    def num_faces(self) -> int:
        return self._packed.shape[1]

    @property
    def engine(self) -> str:
        return "numpy" if self._igl is None else "igl"

    def query(self, points):
        """Exact (distance (...,), closest point (..., 3), face index (...,)) for points (..., 3)."""
        return self._run(points, np.inf)

    def query_within(self, points, bound: float):
        """Like ``query``, but exact only below ``bound`` [m] (e.g. the converters' 50 mm clamp).

        Points at distance >= bound get distance == bound, closest point NaN and face -1, and
        mostly skip the exact work. Use it for clamped distances and contact tests.
        """
        bound = float(bound)
        if not bound > 0:
            raise ValueError(f"bound must be > 0, got {bound}")
        return self._run(points, bound)

    def _run(self, points, bound: float):
        points = np.asarray(points, dtype=np.float64)
        if points.shape[-1:] != (3,):
            raise ValueError(f"points must have shape (..., 3), got {points.shape}")
        shape = points.shape[:-1]
        p = np.ascontiguousarray(points.reshape(-1, 3))
        n = len(p)
        if not np.isfinite(bound) and not np.isfinite(p).all():  # query_within leaves them at the bound
            raise ValueError("points must be finite")
        distance = np.full(n, bound)
        closest = np.full((n, 3), np.nan)
        face = np.full(n, -1, dtype=np.int64)
        if np.isfinite(bound) and n >= _GRID_MIN_POINTS and (self._clamp_grid is None or self._clamp_grid.clamp < bound):
            self._clamp_grid = _ClampGrid(self, bound)
        for start in range(0, n, _CHUNK_POINTS):  # chunks keep the temporaries (and libigl) in cache
            part = slice(start, min(n, start + _CHUNK_POINTS))
            self._run_chunk(p[part], bound, distance[part], closest[part], face[part])
        return distance.reshape(shape), closest.reshape(*shape, 3), face.reshape(shape)

    def _run_chunk(self, p, bound, distance, closest, face):
        """Fill the chunk's output views for points p (N, 3)."""
        todo = np.arange(len(p))
        if np.isfinite(bound):
            lo, hi = self._box
            gap = np.maximum(np.maximum(lo - p, p - hi), 0.0)
            todo = np.flatnonzero(np.einsum("ij,ij->i", gap, gap) < bound * bound)
            grid = self._clamp_grid
            if grid is not None and grid.clamp >= bound and len(todo):
                todo = todo[grid.undecided(p[todo], bound)]
        if len(todo):
            d, q, f = self._exact(p[todo], bound)
            inside = d < bound
            todo = todo[inside]
            distance[todo], closest[todo], face[todo] = d[inside], q[inside], f[inside]

    def _exact(self, p: np.ndarray, bound: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(distance, closest (N, 3), face) for points p (N, 3); exact where distance < bound."""
        if self._igl is not None:
            sq, q, f = self._igl.closest(p)
            return np.sqrt(sq), q, f
        best_face = self._nearest_faces(p, bound)
        d = np.full(len(p), np.inf)
        q = np.full((len(p), 3), np.nan)
        found = np.flatnonzero(best_face >= 0)
        pt = np.ascontiguousarray(p[found].T)
        c = _closest_points(pt, self._packed[:, best_face[found]], self._degenerate[best_face[found]])
        d[found] = np.sqrt(((pt - c) ** 2).sum(axis=0))
        q[found] = c.T
        return d, q, best_face

    def _proxy_search(self):
        """(KD-tree of proxy centroids, largest proxy radius); also sets the per-proxy/face arrays."""
        if self._proxies is None:
            tris = self._tris
            centroid = tris.mean(axis=1)
            radius = np.linalg.norm(tris - centroid[:, None, :], axis=2).max(axis=1)
            normal = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
            length = np.linalg.norm(normal, axis=1, keepdims=True)
            normal = np.divide(normal, length, out=np.zeros_like(normal), where=length > 0)
            normal[self._degenerate] = 0.0  # the bound then falls back to the bounding sphere
            disc = np.ascontiguousarray(np.vstack([centroid.T, normal.T, radius]))  # (7, F)
            target = max(2.0 * float(np.median(radius)), 1e-12)
            while True:  # loosen the target until the proxies stay few
                proxy_face, proxy_centroid, proxy_radius = _split_to_radius(tris, target)
                if len(proxy_face) <= self._max_proxies_per_face * len(tris):
                    break
                target *= 1.5
            self._proxy_face, self._proxy_radius, self._disc = proxy_face, proxy_radius, disc
            self._proxies = (cKDTree(proxy_centroid), float(proxy_radius.max()))
        return self._proxies

    def _nearest_faces(self, p: np.ndarray, bound: float) -> np.ndarray:
        """Index of a closest face per point (N, 3), or -1 where none is closer than ``bound``."""
        tree, max_radius = self._proxy_search()
        n, n_proxies = len(p), len(self._proxy_face)
        result = np.full(n, -1, dtype=np.int64)
        limit = bound + max_radius
        k = min(self._neighbours, n_proxies)
        dd, ii = tree.query(p, k=k, distance_upper_bound=limit)
        dd, ii = dd.reshape(n, k), ii.reshape(n, k)
        rows = np.flatnonzero(np.isfinite(dd[:, 0]))  # the others have no face within the bound
        if not len(rows):
            return result
        p, dd, ii = p[rows], dd[rows], ii[rows]
        # the nearest proxy centroid lies on a face, so it bounds the distance from above
        best_sq = np.minimum(dd[:, 0], bound) ** 2
        best_face = self._proxy_face[ii[:, 0]]
        active = np.arange(len(rows))
        self._consider_neighbours(p.T, dd, ii, active, best_sq, best_face)
        if k < n_proxies:
            # a row whose k-th proxy is still within reach may hide a closer face: take all in reach
            reach = np.sqrt(best_sq) + max_radius
            active = np.flatnonzero(dd[:, -1] <= reach)
            if len(active):
                lists = tree.query_ball_point(p[active], reach[active] * (1 + 1e-12), return_sorted=False)
                counts = np.fromiter(map(len, lists), dtype=np.int64, count=len(lists))
                which = np.repeat(active, counts)
                proxy = np.fromiter(itertools.chain.from_iterable(lists), dtype=np.int64, count=int(counts.sum()))
                q = p[which].T
                cd = q - tree.data[proxy].T
                near = np.flatnonzero(
                    np.sqrt((cd * cd).sum(axis=0)) - self._proxy_radius[proxy] <= np.sqrt(best_sq[which])
                )
                self._consider_pairs(q[:, near], which[near], self._proxy_face[proxy[near]], best_sq, best_face)
        best_face[best_sq >= bound * bound] = -1
        result[rows] = best_face
        return result

    def _consider_neighbours(self, pt, dd, ii, rows, best_sq, best_face):
        """Candidate faces from a (R, K) block of proxy neighbours of points pt (3, R)."""
        valid = ii < len(self._proxy_face)
        proxy = np.where(valid, ii, 0)
        within = valid & (dd - self._proxy_radius[proxy] <= np.sqrt(best_sq[rows])[:, None])
        r, c = np.nonzero(within)  # row-major: pairs stay grouped by row
        self._consider_pairs(pt[:, r], rows[r], self._proxy_face[proxy[r, c]], best_sq, best_face)

    def _consider_pairs(self, q, which, faces, best_sq, best_face):
        """Exact distances for (point q (3, M), row, face) pairs, grouped by row, that can still
        beat the row's best; keep the minima in best_sq / best_face."""
        disc = self._disc[:, faces]
        v = q - disc[0:3]
        h = v[0] * disc[3] + v[1] * disc[4] + v[2] * disc[5]
        h2 = h * h
        e = np.maximum(np.sqrt(np.maximum((v * v).sum(axis=0) - h2, 0.0)) - disc[6], 0.0)
        keep = np.flatnonzero(h2 + e * e <= best_sq[which] * (1.0 + 1e-9))
        if not len(keep):
            return
        which, faces = which[keep], faces[keep]
        sq = _squared_distances(q[:, keep], self._packed[:, faces], self._degenerate[faces])
        starts = np.flatnonzero(np.r_[True, which[1:] != which[:-1]])
        seg_min = np.minimum.reduceat(sq, starts)
        hit = np.flatnonzero(sq == np.repeat(seg_min, np.diff(np.r_[starts, len(sq)])))
        _, first = np.unique(which[hit], return_index=True)
        hit = hit[first]
        better = hit[sq[hit] < best_sq[which[hit]]]
        best_sq[which[better]] = sq[better]
        best_face[which[better]] = faces[better]

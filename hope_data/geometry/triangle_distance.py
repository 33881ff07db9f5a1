"""Exact, vectorised point-to-triangle distance (Ericson's region test on packed triangles)."""
from __future__ import annotations

import numpy as np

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

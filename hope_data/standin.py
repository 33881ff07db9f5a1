"""Procedural stand-in hand written in the exact MANO pickle layout ("HOPE STAND-IN, NOT MANO").

No MANO data is used: the mesh is built from tubes. Canonical placement of the right hand
(metres): fingers point along -x, the palm faces -y (dorsal side +y), the thumb is on the +z
side, the wrist joint sits near (0.095, 0.006, 0.006) and the middle fingertip ~18 cm from the
wrist ring. The left file mirrors x.

Geometry variants (``VARIANTS``), so that rules are tested on hands whose shape statistics disagree:
"standin" as above; "dorsal-heavy" adds a hump over the back of the palm and the proximal digits,
so that the surface's skew along the palm axis points out of the back of the hand, as on the real
MANO template (where a skew heuristic returns the dorsal side); "rotated" turns the whole model by
a fixed rotation, so nothing may assume the canonical axes. ``palm_direction(variant)`` is the
construction's palm direction (the ground truth a test compares derived rules with).

Topology: 778 vertices, 1538 faces, one open surface (a disk: Euler characteristic 1) whose only
boundary is a 16-vertex wrist ring carrying MANO's wrist-cap vertex ids (so `closed_faces` makes
it watertight); fingertip apexes carry smplx's tip ids 744, 320, 443, 554, 671. Built as an
elliptical palm tube from the wrist ring up to a "knuckle walk" that runs over the base rings
of the five digit tubes (8 vertices per ring, shared rim vertices at the finger crotches, a
short web between thumb and index), zipped ring to ring; each digit ends in a rounded cap.

File layout (as the released files): a protocol-2 dict pickle with `shapedirs` as a chumpy
`Select` over a `Ch` holding (778,3,20) (written through throwaway fake chumpy modules),
`J_regressor` a scipy csc matrix, uint32 `f` and `kintree_table` (root 4294967295), old module
paths `scipy.sparse.csc` / `numpy.core.multiarray`. The left file keeps the right's `shapedirs`
(the released-file bug) and the right's `f` (every library reverses left faces itself).
"""

from __future__ import annotations

import contextlib
import pickle
import sys
import types
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from hope_data.mano import FINGERTIP_VERTEX_IDS, MANO_PARENTS, WRIST_CAP_FACES

STANDIN_LABEL = "HOPE STAND-IN, NOT MANO"
NUM_VERTS = 778
M = 4  # half the ring size of a digit (8 vertices per ring)
WRIST_OFFSET = np.array([0.095, 0.006, 0.006])
VARIANTS = ("standin", "dorsal-heavy", "rotated")
PALM_DIRECTION = np.array([0.0, -1.0, 0.0])  # canonical right hand: the palm faces -y
# "rotated": a fixed turn about a skew axis (60 degrees)
_VARIANT_ROTATION = np.array([[0.6666667, -0.3333333, 0.6666667],
                              [0.6666667, 0.6666667, -0.3333333],
                              [-0.3333333, 0.6666667, 0.6666667]])

# digit name -> (joint ids proximal..distal, tip vertex id)
DIGITS = {
    "thumb": ((14, 15), FINGERTIP_VERTEX_IDS[0]),
    "index": ((1, 2, 3), FINGERTIP_VERTEX_IDS[1]),
    "middle": ((4, 5, 6), FINGERTIP_VERTEX_IDS[2]),
    "ring": ((10, 11, 12), FINGERTIP_VERTEX_IDS[3]),
    "pinky": ((7, 8, 9), FINGERTIP_VERTEX_IDS[4]),
}


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _ring(center, a, u, ra, ru, n):
    th = 2 * np.pi * np.arange(n) / n
    return center + ra * np.cos(th)[:, None] * a + ru * np.sin(th)[:, None] * u


class _Builder:
    def __init__(self):
        self.verts: list[np.ndarray] = []
        self.faces: list[tuple[int, int, int]] = []
        self.part: list[str] = []

    def add(self, pts, part):
        start = len(self.verts)
        self.verts.extend(np.asarray(pts, dtype=np.float64))
        self.part.extend([part] * len(pts))
        return list(range(start, start + len(pts)))

    def zip(self, lo: list[int], hi: list[int], f_lo=None, f_hi=None):
        """Triangulate between two closed loops (lo proximal, hi distal), same start and sense."""
        f_lo = np.arange(len(lo)) / len(lo) if f_lo is None else f_lo
        f_hi = np.arange(len(hi)) / len(hi) if f_hi is None else f_hi
        i = j = 0
        while i < len(lo) or j < len(hi):
            next_lo = f_lo[i + 1] if i + 1 < len(lo) else 1.0
            next_hi = f_hi[j + 1] if j + 1 < len(hi) else 1.0
            if j >= len(hi) or (i < len(lo) and next_lo <= next_hi):
                self.faces.append((lo[i % len(lo)], lo[(i + 1) % len(lo)], hi[j % len(hi)]))
                i += 1
            else:
                self.faces.append((lo[i % len(lo)], hi[(j + 1) % len(hi)], hi[j % len(hi)]))
                j += 1


def _walk_fractions(pts: np.ndarray) -> np.ndarray:
    seg = np.linalg.norm(np.roll(pts, -1, axis=0) - pts, axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)[:-1]]) / seg.sum()


def _sample_loop(pts: np.ndarray, fracs: np.ndarray, at: np.ndarray) -> np.ndarray:
    closed_f = np.concatenate([fracs, [1.0]])
    closed_p = np.concatenate([pts, pts[:1]])
    return np.stack([np.interp(at, closed_f, closed_p[:, c]) for c in range(3)], 1)


def _digit_specs():
    """Base rims, radius, length, joint arc lengths, steps per segment, direction change."""
    def kx(z):  # knuckle curve x(z) in the palm plane
        return -0.093 + 4.0 * (z - 0.003) ** 2 + 0.5 * max(0.0, -(z + 0.012))

    widths = {"index": 0.0190, "middle": 0.0190, "ring": 0.0178, "pinky": 0.0160}
    z = 0.036
    rims = [np.array([kx(z), 0.0, z])]
    for name in ("index", "middle", "ring", "pinky"):
        z -= widths[name]
        rims.append(np.array([kx(z), 0.0, z]))
    specs = {
        "thumb": dict(rims=(np.array([-0.030, 0.0, 0.045]), np.array([-0.054, 0.0, 0.042])),
                      length=0.060, joints=(0.0, 0.032), steps=(5, 3), taper=0.25,
                      target=np.array([-0.72, -0.45, 0.52]), twist=-1.0),
        "index": dict(length=0.074, joints=(0.0, 0.0348, 0.0555), steps=(5, 3, 2), taper=0.22,
                      target=np.array([-np.cos(0.12), 0.0, np.sin(0.12)]), twist=0.0),
        "middle": dict(length=0.085, joints=(0.0, 0.0400, 0.0640), steps=(6, 3, 2), taper=0.22,
                       target=np.array([-np.cos(0.02), 0.0, np.sin(0.02)]), twist=0.0),
        "ring": dict(length=0.080, joints=(0.0, 0.0376, 0.0600), steps=(6, 3, 2), taper=0.22,
                     target=np.array([-np.cos(-0.09), 0.0, np.sin(-0.09)]), twist=0.0),
        "pinky": dict(length=0.063, joints=(0.0, 0.0296, 0.0473), steps=(4, 3, 2), taper=0.22,
                      target=np.array([-np.cos(-0.22), 0.0, np.sin(-0.22)]), twist=0.0),
    }
    for i, name in enumerate(("index", "middle", "ring", "pinky")):
        specs[name]["rims"] = (rims[i], rims[i + 1])
    return specs


def _digit_rings(spec):
    """Ring centres/frames/radii along one digit; returns (rings (n,8,3), centres, apex)."""
    p0, p1 = spec["rims"]  # p0 = theta 0 rim, p1 = theta pi rim
    r0 = np.linalg.norm(p0 - p1) / 2
    a0 = (p0 - p1) / (2 * r0)
    u0 = np.array([0.0, 1.0, 0.0])
    d0 = np.cross(a0, u0)
    target = spec["target"] / np.linalg.norm(spec["target"])
    bend_axis = np.cross(d0, target)
    bend = np.arctan2(np.linalg.norm(bend_axis), d0 @ target)
    bend_axis = bend_axis / max(np.linalg.norm(bend_axis), 1e-12)
    L = spec["length"]
    r_tip = r0 * (1 - spec["taper"] * 0.9)
    knots = list(spec["joints"]) + [L - r_tip]
    s_vals = [0.0]
    for (s_a, s_b), n in zip(zip(knots[:-1], knots[1:]), spec["steps"]):
        s_vals.extend(np.linspace(s_a, s_b, n + 1)[1:])
    cap_phi = np.array([np.pi / 6, np.pi / 3])
    s_vals = np.array(s_vals + list(L - r_tip + r_tip * np.sin(cap_phi)))
    radii = r0 * (1 - spec["taper"] * np.clip(s_vals / L, 0, 0.9))
    radii[-2:] = r_tip * np.cos(cap_phi)

    def frame(s):
        g = np.clip(s / 0.025, 0, 1)
        g = g * g * (3 - 2 * g)
        R = _rot(bend_axis, bend * g) @ _rot(d0, spec["twist"] * g)
        return R @ a0, R @ u0, R @ d0

    centres = [(p0 + p1) / 2]
    for s_prev, s in zip(s_vals[:-1], s_vals[1:]):
        centres.append(centres[-1] + (s - s_prev) * frame(0.5 * (s + s_prev))[2])
    rings = []
    for k, (s, c, r) in enumerate(zip(s_vals, centres, radii)):
        a, u, _ = frame(s)
        rings.append(_ring(c, a, u, r, r, 2 * M))
    rings[0] = _ring(centres[0], a0, u0, r0, r0, 2 * M)
    rings[0][0], rings[0][M] = p0, p1  # exact shared rims
    apex = centres[-1] + r_tip * (1 - np.sin(cap_phi[-1])) * frame(L)[2]
    joint_rings = [int(np.argmin(np.abs(s_vals - s))) for s in spec["joints"]]
    return np.array(rings), np.array(centres), apex, joint_rings


def _build_geometry():
    """Vertices (natural order), faces, part labels, joint-ring index lists, wrist loop, apexes."""
    b = _Builder()
    specs = _digit_specs()
    digit = {name: _digit_rings(spec) for name, spec in specs.items()}
    order = ("thumb", "index", "middle", "ring", "pinky")

    wrist = b.add(_ring(np.zeros(3), np.array([0, 0, 1.0]), np.array([0, 1.0, 0]), 0.030, 0.011, 16), "wrist")

    # base rings of the digits, sharing crotch vertices; web vertices between thumb and index
    base_ids: dict[str, list[int]] = {}
    prev_last = None
    for name in order:
        ring0 = digit[name][0][0]
        ids = [None] * (2 * M)
        if name not in ("thumb", "index"):
            ids[0] = prev_last
        for k in range(2 * M):
            if ids[k] is None:
                ids[k] = b.add(ring0[k:k + 1], f"{name}_base")[0]
        base_ids[name] = ids
        prev_last = ids[M]
    t_pi, i_0 = b.verts[base_ids["thumb"][M]], b.verts[base_ids["index"][0]]
    web_pts = [t_pi + (i_0 - t_pi) * f for f in (0.25, 0.5, 0.75)]
    web = b.add(web_pts, "web")

    # knuckle walk: top pass thumb..pinky over theta 0..pi, bottom pass back over pi..2pi
    walk = list(base_ids["thumb"][: M + 1]) + web
    for name in order[1:]:
        walk += base_ids[name][(0 if name == "index" else 1): M + 1]
    for name in reversed(order[1:]):
        walk += base_ids[name][M + 1:] + [base_ids[name][0]]
    walk += web[::-1] + base_ids["thumb"][M:]
    walk_pts = np.array([b.verts[i] for i in walk])
    walk_f = _walk_fractions(walk_pts)

    # digit tubes beyond the base ring
    apex_ids, joint_rings_ids = {}, {}
    for name in order:
        rings, _, apex, joint_rings = digit[name]
        prev = base_ids[name]
        ring_ids = [prev]
        for ring in rings[1:]:
            ids = b.add(ring, name)
            b.zip(prev, ids)
            ring_ids.append(ids)
            prev = ids
        apex_ids[name] = b.add([apex], f"{name}_tip")[0]
        for k in range(2 * M):
            b.faces.append((prev[k], prev[(k + 1) % (2 * M)], apex_ids[name]))
        joint_rings_ids[name] = [ring_ids[r] for r in joint_rings]

    # palm rings between wrist and knuckle walk: sizes fill the vertex budget exactly
    n_fixed = len(b.verts)
    budget = NUM_VERTS - n_fixed
    n_rings = 8
    sizes = np.linspace(16, len(walk), n_rings + 2)[1:-1]
    sizes = np.round(sizes * budget / sizes.sum()).astype(int)
    sizes[-1] += budget - sizes.sum()
    wrist_pts = np.array([b.verts[i] for i in wrist])
    wrist_f = np.arange(16) / 16
    prev, prev_f = wrist, wrist_f
    palm_rings = []
    for i, n in enumerate(sizes):
        v = (i + 1) / (n_rings + 1)
        f = np.arange(n) / n
        lo = _sample_loop(wrist_pts, wrist_f, f)
        hi = _sample_loop(walk_pts, walk_f, f)
        pts = (1 - v) * lo + v * hi
        centre = pts.mean(0)
        pts = centre + (pts - centre) * (1 + 0.12 * np.sin(np.pi * v))
        ids = b.add(pts, "palm")
        b.zip(prev, ids, prev_f, f)
        palm_rings.append((ids, f))
        prev, prev_f = ids, f
    b.zip(prev, walk, prev_f, walk_f)
    assert len(b.verts) == NUM_VERTS, len(b.verts)
    return dict(verts=np.array(b.verts), faces=np.array(b.faces, dtype=np.int64), part=np.array(b.part),
                wrist=wrist, palm_rings=palm_rings, base=base_ids, joint_rings=joint_rings_ids,
                apex=apex_ids, digit=digit)


def _cap_cycle() -> list[int]:
    """The wrist ring ids in the cap's boundary order (directed as the cap's edges)."""
    edges = [(int(t[i]), int(t[(i + 1) % 3])) for t in WRIST_CAP_FACES for i in range(3)]
    es = set(edges)
    boundary = {a: b for a, b in edges if (b, a) not in es}
    start = next(iter(sorted(boundary)))
    cycle = [start]
    while boundary[cycle[-1]] != start:
        cycle.append(boundary[cycle[-1]])
    return cycle


def _relabel(geo) -> np.ndarray:
    """perm[natural index] = final vertex id (wrist ring -> cap ids, apexes -> tip ids)."""
    perm = np.full(NUM_VERTS, -1)
    cycle = _cap_cycle()
    # mesh wrist edges run wrist[k] -> wrist[k+1]; the cap must run the other way
    for k, nat in enumerate(geo["wrist"]):
        perm[nat] = cycle[(-k) % 16]
    for name, (_, tip) in DIGITS.items():
        perm[geo["apex"][name]] = tip
    free = iter(sorted(set(range(NUM_VERTS)) - set(perm[perm >= 0].tolist())))
    for i in range(NUM_VERTS):
        if perm[i] < 0:
            perm[i] = next(free)
    return perm


def _segment_distance(p, a, b):
    ab = b - a
    t = np.clip(((p - a) @ ab) / max(ab @ ab, 1e-18), 0, 1)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def _smooth_field(rng, verts, n_waves=3, wavelength=0.08):
    out = np.zeros_like(verts)
    for _ in range(n_waves):
        k = rng.normal(size=3)
        k *= 2 * np.pi / wavelength / np.linalg.norm(k)
        out += rng.normal(size=3) * np.sin(verts @ k + rng.uniform(0, 2 * np.pi))[:, None]
    return out / n_waves


def palm_direction(variant: str = "standin", side: str = "right") -> np.ndarray:
    """Unit direction out of the palm of a variant's flat template, by construction."""
    d = _VARIANT_ROTATION @ PALM_DIRECTION if variant == "rotated" else PALM_DIRECTION.copy()
    return d * np.array([-1.0, 1.0, 1.0]) if side == "left" else d


def _dorsal_hump(verts: np.ndarray, part: np.ndarray) -> np.ndarray:
    """Raise the back (+y) of the palm and the digits' bases by up to 9 mm, fading towards the wrist
    and the fingertips: the surface then skews to the dorsal side."""
    palmish = np.array([p in ("palm", "web") or p.endswith("_base") for p in part])
    y_mid = np.median(verts[palmish, 1])
    x = verts[:, 0]
    x_lo, x_hi = np.percentile(x[palmish], [5, 95])
    along = np.clip((x - x_lo) / max(x_hi - x_lo, 1e-9), 0.0, 1.0)
    fade = np.sin(np.pi * along) ** 2  # zero at the knuckles' far end and at the wrist
    lift = np.where(palmish & (verts[:, 1] > y_mid), 0.009 * fade, 0.0)
    out = verts.copy()
    out[:, 1] += lift
    return out


def standin_arrays(seed: int = 0, variant: str = "standin") -> tuple[dict, dict]:
    """The right and left stand-in models as dicts of dense float64 arrays (file key names)."""
    if variant not in VARIANTS:
        raise ValueError(f"variant: expected one of {', '.join(VARIANTS)}, got {variant!r}")
    rng = np.random.default_rng(seed)
    geo = _build_geometry()
    perm = _relabel(geo)
    verts, faces, part = _template(geo, perm, variant)
    jreg, J = _joint_regressor(geo, perm, verts)
    weights = _skinning_weights(verts, faces, part, J)
    # the random draws, in this order: pose blend shapes, shape blend shapes, then the pose PCA's grasps
    posedirs, shapedirs20 = _blend_shapes(rng, verts, part, weights, J)
    hands_mean, vt, hands_coeffs = _pose_pca(rng, geo, perm, verts)

    if variant == "rotated":  # every position and displacement field turns; axis-angles turn too
        R = _VARIANT_ROTATION
        verts, J = verts @ R.T, J @ R.T
        shapedirs20 = np.einsum("ij,vjk->vik", R, shapedirs20)
        posedirs = np.einsum("ij,vjk->vik", R, posedirs)
        vt = np.einsum("ij,cpj->cpi", R, vt.reshape(45, 15, 3)).reshape(45, 45)
        hands_mean = (hands_mean.reshape(15, 3) @ R.T).reshape(45)  # hands_coeffs unchanged: R is orthogonal

    kintree = np.array([MANO_PARENTS, range(16)], dtype=np.int64)
    kintree[0, 0] = 4294967295
    right = dict(v_template=verts, shapedirs20=shapedirs20, posedirs=posedirs, J_regressor=jreg,
                 weights=weights, kintree_table=kintree.astype(np.uint32), f=faces.astype(np.uint32),
                 hands_components=vt, hands_mean=hands_mean, hands_coeffs=hands_coeffs, J=J)
    return right, _mirrored_left(right)


def _template(geo: dict, perm: np.ndarray, variant: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(verts (V, 3), faces (F, 3), part name per vertex) in MANO's vertex order, the variant's hump applied."""
    V = NUM_VERTS
    verts = np.empty((V, 3))
    verts[perm] = geo["verts"] + WRIST_OFFSET
    faces = perm[geo["faces"]]
    part = np.empty(V, dtype=object)
    part[perm] = geo["part"]
    if variant == "dorsal-heavy":
        verts = _dorsal_hump(verts, part)
    return verts, faces, part


def _joint_regressor(geo: dict, perm: np.ndarray, verts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(J_regressor (16, V), joints (16, 3)): ring centroids (wrist: wrist ring + first palm ring; CMC: radial
    palm patch)."""
    rows: dict[int, list[int]] = {0: list(geo["wrist"]) + list(geo["palm_rings"][0][0])}
    ids, f = geo["palm_rings"][2]
    rows[13] = [i for i, fr in zip(ids, f) if fr < 0.1 or fr > 0.9]
    for name, (joint_ids, _) in DIGITS.items():
        for j, ring in zip(joint_ids, geo["joint_rings"][name]):
            rows[j] = list(ring)
    jreg = np.zeros((16, NUM_VERTS))
    for j, nat in rows.items():
        jreg[j, perm[np.asarray(nat)]] = 1.0 / len(nat)
    return jreg, jreg @ verts


def _skinning_weights(verts: np.ndarray, faces: np.ndarray, part: np.ndarray, J: np.ndarray) -> np.ndarray:
    """(V, 16) skinning weights: soft assignment to bone segments, digits see only their own bones."""
    V = NUM_VERTS
    tips = {name: verts[tip] for name, (_, tip) in DIGITS.items()}
    bones: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {0: [(J[0], J[c]) for c in (1, 4, 7, 10)],
                                                             13: [(J[13], J[14])]}
    for name, (joint_ids, _) in DIGITS.items():
        chain = list(joint_ids) + [None]
        for j, nxt in zip(chain[:-1], chain[1:]):
            bones[j] = [(J[j], J[nxt] if nxt is not None else tips[name])]
    dist = np.stack([np.min([_segment_distance(verts, a, b) for a, b in bones[j]], axis=0) for j in range(16)], 1)
    allowed = np.ones((V, 16), dtype=bool)
    for name, (joint_ids, _) in DIGITS.items():
        mask = np.array([p in (name, f"{name}_tip") for p in part])
        own = list(joint_ids) + ([13] if name == "thumb" else [0])
        allowed[np.ix_(mask, [j for j in range(16) if j not in own])] = False
    # kernel width grows with the distance to the nearest bone, so thick regions blend smoothly
    width = np.maximum(0.006, 0.7 * np.where(allowed, dist, np.inf).min(1, keepdims=True))
    logits = np.where(allowed, -(dist / width) ** 2, -np.inf)
    weights = np.exp(logits - logits.max(1, keepdims=True))
    weights /= weights.sum(1, keepdims=True)
    # the palm is coarse and its bones meet at shallow angles: diffuse its weights over the mesh
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    adj = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(V, V)).tocsr()
    adj = ((adj + adj.T) > 0).astype(np.float64)
    adj = sp.diags(1.0 / np.asarray(adj.sum(1)).ravel()) @ adj
    palm_like = np.array([p in ("palm", "wrist", "web") or p.endswith("_base") for p in part])
    for it in range(14):
        smoothed = 0.5 * weights + 0.5 * (adj @ weights)
        rows = palm_like if it >= 3 else slice(None)
        weights[rows] = np.where(allowed[rows], smoothed[rows], 0.0)
        weights /= weights.sum(1, keepdims=True)
    return weights


def _blend_shapes(rng, verts: np.ndarray, part: np.ndarray, weights: np.ndarray,
                  J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(posedirs (V, 3, 135), shapedirs (V, 3, 20)): smooth, local to joints (pose), global scalings plus waves
    (shape)."""
    V = NUM_VERTS
    posedirs = np.zeros((V, 3, 135))
    for k in range(135):
        j = 1 + k // 9
        A, B = rng.normal(size=3), rng.normal(size=(3, 3))
        posedirs[:, :, k] = 0.002 * weights[:, j:j + 1] * (A + (verts - J[j]) @ B.T / 0.02)
    shapedirs20 = np.zeros((V, 3, 20))
    rel = verts - J[0]
    shapedirs20[:, :, 0] = 0.04 * rel
    digit_mask = np.array([p not in ("palm", "wrist", "web") and not p.endswith("_base") for p in part])
    shapedirs20[digit_mask, 0, 1] = 0.05 * rel[digit_mask, 0]
    shapedirs20[:, 2, 2] = 0.05 * rel[:, 2]
    shapedirs20[:, 1, 3] = 0.06 * rel[:, 1]
    for c in range(4, 20):
        shapedirs20[:, :, c] = 0.003 * _smooth_field(rng, verts)
    return posedirs, shapedirs20


def _pose_pca(rng, geo: dict, perm: np.ndarray, verts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(hands_mean (45,), hands_components (45, 45), hands_coeffs): the pose PCA of synthetic grasps, flexion
    about each digit's across axis."""
    across = {}
    for name, (joint_ids, _) in DIGITS.items():
        ring_nat = geo["joint_rings"][name]
        for j, ring in zip(joint_ids, ring_nat):
            p = verts[perm[np.asarray(ring)]]
            a = p[0] - p[M]
            across[j] = a / np.linalg.norm(a)
    across[13] = across[14]
    n_train = 1554
    grip = rng.uniform(0.0, 0.6, size=n_train)
    poses = np.zeros((n_train, 15, 3))
    flex_scale = {0: 0.8, 1: 1.0, 2: 0.6}
    for name, (joint_ids, _) in DIGITS.items():
        curl = np.clip(grip + 0.2 * rng.normal(size=n_train), -0.2, 1.6)
        js = ((13,) + joint_ids) if name == "thumb" else joint_ids
        for level, j in enumerate(js):
            poses[:, j - 1] += (flex_scale[min(level, 2)] * curl)[:, None] * across[j]
        poses[:, js[0] - 1, 1] += 0.1 * rng.normal(size=n_train)
    poses = poses.reshape(n_train, 45) + 0.03 * rng.normal(size=(n_train, 45))
    hands_mean = poses.mean(0)
    _, _, vt = np.linalg.svd(poses - hands_mean, full_matrices=False)
    vt *= np.sign(vt[np.arange(45), np.abs(vt).argmax(1)])[:, None]
    hands_coeffs = (poses - hands_mean) @ vt.T
    return hands_mean, vt, hands_coeffs


def _mirrored_left(right: dict) -> dict:
    """The left model: an exact mirror of the right in x, except shapedirs (kept equal, as in the released files)."""
    s = np.array([-1.0, 1.0, 1.0])
    feat_sign = np.einsum("a,b->ab", s, s).reshape(9)
    left = dict(right)
    left["v_template"] = right["v_template"] * s
    left["J"] = right["J"] * s
    left["posedirs"] = right["posedirs"] * s[None, :, None] * np.tile(feat_sign, 15)[None, None, :]
    aa_sign = np.tile(-s, 15)  # axis-angle mirrors as (x, -y, -z)
    left["hands_components"] = right["hands_components"] * aa_sign[None, :]
    left["hands_mean"] = right["hands_mean"] * aa_sign
    return left


@contextlib.contextmanager
def _fake_chumpy():
    """Register throwaway chumpy modules while pickling, so the file names chumpy classes."""
    names = ("chumpy", "chumpy.ch", "chumpy.reordering")
    saved = {n: sys.modules.get(n) for n in names}
    mods = {n: types.ModuleType(n) for n in names}
    Ch = type("Ch", (), {"__module__": "chumpy.ch"})
    Select = type("Select", (), {"__module__": "chumpy.reordering"})
    mods["chumpy.ch"].Ch = Ch
    mods["chumpy.reordering"].Select = Select
    sys.modules.update(mods)
    try:
        yield Ch, Select
    finally:
        for n in names:
            if saved[n] is None:
                sys.modules.pop(n, None)
            else:
                sys.modules[n] = saved[n]


_OLD_PATHS = (
    (b"cscipy.sparse._csc\ncsc_matrix\n", b"cscipy.sparse.csc\ncsc_matrix\n"),
    (b"cnumpy._core.multiarray\n_reconstruct\n", b"cnumpy.core.multiarray\n_reconstruct\n"),
)


def mano_pickle_bytes(model: dict, *, chumpy_style: bool = True, extra: dict | None = None) -> bytes:
    """Serialise a model dict (as from `standin_arrays`) in the released file layout."""
    V = model["v_template"].shape[0]
    out = {k: v for k, v in model.items() if k != "shapedirs20"}
    out["J_regressor"] = sp.csc_matrix(model["J_regressor"])
    out["bs_style"], out["bs_type"] = "lbs", "lrotmin"
    out.update(extra or {})
    full = model["shapedirs20"]
    with _fake_chumpy() as (Ch, Select):
        if chumpy_style:
            inner = Ch()
            inner.__dict__.update(x=full)
            sel = Select()
            idxs = np.arange(full.size).reshape(full.shape)[:, :, :10].ravel()
            sel.__dict__.update(a=inner, idxs=idxs, preferred_shape=(V, 3, 10))
            out["shapedirs"] = sel
        else:
            out["shapedirs"] = np.ascontiguousarray(full[:, :, :10])
        data = pickle.dumps(out, protocol=2)
    for new, old in _OLD_PATHS:
        data = data.replace(new, old)
    return data


def write_standin_mano(out_dir: str | Path, seed: int = 0, variant: str = "standin") -> tuple[Path, Path]:
    """Write MANO_RIGHT.pkl and MANO_LEFT.pkl stand-ins (a `VARIANTS` geometry) into out_dir; returns their paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    right, left = standin_arrays(seed, variant)
    paths = out_dir / "MANO_RIGHT.pkl", out_dir / "MANO_LEFT.pkl"
    for path, model in zip(paths, (right, left)):
        tmp = path.with_suffix(".pkl.tmp")
        tmp.write_bytes(mano_pickle_bytes(model, extra={"hope_standin": STANDIN_LABEL}))
        tmp.replace(path)
    return paths


def make_standin_command(out_dir: Path) -> None:
    """Write the stand-in MANO files (HOPE STAND-IN, NOT MANO) into OUT_DIR."""
    right, left = write_standin_mano(out_dir)
    print(f"wrote {right} and {left} ({STANDIN_LABEL})")

"""The synthetic OpenTouch glove's files and readings: the flat template subdivided to the real file's density
(vertices shuffled, so subdivided id != MANO id), a layout JSON of the real schema whose taxels list palmar
subdivided vertices, and the raw readings (3072 = unloaded, lower = more pressure) a per-vertex pressure field
gives through them (converters/opentouch/synth.py writes the release around them)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from converters.opentouch.release import GRID

ERASED = [f"{r}-{c}" for r in range(9) for c in (2, 5, 8, 11, 12, 13, 14, 15)] + \
         [f"{r}-{c}" for r in (9, 10, 11) for c in range(11, 16)]
ERASED_WITH_DUPLICATES = ERASED + [f"9-{c}" for c in range(11, 16)]  # the real file lists these twice
# The real layout's density (handLayoutNewest_meshid.json with mano_right_neutral_subdiv.obj): 13,614
# subdivided vertices; a live taxel lists 22.7 of them on average on the finger rows (<= 8) and 49.5
# on the palm rows (>= 9), 38.1 over the 169 (the paper's "38 vertices per taxel"); 73.7 % of the
# listed ids are listed by two or more taxels. The stand-in is subdivided to the same vertex count.
SUBDIV_MAX_EDGE = 0.0028
TAXEL_LIST_SIZES = (23, 50)  # ids a taxel lists: finger rows, palm rows


def valid_cells() -> np.ndarray:
    """(256,) bool, row-major: the real 169-taxel footprint."""
    mask = np.ones(GRID * GRID, bool)
    for key in ERASED:
        r, c = map(int, key.split("-"))
        mask[r * GRID + c] = False
    return mask


def subdivide_template(v_template: np.ndarray, faces: np.ndarray, *, max_edge: float = SUBDIV_MAX_EDGE,
                       seed: int = 0, duplicates: int = 40):
    """Subdivided template with shuffled vertex order and a few coincident duplicate vertices.

    Returns (vertices (S,3), faces (Fs,3), bary (S,3) weights on MANO vertex ids src (S,3)).
    """
    import trimesh

    verts, sub_faces, index = trimesh.remesh.subdivide_to_size(v_template, faces, max_edge=max_edge, return_index=True)
    # Every subdivided vertex lies on its parent face: barycentric weights on the parent's corners.
    src = np.zeros((len(verts), 3), np.int64)
    src[sub_faces.reshape(-1)] = np.repeat(faces[index], 3, axis=0)
    tri = v_template[src]
    bary = trimesh.triangles.points_to_barycentric(tri, verts)
    bary = np.clip(bary, 0, 1)
    bary /= bary.sum(1, keepdims=True)
    rng = np.random.default_rng(seed)
    # Coincident duplicates, as in the real triangle-soup file: re-point one corner of some faces.
    dup_faces = rng.choice(len(sub_faces), size=min(duplicates, len(sub_faces)), replace=False)
    extra = sub_faces[dup_faces, 0]
    sub_faces = sub_faces.copy()
    sub_faces[dup_faces, 0] = len(verts) + np.arange(len(extra))
    verts = np.concatenate([verts, verts[extra]])
    src, bary = np.concatenate([src, src[extra]]), np.concatenate([bary, bary[extra]])
    perm = rng.permutation(len(verts))  # new vertex i is old vertex perm[i]
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(perm))
    return verts[perm], inv[sub_faces], bary[perm], src[perm]


def write_obj(path: Path, verts: np.ndarray, faces: np.ndarray) -> None:
    lines = [f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in verts] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    Path(path).write_text("\n".join(lines) + "\n")


def make_layout(sub_verts: np.ndarray, sub_palmar: np.ndarray, *, seed: int = 0) -> tuple[dict, list[np.ndarray]]:
    """Layout JSON (real schema) with 169 live taxels on palmar subdivided vertices.

    Taxel centres: farthest-point samples of the palmar vertices, ordered along the hand's long
    axis so rows advance along it; each taxel lists its TAXEL_LIST_SIZES nearest palmar subdivided
    vertices (finger rows <= 8, palm rows >= 9), the real file's mean list sizes per row group.
    """
    from scipy.spatial import cKDTree

    cells = np.flatnonzero(valid_cells())
    pal = np.flatnonzero(sub_palmar)
    pts = sub_verts[pal]
    rng = np.random.default_rng(seed)
    chosen = [int(rng.integers(len(pts)))]
    d = np.linalg.norm(pts - pts[chosen[0]], axis=1)
    for _ in range(len(cells) - 1):
        chosen.append(int(np.argmax(d)))
        d = np.minimum(d, np.linalg.norm(pts - pts[chosen[-1]], axis=1))
    centres = pts[chosen]
    axis = np.linalg.svd(pts - pts.mean(0), full_matrices=False)[2][0]
    centres = centres[np.argsort(centres @ axis)]
    tree = cKDTree(pts)
    positions = {}
    ids_per_cell = [np.zeros(0, np.int64)] * (GRID * GRID)
    for cell, centre in zip(cells, centres):
        k = min(TAXEL_LIST_SIZES[0] if cell // GRID <= 8 else TAXEL_LIST_SIZES[1], len(pal))
        ids_per_cell[cell] = np.sort(pal[np.atleast_1d(tree.query(centre, k)[1])])
    for i in range(GRID * GRID):
        r, c = divmod(i, GRID)
        positions[f"{r}-{c}"] = {"x": 229.0 + c * (517 - 229) / 15, "y": 74.0 + r * (429 - 74) / 15,
                                 "mano_vid": [int(v) for v in ids_per_cell[i]]}
    return {"positions": positions, "erasedNodes": list(ERASED_WITH_DUPLICATES)}, ids_per_cell


def exclusive_vertices(ids_per_cell: list[np.ndarray], sub_bary: np.ndarray, sub_src: np.ndarray,
                       eps: float = 1e-6) -> list[np.ndarray]:
    """Per taxel, the MANO vertex ids it reaches (a corner with barycentric weight > eps of one of its
    subdivided vertices) and no other taxel reaches."""
    reached = [np.unique(sub_src[ids][sub_bary[ids] > eps]) if len(ids) else np.zeros(0, np.int64)
               for ids in ids_per_cell]
    count = np.bincount(np.concatenate(reached), minlength=int(sub_src.max()) + 1)
    return [r[count[r] == 1] for r in reached]


def taxel_operator(ids_per_cell: list[np.ndarray], num_sub: int):
    """(256, S) sparse: row t averages taxel t's listed subdivided vertices."""
    import scipy.sparse as sp

    rows = np.concatenate([np.full(len(ids), t) for t, ids in enumerate(ids_per_cell)])
    cols = np.concatenate(ids_per_cell)
    vals = np.concatenate([np.full(len(ids), 1.0 / len(ids)) for ids in ids_per_cell if len(ids)])
    return sp.csr_matrix((vals, (rows, cols)), shape=(GRID * GRID, num_sub))


def raw_readings(pressure_kpa: np.ndarray, taxel_avg, sub_bary: np.ndarray, sub_src: np.ndarray, *,
                 p_max_kpa: float, rest: np.ndarray, dead: np.ndarray) -> np.ndarray:
    """(F, 778) kPa -> (F, 16, 16) float32 integer-valued raw readings (3072 = unloaded); rest (256,)
    or (F, 256)."""
    sub = (pressure_kpa[:, sub_src] * sub_bary[None]).sum(-1)  # (F, S)
    taxel = np.asarray(taxel_avg @ sub.T).T  # (F, 256)
    raw = np.round(np.broadcast_to(rest, taxel.shape) * (1 - np.clip(taxel / p_max_kpa, 0, 1)))
    live = valid_cells() & np.asarray(taxel_avg.sum(1)).ravel().astype(bool)
    raw[:, ~live | dead] = 0.0
    return raw.reshape(-1, GRID, GRID).astype(np.float32)

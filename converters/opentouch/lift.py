"""OpenTouch taxels onto the 778 MANO vertices: layout reading, the barycentric bridge from the
subdivided mesh, and the precomputed lifting operator (paper eq. 1 + geodesic Gaussian smoothing).

The layout JSON (`handLayoutNewest_meshid.json`) lists, per taxel key "r-c", ids into the
*subdivided* neutral mesh (`mano_right_neutral_subdiv.obj`), not into MANO. Each listed subdivided
vertex lies on a triangle of the flat, zero-shape MANO template; its barycentric weights on that
triangle, summed per taxel, give the taxel-to-vertex coverage matrix W (256 x 778).

Lifting one frame of taxel pressures q (256,):
    p0[v] = sum_t c[t,v] m[t] q[t] / sum_t c[t,v] m[t]     (eq. 1: the uniform mean, c = [W > 0]; 0 if uncovered)
    p     = S^K p0                                        (K geodesic Gaussian passes, sigma on the template)
with m the mask of live taxels (not erased, not dead); `--taxel-weighting coverage` uses c = W (a
coverage-weighted mean) instead. L = S^K A is precomputed per mask, so lifting T frames is one
sparse product. `pressure_valid` (Omega^p) by default: the palmar vertices a live taxel covers
(see LiftingOperator).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from converters.opentouch.release import DEFAULT_LEFT_GRID, GRID, LEFT_GRIDS
from hope_data.errors import HopeError

NUM_TAXELS = GRID * GRID
NUM_VERTICES = 778
# A subdivided vertex must lie this close to the template surface; the real pair is at 8.7e-9 m,
# a wrong MANO file or mesh is off by millimetres.
ON_SURFACE_TOL_M = 1e-5
# Barycentric weights below this are points on an edge or a vertex of the base triangle.
BARY_EPS = 1e-6


@dataclass
class TaxelLayout:
    path: Path
    erased: np.ndarray  # (256,) bool: in erasedNodes
    vertex_ids: list[np.ndarray]  # per taxel (row-major r*16+c): subdivided-mesh ids (empty for erased)
    xy: np.ndarray  # (256, 2) drawing coordinates

    @property
    def live(self) -> np.ndarray:
        """Taxels that are not erased and list at least one vertex."""
        return ~self.erased & np.array([len(v) > 0 for v in self.vertex_ids])


def _key_index(key: str, where: str) -> int:
    try:
        r, c = (int(x) for x in key.split("-"))
    except ValueError:
        raise HopeError(f"{where}: key {key!r} is not of the form 'row-col'") from None
    if not (0 <= r < GRID and 0 <= c < GRID):
        raise HopeError(f"{where}: key {key!r} is outside the 16x16 grid")
    return r * GRID + c


def load_layout(path: str | Path, num_subdiv_vertices: int) -> TaxelLayout:
    """Read and check a layout JSON of the real schema: {"positions": {"r-c": {x, y, mano_vid}}, "erasedNodes": [...]}."""
    path = Path(path)
    if not path.is_file():
        raise HopeError(f"{path}: layout file not found (pass --layout handLayoutNewest_meshid.json)")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise HopeError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("positions"), dict):
        raise HopeError(f"{path}: field 'positions' missing or not an object")
    if not isinstance(doc.get("erasedNodes"), list):
        raise HopeError(f"{path}: field 'erasedNodes' missing or not a list")
    positions = doc["positions"]
    erased = np.zeros(NUM_TAXELS, bool)
    for key in doc["erasedNodes"]:  # the real file lists 9-11..9-15 twice; duplicates are harmless
        erased[_key_index(str(key), f"{path}: field 'erasedNodes'")] = True
    vertex_ids: list[np.ndarray | None] = [None] * NUM_TAXELS
    xy = np.zeros((NUM_TAXELS, 2))
    for key, entry in positions.items():
        i = _key_index(key, f"{path}: field 'positions'")
        if not isinstance(entry, dict) or "mano_vid" not in entry:
            raise HopeError(f"{path}: field 'positions.{key}.mano_vid' missing")
        try:
            ids = np.asarray(entry["mano_vid"], dtype=np.int64).reshape(-1)
        except (TypeError, ValueError):
            raise HopeError(f"{path}: field 'positions.{key}.mano_vid' is not a list of integers") from None
        bad = ids[(ids < 0) | (ids >= num_subdiv_vertices)]
        if bad.size:
            raise HopeError(f"{path}: field 'positions.{key}.mano_vid' has vertex id {int(bad[0])}, out of range "
                            f"for the subdivided mesh's {num_subdiv_vertices} vertices (wrong layout or mesh file?)")
        vertex_ids[i] = np.unique(ids) if not erased[i] else np.zeros(0, np.int64)  # erased never produce pressure
        xy[i] = float(entry.get("x", np.nan)), float(entry.get("y", np.nan))
    missing = [f"{i // GRID}-{i % GRID}" for i in range(NUM_TAXELS) if vertex_ids[i] is None]
    if missing:
        raise HopeError(f"{path}: field 'positions' lacks {len(missing)} of the 256 taxel keys (first {missing[0]})")
    layout = TaxelLayout(path, erased, vertex_ids, xy)
    if not layout.live.any():
        raise HopeError(f"{path}: field 'positions' maps no live taxel to any vertex")
    return layout


def load_subdiv_vertices(path: str | Path) -> np.ndarray:
    """Vertices of the subdivided OBJ in file order (the layout's ids index the file's `v` lines)."""
    path = Path(path)
    if not path.is_file():
        raise HopeError(f"{path}: subdivided mesh not found (pass --subdiv-mesh mano_right_neutral_subdiv.obj)")
    import trimesh

    try:  # maintain_order keeps the `v` line order the layout ids refer to
        mesh = trimesh.load(path, file_type="obj", process=False, maintain_order=True, force="mesh")
    except Exception as e:  # trimesh raises many types for a malformed file
        raise HopeError(f"{path}: not a readable OBJ mesh ({type(e).__name__}: {e})") from None
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    if verts.ndim != 2 or verts.shape[0] == 0:
        raise HopeError(f"{path}: field 'v' (vertices) is empty")
    return verts


def bridge_weights(layout: TaxelLayout, subdiv_vertices: np.ndarray, template_vertices: np.ndarray,
                   template_faces: np.ndarray, *, mesh_label: str = "subdivided mesh",
                   template_label: str = "MANO template", tol: float = ON_SURFACE_TOL_M) -> sp.csr_matrix:
    """(256, 778) coverage matrix: per taxel, the summed barycentric weights of its subdivided vertices.

    Refuses (HopeError) when any subdivided vertex lies off the template surface.
    """
    from hope_data.geometry import PointMeshDistance

    pmd = PointMeshDistance(template_vertices, template_faces)
    dist, closest, face = pmd.query(subdiv_vertices)
    worst = int(np.argmax(dist))
    if dist[worst] > tol:
        raise HopeError(f"{mesh_label}: vertex {worst} lies {dist[worst] * 1e3:.3f} mm off the flat zero-shape "
                        f"{template_label} ({int(np.count_nonzero(dist > tol))} vertices beyond {tol * 1e3:g} mm); "
                        f"the mesh does not come from this MANO file")
    tri = template_vertices[template_faces[face]]  # (S, 3, 3)
    bary = _barycentric(closest, tri)
    bary[bary < BARY_EPS] = 0.0
    bary /= bary.sum(1, keepdims=True)
    rows, cols, vals = [], [], []
    for t, ids in enumerate(layout.vertex_ids):
        if len(ids) == 0:
            continue
        rows.append(np.full(ids.size * 3, t))
        cols.append(template_faces[face[ids]].reshape(-1))
        vals.append(bary[ids].reshape(-1))
    w = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(NUM_TAXELS, template_vertices.shape[0])).tocsr()
    w.sum_duplicates()
    w.eliminate_zeros()
    return w


def _barycentric(points: np.ndarray, tri: np.ndarray) -> np.ndarray:
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    v0, v1, v2 = b - a, c - a, points - a
    d00, d01, d11 = (v0 * v0).sum(1), (v0 * v1).sum(1), (v1 * v1).sum(1)
    d20, d21 = (v2 * v0).sum(1), (v2 * v1).sum(1)
    den = d00 * d11 - d01 * d01
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    return np.clip(np.stack([1 - v - w, v, w], 1), 0.0, 1.0)


def mean_operator(w: sp.csr_matrix, taxel_mask: np.ndarray, *, weighting: str = "uniform") -> sp.csr_matrix:
    """(778, 256) A: p0 = A q is each vertex's mean over the live taxels covering it (eq. 1).

    "uniform" (the paper's eq. 1): every covering taxel counts once; "coverage": weighted by the
    taxel's barycentric coverage W[t, v] of the vertex (a recorded option)."""
    wm = w.multiply(taxel_mask.astype(np.float64)[:, None]).tocsr()
    if weighting == "uniform":
        wm = (wm > 0).astype(np.float64)
    elif weighting != "coverage":
        raise HopeError(f"--taxel-weighting: expected uniform or coverage, got {weighting!r}")
    a = wm.T.tocsr()
    norm = np.asarray(a.sum(1)).ravel()
    inv = np.divide(1.0, norm, out=np.zeros_like(norm), where=norm > 0)
    return (sp.diags(inv) @ a).tocsr()


VALIDITY_RULES = ("palmar-covered", "palmar-reached", "support")


class LiftingOperator:
    """Precomputed taxel -> vertex lifting: L = S^K A per live-taxel mask (cached), and Omega^p.

    `validity` (which vertices hold a measured label, `pressure_valid`):
    - "palmar-covered" (default, the paper's palmar Omega^p): palmar vertices covered by a live
      taxel (W > 0) before smoothing. A vertex no live taxel covers (the dorsal side, a dead
      taxel's patch) is never a valid zero, even where smoothing spreads a value onto it.
    - "palmar-reached": palmar vertices in the support of the smoothed field.
    - "support": every vertex in the support of the smoothed field (dorsal ones included).
    For the two support rules, `support_min_weight` > 0 keeps only vertices drawing more than that
    fraction of their smoothing mass from covered vertices.
    """

    def __init__(self, w: sp.csr_matrix, smoothing: sp.csr_matrix, *, weighting: str = "uniform",
                 validity: str = "palmar-covered", palmar: np.ndarray | None = None, support_min_weight: float = 0.0):
        if validity not in VALIDITY_RULES:
            raise HopeError(f"--pressure-valid: expected one of {', '.join(VALIDITY_RULES)}, got {validity!r}")
        if validity.startswith("palmar") and palmar is None:
            raise ValueError(f"validity {validity!r} needs the palmar vertex mask")
        mean_operator(w, np.ones(w.shape[0], bool), weighting=weighting)  # refuse an unknown weighting now
        self.w = w
        self.smoothing = smoothing.tocsr()
        self.weighting = weighting
        self.validity = validity
        self.palmar = None if palmar is None else np.asarray(palmar, bool)
        self.support_min_weight = float(support_min_weight)
        self._cache: dict[bytes, tuple[sp.csr_matrix, np.ndarray]] = {}

    def operator(self, taxel_mask: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
        """(L (778, 256) float32 csr, pressure_valid support (778,) bool) for this mask of live taxels."""
        key = np.packbits(taxel_mask.astype(bool)).tobytes()
        if key not in self._cache:
            lift = (self.smoothing @ mean_operator(self.w, taxel_mask, weighting=self.weighting)).tocsr()
            lift.eliminate_zeros()
            if self.validity == "palmar-covered":
                covered = np.asarray((self.w[taxel_mask.astype(bool)] > 0).sum(0)).ravel() > 0
                support = self.palmar & covered
            else:
                support = np.asarray(lift.sum(1)).ravel() > self.support_min_weight
                if self.validity == "palmar-reached":
                    support &= self.palmar
                if self.support_min_weight > 0:
                    lift = (sp.diags(support.astype(np.float64)) @ lift).tocsr()
                    lift.eliminate_zeros()
            self._cache[key] = (lift.astype(np.float32), support)
        return self._cache[key]

    def lift(self, taxel_pressure: np.ndarray, taxel_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(T, 256) taxel pressures -> ((T, 778) float32 vertex pressures, (778,) support)."""
        lift, support = self.operator(taxel_mask)
        q = np.where(taxel_mask[None, :], taxel_pressure, 0).astype(np.float32)
        return np.ascontiguousarray((lift @ q.T).T), support

    def __getstate__(self):  # the cache is rebuilt in each worker
        return {**self.__dict__, "_cache": {}}


def left_grid_as_right(grid: np.ndarray, convention: str = DEFAULT_LEFT_GRID) -> np.ndarray:
    """A left-glove grid [t, r, c] re-indexed onto the right layout's keys (see LEFT_GRIDS):
    "identity" returns it unchanged; "anti-transpose" puts cell [r, c] at key (15-c)-(15-r)."""
    if convention == "identity":
        return grid
    if convention == "anti-transpose":
        return np.ascontiguousarray(grid[:, ::-1, ::-1].transpose(0, 2, 1))
    raise HopeError(f"--left-grid: expected one of {', '.join(LEFT_GRIDS)}, got {convention!r}")


def bridge_statistics(layout: TaxelLayout, w: sp.csr_matrix, palmar: np.ndarray) -> dict:
    """How the layout's live taxel patches overlap, on MANO (through the bridge W) and on the
    subdivided mesh (the layout's own lists, which the official renderer averages per subdivided vertex).

    - mano_vertices_per_taxel: mean over live taxels of the MANO vertices with W[t, v] > 0;
    - palmar_vertices_in_several_taxels: of the palmar MANO vertices a live taxel covers, the
      fraction that two or more live taxels cover;
    - subdiv_vertices_per_taxel / subdiv_vertices_in_several_taxels: the same two on the subdivided
      mesh (a taxel's listed ids; of the ids any live taxel lists, the fraction two or more list).
    The paper's figures (38 vertices per patch, 73.7 % in several taxels) are the subdivided pair."""
    live = layout.live
    cover = (w[live] > 0).astype(np.int64).tocsr()
    per_taxel = np.asarray(cover.sum(1)).ravel()
    count = np.asarray(cover.sum(0)).ravel()
    palmar_cov = palmar & (count > 0)
    several = float((palmar_cov & (count >= 2)).sum() / max(palmar_cov.sum(), 1))
    lists = [ids for ids, ok in zip(layout.vertex_ids, live) if ok]
    listed = np.bincount(np.concatenate(lists)) if lists else np.zeros(0, np.int64)
    return {
        "mano_vertices_per_taxel": round(float(per_taxel.mean()), 3) if per_taxel.size else 0.0,
        "palmar_vertices_in_several_taxels": round(several, 4),
        "subdiv_vertices_per_taxel": round(float(np.mean([len(ids) for ids in lists])), 3) if lists else 0.0,
        "subdiv_vertices_in_several_taxels": round(float((listed >= 2).sum() / max((listed > 0).sum(), 1)), 4),
    }

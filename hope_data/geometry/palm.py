"""The palm side of a flat-hand template: the palm normal from its joints and the palmar vertices."""
from __future__ import annotations

import numpy as np

from hope_data.geometry.meshes import _check_mesh, vertex_normals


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

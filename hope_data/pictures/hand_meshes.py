"""The hands the pictures draw: the flat template, posed vertices from a store's MANO fields, the faces of a
side, and the aggregate normal force of posed frames."""
from __future__ import annotations

import numpy as np

from hope_data import geometry


def template_mesh(mano_dir, side: str = "right") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(verts, faces, joints) of the flat, zero-shape template of the right hand (for label pictures)."""
    import torch

    from hope_data.mano import get_layer

    layer = get_layer(mano_dir, side)
    with torch.no_grad():
        out = layer(torch.zeros(1, 3), torch.zeros(1, 45), torch.zeros(1, 10), torch.zeros(1, 3))
    return out.vertices[0].double().numpy(), layer.faces.numpy(), out.joints[0].double().numpy()


def posed_vertices(mano_dir, side: str, frames: dict, left_model: str = "fixed") -> np.ndarray:
    """(F, 778, 3) camera-frame vertices from schema MANO fields (mano_global_orient, ...); ``left_model``:
    the store's (`mano.left_model_of(store.attrs)`)."""
    import torch

    from hope_data.mano import get_layer

    layer = get_layer(mano_dir, side, left_model=left_model)
    t = lambda k: torch.as_tensor(np.asarray(frames[k], np.float32))  # noqa: E731
    with torch.no_grad():
        out = layer(t("mano_global_orient"), t("mano_hand_pose"), t("mano_betas"), t("mano_transl"))
    return out.vertices.double().numpy()


def faces_for(mano_dir, side: str) -> np.ndarray:
    from hope_data.mano import get_layer

    return get_layer(mano_dir, side).faces.numpy()


def frame_forces(pressure: np.ndarray, verts: np.ndarray, faces: np.ndarray, pressure_unit: str) -> np.ndarray:
    """(F,) aggregate normal force: sum over vertices of pressure x vertex area on the posed mesh.

    kPa -> newtons (kPa x 1000 x m^2); any other unit gives the same sum in that unit x m^2
    (relative), which orders frames but is no force.
    """
    pressure = np.asarray(pressure, np.float64)
    verts = np.asarray(verts, np.float64)
    areas = np.stack([geometry.vertex_areas(v, faces) for v in verts])  # (F, V) m^2
    scale = 1000.0 if pressure_unit == "kPa" else 1.0
    return (pressure * areas).sum(1) * scale


def force_label(pressure_unit: str) -> str:
    return "normal force (N)" if pressure_unit == "kPa" else f"sum of pressure x area ({pressure_unit} m^2, relative)"

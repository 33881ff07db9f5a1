"""What the synthetic world needs to know about a hand model, derived from its own mesh.

Nothing here assumes the stand-in's vertex semantics: finger chains come from the kinematic tree,
finger identity from the layer's OpenPose-ordered joints, the palm normal from the wrist, index
and pinky joints, flexion axes from bone directions crossed with that normal (so that a positive
angle curls a finger towards the palm), and regions (fingertip pads, palm) from skinning weights
and the template's palmar mask.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import torch
from scipy.spatial.transform import Rotation

from hope_data import geometry

# Curl = 1 bends each level by these angles [rad]: (MCP, PIP, DIP) for fingers, and for the thumb.
FINGER_MAX_FLEX = np.array([1.45, 1.65, 1.15])
THUMB_MAX_FLEX = np.array([0.75, 0.85, 1.05])
# Abduction per finger at spread = 1 [rad], thumb, index .. pinky, signed along index -> pinky.
SPREAD_PATTERN = np.array([0.0, -0.22, -0.05, 0.12, 0.25])


@dataclass
class HandRig:
    side: str
    layer: torch.nn.Module
    faces: np.ndarray  # (1538, 3) int64 as in the model file
    outward_faces: np.ndarray  # the same, wound so that normals point out of the hand
    palm_normal: np.ndarray  # (3,) out of the palm, hand-local frame
    lateral: np.ndarray  # (3,) index MCP -> pinky MCP
    forward_dir: np.ndarray  # (3,) wrist -> middle MCP
    flex_axes: np.ndarray  # (16, 3) per MANO joint (row 0 unused)
    spread_sign: np.ndarray  # (16,) +-1 so that a positive angle moves a finger towards the pinky
    finger_of_joint: np.ndarray  # (16,) -1 root, 0 thumb .. 4 pinky
    level_of_joint: np.ndarray  # (16,) 0 root, 1..3 along the finger
    palmar: np.ndarray  # (778,) bool
    tip_pads: np.ndarray  # (5, 778) bool: palmar vertices of each distal segment
    distal: np.ndarray  # (5, 778) bool: all vertices of each distal segment (pulp, tip and nail)
    palm_region: np.ndarray  # (778,) bool: palmar vertices skinned to the root
    normal_op: sp.csr_matrix  # (778, 1538) vertex-face incidence
    smooth_op: sp.csr_matrix  # (778, 778) row-normalised one-ring average (self included)

    def pose_from_curls(self, curls: np.ndarray, spread: np.ndarray) -> np.ndarray:
        """(B, 5) finger curls (0 flat, 1 fist) and (B,) spreads -> (B, 45) absolute axis-angle."""
        curls = np.atleast_2d(curls)
        spread = np.broadcast_to(np.asarray(spread, dtype=np.float64), (curls.shape[0],))
        pose = np.zeros((curls.shape[0], 16, 3))
        for j in range(1, 16):
            k, lvl = self.finger_of_joint[j], self.level_of_joint[j]
            limit = (THUMB_MAX_FLEX if k == 0 else FINGER_MAX_FLEX)[lvl - 1]
            rotvec = (curls[:, k] * limit)[:, None] * self.flex_axes[j]
            if lvl == 1:
                rotvec = rotvec + (spread * SPREAD_PATTERN[k] * self.spread_sign[j])[:, None] * self.palm_normal
            pose[:, j] = rotvec
        return pose[:, 1:].reshape(-1, 45)

    def forward(self, global_orient, hand_pose, betas, transl) -> tuple[np.ndarray, np.ndarray]:
        """Layer forward on numpy batches -> (vertices (B, 778, 3), joints (B, 21, 3)) float64."""
        dtype = next(self.layer.buffers()).dtype
        b = np.asarray(global_orient).shape[0]
        args = {
            "global_orient": global_orient,
            "hand_pose": hand_pose,
            "betas": np.broadcast_to(betas, (b, 10)),
            "transl": transl,
        }
        with torch.no_grad():
            out = self.layer(**{k: torch.as_tensor(np.array(v, dtype=np.float64), dtype=dtype) for k, v in args.items()})
        return out.vertices.double().numpy(), out.joints.double().numpy()

    def root_joint(self, betas: np.ndarray) -> np.ndarray:
        """Rest position of the root (wrist) joint for these betas: the centre of global rotation."""
        z = np.zeros((1, 3))
        return self.forward(z, np.zeros((1, 45)), betas[None], z)[1][0, 0]

    def posed_normals(self, vertices: np.ndarray) -> np.ndarray:
        tri = vertices[..., self.outward_faces, :]
        fn = np.cross(tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :])
        if fn.ndim == 3:  # (B, F, 3): one sparse product for the whole batch
            b = fn.shape[0]
            n = (self.normal_op @ fn.transpose(1, 0, 2).reshape(fn.shape[1], -1)).reshape(-1, b, 3).transpose(1, 0, 2)
        else:
            n = self.normal_op @ fn
        return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)


def rigid_to_mano(R: np.ndarray, t: np.ndarray, root: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MANO (global_orient, transl) equal to applying x -> R x + t to a hand posed with zero
    global orient and zero translation (MANO rotates about the root joint, then translates)."""
    R = np.asarray(R)
    go = Rotation.from_matrix(R).as_rotvec()
    transl = np.einsum("...ij,j->...i", R, root) + t - root
    return go, transl


@lru_cache(maxsize=8)
def hand_rig(mano_dir: str, side: str, left_model: str = "fixed") -> HandRig:
    """``left_model`` (mano.LEFT_MODELS): the left model the source's fits use (left hands only)."""
    from hope_data import mano

    layer = mano.get_layer(Path(mano_dir), side, left_model=left_model)
    arrays = mano.load_mano_arrays(Path(mano_dir), side, left_model)
    faces = np.asarray(arrays.faces, dtype=np.int64)
    template = np.asarray(arrays.v_template, dtype=np.float64)
    parents = np.asarray(arrays.parents, dtype=np.int64)
    rig = HandRig.__new__(HandRig)
    rig.side, rig.layer, rig.faces = side, layer, faces
    z = np.zeros((1, 3))
    rest_verts, joints21 = rig.forward(z, np.zeros((1, 45)), np.zeros((1, 10)), z)
    rest_verts, joints21 = rest_verts[0], joints21[0]
    rest_joints = np.asarray(arrays.J_regressor) @ rest_verts  # (16, 3)

    # Finger identity: the OpenPose joint each MANO joint coincides with (1-4 thumb ... 17-20 pinky).
    nearest = np.argmin(np.linalg.norm(rest_joints[:, None] - joints21[None], axis=-1), axis=1)
    finger = np.where(np.arange(16) == 0, -1, (nearest - 1) // 4)
    level = np.zeros(16, np.int64)
    for j in range(1, 16):
        level[j] = level[parents[j]] + 1
    children = {int(p): j for j, p in enumerate(parents) if p > 0}
    tip_of_finger = {k: joints21[4 + 4 * k] for k in range(5)}

    palm = mano.palm_side(arrays)
    rig.palm_normal = palm.normal
    lateral = joints21[17] - joints21[5]
    rig.lateral = lateral / np.linalg.norm(lateral)
    fwd = joints21[9] - joints21[0]
    rig.forward_dir = fwd / np.linalg.norm(fwd)

    axes = np.zeros((16, 3))
    spread_sign = np.ones(16)
    for j in range(1, 16):
        child = rest_joints[children[j]] if j in children else tip_of_finger[int(finger[j])]
        bone = child - rest_joints[j]
        axis = np.cross(bone, rig.palm_normal)
        axes[j] = axis / np.linalg.norm(axis)
        spread_sign[j] = np.sign(np.cross(rig.palm_normal, bone) @ rig.lateral) or 1.0
    rig.flex_axes, rig.finger_of_joint, rig.level_of_joint, rig.spread_sign = axes, finger, level, spread_sign

    rig.outward_faces = faces if geometry._outward_sign(template, faces) > 0 else faces[:, ::-1].copy()
    rig.palmar = palm.palmar
    dominant = np.asarray(arrays.weights).argmax(axis=1)
    leaf = [j for j in range(1, 16) if j not in children]
    rig.tip_pads = np.zeros((5, len(template)), bool)
    rig.distal = np.zeros((5, len(template)), bool)
    for j in leaf:
        rig.distal[finger[j]] = dominant == j
        rig.tip_pads[finger[j]] = (dominant == j) & rig.palmar
    rig.palm_region = (dominant == 0) & rig.palmar

    v = len(template)
    rig.normal_op = sp.csr_matrix(
        (np.ones(faces.size), (faces.ravel(), np.repeat(np.arange(len(faces)), 3))), shape=(v, len(faces))
    )
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    adj = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(v, v))
    adj = ((adj + adj.T + sp.eye(v)) > 0).astype(np.float64)
    rig.smooth_op = sp.csr_matrix(sp.diags(1.0 / np.asarray(adj.sum(axis=1)).ravel()) @ adj)
    return rig

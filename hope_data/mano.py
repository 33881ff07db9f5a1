"""MANO hand model: chumpy-free loader and a batched torch LBS layer (metres).

Conventions (see shared/formats/mano.md):
- Files `MANO_RIGHT.pkl` / `MANO_LEFT.pkl`, Python-2 pickles read with latin1 through the
  restricted unpickler (`hope_data.safe_pickle.MANO_ALLOWED`); chumpy is never imported.
- Left hand: two left models exist and a set of betas belongs to one of them (`LEFT_MODELS`):
  "fixed" negates `shapedirs[:, 0, :]` when it equals the right file's x row (the released-file
  bug, smplx issue 48; what HaMeR, WiLoR and HaWoR fit), "as-released" keeps the file as it is (what
  DexYCB, ARCTIC, ContactPose and EgoPressure ground truth was fitted with). Each source and each
  estimate set states its own; faces are oriented so that the wrist-closed template has positive volume
  (outward normals), which reverses the winding for a left file that stores the right's faces.
- Pose: 16 x 3 axis-angle (global orient + 15 joints in internal order). `flat_hand_mean=True`
  means `hand_pose` is relative to the flat hand; False adds `hands_mean`. With `use_pca` the
  pose is `coeffs @ hands_components[:k]` for any k <= 45 (unlike smplx, which silently switches
  PCA off at k == 45).
- Joints: 21 in OpenPose order (wrist, thumb x4, index x4, middle x4, ring x4, pinky x4), tips at
  smplx's vertex ids 744, 320, 443, 554, 671. `ManoLayer.joints` gives them alone, skinning only the tips.
- Palm side (`palm_side`): from the template's joints (J_regressor @ v_template) and the kinematic
  tree's finger order, never from the mesh's shape statistics.
- Frames: the global rotation turns the hand about the rest wrist joint (`rest_wrist_joint`), so a
  change of frame is not a rigid map of (global_orient, transl) alone: `transform_mano_to_frame`.
"""

from __future__ import annotations

import functools
import hashlib
import io
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from hope_data.errors import HopeError
from hope_data.safe_pickle import MANO_ALLOWED, chumpy_value, restricted_load

NUM_VERTS = 778
NUM_FACES = 1538
NUM_JOINTS = 16
FILE_NAMES = {"right": "MANO_RIGHT.pkl", "left": "MANO_LEFT.pkl"}
# which left model a set of betas was fitted with (see the module docstring)
LEFT_MODELS = {
    "fixed": "left shapedirs x row negated where it equals the right's (smplx issue 48; HaMeR, WiLoR, HaWoR)",
    "as-released": "left file as released, shapedirs unchanged (DexYCB, ARCTIC, ContactPose, EgoPressure fits)",
}
MANO_PARENTS = (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14)

# thumb, index, middle, ring, pinky (smplx vertex_ids['mano'], as HaMeR/WiLoR/HaWoR use)
FINGERTIP_VERTEX_IDS = (744, 320, 443, 554, 671)
# 16 skeleton joints + 5 tips (ids 16..20) -> wrist, thumb, index, middle, ring, pinky
OPENPOSE_ORDER = (0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20)

# 14 triangles closing the wrist ring (faces 1538..1551 of the common watertight MANO variant)
WRIST_CAP_FACES = np.array(
    [[92, 38, 122], [234, 92, 122], [239, 234, 122], [279, 239, 122], [215, 279, 122],
     [215, 122, 118], [215, 118, 117], [215, 117, 119], [215, 119, 120], [215, 120, 108],
     [215, 108, 79], [215, 79, 78], [215, 78, 121], [214, 215, 121]], dtype=np.int64)

_EXPECTED_SHAPES = {
    "v_template": (NUM_VERTS, 3),
    "shapedirs": (NUM_VERTS, 3, 10),
    "posedirs": (NUM_VERTS, 3, 135),
    "J_regressor": (NUM_JOINTS, NUM_VERTS),
    "weights": (NUM_VERTS, NUM_JOINTS),
    "kintree_table": (2, NUM_JOINTS),
    "f": (NUM_FACES, 3),
    "hands_components": (45, 45),
    "hands_mean": (45,),
}


@dataclass
class ManoArrays:
    v_template: np.ndarray
    shapedirs: np.ndarray
    posedirs: np.ndarray
    J_regressor: np.ndarray
    weights: np.ndarray
    parents: np.ndarray
    faces: np.ndarray
    hands_components: np.ndarray
    hands_mean: np.ndarray
    is_standin: bool
    sha256: str
    side: str = "right"
    path: Path | None = None
    shapedirs_fixed: bool = False  # the left x-row fix was applied on load
    left_model: str = "fixed"  # the LEFT_MODELS entry it was loaded as (left files only)


def resolve_mano_dir(arg: str | Path | None) -> Path:
    """The MANO directory from the argument, else $HOPE_MANO_DIR."""
    value = arg if arg not in (None, "") else os.environ.get("HOPE_MANO_DIR")
    if not value:
        raise HopeError("--mano-dir: no MANO directory given (pass --mano-dir or set HOPE_MANO_DIR)")
    path = Path(value).expanduser()
    if not path.is_dir():
        raise HopeError(f"{path}: MANO directory does not exist (--mano-dir / HOPE_MANO_DIR)")
    return path


def _mano_path(mano_dir: str | Path, side: str) -> Path:
    if side not in FILE_NAMES:
        raise HopeError(f"side {side!r}: expected 'right' or 'left'")
    path = Path(mano_dir) / FILE_NAMES[side]
    if not path.is_file():
        raise HopeError(f"{path}: MANO file not found (download mano_v1_2 and pass its models/ dir)")
    return path


def _dense(value: Any, path: Path, key: str) -> np.ndarray:
    value = chumpy_value(value)
    if hasattr(value, "toarray"):
        value = value.toarray()
    try:
        arr = np.asarray(value)
    except Exception:  # noqa: BLE001 - any odd object is a user-file defect
        raise HopeError(f"{path}: key '{key}' is not an array ({type(value).__name__})") from None
    if arr.dtype.kind not in "biuf":
        raise HopeError(f"{path}: key '{key}' has dtype {arr.dtype}, expected numbers")
    return arr


def _read_raw(path: Path) -> tuple[dict[str, np.ndarray], bool, str]:
    from hope_data.bounded import read_bytes
    from hope_data.safe_pickle import MAX_PICKLE_BYTES

    data = read_bytes(path, max_bytes=MAX_PICKLE_BYTES, what="a MANO pickle")  # a FIFO or /dev/zero is refused
    obj = restricted_load(io.BytesIO(data), MANO_ALLOWED, label=str(path))
    if not isinstance(obj, dict):
        raise HopeError(f"{path}: pickle holds {type(obj).__name__}, expected a dict of MANO arrays")
    arrays = {}
    for key, shape in _EXPECTED_SHAPES.items():
        if key not in obj:
            raise HopeError(f"{path}: key '{key}' is missing")
        arr = _dense(obj[key], path, key)
        if arr.shape != shape:
            raise HopeError(f"{path}: key '{key}' has shape {arr.shape}, expected {shape}")
        if not np.all(np.isfinite(arr)):
            raise HopeError(f"{path}: key '{key}' holds non-finite values")
        arrays[key] = arr
    return arrays, "hope_standin" in obj, hashlib.sha256(data).hexdigest()


def _parents(kintree: np.ndarray, path: Path) -> np.ndarray:
    parents = kintree[0].astype(np.int64)
    parents[0] = -1  # stored as uint32 max
    ok = all(0 <= parents[j] < j for j in range(1, NUM_JOINTS))
    if not ok or not np.array_equal(kintree[1], np.arange(NUM_JOINTS)):
        raise HopeError(f"{path}: key 'kintree_table' is not a 16-joint tree in topological order")
    return parents


def closed_faces(faces: np.ndarray) -> np.ndarray:
    """faces (1538,3) plus the 14 wrist triangles, wound to match `faces` (watertight mesh)."""
    faces = np.asarray(faces, dtype=np.int64)
    cap = WRIST_CAP_FACES
    directed = {(int(a), int(b)) for tri in faces for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0]))}
    a, b = 92, 38  # an edge of the wrist ring, directed as in the cap's first triangle
    if (b, a) in directed:
        return np.concatenate([faces, cap])
    if (a, b) in directed:
        return np.concatenate([faces, cap[:, ::-1]])
    raise HopeError("faces: wrist ring edge 92-38 not found; not the MANO topology")


def _signed_volume(verts: np.ndarray, faces: np.ndarray) -> float:
    tri = verts[faces]
    return float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)


def check_left_model(left_model: str, label: str = "left_model") -> str:
    if left_model not in LEFT_MODELS:
        raise HopeError(f"{label}: expected one of {', '.join(LEFT_MODELS)}, got {left_model!r}")
    return left_model


def left_model_of(attrs: dict, label: str = "attribute 'mano_left_model'") -> str:
    """The left model a store's (or an estimate set's) betas belong to: its `mano_left_model`
    attribute; stores written before it was recorded were labelled with "fixed"."""
    return check_left_model(attrs.get("mano_left_model", "fixed"), label)


def load_mano_arrays(mano_dir: str | Path, side: str, left_model: str = "fixed") -> ManoArrays:
    """Read and validate one MANO file as float64 numpy (see module docstring); ``left_model``
    (LEFT_MODELS) matters for the left file only."""
    check_left_model(left_model)
    path = _mano_path(mano_dir, side)
    raw, is_standin, sha = _read_raw(path)
    parents = _parents(raw["kintree_table"], path)
    faces = raw["f"].astype(np.int64)
    if faces.min() < 0 or faces.max() >= NUM_VERTS:
        raise HopeError(f"{path}: key 'f' indexes vertices outside 0..{NUM_VERTS - 1}")
    v_template = raw["v_template"].astype(np.float64)
    if _signed_volume(v_template, closed_faces(faces)) < 0:
        faces = np.ascontiguousarray(faces[:, ::-1])
    shapedirs = raw["shapedirs"].astype(np.float64)
    fixed = False
    if side == "left" and left_model == "fixed":
        right_path = _mano_path(mano_dir, "right")
        right, _, _ = _read_raw(right_path)
        right_x = right["shapedirs"][:, 0, :]
        if np.allclose(shapedirs[:, 0, :], right_x, rtol=1e-6, atol=1e-12):
            shapedirs = shapedirs.copy()
            shapedirs[:, 0, :] *= -1.0
            fixed = True
    return ManoArrays(
        v_template=v_template,
        shapedirs=shapedirs,
        posedirs=raw["posedirs"].astype(np.float64),
        J_regressor=raw["J_regressor"].astype(np.float64),
        weights=raw["weights"].astype(np.float64),
        parents=parents,
        faces=faces,
        hands_components=raw["hands_components"].astype(np.float64),
        hands_mean=raw["hands_mean"].astype(np.float64),
        is_standin=is_standin,
        sha256=sha,
        side=side,
        path=path,
        shapedirs_fixed=fixed,
        left_model=left_model if side == "left" else "fixed",
    )


def canonical_vertices(arrays: ManoArrays) -> np.ndarray:
    """Flat hand, zero shape, zero pose: the template itself (778, 3)."""
    return arrays.v_template.copy()


def pca_to_axis_angle(coeffs: Any, arrays: ManoArrays, flat_hand_mean: bool) -> Any:
    """PCA coefficients (N,k) -> 45-d axis-angle relative to the flat hand (numpy or torch)."""
    k = coeffs.shape[-1]
    if k > 45:
        raise ValueError(f"coeffs has {k} components, at most 45")
    comps, mean = arrays.hands_components[:k], arrays.hands_mean
    if isinstance(coeffs, torch.Tensor):
        comps = torch.as_tensor(comps, dtype=coeffs.dtype, device=coeffs.device)
        out = coeffs @ comps
        return out if flat_hand_mean else out + torch.as_tensor(mean, dtype=coeffs.dtype, device=coeffs.device)
    out = np.asarray(coeffs) @ comps
    return out if flat_hand_mean else out + mean


def axis_angle_to_matrix(rotvec: torch.Tensor) -> torch.Tensor:
    """Rodrigues (...,3) -> (...,3,3), exact near zero (series for sin/x, (1-cos)/x^2)."""
    theta2 = (rotvec * rotvec).sum(-1, keepdim=True)[..., None]
    theta = theta2.clamp_min(1e-30).sqrt()
    small = theta2 < 1e-8
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2.clamp_min(1e-30))
    x, y, z = rotvec.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(rotvec.shape[:-1] + (3, 3))
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device)
    return eye + a * K + b * (K @ K)


@dataclass
class ManoOutput:
    vertices: torch.Tensor  # (B, 778, 3) metres
    joints: torch.Tensor  # (B, 21, 3) OpenPose order


class ManoLayer(nn.Module):
    """Batched MANO forward; everything that does not change per call is precomputed."""

    def __init__(self, arrays: ManoArrays, *, use_pca: bool = False, num_pca_comps: int = 45,
                 flat_hand_mean: bool = True, dtype: torch.dtype = torch.float32):
        super().__init__()
        if use_pca and not 1 <= num_pca_comps <= 45:
            raise ValueError(f"num_pca_comps must be in 1..45, got {num_pca_comps}")
        self.use_pca, self.num_pca_comps, self.flat_hand_mean = use_pca, num_pca_comps, flat_hand_mean
        self.side = arrays.side
        t = functools.partial(torch.as_tensor, dtype=dtype)
        V = NUM_VERTS
        shapedirs = arrays.shapedirs.reshape(V * 3, -1)
        self.num_betas = shapedirs.shape[1]
        self.register_buffer("v_template", t(arrays.v_template.reshape(1, V * 3)))
        # shape and pose blend shapes in one GEMM: [betas, pose_feature] @ blendshapes
        blend = np.concatenate([shapedirs.T, arrays.posedirs.reshape(V * 3, 135).T], 0)
        self.register_buffer("blendshapes", t(blend))  # (10 + 135, 2334)
        # joints are linear in betas: J = J_template + betas @ J_shapedirs
        jreg = arrays.J_regressor
        self.register_buffer("J_template", t((jreg @ arrays.v_template).reshape(1, -1)))
        self.register_buffer("J_shapedirs", t(np.einsum("jv,vcb->bjc", jreg, arrays.shapedirs).reshape(-1, NUM_JOINTS * 3)))
        self.register_buffer("weights", t(arrays.weights))
        self.register_buffer("hand_components", t(arrays.hands_components[: num_pca_comps if use_pca else 45]))
        mean = np.zeros(45) if flat_hand_mean else arrays.hands_mean
        self.register_buffer("hand_mean", t(mean.reshape(1, 45)))
        self.register_buffer("faces", torch.as_tensor(arrays.faces, dtype=torch.int64))
        self.register_buffer("tip_ids", torch.as_tensor(FINGERTIP_VERTEX_IDS, dtype=torch.int64))
        self.register_buffer("openpose_order", torch.as_tensor(OPENPOSE_ORDER, dtype=torch.int64))
        # the fingertip rows of the template, blend shapes and weights, for `joints` (derived, not saved)
        tip_cols = (self.tip_ids[:, None] * 3 + torch.arange(3)).reshape(-1)
        self.register_buffer("tip_template", self.v_template[:, tip_cols].clone(), persistent=False)  # (1, 15)
        self.register_buffer("tip_blendshapes", self.blendshapes[:, tip_cols].clone(), persistent=False)  # (145, 15)
        self.register_buffer("tip_weights", self.weights[self.tip_ids].clone(), persistent=False)  # (5, 16)
        parents = [int(p) for p in arrays.parents]
        self.parents = parents
        depth = [0] * NUM_JOINTS
        for j in range(1, NUM_JOINTS):
            depth[j] = depth[parents[j]] + 1
        self.levels = [
            ([j for j in range(NUM_JOINTS) if depth[j] == d], [parents[j] for j in range(NUM_JOINTS) if depth[j] == d])
            for d in range(1, max(depth) + 1)
        ]

    def full_hand_pose(self, hand_pose: torch.Tensor) -> torch.Tensor:
        """The 45-d axis-angle relative to the flat hand for this layer's pose input."""
        if self.use_pca:
            hand_pose = hand_pose @ self.hand_components
        return hand_pose + self.hand_mean

    def _skinning(self, global_orient: torch.Tensor, hand_pose: torch.Tensor,
                  betas: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Blend coefficients [betas, pose_feature] (B, 145), posed joints (B, 16, 3) and the skinning
        transforms (B, 16, 12), each x -> R x + (t - R J) flattened row-major."""
        B = global_orient.shape[0]
        want = self.num_pca_comps if self.use_pca else 45
        if hand_pose.shape != (B, want) or global_orient.shape != (B, 3):
            raise ValueError(f"expected global_orient (B,3), hand_pose (B,{want}); got "
                             f"{tuple(global_orient.shape)}, {tuple(hand_pose.shape)}")
        dtype = self.v_template.dtype
        global_orient, hand_pose = global_orient.to(dtype), hand_pose.to(dtype)
        pose = torch.cat([global_orient, self.full_hand_pose(hand_pose)], 1).reshape(B, NUM_JOINTS, 3)
        rot = axis_angle_to_matrix(pose)  # (B,16,3,3)

        if betas is None:
            betas = rot.new_zeros(B, self.num_betas)
        betas = betas.to(dtype)
        joints = torch.addmm(self.J_template, betas, self.J_shapedirs).reshape(B, NUM_JOINTS, 3)
        eye = torch.eye(3, dtype=dtype, device=rot.device)
        pose_feature = (rot[:, 1:] - eye).reshape(B, 135)
        coeffs = torch.cat([betas, pose_feature], 1)

        # kinematic chain level by level (3 levels for MANO)
        R_world: list = [None] * NUM_JOINTS
        t_world: list = [None] * NUM_JOINTS
        R_world[0], t_world[0] = rot[:, 0], joints[:, 0]
        for js, ps in self.levels:
            Rp = torch.stack([R_world[p] for p in ps], 1)
            tp = torch.stack([t_world[p] for p in ps], 1)
            rel = (joints[:, js] - joints[:, ps]).unsqueeze(-1)
            Rj = Rp @ rot[:, js]
            tj = (Rp @ rel).squeeze(-1) + tp
            for i, j in enumerate(js):
                R_world[j], t_world[j] = Rj[:, i], tj[:, i]
        R_all = torch.stack(R_world, 1)
        t_all = torch.stack(t_world, 1)
        shift = t_all - (R_all @ joints.unsqueeze(-1)).squeeze(-1)
        A = torch.cat([R_all, shift.unsqueeze(-1)], -1).reshape(B, NUM_JOINTS, 12)
        return coeffs, t_all, A

    @staticmethod
    def _transform_points(T: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        # column by column: cheaper than a (B,V,3,3) product and sum on CPU
        return T[..., 0] * v[..., 0:1] + T[..., 1] * v[..., 1:2] + T[..., 2] * v[..., 2:3] + T[..., 3]

    def forward(self, global_orient: torch.Tensor, hand_pose: torch.Tensor,
                betas: torch.Tensor | None = None, transl: torch.Tensor | None = None) -> ManoOutput:
        coeffs, t_all, A = self._skinning(global_orient, hand_pose, betas)
        B = coeffs.shape[0]
        v_posed = torch.addmm(self.v_template, coeffs, self.blendshapes).reshape(B, NUM_VERTS, 3)
        T = torch.matmul(self.weights, A).reshape(B, NUM_VERTS, 3, 4)
        verts = self._transform_points(T, v_posed)
        if transl is not None:
            transl = transl.to(coeffs.dtype).unsqueeze(1)
            verts = verts + transl
            t_all = t_all + transl
        joints21 = torch.cat([t_all, verts[:, self.tip_ids]], 1)[:, self.openpose_order]
        return ManoOutput(vertices=verts, joints=joints21)

    def joints(self, global_orient: torch.Tensor, hand_pose: torch.Tensor,
               betas: torch.Tensor | None = None, transl: torch.Tensor | None = None) -> torch.Tensor:
        """The (B, 21, 3) joints of `forward`, skinning only the 5 fingertip vertices (a joint fit
        needs about 1/20 of the full layer's work). Differentiable like `forward`."""
        coeffs, t_all, A = self._skinning(global_orient, hand_pose, betas)
        B = coeffs.shape[0]
        tips_posed = torch.addmm(self.tip_template, coeffs, self.tip_blendshapes).reshape(B, 5, 3)
        T = torch.matmul(self.tip_weights, A).reshape(B, 5, 3, 4)
        joints = torch.cat([t_all, self._transform_points(T, tips_posed)], 1)
        if transl is not None:
            joints = joints + transl.to(coeffs.dtype).unsqueeze(1)
        return joints[:, self.openpose_order]


def mano_vertices(layer: ManoLayer, global_orient: Any, hand_pose: Any, betas: Any, transl: Any) -> np.ndarray:
    """(N, 778, 3) float64 vertices of `layer` for numpy parameters (betas (10,) or (N, 10)), no autograd."""
    n = len(global_orient)
    as_t = lambda a: torch.as_tensor(np.array(a, dtype=np.float64))  # a copy: broadcast views are read-only  # noqa: E731
    with torch.no_grad():
        out = layer(as_t(global_orient), as_t(hand_pose), as_t(np.broadcast_to(betas, (n, layer.num_betas))),
                    as_t(transl))
    return out.vertices.double().numpy()


def rest_wrist_joint(model: ManoArrays | ManoLayer, betas: np.ndarray) -> np.ndarray:
    """The wrist (root) joint J0 of the shaped template at zero pose and translation: betas (..., 10) -> (..., 3).

    J0 = J_regressor[0] @ (v_template + shapedirs @ betas) is linear in betas. It is the centre of MANO's
    global rotation, which `transform_mano_to_frame` needs. From `ManoArrays` it is float64; from a
    `ManoLayer` it is the layer's own (float32) value, the same as `layer(...).joints[:, 0]` at zero pose.
    """
    betas = np.asarray(betas, np.float64)
    if isinstance(model, ManoLayer):
        j_template = model.J_template[0, :3].detach().cpu().double().numpy()
        j_shapedirs = model.J_shapedirs[:, :3].detach().cpu().double().numpy()  # (10, 3)
        return j_template + betas @ j_shapedirs
    jreg0 = np.asarray(model.J_regressor)[0]
    return jreg0 @ model.v_template + betas @ np.einsum("v,vcb->bc", jreg0, model.shapedirs)


def transform_mano_to_frame(global_orient: np.ndarray, transl: np.ndarray, R: np.ndarray, t: np.ndarray,
                            rest_wrist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MANO parameters posed in frame A -> (global_orient, transl) giving the same mesh in frame B,
    where x_B = R x_A + t. Shapes: global_orient, transl (N, 3); R (3, 3) or (N, 3, 3); t and
    rest_wrist (3,) or (N, 3) (rest_wrist from `rest_wrist_joint` for the hand's betas).

    MANO rotates the hand about its rest wrist joint J0, not the origin (the template's wrist is not at
    the origin): v_A = G (x - J0) + J0 + T, x being the finger-posed hand before the global rotation. So R v_A + t = (R G)(x - J0) + J0 + [R (J0 + T) + t - J0]:
    the new orientation is R G and the new translation R (J0 + T) + t - J0. Rows whose orientation
    is not finite come back NaN.
    """
    from scipy.spatial.transform import Rotation

    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    global_orient = np.asarray(global_orient, np.float64)
    wrist = np.asarray(rest_wrist, np.float64)
    G = Rotation.from_rotvec(np.nan_to_num(global_orient)).as_matrix()
    orient = Rotation.from_matrix(R @ G).as_rotvec()
    orient[~np.isfinite(global_orient).all(-1)] = np.nan
    moved = np.einsum("...ij,...j->...i", R, wrist + np.asarray(transl, np.float64)) + t - wrist
    return orient, moved


@functools.lru_cache(maxsize=16)
def _cached_layer(mano_dir: str, side: str, device: str, left_model: str) -> ManoLayer:
    return ManoLayer(load_mano_arrays(mano_dir, side, left_model)).to(device).eval()


def get_layer(mano_dir: str | Path, side: str, device: str = "cpu", left_model: str = "fixed") -> ManoLayer:
    """Default layer (full 45-d pose, flat hand mean), cached per (dir, side, device, left model)."""
    if side == "right":
        left_model = "fixed"  # one right model: do not build it twice
    return _cached_layer(str(Path(mano_dir).resolve()), side, str(device), check_left_model(left_model))


# ----------------------------------------------------------------------------------------------
# Palm side, from the joints every MANO file holds

# internal joint order (formats/mano.md section 4): the index and the little finger's MCP joints
INDEX_MCP, PINKY_MCP = 1, 7
PALM_RULE = "joints: n = (J_index_mcp - J_wrist) x (J_pinky_mcp - J_wrist), negated for the left hand; " \
            "palmar = template vertices whose outward normal has n . normal > 0"


@dataclass(frozen=True)
class PalmSide:
    side: str
    normal: np.ndarray  # (3,) unit, out of the palm, template frame
    palmar: np.ndarray  # (778,) bool
    tip_normal: np.ndarray  # (3,) the same rule on the fingertip vertices (a cross-check)

    @property
    def palmar_count(self) -> int:
        return int(np.count_nonzero(self.palmar))

    def record(self) -> dict:
        """What a store records of it (no vertex data)."""
        return {"rule": PALM_RULE, "side": self.side, "normal": [round(float(x), 6) for x in self.normal],
                "palmar_vertices": self.palmar_count}


def palm_side(arrays: ManoArrays) -> PalmSide:
    """The palm side of a MANO file's flat template, from its joints and kinematic tree alone.

    A right palm seen face-on with the fingers up has the index on the viewer's right, so
    (index MCP - wrist) x (little MCP - wrist) points out of the palm; a left hand is the mirror image
    (the cross product of mirrored vectors flips, hence the negation). Joints come from J_regressor,
    finger identity from the internal joint order that the kinematic tree fixes (1-3 index, 7-9
    little), so no statistic of the mesh's shape enters (a skew rule points out of the back of the
    real template). Raises HopeError where the joints cannot give a side.
    """
    from hope_data.geometry import palm_normal_from_joints, palmar_vertex_mask

    label = str(arrays.path) if arrays.path is not None else f"MANO {arrays.side}"
    joints = np.asarray(arrays.J_regressor) @ arrays.v_template
    tips = arrays.v_template[list(FINGERTIP_VERTEX_IDS)]
    with np.errstate(invalid="ignore", divide="ignore"):
        normal = palm_normal_from_joints(joints[0], joints[INDEX_MCP], joints[PINKY_MCP], arrays.side)
        tip_normal = palm_normal_from_joints(joints[0], tips[1], tips[4], arrays.side)
    if not (np.all(np.isfinite(normal)) and np.all(np.isfinite(tip_normal))):
        raise HopeError(f"{label}: key 'J_regressor': wrist, index and little-finger joints are collinear; "
                        "no palm side can be derived")
    palmar = palmar_vertex_mask(arrays.v_template, arrays.faces, normal)
    return PalmSide(arrays.side, normal, palmar, tip_normal)

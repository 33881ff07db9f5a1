"""MANO loader and layer: parity with PyPI smplx, left-hand conventions, errors."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from hope_data.errors import HopeError
from hope_data.mano import (FINGERTIP_VERTEX_IDS, OPENPOSE_ORDER, ManoLayer, axis_angle_to_matrix,
                            canonical_vertices, closed_faces, get_layer, load_mano_arrays, pca_to_axis_angle,
                            resolve_mano_dir, rest_wrist_joint, transform_mano_to_frame)
from hope_data.standin import mano_pickle_bytes, standin_arrays


def _fixed_left(left: dict) -> dict:
    out = dict(left)
    out["shapedirs20"] = left["shapedirs20"].copy()
    out["shapedirs20"][:, 0, :] *= -1
    return out


@pytest.fixture(scope="module")
def cleaned_dir(tmp_path_factory):
    """Chumpy-free files (plain ndarray shapedirs, left already fixed) that smplx can read."""
    right, left = standin_arrays(0)
    out = tmp_path_factory.mktemp("mano_clean")
    (out / "MANO_RIGHT.pkl").write_bytes(mano_pickle_bytes(right, chumpy_style=False))
    (out / "MANO_LEFT.pkl").write_bytes(mano_pickle_bytes(_fixed_left(left), chumpy_style=False))
    return out


def _random_inputs(batch, ncomps=45, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(batch, 3, generator=g, dtype=torch.float64) * 0.8,
            torch.randn(batch, ncomps, generator=g, dtype=torch.float64) * 0.6,
            torch.randn(batch, 10, generator=g, dtype=torch.float64),
            torch.randn(batch, 3, generator=g, dtype=torch.float64) * 0.1)


@pytest.mark.filterwarnings("ignore:Please import `csc_matrix`:DeprecationWarning")
@pytest.mark.parametrize("side", ["right", "left"])
@pytest.mark.parametrize("use_pca", [False, True])
@pytest.mark.parametrize("flat_hand_mean", [True, False])
def test_parity_with_smplx(mano_dir, cleaned_dir, side, use_pca, flat_hand_mean):
    smplx = pytest.importorskip("smplx")
    ncomps = 12 if use_pca else 45
    reference = smplx.MANO(str(cleaned_dir / f"MANO_{side.upper()}.pkl"), is_rhand=side == "right",
                           use_pca=use_pca, num_pca_comps=ncomps, flat_hand_mean=flat_hand_mean,
                           dtype=torch.float64)
    ours = ManoLayer(load_mano_arrays(mano_dir, side), use_pca=use_pca, num_pca_comps=ncomps,
                     flat_hand_mean=flat_hand_mean)
    go, hp, betas, transl = _random_inputs(6, ncomps, seed=hash((side, use_pca, flat_hand_mean)) % 1000)
    with torch.no_grad():
        ref = reference(global_orient=go, hand_pose=hp, betas=betas, transl=transl)
        out = ours(go.float(), hp.float(), betas.float(), transl.float())
    ref_joints = torch.cat([ref.joints, ref.vertices[:, list(FINGERTIP_VERTEX_IDS)]], 1)[:, list(OPENPOSE_ORDER)]
    assert (out.vertices.double() - ref.vertices).abs().max() < 1e-5
    assert (out.joints.double() - ref_joints).abs().max() < 1e-5


def test_joint_order_and_rest_pose(mano_right):
    layer = ManoLayer(mano_right, dtype=torch.float64)
    out = layer(torch.zeros(1, 3, dtype=torch.float64), torch.zeros(1, 45, dtype=torch.float64))
    v = out.vertices[0].numpy()
    assert np.allclose(v, canonical_vertices(mano_right), atol=1e-12)
    j16 = mano_right.J_regressor @ mano_right.v_template
    names = {0: j16[0], 1: j16[13], 3: j16[15], 4: v[744], 5: j16[1], 8: v[320], 9: j16[4], 12: v[443],
             13: j16[10], 16: v[554], 17: j16[7], 20: v[671]}
    for idx, expected in names.items():
        assert np.allclose(out.joints[0, idx].numpy(), expected, atol=1e-12), idx


def test_pca_to_axis_angle_matches_direct_sum(mano_right):
    rng = np.random.default_rng(3)
    coeffs = rng.normal(size=(5, 9))
    direct = np.zeros((5, 45))
    for n in range(5):
        for k in range(9):
            direct[n] += coeffs[n, k] * mano_right.hands_components[k]
    assert np.allclose(pca_to_axis_angle(coeffs, mano_right, True), direct)
    assert np.allclose(pca_to_axis_angle(coeffs, mano_right, False), direct + mano_right.hands_mean)
    t = pca_to_axis_angle(torch.tensor(coeffs), mano_right, False)
    assert np.allclose(t.numpy(), direct + mano_right.hands_mean)
    # a PCA layer equals the full flat layer fed with the converted pose
    pca = ManoLayer(mano_right, use_pca=True, num_pca_comps=9, flat_hand_mean=False, dtype=torch.float64)
    full = ManoLayer(mano_right, dtype=torch.float64)
    go = torch.tensor(rng.normal(size=(5, 3)))
    a = pca(go, torch.tensor(coeffs)).vertices
    b = full(go, torch.tensor(direct + mano_right.hands_mean)).vertices
    assert torch.allclose(a, b, atol=1e-12)


def test_rodrigues_matches_scipy_including_tiny_angles():
    rng = np.random.default_rng(0)
    vecs = np.concatenate([rng.normal(size=(50, 3)) * 2, rng.normal(size=(5, 3)) * 1e-9, np.zeros((1, 3))])
    ours = axis_angle_to_matrix(torch.tensor(vecs)).numpy()
    assert np.allclose(ours, Rotation.from_rotvec(vecs).as_matrix(), atol=1e-12)


def test_left_shapedirs_fix_only_when_equal(mano_dir, cleaned_dir, mano_right):
    left = load_mano_arrays(mano_dir, "left")
    assert left.shapedirs_fixed
    assert np.array_equal(left.shapedirs[:, 0], -mano_right.shapedirs[:, 0])
    assert np.array_equal(left.shapedirs[:, 1:], mano_right.shapedirs[:, 1:])
    already = load_mano_arrays(cleaned_dir, "left")  # file was fixed before writing
    assert not already.shapedirs_fixed
    assert np.array_equal(already.shapedirs, left.shapedirs)


def _mirror_pose(x):
    return x.reshape(x.shape[0], -1, 3) * torch.tensor([1.0, -1.0, -1.0], dtype=x.dtype)


@pytest.mark.parametrize("flat_hand_mean", [True, False])
def test_left_is_mirror_of_right(mano_dir, mano_right, flat_hand_mean):
    """Mirrored inputs on the (fixed) left model give the right model's output mirrored in x."""
    right = ManoLayer(mano_right, flat_hand_mean=flat_hand_mean, dtype=torch.float64)
    left = ManoLayer(load_mano_arrays(mano_dir, "left"), flat_hand_mean=flat_hand_mean, dtype=torch.float64)
    go, hp, betas, transl = _random_inputs(4, seed=7)
    flip = torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)
    r = right(go, hp, betas, transl)
    lo = left(_mirror_pose(go).reshape(4, 3), _mirror_pose(hp).reshape(4, 45), betas, transl * flip)
    assert torch.allclose(lo.vertices, r.vertices * flip, atol=1e-10)
    assert torch.allclose(lo.joints, r.joints * flip, atol=1e-10)


def test_left_faces_point_outward_either_way(mano_dir, mano_right, tmp_path):
    left = load_mano_arrays(mano_dir, "left")
    assert np.array_equal(left.faces, mano_right.faces[:, ::-1])
    _, left_model = standin_arrays(0)
    left_model["f"] = left_model["f"][:, ::-1].copy()  # a left file that stores reversed faces
    (tmp_path / "MANO_LEFT.pkl").write_bytes(mano_pickle_bytes(left_model))
    (tmp_path / "MANO_RIGHT.pkl").write_bytes((mano_dir / "MANO_RIGHT.pkl").read_bytes())
    other = load_mano_arrays(tmp_path, "left")
    assert np.array_equal(other.faces, left.faces)
    for arrays in (left, mano_right):
        mesh = trimesh.Trimesh(arrays.v_template, closed_faces(arrays.faces), process=False)
        assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0


def test_arrays_match_file_and_standin_flag(mano_dir, mano_right):
    right, _ = standin_arrays(0)
    assert mano_right.is_standin and len(mano_right.sha256) == 64
    assert np.array_equal(mano_right.shapedirs, right["shapedirs20"][:, :, :10])
    assert np.array_equal(mano_right.J_regressor, right["J_regressor"])
    assert mano_right.parents.tolist() == [-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14]
    assert mano_right.faces.dtype == np.int64


def test_cleaned_file_loads_like_chumpy_file(mano_right, cleaned_dir):
    clean = load_mano_arrays(cleaned_dir, "right")
    assert not clean.is_standin
    for key in ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "faces", "hands_components"):
        assert np.array_equal(getattr(clean, key), getattr(mano_right, key)), key


def test_errors_name_file_and_key(tmp_path):
    with pytest.raises(HopeError, match=r"MANO_RIGHT\.pkl: MANO file not found"):
        load_mano_arrays(tmp_path, "right")
    right, _ = standin_arrays(0)
    bad = dict(right, posedirs=right["posedirs"][:, :, :134])
    (tmp_path / "MANO_RIGHT.pkl").write_bytes(mano_pickle_bytes(bad))
    with pytest.raises(HopeError, match=r"MANO_RIGHT\.pkl: key 'posedirs' has shape \(778, 3, 134\)"):
        load_mano_arrays(tmp_path, "right")
    missing = {k: v for k, v in right.items() if k != "hands_mean"}
    (tmp_path / "MANO_RIGHT.pkl").write_bytes(mano_pickle_bytes(missing))
    with pytest.raises(HopeError, match=r"MANO_RIGHT\.pkl: key 'hands_mean' is missing"):
        load_mano_arrays(tmp_path, "right")


def test_refuses_foreign_classes_in_mano_file(tmp_path):
    class Evil:
        def __reduce__(self):
            import os
            return (os.system, ("true",))

    right, _ = standin_arrays(0)
    data = pickle.dumps({"v_template": right["v_template"], "weights": Evil()}, protocol=2)
    (tmp_path / "MANO_RIGHT.pkl").write_bytes(data)
    with pytest.raises(HopeError, match=r"MANO_RIGHT\.pkl: pickle asks for class (posix|os)\.system"):
        load_mano_arrays(tmp_path, "right")


def test_resolve_dir_and_cached_layer(mano_dir, tmp_path, monkeypatch):
    monkeypatch.delenv("HOPE_MANO_DIR", raising=False)
    with pytest.raises(HopeError, match="HOPE_MANO_DIR"):
        resolve_mano_dir(None)
    with pytest.raises(HopeError, match="does not exist"):
        resolve_mano_dir(tmp_path / "nope")
    monkeypatch.setenv("HOPE_MANO_DIR", str(mano_dir))
    assert resolve_mano_dir(None) == mano_dir
    assert get_layer(mano_dir, "right") is get_layer(str(mano_dir), "right")
    assert get_layer(mano_dir, "left") is not get_layer(mano_dir, "right")


def test_gradients_flow(mano_right):
    layer = ManoLayer(mano_right)
    go = torch.zeros(2, 3, requires_grad=True)
    hp = torch.full((2, 45), 0.1, requires_grad=True)
    layer(go, hp).vertices.sum().backward()
    assert torch.isfinite(go.grad).all() and hp.grad.abs().sum() > 0


@pytest.mark.parametrize("use_pca", [False, True])
def test_joints_only_path_matches_forward_with_gradients(mano_right, use_pca):
    layer = ManoLayer(mano_right, use_pca=use_pca, num_pca_comps=9 if use_pca else 45, dtype=torch.float64)
    go, hp, betas, transl = (x.requires_grad_() for x in _random_inputs(4, 9 if use_pca else 45, seed=5))
    full = layer(go, hp, betas, transl).joints
    fast = layer.joints(go, hp, betas, transl)
    assert (fast - full).abs().max() < 1e-12
    weights = torch.randn_like(full)
    g_full = torch.autograd.grad((full * weights).sum(), (go, hp, betas, transl))
    g_fast = torch.autograd.grad((layer.joints(go, hp, betas, transl) * weights).sum(), (go, hp, betas, transl))
    for a, b in zip(g_full, g_fast):
        assert (a - b).abs().max() < 1e-10
    assert (layer.joints(go, hp) - layer(go, hp).joints).abs().max() < 1e-12  # betas/transl optional
    assert not {"tip_template", "tip_blendshapes", "tip_weights"} & set(layer.state_dict())  # derived, not saved


def test_rest_wrist_joint_from_arrays_and_layer(mano_right):
    rng = np.random.default_rng(4)
    betas = rng.normal(size=(3, 10))
    # brute force: regress the wrist from the shaped template
    expect = np.stack([mano_right.J_regressor[0] @ (mano_right.v_template + mano_right.shapedirs @ b) for b in betas])
    assert np.allclose(rest_wrist_joint(mano_right, betas), expect, atol=1e-12)
    assert np.allclose(rest_wrist_joint(mano_right, betas[0]), expect[0], atol=1e-12)
    layer = ManoLayer(mano_right, dtype=torch.float64)
    assert np.allclose(rest_wrist_joint(layer, betas), expect, atol=1e-12)
    zero = torch.zeros(3, 3, dtype=torch.float64)
    out = layer(zero, torch.zeros(3, 45, dtype=torch.float64), torch.tensor(betas))
    assert np.allclose(out.joints[:, 0].numpy(), expect, atol=1e-12)


@pytest.mark.parametrize("per_frame", [False, True])
def test_transform_mano_to_frame_moves_the_mesh_rigidly(mano_right, per_frame):
    layer = ManoLayer(mano_right, dtype=torch.float64)
    go, hp, betas, transl = (x.numpy() for x in _random_inputs(5, seed=7))
    n = len(go)
    R = Rotation.random(n if per_frame else 1, random_state=1).as_matrix()
    t = np.random.default_rng(8).normal(size=(n if per_frame else 1, 3))
    R, t = (R, t) if per_frame else (R[0], t[0])
    go_b, transl_b = transform_mano_to_frame(go, transl, R, t, rest_wrist_joint(mano_right, betas))
    as_t = torch.tensor
    with torch.no_grad():
        v_a = layer(as_t(go), as_t(hp), as_t(betas), as_t(transl)).vertices.numpy()
        v_b = layer(as_t(go_b), as_t(hp), as_t(betas), as_t(transl_b)).vertices.numpy()
    moved = np.einsum("nij,nvj->nvi", R, v_a) + t[:, None] if per_frame else v_a @ R.T + t
    assert np.abs(v_b - moved).max() < 1e-10
    go[2] = np.nan
    go_nan, _ = transform_mano_to_frame(go, transl, R, t, rest_wrist_joint(mano_right, betas))
    assert np.isnan(go_nan[2]).all() and np.allclose(go_nan[[0, 1, 3, 4]], go_b[[0, 1, 3, 4]])

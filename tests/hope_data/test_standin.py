"""The procedural stand-in hand: MANO's file layout and a sound, hand-like mesh."""

from __future__ import annotations

import pickletools
import sys
from collections import Counter

import numpy as np
import pytest
import trimesh

from hope_data.mano import FINGERTIP_VERTEX_IDS, WRIST_CAP_FACES, closed_faces
from hope_data.safe_pickle import MANO_ALLOWED, restricted_load
from hope_data.standin import STANDIN_LABEL, standin_arrays, write_standin_mano


@pytest.fixture(scope="module")
def raw(mano_dir):
    return {side: restricted_load(mano_dir / f"MANO_{side.upper()}.pkl", MANO_ALLOWED) for side in ("right", "left")}


def _edges(faces):
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return Counter(map(tuple, np.sort(e, 1).tolist()))


def test_topology_is_an_open_disk_with_the_wrist_ring(mano_right):
    v, f = mano_right.v_template, mano_right.faces
    assert v.shape == (778, 3) and f.shape == (1538, 3)
    counts = _edges(f)
    assert set(counts.values()) == {1, 2}  # manifold edges
    assert len(v) - len(counts) + len(f) == 1  # Euler characteristic of a disk
    boundary = [e for e, n in counts.items() if n == 1]
    ring = set(np.ravel(boundary).tolist())
    assert len(boundary) == 16 and ring == set(WRIST_CAP_FACES.ravel().tolist())
    assert len({tuple(sorted(t)) for t in f.tolist()}) == 1538
    mesh = trimesh.Trimesh(v, f, process=False)
    assert mesh.is_winding_consistent and mesh.area_faces.min() > 1e-7
    closed = trimesh.Trimesh(v, closed_faces(f), process=False)
    assert closed.is_watertight and closed.is_winding_consistent and closed.volume > 1e-4


def test_hand_proportions_and_placement(mano_right):
    v = mano_right.v_template
    J = mano_right.J_regressor @ v
    tips = v[list(FINGERTIP_VERTEX_IDS)]  # thumb, index, middle, ring, pinky
    assert 0.16 <= np.linalg.norm(tips[2] - J[0]) <= 0.20
    assert np.allclose(J[0], [0.095, 0.006, 0.006], atol=0.01)
    assert (tips[1:4, 0] < J[0, 0] - 0.14).all() and tips[4, 0] < J[0, 0] - 0.11  # fingers point along -x
    assert tips[0, 2] > tips[1, 2] > tips[2, 2] > tips[3, 2] > tips[4, 2]  # thumb on +z, then index..pinky
    assert tips[0, 1] < J[0, 1] - 0.005  # thumb opposed towards the palm side (-y)
    for digit in ([1, 2, 3], [4, 5, 6], [10, 11, 12], [7, 8, 9], [13, 14, 15]):
        steps = np.linalg.norm(np.diff(J[[0] + digit], axis=0), axis=1)
        assert (steps > 0.015).all()  # joints spread along each digit
    # the palm faces -y: palm-region vertex normals below the mid-plane point down
    mesh = trimesh.Trimesh(v, mano_right.faces, process=False)
    palm = (v[:, 0] > J[4, 0] + 0.01) & (v[:, 0] < J[0, 0] - 0.01)
    low = palm & (v[:, 1] < J[0, 1] - 0.004)
    assert (mesh.vertex_normals[low, 1] < 0).mean() > 0.8


def test_weights_regressor_and_bases(mano_right, raw):
    w, jreg = mano_right.weights, mano_right.J_regressor
    assert np.allclose(w.sum(1), 1) and (w >= 0).all()
    assert np.allclose(jreg.sum(1), 1) and (jreg >= 0).all()
    assert np.allclose(raw["right"]["J"], jreg @ mano_right.v_template)
    assert (w.max(0) > 0.5).all()  # every joint owns some vertices
    # smooth: weights change little along any edge, yet do change (blending across joints)
    edges = np.array(list(_edges(mano_right.faces)))
    jump = np.abs(w[edges[:, 0]] - w[edges[:, 1]]).max(1)
    assert jump.max() < 0.6 and np.median(jump) < 0.15
    C = mano_right.hands_components
    assert np.allclose(C @ C.T, np.eye(45), atol=1e-10)
    assert 0 < np.abs(mano_right.hands_mean).max() < 1.0
    assert raw["right"]["hands_coeffs"].shape == (1554, 45)
    assert 0 < np.abs(mano_right.posedirs).max() < 0.02
    assert 0 < np.abs(mano_right.shapedirs).max() < 0.02


def test_file_layout_matches_released_files(mano_dir, raw):
    data = (mano_dir / "MANO_RIGHT.pkl").read_bytes()
    ops = list(pickletools.genops(data))
    assert ops[0][0].name == "PROTO" and ops[0][1] == 2
    globals_ = {arg for op, arg, _ in ops if op.name == "GLOBAL"}
    for name in ("chumpy.reordering Select", "chumpy.ch Ch", "scipy.sparse.csc csc_matrix",
                 "numpy.core.multiarray _reconstruct"):
        assert name in globals_, name
    assert "chumpy" not in sys.modules
    right = raw["right"]
    assert right["hope_standin"] == STANDIN_LABEL
    assert right["f"].dtype == np.uint32 and right["kintree_table"].dtype == np.uint32
    assert right["kintree_table"][0, 0] == 4294967295
    assert right["J_regressor"].format == "csc" and right["bs_style"] == "lbs" and right["bs_type"] == "lrotmin"
    assert right["shapedirs"].state["a"].state["x"].shape == (778, 3, 20)
    left = raw["left"]
    assert np.array_equal(left["v_template"], right["v_template"] * [-1, 1, 1])
    assert np.array_equal(left["shapedirs"].value(), right["shapedirs"].value())  # the released bug
    assert np.array_equal(left["f"], right["f"])


def test_deterministic_per_seed(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    write_standin_mano(a, seed=0)
    write_standin_mano(b, seed=0)
    assert (a / "MANO_RIGHT.pkl").read_bytes() == (b / "MANO_RIGHT.pkl").read_bytes()
    r0, _ = standin_arrays(0)
    r1, _ = standin_arrays(1)
    assert np.array_equal(r0["v_template"], r1["v_template"]) and not np.array_equal(r0["posedirs"], r1["posedirs"])

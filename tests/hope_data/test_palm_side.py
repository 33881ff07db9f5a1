"""The palm side comes from the joints on every geometry, never from the mesh's shape.

Each geometry is a stand-in variant whose palm direction is known by construction
(`standin.palm_direction`); "dorsal-heavy" skews its surface to the back of the hand, as the real
MANO template does, so a shape statistic picks the wrong side on it (checked here, so these tests
would fail under such a rule).
"""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from hope_data import mano
from hope_data.errors import HopeError
from hope_data.standin import VARIANTS, palm_direction, write_standin_mano

SIDES = ("right", "left")


@pytest.fixture(scope="module")
def variant_dirs(tmp_path_factory):
    out = {}
    for variant in VARIANTS:
        d = tmp_path_factory.mktemp(f"mano_{variant}")
        write_standin_mano(d, variant=variant)
        out[variant] = d
    return out


def skew_side(verts, faces) -> np.ndarray:
    """The old shape rule (smallest principal axis, signed by the surface's skew): the rule these
    geometries must be able to fool."""
    w = trimesh.Trimesh(verts, faces, process=False).area_faces
    w = np.bincount(faces.ravel(), np.repeat(w / 3, 3), len(verts))
    w = w / w.sum()
    c = verts - w @ verts
    axis = np.linalg.eigh((c * w[:, None]).T @ c)[1][:, 0]
    return axis * np.sign(w @ (c @ axis) ** 3)


def true_palmar(arrays, variant) -> tuple[np.ndarray, np.ndarray]:
    """(cosine of trimesh's outward vertex normal with the construction's palm direction, palmar mask)."""
    closed = trimesh.Trimesh(arrays.v_template, mano.closed_faces(arrays.faces), process=False)
    mesh = trimesh.Trimesh(arrays.v_template, arrays.faces, process=False)  # the open surface's normals
    normals = mesh.vertex_normals * (1.0 if closed.volume > 0 else -1.0)  # watertight: outwards is known
    cos = normals @ palm_direction(variant, arrays.side)
    return cos, cos > 0


@pytest.mark.parametrize("side", SIDES)
@pytest.mark.parametrize("variant", VARIANTS)
def test_palm_side_points_out_of_the_palm_on_every_geometry(variant_dirs, variant, side):
    arrays = mano.load_mano_arrays(variant_dirs[variant], side)
    palm = mano.palm_side(arrays)
    truth = palm_direction(variant, side)
    assert palm.normal @ truth > 0.99 and palm.tip_normal @ truth > 0.99
    cos, expect = true_palmar(arrays, variant)
    decided = np.abs(cos) > 0.55  # away from the rim and creases, where two normal estimates may differ
    assert decided.mean() > 0.6 and np.array_equal(palm.palmar[decided], expect[decided])
    assert 0.4 < palm.palmar_count / 778 < 0.6
    record = palm.record()
    assert record["palmar_vertices"] == palm.palmar_count and record["side"] == side and "joints" in record["rule"]
    if variant == "dorsal-heavy":
        assert skew_side(arrays.v_template, arrays.faces) @ truth < -0.9  # the geometry fools the shape rule


def test_left_palm_mirrors_right(variant_dirs):
    for variant in VARIANTS:
        right = mano.palm_side(mano.load_mano_arrays(variant_dirs[variant], "right"))
        left = mano.palm_side(mano.load_mano_arrays(variant_dirs[variant], "left"))
        np.testing.assert_allclose(left.normal, right.normal * [-1, 1, 1], atol=1e-9)
        # vertex v is the same anatomical point; only vertices whose normal lies in the palm plane may flip
        assert np.count_nonzero(left.palmar != right.palmar) <= 4


def test_collinear_joints_have_no_palm_side(mano_right):
    import dataclasses

    jreg = np.array(mano_right.J_regressor)
    jreg[mano.PINKY_MCP] = jreg[mano.INDEX_MCP]  # the little finger's MCP on the index's: no plane
    broken = dataclasses.replace(mano_right, J_regressor=jreg)
    with pytest.raises(HopeError, match="key 'J_regressor'.*collinear"):
        mano.palm_side(broken)


def test_synth_rig_and_template_views_face_the_true_palm(variant_dirs):
    from hope_data.pictures import template_mesh, template_views
    from hope_data.synth.hand_rig import hand_rig

    d = variant_dirs["dorsal-heavy"]
    for side in SIDES:
        assert hand_rig(str(d), side).palm_normal @ palm_direction("dorsal-heavy", side) > 0.99
    verts, faces, joints = template_mesh(d)
    palmar_view, dorsal_view = template_views(verts, faces, joints, size=64)
    centre = 0.5 * (verts.min(0) + verts.max(0))
    eye = -palmar_view.world_to_cam[:3, :3].T @ palmar_view.world_to_cam[:3, 3]
    assert (eye - centre) @ palm_direction("dorsal-heavy") > 0.9  # the "palmar" camera looks at the palm
    eye = -dorsal_view.world_to_cam[:3, :3].T @ dorsal_view.world_to_cam[:3, 3]
    assert (eye - centre) @ palm_direction("dorsal-heavy") < -0.9


def test_opentouch_pressure_lands_on_the_palm_of_a_dorsal_heavy_hand(variant_dirs, tmp_path):
    from converters.opentouch import convert as ot
    from converters.opentouch import synth as writer

    d = variant_dirs["dorsal-heavy"]
    seqs = [writer.press_sequence(d, frames=6, seed=0, seq_id="s0")]
    info = writer.write(tmp_path / "raw", seqs, mano_dir=d)
    conv = ot.OpenTouchConverter(info["raw"], mano_dir=d, layout=info["layout"], subdiv_mesh=info["subdiv_mesh"])
    arrays = mano.load_mano_arrays(d, "right")
    cos, _ = true_palmar(arrays, "dorsal-heavy")
    unit = conv.units()[0]
    tracks = list(conv.convert_unit(unit))
    valid = np.concatenate([t.frames["pressure_valid"] for t in tracks]).any(0)
    covered = np.asarray(conv.lifter.w.sum(0)).ravel() > 0
    assert valid.sum() >= 0.8 * covered.sum()  # almost every vertex under the glove keeps its label
    assert np.all(cos[valid] > -0.35) and np.mean(cos[valid] > 0) > 0.85 and cos[valid].mean() > 0.5
    assert conv.store_attrs()["palm_side"]["right"]["palmar_vertices"] == mano.palm_side(arrays).palmar_count


@pytest.mark.parametrize("side", SIDES)
def test_pvdb_pressure_lands_on_the_palm_of_a_dorsal_heavy_hand(variant_dirs, tmp_path, side):
    from converters.pvdb import convert as pvdb
    from hope_data.store import open_store
    from converters.pvdb import synth as pvdb_synth
    from converters.pvdb import synth as writer
    from tests.converters.pvdb.test_synth_writer_pvdb import pad_sequence

    d = variant_dirs["dorsal-heavy"]
    seqs = [pad_sequence(d, side=side, frames=2, seq_id="flat", n_cams=1)]
    raw = tmp_path / "raw"
    records = writer.write(raw, seqs, split="test")
    pvdb_synth.write_camera_estimates(raw / "estimates", seqs, fmt="hope", mano_dir=d, names=[r["name"] for r in records])
    conv = pvdb.PVDBConverter(raw, {"estimates": str(raw / "estimates"), "estimates_format": "hope", "mano_dir": str(d)})
    pvdb.convert(conv, raw / "store", progress=False)
    store = open_store(raw / "store")
    cos, _ = true_palmar(mano.load_mano_arrays(d, side), "dorsal-heavy")
    fr = store.track_frames(0)
    valid = fr["pressure_valid"].any(0)
    assert valid.sum() > 100  # the palm lies on the pad: a broad labelled patch
    assert np.all(cos[valid] > -0.35) and np.mean(cos[valid] > 0) > 0.85 and cos[valid].mean() > 0.5
    assert (fr["contact"] & ~fr["pressure_valid"]).sum() == 0

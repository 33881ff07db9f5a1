"""The synthetic world: physics labels with values, contact prior, determinism, smoothness, plans."""
from __future__ import annotations

import numpy as np
import pytest

from hope_data.geometry import point_triangle_distance
from hope_data.synth import objects as obj
from hope_data import mesh_rasterizer as raster
from hope_data.synth import appearance as rnd
from converters import registry, synth_datasets
from converters.registry import NAMES
from hope_data.synth import world
from hope_data.synth.hand_rig import hand_rig

STIFF = 8.0


def _rest_hand(mano_dir, curls=(0.2, 0.3, 0.3, 0.3, 0.3)):
    rig = hand_rig(str(mano_dir), "right")
    z = np.zeros((1, 3))
    verts, _ = rig.forward(z, rig.pose_from_curls(np.array([curls]), 0.0), np.zeros((1, 10)), z)
    return rig, verts[0]


def _box_under(verts, n, depth, half=0.03):
    """A box whose top face (normal -n) sits so that the most protruding vertex along n is ``depth`` inside."""
    k = int(np.argmax(verts @ n))
    z = -n
    x = np.cross(z, [1.0, 0, 0] if abs(z[0]) < 0.9 else [0, 1.0, 0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    T[:3, 3] = verts[k] + n * (half - depth)
    return obj.make_box((half, half, half)), T, k


def _brute_distance(points, prim, T):
    tris = (prim.vertices @ T[:3, :3].T + T[:3, 3])[prim.faces]
    d = point_triangle_distance(np.repeat(points, len(tris), 0), np.tile(tris, (len(points), 1, 1)))
    return np.asarray(d).reshape(len(points), len(tris)).min(1)


def test_fingertip_two_mm_inside_box_has_pressure_and_contact(mano_dir):
    rig, verts = _rest_hand(mano_dir)
    box, T, k = _box_under(verts, rig.palm_normal, 0.002)
    dist, signed, contact, pressure = world.physics_labels(verts[None], [(box, T[None])], 0.01, STIFF)
    assert contact[0, k] and pressure[0, k] > 0
    np.testing.assert_allclose(signed[0, k], -0.002, atol=1e-9)
    np.testing.assert_allclose(pressure[0, k], STIFF * 2.0, rtol=1e-5)  # 8 kPa/mm x 2 mm
    brute = _brute_distance(verts, box, T)
    np.testing.assert_allclose(dist[0], brute, atol=1e-7)
    np.testing.assert_array_equal(contact[0], brute < 0.01)
    # only vertices inside the box carry load
    inside = signed[0] < 0
    assert np.array_equal(pressure[0] > 0, inside) and inside.sum() < 40


def test_hand_three_cm_away_has_neither(mano_dir):
    rig, verts = _rest_hand(mano_dir)
    box, T, k = _box_under(verts, rig.palm_normal, -0.03)
    dist, _, contact, pressure = world.physics_labels(verts[None], [(box, T[None])], 0.01, STIFF)
    assert not contact.any() and not pressure.any()
    assert dist.min() == pytest.approx(0.03, abs=1e-6)


def test_pressure_grows_with_depth(mano_dir):
    rig, verts = _rest_hand(mano_dir)
    depths = np.array([0.0002, 0.0005, 0.001, 0.002, 0.003, 0.004])
    p = []
    for d in depths:
        box, T, k = _box_under(verts, rig.palm_normal, d)
        p.append(world.physics_labels(verts[None], [(box, T[None])], 0.01, STIFF)[3][0, k])
    assert np.all(np.diff(p) > 0)
    np.testing.assert_allclose(p, STIFF * depths * 1000, rtol=1e-4)


def test_flexion_axes_curl_fingers_towards_the_palm(mano_dir):
    rig, rest = _rest_hand(mano_dir, curls=(0, 0, 0, 0, 0))
    z = np.zeros((1, 3))
    _, j0 = rig.forward(z, np.zeros((1, 45)), np.zeros((1, 10)), z)
    for k in range(5):
        c = np.zeros((1, 5))
        c[0, k] = 0.3
        _, j1 = rig.forward(z, rig.pose_from_curls(c, 0.0), np.zeros((1, 10)), z)
        tip = 4 + 4 * k
        assert (j1[0, tip] - j0[0, tip]) @ rig.palm_normal > 0.01  # fingertip moves to the palm side
        others = [4 + 4 * m for m in range(5) if m != k]
        np.testing.assert_allclose(j1[0, others], j0[0, others], atol=1e-6)
    assert rig.tip_pads.sum(1).min() > 3 and rig.palm_region.sum() > 20


@pytest.fixture(scope="module")
def sequences(mano_dir):
    kw = dict(mano_dir=mano_dir, num_cameras=1, width=96, height=72)
    return {
        "box_wrap": world.make_sequence("box", "wrap", 24, 3, render=False, **kw),
        "cyl_pinch": world.make_sequence("cylinder", "pinch", 24, 4, render=False, **kw),
        "pad_tip": world.make_sequence("pad", "fingertip_press", 24, 5, render=False, **kw),
        "lid_two": world.make_sequence("articulated_box", "palm_press", 24, 6, render=False, two_hands=True, **kw),
    }


def test_pressure_only_where_contact_over_whole_sequences(sequences):
    for name, seq in sequences.items():
        for h in [seq.hand] + seq.other_hands:
            assert h.pressure_kpa.shape == (seq.num_frames, 778)
            assert not np.any((h.pressure_kpa > 0) & ~h.contact), name
            assert np.array_equal(h.contact, h.distance_m < 0.01), name
            assert h.pressure_kpa.max() > 1.0 and h.contact.any(), name  # contact actually happens
            first, last = h.contact[0].any(), h.contact[-1].any()
            assert not first and not last, name  # approach from and retreat to a distance
        assert np.array_equal(seq.pressure_kpa, seq.hand.pressure_kpa)


def test_articulated_box_lid_follows_its_angle(sequences):
    seq = sequences["lid_two"]
    bottom, top = seq.parts
    assert (bottom.name, top.name) == ("bottom", "top")
    for t in (0, seq.num_frames // 2, seq.num_frames - 1):
        a = seq.articulation[t]
        R = np.eye(4)
        R[:3, :3] = obj.rotation_z(-a)
        np.testing.assert_allclose(top.part_to_world[t], bottom.part_to_world[t] @ R, atol=1e-12)
    assert seq.articulation[0] - seq.articulation[-1] > 0.2  # the pressed lid closes
    assert seq.other_hands[0].side == "left"


def test_pad_image_samples_back_vertex_pressure(sequences):
    seq = sequences["pad_tip"]
    T = seq.pad_to_world
    t = int(np.argmax(seq.pressure_kpa.sum(1)))
    loaded = seq.pressure_kpa[t] > 2.0
    local = (seq.hand.vertices[t] - T[:3, 3]) @ T[:3, :3]
    col, row = local[loaded, 0] / obj.PAD_PITCH_M, local[loaded, 1] / obj.PAD_PITCH_M
    import cv2

    img = seq.pad_pressure_kpa[t].astype(np.float32)
    sampled = cv2.remap(img, col.astype(np.float32)[None], row.astype(np.float32)[None], cv2.INTER_LINEAR)[0]
    rel = np.abs(sampled - seq.pressure_kpa[t, loaded]) / seq.pressure_kpa[t, loaded]
    assert np.median(rel) < 0.25
    assert seq.pad_pressure_kpa.shape == (seq.num_frames, 105, 185)
    assert not seq.pad_pressure_kpa[~seq.contact.any(1)].any()  # no load, no reading


def test_trajectories_are_samples_of_one_smooth_curve(mano_dir):
    a = world.make_sequence("sphere", "fingertip_press", 60, 11, mano_dir, render=False)
    b = world.make_sequence("sphere", "fingertip_press", 119, 11, mano_dir, render=False)
    np.testing.assert_allclose(b.hand.joints[::2], a.hand.joints, atol=1e-5)  # same curve, denser sampling
    step_a, step_b = (np.linalg.norm(np.diff(s.hand.joints, axis=0), axis=-1).max() for s in (a, b))
    assert step_a < 0.05 and step_b < 0.6 * step_a
    # halving the time step quarters the second differences of a C2 curve; a kink would only halve them
    acc_a, acc_b = (np.linalg.norm(np.diff(s.hand.joints, 2, axis=0), axis=-1).max() for s in (a, b))
    assert acc_b < 0.35 * acc_a


def test_same_seed_same_arrays_and_jpeg_bytes(mano_dir):
    kw = dict(mano_dir=mano_dir, num_cameras=2, width=80, height=60)
    a = world.make_sequence("box", "fingertip_press", 5, 21, **kw)
    b = world.make_sequence("box", "fingertip_press", 5, 21, **kw)
    c = world.make_sequence("box", "fingertip_press", 5, 22, **kw)
    for name in ("global_orient", "hand_pose", "transl", "vertices", "betas"):
        np.testing.assert_array_equal(getattr(a.hand, name), getattr(b.hand, name))
    for name in ("pressure_kpa", "contact", "distance_m"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert [cam.images for cam in a.cameras] == [cam.images for cam in b.cameras]
    assert a.cameras[0].images[0][:2] == b"\xff\xd8" and len(a.cameras[0].images) == 5
    assert not np.array_equal(a.hand.vertices, c.hand.vertices)


def test_blanching_lightens_loaded_fingertips_in_the_render(mano_dir):
    rig, verts = _rest_hand(mano_dir)
    tips = rig.tip_pads.any(0)
    n = rig.palm_normal
    K = raster.intrinsics(160, 120, 50.0)
    eye = verts.mean(0) + 0.35 * n  # looking at the palm side
    w2c = raster.look_at(eye, verts.mean(0), up=np.cross(n, [1.0, 0, 0]) if abs(n[0]) < 0.9 else [0, 0, 1.0])
    skin = np.tile(rnd.SKIN_TONES_RGB[2], (778, 1))
    normals = rig.posed_normals(verts)
    light = n.copy()
    pressure = np.where(tips, 25.0, 0.0)
    imgs = [raster.render_mesh(verts, rig.outward_faces, raster.shade(rnd.blanch(skin, p), normals, light), K, w2c, 160, 120,
                            cull_backfaces=True) for p in (np.zeros(778), pressure)]
    uv = np.round(raster.project_points(verts[tips], K, w2c)).astype(int)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < 160) & (uv[:, 1] >= 0) & (uv[:, 1] < 120)
    lum = [img[uv[ok, 1], uv[ok, 0]].astype(float) @ [0.299, 0.587, 0.114] for img in imgs]
    assert ok.sum() > 10 and np.median(lum[1] - lum[0]) > 20
    # pixels of unloaded skin (the palm centre) are unchanged
    palm_uv = np.round(raster.project_points(verts[rig.palm_region], K, w2c)).astype(int)
    far_from_tips = np.array([np.abs(uv - p).sum(1).min() > 6 for p in palm_uv])
    pu = palm_uv[far_from_tips]
    assert np.array_equal(imgs[0][pu[:, 1], pu[:, 0]], imgs[1][pu[:, 1], pu[:, 0]])


@pytest.mark.parametrize("source", NAMES)
def test_source_plans(mano_dir, source):
    seqs = synth_datasets.make_sequences(source, 2, 8, 1, mano_dir, width=64, height=48, render=False)
    plan = registry.source(source).synth.PLAN
    assert [s.kind for s in seqs] == [plan["kinds"][i % len(plan["kinds"])] for i in range(2)]
    assert len({s.grasp for s in seqs}) == 2  # grasps vary
    for s in seqs:
        assert len(s.cameras) == plan["cameras"] and s.num_frames == plan.get("frames", 8)
        assert s.contact.any() and s.cameras[0].K.shape == (3, 3)
        assert (s.pad_pressure_kpa is not None) == ("pad" in plan["kinds"])  # the pad sources: PVDB, EgoPressure
    assert [len(s.other_hands) for s in seqs] == ([0, 1] if source == "arctic" else [0, 0])


def test_scripted_press_loads_its_finger_and_its_shape_marks_the_hold(mano_dir):
    """fingers=(2,) presses with the middle fingertip; the hand holds the grasp's shape exactly while it presses."""
    seq = world.make_sequence("pad", "fingertip_press", 40, 7, mano_dir, render=False, fingers=(2,), depth_m=(0.003, 0.005))
    rig = hand_rig(str(mano_dir), "right")
    tau, ph = seq.extra["tau"], seq.extra["phases"]
    hold = (tau >= ph["hold"]) & (tau <= ph["release"])
    loaded = seq.pressure_kpa[hold] > 1.0
    assert loaded.any(1).all()
    assert loaded[:, rig.distal[2]].sum() >= 0.6 * loaded.sum()  # the middle fingertip carries the load
    assert 0.003 <= seq.extra["target_depth_m"] <= 0.005
    assert seq.pressure_kpa.max() >= STIFF * 2.5  # a firm press: some vertex goes 2.5 mm in
    pose = seq.hand.hand_pose
    np.testing.assert_allclose(pose[hold], np.broadcast_to(pose[hold][0], pose[hold].shape), atol=1e-12)
    arriving = (tau > 0.5 * ph["touch"]) & (tau <= ph["touch"])  # the finger arrives lifted, then settles
    assert arriving.sum() >= 3 and np.abs(pose[arriving] - pose[hold][0]).max(1).min() > 0.1
    assert not seq.contact[tau < ph["touch"]].any()


def _palm_tilt_deg(seq, rig) -> float:
    """Angle between the palm normal and the pad's normal during the hold (the pad: a thin box)."""
    from scipy.spatial.transform import Rotation

    tau, ph = seq.extra["tau"], seq.extra["phases"]
    i = int(np.flatnonzero((tau >= ph["hold"]) & (tau <= ph["release"]))[0])
    pad = seq.parts[0]
    thin = np.argmin(np.ptp(pad.vertices, axis=0))  # the pad's normal is its thinnest axis
    pad_normal = pad.part_to_world[i, :3, thin]
    palm = Rotation.from_rotvec(seq.hand.global_orient[i]).as_matrix() @ rig.palm_normal
    return float(np.degrees(np.arccos(min(1.0, abs(palm @ pad_normal)))))


def test_a_palm_press_touches_with_the_palm(mano_dir):
    """A flat-hand press puts the palm on the pad, not only the thumb tip (before, the thumb's rest curl
    put its tip below the palm: in 11 of the demo's 12 PVDB palm presses it was all that touched)."""
    rig = hand_rig(str(mano_dir), "right")
    for seed in range(6):
        seq = world.make_sequence("pad", "palm_press", 20, seed, mano_dir, render=False, depth_m=(0.003, 0.005),
                                  press_direction="scripted")
        touching = seq.pressure_kpa[int(np.argmax((seq.pressure_kpa > 0).sum(1)))] > 0
        on_palm, on_thumb = (touching & rig.palm_region).sum(), (touching & rig.distal[0]).sum()
        assert on_palm >= 5 and on_palm >= 0.2 * touching.sum() and on_thumb < touching.sum(), (seed, on_palm, on_thumb)


def test_scripted_palm_press_lies_flat_drawn_one_tilts(mano_dir):
    """press_direction="scripted" presses along the palm normal itself; "drawn" tilts it (same random stream)."""
    rig = hand_rig(str(mano_dir), "right")
    tilts = {}
    for direction in ("scripted", "drawn"):
        seqs = [world.make_sequence("pad", "palm_press", 20, seed, mano_dir, render=False, depth_m=(0.003, 0.005),
                                    press_direction=direction) for seed in range(3)]
        tilts[direction] = [_palm_tilt_deg(s, rig) for s in seqs]
        assert all(s.extra["press_direction"] == direction for s in seqs)
    assert max(tilts["scripted"]) < 0.1
    assert min(tilts["drawn"]) > 0.5  # 0.08 rad noise: a few degrees
    with pytest.raises(Exception, match="field 'press_direction'"):
        world.make_sequence("pad", "palm_press", 5, 0, mano_dir, press_direction="sideways")


def test_bad_kind_or_grasp_is_a_one_line_error(mano_dir):
    from hope_data.errors import HopeError

    with pytest.raises(HopeError, match="field 'grasp'"):
        world.make_sequence("pad", "wrap", 5, 0, mano_dir)
    with pytest.raises(HopeError, match="field 'kind'"):
        world.make_sequence("teapot", "wrap", 5, 0, mano_dir)
    with pytest.raises(HopeError, match="field 'fingers'"):
        world.make_sequence("pad", "palm_press", 5, 0, mano_dir, fingers=(1,))
    with pytest.raises(HopeError, match="field 'depth_m'"):
        world.make_sequence("pad", "palm_press", 5, 0, mano_dir, depth_m=(0.004, 0.02))


def test_cli_writes_the_layout_and_passes_writer_flags(tmp_path, mano_dir):
    from typer.testing import CliRunner

    from converters.synthesize import app

    runner = CliRunner()
    out = tmp_path / "pv"
    res = runner.invoke(app, ["pvdb", str(out), "--sequences", "1", "--frames", "3", "--seed", "2", "--mano-dir",
                              str(mano_dir), "--width", "64", "--height", "36", "--cameras", "1", "--retake",
                              "--participant", "9001_cli"])
    assert res.exit_code == 0, res.output
    seq_dirs = sorted(p.name for p in (out / "data" / "test" / "9001_cli").iterdir())
    assert any("retake" in name for name in seq_dirs) and len(seq_dirs) == 2
    assert all(len(list((out / "data" / "test" / "9001_cli" / n / "force").iterdir())) == 3 for n in seq_dirs)
    bad = runner.invoke(app, ["pvdb", str(tmp_path / "x"), "--frames", "2", "--mano-dir", str(mano_dir), "--no-such"])
    assert bad.exit_code == 1 and "error: hope-synth: option '--no-such'" in bad.output
    assert len([line for line in bad.output.splitlines() if line.startswith("error")]) == 1


def test_scripted_fingertip_direction_follows_the_finger_alone(mano_dir):
    """press_direction="scripted" for a fingertip press: the middle of the pulp directions, set by the
    hand's shape alone (the same whatever the random state). The pulp directions are those between
    the pad normal and the finger's distal direction along which the pressing tip reaches > 4 mm
    beyond every other vertex; "drawn" picks among them with the random state."""
    from hope_data.synth.grasps import _fingertip_direction, unit

    rig = hand_rig(str(mano_dir), "right")
    curls = np.array([0.3, 0.2, 0.8, 0.8, 0.8])  # index straight enough to press, the others curled away
    z = np.zeros((1, 3))
    verts, joints = rig.forward(z, rig.pose_from_curls(curls, 0.2), np.zeros((1, 10)), z)
    verts, joints = verts[0], joints[0]
    scripted = [_fingertip_direction(rig, verts, joints, [1], np.random.default_rng(s), scripted=True) for s in range(6)]
    drawn = [_fingertip_direction(rig, verts, joints, [1], np.random.default_rng(s)) for s in range(6)]
    for u in scripted[1:]:
        np.testing.assert_allclose(u, scripted[0], atol=1e-12)
    pad_n = unit(rig.posed_normals(verts)[rig.tip_pads[1]].sum(axis=0))
    distal = unit(joints[8] - joints[7])
    tip = rig.distal[1]
    reach = lambda u: (verts @ u)[tip].max() - (verts @ u)[~tip].max()  # noqa: E731
    pulp = [w for w in np.linspace(0.0, 1.0, 11) if reach(unit((1 - w) * pad_n + w * distal)) > 0.004]
    assert len(pulp) >= 3  # a choice to make
    middle = pulp[len(pulp) // 2]
    np.testing.assert_allclose(scripted[0], unit((1 - middle) * pad_n + middle * distal), atol=1e-9)
    assert reach(scripted[0]) > 0.004
    assert len({tuple(np.round(u, 6)) for u in drawn}) >= 2  # drawn: the random state chooses


def test_release_constraints_pose_left_hands_with_the_sources_left_model(mano_dir):
    """Every caller of release_constraints (hope-synth, the demo, the benchmarks) poses DexYCB's and ARCTIC's
    left hands with the left file as released, the model their converters pose them with."""
    from converters.arctic import convert as arctic
    from converters.dexycb import convert as dexycb
    from converters.synth_datasets import release_constraints
    from hope_data.synth.world import make_sequence

    assert release_constraints("dexycb", 0)["left_model"] == dexycb.LEFT_MODEL == "as-released"
    assert release_constraints("arctic", 1)["left_model"] == arctic.LEFT_MODEL == "as-released"
    assert "left_model" not in release_constraints("pvdb", 0)  # PVDB's hands are reconstructor estimates: fixed
    seq = make_sequence("cylinder", "pinch", 2, 1, mano_dir, side="left", render=False, num_cameras=1,
                        **{**release_constraints("dexycb", 0), "camera_fovs": None})
    from hope_data.mano import get_layer, mano_vertices

    h = seq.hand
    want = mano_vertices(get_layer(mano_dir, "left", left_model="as-released"), h.global_orient, h.hand_pose, h.betas,
                         h.transl)
    np.testing.assert_allclose(h.vertices, want, atol=1e-6)

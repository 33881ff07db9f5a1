"""The PVDB fixture writer: raw layout, units and geometry as ../shared/formats/pvdb.md describes."""
from __future__ import annotations

import json
import pickle

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from hope_data.mesh_rasterizer import intrinsics, look_at
from hope_data.synth.sequence import SynthCamera, SynthHand, SynthSequence
from converters.pvdb import synth as writer

PITCH = 0.00125


def _rigid(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def blob_map(shape_frames: int, centre_rc, sigma_cells: float, peak: float) -> np.ndarray:
    r, c = np.mgrid[0:105, 0:185]
    m = peak * np.exp(-((r - centre_rc[0]) ** 2 + (c - centre_rc[1]) ** 2) / (2 * sigma_cells ** 2))
    return np.repeat(m[None].astype(np.float32), shape_frames, 0)


def rect_map(shape_frames: int, rows, cols, value: float) -> np.ndarray:
    m = np.zeros((shape_frames, 105, 185), np.float32)
    m[:, rows[0]:rows[1], cols[0]:cols[1]] = value
    return m


def pad_sequence(mano_dir, *, side="right", frames=3, tilt_deg=0.0, lift_m=0.0, pressure=None, seq_id="s0",
                 n_cams=4) -> SynthSequence:
    """A flat hand lying palm-down over the pad centre, optionally tilted about the pad's x axis."""
    from hope_data.mano import get_layer, load_mano_arrays, palm_side, rest_wrist_joint

    # PVDB's hands are reconstructor estimates: the "fixed" left model (converters.pvdb.LEFT_MODEL)
    arrays = load_mano_arrays(mano_dir, side, left_model="fixed")
    layer = get_layer(mano_dir, side, left_model="fixed")
    normal = palm_side(arrays).normal
    # Palm normal -> pad -z, then tilt about pad x.
    align, _ = Rotation.align_vectors([[0, 0, -1.0]], [normal])
    R_pad = Rotation.from_euler("x", tilt_deg, degrees=True) * align
    betas = np.linspace(-0.5, 0.5, 10) * 0.3
    j0 = rest_wrist_joint(arrays, betas[None])[0]
    rest = (arrays.v_template + arrays.shapedirs @ betas - j0) @ R_pad.as_matrix().T + j0
    centre = np.array([185 * PITCH / 2, 105 * PITCH / 2, 0.0])
    go_pad = np.repeat(R_pad.as_rotvec()[None], frames, 0)
    shift = np.array([[0.004 * t, -0.002 * t, 0.0] for t in range(frames)])
    mid = rest.mean(0)
    transl_pad = centre - np.array([mid[0], mid[1], rest[:, 2].min() - lift_m]) + shift
    # Synthetic world != pad frame: place the pad somewhere.
    pad_to_world = _rigid([0.3, -0.2, 0.5], [0.4, -0.1, 0.8])
    Rw, tw = pad_to_world[:3, :3], pad_to_world[:3, 3]
    go_w = Rotation.from_matrix(Rw @ Rotation.from_rotvec(go_pad).as_matrix()).as_rotvec()
    transl_w = (j0 + transl_pad) @ Rw.T + tw - j0
    hand_pose = np.zeros((frames, 45))
    with torch.no_grad():
        out = layer(torch.tensor(go_w), torch.tensor(hand_pose), torch.tensor(np.repeat(betas[None], frames, 0)),
                    torch.tensor(transl_w))
    verts = out.vertices.double().numpy()
    hand = SynthHand(side=side, betas=betas, global_orient=go_w, hand_pose=hand_pose, transl=transl_w, vertices=verts,
                     joints=out.joints.double().numpy(), present=np.ones(frames, bool))
    target = pad_to_world[:3, :3] @ centre + tw
    up = Rw[:, 2]
    cams = []
    for c in range(n_cams):
        a = 2 * np.pi * c / n_cams + 0.4
        eye_pad = centre + np.array([0.45 * np.cos(a), 0.45 * np.sin(a), 0.45])
        eye = Rw @ eye_pad + tw
        K = intrinsics(1920, 1080, 55.0)
        cams.append(SynthCamera(camera_id=str(c), K=K, world_to_cam=look_at(eye, target, up), width=1920, height=1080))
    pad_kpa = blob_map(frames, (52, 130), 7.0, 20.0) if pressure is None else pressure
    zeros = np.zeros((frames, 778), np.float32)
    return SynthSequence(sequence_id=seq_id, kind="pad", grasp="palm_press", fps=15.0, hand=hand, parts=[], cameras=cams,
                         contact=zeros.astype(bool), pressure_kpa=zeros, distance_m=zeros, pad_pressure_kpa=pad_kpa,
                         pad_to_world=pad_to_world)


@pytest.fixture(scope="module")
def written(tmp_path_factory, mano_dir):
    out = tmp_path_factory.mktemp("pvdb_raw")
    seq = pad_sequence(mano_dir, frames=2)
    records = writer.write(out, [seq], split="test", missing_metadata=True, wrong_shape_force=True, no_side_name=True,
                           retake=True, excluded_sequence=True)
    return out, seq, records


def test_layout_and_metadata(written):
    out, seq, records = written
    clean = next(r for r in records if r["case"] == "")
    d = out / "data" / clean["unit"]
    meta = json.loads((d / "metadata.json").read_text())
    assert meta["num_frames"] == 2 and meta["num_cameras"] == 4 and len(meta["timesteps"]) == 2
    assert {"Skintone", "Light Direction"} <= set(meta["participant"])
    for c in range(4):
        cal = meta["camera_calibrations"][str(c)]
        assert {"fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"} <= set(cal)
        mv = np.array(cal["ModelViewMatrix"])
        assert mv.shape == (4, 4) and np.allclose(mv[:3, :3] @ mv[:3, :3].T, np.eye(3), atol=1e-9)
        # millimetres: the camera sits ~0.64 m from the pad centre
        pv_from_synth = writer.pv_world_from_synth(seq)
        centre_pv = pv_from_synth @ np.r_[seq.pad_to_world[:3, :3] @ [0.115625, 0.065625, 0] + seq.pad_to_world[:3, 3], 1]
        cam_centre = -mv[:3, :3].T @ mv[:3, 3] / 1000
        assert 0.55 < np.linalg.norm(cam_centre - centre_pv[:3]) < 0.75
        # all four pad corners project into the 1920 x 1080 image (PV's recipe, no distortion)
        corners = np.float32([[0.149, -0.001, 0.251], [0.014, -0.001, 0.251], [0.014, -0.001, 0.016], [0.149, -0.001, 0.016]])
        K = np.array([[cal["fx"], 0, cal["cx"]], [0, cal["fy"], cal["cy"]], [0, 0, 1]])
        img, _ = cv2.projectPoints(corners, cv2.Rodrigues(mv[:3, :3])[0], mv[:3, 3] / 1000, K, np.array([]))
        assert (img[:, 0, 0] > 0).all() and (img[:, 0, 0] < 1920).all() and (img[:, 0, 1] > 0).all() and (img[:, 0, 1] < 1080).all()
        jpg = cv2.imread(str(d / f"camera_{c}" / "00001.jpg"))
        assert jpg.shape == (1080, 1920, 3)


def test_force_pickles_are_plain_arrays_in_counts(written):
    out, seq, records = written
    d = out / "data" / records[0]["unit"]
    with open(d / "force" / "00000.pkl", "rb") as f:
        arr = pickle.load(f)  # our own file
    assert type(arr) is np.ndarray and arr.dtype == np.float32 and arr.shape == (105, 185)
    # kPa = counts / 1736 / 0.00125^2 / 1000, i.e. 2.7125 counts per kPa
    kpa = arr / 2.7125
    # sensel (r, c) of PV's grid sits at pad-frame (c * 235/185, r * 135/105) mm: compare with the analytic blob
    r, c = np.mgrid[0:105, 0:185]
    rs, cs = r * (0.135 / 105) / PITCH, c * (0.235 / 185) / PITCH
    expect = 20 * np.exp(-((rs - 52) ** 2 + (cs - 130) ** 2) / (2 * 7.0 ** 2))
    inside = (rs <= 104) & (cs <= 184)
    assert np.abs(kpa - expect)[inside].max() < 0.35  # bilinear resampling of a smooth blob
    assert np.all(kpa[~inside] <= expect[~inside] + 0.35)


def test_pad_frame_lands_on_pv_rectangle():
    # sensel (r, c) -> world (X, Z) = (0.149 - 0.135 r / 105, 0.016 + 0.235 c / 185) on the plane Y = -0.001
    for r, c in [(0, 0), (105, 185), (30, 100)]:
        p = writer.PAD_TO_PV_WORLD @ np.array([c * 0.235 / 185, r * 0.135 / 105, 0.0, 1.0])
        assert np.allclose(p[:3], [0.149 - 0.135 * r / 105, -0.001, 0.016 + 0.235 * c / 185])
    assert np.isclose(np.linalg.det(writer.PAD_TO_PV_WORLD[:3, :3]), 1.0)


def test_awkward_cases(written):
    out, seq, records = written
    by_case = {r["case"]: out / "data" / r["unit"] for r in records}
    assert not (by_case["missing_metadata"] / "metadata.json").exists()
    with open(by_case["wrong_shape_force"] / "force" / "00001.pkl", "rb") as f:
        assert pickle.load(f).shape == (185, 105)
    name = by_case["no_side"].name
    assert "left" not in name and "right" not in name
    assert by_case["retake"].name.endswith("_retake") and "right" in by_case["retake"].name
    assert "calibration" in by_case["excluded"].name

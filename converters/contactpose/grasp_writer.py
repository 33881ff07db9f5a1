"""One synthetic grasp written as the ContactPose release lays it out (../shared/formats/contactpose.md): the helper
of converters/contactpose/synth.py.

A ContactPose grasp holds the hand still on the object while the participant moves the object in front of three
Kinects, so a grasp is made from the world sequence's hold phase, where the world's hand is rigid relative to
the object: the frames with tau in [hold, release]. From the middle one:

- the MANO fit in the object frame (``hTm`` a random rigid transform, pose = [global axis-angle, N PCA
  coefficients relative to the mean]): N = 45 is the world's hand exactly, N = 15 its least-squares projection
  (as a lower-dimensional fit is);
- the object model (the world's mesh subdivided to ``MAX_EDGE_M``, millimetres) and the contact map (the same
  mesh in metres, R = G = B = a thermal-like value that falls off with the distance to the hand, and a patch of
  exact zeros, "not seen", next to the contact);
- annotations.json (per frame ``oTw``, cameras with sensor intrinsics and ``wTc``, hands [left, right]) and the
  colour PNGs of each camera rendered in the sensor's orientation, then stored rotated as the release stores them.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from converters.contactpose import release as cp

MAX_EDGE_M = 0.004  # the object models are high-poly; the world's primitives are not
THERMAL_FALLOFF_M = 0.004
UNSEEN_RADIUS_M = 0.008
_ROTATE = {"kinect2_left": cv2.ROTATE_90_CLOCKWISE, "kinect2_right": cv2.ROTATE_90_COUNTERCLOCKWISE,
           "kinect2_middle": cv2.ROTATE_180}  # the array form of get_A's flips (pixel W - 1 - u where A has W - u)


def pose_dict(T: np.ndarray) -> dict:
    """A 4x4 rigid transform as the release's pose dict: quaternion [w, x, y, z] and translation."""
    x, y, z, w = Rotation.from_matrix(np.asarray(T)[:3, :3]).as_quat()
    return {"rotation": [float(w), float(x), float(y), float(z)],
            "translation": [float(v) for v in np.asarray(T)[:3, 3]]}


def hold_frames(seq) -> np.ndarray:
    """World frames of the hold phase (the hand rigid on the object); at least the one nearest its middle."""
    tau, ph = np.asarray(seq.extra["tau"]), seq.extra["phases"]
    frames = np.flatnonzero((tau >= ph["hold"]) & (tau <= ph["release"]))
    if not frames.size:
        frames = np.array([int(np.argmin(np.abs(tau - 0.5 * (ph["hold"] + ph["release"]))))])
    return frames


@dataclass
class GraspFit:
    side: str
    frames: np.ndarray  # world frames written, in order
    betas: np.ndarray
    pose: dict[int, np.ndarray]  # N -> (3 + N,) pose as the release writes it
    hTm: np.ndarray  # (4, 4)
    hand_vertices: np.ndarray  # (778, 3) the world's hand in the object frame (the N = 45 fit's hand)
    joints: np.ndarray  # (21, 3) object frame


def grasp_fit(seq, mano_dir, rng, left_model: str) -> GraspFit:
    """The grasp's MANO fit from the middle hold frame: object-frame MANO, a random hTm, PCA coefficients."""
    from hope_data.mano import load_mano_arrays, rest_wrist_joint, transform_mano_to_frame

    hand, part = seq.hand, seq.parts[0]
    frames = hold_frames(seq)
    f0 = int(frames[len(frames) // 2])
    arrays = load_mano_arrays(mano_dir, hand.side, left_model)
    wrist = rest_wrist_joint(arrays, np.asarray(hand.betas, np.float64))
    obj_to_world = np.asarray(part.part_to_world[f0], np.float64)
    world_to_obj = np.linalg.inv(obj_to_world)
    go_o, tr_o = transform_mano_to_frame(hand.global_orient[f0:f0 + 1], hand.transl[f0:f0 + 1], world_to_obj[:3, :3],
                                         world_to_obj[:3, 3], wrist)
    Q = Rotation.from_rotvec(rng.normal(0.0, 1.0, 3)).as_matrix()  # hTm's rotation, undone by the fit's orientation
    go_m = Rotation.from_matrix(Q.T @ Rotation.from_rotvec(go_o[0]).as_matrix()).as_rotvec()
    hTm = np.eye(4)
    hTm[:3, :3], hTm[:3, 3] = Q, tr_o[0] + wrist - Q @ wrist
    rel = np.asarray(hand.hand_pose[f0], np.float64) - arrays.hands_mean
    pose = {}
    for n in (15, 45):
        comps = arrays.hands_components[:n]
        coeffs = np.linalg.lstsq(comps.T, rel, rcond=None)[0]  # exact for 45, the projection below
        pose[n] = np.concatenate([go_m, coeffs])
    verts = (hand.vertices[f0] - obj_to_world[:3, 3]) @ obj_to_world[:3, :3]
    joints = (hand.joints[f0] - obj_to_world[:3, 3]) @ obj_to_world[:3, :3]
    return GraspFit(hand.side, frames, np.asarray(hand.betas, np.float64), pose, hTm, verts, joints)


def dense_object(part) -> tuple[np.ndarray, np.ndarray]:
    """The part's mesh subdivided to MAX_EDGE_M (the same surface: only flat triangles are split)."""
    import trimesh

    v, f = trimesh.remesh.subdivide_to_size(np.asarray(part.vertices, np.float64), np.asarray(part.faces), MAX_EDGE_M)
    mesh = trimesh.Trimesh(v, f, process=True)  # merge the duplicated edge midpoints
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)


def thermal_values(object_vertices: np.ndarray, hand_vertices: np.ndarray, rng) -> np.ndarray:
    """(M,) uint8 grey levels: a warm imprint where the hand is near, a cool background, and a "not seen" patch of
    exact zeros centred on an object point in contact (so that unobserved values sit next to the hand)."""
    from scipy.spatial import cKDTree

    d = cKDTree(hand_vertices).query(object_vertices)[0]
    value = 0.06 + 0.85 * np.exp(-(d / THERMAL_FALLOFF_M) ** 2) + rng.normal(0.0, 0.01, len(d))
    grey = np.clip(np.round(value * 255.0), 1, 255).astype(np.uint8)  # observed values are never exactly 0
    warm = np.flatnonzero(d < 0.002)
    centre = object_vertices[rng.choice(warm)] if warm.size else object_vertices[int(np.argmin(d))]
    grey[np.linalg.norm(object_vertices - centre, axis=1) < UNSEEN_RADIUS_M] = 0
    grey[rng.uniform(size=len(d)) < 0.01] = 0  # a few scattered occlusions
    return grey


def write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray, grey: np.ndarray | None = None) -> None:
    import trimesh

    colours = None if grey is None else np.stack([grey, grey, grey, np.full_like(grey, 255)], axis=1)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(trimesh.Trimesh(vertices, faces, vertex_colors=colours, process=False).export(file_type="ply"))


def mano_rows(fit: GraspFit, num_pca: int, null_row: bool) -> list:
    """[left, right] rows of mano_fits_<N>.json; the other hand's row says invalid; ``null_row``: the hand's is null."""
    rows = []
    for side in cp.HANDS:
        if side != fit.side:
            rows.append({"valid": False, "pose": [0.0] * (3 + num_pca), "betas": [0.0] * 10,
                         "mTc": pose_dict(np.eye(4))})
        elif null_row:
            rows.append(None)
        else:
            rows.append({"valid": True, "pose": [float(x) for x in fit.pose[num_pca]],
                         "betas": [float(b) for b in fit.betas], "mTc": pose_dict(np.linalg.inv(fit.hTm))})
    return rows


def sensor_intrinsics(cam) -> np.ndarray:
    """The world camera's intrinsics at the sensor size (the world renders at another size, same aspect)."""
    K = np.asarray(cam.K, np.float64).copy()
    K[0] *= cp.SENSOR_SIZE[0] / cam.width
    K[1] *= cp.SENSOR_SIZE[1] / cam.height
    return K


def annotations(seq, fit: GraspFit, cameras: list, *, null_frame: int, with_size: bool,
                invalid_cameras: dict | None = None) -> dict:
    """``invalid_cameras``: camera name -> the K written for it (None: ``K: null``), marked ``valid: false`` with a
    null ``wTc`` (the release's loader reads nothing but ``valid`` of an invalid camera)."""
    part = seq.parts[0]
    invalid_cameras = invalid_cameras or {}
    frames = []
    for k, wf in enumerate(fit.frames):
        if k == null_frame:
            frames.append(None)  # a null annotation
            continue
        frames.append({"oTw": pose_dict(np.linalg.inv(part.part_to_world[wf])), "object_pose_optimized": k > 0,
                       "hTo": [pose_dict(np.eye(4)), pose_dict(np.eye(4))]})
    cams = {}
    for c, name in enumerate(cp.CAMERAS):
        if name in invalid_cameras:
            cams[name] = {"valid": False, "K": invalid_cameras[name], "wTc": None}
        elif c < len(cameras):
            K = sensor_intrinsics(cameras[c])
            entry_K = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]}
            if with_size:
                entry_K.update(width=cp.SENSOR_SIZE[0], height=cp.SENSOR_SIZE[1])
            cams[name] = {"valid": True, "K": {k: (v if isinstance(v, int) else float(v)) for k, v in entry_K.items()},
                          "wTc": pose_dict(np.linalg.inv(cameras[c].world_to_cam))}
        else:
            cams[name] = {"valid": False, "K": {"fx": 1.0, "fy": 1.0, "cx": 0.0, "cy": 0.0},
                          "wTc": pose_dict(np.eye(4))}
    hands = [{"valid": side == fit.side, "moving": False,
              "joints": fit.joints.tolist() if side == fit.side else [[0.0] * 3] * 21} for side in cp.HANDS]
    return {"frames": frames, "cameras": cams, "hands": hands}


def sensor_image(cam, world_frame: int, K: np.ndarray, marker_cam: np.ndarray | None) -> np.ndarray:
    """(540, 960, 3) BGR in the sensor's orientation; ``marker_cam``: a camera-frame point drawn as a white disc."""
    w, h = cp.SENSOR_SIZE
    if cam.images:
        img = cv2.imdecode(np.frombuffer(cam.images[world_frame], np.uint8), cv2.IMREAD_COLOR)
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR)
    else:
        img = np.full((h, w, 3), 90, np.uint8)
        img[:, : w // 3] = (60, 90, 120)  # asymmetric, so that a wrong rotation shows
    if marker_cam is not None and marker_cam[2] > 0:
        u, v = (K @ (marker_cam / marker_cam[2]))[:2]
        cv2.circle(img, (int(round(u)), int(round(v))), 6, (255, 255, 255), -1)
    return img


def write_images(grasp_dir: Path, seq, fit: GraspFit, *, dropped_frame: int, missing_camera: bool,
                 marker: bool, invalid_cameras: tuple = ()) -> None:
    """Colour PNGs of each camera, stored rotated; the last camera lacks ``dropped_frame``'s PNG; with
    ``missing_camera`` the first camera's folder is not written at all, nor are ``invalid_cameras``' folders."""
    part, cameras = seq.parts[0], seq.cameras
    for c, cam in enumerate(cameras):
        name = cp.CAMERAS[c]
        if (missing_camera and c == 0) or name in invalid_cameras:
            continue
        folder = grasp_dir / cp.IMAGE_DIR / name / "color"
        folder.mkdir(parents=True, exist_ok=True)
        K = sensor_intrinsics(cam)
        W = np.asarray(cam.world_to_cam, np.float64)
        for k, wf in enumerate(fit.frames):
            if k == dropped_frame and c == len(cameras) - 1:
                continue
            centre = None
            if marker:  # the hand's centroid, carried with the object
                P = np.asarray(part.part_to_world[wf], np.float64)
                centre = W[:3, :3] @ (P[:3, :3] @ fit.hand_vertices.mean(0) + P[:3, 3]) + W[:3, 3]
            img = cv2.rotate(sensor_image(cam, int(wf), K, centre), _ROTATE[name])
            cv2.imwrite(str(folder / cp.color_image_name(k)), img)


def write_json(path: Path, value) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(value))

"""Scenes of the synthetic world: grasps solved for contact, smooth trajectories, physics labels.

A grasp is first solved in the hand's own frame (hope_data.synth.grasps): the hold pose's vertices
are computed, and the object is placed, or sized, so that the deepest hand vertex sits exactly
``depth`` inside it (exact analytic SDFs). The object is then put on a table in the world, and the hand's trajectory is a chain of smooth-step key poses relative to the object
(approach, touch or close, hold, release, retreat). Labels follow from the geometry:

- distance_m: exact unsigned distance to every part's mesh (hope_data.geometry.PointMeshDistance)
- contact: distance < contact_threshold_m (the HACO rule)
- pressure_kpa: stiffness x signed penetration depth (soft contact), zero unless in contact.
"""
from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from hope_data import geometry
from hope_data import mesh_rasterizer as raster
from hope_data.errors import HopeError
from hope_data.synth import appearance as rnd
from hope_data.synth import objects as obj
from hope_data.synth.grasps import (PRESS_DIRECTIONS, Grasp, NoGrasp, apply_tf, hold_vertices, inv_tf, pinch_grasp,
                                    press_grasp, tf, unit, wrap_grasp)
from hope_data.synth.hand_rig import hand_rig, rigid_to_mano
from hope_data.synth.scene_cameras import place_cameras, render_frames
from hope_data.synth.sequence import SynthHand, SynthPart, SynthSequence

KINDS = ("box", "sphere", "cylinder", "articulated_box", "pad")
GRASPS = ("fingertip_press", "pinch", "wrap", "palm_press")
PRESS_GRASPS = ("fingertip_press", "palm_press")
GRASPS_FOR_KIND = {
    "box": GRASPS,
    "sphere": GRASPS,
    "cylinder": GRASPS,
    "articulated_box": PRESS_GRASPS,
    "pad": PRESS_GRASPS,
}
# how deep the deepest hand vertex sits inside the object during the hold, drawn per sequence
CONTACT_DEPTH_M = (0.0008, 0.003)
MAX_PENETRATION_M = 0.006  # a retried grasp never pushes any vertex deeper than this
DEFAULT_STIFFNESS_KPA_PER_MM = 8.0


def smootherstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (x * (6.0 * x - 15.0) + 10.0)


def _keyed(tau: np.ndarray, keys: list[tuple[float, np.ndarray]]) -> np.ndarray:
    """Piecewise smootherstep through (time, value) keys: C2, resting at every key."""
    times = np.array([k[0] for k in keys])
    values = np.stack([np.asarray(k[1], dtype=np.float64) for k in keys])
    seg = np.clip(np.searchsorted(times, tau, side="right") - 1, 0, len(keys) - 2)
    span = np.maximum(times[seg + 1] - times[seg], 1e-12)
    w = smootherstep((tau - times[seg]) / span).reshape((-1,) + (1,) * (values.ndim - 1))
    return values[seg] * (1.0 - w) + values[seg + 1] * w


# ------------------------------------------------------------------------------------------------
# scene parts


@dataclass
class _Part:
    name: str
    prim: obj.Primitive
    color: np.ndarray  # (3,) base RGB


# ------------------------------------------------------------------------------------------------
# world placement


def _cube_rotations() -> list[np.ndarray]:
    out = []
    for perm in ([0, 1, 2], [1, 2, 0], [2, 0, 1], [1, 0, 2], [0, 2, 1], [2, 1, 0]):
        for signs in np.array(np.meshgrid([1, -1], [1, -1], [1, -1])).T.reshape(-1, 3):
            R = np.eye(3)[perm] * signs[:, None]
            if np.linalg.det(R) > 0:
                out.append(R)
    return out


def _rest_rotations(kind: str, rng) -> list[np.ndarray]:
    yaw = Rotation.from_rotvec([0, 0, rng.uniform(-np.pi, np.pi)]).as_matrix()
    if kind == "box":
        return [yaw @ R for R in _cube_rotations()]
    if kind == "cylinder":
        bases = [np.eye(3), Rotation.from_rotvec([np.pi, 0, 0]).as_matrix()]
        lying = Rotation.from_rotvec([np.pi / 2, 0, 0]).as_matrix()
        spins = [Rotation.from_rotvec([0, 0, a]).as_matrix() for a in np.linspace(0, 2 * np.pi, 12, endpoint=False)]
        return [yaw @ B for B in bases] + [yaw @ lying @ S for S in spins]
    if kind == "articulated_box":
        return [yaw @ Rotation.from_rotvec([np.pi / 2, 0, 0]).as_matrix()]  # canonical y (lid up) -> world z
    if kind == "pad":
        return [Rotation.from_rotvec([0, 0, rng.uniform(-0.25, 0.25)]).as_matrix()]
    # sphere: any orientation; sample a few
    return [Rotation.from_rotvec(rng.normal(0, 1.5, 3)).as_matrix() for _ in range(24)]


def _choose_rest(kind, rng, R_hand_body, u) -> np.ndarray:
    """Object rest rotation (body->world) so the hand comes from above or the side, not from the table."""
    cands = _rest_rotations(kind, rng)
    scores = np.array([-(R @ R_hand_body.T @ u)[2] for R in cands])  # world z of the object -> hand direction
    good = np.flatnonzero(scores > 0.5)
    return cands[int(rng.choice(good))] if good.size else cands[int(np.argmax(scores))]


# ------------------------------------------------------------------------------------------------
# trajectories


@dataclass
class _Timing:
    touch: float
    hold: float
    release: float
    leave: float


def _timing(rng) -> _Timing:
    touch = rng.uniform(0.25, 0.32)
    hold = touch + rng.uniform(0.08, 0.12)
    release = rng.uniform(0.66, 0.72)
    return _Timing(touch, hold, release, release + rng.uniform(0.08, 0.12))


def _hand_trajectory(rig, betas, grasp: Grasp, tau, timing: _Timing, rng, body_to_world):
    """Per-frame MANO parameters of a hand following ``grasp`` on a body moving as body_to_world (F, 4, 4)."""
    tm = timing
    u = grasp.u
    far = rng.uniform(0.09, 0.15)
    pre = rng.uniform(0.015, 0.025) if not grasp.close_mode else 0.003
    lat0, lat1 = (unit(np.cross(u, rng.normal(size=3))) * rng.uniform(0.02, 0.06) for _ in range(2))
    wob0, wob1 = rng.normal(0, 0.2, 3), rng.normal(0, 0.2, 3)
    back = _keyed(tau, [(0, far), (tm.touch, pre), (tm.hold, 0.0), (tm.release, 0.0), (tm.leave, pre), (1, far)])
    # sideways drift and wrist wobble settle while the hand is still a few cm away, and resume only once it is
    settle, resume = 0.6 * tm.touch, tm.leave + 0.4 * (1.0 - tm.leave)
    lateral = _keyed(tau, [(0, lat0), (settle, 0 * lat0), (resume, 0 * lat0), (1, lat1)])
    wobble = _keyed(tau, [(0, wob0), (settle, 0 * wob0), (resume, 0 * wob0), (1, wob1)])
    if grasp.press:  # press a little deeper or lighter during the hold
        x = np.clip((tau - tm.hold) / (tm.release - tm.hold), 0, 1)
        extra = rng.uniform(-0.5, 1.0) * min(grasp.depth, max(0.0, MAX_PENETRATION_M - 0.0005 - grasp.depth))
        back = back - extra * np.sin(np.pi * x) ** 2
    # pre-shaped at first touch, the grasp's own shape exactly while it holds
    curls = _keyed(tau, [(0, grasp.open_curls), (tm.touch, grasp.pre_curls), (tm.hold, grasp.curls),
                         (tm.release, grasp.curls), (tm.leave, grasp.pre_curls), (1, grasp.open_curls)])
    hand_pose = rig.pose_from_curls(curls, grasp.spread)

    pivot = hold_vertices(rig, betas, grasp.curls, grasp.spread)[0][rig.palm_region].mean(axis=0)
    offsets = np.zeros((len(tau), 4, 4))
    for i in range(len(tau)):
        Rw = Rotation.from_rotvec(wobble[i]).as_matrix()
        offsets[i] = tf(Rw, pivot - Rw @ pivot - back[i] * u + lateral[i])
    G = body_to_world @ inv_tf(grasp.T_hand_body)[None] @ offsets  # hand frame -> world, per frame
    go, transl = rigid_to_mano(G[:, :3, :3], G[:, :3, 3], rig.root_joint(betas))
    return go, hand_pose, transl


# ------------------------------------------------------------------------------------------------
# labels


def physics_labels(verts, parts_world, contact_threshold_m=0.01, stiffness_kpa_per_mm=DEFAULT_STIFFNESS_KPA_PER_MM):
    """Labels of hand vertices (F, V, 3) against parts [(Primitive, part_to_world (F, 4, 4))]:
    (distance_m (F, V) float32, signed_m (F, V), contact (F, V) bool, pressure_kpa (F, V) float32).

    pressure = stiffness [kPa/mm] x penetration depth [mm] (the exact analytic SDF), a linear soft
    contact; the assert states the paper's prior, which the trajectories guarantee.
    """
    n_frames, n_verts = verts.shape[:2]
    dist = np.full((n_frames, n_verts), np.inf)
    signed = np.full((n_frames, n_verts), np.inf)
    band = contact_threshold_m + 0.005
    for prim, part_to_world in parts_world:
        local = apply_tf(inv_tf(part_to_world), verts).reshape(-1, 3)  # in the part frame
        sdf = prim.sdf(local)
        # exact mesh distance where contact is decided; beyond the band the analytic distance,
        # which differs from the mesh's by at most its tessellation sagitta (0 for boxes, < 0.1 mm)
        d = np.abs(sdf)
        near = np.flatnonzero(d < band)
        if near.size:
            d[near] = geometry.PointMeshDistance(prim.vertices, prim.faces).query(local[near])[0]
        dist = np.minimum(dist, d.reshape(n_frames, n_verts))
        signed = np.minimum(signed, sdf.reshape(n_frames, n_verts))
    contact = dist < contact_threshold_m
    pressure = (stiffness_kpa_per_mm * 1000.0 * np.maximum(-signed, 0.0)).astype(np.float32)
    # the paper's prior by construction: grasps keep every vertex far shallower than the contact band
    assert not np.any((pressure > 0) & ~contact), "pressure outside contact: penetration exceeds the contact band"
    return dist.astype(np.float32), signed, contact, pressure


def pad_pressure_image(verts, faces, pressure_kpa, pad_to_world, blur_sigma_sensels: float = 0.6) -> np.ndarray:
    """(105, 185) kPa on the sensel grid: the loaded skin rasterised orthographically onto the pad.

    Element [r, c] is the pressure at pad coordinate (x = c, y = r) * pitch, so bilinear sampling at
    a vertex's projection gives back (a blurred) vertex pressure, and the total force integrates
    pressure over the contact area. Only faces with load are drawn; the lowest surface wins.
    """
    img = np.zeros(obj.PAD_ROWS * obj.PAD_COLS, np.float32)
    loaded = (pressure_kpa[faces] > 0).any(axis=1)
    if loaded.any():
        local = apply_tf(inv_tf(pad_to_world), verts)
        xy = local[:, :2] / obj.PAD_PITCH_M
        pix, face, l1, l2 = raster.rasterize(xy, -local[:, 2], faces, obj.PAD_COLS, obj.PAD_ROWS, keep=loaded)
        img[pix] = raster.interpolate(pressure_kpa[:, None].astype(np.float64), faces, face, l1, l2)[:, 0]
    img = img.reshape(obj.PAD_ROWS, obj.PAD_COLS)
    if blur_sigma_sensels > 0 and loaded.any():
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma_sensels, borderType=cv2.BORDER_CONSTANT)
    return np.maximum(img, 0.0)


# ------------------------------------------------------------------------------------------------
# public API


def standin_dir() -> Path:
    """A cached stand-in MANO directory (written once per machine) for when no --mano-dir is given."""
    from hope_data.standin import write_standin_mano

    root = Path(tempfile.gettempdir()) / f"hope-standin-mano-{os.getuid() if hasattr(os, 'getuid') else 0}"
    if not (root / "MANO_RIGHT.pkl").exists() or not (root / "MANO_LEFT.pkl").exists():
        tmp = Path(tempfile.mkdtemp(prefix=".standin-", dir=root.parent))
        write_standin_mano(tmp)
        root.mkdir(exist_ok=True)
        for name in ("MANO_RIGHT.pkl", "MANO_LEFT.pkl"):
            os.replace(tmp / name, root / name)
        for rest in tmp.iterdir():
            rest.unlink()
        tmp.rmdir()
    return root


def _object_parts(kind, rng, grasp_name, shape_rng=None) -> tuple[list[_Part], dict]:
    """Parts (in their own frames) and the contact face for press grasps. ``shape_rng`` (else rng)
    draws the object's size and colours; where it is pressed is always the sequence's own draw."""
    srng = rng if shape_rng is None else shape_rng
    color = lambda: srng.uniform(0.15, 0.9, 3)  # noqa: E731
    if kind == "pad":
        pad = obj.make_pad()
        sx, sy = obj.PAD_COLS * obj.PAD_PITCH_M, obj.PAD_ROWS * obj.PAD_PITCH_M
        q = np.array([rng.uniform(0.06, sx - 0.06), rng.uniform(0.05, sy - 0.05), 0.0])
        return [_Part("pad", pad, np.array([0.12, 0.12, 0.14]))], {"q": q, "m": np.array([0, 0, 1.0]), "body": 0}
    if kind == "articulated_box":
        L, W, H, lt = srng.uniform(0.12, 0.18), srng.uniform(0.1, 0.16), srng.uniform(0.05, 0.09), srng.uniform(0.008, 0.015)
        bottom, top = obj.make_articulated_box(L, W, H, lt)
        q = np.array([-L + rng.uniform(0.2, 0.35) * L, lt, rng.uniform(-W / 4, W / 4)])
        dims = {"length": L, "width": W, "height": H, "lid_thickness": lt}
        return [_Part("bottom", bottom, color()), _Part("top", top, color())], {"q": q, "m": np.array([0, 1.0, 0]), "body": 1, "dims": dims}
    if grasp_name not in PRESS_GRASPS:
        return [], {}
    if kind == "box":
        h = np.array([srng.uniform(0.03, 0.07), srng.uniform(0.03, 0.07), srng.uniform(0.02, 0.05)])
        q = np.array([rng.uniform(-0.3, 0.3) * h[0], rng.uniform(-0.3, 0.3) * h[1], h[2]])
        return [_Part("body", obj.make_box(h), color())], {"q": q, "m": np.array([0, 0, 1.0]), "body": 0}
    if kind == "cylinder":
        r, hh = srng.uniform(0.025, 0.05), srng.uniform(0.05, 0.1)
        q = np.array([r, 0.0, rng.uniform(-0.4, 0.4) * hh])
        return [_Part("body", obj.make_cylinder(r, hh), color())], {"q": q, "m": np.array([1.0, 0, 0]), "body": 0}
    r = srng.uniform(0.04, 0.08)
    m = unit(rng.normal(size=3))
    return [_Part("body", obj.make_sphere(r), color())], {"q": r * m, "m": m, "body": 0}


def make_sequence(kind: str, grasp: str, frames: int, seed: int, mano_dir=None, side: str = "right",
                  num_cameras: int = 1, width: int = 640, height: int = 480, fps: float = 30,
                  contact_threshold_m: float = 0.01, stiffness_kpa_per_mm: float = DEFAULT_STIFFNESS_KPA_PER_MM,
                  render: bool = True, two_hands: bool = False, camera_style: str = "orbit",
                  sequence_id: str | None = None, fingers: tuple[int, ...] | None = None,
                  depth_m: tuple[float, float] = CONTACT_DEPTH_M, press_direction: str = "drawn",
                  rig_seed: int | None = None, camera_fovs: tuple[float, ...] | None = None,
                  object_seed: int | None = None, camera_K: np.ndarray | None = None,
                  left_model: str = "fixed") -> SynthSequence:
    """One hand-object sequence: the hand approaches, touches or grasps, holds and releases.

    Deterministic for (arguments, seed). ``fingers`` (fingertip press only; 0 thumb .. 4 little)
    fixes the pressing fingers, as a scripted action does; None draws them. ``depth_m`` is the
    range of the hold's deepest penetration. ``press_direction`` (presses) "drawn" or "scripted":
    see grasps.press_grasp. ``rig_seed``: the orbit cameras are a fixed rig drawn from this seed alone
    and aimed at the table's centre, so sequences with one rig_seed share them (ARCTIC's allocentric
    cameras are per subject); None draws them per sequence around the scene. ``camera_fovs``: each
    camera's horizontal field of view in degrees, fixed (DexYCB's intrinsics are per camera serial);
    None draws them. ``object_seed`` (presses): the object's size and colours are drawn from this
    seed alone, so sequences with one object_seed press the same object (ARCTIC has 11 objects and
    one template each). ``camera_K``: every camera renders with these intrinsics (3x3, pixels; MOW's
    renderer has one fixed rule); None: a centred principal point. ``two_hands`` (articulated box
    only) adds the other hand pressing the box body, stored in ``other_hands`` with its own labels. ``left_model``
    (mano.LEFT_MODELS) poses left hands with the model the source's fits use. ``camera_style`` is
    "orbit" (look-at cameras around the scene), "ego" (a head-mounted view) or "ego+orbit".
    """
    if kind not in KINDS:
        raise HopeError(f"make_sequence: field 'kind' is {kind!r}, expected one of {', '.join(KINDS)}")
    if grasp not in GRASPS_FOR_KIND[kind]:
        raise HopeError(f"make_sequence: field 'grasp' is {grasp!r}, expected one of {', '.join(GRASPS_FOR_KIND[kind])} for {kind}")
    if side not in ("right", "left"):
        raise HopeError(f"make_sequence: field 'side' is {side!r}, expected 'right' or 'left'")
    if frames < 1:
        raise HopeError(f"make_sequence: field 'frames' is {frames}, expected >= 1")
    if fingers is not None and (grasp != "fingertip_press" or not fingers or not set(fingers) <= set(range(5))):
        raise HopeError(f"make_sequence: field 'fingers' is {fingers!r}, expected finger indices 0-4 of a fingertip_press")
    if not 0 < depth_m[0] <= depth_m[1] <= MAX_PENETRATION_M:
        raise HopeError(f"make_sequence: field 'depth_m' is {depth_m!r}, expected 0 < low <= high <= {MAX_PENETRATION_M}")
    if camera_fovs is not None and (len(camera_fovs) < num_cameras or not all(0 < f < 180 for f in camera_fovs)):
        raise HopeError(f"make_sequence: field 'camera_fovs' is {camera_fovs!r}, "
                        f"expected {num_cameras} angles in (0, 180) degrees")
    if camera_K is not None and (np.shape(camera_K) != (3, 3) or not np.all(np.isfinite(camera_K))
                                 or not np.asarray(camera_K)[0, 0] > 0 or not np.asarray(camera_K)[1, 1] > 0):
        raise HopeError(f"make_sequence: field 'camera_K' is {np.asarray(camera_K).tolist()!r}, "
                        "expected a finite 3x3 intrinsics matrix with positive focal lengths")
    if press_direction not in PRESS_DIRECTIONS:
        raise HopeError(f"make_sequence: field 'press_direction' is {press_direction!r}, "
                        f"expected one of {', '.join(PRESS_DIRECTIONS)}")
    mano_dir = str(Path(mano_dir) if mano_dir is not None else standin_dir())
    last_error = None
    for attempt in range(8):  # a grasp that pushes too deep anywhere along the trajectory is redrawn
        rng = np.random.default_rng([seed, attempt])
        try:
            return _build(kind, grasp, frames, rng, mano_dir, side, num_cameras, width, height, fps,
                          contact_threshold_m, stiffness_kpa_per_mm, render, two_hands, camera_style,
                          sequence_id or f"{kind}_{grasp}_{seed}", fingers, depth_m, press_direction, rig_seed,
                          camera_fovs, object_seed, camera_K, left_model)
        except (_TooDeep, NoGrasp) as exc:
            last_error = exc
    raise RuntimeError(f"could not build a {kind}/{grasp} sequence for seed {seed}: {last_error}")


class _TooDeep(Exception):
    pass


def _build(kind, grasp_name, frames, rng, mano_dir, side, num_cameras, width, height, fps,
           contact_threshold_m, stiffness, render, two_hands, camera_style, sequence_id, fingers=None,
           depth_m=CONTACT_DEPTH_M, press_direction="drawn", rig_seed=None, camera_fovs=None,
           object_seed=None, camera_K=None, left_model="fixed") -> SynthSequence:
    # every helper draws from rng in the order of the steps below: the sequence is fixed by the seed
    rig = hand_rig(mano_dir, side, left_model)
    betas = rng.normal(0.0, 0.5, 10)
    depth = rng.uniform(*depth_m)
    parts, contact_face, grasp, body, angle0 = _solve_grasp(kind, grasp_name, rig, betas, depth, rng, object_seed,
                                                            fingers, press_direction)
    timing, tau, articulation, part_poses = _object_motion(kind, grasp_name, grasp, parts, angle0, frames, rng)
    n_frames = frames

    go, hand_pose, transl = _hand_trajectory(rig, betas, grasp, tau, timing, rng, part_poses[body])
    verts, joints = rig.forward(go, hand_pose, np.broadcast_to(betas, (n_frames, 10)), transl)
    parts_world = [(p.prim, pose) for p, pose in zip(parts, part_poses)]
    dist, signed, contact, pressure = _label_checked(verts, parts_world, contact_threshold_m, stiffness)
    hand = SynthHand(side, betas.astype(np.float64), go, hand_pose, transl, verts, joints, np.ones(n_frames, bool))
    hand.contact, hand.pressure_kpa, hand.distance_m = contact, pressure, dist

    other_hands = []
    if two_hands and kind == "articulated_box":
        other_hands.append(_second_hand(mano_dir, side, left_model, contact_face, parts, part_poses, parts_world, tau,
                                        rng, contact_threshold_m, stiffness, press_direction))

    pad_pressure = pad_to_world = None
    if kind == "pad":
        pad_to_world = part_poses[0][0]
        pad_pressure = np.stack([pad_pressure_image(verts[t], rig.faces, pressure[t], pad_to_world)
                                 for t in range(n_frames)])

    cameras = _scene_cameras(rng, parts, part_poses, verts, tau, timing, num_cameras, camera_style, width, height,
                             rig_seed, camera_fovs, camera_K)
    if render:
        _render_scene(rng, [(hand, rig)] + other_hands, parts, part_poses, cameras)

    synth_parts = [SynthPart(p.name, p.prim.vertices, p.prim.faces, pose) for p, pose in zip(parts, part_poses)]
    extra = {
        "primitives": [{"name": p.name, "kind": p.prim.kind, **p.prim.params} for p in parts],
        "mano_dir": mano_dir,
        "contact_threshold_m": contact_threshold_m,
        "stiffness_kpa_per_mm": stiffness,
        "target_depth_m": grasp.depth,
        "press_direction": press_direction,
        "phases": {"touch": timing.touch, "hold": timing.hold, "release": timing.release, "leave": timing.leave},
        "tau": tau,
        "signed_distance_m": signed.astype(np.float32),
    }
    if kind == "articulated_box":
        extra["articulation_axis"] = "angle * (0, 0, -1) about the canonical origin, applied to part 'top'"
        extra["articulated_dims"] = contact_face["dims"]
    return SynthSequence(sequence_id, kind, grasp_name, float(fps), hand, synth_parts, cameras,
                         contact, pressure, dist, articulation=articulation, pad_pressure_kpa=pad_pressure,
                         pad_to_world=pad_to_world, extra=extra, other_hands=[h for h, _ in other_hands])


def _solve_grasp(kind, grasp_name, rig, betas, depth, rng, object_seed, fingers, press_direction):
    """(parts, contact_face, grasp, index of the contacted part, hold-start articulation angle): the object and
    the grasp solved in the hand's frame."""
    shape_rng = None if object_seed is None else np.random.default_rng([int(object_seed), 5151])
    parts, contact_face = _object_parts(kind, rng, grasp_name, shape_rng)
    if grasp_name in PRESS_GRASPS:
        body = contact_face["body"]
        angle0 = rng.uniform(0.3, 0.8) if kind == "articulated_box" else 0.0
        # the other parts as seen from the contacted body's frame at the hold-start articulation
        rel = [np.eye(4)] * len(parts)
        if kind == "articulated_box":
            rel = [tf(obj.rotation_z(angle0)), np.eye(4)]  # bottom in the lid's frame; the lid itself
        grasp = press_grasp(rig, betas, rng, grasp_name, [(p.prim, T) for p, T in zip(parts, rel)],
                             contact_face["q"], contact_face["m"], depth, fingers=fingers, direction=press_direction)
    else:
        body, angle0 = 0, 0.0
        fn = pinch_grasp if grasp_name == "pinch" else wrap_grasp
        grasp, prim = fn(rig, betas, rng, kind, depth)
        parts = [_Part("body", prim, rng.uniform(0.15, 0.9, 3))]
    return parts, contact_face, grasp, body, angle0


def _object_motion(kind, grasp_name, grasp, parts, angle0, frames, rng):
    """(timing, tau, articulation or None, per-part poses (F, 4, 4)): the object at rest on the table, carried
    during a wrap or pinch, and its lid's articulation."""
    # world: the object rests on the table (z = 0), the hand comes from above or the side
    R_rest_obj = _choose_rest(kind, rng, grasp.T_hand_body[:3, :3], grasp.u)  # body (or canonical) -> world
    n_frames = frames
    timing = _timing(rng)
    # normalised time per frame; a single frame (MOW) is a snapshot in the middle of the hold
    tau = np.linspace(0.0, 1.0, n_frames) if n_frames > 1 else np.array([0.5 * (timing.hold + timing.release)])

    # articulation and carry
    articulation = None
    obj_to_world0 = tf(R_rest_obj)
    if kind == "articulated_box":
        angle1 = rng.uniform(0.0, 0.1)
        articulation = _keyed(tau, [(0, angle0), (timing.hold, angle0), (timing.release, angle1), (1, angle1)])
    lift = np.zeros(n_frames)
    if grasp_name in ("wrap", "pinch"):
        x = np.clip((tau - timing.hold) / (timing.release - timing.hold), 0, 1)
        lift = rng.uniform(0.03, 0.1) * np.sin(np.pi * x) ** 2
    # resting height: lowest object vertex on the table
    if kind == "pad":
        sx, sy = obj.PAD_COLS * obj.PAD_PITCH_M, obj.PAD_ROWS * obj.PAD_PITCH_M
        obj_to_world0[:3, 3] = -R_rest_obj @ np.array([sx / 2, sy / 2, 0.0])
    else:
        lowest = min((apply_tf(obj_to_world0, p.prim.vertices)[:, 2].min() for p in parts))
        obj_to_world0[:3, 3] = [rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), -lowest]
    carry = np.tile(np.eye(4), (n_frames, 1, 1))
    carry[:, 2, 3] = lift
    obj_to_world = carry @ obj_to_world0[None]
    part_poses = [obj_to_world.copy() for _ in parts]
    if kind == "articulated_box":
        lid = np.stack([tf(obj.rotation_z(-a)) for a in articulation])
        part_poses[1] = obj_to_world @ lid
    return timing, tau, articulation, part_poses


def _second_hand(mano_dir, side, left_model, contact_face, parts, part_poses, parts_world, tau, rng,
                 contact_threshold_m, stiffness, press_direction):
    """(hand, rig) of the other hand pressing the articulated box's body, with its own labels."""
    n_frames = len(tau)
    other_side = "left" if side == "right" else "right"
    rig2 = hand_rig(mano_dir, other_side, left_model)
    betas2 = rng.normal(0.0, 0.5, 10)
    dims = contact_face["dims"]
    q2 = np.array([-dims["length"] * rng.uniform(0.35, 0.65), -dims["height"] * rng.uniform(0.4, 0.6),
                   dims["width"] / 2])
    g2 = press_grasp(rig2, betas2, rng, "palm_press", [(parts[0].prim, np.eye(4))], q2, np.array([0, 0, 1.0]),
                      rng.uniform(0.0008, 0.003), direction=press_direction)
    t2 = _timing(rng)
    go2, hp2, tr2 = _hand_trajectory(rig2, betas2, g2, tau, t2, rng, part_poses[0])
    v2, j2 = rig2.forward(go2, hp2, np.broadcast_to(betas2, (n_frames, 10)), tr2)
    d2, _, c2, p2 = _label_checked(v2, parts_world, contact_threshold_m, stiffness)
    h2 = SynthHand(other_side, betas2, go2, hp2, tr2, v2, j2, np.ones(n_frames, bool))
    h2.contact, h2.pressure_kpa, h2.distance_m = c2, p2, d2
    return h2, rig2


def _scene_cameras(rng, parts, part_poses, verts, tau, timing, num_cameras, camera_style, width, height, rig_seed,
                   camera_fovs, camera_K):
    """The cameras, aimed between the object and the hand at the middle of the hold."""
    hold_frame = int(np.argmin(np.abs(tau - 0.5 * (timing.hold + timing.release))))
    obj_centre = np.mean([apply_tf(pose[hold_frame], p.prim.vertices).mean(0) for p, pose in zip(parts, part_poses)],
                         axis=0)
    hand_centre = verts[hold_frame].mean(axis=0)
    target = 0.6 * obj_centre + 0.4 * hand_centre
    rig_rng = None if rig_seed is None else np.random.default_rng([int(rig_seed), 4242])
    return place_cameras(rng, num_cameras, camera_style, target, hand_centre - obj_centre, width, height, rig_rng,
                    camera_fovs, camera_K)


def _render_scene(rng, all_hands, parts, part_poses, cameras) -> None:
    """Every camera's frames of the scene: one light and one skin tone drawn per sequence."""
    light = unit(np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0.8, 2.0)]))
    skin = rnd.SKIN_TONES_RGB[rng.integers(0, len(rnd.SKIN_TONES_RGB))] * rng.uniform(0.92, 1.05)
    skins = [np.clip(skin[None] * rng.uniform(0.97, 1.03, (778, 1)), 0, 1) for _ in all_hands]
    render_frames(rng, [r for _, r in all_hands], [(h, h.pressure_kpa) for h, _ in all_hands],
                   parts, part_poses, cameras, light, skins)


def _label_checked(verts, parts_world, threshold, stiffness):
    local_min = np.min([prim.sdf(apply_tf(inv_tf(pose), verts).reshape(-1, 3)).min() for prim, pose in parts_world])
    if -local_min > min(MAX_PENETRATION_M, 0.8 * threshold):
        raise _TooDeep(f"a vertex goes {-local_min * 1000:.1f} mm deep")
    return physics_labels(verts, parts_world, threshold, stiffness)


def make_sequences(plan: dict, n: int, frames: int, seed: int, mano_dir=None, *, constraints=None,
                   width: int = 640, height: int = 480, num_cameras: int | None = None, render: bool = True,
                   fps: float = 30, progress=None, **kwargs) -> list[SynthSequence]:
    """``n`` sequences that follow a source's ``plan`` (its synth module's PLAN: name, kinds, grasps, cameras,
    style, share of left hands, optional frames and two_hands), deterministic for the seed.
    ``constraints(index, width, height)`` gives the make_sequence options its release keeps fixed."""
    source = plan["name"]
    frames = plan.get("frames", frames)
    mano_dir = Path(mano_dir) if mano_dir is not None else standin_dir()
    out = []
    for i in range(n):
        if constraints is not None:
            kwargs.update(constraints(i, width, height))
        rng = np.random.default_rng([seed, 7919, i])
        kind = plan["kinds"][i % len(plan["kinds"])]
        grasp = plan["grasps"][(i // len(plan["kinds"]) + i % len(plan["kinds"])) % len(plan["grasps"])]
        side = "left" if rng.uniform() < plan["left"] else "right"
        out.append(make_sequence(
            kind, grasp, frames, int(rng.integers(2**31)), mano_dir, side=side,
            num_cameras=num_cameras or plan["cameras"], width=width, height=height, fps=fps, render=render,
            two_hands=(plan.get("two_hands") == "odd" and i % 2 == 1), camera_style=plan["style"],
            sequence_id=f"{source}_{i:03d}_{kind}_{grasp}", **kwargs))
        if progress is not None:
            progress(1)
    return out

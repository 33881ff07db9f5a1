"""Write hand-reconstructor outputs for synthetic videos: ground truth plus configurable noise.

One video = one camera of one sequence. Formats (../shared/formats/estimators_and_backbone.md):
- `hope`: the plain npz of hope_data/hand_estimates/hope_npz.py, in the video's own camera.
- `hamer` / `wilor`: the stacked output-dictionary npz of hope_data/hand_estimates/hamer.py: rotation
  matrices, `pred_cam` of a crop around the projected hand, left hands as the network sees them
  (mirrored crop: right-hand convention, tx negated), full-image `cam_t` for focal 5000/256*max(W,H).
- `hawor`: a HaWoR video folder: `world_space_res.pth` (joblib of torch tensors + numpy valid) in
  a SLAM world frame, `SLAM/hawor_slam_w_scale_0_<N-1>.npz` (traj with x,y,z,w quaternions, scale),
  `est_focal.txt`, and `cam_space/<0|1>/<a>_<b>.json` chunks.
Awkward cases: `missing_frames` (no estimate), `nan_frames` (NaN parameters), `extra_frames`
(an estimates file for a longer video).

Noise (`NOISE_LEVELS`, `add_noise`): a tracker's errors, not white noise. Translation, global
orientation and each of the 15 joint rotations get an error that drifts slowly over frames (a
stationary AR(1) process per component with a correlation time of a few frames), scaled so that
its root-mean-square magnitude over frames is the level's value; the shape gets one Gaussian error
per video (std per beta), as an estimator that settles on a wrong shape. The magnitudes follow the
robustness levels of the HOPE paper's Table 5a (hope_model.evaluate.ROBUSTNESS_LEVELS).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

CROP_FOCAL, CROP_SIZE = 5000.0, 256.0


@dataclass
class CameraHand:
    """One hand in one camera's frame, per frame: what a perfect estimator would return."""

    side: str
    global_orient: np.ndarray  # (N, 3)
    hand_pose: np.ndarray  # (N, 45)
    betas: np.ndarray  # (N, 10)
    transl: np.ndarray  # (N, 3)
    present: np.ndarray  # (N,) bool
    vertices: np.ndarray | None = None  # (N, 778, 3) camera frame, for crop boxes


def _rest_wrist(mano_dir, side: str, betas: np.ndarray) -> np.ndarray:
    from hope_data.mano import load_mano_arrays, rest_wrist_joint

    return rest_wrist_joint(load_mano_arrays(mano_dir, side), betas)


def hand_in_camera(hand, world_to_cam: np.ndarray, mano_dir) -> CameraHand:
    """SynthHand (world frame) -> camera frame (hope_data.mano.transform_mano_to_frame)."""
    from hope_data.mano import transform_mano_to_frame

    j0 = _rest_wrist(mano_dir, hand.side, np.asarray(hand.betas, np.float64)[None].repeat(len(hand.transl), 0))
    go, transl = transform_mano_to_frame(hand.global_orient, hand.transl, world_to_cam[:3, :3], world_to_cam[:3, 3], j0)
    verts = None if hand.vertices is None else hand.vertices @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    return CameraHand(hand.side, go, np.asarray(hand.hand_pose, np.float64), np.repeat(np.asarray(hand.betas)[None],
                      len(go), 0).astype(np.float64), transl, np.asarray(hand.present, bool).copy(), verts)


@dataclass(frozen=True)
class EstimateNoise:
    """Root-mean-square error magnitudes of a simulated hand tracker."""

    translation_mm: float = 0.0  # RMS length of the translation error
    orientation_deg: float = 0.0  # RMS angle of the global-orientation error
    joint_pose_deg: float = 0.0  # RMS angle of each joint's rotation error
    shape_std: float = 0.0  # std of each beta's error, one draw per video
    correlation_frames: float = 5.0  # AR(1) correlation time: lag-1 correlation exp(-1 / this)

    @property
    def is_zero(self) -> bool:
        return not (self.translation_mm or self.orientation_deg or self.joint_pose_deg or self.shape_std)


# Table 5a's first three levels; its fourth (100 mm, 40 deg, 20 deg) is left to hope-eval's sweep.
NOISE_LEVELS = {
    "none": EstimateNoise(),
    "low": EstimateNoise(10.0, 5.0, 2.0, 0.5),
    "medium": EstimateNoise(20.0, 10.0, 5.0, 1.0),
    "high": EstimateNoise(50.0, 20.0, 10.0, 2.0),
}


def noise_level(name_or_noise) -> EstimateNoise:
    if isinstance(name_or_noise, EstimateNoise):
        return name_or_noise
    if name_or_noise not in NOISE_LEVELS:
        from hope_data.errors import HopeError

        raise HopeError(f"--estimate-noise: expected one of {', '.join(NOISE_LEVELS)}, got {name_or_noise!r}")
    return NOISE_LEVELS[name_or_noise]


def correlated_noise(rng: np.random.Generator, frames: int, width: int, correlation_frames: float) -> np.ndarray:
    """(frames, width) unit-variance AR(1) noise: x_t = r x_(t-1) + sqrt(1 - r^2) e_t, stationary from t = 0."""
    r = float(np.exp(-1.0 / correlation_frames)) if correlation_frames > 0 else 0.0
    e = rng.standard_normal((frames, width))
    out = np.empty_like(e)
    out[0] = e[0]
    s = np.sqrt(1.0 - r * r)
    for t in range(1, frames):
        out[t] = r * out[t - 1] + s * e[t]
    return out


def _rotation_error(rotvecs: np.ndarray, degrees: float, rng, tau: float) -> np.ndarray:
    """Compose (F, k, 3) axis-angles with drifting error rotations of RMS angle ``degrees`` (left-multiplied:
    in the camera frame for the global orientation, in each parent's frame for the joints)."""
    f, k = rotvecs.shape[:2]
    err = correlated_noise(rng, f, 3 * k, tau).reshape(f, k, 3) * np.deg2rad(degrees) / np.sqrt(3.0)
    out = Rotation.from_rotvec(err.reshape(-1, 3)) * Rotation.from_rotvec(rotvecs.reshape(-1, 3))
    return out.as_rotvec().reshape(rotvecs.shape)


def add_noise(h: CameraHand, noise, seed: int) -> CameraHand:
    """The hand as a tracker with ``noise`` (an EstimateNoise or a NOISE_LEVELS name) would see it; same seed, same errors."""
    noise = noise_level(noise)
    if noise.is_zero:
        return h
    rng = np.random.default_rng([seed, 5701])
    n, tau = len(h.transl), noise.correlation_frames
    go = _rotation_error(np.asarray(h.global_orient, np.float64)[:, None], noise.orientation_deg, rng, tau)[:, 0]
    pose = _rotation_error(np.asarray(h.hand_pose, np.float64).reshape(n, 15, 3), noise.joint_pose_deg, rng, tau)
    transl = h.transl + correlated_noise(rng, n, 3, tau) * noise.translation_mm / 1000.0 / np.sqrt(3.0)
    betas = h.betas + rng.normal(0.0, noise.shape_std, (1, h.betas.shape[1]))
    return CameraHand(h.side, go, pose.reshape(n, 45), betas, transl, h.present, h.vertices)


def _mirror_axis_angle(a: np.ndarray) -> np.ndarray:
    """Left-MANO <-> mirrored-right: M R M with M = diag(-1, 1, 1), done on matrices."""
    M = np.diag([-1.0, 1.0, 1.0])
    flat = a.reshape(-1, 3)
    mats = M @ Rotation.from_rotvec(flat).as_matrix() @ M
    return Rotation.from_matrix(mats).as_rotvec().reshape(a.shape)


def _move_to_camera(transl, anchor, K_from, K_to):
    """Same image position of the anchor, depth scaled by the focal ratio (an estimator's own camera)."""
    p = transl + anchor
    uv = p @ K_from.T
    uv = uv[:, :2] / uv[:, 2:]
    z = p[:, 2] * (K_to[0, 0] + K_to[1, 1]) / (K_from[0, 0] + K_from[1, 1])
    ray = np.c_[uv, np.ones(len(uv))] @ np.linalg.inv(K_to).T
    return ray * z[:, None] - anchor


def _frames(h: CameraHand, missing, nan_frames, extra_frames):
    n = len(h.present) + extra_frames
    valid = np.zeros(n, bool)
    valid[:len(h.present)] = h.present
    valid[list(missing)] = False
    pad = lambda a: np.concatenate([a, np.repeat(a[-1:], extra_frames, 0)]) if extra_frames else a.copy()
    arrays = {k: pad(getattr(h, k)) for k in ("global_orient", "hand_pose", "betas", "transl")}
    if extra_frames:
        valid[len(h.present):] = True
    for k in arrays:
        arrays[k][list(nan_frames)] = np.nan
    return n, valid, arrays


def write_hope(path: Path, h: CameraHand, *, missing=(), nan_frames=(), extra_frames=0) -> Path:
    n, valid, a = _frames(h, missing, nan_frames, extra_frames)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, global_orient=a["global_orient"].astype(np.float32), hand_pose=a["hand_pose"].astype(np.float32),
             betas=a["betas"].astype(np.float32), transl=a["transl"].astype(np.float32), valid=valid,
             side=np.array(h.side), frame=np.arange(n, dtype=np.int64))
    return path


def write_hamer(path: Path, h: CameraHand, K: np.ndarray, image_size=(1920, 1080), mano_dir=None, *, missing=(),
                nan_frames=(), extra_frames=0, other_hand: bool = False, presaved_flip: bool = False) -> Path:
    n, valid, a = _frames(h, missing, nan_frames, extra_frames)
    W, H = image_size
    f = CROP_FOCAL / CROP_SIZE * max(W, H)
    K_full = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    rows = np.flatnonzero(valid)
    betas = a["betas"][rows]
    j0 = _rest_wrist(mano_dir, h.side, np.nan_to_num(betas))
    cam_t = _move_to_camera(a["transl"][rows], j0, np.asarray(K, np.float64), K_full)
    # Crop box: around the projected hand when vertices are known, else around the wrist.
    if h.vertices is not None:
        v = h.vertices[np.minimum(rows, len(h.present) - 1)]
        uv = v @ np.asarray(K, np.float64).T
        uv = uv[..., :2] / uv[..., 2:]
        lo, hi = uv.min(1), uv.max(1)
        centre, size = (lo + hi) / 2, np.maximum((hi - lo).max(1) * 1.2, 32.0)
    else:
        p = (cam_t + j0) @ K_full.T
        centre, size = p[:, :2] / p[:, 2:], np.full(len(rows), 200.0)
    s = 2 * f / (size * cam_t[:, 2])
    tx = cam_t[:, 0] - 2 * (centre[:, 0] - W / 2) / (size * s)
    ty = cam_t[:, 1] - 2 * (centre[:, 1] - H / 2) / (size * s)
    left = h.side == "left"
    go, hp = a["global_orient"][rows], a["hand_pose"][rows]
    if left:  # the network saw a mirrored crop: right-hand convention, tx of the mirror image
        go, hp = _mirror_axis_angle(go), _mirror_axis_angle(hp.reshape(-1, 15, 3)).reshape(-1, 45)
        if not presaved_flip:
            tx = -tx
    pred_cam = np.stack([s, tx, ty], 1)
    rec = {"frame": rows.astype(np.int64), "is_right": np.full(len(rows), 0 if left else 1, np.int64),
           "global_orient": Rotation.from_rotvec(np.nan_to_num(go)).as_matrix()[:, None],
           "hand_pose": Rotation.from_rotvec(np.nan_to_num(hp).reshape(-1, 3)).as_matrix().reshape(-1, 15, 3, 3),
           "betas": betas, "pred_cam": pred_cam, "box_center": centre, "box_size": size,
           "img_size": np.tile([W, H], (len(rows), 1)).astype(np.float64), "cam_t": cam_t,
           "score": np.full(len(rows), 0.9)}
    nan_rows = np.isin(rows, list(nan_frames))
    rec["global_orient"][nan_rows] = np.nan
    if other_hand:  # a weaker detection of the other hand in every frame: must not be picked
        other = {k: v.copy() for k, v in rec.items()}
        other["is_right"] = 1 - other["is_right"]
        other["score"] = np.full(len(rows), 0.5)
        rec = {k: np.concatenate([rec[k], other[k]]) for k in rec}
        # full-image translation of every row from its pred_cam, by the convention in force
        sign = np.where((rec["is_right"] == 1) | presaved_flip, 1.0, -1.0)
        pc = rec["pred_cam"]
        bs = rec["box_size"] * pc[:, 0]
        rec["cam_t"] = np.stack([sign * pc[:, 1] + 2 * (rec["box_center"][:, 0] - W / 2) / bs,
                                 pc[:, 2] + 2 * (rec["box_center"][:, 1] - H / 2) / bs, 2 * f / bs], 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **rec)
    return path


def write_hawor(folder: Path, h: CameraHand, K: np.ndarray, image_size=(1920, 1080), mano_dir=None, *, missing=(),
                nan_frames=(), extra_frames=0, seed: int = 0, chunk: int = 16) -> Path:
    import joblib
    import torch

    from hope_data.mano import transform_mano_to_frame

    n, valid, a = _frames(h, missing, nan_frames, extra_frames)
    W, H = image_size
    focal = float(K[0, 0])
    K_h = np.array([[focal, 0, W / 2], [0, focal, H / 2], [0, 0, 1.0]])
    betas = a["betas"]
    j0 = _rest_wrist(mano_dir, h.side, np.nan_to_num(betas))
    transl_c = _move_to_camera(a["transl"], j0, np.asarray(K, np.float64), K_h)
    # A SLAM world that is not the camera: a fixed rotation and offset plus a slow drift.
    rng = np.random.default_rng(seed)
    R0 = Rotation.from_rotvec(rng.normal(0, 0.6, 3))
    drift = Rotation.from_rotvec(np.outer(np.arange(n), rng.normal(0, 0.01, 3)))
    R_c2w = (R0 * drift).as_matrix()
    t_c2w = rng.normal(0, 0.3, 3) + np.outer(np.arange(n), rng.normal(0, 0.002, 3))
    scale = 1.7
    rot_w, trans_w = transform_mano_to_frame(a["global_orient"], transl_c, R_c2w, t_c2w, j0)
    hand = 0 if h.side == "left" else 1
    world = {"trans": np.zeros((2, n, 3)), "rot": np.zeros((2, n, 3)), "pose": np.zeros((2, n, 45)),
             "betas": np.zeros((2, n, 10))}
    world["trans"][hand], world["rot"][hand], world["pose"][hand], world["betas"][hand] = trans_w, rot_w, a["hand_pose"], betas
    for k in world:
        world[k][hand][~valid] = 0.0  # frames no infiller window covers stay zero
    valid2 = np.zeros((2, n), bool)
    valid2[hand] = valid
    folder.mkdir(parents=True, exist_ok=True)
    joblib.dump([torch.tensor(world[k], dtype=torch.float32) for k in ("trans", "rot", "pose", "betas")] + [valid2],
                folder / "world_space_res.pth")
    quat = Rotation.from_matrix(R_c2w).as_quat()  # x, y, z, w
    quat[::2] *= -1  # q and -q are the same rotation
    (folder / "SLAM").mkdir(exist_ok=True)
    np.savez(folder / "SLAM" / f"hawor_slam_w_scale_0_{n - 1}.npz", tstamp=np.arange(n, dtype=np.float64),
             disps=np.ones((n, 4, 4), np.float32), traj=np.c_[t_c2w / scale, quat], img_focal=np.float64(focal),
             img_center=np.array([W / 2, H / 2]), scale=np.float64(scale))
    (folder / "est_focal.txt").write_text(f"{focal}\n")
    import cv2

    (folder / "extracted_images").mkdir(exist_ok=True)
    ok, frame = cv2.imencode(".jpg", np.full((H, W, 3), 100, np.uint8))
    for t in range(n):
        (folder / "extracted_images" / f"{t:04d}.jpg").write_bytes(frame.tobytes())
    idx = np.flatnonzero(valid)
    runs = np.split(idx, np.flatnonzero(np.diff(idx) != 1) + 1) if idx.size else []
    cdir = folder / "cam_space" / str(hand)
    cdir.mkdir(parents=True, exist_ok=True)
    for run in runs:
        for s in range(0, len(run), chunk):
            fr = run[s:s + chunk]
            doc = {"init_root_orient": Rotation.from_rotvec(np.nan_to_num(a["global_orient"][fr])).as_matrix()[None].tolist(),
                   "init_hand_pose": Rotation.from_rotvec(a["hand_pose"][fr].reshape(-1, 3)).as_matrix()
                   .reshape(1, len(fr), 15, 3, 3).tolist(),
                   "init_trans": transl_c[fr][None].tolist(), "init_betas": betas[fr][None].tolist()}
            (cdir / f"{fr[0]}_{fr[-1]}.json").write_text(json.dumps(doc))
    return folder


FORMATS = ("hope", "hamer", "wilor", "hawor")


def write_video(base: Path, fmt: str, h: CameraHand, K: np.ndarray, image_size, mano_dir, *, noise="none",
                seed: int = 0, missing=(), nan_frames=(), extra_frames: int = 0, **kw) -> Path:
    """One video's estimates in ``fmt``: ``base``.npz (hope, hamer, wilor) or the folder ``base`` (hawor).

    ``K`` and ``image_size`` are the intrinsics and size of the image the converter stores for this
    video: a HaMeR/WiLoR/HaWoR translation is re-expressed for that camera when it is read.
    """
    if fmt not in FORMATS:
        from hope_data.errors import HopeError

        raise HopeError(f"--estimates: expected one of {', '.join(FORMATS)}, got {fmt!r}")
    h = add_noise(h, noise, seed)
    common = dict(missing=missing, nan_frames=nan_frames, extra_frames=extra_frames)
    npz = Path(f"{base}.npz")  # not with_suffix: ids such as ARCTIC's may hold dots
    if fmt == "hope":
        return write_hope(npz, h, **common)
    if fmt in ("hamer", "wilor"):
        return write_hamer(npz, h, K, image_size, mano_dir, **common, **kw)
    return write_hawor(Path(base), h, K, image_size, mano_dir, seed=seed, **common, **kw)

"""HaWoR video folders: the world-space result plus the SLAM camera, or the camera-space chunks.

`<video>/world_space_res.pth` is a joblib pickle `[trans (2,N,3), rot (2,N,3), hand_pose (2,N,45),
betas (2,N,10), valid (2,N)]` in DROID-SLAM's world frame (hand 0 = left, 1 = right, left already
in left-MANO convention); `<video>/SLAM/hawor_slam_w_scale_<s>_<e>.npz` holds the camera-to-world
trajectory (`traj` (N,7) = translation and an x,y,z,w quaternion, times `scale`). HaWoR moved the
hand to the world by rotating about the MANO wrist joint, so going back needs the MANO file (its
left model with the shapedirs fix, `run_mano_left(fix_shapedirs=True)`: LEFT_MODEL).
Without a SLAM file the per-chunk camera-space results `<video>/cam_space/<0|1>/<a>_<b>.json` are
read instead (observed frames only). HaWoR's camera: focal `img_focal` (else `est_focal.txt`, else
600), principal point at the image centre.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from hope_data.hand_estimates.estimates import LEFT_MODEL, Estimates
from hope_data.hand_estimates.hamer import rotmats_to_axis_angle
from hope_data.errors import HopeError
from hope_data.safe_pickle import load_plain_npz, restricted_joblib_load

HAND_INDEX = {"left": 0, "right": 1}
DEFAULT_FOCAL = 600.0
MAX_CHUNK_JSON_BYTES = 64 << 20  # one chunk of per-frame MANO parameters
CHUNK_NAME = re.compile(r"^(\d+)_(\d+)\.json$")


def _as_numpy(x, path: Path, field: str) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x)
    except Exception:
        raise HopeError(f"{path}: field '{field}' is a {type(x).__name__}, expected an array") from None


def _camera_K(folder: Path, slam: dict | None, notes: list[str]) -> np.ndarray | None:
    focal, where = None, None
    if slam is not None and "img_focal" in slam:
        value = np.asarray(slam["img_focal"]).reshape(-1)
        focal = float(value[0]) if value.size and value.dtype.kind in "iuf" else float("nan")
        where = "SLAM npz field 'img_focal'"
    elif (folder / "est_focal.txt").exists():
        from hope_data.bounded import read_bytes

        try:
            focal = float(read_bytes(folder / "est_focal.txt", max_bytes=4096, what="est_focal.txt").decode().split()[0])
        except (ValueError, IndexError, UnicodeDecodeError):
            raise HopeError(f"{folder / 'est_focal.txt'}: not a number") from None
        where = f"{folder / 'est_focal.txt'}"
    else:
        focal = DEFAULT_FOCAL
        notes.append(f"{folder}: no img_focal or est_focal.txt; HaWoR's default focal {DEFAULT_FOCAL:g} px assumed")
    if not (np.isfinite(focal) and focal > 0):  # a NaN focal would silently turn every translation into NaN
        raise HopeError(f"{folder}: {where} is {focal}, expected a positive focal length in pixels")
    centre = None
    if slam is not None and "img_center" in slam:
        centre = np.asarray(slam["img_center"], np.float64).reshape(-1)[:2]
    else:
        images = sorted((folder / "extracted_images").glob("*.jpg"))
        if images:
            import cv2

            full = cv2.imread(str(images[0]), cv2.IMREAD_GRAYSCALE)
            if full is None:
                raise HopeError(f"{images[0]}: not a readable JPEG")
            centre = np.array([full.shape[1] / 2, full.shape[0] / 2])
    if centre is None:
        notes.append(f"{folder}: image size unknown (no img_center, no extracted_images); translation used as is")
        return None
    return np.array([[focal, 0, centre[0]], [0, focal, centre[1]], [0, 0, 1.0]])


def _pick_side(valid: np.ndarray, side: str | None, path: Path) -> str:
    if side is not None:
        return side
    have = [s for s, i in HAND_INDEX.items() if valid[i].any()]
    if len(have) != 1:
        raise HopeError(f"{path}: holds {'both hands' if have else 'no valid hand'}; say which side to read")
    return have[0]


def _load_world(world: Path, slam_path: Path, side, num_frames, mano_dir) -> Estimates:
    from hope_data.mano import load_mano_arrays, rest_wrist_joint, transform_mano_to_frame

    res = restricted_joblib_load(world, label=str(world), allow_torch_tensors=True)
    if not isinstance(res, (list, tuple)) or len(res) != 5:
        raise HopeError(f"{world}: expected a list [trans, rot, hand_pose, betas, valid], got {type(res).__name__}")
    names = ("trans", "rot", "hand_pose", "betas", "valid")
    trans, rot, pose, betas, valid = (_as_numpy(x, world, f) for x, f in zip(res, names))
    n = trans.shape[1] if trans.ndim == 3 else -1
    for arr, name, width in ((trans, "trans", 3), (rot, "rot", 3), (pose, "hand_pose", 45), (betas, "betas", 10)):
        if arr.shape != (2, n, width):
            raise HopeError(f"{world}: field '{name}' has shape {arr.shape}, expected (2, N, {width})")
    if valid.shape != (2, n):
        raise HopeError(f"{world}: field 'valid' has shape {valid.shape}, expected (2, {n})")
    valid = valid.astype(bool)
    side = _pick_side(valid, side, world)
    h = HAND_INDEX[side]
    if num_frames is not None and n != num_frames:
        raise HopeError(f"{world}: estimates cover {n} frames, the video has {num_frames}: "
                        "an estimates file for another video?")
    slam = load_plain_npz(slam_path, label=str(slam_path))
    for key in ("traj", "scale"):
        if key not in slam:
            raise HopeError(f"{slam_path}: field '{key}' missing")
    traj = slam["traj"].astype(np.float64)
    if traj.shape != (n, 7):
        raise HopeError(f"{slam_path}: field 'traj' has shape {traj.shape}, expected ({n}, 7) (one pose per frame)")
    norms = np.linalg.norm(traj[:, 3:], axis=1)
    if np.abs(norms - 1).max() > 1e-3:
        raise HopeError(f"{slam_path}: field 'traj' quaternions are not unit length (|q| {norms.min():.4g}..{norms.max():.4g})")
    if mano_dir is None:
        raise HopeError(f"{world}: HaWoR world-space results need --mano-dir (the camera change rotates about the wrist)")
    scale = float(np.asarray(slam["scale"]).reshape(-1)[0])
    R_c2w = Rotation.from_quat(traj[:, 3:]).as_matrix()  # scipy's quaternion order is x, y, z, w, as HaWoR stores it
    t_c2w = traj[:, :3] * scale
    b = betas[h].astype(np.float64)
    finite = np.isfinite(b).all(1)
    j0 = np.zeros((n, 3))
    j0[finite] = rest_wrist_joint(load_mano_arrays(mano_dir, side, left_model=LEFT_MODEL), b[finite])
    R_w2c = R_c2w.transpose(0, 2, 1)
    go, transl = transform_mano_to_frame(rot[h], trans[h], R_w2c, -np.einsum("nij,nj->ni", R_w2c, t_c2w), j0)
    notes = [f"{world}: world-space result moved to the camera frame with {slam_path.name}"]
    return Estimates(global_orient=go, hand_pose=pose[h].astype(np.float64), betas=b, transl=transl,
                     valid=valid[h].copy(), side=side, frame_ids=np.arange(n, dtype=np.int64), source="hawor",
                     path=str(world), camera_K=_camera_K(world.parent, slam, notes), notes=notes)


def _read_chunk_json(f: Path) -> dict:
    from hope_data.bounded import parse_json, read_bytes

    d = parse_json(read_bytes(f, max_bytes=MAX_CHUNK_JSON_BYTES, what="a HaWoR chunk"), str(f))  # bounded, depth-capped
    if not isinstance(d, dict):
        raise HopeError(f"{f}: holds a JSON {type(d).__name__}, expected an object of init_* fields")
    return d


def _load_chunks(folder: Path, side, num_frames) -> Estimates:
    notes = []
    chunks = {}
    for hand, idx in HAND_INDEX.items():
        files = sorted((folder / "cam_space" / str(idx)).glob("*.json"))
        chunks[hand] = [(f, CHUNK_NAME.match(f.name)) for f in files]
    if side is None:
        have = [s for s, c in chunks.items() if c]
        if len(have) != 1:
            raise HopeError(f"{folder / 'cam_space'}: holds {'both hands' if have else 'no chunk'}; say which side")
        side = have[0]
    files = chunks[side]
    if not files:
        raise HopeError(f"{folder / 'cam_space' / str(HAND_INDEX[side])}: no camera-space chunk for the {side} hand")
    for f, m in files:
        if m is None:
            raise HopeError(f"{f}: chunk name must be <first>_<last>.json")
    last = max(int(m.group(2)) for _, m in files)
    extracted = len(list((folder / "extracted_images").glob("*.jpg")))
    if extracted and num_frames is not None and extracted != num_frames:
        raise HopeError(f"{folder / 'extracted_images'}: HaWoR ran on {extracted} frames, the video has {num_frames}: "
                        "an estimates folder for another video?")
    n = num_frames if num_frames is not None else max(last + 1, extracted)
    if last >= n:
        raise HopeError(f"{folder / 'cam_space'}: chunks reach frame {last}, the video has {n} frames: "
                        "an estimates file for another video?")
    out = {k: np.zeros((n, w)) for k, w in (("global_orient", 3), ("hand_pose", 45), ("betas", 10), ("transl", 3))}
    valid = np.zeros(n, bool)
    for f, m in sorted(files, key=lambda fm: int(fm[1].group(1))):
        a, b = int(m.group(1)), int(m.group(2))
        d = _read_chunk_json(f)
        t = b - a + 1
        want = {"init_root_orient": (1, t, 3, 3), "init_hand_pose": (1, t, 15, 3, 3), "init_trans": (1, t, 3),
                "init_betas": (1, t, 10)}
        arrs = {}
        for key, shape in want.items():
            if key not in d:
                raise HopeError(f"{f}: field '{key}' missing")
            try:
                arrs[key] = np.asarray(d[key], dtype=np.float64)
            except (ValueError, TypeError):
                raise HopeError(f"{f}: field '{key}' is not a nested list of numbers") from None
            if arrs[key].shape != shape:
                raise HopeError(f"{f}: field '{key}' has shape {arrs[key].shape}, expected {shape} (frames {a}..{b})")
        if valid[a:b + 1].any():
            notes.append(f"{f}: overlaps an earlier chunk; the later chunk wins")
        out["global_orient"][a:b + 1] = rotmats_to_axis_angle(arrs["init_root_orient"][0], f, "init_root_orient")
        out["hand_pose"][a:b + 1] = rotmats_to_axis_angle(arrs["init_hand_pose"][0], f, "init_hand_pose").reshape(t, 45)
        out["transl"][a:b + 1] = arrs["init_trans"][0]
        out["betas"][a:b + 1] = arrs["init_betas"][0]
        valid[a:b + 1] = True
    notes.append(f"{folder}: no SLAM file; camera-space chunks read (observed frames only)")
    slam = None
    return Estimates(valid=valid, side=side, frame_ids=np.arange(n, dtype=np.int64), source="hawor",
                     path=str(folder / "cam_space"), camera_K=_camera_K(folder, slam, notes), notes=notes, **out)


def load_hawor(path: Path, *, side: str | None, num_frames: int | None, mano_dir) -> Estimates:
    folder = path if path.is_dir() else path.parent
    world = folder / "world_space_res.pth" if path.is_dir() else path
    slams = sorted((folder / "SLAM").glob("hawor_slam_w_scale_*.npz"))
    if len(slams) > 1:
        raise HopeError(f"{folder / 'SLAM'}: {len(slams)} SLAM files; expected one per video")
    if world.exists() and slams:
        return _load_world(world, slams[0], side, num_frames, mano_dir)
    if (folder / "cam_space").is_dir():
        return _load_chunks(folder, side, num_frames)
    raise HopeError(f"{folder}: no world_space_res.pth with SLAM/hawor_slam_w_scale_*.npz, and no cam_space/ chunks")

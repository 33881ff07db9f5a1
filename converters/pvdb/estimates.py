"""A PVDB sequence's hands: one reconstructor's estimates file per camera video, checked (PVDB's bounds for
a hand at the pad), posed with MANO and moved into the pad's world frame."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from converters.pvdb.release import LEFT_MODEL, MAX_ABS_BETA, MAX_ROTVEC_RAD, MAX_WRIST_DISTANCE_M, MIN_WRIST_DEPTH_M
from hope_data.errors import HopeError
from hope_data.pad import PadCamera


def estimates_path(root: Path, participant: str, sequence: str, camera: str, fmt: str) -> Path:
    base = root / participant / sequence / f"camera_{camera}"
    return base if fmt == "hawor" else base.with_suffix(".npz")


def check_estimates_layout(root: Path, fmt: str, probe: int = 2000) -> None:
    """Before any work: the --estimates folder holds files in FMT's layout (camera_<c>.npz, or camera_<c>/
    for HaWoR); a folder of the other layout names what it found and the format that reads it."""
    folders, files, other, seen = 0, 0, [], 0
    for path in sorted(root.glob("*/*/camera_*")):
        seen += 1
        if path.is_dir():
            folders += 1
        elif path.suffix == ".npz":
            files += 1
        else:
            other.append(path.name)
        if seen >= probe:
            break
    want, have = (folders, files) if fmt == "hawor" else (files, folders)
    if want or not seen:
        return  # the layout is right (a sequence without its file fails alone, and says so), or nothing to judge
    layout = "<participant>/<sequence>/camera_<c>/ (HaWoR)" if fmt == "hawor" else "<participant>/<sequence>/camera_<c>.npz"
    found = (f"{have} camera_<c>/ folder(s) (HaWoR's layout: --estimates-format hawor)" if fmt != "hawor" and have else
             f"{have} camera_<c>.npz file(s) (--estimates-format hope, hamer or wilor)" if have else
             f"only {', '.join(sorted(set(other))[:5])}")
    raise HopeError(f"{root}: --estimates-format {fmt} reads {layout}, and the folder holds none; it holds {found}")


def implausible_frames(est, arrays) -> np.ndarray:
    """Valid estimate frames whose values no hand at the pad has (see the MAX_/MIN_ constants)."""
    from hope_data.mano import rest_wrist_joint

    wrist = est.transl + rest_wrist_joint(arrays, est.betas)
    rot = np.concatenate([est.global_orient, est.hand_pose], axis=1).reshape(len(wrist), -1, 3)
    bad = ((np.linalg.norm(wrist, axis=1) > MAX_WRIST_DISTANCE_M) | (wrist[:, 2] < MIN_WRIST_DEPTH_M)
           | (np.abs(est.betas) > MAX_ABS_BETA).any(axis=1) | (np.linalg.norm(rot, axis=2) > MAX_ROTVEC_RAD).any(axis=1))
    return bad & est.valid


def pose_mano(layer, global_orient, hand_pose, betas, transl, valid, batch: int = 512) -> np.ndarray:
    """MANO vertices (N, 778, 3) of the valid frames (zeros elsewhere), in the parameters' frame."""
    import torch

    valid = np.asarray(valid, bool)
    out = np.zeros((len(valid), 778, 3), np.float32)
    idx = np.flatnonzero(valid)
    with torch.no_grad():
        for s in range(0, idx.size, batch):
            i = idx[s:s + batch]
            res = layer(*(torch.as_tensor(np.asarray(a)[i], dtype=torch.float32)
                          for a in (global_orient, hand_pose, betas, transl)))
            out[i] = res.vertices.numpy()
    return out


def pose_vertices(layer, est, batch: int = 512) -> np.ndarray:
    """MANO vertices (N, 778, 3) in the camera frame for the valid frames of `est` (zeros elsewhere)."""
    return pose_mano(layer, est.global_orient, est.hand_pose, est.betas, est.transl, est.valid, batch)


def load_camera_estimates(path: Path, fmt: str, side: str, n: int, cam: PadCamera, arrays, mano_dir: str):
    """One camera's estimates of n frames, in its camera frame, with implausible frames masked:
    (estimates, the implausible frames' indices)."""
    from hope_data.hand_estimates import load_estimates
    from hope_data.mano import rest_wrist_joint

    est = load_estimates(path, fmt, side=side, num_frames=n, mano_dir=mano_dir)
    if side == "left" and est.left_model != LEFT_MODEL:
        raise HopeError(f"{path}: estimates for the {est.left_model!r} left MANO model, posed here with "
                        f"{LEFT_MODEL!r}")
    if est.camera_K is not None:
        est = est.in_camera(cam.K, rest_wrist_joint(arrays, est.betas))
    bad = implausible_frames(est, arrays)
    if bad.any():
        keep = ~bad
        est = replace(est, valid=est.valid & keep,
                      **{k: np.where(keep[:, None], getattr(est, k), 0.0)
                         for k in ("global_orient", "hand_pose", "betas", "transl")},
                      notes=[*est.notes, f"{path}: {int(bad.sum())} frame(s) with implausible values masked: "
                                         f"{', '.join(map(str, np.flatnonzero(bad)[:10]))}"])
    return est, np.flatnonzero(bad)


def world_views(paths: dict[str, Path], fmt: str, side: str, n: int, cameras: dict[str, PadCamera], layer, arrays,
                mano_dir: str):
    """Every camera's estimate (from `paths`, one per camera), checked and moved into the pad's world frame:
    estimates and implausible frames per camera, and the stacked world-frame views (C, n, ...), meshes included."""
    from hope_data.mano import rest_wrist_joint, transform_mano_to_frame

    ests, implausible = {}, {}
    world = {k: [] for k in ("global_orient", "hand_pose", "betas", "transl", "valid", "verts")}
    for c, cam in cameras.items():
        est, implausible[c] = load_camera_estimates(paths[c], fmt, side, n, cam, arrays, mano_dir)
        ests[c] = est
        go_w, transl_w = transform_mano_to_frame(est.global_orient, est.transl, cam.R.T, -cam.R.T @ cam.t,
                                                 rest_wrist_joint(arrays, est.betas))
        verts = np.where(est.valid[:, None, None], cam.to_world(pose_vertices(layer, est)), 0.0)
        for key, value in (("global_orient", np.where(est.valid[:, None], go_w, 0.0)), ("hand_pose", est.hand_pose),
                           ("betas", est.betas), ("transl", np.where(est.valid[:, None], transl_w, 0.0)),
                           ("valid", est.valid), ("verts", verts.astype(np.float32))):
            world[key].append(value)
    return ests, implausible, {k: np.stack(v) for k, v in world.items()}

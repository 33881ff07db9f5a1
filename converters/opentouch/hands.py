"""An OpenTouch track's hand: the release's 21 landmarks checked and moved into the camera frame, and the MANO
inputs, from a reconstructor's estimates (`--estimates`) or fitted to those landmarks (`--fit-keypoints`);
without either the track has none."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from converters.opentouch.release import LEFT_MODEL
from hope_data.errors import HopeError

MANO_FIELDS = ("mano_global_orient", "mano_hand_pose", "mano_betas", "mano_transl")


def world_to_camera(points: np.ndarray, poses: np.ndarray, t_dc: np.ndarray | None) -> np.ndarray:
    """p_cam = T_device_camera . inv(camera_pose_t) . p_world (the chain checked by third parties)."""
    good = np.isfinite(poses).all(axis=(1, 2))
    good[good] = np.abs(np.linalg.det(poses[good])) > 1e-9
    t = np.full_like(poses, np.nan)  # a missing or singular pose puts that frame's landmarks at NaN
    t[good] = np.linalg.inv(poses[good])
    if t_dc is not None:
        t = t_dc[None] @ t
    return np.einsum("tij,tkj->tki", t[:, :3, :3], points) + t[:, None, :3, 3]


def joint_order_problem(landmarks: np.ndarray, ok: np.ndarray) -> str | None:
    from converters.keypoint_fit import check_joint_order

    return check_joint_order(landmarks, ok)


@dataclass(frozen=True)
class HandInputs:
    """Where this conversion's MANO inputs come from (the converter's --estimates, --estimates-format,
    --fit-keypoints, --fit-iterations and --max-fit-error-mm, and the crop that needs the landmarks)."""

    mano_dir: Path
    estimates: Path | None
    estimates_format: str | None
    fit_keypoints: bool  # only without estimates
    fit_iterations: int
    max_fit_error: float  # metres
    crop: bool  # --image-mode crop: the landmarks must project

    def landmarks(self, landmarks, n: int, poses, calib, side: str, where: str, meta: dict):
        """(landmarks in the camera frame (n, 21, 3) or None, (n,) the frames whose landmarks are usable);
        the NaN and stale (repeated) frames are listed in `meta`."""
        lm_ok = np.zeros(n, bool)
        lm_cam = None
        if landmarks is None:
            return lm_cam, lm_ok
        if landmarks.shape[1:] != (21, 3):
            raise HopeError(f"{where} field '{side}_hand_landmarks': shape {landmarks.shape}, expected (T, 21, 3)")
        finite = np.isfinite(landmarks).all(axis=(1, 2))
        stale = np.zeros(n, bool)
        stale[1:] = (landmarks[1:].view(np.int64) == landmarks[:-1].view(np.int64)).all(axis=(1, 2)) & finite[1:]
        lm_ok = finite & ~stale
        meta["nan_landmark_frames"] = np.flatnonzero(~finite).tolist()
        meta["stale_landmark_frames"] = np.flatnonzero(stale).tolist()
        if self.fit_keypoints:
            problem = joint_order_problem(landmarks, lm_ok)
            if problem:
                raise HopeError(f"{where} field '{side}_hand_landmarks': {problem}")
        if poses is not None and calib is not None:
            lm_cam = world_to_camera(landmarks, poses, calib["T_device_camera"])
            lm_ok &= np.isfinite(lm_cam).all(axis=(1, 2))
            front = (lm_cam[lm_ok][..., 2] > 0).all(-1)
            if (self.fit_keypoints or self.crop) and front.size and front.mean() < 0.5:
                raise HopeError(f"{where} field '{side}_hand_landmarks': {100 * (1 - front.mean()):.0f}% of frames "
                                f"lie behind the camera after T_device_camera . inv(camera_poses); the camera "
                                f"chain does not hold for this file")
        return lm_cam, lm_ok

    def fill(self, frames, meta, side, lm_cam, lm_ok, landmarks, unit, where, K) -> None:
        """Put the track's MANO inputs into `frames` (and what became of them into `meta`)."""
        n = frames["mano_valid"].shape[0]
        if self.estimates is not None:
            self.attach_estimates(frames, meta, side, unit, n, K)
            return
        if not self.fit_keypoints:
            return
        if landmarks is None:
            meta["mano_note"] = f"no {side}_hand_landmarks: MANO not fitted"
            return
        if lm_cam is None:
            raise HopeError(f"{where}: field 'camera_poses' or 'calibration/rgb/T_device_camera' missing, needed to put "
                            f"landmarks in the camera frame for --fit-keypoints")
        from converters.keypoint_fit import fit_keypoints
        from hope_data.mano import get_layer

        fit = fit_keypoints(get_layer(self.mano_dir, side, left_model=LEFT_MODEL), lm_cam, lm_ok,
                            iterations=self.fit_iterations)
        ok = lm_ok & (fit.error_m <= self.max_fit_error)
        for name, value in zip(MANO_FIELDS, (fit.global_orient, fit.hand_pose, fit.betas, fit.transl)):
            frames[name] = np.where(ok[:, None], value, 0.0).astype(np.float32)
        frames["mano_valid"] = ok
        meta["keypoint_fit_error_mm"] = [None if not np.isfinite(e) else round(float(e) * 1e3, 3) for e in fit.error_m]
        if lm_ok.any() and np.nanmedian(fit.error_m[lm_ok]) > self.max_fit_error:
            meta["mano_note"] = (f"median keypoint fit error {np.nanmedian(fit.error_m[lm_ok]) * 1e3:.1f} mm: mirrored "
                                 f"landmarks? (the official fit negates x)")

    def attach_estimates(self, frames, meta, side, unit, n, K) -> None:
        from hope_data.hand_estimates import load_estimates
        from hope_data.mano import get_layer, rest_wrist_joint

        scene, _, clip = unit.partition("::")
        folder = self.estimates / scene
        # <clip>_<side>.* for either hand; a bare <clip>.* is the right hand (the release is right-handed)
        names = [f"{clip}_{side}"] + ([clip] if side == "right" else [])
        entries = sorted(folder.iterdir()) if folder.is_dir() else []
        candidates = [p for name in names for p in entries if p.stem == name or p.name == name]
        if not candidates:
            meta["mano_note"] = f"no estimates under {folder} for {clip}"
            return
        est = load_estimates(candidates[0], self.estimates_format, side=side, num_frames=None, mano_dir=self.mano_dir)
        if side == "left" and est.left_model != LEFT_MODEL:
            raise HopeError(f"{candidates[0]}: estimates for the {est.left_model!r} left MANO model; OpenTouch stores "
                            f"hold the {LEFT_MODEL!r} one (mano_left_model)")
        if est.num_frames < n:
            raise HopeError(f"{candidates[0]}: estimates cover {est.num_frames} frames, clip {clip} has {n}")
        if est.camera_K is not None:
            est = est.in_camera(K, rest_wrist_joint(get_layer(self.mano_dir, side, left_model=LEFT_MODEL), est.betas))
        for name, value in zip(MANO_FIELDS, (est.global_orient, est.hand_pose, est.betas, est.transl)):
            frames[name] = np.asarray(value[:n], np.float32)
        frames["mano_valid"] = np.asarray(est.valid[:n], bool)
        meta["estimates_file"] = str(candidates[0])
        meta["estimates_notes"] = list(est.notes)

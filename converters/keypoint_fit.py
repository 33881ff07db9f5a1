"""Batched MANO fit to 21 3-D landmarks (OpenPose/MediaPipe order), reusable by any source.

All frames of a track are fitted at once: per-frame global orientation, finger pose and
translation, one shared shape per track. The rigid part is initialised in closed form (Kabsch
on the palm joints), then Adam refines everything against the joint error with small priors.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

# Wrist and the five finger bases: nearly rigid, so they fix the global rotation.
PALM_JOINTS = (0, 1, 5, 9, 13, 17)
FINGER_BASES = (1, 5, 9, 13, 17)


@dataclass
class KeypointFit:
    global_orient: np.ndarray  # (T, 3) axis-angle
    hand_pose: np.ndarray  # (T, 45) absolute axis-angle (flat-hand-mean)
    betas: np.ndarray  # (T, 10), the shared shape repeated
    transl: np.ndarray  # (T, 3)
    joints: np.ndarray  # (T, 21, 3) fitted joints
    error_m: np.ndarray  # (T,) mean joint distance to the targets, NaN where the frame was not fitted


def check_joint_order(landmarks: np.ndarray, valid: np.ndarray, *, lo: float = 0.02, hi: float = 0.10) -> str | None:
    """None if landmarks look like wrist-first OpenPose/MediaPipe order (joints 1, 5, 9, 13, 17 lie
    lo..hi metres from joint 0 in the median valid frame); else a sentence saying what was seen."""
    if not valid.any():
        return None
    lm = landmarks[valid]
    dist = np.linalg.norm(lm[:, FINGER_BASES] - lm[:, :1], axis=-1)  # (n, 5)
    med = np.median(dist, axis=0)
    if np.all((med >= lo) & (med <= hi)):
        return None
    return (f"median distances of landmarks 1,5,9,13,17 from landmark 0 are "
            f"{', '.join(f'{d * 100:.1f}' for d in med)} cm, expected {lo * 100:g}-{hi * 100:g} cm for wrist-first "
            f"MediaPipe order")


def _kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Rotations R (B,3,3) minimising |R src - dst| over centred point sets (B, n, 3)."""
    h = np.einsum("bni,bnj->bij", src - src.mean(1, keepdims=True), dst - dst.mean(1, keepdims=True))
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(np.einsum("bij,bjk->bik", vt.transpose(0, 2, 1), u.transpose(0, 2, 1))))
    diag = np.stack([np.ones_like(d), np.ones_like(d), d], 1)
    return np.einsum("bji,bj,bkj->bik", vt, diag, u)


def _rotmat_to_axis_angle(r: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(r).as_rotvec()


def fit_keypoints(layer, targets: np.ndarray, valid: np.ndarray | None = None, *, iterations: int = 400,
                  lr: float = 0.02, pose_prior: float = 1e-4, shape_prior: float = 1e-3, fit_shape: bool = True,
                  device: str = "cpu") -> KeypointFit:
    """Fit `layer` (hope_data.mano.ManoLayer, flat_hand_mean=True) to targets (T, 21, 3) metres.

    Frames with `valid` false (or any NaN) are left out of the loss and reported with NaN error.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tensors are tiny: intra-op threads only add sync cost (20x on a busy machine)
    try:
        return _fit(layer, targets, valid, iterations=iterations, lr=lr, pose_prior=pose_prior,
                    shape_prior=shape_prior, fit_shape=fit_shape, device=device)
    finally:
        torch.set_num_threads(threads)


def _fit(layer, targets, valid, *, iterations, lr, pose_prior, shape_prior, fit_shape, device) -> KeypointFit:
    joints_of = layer.joints  # skins only the 5 fingertip vertices
    targets = np.asarray(targets, np.float64)
    t_count = targets.shape[0]
    ok = np.isfinite(targets).all(axis=(1, 2))
    if valid is not None:
        ok &= valid
    out_nan = np.full(t_count, np.nan)
    if not ok.any():
        z = np.zeros
        return KeypointFit(z((t_count, 3)), z((t_count, 45)), z((t_count, 10)), z((t_count, 3)),
                           np.full((t_count, 21, 3), np.nan), out_nan)
    tgt = targets[ok]
    b = tgt.shape[0]
    dtype = torch.float32
    with torch.no_grad():
        rest = joints_of(torch.zeros(1, 3), torch.zeros(1, 45), torch.zeros(1, 10), torch.zeros(1, 3))[0].double().numpy()
    # Closed-form rigid start: joints = R (J - J0) + J0 + t for the flat hand.
    src = np.repeat(rest[None, list(PALM_JOINTS)] - rest[None, :1], b, 0)
    dst = tgt[:, list(PALM_JOINTS)] - tgt[:, :1]
    rot = _kabsch(src, dst)
    go0 = _rotmat_to_axis_angle(rot)
    tr0 = tgt[:, 0] - rest[0]
    go = torch.tensor(go0, dtype=dtype, device=device, requires_grad=True)
    tr = torch.tensor(tr0, dtype=dtype, device=device, requires_grad=True)
    pose = torch.zeros(b, 45, dtype=dtype, device=device, requires_grad=True)
    shape = torch.zeros(1, 10, dtype=dtype, device=device, requires_grad=fit_shape)
    target_t = torch.tensor(tgt, dtype=dtype, device=device)
    params = [go, tr, pose] + ([shape] if fit_shape else [])
    opt = torch.optim.Adam(params, lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, iterations, eta_min=lr * 0.02)
    for it in range(iterations):
        opt.zero_grad()
        joints = joints_of(go, pose, shape.expand(b, 10), tr)
        loss = ((joints - target_t) ** 2).sum(-1).mean() + pose_prior * (pose ** 2).mean() \
            + shape_prior * (shape ** 2).mean()
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        joints = joints_of(go, pose, shape.expand(b, 10), tr).double().cpu().numpy()
    err = out_nan.copy()
    err[ok] = np.linalg.norm(joints - tgt, axis=-1).mean(1)
    full = lambda x, w: _scatter(x, ok, w)  # noqa: E731
    all_joints = np.full((t_count, 21, 3), np.nan)
    all_joints[ok] = joints
    return KeypointFit(full(go.detach().cpu().numpy(), 3), full(pose.detach().cpu().numpy(), 45),
                       np.repeat(shape.detach().cpu().numpy(), t_count, 0), full(tr.detach().cpu().numpy(), 3),
                       all_joints, err)


def _scatter(values: np.ndarray, ok: np.ndarray, width: int) -> np.ndarray:
    out = np.zeros((ok.shape[0], width))
    out[ok] = values
    return out

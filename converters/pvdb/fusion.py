"""Multi-view fusion (`--views fused`, the paper's): every camera's estimate of a frame, in the pad's world
frame, fused into one hand (`fuse_views`: medoid mesh, outlier views rejected, rotations and shape averaged);
or, with `--views per-camera`, each camera keeping its own. Also the cameras' disagreement, before and after."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from converters.pvdb.estimates import pose_mano

VIEW_MODES = ("fused", "per-camera")
DEFAULT_OUTLIER_MM = 30.0


def mesh_distance_mm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mean per-vertex distance between two (..., 778, 3) meshes, in millimetres: (...,)."""
    return np.linalg.norm(np.asarray(a) - np.asarray(b), axis=-1).mean(-1) * 1000.0


def view_disagreement_mm(verts: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Per frame, the mean over pairs of views of `mesh_distance_mm` (C, n, 778, 3), (C, n) -> (n,);
    NaN where fewer than two views have a hand."""
    C, n = valid.shape
    total, pairs = np.zeros(n), np.zeros(n)
    for a in range(C):
        for b in range(a + 1, C):
            both = valid[a] & valid[b]
            total[both] += mesh_distance_mm(verts[a][both], verts[b][both])
            pairs += both
    out = np.full(n, np.nan, np.float32)
    out[pairs > 0] = total[pairs > 0] / pairs[pairs > 0]
    return out


@dataclass
class FusedHand:
    """One hand per frame in the pad's world frame, fused from the cameras' estimates."""

    global_orient: np.ndarray  # (n, 3) world frame
    hand_pose: np.ndarray  # (n, 45)
    betas: np.ndarray  # (n, 10)
    transl: np.ndarray  # (n, 3) world frame
    valid: np.ndarray  # (n,) bool
    views: np.ndarray  # (n,) int8: views averaged into the hand
    rejected: np.ndarray  # (n,) int8: views with a hand left out as outliers
    disagree: np.ndarray  # (n,) bool: two or more views, but no two within the outlier distance


def _quat_mean(rotvecs: np.ndarray, weights: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Weighted mean rotation of (C, n, J, 3) rotation vectors over C: sign-aligned unit quaternions
    summed and normalised (the chordal mean of close rotations; exact when the views agree)."""
    from scipy.spatial.transform import Rotation

    shape = rotvecs.shape
    q = Rotation.from_rotvec(rotvecs.reshape(-1, 3)).as_quat().reshape(*shape[:-1], 4)
    ref = Rotation.from_rotvec(reference.reshape(-1, 3)).as_quat().reshape(*shape[1:-1], 4)
    sign = np.where((q * ref[None]).sum(-1, keepdims=True) < 0, -1.0, 1.0)
    total = (q * sign * weights[:, :, None, None]).sum(0)
    norm = np.linalg.norm(total, axis=-1, keepdims=True)
    total = np.where(norm > 0, total / np.where(norm > 0, norm, 1), [0, 0, 0, 1.0])
    return Rotation.from_quat(total.reshape(-1, 4)).as_rotvec().reshape(*shape[1:])


def fuse_views(global_orient, hand_pose, betas, transl, valid, verts, rest_wrist, outlier_mm: float) -> FusedHand:
    """Fuse C views' world-frame MANO estimates of n frames: (C, n, ...) arrays, verts (C, n, 778, 3).

    Rule, per frame: the medoid view is the one with the least summed mean per-vertex distance to
    the other views; views within `outlier_mm` of it are inliers (the medoid included). One view
    alone is used as is; two or more views need two inliers, else the frame has no hand (`disagree`).
    The fused hand averages the inliers: rotations (global and each finger joint) by the normalised
    sign-aligned quaternion mean, betas arithmetically, and the wrist position (rest wrist joint +
    transl, the centre of MANO's rotation) arithmetically, from which transl follows.
    `rest_wrist(betas (..., 10)) -> (..., 3)`.
    """
    valid = np.asarray(valid, bool)
    C, n = valid.shape
    D = np.zeros((n, C, C))
    for a in range(C):
        for b in range(a + 1, C):
            D[:, a, b] = D[:, b, a] = mesh_distance_mm(verts[a], verts[b])
    both = valid.T[:, :, None] & valid.T[:, None, :]
    score = np.where(valid.T, np.where(both, D, 0).sum(2), np.inf)
    medoid = score.argmin(1)
    d_medoid = D[np.arange(n), medoid]  # (n, C)
    inlier = valid.T & (d_medoid <= outlier_mm)
    count_valid = valid.sum(0)
    fused = (count_valid == 1) | (inlier.sum(1) >= 2)
    weights = (inlier & fused[:, None]).T.astype(np.float64)  # (C, n)
    wsum = np.maximum(weights.sum(0), 1.0)
    mean = lambda a: (np.asarray(a) * weights[..., None]).sum(0) / wsum[:, None]  # noqa: E731
    rot = np.concatenate([global_orient, hand_pose], axis=2).reshape(C, n, 16, 3)
    rot_ref = rot[medoid, np.arange(n)]
    rot_mean = _quat_mean(rot, weights, rot_ref).reshape(n, 48)
    betas_f = mean(betas)
    wrist = mean(np.asarray(transl) + rest_wrist(np.asarray(betas)))
    transl_f = wrist - rest_wrist(betas_f)
    zero = ~fused
    out = [rot_mean[:, :3], rot_mean[:, 3:], betas_f, transl_f]
    for a in out:
        a[zero] = 0.0
    return FusedHand(*out, valid=fused, views=np.where(fused, inlier.sum(1), 0).astype(np.int8),
                     rejected=np.where(fused, count_valid - inlier.sum(1), count_valid).astype(np.int8),
                     disagree=~fused & (count_valid >= 2))


@dataclass
class TrackHand:
    """What one camera's track gets: a world-frame hand per frame and the labels lifted onto it."""

    global_orient: np.ndarray  # (n, 3) world frame
    hand_pose: np.ndarray  # (n, 45)
    betas: np.ndarray  # (n, 10)
    transl: np.ndarray  # (n, 3) world frame
    valid: np.ndarray  # (n,) bool
    views: np.ndarray  # (n,) int8: estimates behind the hand
    pressure: np.ndarray  # (n, 778) kPa
    pressure_valid: np.ndarray  # (n, 778) bool
    roundtrip_terms: np.ndarray  # (n, 4) pad_map_terms of the labels' splat against the measured map
    zero_terms: np.ndarray  # (n, 4) the same for an empty prediction (a frame without a hand)


def track_hands(views: str, world: dict, cams: list[str], layer, rest_wrist, outlier_mm: float, label
                ) -> tuple[dict[str, TrackHand], dict]:
    """The hand of each camera's track (world frame) and its labels, and the fusion counts of the frames.

    `world`: the stacked world-frame views (`estimates.world_views`); `label(verts_world, frame_valid)`: the
    labels and round-trip terms lifted onto a hand (`pad_lift.lift_labels`). Fused, the labels are lifted once
    and every camera gets the same; per camera, each from its own estimate (no fusion counts)."""
    if views == "fused":
        hand = fuse_views(world["global_orient"], world["hand_pose"], world["betas"], world["transl"],
                          world["valid"], world["verts"], rest_wrist, outlier_mm)
        verts_f = pose_mano(layer, hand.global_orient, hand.hand_pose, hand.betas, hand.transl, hand.valid)
        labels = label(verts_f, hand.valid)
        track_hand = {c: TrackHand(hand.global_orient, hand.hand_pose, hand.betas, hand.transl, hand.valid,
                                   hand.views, *labels) for c in cams}
        fusion_counts = {"frames_multi_view": int((hand.views >= 2).sum()), "frames_single_view":
                         int((hand.views == 1).sum()), "frames_views_disagree": int(hand.disagree.sum()),
                         "views_rejected": int(hand.rejected[hand.valid].sum())}
        return track_hand, fusion_counts
    track_hand = {}
    for i, c in enumerate(cams):
        v = world["valid"][i]
        labels = label(world["verts"][i], v)
        track_hand[c] = TrackHand(world["global_orient"][i], world["hand_pose"][i], world["betas"][i],
                                  world["transl"][i], v, v.astype(np.int8), *labels)
    return track_hand, {}


def stats(values: np.ndarray) -> dict:
    """mean / median / p95 / max of the finite values, and how many there were."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    if not v.size:
        return {"frames": 0}
    return {"frames": int(v.size), "mean": float(v.mean()), "median": float(np.median(v)),
            "p95": float(np.percentile(v, 95)), "max": float(v.max())}


def label_disagreement(frames: list[dict]) -> dict:
    """Over frames where two or more cameras have contact labels: the mean fraction of vertices that
    two cameras' tracks label differently (both labelled), and the number of such frames."""
    n = frames[0]["contact"].shape[0]
    total, pairs = np.zeros(n), np.zeros(n)
    for i in range(len(frames)):
        for j in range(i + 1, len(frames)):
            both = frames[i]["contact_valid"] & frames[j]["contact_valid"]
            k = both.sum(1)
            differ = (both & (frames[i]["contact"] != frames[j]["contact"])).sum(1)
            total += np.where(k > 0, differ / np.maximum(k, 1), 0.0)
            pairs += k > 0
    used = pairs > 0
    return {"frames": int(used.sum()), "mean_fraction": float((total[used] / pairs[used]).mean()) if used.any() else None}

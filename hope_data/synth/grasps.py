"""Grasps solved in the hand's own frame (zero global orient and translation) so that contact happens.

Each solver computes the hold pose's vertices first and then places or sizes the object so that the
deepest hand vertex is exactly ``depth`` inside it (exact analytic SDFs): presses slide the
contacted surface in along the press direction, pinches and wraps grow the object about a centre
between the fingers or in the palm. Unworkable draws raise ``NoGrasp`` and are redrawn.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from hope_data.synth import objects as obj
from hope_data.synth.hand_rig import HandRig

# ------------------------------------------------------------------------------------------------
# small rigid-motion helpers


def tf(R=None, t=None) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = t
    return T


def apply_tf(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[..., :3, :3].swapaxes(-1, -2) + T[..., None, :3, 3] if T.ndim == 3 else p @ T[:3, :3].T + T[:3, 3]


def inv_tf(T: np.ndarray) -> np.ndarray:
    R = T[..., :3, :3].swapaxes(-1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = R
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", R, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def rotation_taking(a: np.ndarray, b: np.ndarray, spin: float = 0.0) -> np.ndarray:
    """Rotation mapping unit a onto unit b, followed by a spin about b."""
    r, _ = Rotation.align_vectors(b[None], a[None])
    return Rotation.from_rotvec(spin * unit(b)).as_matrix() @ r.as_matrix()



def union_sdf(points: np.ndarray, parts: list[tuple[obj.Primitive, np.ndarray]]) -> np.ndarray:
    """Signed distance to the union of primitives posed by part->frame transforms (points in that frame)."""
    return np.min([prim.sdf(apply_tf(inv_tf(T), points)) for prim, T in parts], axis=0)


@dataclass
class Grasp:
    curls: np.ndarray  # (5,) hold curls
    spread: float
    open_curls: np.ndarray  # (5,) shape far from the object
    pre_curls: np.ndarray  # (5,) shape at first touch
    close_mode: bool  # True: arrive open then close the fingers (pinch, wrap); False: pre-shape then press
    u: np.ndarray  # approach direction in the hand frame (hand -> object)
    T_hand_body: np.ndarray  # (4, 4) contacted body's frame -> hand frame at hold
    depth: float
    press: bool


def hold_vertices(rig: HandRig, betas, curls, spread) -> np.ndarray:
    curls = np.atleast_2d(curls)
    z = np.zeros((len(curls), 3))
    return rig.forward(z, rig.pose_from_curls(curls, spread), np.asarray(betas)[None], z)[0]


def _solve_size(fn, lo: float, hi: float, depth: float, iters: int = 40) -> float:
    """Largest-to-smallest bisection of a size whose min SDF over the hand is -depth (min SDF falls with size)."""
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if fn(mid) > -depth:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def _solve_press(verts, u, target, parts_in_body, q_body, m_body, spin, depth) -> np.ndarray:
    """Body->hand transform putting surface point q (outward normal m) under ``target`` along u, at
    the offset where the deepest hand vertex is ``depth`` inside the union of the body's parts."""
    R = rotation_taking(m_body, -u, spin)
    base = (verts - target) @ R + q_body  # body-frame vertices at offset s = 0
    ru = R.T @ u

    def min_sdf(s_values):  # body placed at offset s along u: p_body = base - s * R^T u
        pts = base[None] - np.asarray(s_values)[:, None, None] * ru
        return union_sdf(pts, parts_in_body).min(axis=1)

    s_hi = ((verts - target) @ u).max() + 0.03
    s = np.arange(s_hi, s_hi - 0.25, -0.002)  # thinner than the thinnest part (8 mm lid)
    hit = np.flatnonzero(min_sdf(s) <= -depth)
    if hit.size == 0 or hit[0] == 0:
        raise NoGrasp("press solve found no contact")
    hi, lo = s[hit[0] - 1], s[hit[0]]  # hi: shallower than depth, lo: at least as deep
    for _ in range(10):  # each round shrinks the bracket five-fold
        mids = np.linspace(hi, lo, 6)[1:-1]
        vals = min_sdf(mids)
        deep = np.flatnonzero(vals <= -depth)
        k = deep[0] if deep.size else len(mids)
        hi, lo = (mids[k - 1] if k > 0 else hi), (mids[k] if k < len(mids) else lo)
    return tf(R, target + 0.5 * (hi + lo) * u - R @ q_body)


class NoGrasp(RuntimeError):
    pass


PRESS_LIFT_CURL = 0.3  # how much straighter the pressing fingers arrive than they press


def _random_curls(rng, lo, hi) -> np.ndarray:
    return rng.uniform(np.broadcast_to(lo, 5), np.broadcast_to(hi, 5))


PRESS_DIRECTIONS = ("drawn", "scripted")


def press_grasp(rig, betas, rng, grasp, parts_in_body, q_body, m_body, depth, fingers=None,
                direction: str = "drawn") -> Grasp:
    """A press on the body's surface point q (normal m). ``direction`` "drawn": the press direction
    in the hand's frame is drawn (a palm press tilted ~5 degrees off the palm normal, a fingertip
    press anywhere between pad and tip); "scripted": it follows from the hand's shape (flat on the
    palm normal; the middle of the fingertip's pulp directions), as an instructed press is. The
    random stream is the same either way, so the two differ only in the direction."""
    scripted = direction == "scripted"
    for _ in range(12):
        if grasp == "palm_press":
            # the thumb lies out beside the flat hand (extended 0.4-0.6 rad): curled 0-0.2 rad, as it
            # was, its tip sits below the palm, and in 11 of the demo's 12 PVDB palm presses it was the
            # only part that touched the pad
            curls = _random_curls(rng, [-0.6, -0.06, -0.06, -0.06, -0.06], [-0.4, 0.05, 0.05, 0.05, 0.05])
            spread = rng.uniform(0.0, 0.8)
            verts = hold_vertices(rig, betas, curls, spread)[0]
            region = rig.palmar  # a flat hand: palm and finger pads meet the surface together
            # 0.08 rad tilts a 10 cm palm by 8 mm, more than the press depth: which part touches is
            # then the tilt's doing, which nothing in the hand's pose shows
            u = unit(rig.palm_normal + rng.normal(0, 0.08, 3) * (0.0 if scripted else 1.0))
        else:
            drawn = [[1], [1, 2], [1, 2, 3], [0], [2], [1]][rng.integers(0, 6)]  # drawn either way: same rng stream
            pressing = list(fingers) if fingers is not None else drawn
            curls = _random_curls(rng, [0.3, 0.6, 0.6, 0.6, 0.6], [0.6, 0.95, 0.95, 0.95, 0.95])
            curls[pressing] = rng.uniform(0.2, 0.45, len(pressing))
            spread = rng.uniform(0.0, 0.5)
            z = np.zeros((1, 3))
            verts, joints = rig.forward(z, rig.pose_from_curls(curls, spread), betas[None], z)
            verts, joints = verts[0], joints[0]
            u = _fingertip_direction(rig, verts, joints, pressing, rng, scripted)
            if u is None:
                continue
            region = rig.distal[pressing].any(axis=0)
        target = verts[rig.palm_region if grasp == "palm_press" else region].mean(axis=0)
        T = _solve_press(verts, u, target, parts_in_body, q_body, m_body, rng.uniform(-np.pi, np.pi), depth)
        sdf = union_sdf(verts, [(p, T @ Tp) for p, Tp in parts_in_body])
        touching = sdf < 0
        pressed = touching.any() and region[touching].mean() >= 0.6
        if grasp == "palm_press":
            pressed = pressed and bool((touching & rig.palm_region).any())  # a palm press touches with the palm
        if pressed:
            # arrive with the pressing fingers a little straighter (lifted off the surface) and let
            # them settle into the press shape as the load comes on: the shape says when it presses
            if grasp == "palm_press":  # the fingers lift; far away the hand is relaxed, slightly curled
                lifted, open_curls = [1, 2, 3, 4], rng.uniform(0.25, 0.45, 5)
            else:
                lifted, open_curls = pressing, np.clip(curls * rng.uniform(0.1, 0.5), -0.05, None)
            pre = curls.copy()
            pre[lifted] -= PRESS_LIFT_CURL
            return Grasp(curls, spread, open_curls, pre, False, u, T, depth, True)
    raise NoGrasp("no press grasp found")


def _fingertip_direction(rig, verts, joints, pressing, rng, scripted: bool = False):
    """A press direction whose extreme hand vertices are the pressing fingertips' distal pulp.

    A fingertip's surface normals sweep from its pad normal to its distal direction; pressing
    along a direction in between puts the rounded pulp, not the palm or a knuckle, on the surface.
    Drawn among the valid ones, or (scripted) the middle one.
    """
    pad_n = unit(rig.posed_normals(verts)[rig.tip_pads[pressing].any(axis=0)].sum(axis=0))
    distal_dir = unit(sum(unit(joints[4 + 4 * k] - joints[3 + 4 * k]) for k in pressing))
    tips = rig.distal[pressing].any(axis=0)
    valid = []
    for w in np.linspace(0.0, 1.0, 11):
        u = unit((1 - w) * pad_n + w * distal_dir)
        if len(pressing) >= 2:  # tilt so every pressing fingertip reaches the plane together
            ext = np.stack([verts[rig.distal[k]][np.argmax(verts[rig.distal[k]] @ u)] for k in pressing])
            if len(ext) == 2:
                e = unit(ext[1] - ext[0])
                u = unit(u - (u @ e) * e)
            else:
                n = np.linalg.svd(ext - ext.mean(0))[2][-1]
                u = unit(n * np.sign(n @ u))
        h = verts @ u
        margin = h[tips].max() - h[~tips].max()  # how far the tips reach beyond everything else
        if margin > 0.004:
            valid.append(u)
    if not valid:
        return None
    drawn = int(rng.integers(len(valid)))
    return valid[len(valid) // 2] if scripted else valid[drawn]


def pinch_grasp(rig, betas, rng, kind, depth) -> tuple[Grasp, obj.Primitive]:
    n_cand = 24
    all_curls = rng.uniform([0.45, 0.3, 0.5, 0.6, 0.6], [0.8, 0.6, 0.9, 0.95, 0.95], (n_cand, 5))
    spreads = rng.uniform(0.0, 0.3, n_cand)
    z = np.zeros((n_cand, 3))
    all_verts = rig.forward(z, rig.pose_from_curls(all_curls, spreads), np.broadcast_to(betas, (n_cand, 10)), z)[0]
    for curls, spread, verts in zip(all_curls, spreads, all_verts):
        thumb, index = verts[rig.tip_pads[0]], verts[rig.tip_pads[1]]
        d = np.linalg.norm(thumb[:, None] - index[None], axis=-1)
        i, j = np.unravel_index(np.argmin(d), d.shape)
        gap = d[i, j]
        if not 0.02 <= gap <= 0.07:
            continue
        e = unit(index[j] - thumb[i])
        centre = 0.5 * (index[j] + thumb[i])
        a1 = unit(np.cross(e, rig.palm_normal))
        a2 = np.cross(e, a1)
        other = rng.uniform(0.01, 0.022, 2)
        hh = rng.uniform(0.012, 0.03)
        best = None
        for phi in rng.uniform(0, np.pi) + np.arange(4) * np.pi / 4:  # the roll that leaves most room
            axis = np.cos(phi) * a1 + np.sin(phi) * a2
            R = np.stack([e, np.cross(axis, e), axis], 1)
            if kind == "box":
                make = lambda r: obj.make_box((r, other[0], other[1]))  # noqa: E731
            elif kind == "cylinder":
                make = lambda r: obj.make_cylinder(r, hh)  # noqa: E731
            else:
                make = obj.make_sphere
            T = tf(R, centre)
            local = apply_tf(inv_tf(T), verts)
            r = _solve_size(lambda x: make(x).sdf(local).min(), 0.002, gap / 2 + 0.03, depth)  # noqa: B023
            if best is None or r > best[0]:
                best = (r, make, T)
            if kind == "sphere":
                break
        r, make, T = best
        prim = make(r)
        sdf = prim.sdf(apply_tf(inv_tf(T), verts))
        if r < 0.008 or sdf[rig.tip_pads[0]].min() > 0.003 or sdf[rig.tip_pads[1]].min() > 0.003:
            continue
        u, pre = _pinch_approach(rig, betas, curls, spread, prim, T, e, centre - verts[rig.palm_region].mean(axis=0))
        if u is None:
            continue
        open_curls = curls * rng.uniform(0.1, 0.3)
        return Grasp(curls, spread, open_curls, pre, True, u, T, depth, False), prim
    raise NoGrasp("no pinch grasp found")


def _pinch_approach(rig, betas, curls, spread, prim, T, e, outward):
    """Approach direction and pre-shape (thumb and index opened) along which the object comes
    between the fingers and the fingers close on it without cutting into it anywhere."""
    a1 = unit(outward - (outward @ e) * e)
    a2 = np.cross(e, a1)
    angles = np.radians([0, 30, -30, 60, -60, 90, -90])
    dirs = np.cos(angles)[:, None] * a1 + np.sin(angles)[:, None] * a2
    scales = np.array([0.3, 0.5, 0.7])
    pres = np.tile(curls, (len(scales), 1))
    pres[:, [0, 1]] *= scales[:, None]
    w = np.linspace(0.0, 1.0, 5)[:, None, None]
    closing = (pres[None] * (1 - w) + curls[None, None] * w).reshape(-1, 5)  # (5 * scales, 5)
    closing_verts = hold_vertices(rig, betas, closing, spread).reshape(5, len(scales), -1, 3)
    inv = inv_tf(T)
    close_pen = -prim.sdf(apply_tf(inv, closing_verts.reshape(-1, 3))).reshape(5, len(scales), -1).min(axis=(0, 2))
    steps = np.linspace(0.0, 0.12, 25)
    best = (np.inf, None, None)
    for k in range(len(scales)):
        local = apply_tf(inv, closing_verts[0, k])  # hand at the pre-shape; the object slides in along -d
        for d in dirs:
            shift = (inv[:3, :3] @ d)[None, :] * steps[:, None]  # hand backed off along -d == object ahead
            pen = -prim.sdf(local[None] - shift[:, None, :]).min()
            score = max(pen, close_pen[k])
            if score < best[0]:
                best = (score, d, pres[k])
    if best[0] > -prim.sdf(apply_tf(inv, closing_verts[-1, 0])).min() + 0.0025:
        return None, None
    return best[1], best[2]


def wrap_grasp(rig, betas, rng, kind, depth) -> tuple[Grasp, obj.Primitive]:
    for _ in range(12):
        base = rng.uniform(0.5, 0.8)
        curls = np.clip(base + rng.normal(0, 0.05, 5), 0.3, 0.95)
        curls[0] = rng.uniform(0.35, 0.7)
        spread = rng.uniform(0.0, 0.3)
        verts = hold_vertices(rig, betas, curls, spread)[0]
        palm = verts[rig.palm_region].mean(axis=0)
        tilt = Rotation.from_rotvec(rig.palm_normal * rng.uniform(-0.25, 0.25)).as_matrix()
        axis = tilt @ rig.lateral
        x = rig.palm_normal - (rig.palm_normal @ axis) * axis
        x = unit(x)
        R = np.stack([x, np.cross(axis, x), axis], 1)
        hh = rng.uniform(0.05, 0.09)
        ratio = rng.uniform(0.7, 1.0)
        if kind == "box":
            make = lambda r: obj.make_box((r, r * ratio, hh))  # noqa: E731
        elif kind == "cylinder":
            make = lambda r: obj.make_cylinder(r, hh)  # noqa: E731
        else:
            make = obj.make_sphere
        best = None
        for guess in (0.02, 0.025, 0.03, 0.035, 0.045):
            T = tf(R, palm + rig.palm_normal * guess + rig.forward_dir * rng.uniform(0.0, 0.02))
            local = apply_tf(inv_tf(T), verts)
            r = _solve_size(lambda s: make(s).sdf(local).min(), 0.003, 0.08, depth)  # noqa: B023
            sdf = make(r).sdf(local)
            score = int((np.abs(sdf) < 0.004).sum())
            if r >= 0.015 and (best is None or score > best[0]):
                best = (score, r, T)
        if best is None or best[0] < 20:
            continue
        _, r, T = best
        prim = make(r)
        u = unit(T[:3, 3] - palm)
        open_curls = curls * rng.uniform(0.0, 0.2)
        pre = curls * 0.2
        return Grasp(curls, spread, open_curls, pre, True, u, T, depth, False), prim
    raise NoGrasp("no wrap grasp found")

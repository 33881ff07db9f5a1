"""The cameras around a synthetic scene (orbit rigs and head-mounted views) and the JPEG frames each renders:
the hand blanched under load over the object's parts and a procedural table-top background."""
from __future__ import annotations

import numpy as np

from hope_data import mesh_rasterizer as raster
from hope_data.synth import appearance as rnd
from hope_data.synth import objects as obj
from hope_data.synth.grasps import apply_tf, unit
from hope_data.synth.sequence import SynthCamera


RIG_TARGET = np.array([0.0, 0.0, 0.04])  # a fixed rig looks at the table's centre, where objects rest


def place_cameras(rng, n, style, target, hand_dir, width, height, rig_rng=None, fovs=None, K=None) -> list[SynthCamera]:
    """``rig_rng``: the orbit cameras are a fixed rig, drawn from it alone and aimed at RIG_TARGET.
    ``fovs``: each camera's fixed horizontal field of view (degrees) instead of a drawn one.
    ``K``: every camera's fixed intrinsics (3x3 pixels) instead of a centred one of that field of view."""
    cams = []
    orbit_rng = rng if rig_rng is None else rig_rng
    az0 = orbit_rng.uniform(0, 2 * np.pi)
    for c in range(n):
        ego = style == "ego" or (style == "ego+orbit" and c == 0)
        if ego:  # behind and above the hand, looking down at the work (a head-mounted view)
            back = hand_dir.copy()
            back[2] = 0.0
            back = unit(back) if np.linalg.norm(back) > 1e-6 else np.array([1.0, 0, 0])
            eye = target + back * rng.uniform(0.18, 0.3) + np.array([0, 0, rng.uniform(0.3, 0.42)])
            fov = rng.uniform(62, 78)
        else:
            r, aim = orbit_rng, (target if rig_rng is None else RIG_TARGET)
            az = az0 + 2 * np.pi * c / max(n, 1) + r.uniform(-0.3, 0.3)
            el = r.uniform(np.radians(25), np.radians(65))
            dist = r.uniform(0.32, 0.5)
            eye = aim + dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
            fov = r.uniform(45, 60)
        r, aim = (rng, target) if ego or rig_rng is None else (rig_rng, RIG_TARGET)
        w2c = raster.look_at(eye, aim + r.normal(0, 0.01, 3))
        if fovs is not None:  # drawn all the same, so that the other draws do not move
            fov = float(fovs[c])
        intrinsics = raster.intrinsics(width, height, fov) if K is None else np.array(K, np.float64)
        cams.append(SynthCamera(f"cam{c}", intrinsics, w2c, width, height))
    return cams


def _part_colors(prim: obj.Primitive, base: np.ndarray, rng) -> np.ndarray:
    """Per-render-vertex colour: the base colour with a procedural band pattern in the part frame."""
    v, _, _ = prim.render_mesh()
    freq, phase = rng.uniform(20, 60), rng.uniform(0, 2 * np.pi)
    axis = unit(rng.normal(size=3))
    band = 0.85 + 0.15 * np.sign(np.sin(v @ axis * freq + phase))
    if prim.kind == "pad":  # a dark sensor with a faint sensel grid
        band = 0.9 + 0.1 * ((np.floor(v[:, 0] / 0.01) + np.floor(v[:, 1] / 0.01)) % 2)
    return base[None] * band[:, None]


def render_frames(seq_rng, rig_by_hand, hands, part_list, part_poses, cameras, light, skins):
    """JPEG bytes into every camera's ``images`` (one per frame). Parts that never move are drawn
    once per camera and composited under the per-frame hand."""
    meshes = []
    for part in part_list:
        v, f, n = part.prim.render_mesh()
        meshes.append((v, f, n, _part_colors(part.prim, part.color, seq_rng)))
    backgrounds = [rnd.procedural_background(int(seq_rng.integers(2**31)), c.width, c.height) for c in cameras]
    n_frames = part_poses[0].shape[0]
    static = [bool(np.allclose(pose, pose[:1])) for pose in part_poses]

    def part_mesh(indices, t):
        vs, fs, cs, off = [], [], [], 0
        for i in indices:
            v, f, n, c = meshes[i]
            pose = part_poses[i][t]
            vs.append(apply_tf(pose, v)), fs.append(f + off), cs.append(raster.shade(c, n @ pose[:3, :3].T, light))
            off += len(v)
        return np.concatenate(vs), np.concatenate(fs), np.concatenate(cs)

    # Per camera, pre-drawn backgrounds: with the never-moving parts, and with every part at its
    # first pose (used for the frames where nothing has moved yet or everything is back).
    at_rest = np.stack([np.all(np.isclose(pose, pose[:1]), axis=(1, 2)) for pose in part_poses]).all(axis=0)
    never_moving = [i for i, st in enumerate(static) if st]
    moving = [i for i, st in enumerate(static) if not st]

    def base(cam, bg, ids):
        near = np.full(cam.width * cam.height, -np.inf, np.float32)
        if ids:
            sv, sf, sc = part_mesh(ids, 0)
            layer = raster.rasterize_layer(sv, sf, sc, cam.K, cam.world_to_cam, cam.width, cam.height, True)
            bg = raster.composite([layer], cam.width, cam.height, bg, near)
        return bg, near

    bases = [base(cam, bg, never_moving) for cam, bg in zip(cameras, backgrounds)]
    rest_bases = [base(cam, bg, list(range(len(part_list)))) for cam, bg in zip(cameras, backgrounds)] \
        if moving and at_rest.any() else bases
    for t in range(n_frames):
        verts, faces, colors, offset = [], [], [], 0
        for (hand, pressure), rig, skin in zip(hands, rig_by_hand, skins):
            hv = hand.vertices[t]
            spread = pressure[t]
            for _ in range(4):  # blanching reaches past the contact patch (pulp sides, nail bed)
                spread = rig.smooth_op @ spread
            load = pressure[t] + 3.0 * spread
            verts.append(hv), faces.append(rig.outward_faces + offset)
            colors.append(raster.shade(rnd.blanch(skin, load), rig.posed_normals(hv), light))
            offset += len(hv)
        if moving and not at_rest[t]:
            mv, mf, mc = part_mesh(moving, t)
            verts.append(mv), faces.append(mf + offset), colors.append(mc)
        V, Fc, C = np.concatenate(verts), np.concatenate(faces), np.concatenate(colors)
        for cam, (bg, near) in zip(cameras, rest_bases if at_rest[t] else bases):
            layer = raster.rasterize_layer(V, Fc, C, cam.K, cam.world_to_cam, cam.width, cam.height, True)
            img = raster.composite([layer], cam.width, cam.height, bg, near.copy())
            cam.images.append(raster.encode_jpeg(img))

"""The rasteriser against values computed another way (projection by hand, point-in-triangle tests)."""
from __future__ import annotations

import numpy as np

from hope_data import mesh_rasterizer as raster
from hope_data.synth import appearance as rnd


def _camera(width=160, height=120):
    K = raster.intrinsics(width, height, 60.0)
    w2c = raster.look_at([0.0, -0.5, 0.0], [0.0, 0.0, 0.0])  # looking along +y, world z up
    return K, w2c


def test_project_points_matches_pinhole_formula():
    K = np.array([[500.0, 0, 320], [0, 480.0, 240], [0, 0, 1]])
    R = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0.01, -0.02, 0.5]
    p = np.array([[0.03, 0.04, 0.1], [-0.05, 0.02, 0.2]])
    pc = p @ R.T + T[:3, 3]
    expect = np.stack([500 * pc[:, 0] / pc[:, 2] + 320, 480 * pc[:, 1] / pc[:, 2] + 240], 1)
    np.testing.assert_allclose(raster.project_points(p, K, T), expect, rtol=1e-12)


def test_red_vertex_renders_red_at_its_pixel_and_background_elsewhere():
    K, w2c = _camera()
    # a small triangle fan around a centre vertex coloured red; corners grey
    centre = np.array([0.01, 0.0, 0.005])
    ring = centre + 0.01 * np.array([[np.cos(a), 0.0, np.sin(a)] for a in np.linspace(0, 2 * np.pi, 9)[:-1]])
    verts = np.vstack([centre, ring])
    faces = np.array([[0, 1 + i, 1 + (i + 1) % 8] for i in range(8)])
    colors = np.full((9, 3), 0.5)
    colors[0] = [1.0, 0.0, 0.0]
    bg = np.zeros((120, 160, 3), np.uint8)
    bg[..., 2] = 200  # blue background
    img = raster.render_mesh(verts, faces, colors, K, w2c, 160, 120, bg)
    u, v = np.round(raster.project_points(centre[None], K, w2c)[0]).astype(int)
    assert img[v, u, 0] > 230 and img[v, u, 1] < 30 and img[v, u, 2] < 30
    # every pixel whose centre lies outside all projected triangles is exactly the background
    xy = raster.project_points(verts, K, w2c)
    yy, xx = np.mgrid[0:120, 0:160]
    pts = np.stack([xx.ravel(), yy.ravel()], 1).astype(float)
    inside = np.zeros(len(pts), bool)
    for f in faces:
        a, b, c = xy[f]
        d1 = (pts[:, 0] - b[0]) * (a[1] - b[1]) - (a[0] - b[0]) * (pts[:, 1] - b[1])
        d2 = (pts[:, 0] - c[0]) * (b[1] - c[1]) - (b[0] - c[0]) * (pts[:, 1] - c[1])
        d3 = (pts[:, 0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (pts[:, 1] - a[1])
        neg = (d1 < -1e-6) | (d2 < -1e-6) | (d3 < -1e-6)
        pos = (d1 > 1e-6) | (d2 > 1e-6) | (d3 > 1e-6)
        inside |= ~(neg & pos)
    flat = img.reshape(-1, 3)
    assert np.array_equal(flat[~inside], np.broadcast_to(bg.reshape(-1, 3)[0], (int((~inside).sum()), 3)))
    assert inside.sum() > 20 and np.all(flat[inside, 2] < 200)


def test_nearer_triangle_wins_regardless_of_order():
    K, w2c = _camera()
    near = np.array([[-0.05, -0.1, -0.05], [0.05, -0.1, -0.05], [0.0, -0.1, 0.05]])
    far = near + [0.0, 0.2, 0.0]
    verts = np.vstack([far, near])
    colors = np.vstack([np.tile([0.0, 1.0, 0.0], (3, 1)), np.tile([1.0, 0.0, 0.0], (3, 1))])
    for faces in (np.array([[0, 1, 2], [3, 4, 5]]), np.array([[3, 4, 5], [0, 1, 2]])):
        img = raster.render_mesh(verts, faces, colors, K, w2c, 160, 120)
        u, v = np.round(raster.project_points(near.mean(0)[None], K, w2c)[0]).astype(int)
        assert tuple(img[v, u]) == (255, 0, 0)


def test_blanching_makes_loaded_skin_lighter_and_paler():
    skin = np.tile(rnd.SKIN_TONES_RGB[2], (3, 1))
    out = rnd.blanch(skin, np.array([0.0, 5.0, 30.0]))
    lum = out @ np.array([0.299, 0.587, 0.114])
    assert lum[0] < lum[1] < lum[2]
    np.testing.assert_allclose(out[0], skin[0])
    # towards the pale target: the red-blue gap (ruddiness) shrinks relative to brightness
    assert (out[2, 0] - out[2, 2]) / lum[2] < (out[0, 0] - out[0, 2]) / lum[0]


def test_background_is_deterministic_and_textured():
    a = rnd.procedural_background(3, 64, 48)
    assert np.array_equal(a, rnd.procedural_background(3, 64, 48))
    assert not np.array_equal(a, rnd.procedural_background(4, 64, 48))
    assert a.std() > 5

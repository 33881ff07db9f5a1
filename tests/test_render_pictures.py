"""Label pictures: contact vertices land in their colour at their independently projected pixels
(and are hidden from the opposite view), overlays blend as stated, forces match trimesh areas,
and `hope-convert render` writes its pictures for a converted store."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from hope_data import geometry
from hope_data import render as R


def project(points, K, world_to_cam):
    """Pinhole projection written out here: pixel (row, col) of each point."""
    pc = points @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    u = K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2]
    v = K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]
    return np.round(v).astype(int), np.round(u).astype(int)


def interior(mask, faces):
    """Vertices of the mask whose every neighbour is in the mask (their pixels are pure mask colour)."""
    bad = np.zeros(len(mask), bool)
    for a, b in ((0, 1), (1, 2), (2, 0)):
        bad[faces[:, a][~mask[faces[:, b]]]] = True
    return mask & ~bad


@pytest.fixture(scope="module")
def template(mano_dir):
    return R.template_mesh(mano_dir)


def palm_patch(verts, faces, radius=0.035):
    palmar = geometry.palmar_vertex_mask(verts, faces)
    centre = verts[palmar].mean(0)
    seed = np.flatnonzero(palmar)[np.argmin(np.linalg.norm(verts[palmar] - centre, axis=1))]
    return palmar & (np.linalg.norm(verts - verts[seed], axis=1) < radius)


def test_contact_vertices_appear_in_their_colour(template):
    verts, faces, joints = template
    contact = palm_patch(verts, faces)
    inner = interior(contact, faces)
    assert inner.sum() >= 10
    colours = R.contact_colors(contact)
    palmar_view, dorsal_view = R.template_views(verts, faces, joints, size=320)
    want = np.round(R.CONTACT_RGB * 255).astype(int)
    other = np.round(R.NO_CONTACT_RGB * 255).astype(int)

    img = R.render_colored_mesh(verts, faces, colours, palmar_view, shade=False).astype(int)
    rows, cols = project(verts[inner], palmar_view.K, palmar_view.world_to_cam)
    hit = (np.abs(img[rows, cols] - want) <= 1).all(1)
    assert hit.mean() >= 0.95
    # shaded: still the contact hue (red dominant) at those pixels
    shaded = R.render_colored_mesh(verts, faces, colours, palmar_view).astype(int)
    px = shaded[rows, cols]
    assert ((px[:, 0] > 2 * px[:, 1]) & (px[:, 0] > 2 * px[:, 2])).mean() >= 0.95

    # from the back the palm patch is hidden behind the dorsal skin
    back = R.render_colored_mesh(verts, faces, colours, dorsal_view, shade=False).astype(int)
    rows, cols = project(verts[inner], dorsal_view.K, dorsal_view.world_to_cam)
    assert (np.abs(back[rows, cols] - other) <= 1).all(1).mean() >= 0.95
    red = lambda im: int((np.abs(im.reshape(-1, 3) - want) <= 1).all(1).sum())  # noqa: E731
    assert red(back) < 0.05 * red(img)  # at most the patch's rim shows at the silhouette


def test_pressure_and_coverage_colours():
    c = R.pressure_colors(np.array([0.0, 5.0, 10.0, 20.0]), vmax=10.0, valid=np.array([True, True, True, False]))
    assert np.allclose(c[3], R.UNLABELLED_RGB)
    darkness = (1 - c[:3]).sum(1)
    assert darkness[0] < darkness[1] < darkness[2]  # YlOrRd darkens with load
    f = R.fraction_colors(np.array([0.0, 0.5, 1.0]))
    assert np.allclose(f[0], R.UNLABELLED_RGB) and not np.allclose(f[1], f[2])


def test_overlay_projects_contact_colour(template):
    verts, faces, joints = template
    contact = palm_patch(verts, faces)
    inner = interior(contact, faces)
    # put the flat hand 0.4 m in front of a camera, palm towards it
    normal = geometry.estimate_palm_normal(verts, faces)
    cam_view = R.template_views(verts, faces, joints, size=200)[0]
    verts_cam = verts @ cam_view.world_to_cam[:3, :3].T + cam_view.world_to_cam[:3, 3]
    assert (normal @ cam_view.world_to_cam[:3, :3].T)[2] < 0  # palm faces the camera
    K = np.array([[300.0, 0, 120], [0, 300.0, 90], [0, 0, 1]])
    verts_cam = verts_cam - verts_cam.mean(0) + [0, 0, 0.4]
    frame = np.full((180, 240, 3), 40, np.uint8)
    colours = R.contact_colors(contact)
    full = R.overlay_mesh(frame, verts_cam, faces, colours, K, alpha=1.0, shade=False).astype(int)
    rows, cols = project(verts_cam[inner], K, np.eye(4))
    want = np.round(R.CONTACT_RGB * 255).astype(int)
    assert (np.abs(full[rows, cols] - want) <= 1).all(1).mean() >= 0.95
    half = R.overlay_mesh(frame, verts_cam, faces, colours, K, alpha=0.5, shade=False).astype(int)
    assert (np.abs(half[rows, cols] - (0.5 * R.CONTACT_RGB * 255 + 0.5 * 40)) <= 1.01).all(1).mean() >= 0.95
    assert (full[0, 0] == 40).all()  # background untouched away from the hand


def test_frame_forces_match_trimesh_areas(template):
    verts, faces, _ = template
    rng = np.random.default_rng(0)
    posed = np.stack([verts, verts * 1.1])
    pressure = rng.uniform(0, 5, (2, 778))
    forces = R.frame_forces(pressure, posed, faces, "kPa")
    for i in range(2):
        mesh = trimesh.Trimesh(posed[i], faces, process=False)
        areas = np.zeros(778)
        np.add.at(areas, faces.ravel(), np.repeat(mesh.area_faces / 3.0, 3))
        assert forces[i] == pytest.approx((pressure[i] * areas).sum() * 1000.0, rel=1e-9)
    uniform = R.frame_forces(np.full((1, 778), 2.0), posed[:1], faces, "relative")
    assert uniform[0] == pytest.approx(2.0 * trimesh.Trimesh(verts, faces, process=False).area, rel=1e-9)


def test_render_command_on_a_converted_store(tmp_path, mano_dir, capsys):
    from converters.dexycb import DexYCBConverter
    from hope_data.cli import main
    from hope_data.convert import run_conversion
    from hope_data.synth.world import make_sequence
    from hope_data.synth.writers import dexycb as writer

    seq = make_sequence("box", "wrap", 6, 0, mano_dir, num_cameras=1, width=96, height=72)
    writer.write(tmp_path / "raw", [seq], mano_dir=mano_dir)
    run_conversion(DexYCBConverter(tmp_path / "raw", mano_dir), tmp_path / "store", progress=False)
    out = tmp_path / "pictures"
    main(["render", str(tmp_path / "store"), "--track", "0", "--out", str(out), "--mano-dir", str(mano_dir)])
    names = sorted(p.name for p in out.glob("*.png"))
    assert names == ["dexycb_coverage.png", "dexycb_track0000_contact_count.png", "dexycb_track0000_labels.png",
                     "dexycb_track0000_overlay.png"]
    assert all((out / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for n in names)
    with pytest.raises(SystemExit) as exc:
        main(["render", str(tmp_path / "store"), "--track", "7", "--out", str(out), "--mano-dir", str(mano_dir)])
    assert exc.value.code == 1 and "--track 7" in capsys.readouterr().err

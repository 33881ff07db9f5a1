"""Label pictures: contact vertices land in their colour at their independently projected pixels
(and are hidden from the opposite view), overlays blend as stated, forces match trimesh areas,
and `hope-convert render` writes its pictures for a converted store."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from hope_data import geometry
from hope_data import pictures as R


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


def template_palmar(verts, faces, joints):
    """Palmar vertices of the right template, from its wrist, index and little MCP joints (mano.palm_side's rule)."""
    return geometry.palmar_vertex_mask(verts, faces, geometry.palm_normal_from_joints(joints[0], joints[5], joints[17]))


def palm_patch(verts, faces, joints, radius=0.035):
    palmar = template_palmar(verts, faces, joints)
    centre = verts[palmar].mean(0)
    seed = np.flatnonzero(palmar)[np.argmin(np.linalg.norm(verts[palmar] - centre, axis=1))]
    return palmar & (np.linalg.norm(verts - verts[seed], axis=1) < radius)


def test_contact_vertices_appear_in_their_colour(template):
    verts, faces, joints = template
    contact = palm_patch(verts, faces, joints)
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
    contact = palm_patch(verts, faces, joints)
    inner = interior(contact, faces)
    # put the flat hand 0.4 m in front of a camera, palm towards it
    normal = geometry.palm_normal_from_joints(joints[0], joints[5], joints[17])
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
    from converters.dexycb.convert import DexYCBConverter
    from converters.cli import main
    from converters.conversion import run_conversion
    from hope_data.synth.world import make_sequence
    from converters.dexycb import synth as writer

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


# ------------------------------------------------------------------------------------------------
# a store built by hand: the flat hand 0.4 m in front of a camera, palm towards it, touching with a
# known palm patch on frames 3-5 (5 kPa where pressure is labelled), MANO missing on frame 6

ATTRS = dict(source="synthetic", source_release="test", pressure_unit="kPa",
             contact_rule={"kind": "force", "threshold": 1.0, "unit": "kPa"}, mano_origin="ground_truth",
             image_mode="full", licence={"name": "test licence", "redistribution": "allowed"},
             converter={"name": "test", "version": "0", "arguments": {}})
N_FRAMES, TOUCH, NO_MANO = 8, slice(3, 6), 6
K_TEST = np.array([[300.0, 0, 120], [0, 300.0, 90], [0, 0, 1]])


def labelled_store(out, mano_dir, *, pressure: bool, zero_k: bool = False, no_mano: bool = False):
    import cv2

    from hope_data.mano import load_mano_arrays, rest_wrist_joint, transform_mano_to_frame
    from hope_data.store import StoreWriter, Track

    verts, faces, joints = R.template_mesh(mano_dir)
    patch = palm_patch(verts, faces, joints)
    view = R.template_views(verts, faces, joints, size=200)[0]
    rot, t = view.world_to_cam[:3, :3], view.world_to_cam[:3, 3]
    t = t + np.array([0.0, 0.0, 0.4]) - (verts @ rot.T + t).mean(0)
    wrist = rest_wrist_joint(load_mano_arrays(mano_dir, "right"), np.zeros((1, 10)))
    go, transl = transform_mano_to_frame(np.zeros((1, 3)), np.zeros((1, 3)), rot[None], t[None], wrist)
    f = Track.empty_labels(N_FRAMES)
    f["mano_valid"][:] = not no_mano
    f["mano_valid"][NO_MANO] = False
    f["mano_global_orient"][:] = go
    f["mano_transl"][:] = transl
    f["contact_valid"][:] = True
    f["contact"][TOUCH] = patch
    if pressure:
        palmar = template_palmar(verts, faces, joints)
        f["pressure_valid"][:] = palmar
        f["pressure"][TOUCH] = np.where(patch & palmar, 5.0, 0.0)
    f["camera_K"][:] = 0.0 if zero_k else K_TEST
    f["timestamp_ns"][:] = np.arange(N_FRAMES) * 33_333_333
    f["source_frame"][:] = np.arange(N_FRAMES)
    jpeg = cv2.imencode(".jpg", np.full((180, 240, 3), 40, np.uint8))[1].tobytes()
    w = StoreWriter(out, dict(ATTRS), chunk_frames=16)
    w.add_track(Track("hand0", "test", "right", "cam0", "seq0", f, [jpeg] * N_FRAMES, {}))
    w.mark_unit_done("seq0", 1)
    w.publish()


def test_overlay_outline_is_the_silhouette(template):
    verts, faces, joints = template
    view = R.template_views(verts, faces, joints, size=200)[0]
    verts_cam = verts @ view.world_to_cam[:3, :3].T + view.world_to_cam[:3, 3]
    verts_cam = verts_cam - verts_cam.mean(0) + [0, 0, 0.4]
    frame = np.full((180, 240, 3), 40, np.uint8)
    colours = R.contact_colors(np.zeros(778, bool))
    plain = R.overlay_mesh(frame, verts_cam, faces, colours, K_TEST, alpha=1.0, shade=False, outline=None)
    covered = (plain != 40).any(2).astype(np.uint8)
    import cv2

    rim = covered.astype(bool) & ~cv2.erode(covered, np.ones((3, 3), np.uint8), borderValue=0).astype(bool)
    drawn = R.overlay_mesh(frame, verts_cam, faces, colours, K_TEST)
    is_outline = (drawn == np.array(R.OUTLINE_RGB)).all(2)
    assert rim.sum() > 50 and np.array_equal(is_outline, rim)
    # inside the rim the default alpha lets the frame show through: 0.45 colour + 0.55 frame
    inner = covered.astype(bool) & ~rim
    expect = R.OVERLAY_ALPHA * R.NO_CONTACT_RGB * 255 + (1 - R.OVERLAY_ALPHA) * 40
    flat = R.overlay_mesh(frame, verts_cam, faces, colours, K_TEST, shade=False, outline=None)
    assert (np.abs(flat[inner] - expect) <= 1.01).all() and R.OVERLAY_ALPHA < 0.5


def test_contact_panels_carry_a_legend_of_their_colours(template, tmp_path):
    import cv2

    verts, faces, joints = template
    row = {"name": "gt", "contact": palm_patch(verts, faces, joints), "contact_valid": np.ones(778, bool)}
    path = R.label_figure(tmp_path / "l.png", verts, faces, [row], joints=joints)
    img = cv2.imread(str(path))[:, :, ::-1].astype(int)
    for name, rgb in R.CONTACT_LEGEND:  # unshaded swatches: the mesh's shaded pixels never equal them
        swatch = (np.abs(img - np.round(np.asarray(rgb) * 255)) <= 1).all(2).sum()
        assert swatch >= 60, name


@pytest.mark.parametrize("pressure", [True, False])
def test_video_shows_every_frame_its_labels_and_a_moving_cursor(tmp_path, mano_dir, pressure):
    import cv2

    labelled_store(tmp_path / "store", mano_dir, pressure=pressure)
    notes: list[str] = []
    written = R.render_track(tmp_path / "store", 0, tmp_path / "pics", mano_dir=mano_dir, video=True, notes=notes)
    video = [p for p in written if p.suffix == ".mp4"]
    assert [p.name for p in video] == ["synthetic_track0000.mp4"]
    cap = cv2.VideoCapture(str(video[0]))
    frames = []
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        frames.append(bgr[:, :, ::-1].astype(int))
    assert len(frames) == N_FRAMES
    panel = 320
    red = lambda im: ((im[..., 0] > 120) & (im[..., 1] < 90) & (im[..., 2] < 110)).sum()  # noqa: E731
    mesh_red = [red(f[:panel, -2 * panel:-panel]) for f in frames]  # the palmar template view
    touching = np.zeros(N_FRAMES, bool)
    touching[TOUCH] = True
    assert min(mesh_red[i] for i in np.flatnonzero(touching)) > 200
    assert max(mesh_red[i] for i in np.flatnonzero(~touching)) < 20
    # the cursor (a red line across the curve's axes, taller than any red of the colour key) moves right frame by frame
    cursor = [np.median(np.flatnonzero(((f[panel:, :, 0] > 180) & (f[panel:, :, 1] < 80)).sum(0) > 100)) for f in frames]
    assert all(b > a for a, b in zip(cursor, cursor[1:]))
    # frame 6 has no MANO: the image alone, and the notes say so
    assert any("1 of 8 frames have no MANO" in n for n in notes)
    assert any("contact only" in n for n in notes) == (not pressure)
    names = sorted(p.name for p in written if p.suffix == ".png")
    assert names == sorted(["synthetic_coverage.png", "synthetic_track0000_labels.png", "synthetic_track0000_overlay.png",
                            "synthetic_track0000_force.png" if pressure else "synthetic_track0000_contact_count.png"])


@pytest.mark.attack("render a track whose overlay cannot be drawn (no MANO anywhere, or camera_K unknown)",
                    "the other pictures are written, no overlay file, and a note says why")
@pytest.mark.parametrize("case, reason", [
    ("no_mano", "overlay skipped: no frame of track 0 has MANO parameters (mano_valid is false everywhere)"),
    ("zero_k", "overlay skipped: camera_K of track 0 is unknown (stored as zeros, e.g. ARCTIC's cropped images)"),
])
def test_render_says_why_it_skips_the_overlay(tmp_path, mano_dir, capsys, case, reason):
    from converters.cli import main

    labelled_store(tmp_path / "store", mano_dir, pressure=False, zero_k=case == "zero_k", no_mano=case == "no_mano")
    main(["render", str(tmp_path / "store"), "--out", str(tmp_path / "pics"), "--mano-dir", str(mano_dir)])
    err = capsys.readouterr().err
    assert f"note: {reason}" in err.splitlines()
    assert not list((tmp_path / "pics").glob("*overlay*")) and (tmp_path / "pics" / "synthetic_track0000_labels.png").is_file()


def test_track_listing_counts_labels_and_hides_pressure_of_contact_only_stores(tmp_path, mano_dir):
    from hope_data.store import open_store
    from hope_data.tracks_listing import track_rows, tracks_text

    labelled_store(tmp_path / "p", mano_dir, pressure=True)
    labelled_store(tmp_path / "c", mano_dir, pressure=False)
    (row,) = track_rows(open_store(tmp_path / "p"))
    assert (row.frames, row.frames_with_mano, row.frames_with_contact, row.peak_pressure) == (8, 7, 3, 5.0)
    text = tracks_text(tmp_path / "p").splitlines()
    assert "peak pressure (kPa)" in text[1]
    assert text[2].split() == ["0", "test", "right", "cam0", "8", "7", "3", "5", "hand0"]
    contact_only = tracks_text(tmp_path / "c")
    assert "pressure" not in contact_only.splitlines()[1] and "contact labels only" in contact_only.splitlines()[0]
    assert contact_only.splitlines()[2].split() == ["0", "test", "right", "cam0", "8", "7", "3", "hand0"]
    assert tracks_text(tmp_path / "c", split="train").splitlines()[0].startswith(f"{tmp_path / 'c'}: 0 tracks in split train")


def test_rerun_recording_holds_the_frames_mesh_and_curve(tmp_path, mano_dir):
    pytest.importorskip("rerun")
    from rerun.chunk import RrdReader

    labelled_store(tmp_path / "store", mano_dir, pressure=True)
    path = R.render_track(tmp_path / "store", 0, tmp_path / "pics", mano_dir=mano_dir, rerun=True)[-1]
    assert path.name == "synthetic_track0000.rrd"
    rows: dict[str, list] = {}
    for chunk in RrdReader(path).stream():
        if not chunk.is_static:
            rows.setdefault(chunk.entity_path, []).append(chunk.to_record_batch().to_pydict())
    frames = lambda entity, column: sorted(f for b in rows[entity] if column in b for f in b["frame"])  # noqa: E731
    every = list(range(N_FRAMES))
    assert frames("/scene/camera/image", "EncodedImage:blob") == every
    assert frames("/scene/hand", "Mesh3D:vertex_positions") == [i for i in every if i != NO_MANO]
    curve = {f: v[0] for b in rows["/curve"] for f, v in zip(b["frame"], b["Scalars:scalars"])}
    # the curve is the normal force: 5 kPa on the touching palmar vertices x their areas on the posed mesh
    t = R.load_track(tmp_path / "store", 0, mano_dir)
    areas = geometry.vertex_areas(t.posed[4], t.faces)
    expect = 5.0 * 1000.0 * areas[t.frames["pressure"][4] > 0].sum()
    assert sorted(curve) == [i for i in every if i != NO_MANO]
    assert curve[4] == pytest.approx(expect, rel=1e-5) and curve[0] == 0.0


@pytest.mark.attack("render --rerun without the optional Rerun SDK installed",
                    "one line naming the extra to install, exit 1, nothing written")
def test_rerun_without_the_sdk_says_what_to_install(tmp_path, mano_dir, monkeypatch, capsys):
    import sys

    from converters.cli import main

    labelled_store(tmp_path / "store", mano_dir, pressure=False)
    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun now raises ImportError
    with pytest.raises(SystemExit) as exc:
        main(["render", str(tmp_path / "store"), "--out", str(tmp_path / "pics"), "--mano-dir", str(mano_dir), "--rerun"])
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error")]
    assert exc.value.code == 1 and err == ["error: --rerun needs the optional Rerun SDK: pip install "
                                           "'hope-toolkit[viewer]' (or pip install rerun-sdk)"]
    assert not (tmp_path / "pics").exists()  # refused before anything was written


def test_force_axis_starts_at_zero():
    """Flat noise (1.564-1.585 N) stays a flat line near the top of an axis from zero, not a curve."""
    from matplotlib.figure import Figure

    ax = Figure().subplots()
    R._from_zero(ax, np.array([1.564, 1.585, 1.57, np.nan]))
    assert ax.get_ylim() == pytest.approx((0.0, 1.585 * 1.08))
    R._from_zero(ax, np.full(4, np.nan))  # nothing finite: a unit axis
    assert ax.get_ylim() == (0.0, 1.0)


def test_far_side_shows_the_side_the_camera_does_not_see(template):
    """A red patch on the palm, the palm turned away from the camera: hidden in the frame's overlay, seen in the
    far-side view at the mirrored column."""
    verts, faces, joints = template
    patch = interior(palm_patch(verts, faces, joints), faces)
    normal = geometry.palm_normal_from_joints(joints[0], joints[5], joints[17])
    # the palm faces +z (away from a camera at the origin looking along +z), the hand 0.4 m in front
    rot, _ = Rotation.align_vectors([[0, 0, 1.0]], [normal])
    cam = (verts - verts.mean(0)) @ rot.as_matrix().T + [0, 0, 0.4]
    K = np.array([[300.0, 0, 120], [0, 300.0, 90], [0, 0, 1]])
    colours = R.contact_colors(patch)
    front = R.overlay_mesh(np.full((180, 240, 3), 40, np.uint8), cam, faces, colours, K, alpha=1.0, shade=False,
                           outline=None)
    back = R.far_side(cam, faces, colours, K, 240, 180)

    def red(img):
        img = img.astype(int)
        return (img[..., 0] > 150) & (img[..., 1] < 90) & (img[..., 2] < 90)
    assert red(front).sum() == 0 and red(back).sum() > 200
    uv = cam[patch] @ K.T
    col = (uv[:, 0] / uv[:, 2]).mean()
    assert abs(np.flatnonzero(red(back).any(0)).mean() - (239 - col)) < 12  # turned about the vertical axis

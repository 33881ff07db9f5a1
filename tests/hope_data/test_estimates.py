"""Estimate importers: each format round-trips a known camera-frame pose to 1e-5."""
from __future__ import annotations

import re

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from hope_data.hand_estimates import load_estimates
from hope_data.hand_estimates.hamer import cam_crop_to_full
from hope_data.errors import HopeError
from hope_data.synth import estimates_writer as w

K_REAL = np.array([[1400.0, 0, 941.3], [0, 1395.0, 552.7], [0, 0, 1]])


def known_hand(side: str, n: int = 6, seed: int = 0) -> w.CameraHand:
    rng = np.random.default_rng(seed)
    return w.CameraHand(side=side, global_orient=rng.normal(0, 0.8, (n, 3)), hand_pose=rng.normal(0, 0.3, (n, 45)),
                        betas=np.repeat(rng.normal(0, 0.5, (1, 10)), n, 0),
                        transl=np.c_[rng.normal(0, 0.05, (n, 2)), rng.uniform(0.4, 0.7, n)], present=np.ones(n, bool))


def same_rotations(a, b):
    return np.allclose(Rotation.from_rotvec(a.reshape(-1, 3)).as_matrix(), Rotation.from_rotvec(b.reshape(-1, 3)).as_matrix(),
                       atol=1e-5)


def check_roundtrip(est, h, valid):
    assert np.array_equal(est.valid, valid)
    v = valid
    assert same_rotations(est.global_orient[v], h.global_orient[v])
    assert same_rotations(est.hand_pose[v], h.hand_pose[v])
    assert np.allclose(est.betas[v], h.betas[v], atol=1e-5)
    assert np.allclose(est.transl[v], h.transl[v], atol=1e-5)
    assert np.all(est.global_orient[~v] == 0)


@pytest.mark.parametrize("side", ["right", "left"])
def test_hope_npz_roundtrip_and_flags(tmp_path, side):
    h = known_hand(side)
    p = w.write_hope(tmp_path / "e.npz", h, missing=(2,), nan_frames=(4,))
    est = load_estimates(p, "hope", side=side, num_frames=6)
    valid = np.array([1, 1, 0, 1, 0, 1], bool)
    check_roundtrip(est, h, valid)
    assert est.left_model == "fixed"  # reconstructors' betas: the left model with the shapedirs fix
    assert any("NaN" in n and "4" in n for n in est.notes)
    with pytest.raises(HopeError, match="'side' is"):
        load_estimates(p, "hope", side="left" if side == "right" else "right")
    with pytest.raises(HopeError, match="cover 6 frames, the video has 9"):
        load_estimates(p, "hope", num_frames=9)


@pytest.mark.parametrize("side", ["right", "left"])
@pytest.mark.parametrize("fmt", ["hamer", "wilor"])
def test_hamer_wilor_roundtrip(tmp_path, mano_dir, side, fmt):
    from hope_data.mano import load_mano_arrays, rest_wrist_joint

    h = known_hand(side)
    p = w.write_hamer(tmp_path / "e.npz", h, K_REAL, (1920, 1080), mano_dir, missing=(1,), other_hand=True)
    est = load_estimates(p, fmt, side=side, num_frames=6)
    assert est.source == fmt and est.side == side and est.left_model == "fixed"
    f = 5000 / 256 * 1920
    assert np.allclose(est.camera_K, [[f, 0, 960], [0, f, 540], [0, 0, 1]])
    # left: the file holds mirrored-right matrices; independently, M R M (M = diag(-1,1,1)) is the left rotation
    raw = np.load(p)
    row = np.flatnonzero((raw["frame"] == 0) & (raw["is_right"] == (side == "right")))[0]
    M = np.diag([-1.0, 1, 1]) if side == "left" else np.eye(3)
    expect = M @ raw["global_orient"][row, 0] @ M
    assert np.allclose(Rotation.from_rotvec(est.global_orient[0]).as_matrix(), expect, atol=1e-6)
    # the full-image translation puts the MANO origin where the crop camera puts it:
    # u = box_cx + tx_crop * box_size * s / 2 (tx un-mirrored for left crops)
    s, tx, ty = raw["pred_cam"][row]
    tx = tx if side == "right" else -tx
    uvw = np.array([[f, 0, 960], [0, f, 540], [0, 0, 1]]) @ est.transl[0]
    assert np.allclose(uvw[:2] / uvw[2], raw["box_center"][row] + np.array([tx, ty]) * raw["box_size"][row] * s / 2)
    # re-expressed for the real camera, the known pose comes back
    back = est.in_camera(K_REAL, rest_wrist_joint(load_mano_arrays(mano_dir, side, left_model="fixed"), est.betas))
    check_roundtrip(back, h, np.array([1, 0, 1, 1, 1, 1], bool))


def test_hamer_cam_t_and_sides_checked(tmp_path, mano_dir):
    h = known_hand("left")
    p = w.write_hamer(tmp_path / "a.npz", h, K_REAL, (1920, 1080), mano_dir, presaved_flip=True)
    est = load_estimates(p, "hamer", side="left", num_frames=6)
    assert any("already un-mirrored" in n for n in est.notes)
    d = dict(np.load(p))
    d["cam_t"] = d["cam_t"] + 0.1
    np.savez(tmp_path / "b.npz", **d)
    with pytest.raises(HopeError, match="'cam_t' row [0-9]+ disagrees"):
        load_estimates(tmp_path / "b.npz", "hamer", side="left")
    p2 = w.write_hamer(tmp_path / "c.npz", h, K_REAL, (1920, 1080), mano_dir, other_hand=True)
    with pytest.raises(HopeError, match="both hands"):
        load_estimates(p2, "hamer")
    with pytest.raises(HopeError, match="reaches frame 5, the video has 4"):
        load_estimates(p2, "hamer", side="left", num_frames=4)
    d = dict(np.load(p2))
    d["hand_pose"] = d["hand_pose"] * 1.1
    np.savez(tmp_path / "d.npz", **d)
    with pytest.raises(HopeError, match="not rotations"):
        load_estimates(tmp_path / "d.npz", "hamer", side="left")


@pytest.mark.parametrize("side", ["right", "left"])
def test_hawor_world_result_to_camera(tmp_path, mano_dir, side, monkeypatch):
    """Posing MANO in the SLAM world and moving vertices by the inverse camera pose equals posing in camera,
    with the fixed left model HaWoR fits (run_mano_left(fix_shapedirs=True)); the as-released one would not."""
    from hope_data.hand_estimates import hawor
    from hope_data.mano import get_layer, load_mano_arrays, rest_wrist_joint

    h = known_hand(side, n=8)
    folder = w.write_hawor(tmp_path / "v", h, K_REAL, (1920, 1080), mano_dir, missing=(3,), nan_frames=(6,))
    est = load_estimates(folder, "hawor", side=side, num_frames=8, mano_dir=mano_dir)
    valid = np.array([1, 1, 1, 0, 1, 1, 0, 1], bool)
    assert np.array_equal(est.valid, valid)
    # independent route: world-space vertices from the file, moved with the SLAM trajectory
    from hope_data.safe_pickle import restricted_joblib_load

    trans, rot, pose, betas, _ = restricted_joblib_load(folder / "world_space_res.pth", allow_torch_tensors=True)
    hi = 0 if side == "left" else 1
    slam = np.load(next((folder / "SLAM").glob("*.npz")))
    Rc2w = Rotation.from_quat(slam["traj"][:, 3:]).as_matrix()
    tc2w = slam["traj"][:, :3] * slam["scale"]
    layer = get_layer(mano_dir, side, left_model="fixed")
    v = np.flatnonzero(valid)
    pose_cam = lambda e: layer(*(torch.tensor(getattr(e, k)[v]) for k in  # noqa: E731
                                 ("global_orient", "hand_pose", "betas", "transl"))).vertices.numpy()
    with torch.no_grad():
        vw = layer(rot[hi][v].double(), pose[hi][v].double(), betas[hi][v].double(), trans[hi][v].double()).vertices.numpy()
        vc = pose_cam(est)
    expect = np.einsum("nji,nvj->nvi", Rc2w[v], vw - tc2w[v][:, None])
    assert np.abs(vc - expect).max() < 1e-5 and est.left_model == "fixed"
    if side == "left":  # the wrist of the as-released left model is millimetres off: so is the moved hand
        monkeypatch.setattr(hawor, "LEFT_MODEL", "as-released")
        with torch.no_grad():
            off = pose_cam(load_estimates(folder, "hawor", side=side, num_frames=8, mano_dir=mano_dir))
        assert np.abs(off - expect).max() > 5e-5  # 0.16 mm here, against 1e-5 for the right model
        monkeypatch.undo()
    # and the known camera-frame pose comes back once re-expressed for the real camera
    back = est.in_camera(K_REAL, rest_wrist_joint(load_mano_arrays(mano_dir, side, left_model="fixed"), est.betas))
    assert np.allclose(back.transl[v], h.transl[v], atol=1e-5)
    assert same_rotations(back.global_orient[v], h.global_orient[v])
    # without the SLAM file the camera-space chunks give the same pose on observed frames
    for f in (folder / "SLAM").glob("*.npz"):
        f.unlink()
    chunks = load_estimates(folder, "hawor", side=side, num_frames=8).in_camera(
        K_REAL, rest_wrist_joint(load_mano_arrays(mano_dir, side, left_model="fixed"), h.betas))
    ok = valid & chunks.valid
    assert np.allclose(chunks.transl[ok], h.transl[ok], atol=1e-5)
    with pytest.raises(HopeError, match="the video has 9"):
        load_estimates(folder, "hawor", side=side, num_frames=9)


@pytest.mark.parametrize("where", ["img_focal", "est_focal.txt"])
@pytest.mark.parametrize("value", [float("nan"), 0.0, -600.0])
def test_hawor_bad_focal_is_refused(tmp_path, mano_dir, where, value):
    """A NaN, zero or negative focal would turn every translation into NaN or flip it: refused, naming the source."""
    folder = w.write_hawor(tmp_path / "v", known_hand("right"), K_REAL, (1920, 1080), mano_dir)
    npz = next((folder / "SLAM").glob("*.npz"))
    with np.load(npz, allow_pickle=False) as z:
        slam = {k: z[k] for k in z.files}
    if where == "img_focal":
        slam["img_focal"] = np.float64(value)
    else:
        slam.pop("img_focal", None)
        (folder / "est_focal.txt").write_text(f"{value}\n")
    np.savez(npz, **slam)
    with pytest.raises(HopeError, match=rf"{re.escape(where)}.* is {re.escape(str(value))}, expected a positive focal"):
        load_estimates(folder, "hawor", side="right", num_frames=6, mano_dir=mano_dir)


def test_hawor_refuses_foreign_classes(tmp_path):
    import joblib

    class Sneaky:
        def __reduce__(self):
            return (print, ("pwned",))

    (tmp_path / "SLAM").mkdir()
    np.savez(tmp_path / "SLAM" / "hawor_slam_w_scale_0_1.npz", traj=np.zeros((2, 7)), scale=1.0)
    joblib.dump([Sneaky()], tmp_path / "world_space_res.pth")
    with pytest.raises(HopeError, match="builtins.print"):
        load_estimates(tmp_path, "hawor", side="right")


def test_crop_to_full_matches_formula():
    cam = cam_crop_to_full(np.array([[0.8, 0.1, -0.05]]), np.array([[1200.0, 400.0]]), np.array([300.0]),
                           np.array([[1920.0, 1080.0]]), np.array([37500.0]))[0]
    bs = 300 * 0.8
    assert np.allclose(cam, [0.1 + 2 * 240 / bs, -0.05 + 2 * -140 / bs, 2 * 37500 / bs])


# ---------------------------------------------------------------- hostile estimate files (issue 16)

def _slam(folder, n=2):
    (folder / "SLAM").mkdir(parents=True, exist_ok=True)
    np.savez(folder / "SLAM" / f"hawor_slam_w_scale_0_{n - 1}.npz", traj=np.c_[np.zeros((n, 6)), np.ones(n)], scale=1.0)


@pytest.mark.attack("HaWoR world_space_res.pth calling numpy.memmap(mode='w+') to write a file next to it",
                    "HopeError naming world_space_res.pth and numpy.memmap; no file created")
def test_hawor_memmap_write_is_refused(tmp_path, mano_dir):
    target = tmp_path / "sitecustomize.py"
    mm = (b"cnumpy\nmemmap\n(X" + len(str(target)).to_bytes(4, "little") + str(target).encode()
          + b"X\x05\x00\x00\x00uint8X\x02\x00\x00\x00w+K\x00K\x08\x85tR")
    _slam(tmp_path)
    (tmp_path / "world_space_res.pth").write_bytes(b"\x80\x02]" + mm + b"a.")
    with pytest.raises(HopeError, match=r"world_space_res\.pth: pickle calls class numpy\.memmap, which is not allowed"):
        load_estimates(tmp_path, "hawor", side="right", mano_dir=mano_dir)
    assert not target.exists()


@pytest.mark.attack("HaWoR world_space_res.pth as a gzip bomb (a few KB inflating to 64 MiB)",
                    "HopeError 'gzip-compressed joblib file expands past ...' before the stream is inflated")
def test_hawor_gzip_bomb_is_refused(tmp_path, mano_dir, monkeypatch):
    import gzip

    import hope_data.safe_pickle.limits as safe_pickle

    monkeypatch.setattr(safe_pickle, "MIN_ALLOCATION_BYTES", 2**20)
    _slam(tmp_path)
    (tmp_path / "world_space_res.pth").write_bytes(gzip.compress(b"\x80\x04" + bytes(64 * 2**20), 9))
    with pytest.raises(HopeError, match=r"world_space_res\.pth: gzip-compressed joblib file expands past [1-9] MiB, more than this file may"):
        load_estimates(tmp_path, "hawor", side="right", mano_dir=mano_dir)


@pytest.mark.attack("HaWoR camera-space chunk JSON with strings, ragged lists, a top-level list or 100000-deep nesting",
                    "HopeError naming the chunk file (and the field); no traceback")
@pytest.mark.parametrize("text, message", [
    ('{"init_root_orient": [["a"]]}', "field 'init_root_orient' is not a nested list of numbers"),
    ('{"init_root_orient": [[1, 2], [3]]}', "field 'init_root_orient' is not a nested list of numbers"),
    ("[1, 2]", "holds a JSON list, expected an object of init_\\* fields"),
    ("[" * 100000 + "]" * 100000, "JSON nested too deeply"),
    ("\xff\xfe", "not valid JSON"),
])
def test_hawor_chunk_json_defects_are_one_line_errors(tmp_path, text, message):
    chunk = tmp_path / "cam_space" / "1" / "0_1.json"
    chunk.parent.mkdir(parents=True)
    chunk.write_bytes(text.encode("latin1"))
    with pytest.raises(HopeError, match=rf"0_1\.json: {message}"):
        load_estimates(tmp_path, "hawor", side="right", num_frames=2)


@pytest.mark.attack("HaMeR npz holding a pickled object array, or a header declaring 2**40 frames",
                    "HopeError 'not a plain npz' / naming the field, before numpy allocates")
def test_hamer_npz_object_and_header_bombs(tmp_path):
    import zipfile

    path = tmp_path / "d.npz"
    np.savez(path, frame=np.array([{"a": 1}], dtype=object))
    with pytest.raises(HopeError, match=r"d\.npz: not a plain npz"):
        load_estimates(path, "hamer", side="right")
    header = ("{'descr': '<i8', 'fortran_order': False, 'shape': (%d,), }" % 2**40).encode().ljust(117) + b"\n"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("frame.npy", b"\x93NUMPY\x01\x00" + (118).to_bytes(2, "little") + header + bytes(64))
    with pytest.raises(HopeError, match=r"d\.npz: field 'frame' declares shape \(1099511627776,\) int64"):
        load_estimates(path, "hamer", side="right")


@pytest.mark.attack("HOPE/HaMeR estimate npz whose numeric fields hold strings or a single 0-d value",
                    "one-line HopeError naming the file and the field, before any cast")
def test_string_and_scalar_fields_are_named(tmp_path, mano_dir):
    from hope_data.hand_estimates.hope_npz import write_hope_npz

    n = 3
    path = tmp_path / "est.npz"
    write_hope_npz(path, np.zeros((n, 3)), np.zeros((n, 45)), np.zeros((n, 10)), np.zeros((n, 3)), np.ones(n, bool), "right")
    with np.load(path, allow_pickle=False) as z:
        fields = dict(z)
    for key, bad, message in (("betas", np.full((n, 10), "x"), "field 'betas' holds <U1 values, expected numbers"),
                              ("frame", np.array(0), "field 'frame' is a single value")):
        np.savez(path, **{**fields, key: bad})
        with pytest.raises(HopeError, match=rf"est\.npz: {message}"):
            load_estimates(path, "hope", side="right", num_frames=n)
    hamer = tmp_path / "hamer.npz"
    m = 2
    np.savez(hamer, frame=np.arange(m), is_right=np.ones(m), global_orient=np.tile(np.eye(3), (m, 1, 1, 1)),
             hand_pose=np.tile(np.eye(3), (m, 15, 1, 1)), betas=np.zeros((m, 10)), pred_cam=np.array([["a"] * 3] * m),
             box_center=np.zeros((m, 2)), box_size=np.ones(m), img_size=np.full((m, 2), 64.0))
    with pytest.raises(HopeError, match=r"hamer\.npz: field 'pred_cam' holds <U1 values, expected numbers"):
        load_estimates(hamer, "hamer", side="right", num_frames=m)

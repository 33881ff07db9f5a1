"""hope-predict: windowed predictions checked against per-frame model runs, force against an
independent area formula, the overlay video, and the one-line errors for bad input."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import trimesh

from hope_data.hand_estimates.hope_npz import write_hope_npz
from hope_model.config import Config, ModelConfig
from hope_model.data import HandPoser
from hope_model.model import VertexFormer
from hope_model.predict import clip_windows, main
from hope_model.train import save_checkpoint

N_FRAMES, W, H = 13, 80, 60
K_VIDEO = np.array([[90.0, 0, 40], [0, 90.0, 30], [0, 0, 1]])


@pytest.fixture(scope="module")
def setup(tmp_path_factory, mano_dir):
    root = tmp_path_factory.mktemp("predict")
    # No temporal attention: a frame's output depends on that frame alone, so windowing can be checked
    # against one-frame runs.
    cfg = Config(model=ModelConfig(dim=16, layers=1, heads=2, use_rgb=False, use_temporal=False))
    cfg.data.clip_len, cfg.data.mano_dir = 5, str(mano_dir)
    torch.manual_seed(0)
    model = VertexFormer(cfg.model)
    with torch.no_grad():
        model.force_head.bias.fill_(3.0)  # clearly non-zero pressure, so the force check means something
        model.contact_head.bias.fill_(0.5)
    ckpt = root / "model.pt"
    save_checkpoint(ckpt, model=model, optimizer=torch.optim.AdamW(model.parameters()), cfg=cfg, step=0, epoch=0,
                    batch_in_epoch=0, sources=[], prior={}, unit="kPa")
    video = root / "clip.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (W, H))
    for i in range(N_FRAMES):
        writer.write(np.full((H, W, 3), 20 + 10 * i, np.uint8))
    writer.release()
    rng = np.random.default_rng(0)
    go = rng.normal(0, 0.3, (N_FRAMES, 3))
    pose = rng.normal(0, 0.2, (N_FRAMES, 45))
    transl = np.tile([0.0, 0.0, 0.45], (N_FRAMES, 1)) + rng.normal(0, 0.01, (N_FRAMES, 3))
    betas = np.zeros((N_FRAMES, 10))
    valid = np.ones(N_FRAMES, bool)
    valid[4] = False
    est = root / "clip_est.npz"
    write_hope_npz(est, go, pose, betas, transl, valid, "right")
    return {"root": root, "cfg": cfg, "model": model.eval(), "ckpt": ckpt, "video": video, "est": est,
            "go": go, "pose": pose, "transl": transl, "betas": betas, "valid": valid}


def test_clip_windows_cover_every_frame_once():
    for n, t in ((13, 5), (10, 5), (3, 5), (11, 10)):
        counted = np.zeros(n, int)
        for start, length, first in clip_windows(n, t):
            assert length == min(t, n) and start + length <= n
            counted[start + first:start + length] += 1
        assert (counted == 1).all()


def test_predictions_force_and_video(setup, tmp_path, mano_dir):
    s = setup
    out = tmp_path / "out"
    main([str(s["video"]), "--estimates", str(s["est"]), "--estimates-format", "hope", "--checkpoint", str(s["ckpt"]),
          "--mano-dir", str(mano_dir), "--out", str(out), "--intrinsics", "90,90,40,30"])
    with np.load(out / "predictions.npz", allow_pickle=False) as z:
        pred = {k: z[k] for k in z.files}
    assert pred["pressure"].shape == (N_FRAMES, 778) and str(pred["force_unit"]) == "N"
    assert (pred["valid"] == s["valid"]).all()

    # every frame against a one-frame run of the same model
    poser = HandPoser(mano_dir)
    f = lambda a: torch.as_tensor(a, dtype=torch.float32)[:, None]  # noqa: E731  (N,1,k)
    with torch.no_grad():
        batch = {"verts_local": poser(f(s["pose"]), f(s["betas"]), torch.zeros(N_FRAMES, dtype=torch.bool)),
                 "global_orient": f(s["go"]), "transl": f(s["transl"])}
        ref = s["model"](batch)
    ref_p = ref["pressure"][:, 0].numpy()
    ref_c = torch.sigmoid(ref["contact_logit"][:, 0]).numpy()
    ok = s["valid"]
    np.testing.assert_allclose(pred["pressure"][ok], ref_p[ok], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(pred["contact_prob"][ok], ref_c[ok], rtol=1e-4, atol=1e-5)
    assert (pred["contact"] == (pred["contact_prob"] >= 0.5)).all()
    assert (pred["pressure"][~ok] == 0).all() and np.isnan(pred["force"][~ok]).all()

    # force: kPa x vertex area (one third of each incident face, from trimesh) x 1000, posed mesh
    from hope_data.pictures import posed_vertices
    from hope_data.mano import get_layer

    verts = posed_vertices(mano_dir, "right", {"mano_global_orient": s["go"], "mano_hand_pose": s["pose"],
                                              "mano_betas": s["betas"], "mano_transl": s["transl"]})
    faces = get_layer(mano_dir, "right").faces.numpy()
    for i in np.flatnonzero(ok)[:4]:
        mesh = trimesh.Trimesh(verts[i], faces, process=False)
        areas = np.zeros(778)
        for face, a in zip(faces, mesh.area_faces):
            areas[face] += a / 3.0
        assert pred["force"][i] == pytest.approx(float((ref_p[i] * areas).sum() * 1000.0), rel=1e-4)
    assert pred["force"][ok].min() > 0

    cap = cv2.VideoCapture(str(out / "overlay.mp4"))
    frames = []
    while True:
        ok_read, bgr = cap.read()
        if not ok_read:
            break
        frames.append(bgr[:, :, ::-1])
    cap.release()
    assert len(frames) == N_FRAMES
    # as `render --video` lays a track out: the frame at 320 rows, the palmar and dorsal template hands, the
    # force curve below; the red cursor in the curve moves right with time
    panel, frame_w = 320, int(round(W * 320 / H / 2)) * 2
    assert frames[0].shape == (panel + 200, frame_w + 2 * panel, 3)

    def cursor(img):
        strip = img[panel:].astype(int)
        red = (strip[..., 0] > 170) & (strip[..., 1] < 90) & (strip[..., 2] < 90)
        return np.flatnonzero(red.sum(0) >= 20).mean()
    xs = [cursor(f) for f in frames]
    assert all(b > a for a, b in zip(xs, xs[1:]))
    assert (out / "force.png").stat().st_size > 1000
    rows = (out / "force.csv").read_text().splitlines()
    assert len(rows) == N_FRAMES + 1 and rows[0].startswith("frame,time_s,force_N")


def run_cli(argv, capsys) -> tuple[int, str]:
    with pytest.raises(SystemExit) as exc:
        main([str(a) for a in argv])
    return exc.value.code, capsys.readouterr().err.strip()


def test_video_length_differs_from_estimates(setup, tmp_path, capsys, mano_dir):
    s = setup
    longer = tmp_path / "longer.npz"
    n = N_FRAMES + 2
    write_hope_npz(longer, np.zeros((n, 3)), np.zeros((n, 45)), np.zeros((n, 10)), np.tile([0, 0, 0.5], (n, 1)),
                   np.ones(n, bool), "right")
    code, err = run_cli([s["video"], "--estimates", longer, "--checkpoint", s["ckpt"], "--mano-dir", mano_dir,
                         "--out", tmp_path / "o"], capsys)
    assert code == 1 and len(err.splitlines()) == 1
    assert "longer.npz" in err and str(n) in err and str(N_FRAMES) in err


def test_checkpoint_of_another_schema_major(setup, tmp_path, capsys, mano_dir):
    s = setup
    ckpt = torch.load(s["ckpt"], weights_only=True)
    ckpt["schema_version"] = "3.0.0"
    other = tmp_path / "v3.pt"
    torch.save(ckpt, other)
    code, err = run_cli([s["video"], "--estimates", s["est"], "--checkpoint", other, "--mano-dir", mano_dir,
                         "--out", tmp_path / "o"], capsys)
    assert code == 1 and len(err.splitlines()) == 1
    assert "v3.pt" in err and "schema_version" in err and "3.0.0" in err


def test_missing_backbone_weights(setup, tmp_path, capsys, mano_dir):
    s = setup
    missing = tmp_path / "no_dinov3_here"
    code, err = run_cli([s["video"], "--estimates", s["est"], "--checkpoint", s["ckpt"], "--mano-dir", mano_dir,
                         "--backbone-weights", missing, "--out", tmp_path / "o"], capsys)
    assert code == 1 and len(err.splitlines()) == 1 and "no_dinov3_here" in err


def test_rgb_checkpoint_needs_backbone_weights(setup, tmp_path, capsys, mano_dir):
    s = setup
    cfg = Config(model=ModelConfig(dim=16, layers=1, heads=2, use_rgb=True, patch_dim=8))
    model = VertexFormer(cfg.model)
    ckpt = tmp_path / "rgb.pt"
    save_checkpoint(ckpt, model=model, optimizer=torch.optim.AdamW(model.parameters()), cfg=cfg, step=0, epoch=0,
                    batch_in_epoch=0, sources=[], prior={}, unit="kPa")
    code, err = run_cli([s["video"], "--estimates", s["est"], "--checkpoint", ckpt, "--mano-dir", mano_dir,
                         "--out", tmp_path / "o"], capsys)
    assert code == 1 and "rgb.pt" in err and "--backbone-weights" in err


def test_missing_video(setup, tmp_path, capsys, mano_dir):
    s = setup
    code, err = run_cli([tmp_path / "nope.mp4", "--estimates", s["est"], "--checkpoint", s["ckpt"],
                         "--mano-dir", mano_dir, "--out", tmp_path / "o"], capsys)
    assert code == 1 and "nope.mp4" in err


def test_source_embedding_checkpoint_predicts_the_named_source(setup, tmp_path, capsys, mano_dir):
    """A model with model.source_embedding predicts the labels of the source --source names: its
    output equals a one-frame run with that source's vector, and differs between the two sources;
    without --source, or with a source it has no vector for, a one-line error lists its sources."""
    s = setup
    cfg = Config(model=ModelConfig(dim=16, layers=1, heads=2, use_rgb=False, use_temporal=False,
                                   source_embedding=True, sources=["arctic", "pvdb"]))
    cfg.data.clip_len, cfg.data.mano_dir = 5, str(mano_dir)
    torch.manual_seed(1)
    model = VertexFormer(cfg.model)
    with torch.no_grad():
        model.source_embed.copy_(torch.randn(2, 16))
    ckpt = tmp_path / "per_source.pt"
    save_checkpoint(ckpt, model=model, optimizer=torch.optim.AdamW(model.parameters()), cfg=cfg, step=0, epoch=0,
                    batch_in_epoch=0, sources=[], prior={}, unit="kPa")
    base = [s["video"], "--estimates", s["est"], "--checkpoint", ckpt, "--mano-dir", mano_dir, "--no-video"]
    code, err = run_cli(base + ["--out", tmp_path / "o"], capsys)
    assert code == 1 and len(err.splitlines()) == 1 and "--source" in err and "arctic, pvdb" in err
    code, err = run_cli(base + ["--out", tmp_path / "o", "--source", "dexycb"], capsys)
    assert code == 1 and len(err.splitlines()) == 1 and "'dexycb'" in err and "arctic, pvdb" in err

    poser = HandPoser(mano_dir)
    f = lambda a: torch.as_tensor(a, dtype=torch.float32)[:, None]  # noqa: E731  (N,1,k)
    ok = s["valid"]
    probs = {}
    for k, name in enumerate(("arctic", "pvdb")):
        main([str(a) for a in base + ["--out", tmp_path / name, "--source", name]])
        with np.load(tmp_path / name / "predictions.npz", allow_pickle=False) as z:
            probs[name] = z["contact_prob"]
        batch = {"verts_local": poser(f(s["pose"]), f(s["betas"]), torch.zeros(N_FRAMES, dtype=torch.bool)),
                 "global_orient": f(s["go"]), "transl": f(s["transl"]),
                 "source_token": torch.full((N_FRAMES,), k)}
        with torch.no_grad():
            ref = torch.sigmoid(model.eval()(batch)["contact_logit"][:, 0]).numpy()
        np.testing.assert_allclose(probs[name][ok], ref[ok], rtol=1e-4, atol=1e-5)
    assert np.abs(probs["arctic"][ok] - probs["pvdb"][ok]).max() > 0.01

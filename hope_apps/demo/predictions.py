"""The model's output on one held-out track (the hope-predict windowing), the track worth a picture, and
hope-predict itself on a held-out video."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from hope_apps.demo.stages import shell_line


def track_predictions(model, cfg, store, track_index: int, mano_dir) -> dict:
    """Ground truth and model output for every frame of one track (the hope-predict windowing)."""
    from types import SimpleNamespace

    from hope_model.data import HandPoser
    from hope_model.model import source_token_ids
    from hope_model.predict import run_model

    info = store.tracks[track_index]
    fields = ["pressure", "pressure_valid", "contact", "contact_valid", "mano_global_orient", "mano_hand_pose",
              "mano_betas", "mano_transl", "mano_valid", "camera_K", "timestamp_ns"]
    frames = store.clip(track_index, 0, info.length, fields=fields, images=True)
    backbone = images = None
    if cfg.model.use_rgb:  # the weight-free stand-in recomputes the cached tokens from the stored frames
        from hope_model.backbone import load_backbone
        from hope_model.data import decode_frames

        backbone = load_backbone(cfg.data.backbone_id)
        images = decode_frames(frames["images"], where=f"{store.path} track {track_index}")
    est = SimpleNamespace(hand_pose=frames["mano_hand_pose"], betas=frames["mano_betas"],
                          global_orient=frames["mano_global_orient"], transl=frames["mano_transl"], side=info.side,
                          num_frames=info.length, valid=frames["mano_valid"])
    tokens = source_token_ids(cfg.model, [str(store.attrs.get("source"))], str(store.path))
    time_s = (frames["timestamp_ns"] - frames["timestamp_ns"][0]) / 1e9
    prob, pressure = run_model(model, cfg, est, HandPoser(mano_dir), backbone, images, tokens=tokens, time_s=time_s)
    return {"frames": frames, "prob": prob, "pressure": pressure, "info": info}


def pick_track(store, split: str = "test") -> int | None:
    """The held-out track with the most labelled contact (a picture worth looking at)."""
    best, best_score = None, -1.0
    for t in store.tracks:
        if t.split != split:
            continue
        end = t.start + t.length
        c = store.read("contact", t.start, end) & store.read("contact_valid", t.start, end)
        score = float(c.sum())
        if score > best_score:
            best, best_score = t.index, score
    return best


def predict_on_video(root: Path, test_seqs: list, checkpoint: str, mano_dir: Path, source: str) -> dict:
    """Write a held-out camera's frames of ``source`` (configs/demo.yaml video_source: PVDB) as an mp4 and run
    hope-predict on it."""
    import cv2

    from hope_data.synth.estimates_writer import hand_in_camera, write_hope
    from hope_model import predict
    from hope_model.train import load_checkpoint

    seq = max(test_seqs, key=lambda s: float(s.pressure_kpa.sum()))
    cam = seq.cameras[0]
    folder = root / "predict"
    folder.mkdir(parents=True, exist_ok=True)
    video = folder / "input.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), seq.fps, (cam.width, cam.height))
    for jpeg in cam.images:
        writer.write(cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR))
    writer.release()
    estimates = folder / "input_estimates.npz"
    write_hope(estimates, hand_in_camera(seq.hand, np.asarray(cam.world_to_cam, np.float64), mano_dir))
    K = cam.K
    argv = [video, "--estimates", estimates, "--estimates-format", "hope", "--checkpoint", checkpoint,
            "--mano-dir", mano_dir, "--out", folder / "out",
            "--intrinsics", f"{K[0, 0]:.3f},{K[1, 1]:.3f},{K[0, 2]:.3f},{K[1, 2]:.3f}"]
    if load_checkpoint(checkpoint)["config"]["model"].get("source_embedding"):
        argv += ["--source", source]  # the video is that source's camera: predict that source's labels
    predict.main([str(a) for a in argv])
    with np.load(folder / "out" / "predictions.npz", allow_pickle=False) as z:
        force = z["force"]
    areas_gt = _gt_force(seq, mano_dir)
    return {"command": shell_line("hope-predict", argv, root), "out": folder / "out", "sequence": seq.sequence_id,
            "peak_force_pred": float(np.nanmax(force)), "peak_force_gt": float(np.max(areas_gt)),
            "frames": int(len(force))}


def _gt_force(seq, mano_dir) -> np.ndarray:
    from hope_data import pictures as R

    return R.frame_forces(seq.pressure_kpa, seq.hand.vertices, R.faces_for(mano_dir, seq.hand.side), "kPa")

"""Write synthetic single images in MOW's released layout (../shared/formats/estimators_and_backbone.md §5).

Root: ``images/<image_id>.jpg``, ``models/<image_id>.obj`` and ``poses.json`` (a list of 13-key
entries), plus ``splits/mow_test.npy`` (a string array of image ids, as HACO's split files).
The first frame of each sequence becomes one entry, written the MOW way so that MOW's own
pipeline rebuilds the synthetic scene in its camera, scaled by a known factor k (MOW units per metre):

- hand: zero-shape right MANO (MOW has no shape; the world's betas are dropped), ``hand_pose`` =
  [global orient, absolute pose - hands_mean]; even entries use hand_R = I with the camera-frame
  translation split between ``trans`` and ``hand_t`` (as in the release), odd entries the
  world-frame MANO with hand_R = the camera rotation (row-vector form) and hand_t = its translation;
  ``hand_s`` = k (a JSON int for the first entry, as 21 release entries are).
- object: the part's mesh mirrored in y with reversed faces (MOW models are y-up; MOW's loader
  negates y), so that normalisation, centring and ``s * (v @ R + t)`` give k x the camera-frame object:
  R = camera-frame rotation transposed, s = k E / 2 (E the model's longest side), t = k (mu R + t_cam) / s.

Awkward cases (extra entries copying the first sequence): ``missing_object_model`` (no .obj),
``malformed_rotation`` (``R`` with 8 values), ``undecodable_image`` (the .jpg is not an image),
``nan_hand_pose`` (a NaN in ``hand_pose``, written as JSON's NaN literal, as Python writes it),
``absurd_object_translation`` (``t`` of 1e9).

``haco_labels`` also writes HACO's released labels for the entries of the split file, in HACO's
layout and format (``preprocessed_data/test/contact_data/<image_id>.npy``, float32 (778,) of 0/1),
with the expected contact of the first ``haco_label_flips`` vertices flipped so that a test can
tell a released label from a recomputed one (HACO's own meshes need not agree with ours).
``write`` returns one record per entry with the contact expected from the known placement
(HACO's rule, trimesh point-to-surface distance < ``threshold``), computed from the world, not the files.
"""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from converters.mow.image import mow_intrinsics
from hope_data.synth.dataset import SynthDataset, Video, camera_hand
from hope_data.synth.estimates_writer import hand_in_camera
from hope_data.synth.sequence import SynthSequence
from hope_data.synth.world import GRASPS

# what this release's synthetic sequences look like (hope_data.synth.world.make_sequences cycles kinds and grasps;
# "left_model": the MANO left model the release's fits use, mano.LEFT_MODELS; "fixed" where absent)
PLAN = {"name": "mow", "kinds": ("box", "sphere", "cylinder"), "grasps": GRASPS, "cameras": 1, "style": "orbit",
        "left": 0.0, "frames": 1}

FLIP_Y = np.diag([1.0, -1.0, 1.0])
THRESHOLD = 0.035
CATEGORIES = {"box": "box", "sphere": "ball", "cylinder": "bottle", "articulated_box": "case", "pad": "tablet"}


def _obj_text(vertices: np.ndarray, faces: np.ndarray) -> str:
    lines = ["# synthetic MOW stand-in model (y-up, arbitrary units)", "o model"]
    lines += [f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    return "\n".join(lines) + "\n"


def _image(seq: SynthSequence) -> bytes:
    cam = seq.cameras[0]
    if cam.images:
        return cam.images[0]
    img = np.full((cam.height, cam.width, 3), 110, np.uint8)
    cv2.putText(img, seq.sequence_id[:24], (8, cam.height // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (240, 240, 240), 1)
    return cv2.imencode(".jpg", img)[1].tobytes()


def _zero_shape_hand(seq: SynthSequence, mano_dir, world_to_cam: np.ndarray):
    """(world-frame MANO params, camera-frame params, camera-frame vertices) of the zero-shape hand."""
    import torch

    from hope_data.mano import get_layer

    hand = seq.hand
    zero = replace(hand, betas=np.zeros(10), global_orient=hand.global_orient[:1], hand_pose=hand.hand_pose[:1],
                   transl=hand.transl[:1], vertices=None, present=np.ones(1, bool))
    cam = hand_in_camera(zero, world_to_cam, mano_dir)
    layer = get_layer(mano_dir, "right")
    as_t = lambda a: torch.as_tensor(np.asarray(a, np.float64), dtype=torch.float32)  # noqa: E731
    with torch.no_grad():
        v = layer(as_t(cam.global_orient), as_t(cam.hand_pose), as_t(np.zeros((1, 10))), as_t(cam.transl)).vertices
    return zero, cam, v[0].double().numpy()


def entry_for(seq: SynthSequence, image_id: str, scale, mano_dir, *, rotated_hand: bool, rng) -> tuple[dict, dict]:
    """(poses.json entry, expected geometry in MOW units) for the first frame of ``seq``."""
    from converters.mow.image import mow_intrinsics
    from hope_data.mano import load_mano_arrays

    if seq.hand.side != "right":
        raise ValueError(f"{seq.sequence_id}: MOW annotates right hands only")
    if len(seq.parts) != 1:
        raise ValueError(f"{seq.sequence_id}: MOW objects are rigid; got {len(seq.parts)} parts")
    cam0 = seq.cameras[0]
    expected_K = mow_intrinsics(cam0.height, cam0.width).astype(np.float64)
    if not np.allclose(cam0.K, expected_K, rtol=0, atol=1e-6):
        raise ValueError(f"{seq.sequence_id}: camera intrinsics {np.round(cam0.K, 3).tolist()}, but MOW's renderer has "
                         f"{expected_K.tolist()} for a {cam0.width}x{cam0.height} image (make_sequence camera_K, "
                         "world.release_constraints)")
    k = float(scale)
    W = np.asarray(seq.cameras[0].world_to_cam, np.float64)
    hands_mean = load_mano_arrays(mano_dir, "right").hands_mean
    zero, cam, v_cam = _zero_shape_hand(seq, mano_dir, W)
    if rotated_hand:  # world-frame MANO, camera placement in hand_R / hand_t
        go, trans = zero.global_orient[0], zero.transl[0]
        hand_R, hand_t = W[:3, :3].T, W[:3, 3]
    else:  # as in the release: hand_R = I, the camera-frame translation split over trans and hand_t
        go, trans = cam.global_orient[0], rng.uniform(-0.15, 0.15, 3)
        hand_R, hand_t = np.eye(3), cam.transl[0] - trans
    part = seq.parts[0]
    P = W @ np.asarray(part.part_to_world[0], np.float64)  # part -> camera
    v = np.asarray(part.vertices, np.float64)
    mirrored = v @ FLIP_Y
    extent = float(np.ptp(mirrored, axis=0).max())
    s = k * extent / 2.0
    R = P[:3, :3].T
    t = k * (v.mean(axis=0) @ R + P[:3, 3]) / s
    entry = {
        "state": "done", "queue_id": "queue-synth", "image_id": image_id, "obj_name": CATEGORIES.get(seq.kind, seq.kind),
        "obj_url": f"http://127.0.0.1:6010/models/{image_id}.obj",
        "hand_pose": [float(x) for x in np.concatenate([go, zero.hand_pose[0] - hands_mean])],
        "trans": [float(x) for x in trans], "hand_R": [float(x) for x in hand_R.reshape(-1)],
        "hand_t": [float(x) for x in hand_t], "hand_s": scale,
        "R": [float(x) for x in R.reshape(-1)], "t": [float(x) for x in t], "s": float(s),
    }
    geometry = {"hand": k * v_cam, "object": k * (v @ P[:3, :3].T + P[:3, 3]), "faces": np.asarray(part.faces, np.int64),
                "model": (mirrored, np.asarray(part.faces, np.int64)[:, ::-1])}
    return entry, geometry


def expected_contact(hand: np.ndarray, obj: np.ndarray, faces: np.ndarray, threshold: float = THRESHOLD):
    """HACO's labelling: trimesh ProximityQuery.on_surface distance of each hand vertex, strict <."""
    import trimesh

    mesh = trimesh.Trimesh(obj, faces, process=False)
    _, dist, _ = trimesh.proximity.ProximityQuery(mesh).on_surface(hand)
    return dist < threshold, dist


def write(out_dir, sequences: list[SynthSequence], *, mano_dir=None, missing_object_model: bool = False,
          malformed_rotation: bool = False, undecodable_image: bool = False, nan_hand_pose: bool = False,
          absurd_object_translation: bool = False, split_file: bool = True, haco_labels: bool = False,
          haco_label_flips: int = 5, seed: int = 0) -> list[dict]:
    """Write one MOW entry per sequence (plus awkward copies of the first); returns one record per
    entry: image_id, index into ``sequences``, case ("" for a clean one), in_split, hand_s, the
    expected ``contact`` / ``distance`` (778,) from the known placement, and ``haco_label`` (the
    released label written, or None)."""
    from hope_data.synth.world import standin_dir

    mano_dir = Path(mano_dir) if mano_dir is not None else standin_dir()
    root = Path(out_dir)
    for sub in ("images", "models", "splits"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng([seed, 512])
    cases = [("", i) for i in range(len(sequences))]
    for flag, case in ((missing_object_model, "missing_object_model"), (malformed_rotation, "malformed_rotation"),
                       (undecodable_image, "undecodable_image"), (nan_hand_pose, "nan_hand_pose"),
                       (absurd_object_translation, "absurd_object_translation")):
        if flag:
            cases.append((case, 0))
    entries, records = [], []
    for n, (case, index) in enumerate(cases):
        seq = sequences[index]
        image_id = f"{CATEGORIES.get(seq.kind, seq.kind)}_v_synth{index:03d}{case and '_' + case}_frame{100 + n:06d}"
        scale = 2 if n == 0 else 1.5 + 0.25 * (n % 3)  # an int hand_s, as in the release
        entry, geo = entry_for(seq, image_id, scale, mano_dir, rotated_hand=n % 2 == 1, rng=rng)
        if case == "malformed_rotation":
            entry["R"] = entry["R"][:8]
        if case == "nan_hand_pose":
            entry["hand_pose"][5] = float("nan")
        if case == "absurd_object_translation":
            entry["t"] = [0.0, 0.0, 1.0e9]
        if case != "missing_object_model":
            (root / "models" / f"{image_id}.obj").write_text(_obj_text(*geo["model"]))
        image = _image(seq)
        (root / "images" / f"{image_id}.jpg").write_bytes(
            b"not a JPEG: truncated download\n" if case == "undecodable_image" else image)
        contact, dist = expected_contact(geo["hand"], geo["object"], geo["faces"])
        entries.append(entry)
        records.append({"image_id": image_id, "index": index, "case": case, "hand_s": scale,
                        "rotated_hand": n % 2 == 1, "contact": contact, "distance": dist,
                        "in_split": case != "" or n != len(sequences) - 1 or len(sequences) == 1})
    (root / "poses.json").write_text(json.dumps(entries, indent=4))
    if split_file:  # every entry but the last clean one, so that the split visibly restricts
        np.save(root / "splits" / "mow_test.npy", np.array([r["image_id"] for r in records if r["in_split"]], dtype=str))
    for r in records:
        r["haco_label"] = None
        if haco_labels and r["in_split"]:
            label = r["contact"].astype(np.float32)
            label[:haco_label_flips] = 1.0 - label[:haco_label_flips]
            folder = root / "preprocessed_data" / "test" / "contact_data"
            folder.mkdir(parents=True, exist_ok=True)
            np.save(folder / f"{r['image_id']}.npy", label)
            r["haco_label"] = label == 1
    return records


def release_constraints(index: int, width: int = 640, height: int = 480) -> dict:
    """MOW's renderer's intrinsics for a width x height image."""
    return {"camera_K": mow_intrinsics(height, width).astype(np.float64)}


# ------------------------------------------------------------------------------------------------
# the dataset hope-synth writes: splits as the release states them, the videos that get estimates


def write_dataset(raw, seqs, splits, mano_dir, flags):
    """Write ``seqs`` as a dataset with the given splits, stated as the release states them; returns the
    dataset's description and the videos that get estimates."""
    from converters.mow.image import mow_intrinsics

    records = write(raw, seqs, mano_dir=mano_dir, **flags)
    args = ["mow", raw, "STORE", "--mano-dir", mano_dir]
    if flags.get("split_file", True):  # HACO's split file, listing every entry (MOW is an evaluation set)
        np.save(raw / "splits" / "mow_test.npy", np.array([r["image_id"] for r in records], dtype=str))
        args += ["--split-file", raw / "splits" / "mow_test.npy"]
    videos = []
    for r in records:
        seq = seqs[r["index"]]
        cam = seq.cameras[0]
        # the store holds the zero-shape hand of the first frame in the camera (MOW has no shape)
        first = replace(seq.hand, betas=np.zeros(10), global_orient=seq.hand.global_orient[:1],
                        hand_pose=seq.hand.hand_pose[:1], transl=seq.hand.transl[:1], vertices=None,
                        present=np.ones(1, bool))
        videos.append(Video(r["image_id"], camera_hand(first, cam.world_to_cam, mano_dir),
                            mow_intrinsics(cam.height, cam.width).astype(np.float64), (cam.width, cam.height)))
    n = len(records)
    return SynthDataset("mow", raw, mano_dir, {"train": 0, "val": 0, "test": n}, args,
                        notes=["MOW is an evaluation set: every image is in the test split"], records=records), videos

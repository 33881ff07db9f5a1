"""Write synthetic grasps in ContactPose's released layout (../shared/formats/contactpose.md).

RAW (the release's ``data/`` folder) holds ``contactpose_data/full<P>_<intent>/<object>/`` grasps with
``annotations.json``, ``mano_fits_15.json`` and ``mano_fits_45.json``, the contact map ``<object>.ply`` (metres,
grey vertex colour) and ``images_full/<camera>/color/frame%03d.png``, the special folders ``hands/`` and
``palm_print/`` beside the grasps, and ``object_models/<object>.ply`` (millimetres). Each world sequence becomes
one grasp of its own object (an object's model is shared by every grasp of it), made from the sequence's hold
phase (converters/contactpose/grasp_writer.py). The real quirks are there: left and right images stored
transposed and the middle one rotated, intrinsics for the unrotated sensor, "not seen" zeros in every contact
map, a dropped frame (the last camera's PNG of ``dropped_frame``) and a null annotation (``null_annotation_frame``).
Opt-in awkward cases are extra copies of the first sequence: ``mismatched_contact_map`` (one vertex fewer than
its object model), ``null_mano_row`` (the hand's fit row is null), ``missing_camera`` (a valid camera without
its image folder). ``invalid_cameras`` marks cameras of every grasp ``valid: false`` with a null or zero ``K``
and no images (which cameras are present is per grasp in the release). ``write`` returns one record per grasp.
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from converters.contactpose import grasp_writer as gw
from converters.contactpose import release as cp
from hope_data.synth.dataset import SynthDataset, Video, camera_hand, count_splits

# what this release's synthetic sequences look like (hope_data.synth.world.make_sequences cycles kinds and grasps;
# "left_model": the MANO left model the release's fits use, mano.LEFT_MODELS)
PLAN = {"name": "contactpose", "kinds": ("box", "sphere", "cylinder"), "grasps": ("wrap", "pinch"), "cameras": 3,
        "style": "orbit", "left": 0.25, "left_model": cp.LEFT_MODEL}
WIDTH, HEIGHT = cp.SENSOR_SIZE  # hope-synth renders at this aspect; the writer writes the sensor's size
TRAIN_OBJECTS = tuple(o for o in cp.OBJECT_NAMES if o not in cp.TEST_OBJECTS)
TRAIN_PARTICIPANTS = tuple(p for p in range(1, 51) if p not in cp.TEST_PARTICIPANTS)
MAX_SEQUENCES = len(cp.OBJECT_NAMES)  # one object per sequence
FITS_WRITTEN = (15, 45)  # 45: the world's hand exactly; 15 (the release's default): its PCA projection
SYNTH_MANO_FITS = 45  # what the dataset's conversion reads
CLEAN_FLAGS = {"dropped_frame": -1, "null_annotation_frame": -1}  # hope-synth writes clean data unless asked
AWKWARD_CASES = ("mismatched_contact_map", "null_mano_row", "missing_camera")
_COPY_PARTICIPANTS = (40, 41, 42)  # the awkward copies' sessions (not test participants)


def release_constraints(index: int, width: int = 640, height: int = 480) -> dict:
    """Left hands posed with the left MANO file as released, as the release's fits are."""
    return {"left_model": PLAN["left_model"]}


def _default_grasps(n: int) -> list[tuple[int, str, str]]:
    if n > len(TRAIN_OBJECTS):
        raise ValueError(f"{n} sequences; one training object each, {len(TRAIN_OBJECTS)} are available")
    return [(TRAIN_PARTICIPANTS[i], "use", TRAIN_OBJECTS[i]) for i in range(n)]


def _check(seq) -> None:
    if len(seq.parts) != 1:
        raise ValueError(f"{seq.sequence_id}: ContactPose objects are rigid; got {len(seq.parts)} parts")
    if len(seq.cameras) > len(cp.CAMERAS):
        raise ValueError(f"{seq.sequence_id}: {len(seq.cameras)} cameras, ContactPose has {len(cp.CAMERAS)}")
    if any(abs(c.width * cp.SENSOR_SIZE[1] - c.height * cp.SENSOR_SIZE[0]) > max(cp.SENSOR_SIZE) for c in seq.cameras):
        raise ValueError(f"{seq.sequence_id}: cameras must be 16:9 like the Kinect sensor (render at e.g. 160x90)")


def write_special_folders(session_dir: Path) -> None:
    """hands/ and palm_print/: not object grasps (no contact map / no hand pose); converters must skip them."""
    for name in cp.SPECIAL_FOLDERS:
        gw.write_json(session_dir / name / cp.ANNOTATIONS, {"frames": [], "cameras": {}, "hands": []})


def write_grasp(root: Path, seq, grasp: tuple[int, str, str], index: int, mano_dir, *, case: str = "",
                dropped_frame: int = 0, null_annotation_frame: int = 1, marker: bool = False,
                seed: int = 0, dense: tuple | None = None, invalid_cameras: dict | None = None) -> dict:
    """Write one grasp; returns its record (what a test needs to compute the expected labels another way)."""
    participant, intent, obj = grasp
    rng = np.random.default_rng([seed, index, participant])
    fit = gw.grasp_fit(seq, mano_dir, rng, PLAN["left_model"])
    session = f"full{participant}_{intent}"
    grasp_dir = root / cp.GRASPS_DIR / session / obj
    verts, faces = dense if dense is not None else gw.dense_object(seq.parts[0])
    model = root / cp.OBJECT_MODELS_DIR / cp.object_model_name(obj)
    if not model.exists():
        gw.write_ply(model, verts * 1000.0, faces)
    grey = gw.thermal_values(verts, fit.hand_vertices, rng)
    map_v, map_f, map_grey = verts, faces, grey
    if case == "mismatched_contact_map":  # one vertex fewer than its mesh
        keep = ~(faces == len(verts) - 1).any(axis=1)
        map_v, map_f, map_grey = verts[:-1], faces[keep], grey[:-1]
    gw.write_ply(grasp_dir / cp.contact_map_name(obj), map_v, map_f, map_grey)
    n = len(fit.frames)
    null_frame = null_annotation_frame if 0 <= null_annotation_frame < n and n > 1 else -1
    invalid_cameras = dict(invalid_cameras or {})
    gw.write_json(grasp_dir / cp.ANNOTATIONS, gw.annotations(seq, fit, seq.cameras, null_frame=null_frame,
                                                             with_size=index % 2 == 0,
                                                             invalid_cameras=invalid_cameras))
    for num_pca in FITS_WRITTEN:
        gw.write_json(grasp_dir / cp.mano_fits_name(num_pca), gw.mano_rows(fit, num_pca, case == "null_mano_row"))
    dropped = dropped_frame if 0 <= dropped_frame < n and n > 1 else -1
    gw.write_images(grasp_dir, seq, fit, dropped_frame=dropped, missing_camera=case == "missing_camera",
                    marker=marker, invalid_cameras=tuple(invalid_cameras))
    cameras = [c for c in cp.CAMERAS[:len(seq.cameras)] if c not in invalid_cameras]
    last = cp.CAMERAS[len(seq.cameras) - 1]
    write_special_folders(root / cp.GRASPS_DIR / session)
    return {"unit": f"{session}/{obj}", "index": index, "case": case, "participant": participant, "intent": intent,
            "object": obj, "side": fit.side, "world_frames": fit.frames.tolist(), "num_frames": n,
            "cameras": cameras, "null_frame": null_frame,
            "dropped": {last: [dropped]} if dropped >= 0 and last in cameras else {},
            "hand_object_vertices": fit.hand_vertices, "object_vertices": map_v, "grey": map_grey,
            "splits": {p: cp.official_split(p, participant, obj) for p in cp.PROTOCOLS}}


def write(out_dir, sequences: list, *, mano_dir=None, grasps: list | None = None, dropped_frame: int = 0,
          null_annotation_frame: int = 1, mismatched_contact_map: bool = False, null_mano_row: bool = False,
          missing_camera: bool = False, marker: bool = False, seed: int = 0,
          invalid_cameras: dict | None = None) -> list[dict]:
    """Write one grasp per sequence (``grasps``: (participant, intent, object) each; default training objects and
    participants), then the awkward copies of the first sequence that the flags ask for. ``invalid_cameras``:
    camera name -> the K written for it (None: ``K: null``), marked invalid in every grasp."""
    from hope_data.synth.world import standin_dir

    mano_dir = Path(mano_dir) if mano_dir is not None else standin_dir()
    root = Path(out_dir)
    grasps = list(grasps) if grasps is not None else _default_grasps(len(sequences))
    if len(grasps) != len(sequences) or len({g for g in grasps}) != len(grasps):
        raise ValueError("grasps: one distinct (participant, intent, object) per sequence")
    if len({g[2] for g in grasps}) != len(grasps):
        raise ValueError("grasps: one object per sequence (an object's model is shared by all of its grasps)")
    for seq in sequences:
        _check(seq)
    first_dense = gw.dense_object(sequences[0].parts[0])
    records = []
    for i, (seq, grasp) in enumerate(zip(sequences, grasps)):
        records.append(write_grasp(root, seq, grasp, i, mano_dir, dropped_frame=dropped_frame,
                                   null_annotation_frame=null_annotation_frame, marker=marker, seed=seed,
                                   dense=first_dense if i == 0 else None, invalid_cameras=invalid_cameras))
    asked = [c for c, flag in zip(AWKWARD_CASES, (mismatched_contact_map, null_mano_row, missing_camera)) if flag]
    for k, case in enumerate(asked):
        grasp = (_COPY_PARTICIPANTS[k], "use", grasps[0][2])
        records.append(write_grasp(root, sequences[0], grasp, 0, mano_dir, case=case, dropped_frame=dropped_frame,
                                   null_annotation_frame=null_annotation_frame, marker=marker, seed=seed,
                                   dense=first_dense, invalid_cameras=invalid_cameras))
    return records


# ------------------------------------------------------------------------------------------------
# the dataset hope-synth writes: splits as the release states them, the videos that get estimates


def assign_grasps(splits: list[str]) -> tuple[list[tuple[int, str, str]], list[str]]:
    """(grasp per sequence, its official split): a planned test sequence gets a test object and a test participant
    (so both protocols agree) while test objects last; everything else a training object and participant."""
    grasps, got = [], []
    test, train = 0, 0
    for s in splits:
        if s == "test" and test < len(cp.TEST_OBJECTS):
            grasps.append((cp.TEST_PARTICIPANTS[test], "use", cp.TEST_OBJECTS[test]))
            test += 1
            got.append("test")
        else:
            grasps.append((TRAIN_PARTICIPANTS[train], "use", TRAIN_OBJECTS[train]))
            train += 1
            got.append("train")
    return grasps, got


def _videos(records: list[dict], seqs: list, mano_dir) -> list[Video]:
    """One video per (grasp, camera, hand): the hand over the written frames, in the stored image's camera frame."""
    videos = []
    for r in records:
        seq = seqs[r["index"]]
        f = np.asarray(r["world_frames"])
        h = seq.hand
        hand = replace(h, global_orient=h.global_orient[f], hand_pose=h.hand_pose[f], transl=h.transl[f],
                       vertices=h.vertices[f], joints=h.joints[f], present=np.ones(len(f), bool))
        for c, name in enumerate(r["cameras"]):
            cam = seq.cameras[c]
            K_sensor = gw.sensor_intrinsics(cam)
            K, Rc = cp.stored_camera(name, K_sensor[0, 0], K_sensor[1, 1], K_sensor[0, 2], K_sensor[1, 2])
            Rc4 = np.eye(4)
            Rc4[:3, :3] = Rc
            to_stored = Rc4 @ np.asarray(cam.world_to_cam, np.float64)
            videos.append(Video(f"{r['unit']}/{name}/{r['side']}", camera_hand(hand, to_stored, mano_dir,
                                PLAN["left_model"]), K, cp.stored_size(name)))
    return videos


def write_dataset(raw, seqs, splits, mano_dir, flags):
    """Write ``seqs`` as a dataset with the given splits, stated as the release states them; returns the
    dataset's description and the videos that get estimates."""
    grasps, got = assign_grasps(list(splits))
    records = write(raw, seqs, mano_dir=mano_dir, grasps=grasps, **flags)
    held = sorted({r["num_frames"] for r in records})
    notes = [f"each grasp is its sequence's hold phase (the hand still on the object): {held[0]}"
             f"{'' if len(held) == 1 else f'-{held[-1]}'} of {seqs[0].num_frames} frames; --frames 30 or more gives "
             "grasps long enough for 10-frame clips"]
    if "val" in splits:
        notes.append("ContactPose's official splits (ContactPose-ML) have no val split: those sequences are train")
    if list(splits).count("test") > len(cp.TEST_OBJECTS):
        notes.append(f"ContactPose has {len(cp.TEST_OBJECTS)} test objects (mug, pan, wine_glass): further test "
                     "sequences are train")
    args = ["contactpose", raw, "STORE", "--mano-dir", mano_dir, "--mano-fits", str(SYNTH_MANO_FITS)]
    return (SynthDataset("contactpose", raw, mano_dir, count_splits(got), args, notes=notes, records=records),
            _videos(records, seqs, mano_dir))

"""Write synthetic sequences in DexYCB's released layout (../shared/formats/dexycb.md).

Root: subject folders (real names) with sequence folders ``<YYYYMMDD>_<HHMMSS>`` holding
``meta.yml`` and one folder per camera serial with ``color_XXXXXX.jpg`` (640x480) and
``labels_XXXXXX.npz`` (seg, pose_y, pose_m, joint_3d, joint_2d, in that camera's frame);
``calibration/`` (intrinsics per serial, extrinsics, MANO betas) and ``models/<class>/textured_simple.obj``.
The MANO pose is written the DexYCB way: 45 PCA coefficients relative to the mean pose, obtained by
projecting the ground-truth absolute pose onto the full basis (exact). Left hands are written for
the left MANO model that the synthetic world's DexYCB plan names (`left_model()`, DexYCB's own:
its annotations were fitted without the left shapedirs fix): make them with
``make_sequence(..., left_model=left_model())`` (``make_sequences("dexycb", ...)`` does); a left
hand posed with another model is written with a warning (its labels then do not match the hand the
converter poses). Awkward cases are extra copies of the first sequence.
"""
from __future__ import annotations

import warnings
from pathlib import Path

import cv2
import numpy as np
import yaml

from hope_data.synth.dataset import SPLITS, SynthDataset, Video, camera_hand, count_splits
from hope_data.synth.sequence import SynthSequence

# what this release's synthetic sequences look like (hope_data.synth.world.make_sequences cycles kinds and grasps;
# "left_model": the MANO left model the release's fits use, mano.LEFT_MODELS; "fixed" where absent)
PLAN = {"name": "dexycb", "kinds": ("box", "sphere", "cylinder"), "grasps": ("wrap", "pinch"), "cameras": 4,
        "style": "orbit", "left": 0.25, "left_model": "as-released"}
SUBJECT = 2  # 20200820-subject-03: s0 puts every fifth sequence in test

MAX_SEQUENCES = 19  # one grasped YCB class per sequence folder
SUBJECTS = ["20200709-subject-01", "20200813-subject-02", "20200820-subject-03"]
SERIALS = ["836212060125", "839512060362", "840412060917", "841412060263",
           "932122060857", "932122060861", "932122061900", "932122062010"]
# DexYCB's intrinsics are per camera serial (calibration/intrinsics/<serial>_640x480.yml), so the
# world renders camera c of every sequence with this field of view (make_sequence(camera_fovs=...))
CAMERA_FOVS_DEG = (52.0, 54.0, 56.0, 58.0, 50.0, 48.0, 46.0, 60.0)
CLASS_NAMES = {
    1: "002_master_chef_can", 2: "003_cracker_box", 3: "004_sugar_box", 4: "005_tomato_soup_can",
    5: "006_mustard_bottle", 6: "007_tuna_fish_can", 7: "008_pudding_box", 8: "009_gelatin_box",
    9: "010_potted_meat_can", 10: "011_banana", 11: "019_pitcher_base", 12: "021_bleach_cleanser",
    13: "024_bowl", 14: "025_mug", 15: "035_power_drill", 16: "036_wood_block", 17: "037_scissors",
    18: "040_large_marker", 19: "051_large_clamp", 20: "052_extra_large_clamp", 21: "061_foam_brick",
}
DISTRACTOR_ID = 21  # a small static foam brick, listed first so ycb_grasp_ind != class id
WIDTH, HEIGHT = 640, 480


def pca_coefficients(hand_pose_abs: np.ndarray, arrays) -> np.ndarray:
    """Coefficients c with hands_mean + c @ hands_components == the absolute pose (all 45: exact)."""
    rel = np.asarray(hand_pose_abs, np.float64) - arrays.hands_mean[None]
    return np.linalg.solve(arrays.hands_components.T, rel.T).T


def _obj_text(vertices: np.ndarray, faces: np.ndarray) -> str:
    lines = ["# synthetic YCB stand-in model, metres", "o model", "g model"]
    lines += [f"v {x:.8f} {y:.8f} {z:.8f}" for x, y, z in vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    return "\n".join(lines) + "\n"


def _rt12(T: np.ndarray) -> list[float]:
    return [float(x) for x in np.asarray(T)[:3, :4].reshape(-1)]


def _project(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    z = np.maximum(points_cam[..., 2:3], 1e-6)
    return (points_cam[..., :2] / z) @ K[:2, :2].T + K[:2, 2]


def _splat(seg: np.ndarray, uv: np.ndarray, value: int) -> None:
    px = np.round(uv).astype(int)
    ok = (px[:, 0] >= 0) & (px[:, 0] < WIDTH) & (px[:, 1] >= 0) & (px[:, 1] < HEIGHT)
    seg[px[ok, 1], px[ok, 0]] = value


def _image(cam, f: int, K_used: np.ndarray) -> bytes:
    if cam.images and cam.width == WIDTH and cam.height == HEIGHT:
        return cam.images[f]
    img = np.full((HEIGHT, WIDTH, 3), 90, np.uint8)
    if cam.images:
        img = cv2.resize(cv2.imdecode(np.frombuffer(cam.images[f], np.uint8), cv2.IMREAD_COLOR), (WIDTH, HEIGHT))
    return cv2.imencode(".jpg", img)[1].tobytes()


def left_model() -> str:
    """The left MANO model DexYCB's hands are posed with (hope_data.mano.LEFT_MODELS), as the world plans it."""
    return PLAN["left_model"]


def camera_pose(hand, world_to_cam: np.ndarray, arrays) -> tuple[np.ndarray, np.ndarray]:
    """(global_orient, transl) of a world-frame SynthHand in a camera's frame, rotating about the rest
    wrist joint of ``arrays`` (the model the hand is posed with: for a left hand, left_model()'s)."""
    from hope_data.mano import rest_wrist_joint, transform_mano_to_frame

    betas = np.repeat(np.asarray(hand.betas, np.float64)[None], len(hand.transl), 0)
    return transform_mano_to_frame(hand.global_orient, hand.transl, world_to_cam[:3, :3], world_to_cam[:3, 3],
                                   rest_wrist_joint(arrays, betas))


def _warn_other_left_model(seq: SynthSequence, mano_dir) -> None:
    """Warn when a left hand's vertices are not left_model()'s posing of its parameters."""
    from hope_data.mano import get_layer, mano_vertices

    hand, model = seq.hand, left_model()
    f = np.flatnonzero(np.asarray(hand.present, bool))[:1]
    if hand.side != "left" or not f.size:
        return
    verts = mano_vertices(get_layer(mano_dir, "left", left_model=model), hand.global_orient[f], hand.hand_pose[f],
                          hand.betas, hand.transl[f])
    err = float(np.abs(verts - hand.vertices[f]).max())
    if err > 1e-4:  # the two left models differ by millimetres; float32 rounding by microns
        warnings.warn(f"{seq.sequence_id}: the left hand is not posed with DexYCB's {model!r} left MANO model "
                      f"({err * 1000:.2f} mm off); make it with make_sequence(..., left_model={model!r}) or "
                      "its labels will not match the converted hand", stacklevel=4)


def _intrinsics_for(cam) -> np.ndarray:
    K = np.asarray(cam.K, np.float64).copy()
    K[0] *= WIDTH / cam.width
    K[1] *= HEIGHT / cam.height
    return K


def write_sequence(root: Path, subject: str, name: str, seq: SynthSequence, class_id: int, mano_dir, *,
                   intrinsics: dict, sentinel_frames=(), write_model: bool = True, mano_sides: bool = True,
                   truncate_label: bool = False, drop_last_image: bool = False) -> None:
    from hope_data.mano import load_mano_arrays

    if len(seq.parts) != 1:
        raise ValueError(f"{seq.sequence_id}: DexYCB objects are rigid; got {len(seq.parts)} parts")
    if len(seq.cameras) > len(SERIALS):
        raise ValueError(f"{seq.sequence_id}: {len(seq.cameras)} cameras, DexYCB has {len(SERIALS)}")
    part, hand, n = seq.parts[0], seq.hand, seq.num_frames
    arrays = load_mano_arrays(mano_dir, hand.side, left_model())
    _warn_other_left_model(seq, mano_dir)
    seq_dir = root / subject / name
    seq_dir.mkdir(parents=True, exist_ok=True)
    serials = SERIALS[: len(seq.cameras)]
    calib = f"{name}_{subject.split('-', 1)[1]}_{hand.side}"
    (root / "calibration" / f"mano_{calib}").mkdir(parents=True, exist_ok=True)
    (root / "calibration" / f"mano_{calib}" / "mano.yml").write_text(yaml.safe_dump({"betas": [float(b) for b in hand.betas]}))
    w2c = [np.asarray(c.world_to_cam, np.float64) for c in seq.cameras]
    ext = {s: _rt12(w2c[0] @ np.linalg.inv(w2c[c])) for c, s in enumerate(serials)}  # camera -> master camera
    ext["apriltag"] = _rt12(np.eye(4))
    (root / "calibration" / f"extrinsics_{name}").mkdir(parents=True, exist_ok=True)
    (root / "calibration" / f"extrinsics_{name}" / "extrinsics.yml").write_text(
        yaml.safe_dump({"extrinsics": ext, "master": serials[0]}))
    if write_model:
        model_dir = root / "models" / CLASS_NAMES[class_id]
        model_dir.mkdir(parents=True, exist_ok=True)
        (model_dir / "textured_simple.obj").write_text(_obj_text(part.vertices, part.faces))

    meta = {"serials": serials, "num_frames": n, "ycb_ids": [DISTRACTOR_ID, class_id], "ycb_grasp_ind": 1,
            "mano_sides": [hand.side], "mano_calib": [calib], "extrinsics": name}
    if not mano_sides:
        del meta["mano_sides"]
    (seq_dir / "meta.yml").write_text(yaml.safe_dump(meta))

    present = np.asarray(hand.present, bool).copy()
    present[[f for f in sentinel_frames if 0 <= f < n]] = False
    distractor_to_world = np.eye(4)
    distractor_to_world[:3, 3] = part.part_to_world[0][:3, 3] + np.array([0.35, 0.0, 0.0])
    for c, (serial, cam) in enumerate(zip(serials, seq.cameras)):
        cam_dir = seq_dir / serial
        cam_dir.mkdir(exist_ok=True)
        K = intrinsics.setdefault(serial, _intrinsics_for(cam))
        if not np.allclose(K, _intrinsics_for(cam), atol=1e-6):
            # one intrinsics file per serial: other intrinsics would leave these images without theirs
            fx_fy_cx = lambda k: k[[0, 1, 0], [0, 1, 2]].round(3).tolist()  # noqa: E731
            raise ValueError(f"{seq.sequence_id}: camera {c} has intrinsics {fx_fy_cx(_intrinsics_for(cam))}, serial "
                             f"{serial}'s are {fx_fy_cx(K)} (one file per serial); make every sequence with "
                             f"camera_fovs=CAMERA_FOVS_DEG")
        go_c, transl_c = camera_pose(hand, w2c[c], arrays)
        pose_m = np.concatenate([go_c, pca_coefficients(hand.hand_pose, arrays), transl_c], axis=1)
        joints = hand.joints @ w2c[c][:3, :3].T + w2c[c][:3, 3]
        verts = hand.vertices @ w2c[c][:3, :3].T + w2c[c][:3, 3]
        obj_cam = w2c[c][None] @ np.asarray(part.part_to_world, np.float64)
        brick_cam = w2c[c] @ distractor_to_world
        for f in range(n):
            seg = np.zeros((HEIGHT, WIDTH), np.uint8)
            _splat(seg, _project(part.vertices @ obj_cam[f, :3, :3].T + obj_cam[f, :3, 3], K), class_id)
            labels = {"seg": seg, "pose_y": np.stack([brick_cam[:3, :4], obj_cam[f, :3, :4]]).astype(np.float32)}
            if present[f]:
                _splat(seg, _project(verts[f], K), 255)
                labels["pose_m"] = pose_m[f][None].astype(np.float32)
                labels["joint_3d"] = joints[f][None].astype(np.float32)
                labels["joint_2d"] = _project(joints[f], K)[None].astype(np.float32)
            else:  # the no-hand sentinel
                labels["pose_m"] = np.zeros((1, 51), np.float32)
                labels["joint_3d"] = np.full((1, 21, 3), -1, np.float32)
                labels["joint_2d"] = np.full((1, 21, 2), -1, np.float32)
            np.savez_compressed(cam_dir / f"labels_{f:06d}.npz", **labels)
            if not (drop_last_image and c == 0 and f == n - 1):
                (cam_dir / f"color_{f:06d}.jpg").write_bytes(_image(cam, f, K))
    if truncate_label:
        path = seq_dir / serials[0] / f"labels_{min(1, n - 1):06d}.npz"
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def write(out_dir, sequences: list[SynthSequence], *, mano_dir=None, subject: int = 0, sentinel_frames: tuple = (),
          missing_object_model: bool = False, no_mano_sides: bool = False, truncated_npz: bool = False,
          fewer_images: bool = False) -> list[dict]:
    """Write every sequence under one subject; awkward cases are extra copies of the first sequence.

    Returns one record per sequence folder: unit id, index into ``sequences``, grasped class id,
    and the awkward case it carries ("" for a clean one).
    """
    from hope_data.synth.world import standin_dir

    mano_dir = Path(mano_dir) if mano_dir is not None else standin_dir()
    root = Path(out_dir)
    subj = SUBJECTS[subject]
    date = subj.split("-")[0]
    cases = [("", i) for i in range(len(sequences))]
    for flag, case in ((missing_object_model, "missing_object_model"), (no_mano_sides, "no_mano_sides"),
                       (truncated_npz, "truncated_npz"), (fewer_images, "fewer_images")):
        if flag:
            cases.append((case, 0))
    if len(cases) > MAX_SEQUENCES:
        raise ValueError(f"{len(cases)} sequence folders; at most {MAX_SEQUENCES} distinct grasped YCB classes are available")
    import trimesh

    brick = trimesh.creation.box(extents=(0.05, 0.075, 0.05))
    (root / "models" / CLASS_NAMES[DISTRACTOR_ID]).mkdir(parents=True, exist_ok=True)
    (root / "models" / CLASS_NAMES[DISTRACTOR_ID] / "textured_simple.obj").write_text(_obj_text(brick.vertices, brick.faces))
    intrinsics: dict[str, np.ndarray] = {}
    records = []
    for k, (case, index) in enumerate(cases):
        name = f"{date}_{100000 + 100 * k:06d}"
        class_id = k + 2  # never equal to ycb_grasp_ind (1)
        write_sequence(root, subj, name, sequences[index], class_id, mano_dir, intrinsics=intrinsics,
                       sentinel_frames=sentinel_frames, write_model=case != "missing_object_model",
                       mano_sides=case != "no_mano_sides", truncate_label=case == "truncated_npz",
                       drop_last_image=case == "fewer_images")
        records.append({"unit": f"{subj}/{name}", "index": index, "class_id": class_id, "case": case,
                        "sequence_id": sequences[index].sequence_id})
    for serial, K in intrinsics.items():
        path = root / "calibration" / "intrinsics" / f"{serial}_640x480.yml"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(yaml.safe_dump({"color": {"fx": float(K[0, 0]), "fy": float(K[1, 1]),
                                                  "ppx": float(K[0, 2]), "ppy": float(K[1, 2])}}))
    return records


def release_constraints(index: int, width: int = 640, height: int = 480) -> dict:
    """One set of intrinsics per camera serial; left hands posed with the left file as released."""
    return {"camera_fovs": CAMERA_FOVS_DEG, "left_model": PLAN["left_model"]}


# ------------------------------------------------------------------------------------------------
# the dataset hope-synth writes: splits as the release states them, the videos that get estimates


def write_dataset(raw, seqs, splits, mano_dir, flags):
    """Write ``seqs`` as a dataset with the given splits, stated as the release states them; returns the
    dataset's description and the videos that get estimates."""
    import yaml

    from converters.dexycb.convert import dexycb_split

    subject = flags.pop("subject", SUBJECT)
    # position i of the subject folder has split s0(i); a sequence goes to a slot of its planned split where one is left
    pools = {s: [q for q, x in zip(seqs, splits) if x == s] for s in SPLITS}
    order, got = [], []
    for i in range(len(seqs)):
        want = dexycb_split("s0", subject, 0, i)
        pool = pools[want] if pools[want] else next(p for p in (pools["train"], pools["test"], pools["val"]) if p)
        order.append(pool.pop(0))
        got.append(want)
    records = write(raw, order, mano_dir=mano_dir, subject=subject, **flags)
    videos = []
    for r in records:
        seq = order[r["index"]]
        for c, cam in enumerate(seq.cameras):
            serial = SERIALS[c]
            intr = yaml.safe_load((raw / "calibration" / "intrinsics" / f"{serial}_640x480.yml").read_text())["color"]
            K = np.array([[intr["fx"], 0, intr["ppx"]], [0, intr["fy"], intr["ppy"]], [0, 0, 1.0]])
            videos.append(Video(f"{r['unit']}/camera_{serial}", camera_hand(seq.hand, cam.world_to_cam, mano_dir, PLAN["left_model"]), K,
                                (WIDTH, HEIGHT)))
    notes = []
    if list(got) != list(splits):
        notes.append("DexYCB's s0 rule decides the splits from each sequence's position (every fifth is test; "
                     "val only for subjects 01-02): pass --sequences 5 or more for a test split")
    return SynthDataset("dexycb", raw, mano_dir, count_splits(got), ["dexycb", raw, "STORE", "--mano-dir", mano_dir,
                                                                "--setup", "s0"], notes=notes, records=records), videos

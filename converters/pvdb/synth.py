"""Write synthetic pad sequences in PressureVisionDB's raw layout (../shared/formats/pvdb.md).

`data/<split>/<participant>/<sequence>/metadata.json`, `camera_<c>/<t:05d>.jpg` (1920x1080, as
PV's reader assumes), `force/<t:05d>.pkl` (a pickled float32 (105, 185) array of raw counts,
kPa * 2.7125). The synthetic world's pad frame (origin at sensel (0, 0), x along columns, y
along rows, z up, 1.25 mm pitch) is placed on PV's pad rectangle; the pressure field is
resampled onto PV's slightly different sensel spacing (235/185 x 135/105 mm) so that the
physical field under the hand is the same one the converter will read back; `pv_grid_maps`
writes given maps on PV's grid as they are instead.

`write_estimates` writes per-camera `hope` estimates with each camera's own noise (to test
multi-view fusion), NaN frames and implausible frames.
"""
from __future__ import annotations

import json
import pickle
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from converters.pvdb.release import FOLD_PARTICIPANTS, IMAGE_SIZE, KPA_PER_COUNT, SPLIT_OF_FOLDER
from hope_data.errors import HopeError
from hope_data.pad import PAD_COLS, PAD_EXTENT_X, PAD_EXTENT_Z, PAD_ROWS
from hope_data.synth import estimates_writer as est
from hope_data.synth.dataset import SPLITS, SynthDataset, Video, camera_hand
from hope_data.synth.sequence import SynthSequence
from hope_data.synth.world import PRESS_GRASPS

# what this release's synthetic sequences look like (hope_data.synth.world.make_sequences cycles kinds and grasps;
# "left_model": the MANO left model the release's fits use, mano.LEFT_MODELS; "fixed" where absent)
PLAN = {"name": "pvdb", "kinds": ("pad",), "grasps": PRESS_GRASPS, "cameras": 4, "style": "orbit", "left": 0.3}
FOLDS = {"train": "train_fold_1", "val": "val_fold_5", "test": "test"}  # the fold folder each split is written to

SYNTH_PITCH_M = 0.00125  # the synthetic world's sensel pitch
PV_COL_M, PV_ROW_M = PAD_EXTENT_Z / PAD_COLS, PAD_EXTENT_X / PAD_ROWS  # PV's sensel spacing on its pad rectangle
# Pad frame -> PV world: X = 0.149 - y, Y = -0.001 - z, Z = 0.016 + x (a proper rotation; "up" is -Y).
PAD_TO_PV_WORLD = np.array([[0.0, -1.0, 0.0, 0.149], [0.0, 0.0, -1.0, -0.001], [1.0, 0.0, 0.0, 0.016],
                            [0.0, 0.0, 0.0, 1.0]])


def pv_world_from_synth(seq: SynthSequence) -> np.ndarray:
    """(4, 4) synthetic-world -> PV-world transform for a pad sequence."""
    if seq.pad_to_world is None:
        raise ValueError(f"{seq.sequence_id}: not a pad sequence (pad_to_world is None)")
    return PAD_TO_PV_WORLD @ np.linalg.inv(seq.pad_to_world)


def resample_to_pv_grid(kpa: np.ndarray) -> np.ndarray:
    """(F, 105, 185) kPa on the 1.25 mm grid -> PV's grid (bilinear, zero outside)."""
    cols = np.arange(PAD_COLS) * PV_COL_M / SYNTH_PITCH_M
    rows = np.arange(PAD_ROWS) * PV_ROW_M / SYNTH_PITCH_M
    mx, my = np.meshgrid(cols.astype(np.float32), rows.astype(np.float32))
    return np.stack([cv2.remap(np.asarray(m, np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                               borderValue=0) for m in kpa])


def model_view_mm(world_to_cam: np.ndarray, pv_from_synth: np.ndarray) -> np.ndarray:
    mv = world_to_cam @ np.linalg.inv(pv_from_synth)
    mv[:3, 3] *= 1000.0
    return mv


def _frame_image(seq: SynthSequence, cam, t: int) -> bytes:
    if cam.images and t < len(cam.images) and cam.images[t]:
        if (cam.width, cam.height) == IMAGE_SIZE:
            return cam.images[t]
        img = cv2.imdecode(np.frombuffer(cam.images[t], np.uint8), cv2.IMREAD_COLOR)
        img = cv2.resize(img, IMAGE_SIZE, interpolation=cv2.INTER_LINEAR)
    else:  # no render: a flat frame with the frame number, enough for the layout
        img = np.full((IMAGE_SIZE[1], IMAGE_SIZE[0], 3), 90, np.uint8)
        cv2.putText(img, f"{seq.sequence_id} cam {cam.camera_id} t {t}", (40, 80), cv2.FONT_HERSHEY_SIMPLEX, 2,
                    (255, 255, 255), 3)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])
    assert ok
    return buf.tobytes()


def camera_intrinsics_out(cam) -> np.ndarray:
    """Intrinsics of the written 1920x1080 image (the synthetic camera scaled if it differs)."""
    sx, sy = IMAGE_SIZE[0] / cam.width, IMAGE_SIZE[1] / cam.height
    return np.diag([sx, sy, 1.0]) @ np.asarray(cam.K, np.float64)


def sequence_name(seq: SynthSequence) -> str:
    base = f"{seq.grasp}_{seq.sequence_id}".lower().replace("-", "_").replace(" ", "_")
    return f"{base}_{seq.hand.side}"


def write_sequence(seq_dir: Path, seq: SynthSequence, *, write_metadata: bool = True,
                   wrong_shape_frame: int | None = None, nan_force_frame: int | None = None,
                   truncated_jpeg: tuple[int, int] | None = None, pv_grid_kpa: np.ndarray | None = None) -> None:
    """One sequence folder. `truncated_jpeg` = (camera, frame) whose JPEG loses its second half;
    `pv_grid_kpa` (F, 105, 185): kPa already on PV's grid, written without resampling."""
    seq_dir.mkdir(parents=True, exist_ok=True)
    if seq.pad_pressure_kpa is None and pv_grid_kpa is None:
        raise ValueError(f"{seq.sequence_id}: no pad_pressure_kpa")
    n = seq.num_frames
    pv_from_synth = pv_world_from_synth(seq)
    calib = {}
    for c, cam in enumerate(seq.cameras):
        K = camera_intrinsics_out(cam)
        calib[str(c)] = {"ModelViewMatrix": model_view_mm(np.asarray(cam.world_to_cam, np.float64), pv_from_synth).tolist(),
                         "fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2],
                         **{k: 0.0 for k in ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")}}
        cdir = seq_dir / f"camera_{c}"
        cdir.mkdir(exist_ok=True)
        for t in range(n):
            data = _frame_image(seq, cam, t)
            if truncated_jpeg == (c, t):
                data = data[:len(data) // 2]
            (cdir / f"{t:05d}.jpg").write_bytes(data)
    kpa = resample_to_pv_grid(seq.pad_pressure_kpa) if pv_grid_kpa is None else np.asarray(pv_grid_kpa, np.float64)
    counts = (kpa / KPA_PER_COUNT).astype(np.float32)
    if nan_force_frame is not None:
        counts[nan_force_frame, 50, 90] = np.nan
    fdir = seq_dir / "force"
    fdir.mkdir(exist_ok=True)
    for t in range(n):
        arr = counts[t].T.copy() if t == wrong_shape_frame else counts[t]
        with open(fdir / f"{t:05d}.pkl", "wb") as f:
            pickle.dump(arr, f, protocol=4)
    if write_metadata:
        meta = {"num_cameras": len(seq.cameras), "num_frames": n, "timesteps": [t / seq.fps for t in range(n)],
                "participant": {"Skintone": "3", "Light Direction": "from the center"},
                "camera_calibrations": calib}
        (seq_dir / "metadata.json").write_text(json.dumps(meta, indent=1))


def write(out_dir, sequences: list[SynthSequence], *, split: str = "test", participant: str = "9099_test_person",
          missing_metadata: bool = False, wrong_shape_force: bool = False, no_side_name: bool = False,
          retake: bool = False, excluded_sequence: bool = False, nan_force: bool = False,
          truncated_jpeg: bool = False, pv_grid_maps: list | None = None) -> list[dict]:
    """Write every sequence under data/<split>/<participant>/; awkward cases are extra copies of the first.

    `pv_grid_maps[i]` (when given and not None): sequence i's kPa on PV's grid, written as is.
    Returns one record per written sequence: unit id, sequence name, index into `sequences`, and
    the awkward case it carries ("" for a clean one); `truncated_jpeg` records its (camera, frame).
    """
    data = Path(out_dir) / "data" / split / participant
    written = []
    maps = list(pv_grid_maps) if pv_grid_maps is not None else [None] * len(sequences)

    def emit(seq, name, index, case, **kw):
        write_sequence(data / name, seq, pv_grid_kpa=maps[index], **kw)
        written.append({"unit": f"{split}/{participant}/{name}", "name": name, "index": index, "case": case,
                        "participant": participant, "split": split, **kw})

    for i, seq in enumerate(sequences):
        emit(seq, sequence_name(seq), i, "")
    if not sequences:
        return written
    first, name0 = sequences[0], sequence_name(sequences[0])
    last = first.num_frames - 1
    if nan_force:
        emit(first, f"{name0}_nanforce", 0, "nan_force", nan_force_frame=min(1, last))
    if truncated_jpeg:
        emit(first, f"{name0}_badjpeg", 0, "truncated_jpeg", truncated_jpeg=(len(first.cameras) - 1, last))
    if missing_metadata:
        emit(first, f"{name0}_nometa", 0, "missing_metadata", write_metadata=False)
    if wrong_shape_force:
        emit(first, f"{name0}_badforce", 0, "wrong_shape_force", wrong_shape_frame=min(1, first.num_frames - 1))
    if no_side_name:
        emit(first, f"{first.grasp}_{first.sequence_id}_noside".replace("left", "l").replace("right", "r"), 0, "no_side")
    if retake:
        emit(first, f"{name0}_retake", 0, "retake")
    if excluded_sequence:
        emit(first, f"calibration_{first.hand.side}", 0, "excluded")
    return written


def _random_vectors(n: int, length: float, rng) -> np.ndarray:
    """n vectors of exactly `length` in uniformly random directions (rotation vectors or offsets)."""
    axis = rng.normal(size=(n, 3))
    return axis / np.linalg.norm(axis, axis=1, keepdims=True) * length


def write_estimates(out_dir, seq: SynthSequence, name: str, mano_dir, *, participant: str = "9099_test_person",
                    noise=None, seed: int = 0, missing_frames=None, nan_frames=None,
                    implausible_frames=None) -> list[Path]:
    """`hope` estimates of every camera of `seq` (ESTIMATES/<participant>/<name>/camera_<c>.npz), each
    camera with its own error: noise[c] = (rotation_rad, translation_m) composes the global orientation
    with a rotation of exactly rotation_rad about a random axis, adds Gaussian noise of that standard
    deviation to each finger joint, and moves the hand by exactly translation_m in a random
    direction, independently per frame (no noise: the ground truth). The frame cases are
    {camera: frames}: missing (no estimate), NaN parameters, and implausible (a translation of
    10 km, which no hand at the pad has)."""
    paths = []
    for c, cam in enumerate(seq.cameras):
        h = est.hand_in_camera(seq.hand, np.asarray(cam.world_to_cam, np.float64), mano_dir)
        rot, shift = (noise[c] if noise is not None else (0.0, 0.0))
        rng = np.random.default_rng([seed, c])
        n = len(h.transl)
        go, hp, transl = h.global_orient.copy(), h.hand_pose.copy(), h.transl.copy()
        if rot:
            go = (Rotation.from_rotvec(_random_vectors(n, rot, rng)) * Rotation.from_rotvec(go)).as_rotvec()
            hp = hp + rng.normal(0, rot, hp.shape)
        if shift:
            transl = transl + _random_vectors(n, shift, rng)
        frames = lambda cases: list((cases or {}).get(c, ()))  # noqa: E731
        transl[frames(implausible_frames)] = [0.0, 0.0, 1.0e4]
        noisy = est.CameraHand(h.side, go, hp, h.betas, transl, h.present, h.vertices)
        path = Path(out_dir) / participant / name / f"camera_{c}.npz"
        paths.append(est.write_hope(path, noisy, missing=frames(missing_frames), nan_frames=frames(nan_frames)))
    return paths


def write_camera_estimates(out_dir, sequences, *, fmt: str, mano_dir, names: list[str] | None = None,
          participant: str = "9099_test_person", noise="none", seed: int = 0,
          missing_frames=(), nan_frames=(), extra_frames: int = 0, **kw) -> list[Path]:
    """Estimates for every camera of every sequence, laid out as the PVDB converter reads them:
    `<out>/<participant>/<sequence name>/camera_<c>.npz` (or `camera_<c>/` for HaWoR)."""
    paths = []
    for i, seq in enumerate(sequences):
        name = names[i] if names else sequence_name(seq)
        for c, cam in enumerate(seq.cameras):
            h = est.hand_in_camera(seq.hand, np.asarray(cam.world_to_cam, np.float64), mano_dir)
            paths.append(est.write_video(Path(out_dir) / participant / name / f"camera_{c}", fmt, h,
                                     camera_intrinsics_out(cam), IMAGE_SIZE, mano_dir, noise=noise,
                                     seed=seed + 1000 * i + c, missing=missing_frames, nan_frames=nan_frames,
                                     extra_frames=extra_frames, **kw))
    return paths


def release_constraints(index: int, width: int = 640, height: int = 480) -> dict:
    return {}  # PVDB's hands are reconstructor estimates ("fixed" left model); its cameras vary per recording


# ------------------------------------------------------------------------------------------------
# the dataset hope-synth writes: splits as the release states them, the videos that get estimates


def write_dataset(raw, seqs, splits, mano_dir, flags):
    """Write ``seqs`` as a dataset with the given splits, stated as the release states them; returns the
    dataset's description and the videos that get estimates."""
    if "split" in flags or "participant" in flags:  # one fold folder of the user's choosing
        groups = [(flags.get("split", "test"), flags.get("participant", "9099_test_person"), list(range(len(seqs))))]
        flags = {k: v for k, v in flags.items() if k not in ("split", "participant")}
    else:
        groups = [(FOLDS[s], FOLD_PARTICIPANTS[FOLDS[s]].split()[0], [i for i, x in enumerate(splits) if x == s])
                  for s in SPLITS]
    videos, records, counts = [], [], {s: 0 for s in SPLITS}
    example, example_split = None, None
    for fold, participant, idx in groups:
        if not idx:
            continue
        recs = write(raw, [seqs[i] for i in idx], split=fold, participant=participant, **flags)
        flags = {}  # awkward copies once, of the first sequence written
        split = SPLIT_OF_FOLDER.get(fold, fold)
        counts[split] = counts.get(split, 0) + len(idx)
        for r in recs:
            seq = seqs[idx[r["index"]]]
            if example is None or (split == "test" and example_split != "test"):  # a held-out video if there is one
                example, example_split = (raw / "data" / r["unit"] / "camera_0", len(videos), float(seq.fps)), split
            for c, cam in enumerate(seq.cameras):
                videos.append(Video(f"{participant}/{r['name']}/camera_{c}", camera_hand(seq.hand, cam.world_to_cam, mano_dir),
                                    camera_intrinsics_out(cam), IMAGE_SIZE))
        records += recs
    args = ["pvdb", raw, "STORE", "--mano-dir", mano_dir]
    # the converter cannot read the rate from the files (their timesteps have no unit): it is told
    rates = sorted({float(s.fps) for s in seqs})
    if len(rates) != 1:
        raise HopeError(f"{raw}: PVDB's converter takes one frame rate (--fps); the sequences have {rates}")
    args += ["--fps", f"{rates[0]:g}"]
    return SynthDataset("pvdb", raw, mano_dir, counts, args, records=records, example=example), videos


def without_estimates(ds: SynthDataset) -> None:
    ds.notes.append("no estimates written: the PVDB converter needs --estimates (PVDB ships no hand pose)")

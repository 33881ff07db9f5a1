"""Write synthetic pad sequences in PressureVisionDB's raw layout (../shared/formats/pvdb.md).

`data/<split>/<participant>/<sequence>/metadata.json`, `camera_<c>/<t:05d>.jpg` (1920x1080, as
PV's reader assumes), `force/<t:05d>.pkl` (a pickled float32 (105, 185) array of raw counts,
kPa * 2.7125). The synthetic world's pad frame (origin at sensel (0, 0), x along columns, y
along rows, z up, 1.25 mm pitch) is placed on PV's pad rectangle; the pressure field is
resampled onto PV's slightly different sensel spacing (235/185 x 135/105 mm) so that the
physical field under the hand is the same one the converter will read back.
"""
from __future__ import annotations

import json
import pickle
from pathlib import Path

import cv2
import numpy as np

from hope_data.synth.sequence import SynthSequence

PAD_ROWS, PAD_COLS = 105, 185
SYNTH_PITCH_M = 0.00125
PV_COL_M, PV_ROW_M = 0.235 / 185, 0.135 / 105
KPA_PER_COUNT = 1.0 / 1736.0 / 0.00125 ** 2 / 1000.0
IMAGE_SIZE = (1920, 1080)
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
                   wrong_shape_frame: int | None = None) -> None:
    seq_dir.mkdir(parents=True, exist_ok=True)
    if seq.pad_pressure_kpa is None:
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
            (cdir / f"{t:05d}.jpg").write_bytes(_frame_image(seq, cam, t))
    counts = (resample_to_pv_grid(seq.pad_pressure_kpa) / KPA_PER_COUNT).astype(np.float32)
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
          retake: bool = False, excluded_sequence: bool = False) -> list[dict]:
    """Write every sequence under data/<split>/<participant>/; awkward cases are extra copies of the first.

    Returns one record per written sequence: unit id, sequence name, index into `sequences`, and
    the awkward case it carries ("" for a clean one).
    """
    data = Path(out_dir) / "data" / split / participant
    written = []

    def emit(seq, name, index, case, **kw):
        write_sequence(data / name, seq, **kw)
        written.append({"unit": f"{split}/{participant}/{name}", "name": name, "index": index, "case": case,
                        "participant": participant, "split": split})

    for i, seq in enumerate(sequences):
        emit(seq, sequence_name(seq), i, "")
    if not sequences:
        return written
    first, name0 = sequences[0], sequence_name(sequences[0])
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


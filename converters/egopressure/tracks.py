"""One camera's track of an EgoPressure sequence: the frames that camera kept (joined on `frame`), the MANO
inputs re-expressed in its frame, the labels of the world hand, and the per-frame arrays beside them."""
from __future__ import annotations

import numpy as np

from converters.egopressure.cameras import CameraCalibration, ego_world_to_camera, jpeg_size
from converters.egopressure.release import EGO, FPS
from converters.egopressure.sequence import SequenceLabels
from hope_data.checks import check_jpeg
from hope_data.store import FrameArraySpec, Track

REFINED_ARRAY = "egopressure/vertices_refined"
UV_ARRAY = "egopressure/uv_pressure_kpa"
PAD_ARRAY = "egopressure/pad_pressure_kpa"
POSE_ARRAY = "egopressure/world_to_camera"
FRAME_ARRAYS = {
    # the released (refined) mesh in this camera's frame, metres: nominal MANO of the mano_* inputs is ~1 mm off it
    REFINED_ARRAY: FrameArraySpec(np.float32, (778, 3), ("frame", "vertex", "xyz"), float("nan"), 64),
    # the UV-sampled kPa at every vertex (dorsal and unsensed ones too), NaN on frames without a map
    UV_ARRAY: FrameArraySpec(np.float32, (778,), ("frame", "vertex"), float("nan"), 256),
    # the cross-check: the Sensel cell under each vertex near the pad, NaN elsewhere
    PAD_ARRAY: FrameArraySpec(np.float32, (778,), ("frame", "vertex"), float("nan"), 256),
    # world (pad frame, metres) -> this camera, per frame (the ego camera moves)
    POSE_ARRAY: FrameArraySpec(np.float64, (4, 4), ("frame", "row", "col"), float("nan"), 4096),
}


def usable_images(frames: np.ndarray, images: list[bytes], calib: CameraCalibration, decode: bool):
    """(kept frames, kept images, {frame: why}) where a frame whose JPEG fails the check, or whose size is not the
    calibration's, is dropped like a frame the camera never captured."""
    keep, bad = [], {}
    for i, data in enumerate(images):
        why = check_jpeg(data, decode=decode)
        if why is None and jpeg_size(data) != calib.size:
            why = f"JPEG is {jpeg_size(data)}, the calibration's ImageSizeX/Y {calib.size}"
        if why is None:
            keep.append(i)
        else:
            bad[int(frames[i])] = why
    return frames[keep], [images[i] for i in keep], bad


def camera_poses(labels: SequenceLabels, calib: CameraCalibration, rows: np.ndarray, found: np.ndarray) -> np.ndarray:
    """(n, 4, 4) world -> camera for the camera's frames (NaN for an ego frame with no annotation row)."""
    n = len(rows)
    if calib.token != EGO:
        return np.repeat(calib.world_to_camera_m[None], n, 0)
    anno = labels.anno
    out = np.full((n, 4, 4), np.nan)
    out[found] = ego_world_to_camera(anno.ego_R[rows[found]].astype(np.float64),
                                     anno.ego_T[rows[found]].astype(np.float64), anno.path, anno.frames[rows[found]])
    return out


def camera_track(unit: str, side: str, split: str, calib: CameraCalibration, frames: np.ndarray, images: list[bytes],
                 labels: SequenceLabels, rest_wrist, meta: dict) -> Track:
    from hope_data.mano import transform_mano_to_frame

    anno = labels.anno
    rows, found = anno.rows_of(frames)
    w2c = camera_poses(labels, calib, rows, found)
    ok = found & anno.annotated[rows] & np.isfinite(w2c).all((1, 2))
    r = rows[ok]
    R, t = w2c[ok, :3, :3], w2c[ok, :3, 3]
    fr = Track.empty_labels(len(frames))
    pose = anno.full_pose[r].astype(np.float64)
    orient, transl = transform_mano_to_frame(pose[:, :3], anno.transl[r], R, t, rest_wrist(anno.betas[r]))
    fr["mano_valid"][:] = ok
    fr["mano_global_orient"][ok], fr["mano_transl"][ok] = orient, transl
    fr["mano_hand_pose"][ok], fr["mano_betas"][ok] = pose[:, 3:], anno.betas[r]
    for name in ("pressure", "contact"):
        fr[name][ok] = getattr(labels, name)[r]
    fr["pressure_valid"][ok] = fr["contact_valid"][ok] = labels.valid[r]
    fr["camera_K"][:] = calib.K
    fr["source_frame"][:] = frames
    fr["timestamp_ns"][:] = np.round((frames - 1) * (1e9 / FPS)).astype(np.int64)
    refined = np.full((len(frames), 778, 3), np.nan, np.float32)
    refined[ok] = np.einsum("nij,nvj->nvi", R, anno.vertices[r].astype(np.float64)) + t[:, None]
    extra = {REFINED_ARRAY: refined, UV_ARRAY: _rows(labels.uv_kpa, rows, found),
             PAD_ARRAY: _rows(labels.pad_kpa, rows, found), POSE_ARRAY: w2c}
    track_meta = {**meta, "camera_token": calib.token, "frames_without_annotation_row": int((~found).sum())}
    if calib.world_to_camera_m is not None:
        track_meta["world_to_camera_m"] = calib.world_to_camera_m.tolist()
    return Track(track_id=f"{unit}/cam-{calib.token}", split=split, side=side, camera=f"cam-{calib.token}",
                 sequence=unit, frames=fr, images=images, meta=track_meta, extra=extra)


def _rows(values: np.ndarray, rows: np.ndarray, found: np.ndarray) -> np.ndarray:
    out = np.full((len(rows), *values.shape[1:]), np.nan, np.float32)
    out[found] = values[rows[found]]
    return out

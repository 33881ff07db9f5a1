"""One PVDB camera's track: its frames (the hand it gets, expressed in its camera frame, and the labels lifted
onto that hand; a frame without a usable image keeps neither) and its meta."""
from __future__ import annotations

import numpy as np

from converters.pvdb.estimates import pose_mano
from converters.pvdb.fusion import TrackHand
from converters.pvdb.release import CONTACT_KPA, SPLIT_OF_FOLDER
from hope_data.pad import PadCamera
from hope_data.store import Track

DISTORTION_KEYS = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")
ROUNDTRIP_KEYS = ("contact_intersection", "contact_union", "volume_min", "volume_max")


def camera_frames(h: TrackHand, cam: PadCamera, unusable: dict[int, str], n: int, fps: float, rest_wrist
                  ) -> tuple[dict, np.ndarray, np.ndarray]:
    """The frames of one camera's track, the labels' pad round-trip terms summed over its frames, and its frame
    mask (the hand's frames with a usable image)."""
    from hope_data.mano import transform_mano_to_frame

    go_c, transl_c = transform_mano_to_frame(h.global_orient, h.transl, cam.R, cam.t, rest_wrist(h.betas))
    keep = h.valid.copy()
    keep[list(unusable)] = False  # no image, no input: the frame is masked in this camera
    fr = Track.empty_labels(n)
    fr["pressure"] = np.where(keep[:, None], h.pressure, 0).astype(np.float32)
    fr["pressure_valid"] = h.pressure_valid & keep[:, None]
    fr["contact"] = fr["pressure_valid"] & (fr["pressure"] > CONTACT_KPA)
    fr["contact_valid"] = fr["pressure_valid"].copy()
    for key, value in (("mano_global_orient", go_c), ("mano_hand_pose", h.hand_pose), ("mano_betas", h.betas),
                       ("mano_transl", transl_c)):
        fr[key] = np.where(keep[:, None], value, 0).astype(np.float32)
    fr["mano_valid"] = keep
    fr["camera_K"] = np.broadcast_to(cam.K.astype(np.float32), (n, 3, 3)).copy()
    fr["source_frame"] = np.arange(n, dtype=np.int64)
    fr["timestamp_ns"] = np.round(np.arange(n) * 1e9 / fps).astype(np.int64)
    return fr, np.where(keep[:, None], h.roundtrip_terms, h.zero_terms).sum(0), keep


def stored_hand_world(layer, frames: dict, cam: PadCamera, keep: np.ndarray) -> np.ndarray:
    """What a reader gets: the stored float32 hand, posed and moved back to the world frame (F, 778, 3)."""
    return cam.to_world(pose_mano(layer, frames["mano_global_orient"], frames["mano_hand_pose"],
                                  frames["mano_betas"], frames["mano_transl"], keep)).astype(np.float32)


def camera_track(unit: str, side: str, c: str, cam: PadCamera, frames: dict, ceiling: np.ndarray,
                 images: list[bytes], meta: dict, sequence_meta: dict, extra: dict[str, np.ndarray]) -> Track:
    """Camera c's track of sequence `unit`; `sequence_meta` is what every camera's track of it records
    (estimates, notes, checks: per camera, keyed by c); `extra`: its per-frame arrays (extras.track_extra)."""
    fold, participant, sequence = unit.split("/")
    participant_meta = meta.get("participant", {}) if isinstance(meta.get("participant"), dict) else {}
    calib = meta["camera_calibrations"][c]
    s = sequence_meta
    return Track(
        track_id=f"{participant}/{sequence}/camera_{c}", split=SPLIT_OF_FOLDER[fold], side=side, camera=str(c),
        sequence=f"{participant}/{sequence}", frames=frames, images=images, extra=extra,
        meta={"participant": participant, "fold": fold, "action": sequence,
              "skintone": participant_meta.get("Skintone"),
              "light_direction": participant_meta.get("Light Direction"),
              "distortion": {k: calib.get(k) for k in DISTORTION_KEYS},
              "world_to_camera_m": np.vstack([np.hstack([cam.R, cam.t[:, None]]), [0, 0, 0, 1]]),
              "pad_up_sign": cam.up, "estimates": str(s["estimates"][c]), "estimates_notes": s["notes"][c],
              "negative_force_counts": s["negative"], "fusion": s["fusion"],
              "pad_roundtrip": dict(zip(ROUNDTRIP_KEYS, ceiling.tolist())) | {"maps": len(frames["mano_valid"])},
              "raw_value_checks": {"implausible_estimate_frames": s["implausible"][c].tolist(),
                                   "unusable_jpegs": {str(t): why for t, why in s["unusable"][c].items()}}})

"""Raw values checked before they become labels: JPEGs, MANO inputs, and the masking that follows.

Shared by every converter (and by `hope-convert validate` for images). A bad frame is masked, a
bad image costs its track, never a plausible zero:
- `check_jpeg(data)`: why a JPEG is unusable (no start marker, truncated, does not decode, damaged entropy-coded
  data), or None; `decode_jpeg_strict(data)` its pixels, refusing what libjpeg only warns about.
- `finite_mano_mask(frames)`: frames whose MANO inputs are finite and physically plausible
  (`plausible_mano` on raw arrays); `plausible_rigid(R, t)` for object poses.
- `mask_mano(frames, bad)`, `mask_labels(frames, bad)`, `mask_frames(frames, bad)`: set a frame's
  MANO and/or its labels to the schema's "absent" values and clear their masks, consistently.
- `unit_tracks(unit, tracks, skipped)`: the tracks of a unit that could be made; the ones that could
  not are recorded in each survivor's meta (`skipped_tracks`) and on stderr.
- `VALUE_RULES`: the one table of value rules for stored frames, used where data enters the store
  (the writer, `hope_data.store.check_track_content`) and where it leaves it (`Store.clip`, the
  shard reader and `verify`): `value_defects(frames)` lists the rules a block of frames breaks,
  `check_values(frames, where)` raises the first. A digest proves a clip is what was packed, not
  that it is sane; these rules do.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Callable

import numpy as np

from hope_data.errors import HopeError

JPEG_START = b"\xff\xd8"
JPEG_END = b"\xff\xd9"
END_WINDOW = 64  # bytes at the end of a JPEG searched for its end-of-image marker
# Bounds far outside any real hand, so only unit errors and garbage are caught: a MANO
# translation beyond 10 m from the camera, a rotation vector longer than two full turns,
# or a shape coefficient beyond 20 standard deviations.
MAX_TRANSL_M = 10.0
MAX_ROTVEC_RAD = 4 * np.pi
MAX_ABS_BETA = 20.0
MAX_PRESSURE = 1e6          # in the store's unit (kPa or relative): far above any hand (1 GPa)
MAX_CAMERA_PX = 1e6         # focal length and principal point of camera_K, pixels
MAX_ABS_TIMESTAMP_NS = 2 ** 62  # ~146 years from the epoch; INT64_MIN (a NaN cast to int64) is outside
LABEL_FIELDS = ("pressure", "pressure_valid", "contact", "contact_valid", "object_distance_mm")
MANO_PARAMS = ("mano_hand_pose", "mano_global_orient", "mano_transl", "mano_betas")


def decode_jpeg_strict(data: bytes, *, grey: bool = False, eighth: bool = False) -> tuple[np.ndarray | None, str]:
    """(pixels, "") or (None, libjpeg's reason): a JPEG decoded by libjpeg-turbo (simplejpeg) with its
    warnings taken as errors. OpenCV (and Pillow) return an image for damaged entropy-coded data (flipped
    bytes, a missing middle, zeros): libjpeg only warns ("Corrupt JPEG data: ...") and fills the rest with
    grey, a plausible frame. Colour comes as BGR (the converters' OpenCV order), `grey` as (H, W, 1);
    `eighth` decodes at 1/8 scale, which still reads every entropy-coded byte but skips most of the inverse
    DCT (about a third of a full decode). EXIF orientation is ignored, as the raw pixels."""
    import simplejpeg

    scale = {"min_height": 1, "min_width": 1, "min_factor": 8} if eighth else {}
    try:
        return simplejpeg.decode_jpeg(data, "GRAY" if grey else "BGR", strict=True, **scale), ""
    except ValueError as e:  # libjpeg's error or warning, one line
        return None, " ".join(str(e).split())[:160]


def check_jpeg(data: bytes, *, decode: bool = True, expect_size: tuple[int, int] | None = None) -> str | None:
    """None for a usable JPEG, else the reason in a few words.

    The start and end-of-image markers are checked first (the end within the last END_WINDOW bytes:
    encoders and fixed-size HDF5 storage may pad after it; FF D9 cannot occur inside entropy-coded
    data). Then the whole image is decoded at 1/8 scale with libjpeg's warnings as errors
    (`decode_jpeg_strict`), so damaged entropy-coded data is refused, not stored as a grey-filled frame.
    `decode=False` checks the markers only; `expect_size=(width, height)` also refuses an image of
    another size (read from the frame header).
    """
    if len(data) < 4 or data[:2] != JPEG_START:
        return "not a JPEG (no FF D8 start-of-image marker)"
    if data.find(JPEG_END, max(len(data) - END_WINDOW, 0)) < 0:
        return f"truncated JPEG (no FF D9 end-of-image marker, {len(data)} bytes)"
    if not decode:
        return None
    img, why = decode_jpeg_strict(data, grey=True, eighth=True)
    if img is None or img.size == 0:
        return f"JPEG does not decode ({why})" if why else "JPEG does not decode"
    if expect_size is not None:
        import simplejpeg

        height, width = simplejpeg.decode_jpeg_header(data)[:2]
        if (width, height) != tuple(expect_size):
            return f"JPEG is {width}x{height}, expected {expect_size[0]}x{expect_size[1]}"
    return None


def _rotvec_norms(values: np.ndarray) -> np.ndarray:
    return np.linalg.norm(values.reshape(values.shape[0], -1, 3), axis=-1)


def plausible_mano(global_orient, hand_pose, betas, transl) -> np.ndarray:
    """(F,) True where all four MANO inputs are finite and inside the plausibility bounds."""
    go, hp = np.asarray(global_orient, np.float64), np.asarray(hand_pose, np.float64)
    be, tr = np.asarray(betas, np.float64), np.asarray(transl, np.float64)
    n = go.shape[0]
    finite = np.ones(n, bool)
    for a in (go, hp, be, tr):
        finite &= np.isfinite(a.reshape(n, -1)).all(1)
    with np.errstate(invalid="ignore", over="ignore"):
        ok = ((_rotvec_norms(go) <= MAX_ROTVEC_RAD).all(1) & (_rotvec_norms(hp) <= MAX_ROTVEC_RAD).all(1)
              & (np.abs(be) <= MAX_ABS_BETA).all(1) & (np.linalg.norm(tr, axis=1) <= MAX_TRANSL_M))
    return finite & ok


def plausible_rigid(rotation, translation_m, *, tol: float = 1e-3) -> np.ndarray:
    """(F,) True where a rigid pose (rotation (F, 3, 3), translation (F, 3) metres) is finite, a proper
    rotation within `tol` and within MAX_TRANSL_M of the camera/world origin."""
    r, t = np.asarray(rotation, np.float64), np.asarray(translation_m, np.float64)
    n = r.shape[0]
    finite = np.isfinite(r.reshape(n, -1)).all(1) & np.isfinite(t.reshape(n, -1)).all(1)
    r = np.where(finite[:, None, None], r, np.eye(3))
    t = np.where(finite[:, None], t, 0.0)
    orthonormal = np.abs(np.einsum("fji,fjk->fik", r, r) - np.eye(3)).max(axis=(1, 2)) <= tol
    return finite & orthonormal & (np.linalg.det(r) > 0) & (np.linalg.norm(t, axis=1) <= MAX_TRANSL_M)


def finite_mano_mask(frames: dict) -> np.ndarray:
    """(F,) True where a track's MANO fields are finite and plausible (whatever `mano_valid` says)."""
    return plausible_mano(frames["mano_global_orient"], frames["mano_hand_pose"], frames["mano_betas"],
                          frames["mano_transl"])


def mask_mano(frames: dict, bad) -> None:
    """Frames `bad` ((F,) bool) lose their MANO inputs: mano_valid false, parameters zero."""
    bad = np.asarray(bad, bool)
    frames["mano_valid"][bad] = False
    for name in MANO_PARAMS:
        frames[name][bad] = 0


def mask_labels(frames: dict, bad) -> None:
    """Frames `bad` lose every label: masks false, pressure 0, contact false, distance NaN."""
    bad = np.asarray(bad, bool)
    for name in ("pressure_valid", "contact", "contact_valid"):
        frames[name][bad] = False
    frames["pressure"][bad] = 0
    frames["object_distance_mm"][bad] = np.nan


def mask_frames(frames: dict, bad) -> None:
    """Frames `bad` lose their MANO inputs and their labels (labels computed from that MANO)."""
    mask_mano(frames, bad)
    mask_labels(frames, bad)


def unit_tracks(unit: str, tracks: list, skipped: dict[str, str]) -> list:
    """The tracks of `unit` that could be made. Each skipped one (track id -> reason) is printed as a
    warning and listed in every survivor's `meta['skipped_tracks']`, so `info` can show it; when
    none survived, the unit fails with every reason."""
    if not tracks:
        reasons = "; ".join(f"{k}: {v}" for k, v in sorted(skipped.items())) or "no track in the raw files"
        raise HopeError(f"{unit}: no track could be made ({reasons})")
    for track_id, why in sorted(skipped.items()):
        print(f"warning: {unit}: track {track_id} skipped: {why}", file=sys.stderr)
    if skipped:
        for t in tracks:
            t.meta["skipped_tracks"] = dict(sorted(skipped.items()))
    return tracks


# ---------------------------------------------------------------- the value rule table
@dataclass(frozen=True)
class ValueRule:
    """One rule of stored values: `bad(frames)` gives (F,) True at the frames that break it."""

    field: str                 # the field the message names
    needs: tuple[str, ...]     # the fields it reads (a rule applies where all of them are present)
    says: str                  # what must hold, for the message
    bad: Callable[[dict], np.ndarray]


def _per_frame(mask: np.ndarray) -> np.ndarray:
    mask = np.asarray(mask, bool)
    return mask.reshape(mask.shape[0], -1).any(1) if mask.ndim > 1 else mask


def _pressure_bad(f: dict) -> np.ndarray:
    p, pv = np.asarray(f["pressure"]), np.asarray(f["pressure_valid"], bool)
    return _per_frame(pv & ~((p >= 0) & (p <= MAX_PRESSURE)))  # NaN fails both comparisons (no warning)


def _distance_bad(f: dict) -> np.ndarray:
    d = np.asarray(f["object_distance_mm"])
    if d.dtype == np.float16:  # on the bits: float16 arithmetic is slow in numpy
        bits = d.view(np.uint16)
        mag = bits & 0x7FFF
        negative = ((bits & 0x8000) != 0) & (mag != 0) & (mag <= 0x7C00)  # -0.0 is fine, -NaN is NaN
        return _per_frame(negative | (bits == 0x7C00))  # and +inf
    return _per_frame((d < 0) | np.isposinf(d))  # NaN is "not computed"


def _camera_bad(f: dict) -> np.ndarray:
    k = np.asarray(f["camera_K"])
    k = k.reshape(k.shape[0], 9)
    zero = ~k.any(1)
    fx, fy, cx, cy = k[:, 0], k[:, 4], k[:, 2], k[:, 5]
    ok = np.isfinite(k).all(1) & (fx > 0) & (fy > 0) & (fx <= MAX_CAMERA_PX) & (fy <= MAX_CAMERA_PX) \
        & (np.abs(cx) <= MAX_CAMERA_PX) & (np.abs(cy) <= MAX_CAMERA_PX)
    return ~(zero | ok)


def _mano_bad(f: dict) -> np.ndarray:
    valid = np.asarray(f["mano_valid"], bool)
    if not valid.any():
        return valid
    # a fast float32 screen (NaN and inf fail every comparison), confirmed by finite_mano_mask (float64)
    # on the frames it flags, so the readers and the writer agree exactly
    go, hp = np.asarray(f["mano_global_orient"]), np.asarray(f["mano_hand_pose"])
    be, tr = np.asarray(f["mano_betas"]), np.asarray(f["mano_transl"])
    r2 = np.float32(MAX_ROTVEC_RAD * 0.999) ** 2
    ok = (np.einsum("fi,fi->f", go, go) <= r2) & (np.abs(be).max(1) <= MAX_ABS_BETA * 0.999) \
        & (np.einsum("fi,fi->f", tr, tr) <= np.float32(MAX_TRANSL_M * 0.999) ** 2)
    h = hp.reshape(hp.shape[0], -1, 3)
    ok &= np.einsum("fji,fji->fj", h, h).max(1) <= r2
    suspect = valid & ~ok
    if not suspect.any():
        return suspect
    idx = np.flatnonzero(suspect)
    sub = {name: np.asarray(f[name])[idx] for name in MANO_PARAMS}
    suspect[idx] = ~finite_mano_mask(sub)
    return suspect


VALUE_RULES: tuple[ValueRule, ...] = (
    ValueRule("pressure", ("pressure", "pressure_valid"),
              f"finite, >= 0 and <= {MAX_PRESSURE:g} where pressure_valid is true", _pressure_bad),
    ValueRule("pressure", ("pressure", "pressure_valid"), "0 where pressure_valid is false",
              lambda f: _per_frame(~np.asarray(f["pressure_valid"], bool) & (np.asarray(f["pressure"]) != 0))),
    ValueRule("contact", ("contact", "contact_valid"), "false where contact_valid is false",
              lambda f: _per_frame(np.asarray(f["contact"], bool) & ~np.asarray(f["contact_valid"], bool))),
    ValueRule("object_distance_mm", ("object_distance_mm",), "NaN (not computed) or finite and >= 0", _distance_bad),
    ValueRule("mano_valid", ("mano_valid", *MANO_PARAMS),
              f"false where the MANO inputs are NaN or implausible (|transl| > {MAX_TRANSL_M:g} m, a rotation "
              f"beyond {MAX_ROTVEC_RAD:.4g} rad, |beta| > {MAX_ABS_BETA:g})", _mano_bad),
    ValueRule("camera_K", ("camera_K",),
              f"all zero (no camera) or finite with 0 < fx, fy <= {MAX_CAMERA_PX:g} px and |cx|, |cy| <= "
              f"{MAX_CAMERA_PX:g} px", _camera_bad),
    ValueRule("timestamp_ns", ("timestamp_ns",), "within +-2**62 ns (a NaN time cast to int64 is -2**63)",
              lambda f: np.abs(np.asarray(f["timestamp_ns"], np.int64).astype(np.float64)) > MAX_ABS_TIMESTAMP_NS),
)


def _all_good(f: dict) -> bool:
    """A cheap screen of every rule at once (a few whole-array operations a field, for the readers' hot
    path): True only if no rule of VALUE_RULES is broken; False sends value_defects to the rules themselves."""
    if "pressure" in f and "pressure_valid" in f:
        p, pv = np.asarray(f["pressure"]), np.asarray(f["pressure_valid"], bool)
        if p.size:
            q = np.where(pv, p, 0)  # NaN where valid stays NaN and fails the comparisons below
            if not (np.array_equal(q, p) and q.min() >= 0 and q.max() <= MAX_PRESSURE):
                return False
    if "contact" in f and "contact_valid" in f:
        if np.any(np.asarray(f["contact"], bool) > np.asarray(f["contact_valid"], bool)):
            return False
    if "object_distance_mm" in f:
        d = np.asarray(f["object_distance_mm"])
        if d.dtype == np.float16:
            bits = d.view(np.uint16)
            if np.any((bits > 0x8000) & (bits <= 0xFC00)) or np.any(bits == 0x7C00):
                return False
        elif _distance_bad(f).any():
            return False
    if "timestamp_ns" in f:
        t = np.asarray(f["timestamp_ns"])
        if t.size and not (t.min() >= -MAX_ABS_TIMESTAMP_NS and t.max() <= MAX_ABS_TIMESTAMP_NS):
            return False
    for rule in VALUE_RULES[4:6]:  # MANO and camera_K: per frame, small
        if all(name in f for name in rule.needs) and rule.bad(f).any():
            return False
    return True


def value_defects(frames: dict, first_frame: int = 0) -> list[str]:
    """Each rule of VALUE_RULES the frames break, as "field 'X' at frame i (n frames) is not <rule>".

    Rules whose fields are not all in `frames` are skipped (a reader may hold a subset);
    `first_frame` numbers the frames in the message.
    """
    if _all_good(frames):
        return []
    out = []
    for rule in VALUE_RULES:
        if not all(name in frames for name in rule.needs):
            continue
        bad = np.flatnonzero(rule.bad(frames))
        if bad.size:
            out.append(f"field '{rule.field}' at frame {first_frame + int(bad[0])} ({bad.size} frame"
                       f"{'s' if bad.size > 1 else ''}) is not {rule.says}")
    return out


def check_values(frames: dict, where: str, first_frame: int = 0) -> None:
    """HopeError naming `where` and the first rule of VALUE_RULES the frames break."""
    defects = value_defects(frames, first_frame)
    if defects:
        raise HopeError(f"{where}: {defects[0]}")

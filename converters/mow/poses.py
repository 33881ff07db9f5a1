"""MOW's poses.json: its entries, read and checked (``MowEntry``), and the placement their poses mean (``place``)."""
from __future__ import annotations

import functools
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hope_data.errors import HopeError

POSES_FILE = "poses.json"
_ID_RE = re.compile(r"^[A-Za-z0-9_.-]+$")  # track ids allow [A-Za-z0-9_.:/-]
_VECTOR_FIELDS = {"hand_pose": 48, "trans": 3, "hand_R": 9, "hand_t": 3, "R": 9, "t": 3}
_SCALE_FIELDS = ("hand_s", "s")


@dataclass
class MowEntry:
    """One validated poses.json entry (numbers as float64). Its structure is checked (fields, lengths,
    types); a hand or object pose with NaN or implausible values is kept, its problems listed, so
    that the image stays a sample (HACO's evaluation scores every listed image)."""

    index: int
    image_id: str
    obj_instance: str
    obj_name: str
    hand_pose: np.ndarray  # (48,)
    trans: np.ndarray  # (3,)
    hand_R: np.ndarray  # (3, 3), applied as v @ hand_R
    hand_t: np.ndarray  # (3,)
    hand_s: float
    R: np.ndarray  # (3, 3), applied as v @ R
    t: np.ndarray  # (3,)
    s: float
    hand_problems: list[str] = field(default_factory=list)  # the hand cannot be placed
    object_problems: list[str] = field(default_factory=list)  # the object cannot be placed


# Beyond these a value is not a pose (MOW units are O(1..100)): it is garbage, not inaccuracy.
MAX_ABS_VALUE = 1.0e4
MAX_ROTVEC_RAD = 4 * np.pi
SCALE_RANGE = (1.0e-6, 1.0e6)
_HAND_FIELDS = ("hand_pose", "trans", "hand_R", "hand_t", "hand_s")


@functools.lru_cache(maxsize=4)
def _read_json(path: str, mtime_ns: int) -> list:
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except json.JSONDecodeError as e:
        raise HopeError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(data, list):
        raise HopeError(f"{path}: expected a JSON list of entries, got {type(data).__name__}")
    return data


def read_poses(path: Path) -> list:
    """The raw entries of poses.json (cached per process and file version)."""
    if not path.is_file():
        raise HopeError(f"{path}: poses.json is missing (expected beside images/ and models/)")
    return _read_json(str(path), path.stat().st_mtime_ns)


def _numbers(value, count: int, where: str, name: str) -> np.ndarray:
    """A list of `count` numbers (JSON NaN/Infinity included: those are value problems, not structure)."""
    if not isinstance(value, list):
        raise HopeError(f"{where}: field '{name}' is {type(value).__name__}, expected a list of {count} numbers")
    if len(value) != count:
        shape = " (a row-major 3x3 rotation)" if count == 9 else ""
        raise HopeError(f"{where}: field '{name}' has {len(value)} values, expected {count}{shape}")
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        raise HopeError(f"{where}: field '{name}' holds a value that is not a number")
    return np.asarray(value, dtype=np.float64)


def value_problem(name: str, value) -> str | None:
    """Why a field's value cannot be a MOW pose, or None (NaN/inf, beyond MAX_ABS_VALUE, a rotation
    vector over MAX_ROTVEC_RAD, a scale outside SCALE_RANGE)."""
    v = np.asarray(value, dtype=np.float64)
    if not np.all(np.isfinite(v)):
        return f"field '{name}' holds NaN or infinite values"
    if name in _SCALE_FIELDS:
        if not SCALE_RANGE[0] <= float(v) <= SCALE_RANGE[1]:
            return f"field '{name}' is {float(v)!r}, expected a scale in [{SCALE_RANGE[0]:g}, {SCALE_RANGE[1]:g}]"
        return None
    if np.abs(v).max() > MAX_ABS_VALUE:
        return f"field '{name}' holds {np.abs(v).max():.4g}, beyond {MAX_ABS_VALUE:.0e}"
    if name == "hand_pose" and np.linalg.norm(v.reshape(16, 3), axis=1).max() > MAX_ROTVEC_RAD:
        return f"field 'hand_pose' holds a rotation of {np.linalg.norm(v.reshape(16, 3), axis=1).max():.4g} rad"
    return None


def parse_entry(raw, index: int, where: str) -> MowEntry:
    """Check one entry's structure (HopeError naming the file, the entry and the field) and list the
    value problems of its hand and its object."""
    if not isinstance(raw, dict):
        raise HopeError(f"{where}: entry is {type(raw).__name__}, expected an object")
    image_id = raw.get("image_id")
    if not isinstance(image_id, str) or not _ID_RE.match(image_id):
        raise HopeError(f"{where}: field 'image_id' is {image_id!r}, expected a name of [A-Za-z0-9_.-]")
    where = f"{where} ({image_id})"
    for name in (*_VECTOR_FIELDS, *_SCALE_FIELDS):
        if name not in raw:
            raise HopeError(f"{where}: field '{name}' is missing")
    vec = {name: _numbers(raw[name], n, where, name) for name, n in _VECTOR_FIELDS.items()}
    scales = {}
    for name in _SCALE_FIELDS:  # JSON ints occur (21 hand_s values in the release)
        v = raw[name]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise HopeError(f"{where}: field '{name}' is {v!r}, expected a positive number")
        scales[name] = float(v)
    url = raw.get("obj_url")
    if url is None:
        instance = image_id
    elif isinstance(url, str) and url.rstrip("/"):
        instance = url.rstrip("/").split("/")[-1]
        instance = instance[:-4] if instance.lower().endswith(".obj") else instance
    else:
        raise HopeError(f"{where}: field 'obj_url' is {url!r}, expected a URL ending in the model's file name")
    if not _ID_RE.match(instance):
        raise HopeError(f"{where}: field 'obj_url' names model {instance!r}, expected a name of [A-Za-z0-9_.-]")
    name = raw.get("obj_name", "")
    problems = {key: value_problem(key, value) for key, value in (*vec.items(), *scales.items())}
    return MowEntry(index=index, image_id=image_id, obj_instance=instance, obj_name=name if isinstance(name, str) else "",
                    hand_pose=vec["hand_pose"], trans=vec["trans"], hand_R=vec["hand_R"].reshape(3, 3),
                    hand_t=vec["hand_t"], hand_s=scales["hand_s"], R=vec["R"].reshape(3, 3), t=vec["t"], s=scales["s"],
                    hand_problems=[p for k, p in problems.items() if p and k in _HAND_FIELDS],
                    object_problems=[p for k, p in problems.items() if p and k not in _HAND_FIELDS])


def place(v: np.ndarray, R: np.ndarray, t: np.ndarray, s: float) -> np.ndarray:
    """MOW placement with row vectors, scale after translation: s * (v @ R + t)."""
    return s * (v @ R + t)

"""Readers of one ContactPose grasp's files: annotations.json, mano_fits_<N>.json, the contact map and the object
model (../shared/formats/contactpose.md sections 3, 5, 6). Each checks what the converter relies on and raises a
one-line HopeError naming the file and the field; a per-frame pose that is explicitly null or not a pose (NaN,
zero quaternion: a null annotation) is returned as such, for the converter to mask that frame, while a missing key
or a malformed list is an error."""
from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from converters.contactpose.release import CAMERAS, HANDS, SENSOR_SIZE
from hope_data.errors import HopeError


def read_json(path: Path):
    if not path.is_file():
        raise HopeError(f"{path}: file is missing")
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise HopeError(f"{path}: not valid JSON ({' '.join(str(e).split())[:120]})") from None


def _what(value) -> str:
    """A JSON value for a message: its type and a short repr."""
    return "null" if value is None else f"{type(value).__name__} {repr(value)[:40]}"


def _numbers(value, count: int, where: str, name: str) -> np.ndarray:
    """`count` numbers (NaN included: a value problem, not a structure one)."""
    if not isinstance(value, list) or len(value) != count:
        got = f"{len(value)} values" if isinstance(value, list) else type(value).__name__
        raise HopeError(f"{where}: field '{name}' is {got}, expected a list of {count} numbers")
    for k, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise HopeError(f"{where}: field '{name}' element {k} is {_what(v)}, expected a number")
    return np.asarray(value, np.float64)


def parse_pose(value, where: str, name: str) -> np.ndarray | None:
    """A pose dict {rotation: [w, x, y, z], translation: [x, y, z]} as a 4x4 matrix (transforms3d's quat2mat, which
    normalises the quaternion); None for a pose that is null or holds NaN, infinite or zero-length values."""
    if value is None:
        return None
    if not isinstance(value, dict) or "rotation" not in value or "translation" not in value:
        raise HopeError(f"{where}: field '{name}' is not a pose {{rotation, translation}}")
    q = _numbers(value["rotation"], 4, where, f"{name}.rotation")
    t = _numbers(value["translation"], 3, where, f"{name}.translation")
    norm = float(np.linalg.norm(q))
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t)) and norm > 1e-12 and math.isfinite(norm)):
        return None  # transforms3d would give the identity for a zero quaternion: not a pose, so masked
    w, x, y, z = q / norm
    T = np.eye(4)
    T[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                 [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                 [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    T[:3, 3] = t
    return T


# ---------------------------------------------------------------- annotations.json


@dataclass
class Camera:
    name: str
    valid: bool
    fx: float
    fy: float
    cx: float
    cy: float
    sensor: tuple[int, int]  # (W, H) the intrinsics are for: K's width/height where given, else 960 x 540
    wTc: np.ndarray | None  # camera pose w.r.t. the world; None where it is not a pose or the camera is invalid


@dataclass
class Annotations:
    path: Path
    num_frames: int
    oTw: np.ndarray  # (F, 4, 4) world w.r.t. object per frame; NaN where the frame's pose is null or not a pose
    object_pose_optimized: np.ndarray  # (F,) bool (False where the field is absent)
    hand_valid: tuple[bool, bool]  # [left, right]
    hand_moving: tuple[bool, bool]
    hTo: np.ndarray  # (2, F, 4, 4) object w.r.t. hand per frame (read for moving hands only; NaN elsewhere)
    cameras: dict[str, Camera]

    @property
    def frame_ok(self) -> np.ndarray:
        return np.isfinite(self.oTw).all(axis=(1, 2))


def _camera(name: str, value, where: str) -> Camera:
    """A camera entry. Of an invalid one only `valid` is read, as the release's loader reads K and wTc of valid
    cameras only (dataset.py valid_cameras): its K may be null or zeros and its name need not be a ContactPose one."""
    field = f"cameras.{name}"
    if not isinstance(value, dict) or not isinstance(value.get("valid"), bool):
        raise HopeError(f"{where}: field '{field}' must be an object with 'valid' true/false")
    if not value["valid"]:
        return Camera(name, False, math.nan, math.nan, math.nan, math.nan, sensor=SENSOR_SIZE, wTc=None)
    if name not in CAMERAS:
        raise HopeError(f"{where}: field 'cameras' names {name!r}, valid but not a ContactPose camera "
                        f"({', '.join(CAMERAS)})")
    K = value.get("K")
    if not isinstance(K, dict):
        raise HopeError(f"{where}: field '{field}.K' is {_what(K)}, expected {{fx, fy, cx, cy}} for a valid camera")
    numbers = {}
    for key in ("fx", "fy", "cx", "cy"):
        v = K.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise HopeError(f"{where}: field '{field}.K.{key}' is {v!r}, expected a finite number")
        numbers[key] = float(v)
    if numbers["fx"] <= 0 or numbers["fy"] <= 0:
        raise HopeError(f"{where}: field '{field}.K' has focal lengths {numbers['fx']}, {numbers['fy']}; expected > 0")
    sensor = SENSOR_SIZE
    if "width" in K or "height" in K:  # an earlier loader read get_A's W and H from here
        w, h = K.get("width"), K.get("height")
        if not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in (w, h)):
            raise HopeError(f"{where}: field '{field}.K' width/height are {w!r}/{h!r}, expected positive integers")
        sensor = (w, h)
    wTc = parse_pose(value.get("wTc"), where, f"{field}.wTc")
    return Camera(name, True, sensor=sensor, wTc=wTc, **numbers)


def _frame_poses(frames: list, where: str, moving: tuple[bool, bool]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = len(frames)
    oTw = np.full((n, 4, 4), np.nan)
    hTo = np.full((2, n, 4, 4), np.nan)
    optimized = np.zeros(n, bool)
    for i, fr in enumerate(frames):
        if fr is None:  # a null annotation: the frame has no pose
            continue
        if not isinstance(fr, dict):
            raise HopeError(f"{where}: field 'frames[{i}]' is {type(fr).__name__}, expected an object")
        if "oTw" not in fr:  # only an explicit null is a null annotation
            raise HopeError(f"{where}: field 'frames[{i}].oTw' is missing")
        T = parse_pose(fr["oTw"], where, f"frames[{i}].oTw")
        if T is not None:
            oTw[i] = T
        optimized[i] = fr.get("object_pose_optimized") is True
        if any(moving):
            _hand_poses(fr, i, where, moving, hTo)
    return oTw, optimized, hTo


def _hand_poses(fr: dict, i: int, where: str, moving: tuple[bool, bool], hTo: np.ndarray) -> None:
    """Frame i's hTo of each moving hand into hTo[h, i]; an explicit null (the list's or a hand's) leaves NaN."""
    field = f"frames[{i}].hTo"
    if "hTo" not in fr:
        raise HopeError(f"{where}: field '{field}' is missing (a hand is moving)")
    poses = fr["hTo"]
    if poses is None:
        return
    if not isinstance(poses, list) or len(poses) != 2:
        got = len(poses) if isinstance(poses, list) else type(poses).__name__
        raise HopeError(f"{where}: field '{field}' must be a list of 2 ([left, right]), got {got}")
    for h in (0, 1):
        if moving[h]:
            T = parse_pose(poses[h], where, f"{field}[{h}]")
            if T is not None:
                hTo[h, i] = T


def read_annotations(path: Path) -> Annotations:
    data = read_json(path)
    if not isinstance(data, dict):
        raise HopeError(f"{path}: expected a JSON object with 'frames', 'cameras' and 'hands'")
    frames, cameras, hands = data.get("frames"), data.get("cameras"), data.get("hands")
    if not isinstance(frames, list) or not frames:
        raise HopeError(f"{path}: field 'frames' is {type(frames).__name__}, expected a non-empty list")
    if not isinstance(cameras, dict):
        raise HopeError(f"{path}: field 'cameras' is {type(cameras).__name__}, expected an object")
    if not isinstance(hands, list) or len(hands) != 2:
        raise HopeError(f"{path}: field 'hands' must be a list of 2 ([left, right]), got "
                        f"{len(hands) if isinstance(hands, list) else type(hands).__name__}")
    for h, hand in enumerate(hands):
        if not isinstance(hand, dict) or not isinstance(hand.get("valid"), bool):
            raise HopeError(f"{path}: field 'hands[{h}]' ({HANDS[h]}) must be an object with 'valid' true/false")
    valid = tuple(bool(h["valid"]) for h in hands)
    moving = tuple(bool(h["valid"] and h.get("moving") is True) for h in hands)
    oTw, optimized, hTo = _frame_poses(frames, str(path), moving)
    cams = {name: _camera(name, value, str(path)) for name, value in cameras.items()}
    return Annotations(path, len(frames), oTw, optimized, valid, moving, hTo, cams)


# ---------------------------------------------------------------- mano_fits_<N>.json


@dataclass
class ManoFit:
    side: str
    pose: np.ndarray  # (3 + N,) global axis-angle, then N PCA coefficients relative to the mean pose
    betas: np.ndarray  # (10,)
    hTm: np.ndarray  # (4, 4) MANO w.r.t. the hand (inv of the stored mTc)


def read_mano_fits(path: Path, num_pca: int) -> list[ManoFit | None]:
    """[left, right]: the fit of each hand whose row says valid, else None."""
    rows = read_json(path)
    if not isinstance(rows, list) or len(rows) != 2:
        raise HopeError(f"{path}: expected a JSON list of 2 rows ([left, right]), got "
                        f"{len(rows) if isinstance(rows, list) else type(rows).__name__}")
    out: list[ManoFit | None] = []
    for h, row in enumerate(rows):
        name = f"[{h}] ({HANDS[h]})"
        if not isinstance(row, dict):
            raise HopeError(f"{path}: field '{name}' is {'null' if row is None else type(row).__name__}, expected a "
                            "MANO row {valid, pose, betas, mTc}")
        if not isinstance(row.get("valid"), bool):
            raise HopeError(f"{path}: field '{name}.valid' is {row.get('valid')!r}, expected true or false")
        if not row["valid"]:
            out.append(None)
            continue
        pose = _numbers(row.get("pose"), 3 + num_pca, str(path), f"{name}.pose")  # the file's N must be len - 3
        betas = _numbers(row.get("betas"), 10, str(path), f"{name}.betas")
        mTc = parse_pose(row.get("mTc"), str(path), f"{name}.mTc")
        if mTc is None or not (np.all(np.isfinite(pose)) and np.all(np.isfinite(betas))):
            bad = "mTc" if mTc is None else "pose" if not np.all(np.isfinite(pose)) else "betas"
            raise HopeError(f"{path}: field '{name}.{bad}' is null or holds NaN/infinite values")
        out.append(ManoFit(HANDS[h], pose, betas, np.linalg.inv(mTc)))
    return out


# ---------------------------------------------------------------- PLY meshes


def _read_ply(path: Path):
    import trimesh

    if not path.is_file():
        raise HopeError(f"{path}: file is missing")
    try:
        mesh = trimesh.load(path, file_type="ply", process=False, force="mesh")
    except Exception as e:  # trimesh raises many types on a damaged file
        why = " ".join(str(e).split())[:120]
        raise HopeError(f"{path}: not a readable PLY mesh ({type(e).__name__}: {why})") from None
    element = ((mesh.metadata or {}).get("_ply_raw") or {}).get("vertex")
    # the vertex element's properties as trimesh parsed them: a structured array (binary) or columns (ASCII)
    vertex = element.get("data") if isinstance(element, dict) else None
    declared = int(element.get("length", len(mesh.vertices))) if isinstance(element, dict) else len(mesh.vertices)
    faces = np.asarray(mesh.faces, np.int64)
    if len(mesh.vertices) == 0 or len(faces) == 0:
        raise HopeError(f"{path}: field 'vertex'/'face' hold {len(mesh.vertices)} vertices and {len(faces)} faces, "
                        "expected a triangle mesh")
    if faces.max() >= declared or faces.min() < 0:
        raise HopeError(f"{path}: field 'face' refers to vertex {int(faces.max())}, the file has {declared} vertices")
    return np.asarray(mesh.vertices, np.float64), faces, vertex


@dataclass
class ContactMap:
    path: Path
    vertices: np.ndarray  # (M, 3) object frame, metres
    faces: np.ndarray
    raw: np.ndarray  # (M,) float64 in [0, 1]: channel 0 of the vertex colour / 255; exactly 0 = not observed
    encoding: str  # '<the PLY type of red>/255', e.g. 'uint8/255'


def read_contact_map(path: Path) -> ContactMap:
    """The grasp's contact map: vertex colour channel 0 as open3d reads it. Its PLY reader (FilePLY.cpp,
    ReadColorCallback) stores value / 255 whatever the property's type, so a float colour is divided by 255 too
    (a float map in 0..255 reads as 0..1); the value must lie in [0, 255]."""
    vertices, faces, vertex = _read_ply(path)
    names = vertex.keys() if isinstance(vertex, dict) else (getattr(vertex, "dtype", np.dtype(float)).names or ())
    if "red" not in names:
        raise HopeError(f"{path}: field 'red' (vertex colour) is missing; a contact map holds contact as colour")
    red = np.asarray(vertex["red"]).reshape(-1)
    if red.dtype.kind not in "uif":
        raise HopeError(f"{path}: field 'red' has type {red.dtype}, expected a number type (uchar, float, ...)")
    raw, encoding = red.astype(np.float64) / 255.0, f"{red.dtype}/255"
    if not np.all(np.isfinite(raw)) or raw.min() < 0 or raw.max() > 1:
        raise HopeError(f"{path}: field 'red' holds values outside [0, 255] (or NaN) for a {red.dtype} colour "
                        "(read as value / 255, as open3d reads it)")
    if len(raw) != len(vertices):
        raise HopeError(f"{path}: field 'red' has {len(raw)} values for {len(vertices)} vertices")
    return ContactMap(path, vertices, faces, raw, encoding)


@functools.lru_cache(maxsize=8)
def _object_model(path: str, mtime_ns: int) -> tuple[np.ndarray, np.ndarray]:
    vertices, faces, _ = _read_ply(Path(path))
    vertices.setflags(write=False)
    faces.setflags(write=False)
    return vertices, faces


def read_object_model(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(vertices in millimetres as stored, faces) of object_models/<object>.ply, cached per process and version."""
    if not path.is_file():
        raise HopeError(f"{path}: object model is missing (download the release's 3Dmodels, or pass --object-models)")
    return _object_model(str(path), path.stat().st_mtime_ns)


def check_map_on_model(cmap: ContactMap, model_path: Path, model_vertices_mm: np.ndarray, tol_m: float = 1e-3) -> None:
    """The contact map must be this object's mesh: as many vertices as its model, and the same bounding box once the
    model's millimetres are metres (the map's unit and frame are inferred in the format note, so they are checked)."""
    if len(cmap.vertices) != len(model_vertices_mm):
        raise HopeError(f"{cmap.path}: field 'vertex' count is {len(cmap.vertices)}, its mesh {model_path} has "
                        f"{len(model_vertices_mm)}: not this object's contact map")
    lo, hi = model_vertices_mm.min(0) / 1000.0, model_vertices_mm.max(0) / 1000.0
    off = max(float(np.abs(lo - cmap.vertices.min(0)).max()), float(np.abs(hi - cmap.vertices.max(0)).max()))
    if off > tol_m:
        raise HopeError(f"{cmap.path}: field 'vertex' bounding box is {off * 1000:.3g} mm away from {model_path}'s "
                        f"at 1/1000 (expected the map in metres and the model in millimetres, one object frame)")

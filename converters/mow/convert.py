"""Convert MOW (in-the-wild single images: images/, models/, poses.json) to a contact-only HOPE store.

One single-frame track per poses.json entry (right hand). Contact follows HACO's in-the-wild rule:
unsigned hand-vertex to object-surface distance below 0.035 MOW units (MOW coordinates are not
metric). Conventions (../shared/formats/estimators_and_backbone.md section 5, haco_contact.md section 5):

- hand: MANO right, zero shape, ``hand_pose`` = 48-d axis-angle [global orient, 45 finger values
  relative to the MANO mean pose] (``flat_hand_mean=False``), ``trans`` = MANO transl; placed with
  row vectors and the scale applied after the translation: ``v = hand_s * (v @ hand_R + hand_t)``.
- object: ``models/<basename of obj_url>``, read and normalised as neural_renderer's ``load_obj``
  (longest side of the bounding box spans [-1, 1]), centred on its vertex mean, y negated, winding
  reversed (MOW's ``center_vertices``), then ``v = s * (v @ R + t)``.
- stored MANO fields: the same hand divided by ``hand_s`` with hand_R and hand_t folded into the
  global orient and transl, i.e. a MANO-sized hand in the camera frame. Dividing the whole scene by
  one factor leaves its perspective projection unchanged, so it projects with ``camera_K``.
- ``object_distance_mm`` holds the distance in MOW units for this source (store attribute
  ``distance_unit: mow_units``), the unit the contact rule's threshold is in.
- contact labels (``--contact-labels``): HACO's released per-image labels
  (``preprocessed_data/<split>/contact_data/<image_id>.npy``, what HACO's evaluation scores against)
  are used where present (``auto``) or required (``haco``); otherwise the rule computes them.
  Each track's meta says which (``contact_source``).
- every listed image stays a sample, as HACO scores every image of its split: an entry whose hand
  or object pose holds NaN or implausible values becomes a frame with ``mano_valid`` false (bad
  hand) and ``contact_valid`` false unless a released label exists; structural defects (missing
  fields, wrong lengths, missing files, an image that does not decode) fail the entry, reported.
"""
from __future__ import annotations

import functools
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Iterator, Optional

import numpy as np
import typer

from converters.distance_contact import DistanceLabeller, RigidPart, stored_distance
from converters.options import Format, Limit, ManoDir, Overwrite, Part, Resume, Strict, Workers, exit_with, run_cli
from converters.conversion import Converter
from hope_data.errors import HopeError
from hope_data.store import Track

DEFAULT_THRESHOLD = 0.035  # HACO cfg.MODEL.c_thres_in_the_wild, MOW units
DEFAULT_CLAMP = 0.05  # stored distances are clamped here (MOW units)
DISTANCE_UNIT = "mow_units"
POSES_FILE = "poses.json"
WATERTIGHT_DIR = "watertight_models"  # HACO's download ships these beside images/ and models/
_ID_RE = re.compile(r"^[A-Za-z0-9_.-]+$")  # track ids allow [A-Za-z0-9_.:/-]
_VECTOR_FIELDS = {"hand_pose": 48, "trans": 3, "hand_R": 9, "hand_t": 3, "R": 9, "t": 3}
_SCALE_FIELDS = ("hand_s", "s")
_ROTATION_TOL = 1e-4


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


# ------------------------------------------------------------------------------------------------
# poses.json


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


def read_haco_label(path: Path) -> np.ndarray:
    """One of HACO's released per-image labels (preprocessed_data/<split>/contact_data/<image_id>.npy):
    778 values of 0 or 1 (np.save of float32 contact_h), read without pickle -> bool (778,)."""
    try:
        arr = np.load(path, allow_pickle=False)
    except ValueError as e:
        why = "a pickled object array" if "allow_pickle" in str(e) else f"not a readable .npy file ({e})"
        raise HopeError(f"{path}: HACO contact label is {why}") from None
    except (OSError, EOFError) as e:
        raise HopeError(f"{path}: HACO contact label is not a readable .npy file ({e})") from None
    if arr.shape != (778,) or not np.issubdtype(arr.dtype, np.number):
        raise HopeError(f"{path}: HACO contact label has dtype {arr.dtype} shape {arr.shape}, expected 778 numbers")
    values = arr.astype(np.float64)
    if not np.all((values == 0) | (values == 1)):
        raise HopeError(f"{path}: HACO contact label holds values other than 0 and 1 (e.g. {values[(values != 0) & (values != 1)][0]!r})")
    return values == 1


def read_split_file(path: Path) -> list[str]:
    """A mow_{train,test}.npy list of image ids. HACO reads it with np.load's default
    allow_pickle=False, so the real file is a plain string array; an object array is refused."""
    if not Path(path).is_file():
        raise HopeError(f"{path}: split file not found")
    try:
        ids = np.load(path, allow_pickle=False)
    except ValueError as e:
        if "allow_pickle" in str(e):
            raise HopeError(f"{path}: split file is a pickled object array; re-save it as a string array "
                            "(np.save(path, np.array(ids, dtype=str)))") from None
        raise HopeError(f"{path}: not a readable .npy file ({e})") from None
    except (OSError, EOFError) as e:
        raise HopeError(f"{path}: not a readable .npy file ({e})") from None
    if ids.dtype.kind == "S":
        ids = np.char.decode(ids, "utf-8")
    if ids.dtype.kind != "U" or ids.ndim != 1:
        raise HopeError(f"{path}: split file holds dtype {ids.dtype} shape {ids.shape}, expected a 1-D list of image ids")
    return [str(x) for x in ids]


def split_name(split_file: Path | None) -> str:
    """mow_test.npy -> 'test', mow_train.npy -> 'train'; without a split file every image is 'all'."""
    if split_file is None:
        return "all"
    stem = Path(split_file).stem.lower()
    for name in ("test", "train", "val"):
        if name in stem.split("_") or stem.endswith(name):
            return name
    return re.sub(r"[^a-z0-9_]", "_", stem)


# ------------------------------------------------------------------------------------------------
# object model


def read_obj_like_neural_renderer(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Every 'v' line (x y z) and every 'f' line fan-triangulated (v0, vi, vi+1), as neural_renderer's
    load_obj reads them. Hand-written: the normalisation below needs the raw vertex list, which mesh
    loaders reorder or duplicate (texture seams, merging)."""
    verts, faces = [], []
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise HopeError(f"{path}: object model unreadable ({e})") from None
    for n, line in enumerate(text.splitlines(), 1):
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "v":
            try:
                verts.append([float(x) for x in tok[1:4]])
            except ValueError:
                raise HopeError(f"{path}: line {n}: vertex is not three numbers") from None
            if len(verts[-1]) != 3:
                raise HopeError(f"{path}: line {n}: vertex is not three numbers")
        elif tok[0] == "f":
            try:
                given = [int(x.split("/")[0]) for x in tok[1:]]
            except ValueError:
                raise HopeError(f"{path}: line {n}: face index is not an integer") from None
            # OBJ's relative (negative) indices count back from the last vertex read so far
            idx = [i - 1 if i > 0 else len(verts) + i for i in given]
            if len(idx) < 3 or 0 in given or min(idx) < 0:
                raise HopeError(f"{path}: line {n}: face needs three or more valid vertex indices")
            faces += [(idx[0], idx[k], idx[k + 1]) for k in range(1, len(idx) - 1)]
    if not verts or not faces:
        raise HopeError(f"{path}: object model has {len(verts)} vertices and {len(faces)} faces, expected both")
    v, f = np.asarray(verts, np.float64), np.asarray(faces, np.int64)
    if f.max() >= len(v):
        raise HopeError(f"{path}: a face refers to vertex {f.max() + 1}, the model has {len(v)}")
    if not np.all(np.isfinite(v)):
        raise HopeError(f"{path}: object model has NaN or infinite vertices")
    return v, f


def normalise_like_neural_renderer(v: np.ndarray, where: str) -> np.ndarray:
    """neural_renderer load_obj(normalization=True): longest bounding-box side to [-1, 1], box-centred."""
    v = v - v.min(axis=0)
    extent = float(np.abs(v).max())
    if not extent > 0:
        raise HopeError(f"{where}: object model is a single point (zero extent)")
    v = 2.0 * v / extent
    return v - v.max(axis=0) / 2.0


def center_vertices(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MOW's center_vertices: subtract the vertex mean, negate y, reverse the face winding."""
    v = v - v.mean(axis=0)
    v[:, 1] *= -1.0
    return v, f[:, ::-1].copy()


def make_watertight(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, str]:
    """trimesh stand-in for HACO's point_cloud_utils.make_mesh_watertight: merge seams, fill small
    holes; if still open, fall back to the convex hull. Returns the method used."""
    import trimesh

    mesh = trimesh.Trimesh(v, f, process=False)
    if mesh.is_watertight:
        return v, f, "already_watertight"
    mesh = trimesh.Trimesh(v, f, process=True)  # merge duplicate vertices so seams close
    trimesh.repair.fill_holes(mesh)
    if mesh.is_watertight:
        return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64), "trimesh_fill_holes"
    hull = mesh.convex_hull
    return np.asarray(hull.vertices, np.float64), np.asarray(hull.faces, np.int64), "trimesh_convex_hull"


def load_haco_watertight(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """HACO's shipped watertight model (already normalised), re-loaded and repaired as HACO does."""
    import trimesh

    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as e:  # trimesh raises many types for a broken file
        raise HopeError(f"{path}: watertight model unreadable ({type(e).__name__}: {e})") from None
    trimesh.repair.fix_normals(mesh)
    trimesh.repair.fix_inversion(mesh)
    trimesh.repair.fill_holes(mesh)
    if len(mesh.faces) == 0:
        raise HopeError(f"{path}: watertight model has no faces")
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)


def object_rest_mesh(raw: Path, instance: str, watertight: bool) -> tuple[np.ndarray, np.ndarray, str]:
    """The object in MOW's rest frame (normalised, optionally watertight, centred, y negated)."""
    path = raw / "models" / f"{instance}.obj"
    if not path.is_file():
        raise HopeError(f"{path}: object model is missing (poses.json field 'obj_url')")
    v, f = read_obj_like_neural_renderer(path)
    v = normalise_like_neural_renderer(v, str(path))
    method = "as_released"
    if watertight:
        shipped = raw / WATERTIGHT_DIR / f"{instance}.obj"
        if shipped.is_file():
            (v, f), method = load_haco_watertight(shipped), "haco_watertight_models"
        else:
            v, f, method = make_watertight(v, f)
    # HACO centres the watertight mesh on its own vertex mean (it calls center_vertices after repair)
    v, f = center_vertices(v, f)
    return v, f, method


def place(v: np.ndarray, R: np.ndarray, t: np.ndarray, s: float) -> np.ndarray:
    """MOW placement with row vectors, scale after translation: s * (v @ R + t)."""
    return s * (v @ R + t)


# ------------------------------------------------------------------------------------------------
# image and hand


def read_image(raw: Path, image_id: str) -> tuple[bytes, int, int, bool]:
    """(JPEG bytes, height, width, re-encoded?) of images/<image_id>.jpg; HopeError if it does not decode."""
    import cv2

    path = raw / "images" / f"{image_id}.jpg"
    if not path.is_file():
        raise HopeError(f"{path}: image is missing (poses.json field 'image_id')")
    data = path.read_bytes()
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    if img is None:
        raise HopeError(f"{path}: image does not decode (poses.json field 'image_id' {image_id!r})")
    if data[:3] != b"\xff\xd8\xff":  # the store holds JPEG: a PNG saved as .jpg is re-encoded
        return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes(), img.shape[0], img.shape[1], True
    return data, img.shape[0], img.shape[1], False


def mow_intrinsics(height: int, width: int) -> np.ndarray:
    """MOW's renderer: K = [[1,0,.5],[0,1,.5]] on the image zero-padded (bottom/right) to a square of
    side L = max(H, W), i.e. f = L px and principal point (L/2, L/2) in the stored image (inferred)."""
    side = float(max(height, width))
    return np.array([[side, 0, side / 2], [0, side, side / 2], [0, 0, 1]], np.float32)


@functools.lru_cache(maxsize=2)
def _right_layer64(mano_dir: str):
    from hope_data.mano import ManoLayer, load_mano_arrays

    import torch

    arrays = load_mano_arrays(mano_dir, "right")
    return ManoLayer(arrays, dtype=torch.float64).eval(), arrays.hands_mean.copy()


def is_rotation(m: np.ndarray, tol: float = _ROTATION_TOL) -> bool:
    return bool(np.abs(m.T @ m - np.eye(3)).max() < tol and np.linalg.det(m) > 0)


@dataclass
class MowHand:
    vertices: np.ndarray  # (778, 3) MOW units, placed
    global_orient: np.ndarray  # (3,) folded (camera frame, the hand divided by hand_s)
    hand_pose: np.ndarray  # (45,) absolute, flat-hand-mean convention
    transl: np.ndarray  # (3,) folded, MANO metres
    foldable: bool  # hand_R is a proper rotation, so the folded MANO reproduces the hand


def mow_hand(entry: MowEntry, mano_dir: str) -> MowHand:
    import torch
    from scipy.spatial.transform import Rotation

    layer, hands_mean = _right_layer64(mano_dir)
    go = entry.hand_pose[:3]
    pose_abs = entry.hand_pose[3:] + hands_mean  # MOW's flat_hand_mean=False layer adds the mean
    as_t = lambda a: torch.as_tensor(np.asarray(a, np.float64)[None])  # noqa: E731
    with torch.no_grad():
        out = layer(as_t(go), as_t(pose_abs), as_t(np.zeros(10)), as_t(entry.trans))
    v = out.vertices[0].numpy()
    j0 = out.joints[0, 0].numpy() - entry.trans  # rest wrist joint: MANO rotates about it
    H = entry.hand_R
    foldable = is_rotation(H)
    if foldable:  # v @ H + hand_t == MANO(H^T R_go, pose, (j0 + trans) @ H + hand_t - j0)
        go_f = Rotation.from_matrix(H.T @ Rotation.from_rotvec(go).as_matrix()).as_rotvec()
        transl_f = (j0 + entry.trans) @ H + entry.hand_t - j0
    else:
        go_f, transl_f = np.zeros(3), np.zeros(3)
    return MowHand(place(v, H, entry.hand_t, entry.hand_s), go_f, pose_abs, transl_f, foldable)


def _milli(x: float) -> float:
    """A float y with y / 1000 == x exactly: the labeller divides its mm arguments by 1000."""
    y = x * 1000.0
    for cand in (y, np.nextafter(y, np.inf), np.nextafter(y, -np.inf)):
        if float(cand) / 1000.0 == x:
            return float(cand)
    return y


# ------------------------------------------------------------------------------------------------
# converter


CONTACT_LABEL_MODES = ("auto", "haco", "computed")


def haco_label_dirs(raw: Path, split: str, explicit: Path | str | None = None) -> list[Path]:
    """Folders of HACO's released labels: `explicit`, else HACO's layout found beside or inside RAW
    (data/MOW/preprocessed_data/<split>/contact_data next to data/MOW/data = RAW)."""
    if explicit is not None:
        path = Path(explicit)
        if not path.is_dir():
            raise HopeError(f"{path}: --haco-labels folder not found")
        return [path]
    splits = [split] if split in ("test", "train") else ["test", "train"]
    found = [base / "preprocessed_data" / s / "contact_data" for base in (Path(raw), Path(raw).parent) for s in splits]
    return [d for d in found if d.is_dir()]


class MOWConverter(Converter):
    name = "mow"

    def __init__(self, raw: Path, mano_dir: Path | str | None = None, *, split_file: Path | str | None = None,
                 threshold: float = DEFAULT_THRESHOLD, clamp: float = DEFAULT_CLAMP, watertight: bool = False,
                 contact_labels: str = "auto", haco_labels: Path | str | None = None):
        from hope_data.mano import resolve_mano_dir

        if not (0 < threshold <= clamp):
            raise HopeError(f"--threshold: need 0 < threshold ({threshold}) <= --clamp ({clamp})")
        if contact_labels not in CONTACT_LABEL_MODES:
            raise HopeError(f"--contact-labels: expected one of {', '.join(CONTACT_LABEL_MODES)}, got {contact_labels!r}")
        self.mano_dir = str(resolve_mano_dir(mano_dir))
        self.split_file = str(split_file) if split_file is not None else None
        super().__init__(raw, {"split_file": self.split_file, "threshold": threshold, "clamp": clamp,
                               "watertight": watertight, "contact_labels": contact_labels,
                               "haco_labels": None if haco_labels is None else str(haco_labels)})
        self.threshold, self.clamp, self.watertight = float(threshold), float(clamp), bool(watertight)
        self.split = split_name(Path(self.split_file) if self.split_file else None)
        self.contact_labels = contact_labels
        self.haco_dirs = [] if contact_labels == "computed" else [
            str(d) for d in haco_label_dirs(self.raw, self.split, haco_labels)]
        if contact_labels == "haco" and not self.haco_dirs:
            raise HopeError(f"{self.raw}: --contact-labels haco, but no HACO label folder (preprocessed_data/"
                            f"{self.split if self.split in ('test', 'train') else '<split>'}/contact_data beside or "
                            "inside RAW); pass --haco-labels DIR")

    @property
    def poses_path(self) -> Path:
        return self.raw / POSES_FILE

    def _entries(self) -> list:
        if not self.raw.is_dir():
            raise HopeError(f"{self.raw}: MOW root folder not found")
        return read_poses(self.poses_path)

    def _unit_index(self) -> dict[str, int]:
        """unit id -> entry index: the image id, or entry-NNNN for an entry without a usable or unique id."""
        out: dict[str, int] = {}
        for i, e in enumerate(self._entries()):
            image_id = e.get("image_id") if isinstance(e, dict) else None
            ok = isinstance(image_id, str) and _ID_RE.match(image_id) and image_id not in out
            out[image_id if ok else f"entry-{i:04d}"] = i
        return out

    def units(self) -> list[str]:
        index = self._unit_index()
        if self.split_file is None:
            return sorted(index)
        wanted = read_split_file(Path(self.split_file))
        return sorted(set(wanted))  # ids missing from poses.json fail in convert_unit, one by one

    def rule(self) -> dict:
        return {"kind": "distance", "threshold": self.threshold, "unit": DISTANCE_UNIT, "comparison": "<",
                "distance": "unsigned point-to-triangle, hand vertex to object surface", "surfaces": ["object"],
                "clamp": self.clamp, "protocol": "HACO c_thres_in_the_wild",
                "object_mesh": ("watertight (HACO watertight_models/ when present, else trimesh fill_holes, "
                                "else convex hull)") if self.watertight else "as released"}

    def haco_label_path(self, image_id: str) -> Path | None:
        """HACO's released label of this image, if one of the label folders has it."""
        for d in self.haco_dirs:
            path = Path(d) / f"{image_id}.npy"
            if path.is_file():
                return path
        return None

    def store_attrs(self) -> dict:
        from hope_data.mano import load_mano_arrays
        from hope_data.store import sha256_file

        poses = self.poses_path
        labels = {"auto": "HACO's released label of an image when present, else computed by the contact rule",
                  "haco": "HACO's released label of every image (required)",
                  "computed": "computed by the contact rule"}[self.contact_labels]
        return {
            "source_release": "MOW (ZheC/MOW: mow.zip images/ models/ and poses.json)",
            "pressure_unit": "kPa",
            "contact_rule": self.rule(),
            "contact_labels": {"mode": self.contact_labels, "method": labels, "haco_label_dirs": self.haco_dirs,
                               "per_track": "meta contact_source: haco_released | computed | none"},
            "distance_unit": DISTANCE_UNIT,
            "distance_clamp": self.clamp,
            "mano_origin": "ground_truth",
            "image_mode": "full",
            "mano_files": {"MANO_RIGHT.pkl": load_mano_arrays(self.mano_dir, "right").sha256},
            "raw_files": {POSES_FILE: sha256_file(poses) if poses.is_file() else None,
                          **({Path(self.split_file).name: sha256_file(Path(self.split_file))} if self.split_file else {})},
            "raw_value_checks": {"max_abs_value": MAX_ABS_VALUE, "max_rotvec_rad": MAX_ROTVEC_RAD,
                                 "scale_range": list(SCALE_RANGE)},
            "licence": {"name": "MOW (Cao et al., ICCV 2021); no licence stated in ZheC/MOW",
                        "url": "https://github.com/ZheC/MOW", "redistribution": "unknown",
                        "note": "images come from online videos; check the MOW terms before sharing a store"},
            "assumptions": [
                "right hand only; hand_pose[3:] relative to the MANO mean (flat_hand_mean=False); zero shape",
                "placement v = s * (v @ R + t) for hand (hand_R, hand_t, hand_s) and object (R, t, s)",
                "object: neural_renderer load_obj normalisation, centred on its vertex mean, y negated",
                "object_distance_mm holds MOW units (distance_unit), clamped at distance_clamp; NaN where the "
                "contact label is HACO's (its distances are not released) or the hand or object cannot be placed",
                "mano_* = the MOW hand divided by hand_s (MANO size, camera frame); track meta scene_scale = hand_s",
                "camera_K: f = max(H, W) px, principal point (max/2, max/2) (MOW renderer; inferred, OpenCV axes)",
                "pressure is never valid; an entry whose hand or object pose is NaN or implausible stays a frame "
                "(HACO scores every listed image): mano_valid false for a bad hand, contact_valid false when no "
                "label can be had",
            ],
        }

    def _computed_labels(self, entry: MowEntry, hand: MowHand):
        """(contact (778,), distance (778,) MOW units, object mesh method) by the contact rule."""
        obj_v, obj_f, method = object_rest_mesh(self.raw, entry.obj_instance, self.watertight)
        obj_placed = place(obj_v, entry.R, entry.t, entry.s)
        # MOW units stand in for the labeller's metres: its mm arguments are divided by 1000
        labeller = DistanceLabeller([RigidPart("object", obj_placed, obj_f)], threshold_mm=_milli(self.threshold),
                                    clamp_mm=_milli(self.clamp), exact_distances=True)
        labels = labeller.label(hand.vertices[None], [np.eye(4)[None]])
        return labels.contact[0], labels.distance_mm[0].astype(np.float64) / 1000.0, method

    def convert_unit(self, unit: str) -> Iterator[Track]:
        entries = self._entries()
        index = self._unit_index()
        where = f"{self.poses_path}"
        if unit not in index:
            raise HopeError(f"{self.split_file}: lists image id {unit!r}, which has no entry in {where}")
        i = index[unit]
        if unit.startswith("entry-") and isinstance(entries[i], dict):
            first = next((j for j, e in enumerate(entries) if isinstance(e, dict) and j < i
                          and e.get("image_id") == entries[i].get("image_id")), None)
            if first is not None:
                raise HopeError(f"{where}[{i}]: field 'image_id' {entries[i]['image_id']!r} repeats entry {first}")
        entry = parse_entry(entries[i], i, f"{where}[{i}]")
        jpeg, height, width, reencoded = read_image(self.raw, entry.image_id)
        haco_path = None if self.contact_labels == "computed" else self.haco_label_path(entry.image_id)
        if self.contact_labels == "haco" and haco_path is None:
            raise HopeError(f"{Path(self.haco_dirs[0]) / (entry.image_id + '.npy')}: HACO contact label missing "
                            "(--contact-labels haco)")
        haco = None if haco_path is None else read_haco_label(haco_path)
        hand = mow_hand(entry, self.mano_dir) if not entry.hand_problems else None
        computed = None
        if hand is not None and not entry.object_problems:
            computed = self._computed_labels(entry, hand)

        fr = Track.empty_labels(1)
        meta = {"entry": i, "obj_name": entry.obj_name, "obj_instance": entry.obj_instance,
                "image_size": [width, height], "scene_scale": entry.hand_s,
                "hand_R": entry.hand_R.reshape(-1).tolist(), "hand_t": entry.hand_t.tolist(), "hand_s": entry.hand_s,
                "R": entry.R.reshape(-1).tolist(), "t": entry.t.tolist(), "s": entry.s, "trans": entry.trans.tolist(),
                "object_R_is_rotation": is_rotation(entry.R) if not entry.object_problems else False,
                "image_reencoded": reencoded, "value_problems": entry.hand_problems + entry.object_problems}
        if haco is not None:
            fr["contact_valid"][:] = True
            fr["contact"][0] = haco
            meta["contact_source"], meta["haco_label"] = "haco_released", str(haco_path)
            if computed is not None:  # how far the released label is from the rule on these files
                meta["agreement_with_computed"] = float((computed[0] == haco).mean())
        elif computed is not None:
            fr["contact_valid"][:] = True
            fr["contact"][0] = computed[0]
            fr["object_distance_mm"][0] = stored_distance(computed[1], computed[0], self.threshold)
            meta["contact_source"] = "computed"
        else:
            meta["contact_source"] = "none"
        if computed is not None:
            meta["object_mesh"] = computed[2]
        fr["mano_valid"][0] = hand is not None and hand.foldable
        if fr["mano_valid"][0]:
            fr["mano_global_orient"][0] = hand.global_orient
            fr["mano_hand_pose"][0] = hand.hand_pose
            fr["mano_transl"][0] = hand.transl
            fr["mano_betas"][0] = 0.0
        elif hand is not None:
            meta["mano_note"] = "hand_R is not a proper rotation: MANO fields left invalid, contact from the formula"
        fr["camera_K"][0] = mow_intrinsics(height, width)
        yield Track(track_id=entry.image_id, split=self.split, side="right", camera="image",
                    sequence=entry.image_id, frames=fr, images=[jpeg], meta=meta)


def command(
    raw: Annotated[Path, typer.Argument(help="MOW folder holding images/, models/ and poses.json "
                                        "(optionally HACO's watertight_models/).")],
    out: Annotated[Path, typer.Argument(help="Output HOPE store folder.")],
    mano_dir: ManoDir = None,
    split_file: Annotated[Optional[Path], typer.Option("--split-file", help="A mow_test.npy-style list of image ids "
                          "to convert (HACO's evaluation subset); tracks get its split name (test/train).")] = None,
    threshold: Annotated[float, typer.Option("--threshold", help="Contact when distance < this, in MOW units "
                         "(HACO: 0.035).")] = DEFAULT_THRESHOLD,
    clamp: Annotated[float, typer.Option("--clamp", help="Stored distances are clamped here (MOW units).")]
    = DEFAULT_CLAMP,
    watertight: Annotated[bool, typer.Option("--watertight", help="Make each object watertight first, as HACO does "
                          "(its watertight_models/ if present, else trimesh hole filling, else the convex hull).")]
    = False,
    contact_labels: Annotated[str, typer.Option("--contact-labels", help="auto: HACO's released label of an image "
                              "when present (preprocessed_data/<split>/contact_data/), else computed; haco: require "
                              "them; computed: always the contact rule. Recorded per track.")] = "auto",
    haco_labels: Annotated[Optional[Path], typer.Option("--haco-labels", help="Folder of HACO's <image_id>.npy "
                           "labels (default: HACO's layout beside or inside RAW).")] = None,
    workers: Workers = 1,
    limit: Limit = None,
    resume: Resume = False,
    overwrite: Overwrite = False,
    part: Part = None,
    strict: Strict = False,
    fmt: Format = "zarr",
) -> None:
    """Convert MOW (in-the-wild images) to a contact-only HOPE store (HACO protocol)."""
    converter = MOWConverter(raw, mano_dir, split_file=split_file, threshold=threshold, clamp=clamp,
                             watertight=watertight, contact_labels=contact_labels, haco_labels=haco_labels)
    exit_with(run_cli(converter, out, workers=workers, limit=limit, resume=resume, overwrite=overwrite,
                      part=part, strict=strict, fmt=fmt))

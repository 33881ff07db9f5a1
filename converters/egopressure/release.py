"""What the EgoPressure release fixes (../shared/formats/egopressure.md): file layout, camera tokens, array
shapes, the Sensel pad's geometry and kPa conversion, the gestures, and the split this toolkit records
(the release publishes none)."""
from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import numpy as np

from hope_data.errors import HopeError

CAMERAS = ("d", "1", "2", "3", "4", "5", "6", "7")  # d: egocentric head-mounted; 1..7 static (constants.py)
EGO = "d"
CONFIG_KEY = {"d": "0", **{c: c for c in CAMERAS[1:]}}  # camera_calibrations key of each token
FPS = 30.0  # all eight streams (DATA.md); the shards hold no timestamps
NUM_VERTS = 778
ANNOTATION_SHAPES = {  # flat float lists reshaped as the toolkit does (constants.ARRAY_SHAPES)
    "vertices": (778, 3), "betas": (10,), "full_pose": (48,), "transl": (3,), "normals": (778, 3),
    "displacement": (778,), "ego_R": (3, 3), "ego_T": (3,),
}
MANO_COLUMNS = ("vertices", "betas", "full_pose", "transl")  # null exactly where has_annotation is False
EGO_COLUMNS = ("ego_R", "ego_T")  # present on every row
PRESSURE_MAP_SHAPE = (224, 224)
FORCE_SHAPE = (105, 185)  # Sensel Morph rows x columns, counts
# the pad frame is the world frame: origin at the pad centre, pad plane z = 0, +z down through the pad
PAD_HALF_X, PAD_HALF_Y = 0.120, 0.06875  # metres (240 x 137.5 mm)
KPA_PER_COUNT = 1.0 / 2.7125  # counts / 1736 N / (1.25 mm)^2 / 1000 (senselpad.counts_to_kpa)
CONTACT_KPA = 1.0  # the paper's tau_p: contact where pressure > 1 kPa
LEFT_MODEL = "as-released"  # neither EgoPressure loader applies the left shapedirs fix (formats/egopressure.md 4)
LICENCE = {"name": "CC BY-NC-SA 4.0 (EgoPressure dataset); MANO under the MANO licence",
           "url": "https://huggingface.co/datasets/eth-siplab/EgoPressure", "redistribution": "share-alike",
           "note": "non-commercial; a store derived from it carries the same terms"}
_PARTICIPANT_RE = re.compile(r"^p_(\d{3})$")
# The release publishes no split (formats/egopressure.md 7). This one holds out whole participants, so no
# participant is in two splits; replace it with --split-file once the paper's protocol is known.
HELD_OUT = {"test": ("p_005", "p_010", "p_015", "p_020"), "val": ("p_007", "p_014", "p_021")}
SPLIT_RULE = ("by participant: test p_005 p_010 p_015 p_020, val p_007 p_014 p_021, train the others; an id "
              "not of the form p_NNN by sha1(id) mod 10 (0-6 train, 7 val, 8-9 test)")
SPLITS = ("train", "val", "test")


def counts_to_kpa(counts: np.ndarray) -> np.ndarray:
    return np.asarray(counts, np.float64) * KPA_PER_COUNT


def color_path(raw: Path, unit: str, camera: str) -> Path:
    return raw / "data" / unit / f"cam-{camera}.color.parquet"


def annotation_path(raw: Path, unit: str) -> Path:
    return raw / "data" / unit / "annotation.parquet"


def pressure_path(raw: Path, unit: str) -> Path:
    return raw / "data" / unit / "pressure.parquet"


def config_path(raw: Path, unit: str) -> Path:
    participant, sequence = unit.split("/")
    return raw / "configs" / participant / f"{sequence}.json"


def sequence_side(sequence: str) -> str:
    """The hand a sequence name ends with (`<participant>_<gesture>_<hand>`)."""
    side = sequence.rsplit("_", 1)[-1]
    if side not in ("left", "right"):
        raise HopeError(f"{sequence}: sequence name does not end in _left or _right")
    return side


def gesture_of(sequence: str, participant: str) -> str:
    """`p_001_press_palm_low_x5_right` -> `press_palm_low_x5`."""
    body = sequence[len(participant) + 1:] if sequence.startswith(participant + "_") else sequence
    return body.rsplit("_", 1)[0]


def is_grasp_edge(gesture: str) -> bool:
    """The gestures whose contact is on the pad's edge or underside (fingers on the edge, thumb under)."""
    return gesture.startswith("grasp-edge")


def default_split(participant: str) -> str:
    for split, ids in HELD_OUT.items():
        if participant in ids:
            return split
    if _PARTICIPANT_RE.match(participant):
        return "train"
    bucket = int(hashlib.sha1(participant.encode()).hexdigest(), 16) % 10
    return "train" if bucket < 7 else "val" if bucket == 7 else "test"


def read_split_file(path: Path) -> dict[str, str]:
    """{participant or participant/sequence: split} from a JSON file {"train": [...], "val": [...], "test": [...]}."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise HopeError(f"{path}: --split-file is not a readable JSON file ({e})") from None
    if not isinstance(data, dict) or not set(data) <= set(SPLITS):
        raise HopeError(f"{path}: field '{next(iter(set(data) - set(SPLITS)), '')}' is not a split; expected "
                        "an object with train, val, test lists" if isinstance(data, dict)
                        else f"{path}: expected an object with train, val, test lists")
    out: dict[str, str] = {}
    for split, ids in data.items():
        if not isinstance(ids, list) or not all(isinstance(i, str) for i in ids):
            raise HopeError(f"{path}: field '{split}' must be a list of participant or participant/sequence ids")
        for i in ids:
            if i in out and out[i] != split:
                raise HopeError(f"{path}: field '{split}' lists {i!r}, already in '{out[i]}'")
            out[i] = split
    return out

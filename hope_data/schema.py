"""The schema, read from the language-neutral file schemas/hope_schema.json (its "version" says which).

Nothing here restates the field list: every name, dtype and dimension comes from that file.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from hope_data.errors import HopeError

SCHEMA_PATH = Path(__file__).resolve().parents[1] / "schemas" / "hope_schema.json"


@dataclass(frozen=True)
class FieldSpec:
    name: str
    dtype: np.dtype
    dims: tuple[str, ...]
    tail_shape: tuple[int, ...]  # sizes of every dimension after the first
    unit: str | None
    description: str


# force: contact = pressure > threshold; distance: hand-vertex to object distance < threshold (both re-checked on
# the stored fields); transfer: an object-side contact map carried onto the hand (ContactPose), whose inputs the
# store does not hold; none: no contact labels
CONTACT_RULE_KINDS = ("force", "distance", "transfer", "none")


@lru_cache(maxsize=1)
def schema() -> dict:
    with open(SCHEMA_PATH, encoding="utf-8") as f:
        return json.load(f)


def _spec(name: str, entry: dict) -> FieldSpec:
    dims = schema()["dimensions"]
    tail = tuple(int(dims[d]["size"]) for d in entry["dims"][1:])
    return FieldSpec(name, np.dtype(entry["dtype"]), tuple(entry["dims"]), tail, entry.get("unit"),
                     entry["description"])


SCHEMA_VERSION: str = schema()["version"]
SCHEMA_MAJOR: int = int(SCHEMA_VERSION.split(".")[0])
READABLE_MAJORS: tuple[int, ...] = tuple(schema()["readable_majors"])
NUM_VERTICES: int = int(schema()["dimensions"]["vertex"]["size"])
FRAME_FIELDS: dict[str, FieldSpec] = {k: _spec(k, v) for k, v in schema()["frame_fields"].items()}
STORE_FIELDS: dict[str, FieldSpec] = {k: FieldSpec(k, np.dtype(v["dtype"]), tuple(v["dims"]), (), None, v["description"])
                                      for k, v in schema()["store_fields"].items()}
MANO_FIELDS = tuple(k for k in FRAME_FIELDS if k.startswith("mano_"))
REQUIRED_ATTRS = tuple(k for k, v in schema()["store_attributes"].items() if v.get("required"))
PRESSURE_UNITS = tuple(schema()["store_attributes"]["pressure_unit"]["enum"])


def fill_value(name: str):
    raw = schema()["frame_fields"][name]["fill"]
    return np.nan if raw == "NaN" else raw


def check_major(version: str, where: str) -> None:
    """Refuse a store written with a schema major this code cannot read."""
    try:
        major = int(str(version).split(".")[0])
    except ValueError:
        raise HopeError(f"{where}: field 'schema_version' is {version!r}, not a semantic version") from None
    if major not in READABLE_MAJORS:
        readable = ", ".join(f"{m}.x" for m in READABLE_MAJORS)
        raise HopeError(f"{where}: field 'schema_version' is {version}, not readable by this toolkit "
                        f"(it reads schema {readable}); convert again or use a matching toolkit release")


def check_attrs(attrs: dict, where: str) -> None:
    missing = [k for k in REQUIRED_ATTRS if k not in attrs]
    if missing:
        raise HopeError(f"{where}: store attribute(s) {', '.join(missing)} missing")
    if attrs["pressure_unit"] not in PRESSURE_UNITS:
        raise HopeError(f"{where}: field 'pressure_unit' is {attrs['pressure_unit']!r}, expected one of {PRESSURE_UNITS}")
    rule = attrs["contact_rule"]
    if not isinstance(rule, dict) or rule.get("kind") not in CONTACT_RULE_KINDS:
        raise HopeError(f"{where}: field 'contact_rule' must be an object with kind {'|'.join(CONTACT_RULE_KINDS)}, "
                        f"got {rule!r}")
    if rule["kind"] == "force" and rule.get("unit") != attrs["pressure_unit"]:
        raise HopeError(f"{where}: field 'contact_rule' unit {rule.get('unit')!r} differs from pressure_unit "
                        f"{attrs['pressure_unit']!r}")


def distance_threshold(rule: dict) -> tuple[float, str] | None:
    """(threshold, unit) of a distance contact rule; None for other rules."""
    if rule.get("kind") != "distance":
        return None
    if "threshold_mm" in rule:
        return float(rule["threshold_mm"]), "mm"
    return float(rule["threshold"]), str(rule.get("unit", "mm"))


def distance_unit(attrs: dict) -> str:
    """Unit of object_distance_mm in this store: mm, or the store's distance_unit (e.g. MOW units)."""
    return str(attrs.get("distance_unit", "mm"))


def check_frames(frames: dict[str, np.ndarray], attrs: dict, where: str) -> int:
    """Validate one track's per-frame arrays against the schema and the store's rules.

    Returns the number of frames. Raises HopeError naming `where` and the field at fault.
    """
    unknown = sorted(set(frames) - set(FRAME_FIELDS))
    if unknown:
        raise HopeError(f"{where}: unknown field(s) {', '.join(unknown)} (schema v{SCHEMA_VERSION})")
    missing = [k for k in FRAME_FIELDS if k not in frames]
    if missing:
        raise HopeError(f"{where}: field(s) {', '.join(missing)} missing")
    n = None
    for name, spec in FRAME_FIELDS.items():
        arr = frames[name]
        if not isinstance(arr, np.ndarray):
            raise HopeError(f"{where}: field '{name}' is {type(arr).__name__}, expected a numpy array")
        if arr.dtype != spec.dtype:
            raise HopeError(f"{where}: field '{name}' has dtype {arr.dtype}, expected {spec.dtype}")
        if arr.ndim != 1 + len(spec.tail_shape) or arr.shape[1:] != spec.tail_shape:
            raise HopeError(f"{where}: field '{name}' has shape {arr.shape}, expected (frame, "
                            f"{', '.join(map(str, spec.tail_shape))})".replace(", )", ")"))
        if n is None:
            n = arr.shape[0]
        elif arr.shape[0] != n:
            raise HopeError(f"{where}: field '{name}' has {arr.shape[0]} frames, other fields have {n}")
    p, pv = frames["pressure"], frames["pressure_valid"]
    c, cv = frames["contact"], frames["contact_valid"]
    if np.any(pv & ~np.isfinite(p)):
        raise HopeError(f"{where}: field 'pressure' is NaN or infinite where pressure_valid is true")
    if np.any(pv & (p < 0)):
        raise HopeError(f"{where}: field 'pressure' is negative where pressure_valid is true (min {p[pv].min():.4g})")
    if np.any(~pv & (p != 0)):
        raise HopeError(f"{where}: field 'pressure' is non-zero where pressure_valid is false")
    if np.any(c & ~cv):
        raise HopeError(f"{where}: field 'contact' is set where contact_valid is false")
    d = frames["object_distance_mm"]
    if np.any(d < 0):
        raise HopeError(f"{where}: field 'object_distance_mm' is negative")
    rule = attrs["contact_rule"]
    both = pv & cv
    if rule["kind"] == "force" and np.any(c[both] != (p[both] > float(rule["threshold"]))):
        bad = int(np.count_nonzero(c[both] != (p[both] > float(rule["threshold"]))))
        raise HopeError(f"{where}: field 'contact' disagrees with the force rule pressure > {rule['threshold']} "
                        f"{rule['unit']} on {bad} vertex-frames")
    rule_thr = distance_threshold(rule)
    if rule_thr is not None:
        thr, unit = rule_thr
        if unit != distance_unit(attrs):
            raise HopeError(f"{where}: field 'contact_rule' threshold is in {unit}, object_distance_mm is stored in "
                            f"{distance_unit(attrs)} (store attribute distance_unit)")
        # float16 storage can round a distance across the threshold: ignore vertices within one
        # float16 step of it.
        step = float(np.spacing(np.float16(thr)))
        df = d.astype(np.float32)
        known = cv & np.isfinite(df) & (np.abs(df - thr) > step)
        wrong = c[known] != (df[known] < thr)
        if np.any(wrong):
            bad = int(np.count_nonzero(wrong))
            raise HopeError(f"{where}: field 'contact' disagrees with the distance rule < {thr} mm on {bad} vertex-frames")
    for name in ("mano_hand_pose", "mano_global_orient", "mano_transl", "mano_betas"):
        v = frames[name][frames["mano_valid"]]
        if not np.all(np.isfinite(v)):
            raise HopeError(f"{where}: field '{name}' is not finite where mano_valid is true")
    return int(n)

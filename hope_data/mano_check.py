"""`hope-convert check-mano DIR`: what the toolkit reads from a MANO folder, and whether it is plausible.

A lab runs it once on its licensed files before converting a whole release: counts, joints, the palm
side per hand (the joint rule every label uses), the fingertip ids, whether the left file mirrors
the right, and the file's format quirks. Problems (a template in millimetres, a palm side the
fingertips contradict, a left file that is not the right's mirror, ...) exit non-zero.
"""
from __future__ import annotations

import io
import pickletools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hope_data import mano
from hope_data.errors import HopeError
from hope_data.safe_pickle import MANO_ALLOWED, ChumpyStub, restricted_load

HAND_LENGTH_M = (0.12, 0.30)  # wrist to the middle fingertip of an adult hand, metres
PALMAR_FRACTION = (0.3, 0.7)
TIP_RULE_MIN_COSINE = 0.8  # the palm normal from the MCP joints against the one from the fingertips
MIRROR_TOLERANCE_M = 1e-4
# distal joint of each fingertip (thumb, index, middle, ring, little) in the internal joint order
TIP_DISTAL_JOINT = (15, 3, 6, 12, 9)


@dataclass
class SideReport:
    side: str
    lines: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    arrays: mano.ManoArrays | None = None


def _classes(data: bytes) -> list[str]:
    """The module.name of every class the pickle names (read from its opcodes; nothing is run)."""
    names, strings = set(), []
    for op, arg, _ in pickletools.genops(io.BytesIO(data)):
        if op.name == "GLOBAL":
            names.add(str(arg).replace(" ", "."))
        elif op.name in ("SHORT_BINUNICODE", "BINUNICODE", "UNICODE"):
            strings.append(str(arg))
        elif op.name == "STACK_GLOBAL" and len(strings) >= 2:
            names.add(f"{strings[-2]}.{strings[-1]}")
    return sorted(names)


def _kind(value) -> str:
    if isinstance(value, ChumpyStub):
        return f"chumpy {type(value).__name__.removeprefix('Chumpy').removesuffix('Stub') or 'Ch'}"
    if hasattr(value, "toarray"):
        return type(value).__name__
    if isinstance(value, np.ndarray):
        return f"ndarray {value.dtype}"
    return type(value).__name__


def _quirks(path: Path) -> list[str]:
    from hope_data.bounded import read_bytes
    from hope_data.safe_pickle import MAX_PICKLE_BYTES

    data = read_bytes(path, max_bytes=MAX_PICKLE_BYTES, what="a MANO pickle")
    obj = restricted_load(io.BytesIO(data), MANO_ALLOWED, label=str(path))
    proto = data[1] if data[:1] == b"\x80" else 0
    kinds = ", ".join(f"{k} {_kind(obj[k])}" for k in ("shapedirs", "J_regressor", "f", "kintree_table") if k in obj)
    root = np.asarray(obj["kintree_table"])[0, 0] if "kintree_table" in obj else None
    extra = sorted(set(obj) - set(mano._EXPECTED_SHAPES))
    return [f"format: pickle protocol {proto}; {kinds}; kintree root stored as {root}",
            f"classes named: {', '.join(_classes(data)) or 'none'}",
            f"other keys: {', '.join(extra) or 'none'}"]


def check_side(mano_dir: Path, side: str) -> SideReport:
    rep = SideReport(side)
    try:
        arrays = mano.load_mano_arrays(mano_dir, side)
        palm = mano.palm_side(arrays)
    except HopeError as e:
        rep.problems.append(str(e))
        return rep
    rep.arrays = arrays
    kind = "GENERATED STAND-IN, NOT MANO" if arrays.is_standin else "MANO"
    rep.lines.append(f"{side}: {arrays.path} ({kind}), sha256 {arrays.sha256[:16]}...")
    joints = arrays.J_regressor @ arrays.v_template
    tips = arrays.v_template[list(mano.FINGERTIP_VERTEX_IDS)]
    length = float(np.linalg.norm(tips[2] - joints[0]))
    tree = "MANO's" if tuple(arrays.parents) == mano.MANO_PARENTS else f"NOT MANO's: {list(arrays.parents)}"
    rep.lines.append(f"  vertices {len(arrays.v_template)}, faces {len(arrays.faces)}, joints {len(joints)} "
                     f"(kinematic tree {tree}); wrist to middle fingertip {length:.3f} m")
    if tuple(arrays.parents) != mano.MANO_PARENTS:
        rep.problems.append(f"{arrays.path}: key 'kintree_table' is not MANO's tree: the finger order the palm rule "
                            "relies on is unknown")
    if not HAND_LENGTH_M[0] <= length <= HAND_LENGTH_M[1]:
        rep.problems.append(f"{arrays.path}: key 'v_template': wrist to middle fingertip is {length:.4g}, expected "
                            f"{HAND_LENGTH_M[0]}-{HAND_LENGTH_M[1]} m (a template in other units?)")
    cos = float(palm.normal @ palm.tip_normal)
    frac = palm.palmar_count / len(arrays.v_template)
    rep.lines.append(f"  palm normal (wrist, index and little MCP joints) ({', '.join(f'{x:.3f}' for x in palm.normal)});"
                     f" the fingertips' rule agrees to cos {cos:.3f}; palmar vertices {palm.palmar_count} / "
                     f"{len(arrays.v_template)}")
    if cos < TIP_RULE_MIN_COSINE:
        rep.problems.append(f"{arrays.path}: the palm normal from the MCP joints and from the fingertip vertices "
                            f"disagree (cos {cos:.2f}): joints or fingertip ids are not MANO's")
    if not PALMAR_FRACTION[0] <= frac <= PALMAR_FRACTION[1]:
        rep.problems.append(f"{arrays.path}: {palm.palmar_count} palmar vertices ({100 * frac:.0f} %), expected "
                            f"{100 * PALMAR_FRACTION[0]:.0f}-{100 * PALMAR_FRACTION[1]:.0f} %")
    dominant = arrays.weights.argmax(1)
    off = [f"{v} (on joint {dominant[v]}, expected {j})" for v, j in zip(mano.FINGERTIP_VERTEX_IDS, TIP_DISTAL_JOINT)
           if dominant[v] != j]
    rep.lines.append(f"  fingertip ids {', '.join(map(str, mano.FINGERTIP_VERTEX_IDS))} (thumb..little, smplx's): "
                     + ("each skinned to its finger's distal joint" if not off else "OFF " + "; ".join(off)))
    if off:
        rep.problems.append(f"{arrays.path}: fingertip vertices not on their distal segments: {'; '.join(off)}")
    rep.lines += [f"  {q}" for q in _quirks(arrays.path)]
    return rep


def check_mano_dir(mano_dir) -> tuple[list[str], list[str]]:
    """(report lines, problems) for a MANO folder holding MANO_RIGHT.pkl and MANO_LEFT.pkl."""
    mano_dir = mano.resolve_mano_dir(mano_dir)
    reports = [check_side(mano_dir, s) for s in ("right", "left")]
    lines = [f"MANO folder {mano_dir}"] + [line for r in reports for line in r.lines]
    problems = [p for r in reports for p in r.problems]
    right, left = (r.arrays for r in reports)
    if right is not None and left is not None:
        gap = float(np.abs(left.v_template - right.v_template * [-1, 1, 1]).max())
        same_faces = np.array_equal(np.sort(left.faces, 1), np.sort(right.faces, 1))
        lines.append(f"left mirrors right in x: largest gap {1000 * gap:.3f} mm; same triangles: {same_faces}")
        if gap > MIRROR_TOLERANCE_M or not same_faces:
            problems.append(f"{left.path}: the left template is not the right one mirrored in x (largest gap "
                            f"{1000 * gap:.2f} mm, same triangles {same_faces}): vertex v would not be the same point "
                            "on both hands")
        released = mano.load_mano_arrays(mano_dir, "left", "as-released")
        bug = bool(np.allclose(released.shapedirs[:, 0], right.shapedirs[:, 0], rtol=1e-6, atol=1e-12))
        lines.append("left shapedirs x row equals the right's (the released-file bug, smplx issue 48): "
                     + ("yes: left model 'fixed' negates it, 'as-released' keeps it; each source states which its "
                        "fits use" if bug else "no: the file is already fixed; both left models are the same"))
    lines.append("verdict: " + ("plausible" if not problems else f"{len(problems)} problem(s)"))
    return lines, problems

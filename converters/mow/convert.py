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

from pathlib import Path
from typing import Annotated, Iterator, Optional

import numpy as np
import typer

from converters.distance_contact import DistanceLabeller, RigidPart, stored_distance
from converters.options import ManoDir, source_command
from converters.conversion import Converter
from converters.mow.haco_files import haco_label_dirs, read_haco_label, read_split_file, split_name
from converters.mow.hand import MowHand, is_rotation, mow_hand
from converters.mow.image import mow_intrinsics, read_image
from converters.mow.object_mesh import (WATERTIGHT_DIR, center_vertices, make_watertight,
                                        normalise_like_neural_renderer, object_rest_mesh, read_obj_like_neural_renderer)
from converters.mow.poses import (MAX_ABS_VALUE, MAX_ROTVEC_RAD, POSES_FILE, SCALE_RANGE, _ID_RE, MowEntry,
                                  parse_entry, place, read_poses)
from hope_data.errors import HopeError
from hope_data.store import Track

# the reading, object, hand and image steps live beside this file; their names stay importable from here
__all__ = ["MOWConverter", "command", "DEFAULT_THRESHOLD", "DEFAULT_CLAMP", "DISTANCE_UNIT", "CONTACT_LABEL_MODES",
           "POSES_FILE", "WATERTIGHT_DIR", "MAX_ABS_VALUE", "MAX_ROTVEC_RAD", "SCALE_RANGE", "MowEntry", "parse_entry",
           "read_poses", "place", "read_haco_label", "read_split_file", "split_name", "haco_label_dirs",
           "read_obj_like_neural_renderer", "normalise_like_neural_renderer", "center_vertices", "make_watertight",
           "object_rest_mesh", "read_image", "mow_intrinsics", "MowHand", "is_rotation", "mow_hand"]

DEFAULT_THRESHOLD = 0.035  # HACO cfg.MODEL.c_thres_in_the_wild, MOW units
DEFAULT_CLAMP = 0.05  # stored distances are clamped here (MOW units)
DISTANCE_UNIT = "mow_units"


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


@source_command
def command(
    raw: Annotated[Path, typer.Argument(help="MOW folder holding images/, models/ and poses.json "
                                        "(optionally HACO's watertight_models/).")],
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
) -> MOWConverter:
    """Convert MOW (in-the-wild images) to a contact-only HOPE store (HACO protocol)."""
    return MOWConverter(raw, mano_dir, split_file=split_file, threshold=threshold, clamp=clamp,
                        watertight=watertight, contact_labels=contact_labels, haco_labels=haco_labels)

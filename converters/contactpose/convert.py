"""Convert ContactPose (contactpose_data/full<P>_<intent>/<object>/ grasps) to a contact-only HOPE store.

One unit per grasp (participant, intent, object); one track per valid hand and valid camera (kinect2_left,
kinect2_middle, kinect2_right), every annotated frame. The hand is the grasp's MANO fit
(``mano_fits_<N>.json``: PCA pose with the mean added, ``hTm`` into the object frame; static relative to the
object unless annotated ``moving``), posed with the side's MANO file as released and stored in each stored
image's camera frame (left and right images are stored transposed; ``camera_K`` is that image's). Contact, one
map per grasp, on the MANO vertices: ContactPose's published transfer from the thermal contact map (object
points >= 0.4 after texture_proc mark their <= 10 nearest MANO vertices within 15 mm; an unobserved object
value 0 never gives a negative label), or with ``--contact-rule distance`` HACO's geometric rule (< 10 mm to
the object model). Pressure is never valid. Splits: the official object or participant protocol.
Layout and conventions: ../shared/formats/contactpose.md.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import typer

from converters.contactpose import release as cp
from converters.contactpose.contact import DegenerateMap, transfer_labels, transfer_rule
from converters.contactpose.files import (
    Annotations,
    check_map_on_model,
    read_annotations,
    read_contact_map,
    read_mano_fits,
    read_object_model,
)
from converters.contactpose.hands import PosedFit, pose_fit, rigid_inverse
from converters.contactpose.images import read_camera_images
from converters.conversion import Converter
from converters.distance_contact import (
    DEFAULT_CLAMP_MM,
    DEFAULT_THRESHOLD_MM,
    DistanceLabeller,
    RigidPart,
    stored_distance,
)
from converters.options import ClampMm, ManoDir, Split, ThresholdMm, source_command
from hope_data.checks import plausible_mano, unit_tracks
from hope_data.errors import HopeError
from hope_data.store import Track

_SESSION_RE = re.compile(cp.SESSION_PATTERN)
_OBJECT_RE = re.compile(r"^[a-z0-9_]+$")


@dataclass
class HandLabels:
    """One hand's labels for every frame of the grasp."""

    contact: np.ndarray  # (F, V) bool
    valid: np.ndarray  # (F, V) bool
    distance_mm: np.ndarray | None  # (F, V) stored distances (distance rule), else None
    summary: dict


class ContactPoseConverter(Converter):
    name = "contactpose"

    def __init__(self, raw: Path, mano_dir: Path | str | None = None, *, contact_rule: str = "transfer",
                 protocol: str = "objects", mano_fits: int = cp.DEFAULT_MANO_FITS,
                 threshold_mm: float = DEFAULT_THRESHOLD_MM, clamp_mm: float = DEFAULT_CLAMP_MM,
                 object_models: Path | str | None = None, split: str | None = None):
        from hope_data.mano import resolve_mano_dir

        if contact_rule not in cp.CONTACT_RULES:
            raise HopeError(f"--contact-rule: expected one of {', '.join(cp.CONTACT_RULES)}, got {contact_rule!r}")
        if protocol not in cp.PROTOCOLS:
            raise HopeError(f"--protocol: expected one of {', '.join(cp.PROTOCOLS)}, got {protocol!r}")
        if not 1 <= int(mano_fits) <= 45:
            raise HopeError(f"--mano-fits: expected a number of PCA components in 1..45, got {mano_fits!r}")
        if split is not None and split not in cp.SPLITS:
            raise HopeError(f"--split: ContactPose's official splits are {', '.join(cp.SPLITS)}, got {split!r}")
        if not 0 < threshold_mm <= clamp_mm:
            raise HopeError(f"--threshold-mm: need 0 < threshold ({threshold_mm}) <= --clamp-mm ({clamp_mm})")
        self.mano_dir = str(resolve_mano_dir(mano_dir))
        super().__init__(raw, {"contact_rule": contact_rule, "protocol": protocol, "mano_fits": int(mano_fits),
                               "threshold_mm": threshold_mm, "clamp_mm": clamp_mm, "split": split,
                               "object_models": None if object_models is None else str(object_models)})
        self.contact_rule, self.protocol, self.mano_fits = contact_rule, protocol, int(mano_fits)
        self.threshold_mm, self.clamp_mm, self.split = float(threshold_mm), float(clamp_mm), split
        self.object_models = None if object_models is None else str(object_models)

    # -- layout --------------------------------------------------------------------------------
    @property
    def grasps_root(self) -> Path:
        """RAW/contactpose_data, or RAW itself where it holds the full<P>_<intent> folders."""
        inner = self.raw / cp.GRASPS_DIR
        return inner if inner.is_dir() else self.raw

    @property
    def models_root(self) -> Path:
        if self.object_models is not None:
            return Path(self.object_models)
        for base in (self.raw, self.grasps_root.parent):
            if (base / cp.OBJECT_MODELS_DIR).is_dir():
                return base / cp.OBJECT_MODELS_DIR
        return self.raw / cp.OBJECT_MODELS_DIR

    def units(self) -> list[str]:
        root = self.grasps_root
        if not root.is_dir():
            raise HopeError(f"{self.raw}: ContactPose data folder not found")
        units = []
        for session in sorted(p for p in root.iterdir() if p.is_dir() and _SESSION_RE.match(p.name)):
            participant = int(_SESSION_RE.match(session.name).group(1))
            for grasp in sorted(p for p in session.iterdir() if p.is_dir()):
                if grasp.name in cp.SPECIAL_FOLDERS:  # hands/, palm_print/: no object grasp
                    continue
                if self.split is None or cp.official_split(self.protocol, participant, grasp.name) == self.split:
                    units.append(f"{session.name}/{grasp.name}")
        return units

    def store_attrs(self) -> dict:
        from hope_data.mano import load_mano_arrays

        files = {}
        for side in cp.HANDS:
            try:
                files[f"MANO_{side.upper()}.pkl"] = load_mano_arrays(self.mano_dir, side, cp.LEFT_MODEL).sha256
            except HopeError:
                pass
        if self.contact_rule == "transfer":
            rule, extra = transfer_rule(), {}
        else:
            rule = DistanceLabeller([], threshold_mm=self.threshold_mm, clamp_mm=self.clamp_mm).rule(["object_model"])
            extra = {"distance_clamp_mm": self.clamp_mm}
        return {
            "source_release": "ContactPose (facebookresearch/ContactPose layout: contactpose_data/full<P>_<intent>/"
                              "<object>/, object_models/)",
            "pressure_unit": "kPa",
            "contact_rule": rule,
            **extra,
            "mano_origin": "ground_truth",
            "image_mode": "full",
            "mano_files": files,
            "mano_left_model": cp.LEFT_MODEL,
            "mano_fits": cp.mano_fits_name(self.mano_fits),
            "splits": {"protocol": self.protocol, "test_objects": list(cp.TEST_OBJECTS),
                       "test_participants": list(cp.TEST_PARTICIPANTS),
                       "source": "ContactPose-ML train_test_splits.py (split_objects, split_participants); no val"},
            "licence": dict(cp.LICENCE),
            "assumptions": self._assumptions(),
        }

    def _assumptions(self) -> list[str]:
        rule = ("contact: ContactPose's transfer rule (contact_rule kind and method 'transfer'; its input, the "
                "object-side thermal map, is not in the store, so no stored field re-checks it); raw value 0 = not "
                "seen, never a negative"
                if self.contact_rule == "transfer" else
                f"contact: HACO's rule, distance to object_models/<object>.ply (mm -> m) < {self.threshold_mm:g} mm; "
                "the thermal map's values are not used: a grasp's map (a separate download) is read where present, "
                "to check it is this object's mesh, and where absent the track meta says contact_map 'absent'")
        return [
            rule,
            f"{cp.mano_fits_name(self.mano_fits)}: pose = 3 global axis-angle + N PCA coefficients relative to the "
            "MANO mean (flat_hand_mean=False), zero translation, hTm = inv(mTc) into the hand frame",
            f"left hands posed with the {cp.LEFT_MODEL!r} left MANO model (the release's fits: official MANO code)",
            "stored images as released (left/right transposed, middle rotated 180 degrees); camera_K = K' with "
            "A K = K' Rc, flips at W and H as utilities/misc.py get_A; MANO in the stored image's frame Rc cTo oTh hTm",
            "pressure is never valid (ContactPose has no pressure); one contact map per grasp, so labels are the "
            "same in every frame of a static hand; a moving hand gets no transfer label",
            "a frame whose object pose (oTw) is null or not a pose has no MANO and no labels; a frame without its "
            f"PNG keeps its labels without an image; timestamp_ns = frame / {cp.FPS:g} fps (inferred rate)",
        ]

    # -- one grasp -------------------------------------------------------------------------------
    def convert_unit(self, unit: str) -> list[Track]:
        session, object_name = unit.split("/")
        match = _SESSION_RE.match(session)
        grasp_dir = self.grasps_root / session / object_name
        if match is None or object_name not in cp.OBJECT_NAMES:
            raise HopeError(f"{grasp_dir}: folder name is not a ContactPose grasp (full<P>_<use|handoff>/<one of the "
                            "25 objects>)")
        participant, intent = int(match.group(1)), match.group(2)
        ann = read_annotations(grasp_dir / cp.ANNOTATIONS)
        fits = read_mano_fits(grasp_dir / cp.mano_fits_name(self.mano_fits), self.mano_fits)
        model_path = self.models_root / cp.object_model_name(object_name)
        model_v, model_f = read_object_model(model_path)
        map_path = grasp_dir / cp.contact_map_name(object_name)
        cmap = None  # the distance rule does not use the map's values: it is only checked, where present
        if self.contact_rule == "transfer" or map_path.exists():
            cmap = read_contact_map(map_path)
            check_map_on_model(cmap, model_path, model_v)
        hands = [h for h in (0, 1) if ann.hand_valid[h] and fits[h] is not None]
        if not hands:
            raise HopeError(f"{grasp_dir / cp.ANNOTATIONS}: field 'hands' has no hand that is valid there and in "
                            f"{cp.mano_fits_name(self.mano_fits)} (valid: annotations {list(ann.hand_valid)}, fits "
                            f"{[f is not None for f in fits]})")
        posed = {h: pose_fit(fits[h], self.mano_dir) for h in hands}
        placement = {h: self._hand_in_object(ann, h) for h in hands}
        labels = {h: self._labels(posed[h], placement[h], ann.hand_moving[h], cmap, model_v, model_f) for h in hands}
        splits = {p: cp.official_split(p, participant, object_name) for p in cp.PROTOCOLS}
        base_meta = {"participant": participant, "intent": intent, "object": object_name, "splits": splits,
                     "mano_fits": self.mano_fits, "contact_map": "read" if cmap is not None else "absent",
                     "contact_map_encoding": cmap.encoding if cmap is not None else None,
                     "hands_valid": {"annotations": list(ann.hand_valid), "mano_fits": [f is not None for f in fits]},
                     "object_pose_not_optimized": int((~ann.object_pose_optimized).sum())}
        tracks, skipped = [], {}
        for camera in cp.CAMERAS:
            cam = ann.cameras.get(camera)
            if cam is None or not cam.valid:
                continue
            tracks += self._camera_tracks(unit, grasp_dir, ann, cam, hands, posed, placement, labels,
                                          splits[self.protocol], base_meta, skipped)
        if not tracks and not skipped:
            raise HopeError(f"{grasp_dir / cp.ANNOTATIONS}: field 'cameras' has no valid camera")
        return unit_tracks(unit, tracks, skipped)

    def _hand_in_object(self, ann: Annotations, h: int) -> np.ndarray:
        """(F, 4, 4) oTh per frame: identity for a static hand, inv(hTo) for a moving one (NaN where absent)."""
        if not ann.hand_moving[h]:
            return np.broadcast_to(np.eye(4), (ann.num_frames, 4, 4)).copy()
        return rigid_inverse(ann.hTo[h])

    def _labels(self, posed: PosedFit, oTh: np.ndarray, moving: bool, cmap, model_v, model_f) -> HandLabels:
        n = len(oTh)
        frames_ok = np.isfinite(oTh).all(axis=(1, 2))
        if self.contact_rule == "transfer":
            if moving:  # one static map cannot be attributed to a hand that moves over the grasp
                return HandLabels(np.zeros((n, 778), bool), np.zeros((n, 778), bool), None, {"moving_hand": True})
            try:
                lab = transfer_labels(cmap.vertices, cmap.raw, posed.object_vertices())
            except DegenerateMap as e:
                raise HopeError(f"{cmap.path}: field 'red' cannot be rescaled by texture_proc ({e}; it divides by "
                                "max - min)") from None
            # one map and a still hand: the same labels in every frame
            return HandLabels(np.repeat(lab.contact[None], n, 0), np.repeat(lab.valid[None], n, 0), None, lab.summary())
        labeller = DistanceLabeller([RigidPart("object", np.asarray(model_v) / 1000.0, np.asarray(model_f))],
                                    threshold_mm=self.threshold_mm, clamp_mm=self.clamp_mm)
        if moving:
            got = labeller.label(posed.object_vertices(np.where(frames_ok[:, None, None], oTh, np.eye(4))),
                                 [np.broadcast_to(np.eye(4), (n, 4, 4))], valid=frames_ok)
            contact, dist, valid = got.contact, got.distance_mm, np.repeat(frames_ok[:, None], 778, 1)
        else:
            got = labeller.label(posed.object_vertices()[None], [np.eye(4)[None]])
            contact, dist = np.repeat(got.contact, n, 0), np.repeat(got.distance_mm, n, 0)
            valid = np.ones((n, 778), bool)
        return HandLabels(contact, valid, stored_distance(dist, contact, self.threshold_mm),
                          {"contact_vertices_first_frame": int(contact[0].sum())})

    def _camera_tracks(self, unit, grasp_dir, ann, cam, hands, posed, placement, labels, split, base_meta,
                       skipped) -> list[Track]:
        """The camera's track of each hand; a camera that cannot be used is recorded in ``skipped``."""
        track_ids = {h: f"{unit}/{cam.name}/{cp.HANDS[h]}" for h in hands}
        color_dir = grasp_dir / cp.IMAGE_DIR / cam.name / "color"
        if not color_dir.is_dir():
            raise HopeError(f"{color_dir}: folder is missing for camera {cam.name}, valid in {cp.ANNOTATIONS} (field "
                            f"'cameras.{cam.name}.valid'); download or decode the grasp's images first")
        if cam.wTc is None:
            for h in hands:
                skipped[track_ids[h]] = f"{ann.path}: field 'cameras.{cam.name}.wTc' is null or not a pose"
            return []
        size = cp.stored_size(cam.name, cam.sensor)
        images = read_camera_images(color_dir, ann.num_frames, size)
        if images.problem:
            for h in hands:
                skipped[track_ids[h]] = images.problem
            return []
        K, Rc = cp.stored_camera(cam.name, cam.fx, cam.fy, cam.cx, cam.cy, cam.sensor)
        Rc4 = np.eye(4)
        Rc4[:3, :3] = Rc
        cTo = rigid_inverse(ann.oTw @ cam.wTc)  # NaN where the frame's object pose is absent
        frames_idx = np.arange(ann.num_frames)
        out = []
        for h in hands:
            fr = Track.empty_labels(ann.num_frames)
            masked = self._fill_mano(fr, posed[h], Rc4 @ cTo @ placement[h])
            ok = fr["mano_valid"]
            fr["contact_valid"][ok] = labels[h].valid[ok]
            fr["contact"][ok] = labels[h].contact[ok] & labels[h].valid[ok]
            if labels[h].distance_mm is not None:
                fr["object_distance_mm"][ok] = labels[h].distance_mm[ok]
            fr["camera_K"][:] = K
            fr["source_frame"][:] = frames_idx
            fr["timestamp_ns"][:] = np.round(frames_idx * (1e9 / cp.FPS)).astype(np.int64)
            meta = {**base_meta, "hand_index": h, "moving": bool(ann.hand_moving[h]), "contact": labels[h].summary,
                    "stored_image_size": list(size), "sensor_size": list(cam.sensor),
                    "missing_images": images.missing, "extra_images": images.extra,
                    "masked_frames": masked}
            out.append(Track(track_id=track_ids[h], split=split, side=cp.HANDS[h], camera=cam.name, sequence=unit,
                             frames=fr, images=images.jpegs, meta=meta))
        return out

    def _fill_mano(self, fr: dict, posed: PosedFit, T: np.ndarray) -> dict[str, list[int]]:
        """MANO inputs of every frame whose hand-to-camera transform T (F, 4, 4) is known and gives a plausible
        hand; returns the frames left without, by why: 'object_pose' (a null or non-pose oTw, or hTo of a moving
        hand) and 'mano' (an implausible result)."""
        known = np.flatnonzero(np.isfinite(T).all(axis=(1, 2)))
        if known.size:
            go, transl = posed.in_frame(T[known])
            n = len(known)
            ok = plausible_mano(go, np.broadcast_to(posed.hand_pose, (n, 45)), np.broadcast_to(posed.betas, (n, 10)),
                                transl)
            rows = known[ok]
            fr["mano_valid"][rows] = True
            fr["mano_global_orient"][rows] = go[ok]
            fr["mano_transl"][rows] = transl[ok]
            fr["mano_hand_pose"][rows] = posed.hand_pose
            fr["mano_betas"][rows] = posed.betas
        unknown = np.setdiff1d(np.arange(len(T)), known)
        implausible = np.setdiff1d(known, np.flatnonzero(fr["mano_valid"]))
        masked = {"object_pose": unknown.tolist(), "mano": implausible.tolist()}
        return {k: v for k, v in masked.items() if v}


@source_command
def command(
    raw: Annotated[Path, typer.Argument(help="ContactPose data folder holding contactpose_data/ and object_models/ "
                                        "(or contactpose_data itself, object_models/ beside it).")],
    mano_dir: ManoDir = None,
    contact_rule: Annotated[str, typer.Option("--contact-rule", help="transfer: ContactPose's published rule from the "
                            "thermal contact map (>= 0.4 after texture_proc, <= 10 MANO vertices within 15 mm); "
                            "distance: HACO's, distance to the object model < --threshold-mm.")] = "transfer",
    protocol: Annotated[str, typer.Option("--protocol", help="Official split: objects (test: mug, pan, wine_glass) | "
                        "participants (test: 5, 15, 25, 35, 45).")] = "objects",
    mano_fits: Annotated[int, typer.Option("--mano-fits", min=1, max=45, help="Read mano_fits_<N>.json (N PCA "
                         "pose components; the release's loader reads 15).")] = cp.DEFAULT_MANO_FITS,
    threshold_mm: ThresholdMm = DEFAULT_THRESHOLD_MM,
    clamp_mm: ClampMm = DEFAULT_CLAMP_MM,
    object_models: Annotated[Optional[Path], typer.Option("--object-models", help="Folder of <object>.ply models in "
                             "millimetres (default: object_models/ in or beside RAW).", show_default=False)] = None,
    split: Split = None,
) -> ContactPoseConverter:
    return ContactPoseConverter(raw, mano_dir, contact_rule=contact_rule, protocol=protocol, mano_fits=mano_fits,
                                threshold_mm=threshold_mm, clamp_mm=clamp_mm, object_models=object_models, split=split)

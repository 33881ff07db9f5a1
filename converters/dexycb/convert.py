"""Convert DexYCB (subject/sequence/camera-serial folders) to a HOPE store with distance-based contact.

Every frame's ground-truth MANO hand (PCA pose, 45 components, mean-relative) and grasped YCB object
are posed in the label file's camera frame; each hand vertex is in contact when its unsigned distance
to the object surface is below the threshold (HACO protocol). One track per camera serial; the
labels of a frame are computed once and shared by every camera that annotates the hand (from the
first camera whose hand and object poses pass hope_data.checks; a NaN pose is masked, never posed).
Left hands are posed with the left MANO model the annotations were fitted with (`LEFT_MODEL`).
Layout and conventions: ../shared/formats/dexycb.md.
"""
from __future__ import annotations

import re
import sys
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
import yaml

from converters.distance_contact import (
    DEFAULT_CLAMP_MM,
    DEFAULT_THRESHOLD_MM,
    DistanceLabeller,
    RigidPart,
    pose_matrix,
    stored_distance,
)
from hope_data.checks import check_jpeg, plausible_mano, plausible_rigid, unit_tracks
from converters.options import ClampMm, ManoDir, Split, ThresholdMm, source_command
from converters.conversion import Converter
from hope_data.errors import HopeError
from hope_data.store import Track

# Hard-coded in the official toolkit (dex_ycb.py); the split rules index into these lists.
SUBJECTS = [
    "20200709-subject-01", "20200813-subject-02", "20200820-subject-03", "20200903-subject-04",
    "20200908-subject-05", "20200918-subject-06", "20200928-subject-07", "20201002-subject-08",
    "20201015-subject-09", "20201022-subject-10",
]
SERIALS = [
    "836212060125", "839512060362", "840412060917", "841412060263",
    "932122060857", "932122060861", "932122061900", "932122062010",
]
YCB_CLASSES = {
    1: "002_master_chef_can", 2: "003_cracker_box", 3: "004_sugar_box", 4: "005_tomato_soup_can",
    5: "006_mustard_bottle", 6: "007_tuna_fish_can", 7: "008_pudding_box", 8: "009_gelatin_box",
    9: "010_potted_meat_can", 10: "011_banana", 11: "019_pitcher_base", 12: "021_bleach_cleanser",
    13: "024_bowl", 14: "025_mug", 15: "035_power_drill", 16: "036_wood_block", 17: "037_scissors",
    18: "040_large_marker", 19: "051_large_clamp", 20: "052_extra_large_clamp", 21: "061_foam_brick",
}
SETUPS = ("s0", "s1", "s2", "s3")
SEQUENCES_PER_SUBJECT = 100
FPS = 30.0  # RealSense capture rate (inference; only used for timestamp_ns)
META_KEYS = ("serials", "num_frames", "ycb_ids", "ycb_grasp_ind", "mano_sides", "mano_calib", "extrinsics")
# DexYCB's left-hand annotations were fitted with manopth's left model, which does not apply the
# left shapedirs fix (dex-ycb-toolkit issue 28; hope_data.mano.LEFT_MODELS): every MANO posing of
# this converter uses it, and the store records it.
LEFT_MODEL = "as-released"
_SEQUENCE_RE = re.compile(r"^\d{8}_\d{6}$")
_SUBJECT_RE = re.compile(r"^\d{8}-subject-\d{2}$")


def dexycb_split(setup: str, subject: int, camera: int, sequence: int) -> str:
    """The official split ('train' | 'val' | 'test') of a sample, from its three indices (dex_ycb.py)."""
    if not (0 <= subject < 10 and 0 <= camera < 8 and 0 <= sequence < SEQUENCES_PER_SUBJECT):
        raise ValueError(f"indices out of range: subject {subject}, camera {camera}, sequence {sequence}")
    if setup == "s0":
        if sequence % 5 != 4:
            return "train"
        return "val" if subject in (0, 1) else "test"
    if setup == "s1":
        return "val" if subject == 6 else "test" if subject in (7, 8) else "train"
    if setup == "s2":
        return "val" if camera == 6 else "test" if camera == 7 else "train"
    if setup == "s3":
        group = sequence // 5
        return "val" if group in (3, 19) else "test" if group in (7, 11, 15) else "train"
    raise ValueError(f"unknown DexYCB setup {setup!r}; expected one of {SETUPS}")


def read_yaml(path: Path) -> dict:
    if not path.is_file():
        raise HopeError(f"{path}: file is missing")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise HopeError(f"{path}: not valid YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise HopeError(f"{path}: expected a YAML mapping at the top level")
    return data


def read_meta(path: Path) -> dict:
    meta = read_yaml(path)
    for key in META_KEYS:
        if key not in meta:
            raise HopeError(f"{path}: field '{key}' is missing")
    meta["serials"] = [str(s) for s in meta["serials"]]
    if not isinstance(meta["num_frames"], int) or meta["num_frames"] < 1:
        raise HopeError(f"{path}: field 'num_frames' is {meta['num_frames']!r}, expected a positive integer")
    ids = meta["ycb_ids"]
    if not isinstance(ids, list) or not ids or any(i not in YCB_CLASSES for i in ids):
        raise HopeError(f"{path}: field 'ycb_ids' is {ids!r}, expected YCB class ids 1-21")
    if not isinstance(meta["ycb_grasp_ind"], int) or not 0 <= meta["ycb_grasp_ind"] < len(ids):
        raise HopeError(f"{path}: field 'ycb_grasp_ind' is {meta['ycb_grasp_ind']!r}, expected an index into ycb_ids")
    sides = meta["mano_sides"]
    if not isinstance(sides, list) or not sides or sides[0] not in ("right", "left"):
        raise HopeError(f"{path}: field 'mano_sides' is {sides!r}, expected ['right'] or ['left']")
    if not isinstance(meta["mano_calib"], list) or not meta["mano_calib"]:
        raise HopeError(f"{path}: field 'mano_calib' is {meta['mano_calib']!r}, expected a list of names")
    return meta


def read_betas(root: Path, name: str) -> np.ndarray:
    path = root / "calibration" / f"mano_{name}" / "mano.yml"
    betas = np.asarray(read_yaml(path).get("betas", []), dtype=np.float64)
    if betas.shape != (10,) or not np.all(np.isfinite(betas)):
        raise HopeError(f"{path}: field 'betas' has shape {betas.shape}, expected 10 finite floats")
    return betas


def read_intrinsics(root: Path, serial: str) -> np.ndarray:
    path = root / "calibration" / "intrinsics" / f"{serial}_640x480.yml"
    color = read_yaml(path).get("color")
    try:
        fx, fy, ppx, ppy = (float(color[k]) for k in ("fx", "fy", "ppx", "ppy"))
    except (TypeError, KeyError, ValueError):
        raise HopeError(f"{path}: field 'color' must hold fx, fy, ppx, ppy") from None
    return np.array([[fx, 0, ppx], [0, fy, ppy], [0, 0, 1]], np.float32)


def load_model(root: Path, class_id: int) -> RigidPart:
    """The YCB model in metres; fails on a missing file or a mesh that looks like millimetres."""
    import trimesh

    path = root / "models" / YCB_CLASSES[class_id] / "textured_simple.obj"
    if not path.is_file():
        raise HopeError(f"{path}: object model is missing (class id {class_id})")
    mesh = trimesh.load(path, process=False, skip_materials=True, force="mesh")
    if len(mesh.faces) == 0:
        raise HopeError(f"{path}: object model has no faces")
    extent = float(np.ptp(mesh.vertices, axis=0).max())
    if extent > 2.0:  # YCB objects are < 0.5 m; a larger model is in the wrong unit
        raise HopeError(f"{path}: vertices span {extent:.3g} units, expected metres (< 2)")
    return RigidPart(YCB_CLASSES[class_id], np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64))


def read_label(path: Path, num_objects: int) -> tuple[np.ndarray, np.ndarray]:
    """(pose_m (51,), pose_y (num_objects, 3, 4)) of one labels_XXXXXX.npz."""
    if not path.is_file():
        raise HopeError(f"{path}: label file is missing")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in ("pose_m", "pose_y") if k in z.files}
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as e:
        raise HopeError(f"{path}: truncated or unreadable npz ({e})") from None
    for key, shape in (("pose_m", (1, 51)), ("pose_y", (num_objects, 3, 4))):
        if key not in arrays:
            raise HopeError(f"{path}: field '{key}' is missing")
        if arrays[key].shape != shape:
            raise HopeError(f"{path}: field '{key}' has shape {arrays[key].shape}, expected {shape}")
    return arrays["pose_m"][0].astype(np.float64), arrays["pose_y"].astype(np.float64)


def read_cameras(seq_dir: Path, unit: str, meta: dict) -> tuple[np.ndarray, np.ndarray, list[list[bytes]], dict]:
    """Every camera's pose_m (C, F, 51), pose_y (C, F, O, 3, 4) and JPEGs, and the cameras skipped for a JPEG
    that does not decode ({track id: why}); HopeError for a camera that lacks files."""
    serials, n_frames, n_objects = meta["serials"], meta["num_frames"], len(meta["ycb_ids"])
    pose_m = np.zeros((len(serials), n_frames, 51))
    pose_y = np.zeros((len(serials), n_frames, n_objects, 3, 4))
    images: list[list[bytes]] = []
    skipped: dict[str, str] = {}
    for c, serial in enumerate(serials):
        cam_dir = seq_dir / serial
        if serial not in SERIALS:
            raise HopeError(f"{seq_dir / 'meta.yml'}: field 'serials' lists {serial!r}, not a DexYCB camera")
        n_img = len(list(cam_dir.glob("color_*.jpg"))) if cam_dir.is_dir() else 0
        n_lab = len(list(cam_dir.glob("labels_*.npz"))) if cam_dir.is_dir() else 0
        if n_img < n_frames or n_lab < n_frames:
            raise HopeError(f"{cam_dir}: {n_img} colour images and {n_lab} label files for num_frames "
                            f"{n_frames} in meta.yml (fewer images than annotations)")
        for f in range(n_frames):
            pose_m[c, f], pose_y[c, f] = read_label(cam_dir / f"labels_{f:06d}.npz", n_objects)
        images.append([(cam_dir / f"color_{f:06d}.jpg").read_bytes() for f in range(n_frames)])
        for f, data in enumerate(images[c]):
            why = check_jpeg(data)
            if why:  # the camera's track goes; its labels still serve the other cameras
                skipped[f"{unit}/{serial}"] = f"{cam_dir / f'color_{f:06d}.jpg'}: {why}"
                break
    return pose_m, pose_y, images, skipped


@dataclass
class HandAnnotations:
    """Every camera's hand, per frame (C, F): all-zero pose_m is the no-hand sentinel; a NaN or absurd one is
    masked (and reported), never posed."""

    pose_m: np.ndarray  # (C, F, 51), rows that are not finite zeroed
    hand_pose: np.ndarray  # (C, F, 45) axis-angle, flat-hand-mean convention
    bad: np.ndarray  # (C, F) bool: annotated, but NaN or implausible
    valid: np.ndarray  # (C, F) bool: annotated and usable


def hand_annotations(pose_m: np.ndarray, betas: np.ndarray, arrays) -> HandAnnotations:
    from hope_data.mano import pca_to_axis_angle

    cameras, n_frames = pose_m.shape[:2]
    present = np.any(pose_m != 0, axis=-1)  # (C, F)
    finite_m = np.isfinite(pose_m).all(-1)
    pose_m = np.where(finite_m[..., None], pose_m, 0.0)
    hand_pose = pca_to_axis_angle(pose_m[..., 3:48].reshape(-1, 45), arrays, flat_hand_mean=False)
    hand_pose = np.asarray(hand_pose, np.float64).reshape(cameras, n_frames, 45)
    plausible = plausible_mano(pose_m[..., 0:3].reshape(-1, 3), hand_pose.reshape(-1, 45),
                               np.broadcast_to(betas, (pose_m[..., 0].size, 10)),
                               pose_m[..., 48:51].reshape(-1, 3)).reshape(cameras, n_frames)
    bad = present & ~(finite_m & plausible)
    return HandAnnotations(pose_m, hand_pose, bad, present & ~bad)


@dataclass
class ObjectAnnotations:
    """Every camera's object poses, per frame and object (C, F, O): all-zero = not annotated (documented); NaN or
    not a rigid pose = unusable, so a frame that needs it is unlabelled, never "no contact"."""

    pose_y: np.ndarray  # (C, F, O, 3, 4)
    present: np.ndarray  # (C, F, O) bool
    ok: np.ndarray  # (C, F, O) bool: a rigid pose
    bad: np.ndarray  # (C, F, O) bool: annotated, but not a rigid pose


def object_annotations(pose_y: np.ndarray) -> ObjectAnnotations:
    present = np.any(pose_y != 0, axis=(-1, -2))
    ok = plausible_rigid(pose_y[..., :3].reshape(-1, 3, 3), pose_y[..., 3].reshape(-1, 3)).reshape(present.shape)
    return ObjectAnnotations(pose_y, present, ok, present & ~ok)


@dataclass
class FrameLabels:
    """The contact labels of each frame, computed once from its reference camera and shared by every camera."""

    labelled: np.ndarray  # (F,) bool: some camera sees both the hand and the objects
    ref: np.ndarray  # (F,) int: the first such camera
    contact: np.ndarray  # (F, 778) bool
    distance: np.ndarray  # (F, 778) object_distance_mm as stored


@dataclass
class SequenceInfo:
    """One sequence as its meta.yml and its place in the subject folder describe it, read once for its cameras."""

    unit: str
    subject: str
    sequence: str
    meta: dict
    betas: np.ndarray  # (10,)
    object_rows: list[int]  # the ycb_ids rows the contact rule measures against
    subject_index: int
    seq_index: int
    split_reliable: bool  # the subject folder holds all its sequences (said once by `units`, in the main process)

    @property
    def side(self) -> str:
        return self.meta["mano_sides"][0]

    @property
    def serials(self) -> list[str]:
        return self.meta["serials"]

    @property
    def n_frames(self) -> int:
        return self.meta["num_frames"]


_WARNED_SUBJECTS: set[str] = set()


class DexYCBConverter(Converter):
    name = "dexycb"

    def __init__(self, raw: Path, mano_dir: Path | str | None = None, *, setup: str = "s0",
                 threshold_mm: float = DEFAULT_THRESHOLD_MM, clamp_mm: float = DEFAULT_CLAMP_MM,
                 all_objects: bool = False, split: str | None = None):
        from hope_data.mano import resolve_mano_dir

        if setup not in SETUPS:
            raise HopeError(f"--setup: expected one of {', '.join(SETUPS)}, got {setup!r}")
        self.mano_dir = str(resolve_mano_dir(mano_dir))
        super().__init__(raw, {"setup": setup, "threshold_mm": threshold_mm, "clamp_mm": clamp_mm,
                               "all_objects": all_objects, "split": split})
        self.setup, self.threshold_mm, self.clamp_mm = setup, float(threshold_mm), float(clamp_mm)
        self.all_objects, self.split = all_objects, split

    # -- listing -------------------------------------------------------------------------------
    def _sequences(self, subject: str) -> list[str]:
        return sorted(p.name for p in (self.raw / subject).iterdir() if p.is_dir() and _SEQUENCE_RE.match(p.name))

    def units(self) -> list[str]:
        if not self.raw.is_dir():
            raise HopeError(f"{self.raw}: DexYCB root folder not found")
        subjects = sorted(p.name for p in self.raw.iterdir() if p.is_dir() and _is_subject_dir(p.name))
        units = []
        for s in subjects:
            found = self._sequences(s)
            if len(found) != SEQUENCES_PER_SUBJECT and s not in _WARNED_SUBJECTS:
                _WARNED_SUBJECTS.add(s)  # once per subject, before the workers start (not once per worker)
                print(f"warning: {self.raw / s}: {len(found)} sequences, expected {SEQUENCES_PER_SUBJECT}; "
                      "s0/s3 split indices assume the folder is complete", file=sys.stderr)
            for i, q in enumerate(found):
                # s0, s1 and s3 do not depend on the camera: drop whole sequences outside --split
                if (self.split is not None and self.setup != "s2" and s in SUBJECTS and i < SEQUENCES_PER_SUBJECT
                        and dexycb_split(self.setup, SUBJECTS.index(s), 0, i) != self.split):
                    continue
                units.append(f"{s}/{q}")
        return units

    def store_attrs(self) -> dict:
        from hope_data.mano import load_mano_arrays

        files = {}
        for side in ("right", "left"):
            try:
                files[f"MANO_{side.upper()}.pkl"] = load_mano_arrays(self.mano_dir, side, LEFT_MODEL).sha256
            except HopeError:
                pass
        rule = DistanceLabeller([], threshold_mm=self.threshold_mm, clamp_mm=self.clamp_mm).rule(
            ["all_objects"] if self.all_objects else ["grasped_object"])
        return {
            "source_release": "DexYCB (NVlabs dex-ycb-toolkit layout)",
            "pressure_unit": "kPa",
            "contact_rule": rule,
            "distance_clamp_mm": self.clamp_mm,
            "mano_origin": "ground_truth",
            "image_mode": "full",
            "mano_files": files,
            "mano_left_model": LEFT_MODEL,
            "licence": {"name": "DexYCB terms of use (CC BY-NC 4.0)", "url": "https://dex-ycb.github.io/",
                        "redistribution": "unknown",
                        "note": "non-commercial research use; check the DexYCB terms before sharing a store"},
            "assumptions": [
                f"split setup {self.setup}; sequence index = sorted position within the subject folder",
                "pose_m[3:48] are 45 PCA coefficients relative to the MANO mean pose (flat_hand_mean=False)",
                f"left hands posed with the {LEFT_MODEL!r} left MANO model (manopth, no shapedirs fix; "
                "dex-ycb-toolkit issue 28): pose a left track's betas with it",
                "pressure is never valid (DexYCB has no pressure); contact from distance only",
                f"timestamp_ns = frame / {FPS:g} fps (inferred capture rate)",
                "a NaN/absurd pose_m or pose_y masks that camera's frame (labels then come from another camera, "
                "or the frame is unlabelled), never 'no contact'; a camera with an undecodable JPEG is skipped",
            ],
        }

    # -- one sequence ----------------------------------------------------------------------------
    def convert_unit(self, unit: str) -> list[Track]:
        from hope_data.mano import load_mano_arrays

        seq, parts = self._read_sequence(unit)
        pose_m, pose_y, images, skipped = read_cameras(self.raw / seq.subject / seq.sequence, unit, seq.meta)
        hands = hand_annotations(pose_m, seq.betas, load_mano_arrays(self.mano_dir, seq.side, LEFT_MODEL))
        objects = object_annotations(pose_y)
        labels = self._frame_labels(seq, parts, hands, objects)
        tracks = []
        for c, serial in enumerate(seq.serials):
            splits = {s: dexycb_split(s, seq.subject_index, SERIALS.index(serial), seq.seq_index) for s in SETUPS}
            track_id = f"{unit}/{serial}"
            if self.split is not None and splits[self.setup] != self.split:
                skipped.pop(track_id, None)
                continue
            if track_id in skipped:
                continue
            tracks.append(self._camera_track(seq, c, splits, images[c], hands, objects, labels))
        return unit_tracks(unit, tracks, skipped)

    def _read_sequence(self, unit: str) -> tuple[SequenceInfo, list[RigidPart]]:
        """The sequence's meta.yml, betas and index in its subject folder, and the object models of its rule."""
        subject, sequence = unit.split("/")
        seq_dir = self.raw / subject / sequence
        meta = read_meta(seq_dir / "meta.yml")
        betas = read_betas(self.raw, meta["mano_calib"][0])
        ids, grasp = meta["ycb_ids"], meta["ycb_grasp_ind"]
        object_rows = list(range(len(ids))) if self.all_objects else [grasp]
        parts = [load_model(self.raw, ids[o]) for o in object_rows]
        sequences = self._sequences(subject)
        if subject not in SUBJECTS:
            raise HopeError(f"{seq_dir.parent}: subject folder name is not one of the 10 DexYCB subjects")
        info = SequenceInfo(unit=unit, subject=subject, sequence=sequence, meta=meta, betas=betas,
                            object_rows=object_rows, subject_index=SUBJECTS.index(subject),
                            seq_index=sequences.index(sequence),
                            split_reliable=len(sequences) == SEQUENCES_PER_SUBJECT)
        return info, parts

    def _frame_labels(self, seq: SequenceInfo, parts: list[RigidPart], hands: HandAnnotations,
                      objects: ObjectAnnotations) -> FrameLabels:
        """Each frame labelled once, from the first camera whose hand and object poses are usable."""
        from hope_data.mano import get_layer, mano_vertices

        grasp, object_rows = seq.meta["ycb_grasp_ind"], seq.object_rows
        usable = (hands.valid & objects.present[:, :, grasp] & objects.ok[:, :, grasp]
                  & ~objects.bad[:, :, object_rows].any(-1))
        labelled = usable.any(axis=0)
        ref = np.argmax(usable, axis=0)  # per frame: the first camera that sees hand and object
        frames_idx = np.arange(seq.n_frames)

        ref_pose_m = hands.pose_m[ref, frames_idx]
        ref_verts = mano_vertices(get_layer(self.mano_dir, seq.side, left_model=LEFT_MODEL), ref_pose_m[:, 0:3],
                                  hands.hand_pose[ref, frames_idx], seq.betas, ref_pose_m[:, 48:51])
        part_poses = []
        for o in object_rows:
            rt = np.where(objects.ok[ref, frames_idx, o][:, None, None], objects.pose_y[ref, frames_idx, o], 0.0)
            mat = pose_matrix(rt[:, :, :3], rt[:, :, 3])
            absent = ~objects.present[ref, frames_idx, o] | ~objects.ok[ref, frames_idx, o]
            mat[absent] = pose_matrix(np.eye(3), np.full(3, 1e3))  # a missing object is out of reach
            part_poses.append(mat)
        labeller = DistanceLabeller(parts, threshold_mm=self.threshold_mm, clamp_mm=self.clamp_mm)
        labels = labeller.label(ref_verts, part_poses, valid=labelled)
        distance = stored_distance(labels.distance_mm, labels.contact, self.threshold_mm)
        return FrameLabels(labelled=labelled, ref=ref, contact=labels.contact, distance=distance)

    def _camera_track(self, seq: SequenceInfo, c: int, splits: dict[str, str], images: list[bytes],
                      hands: HandAnnotations, objects: ObjectAnnotations, labels: FrameLabels) -> Track:
        """Camera c's track: its own hand poses, the frame labels where its hand is valid."""
        serial, n_frames = seq.serials[c], seq.n_frames
        frames_idx = np.arange(n_frames)
        ids, grasp = seq.meta["ycb_ids"], seq.meta["ycb_grasp_ind"]
        fr = Track.empty_labels(n_frames)
        valid_c = hands.valid[c]
        fr["mano_valid"][:] = valid_c
        fr["mano_global_orient"][valid_c] = hands.pose_m[c, valid_c, 0:3]
        fr["mano_hand_pose"][valid_c] = hands.hand_pose[c, valid_c]
        fr["mano_transl"][valid_c] = hands.pose_m[c, valid_c, 48:51]
        fr["mano_betas"][valid_c] = seq.betas
        has_label = valid_c & labels.labelled
        fr["contact_valid"][has_label] = True
        fr["contact"][has_label] = labels.contact[has_label]
        fr["object_distance_mm"][has_label] = labels.distance[has_label]
        fr["camera_K"][:] = read_intrinsics(self.raw, serial)
        fr["source_frame"][:] = frames_idx
        fr["timestamp_ns"][:] = np.round(frames_idx * (1e9 / FPS)).astype(np.int64)
        masked = {"mano": np.flatnonzero(hands.bad[c]).tolist(),
                  "object_pose": np.flatnonzero(objects.bad[c][:, seq.object_rows].any(-1)).tolist()}
        return Track(
            track_id=f"{seq.unit}/{serial}", split=splits[self.setup], side=seq.side, camera=serial,
            sequence=seq.unit, frames=fr, images=images,
            meta={"subject": seq.subject, "subject_index": seq.subject_index, "serial_index": SERIALS.index(serial),
                  "sequence_index": seq.seq_index, "split_index_reliable": seq.split_reliable, "splits": splits,
                  "ycb_ids": ids, "grasped_class": YCB_CLASSES[ids[grasp]],
                  "label_camera": [seq.serials[r] if ok else None for r, ok in zip(labels.ref, labels.labelled)],
                  "masked_frames": {k: v for k, v in masked.items() if v}},
        )


def _is_subject_dir(name: str) -> bool:
    return bool(_SUBJECT_RE.match(name))


@source_command
def command(
    raw: Annotated[Path, typer.Argument(help="DexYCB root (holds the subject folders, calibration/, models/).")],
    mano_dir: ManoDir = None,
    setup: Annotated[str, typer.Option("--setup", help="Official split setup s0|s1|s2|s3 for track splits.")] = "s0",
    threshold_mm: ThresholdMm = DEFAULT_THRESHOLD_MM,
    clamp_mm: ClampMm = DEFAULT_CLAMP_MM,
    all_objects: Annotated[bool, typer.Option("--all-objects", help="Distance to every object in the scene, "
                                              "not only the grasped one.")] = False,
    split: Split = None,
) -> DexYCBConverter:
    return DexYCBConverter(raw, mano_dir, setup=setup, threshold_mm=threshold_mm, clamp_mm=clamp_mm,
                           all_objects=all_objects, split=split)

"""EgoPressure's converter: its options, the units (participant/sequence folders under data/), the store's
attributes, one sequence's tracks (one per camera), and the manifest's `egopressure` summary."""
from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from converters.conversion import Converter
from converters.egopressure.cameras import camera_calibration, read_config
from converters.egopressure.labels import VALIDITY_RULE, Agreement
from converters.egopressure.reading import read_color
from converters.egopressure.release import (
    CAMERAS,
    CONTACT_KPA,
    LEFT_MODEL,
    LICENCE,
    SPLIT_RULE,
    SPLITS,
    annotation_path,
    color_path,
    config_path,
    default_split,
    gesture_of,
    is_grasp_edge,
    pressure_path,
    read_split_file,
    sequence_side,
)
from converters.egopressure.sequence import sequence_labels
from converters.egopressure.tracks import FRAME_ARRAYS, camera_track, usable_images
from converters.egopressure.uv import SEAM_RULE, check_faces, read_mano_uv
from hope_data.checks import unit_tracks
from hope_data.errors import HopeError
from hope_data.store import FrameArraySpec, Track

JPEG_CHECKS = ("header", "decode")


class EgoPressureConverter(Converter):
    name = "egopressure"

    def __init__(self, raw, mano_dir=None, *, mano_uv=None, split_file=None, split: str | None = None,
                 cameras: str | None = None, jpeg_check: str = "header"):
        from hope_data.mano import resolve_mano_dir

        super().__init__(raw, {"mano_uv": None if mano_uv is None else str(mano_uv),
                               "split_file": None if split_file is None else str(split_file), "split": split,
                               "cameras": cameras, "jpeg_check": jpeg_check})
        self.mano_dir = str(resolve_mano_dir(mano_dir))
        if not mano_uv:
            raise HopeError("--mano-uv: required (the MANO_UV_left.obj / MANO_UV_right.obj folder, or one .obj file)")
        self.mano_uv = Path(mano_uv)
        if not self.mano_uv.exists():
            raise HopeError(f"{self.mano_uv}: --mano-uv path not found")
        self.cameras = tuple(CAMERAS if not cameras else [c.strip().removeprefix("cam-") for c in cameras.split(",")])
        if not self.cameras or not set(self.cameras) <= set(CAMERAS):
            raise HopeError(f"--cameras: expected tokens from {','.join(CAMERAS)}, got {cameras!r}")
        if jpeg_check not in JPEG_CHECKS:
            raise HopeError(f"--jpeg-check: expected one of {', '.join(JPEG_CHECKS)}, got {jpeg_check!r}")
        if split is not None and split not in SPLITS:
            raise HopeError(f"--split: expected one of {', '.join(SPLITS)}, got {split!r}")
        self.jpeg_check, self.split = jpeg_check, split
        self.split_file = None if split_file is None else Path(split_file)
        self.split_of = read_split_file(self.split_file) if self.split_file else None
        self._units = self._scan()

    # -- listing -----------------------------------------------------------------------------------
    def _scan(self) -> list[str]:
        data = self.raw / "data"
        if not data.is_dir():
            raise HopeError(f"{data}: EgoPressure data/ folder not found (RAW holds configs/ and data/)")
        units = [f"{p.parent.name}/{p.name}" for p in sorted(data.glob("*/*")) if p.is_dir()]
        splits = {u: self.split_for(u) for u in units}  # a unit in no split of --split-file fails here, at once
        return [u for u in units if self.split is None or splits[u] == self.split]

    def split_for(self, unit: str) -> str:
        participant = unit.split("/")[0]
        if self.split_of is None:
            return default_split(participant)
        split = self.split_of.get(unit, self.split_of.get(participant))
        if split is None:
            raise HopeError(f"{self.split_file}: participant {participant} (sequence {unit}) is in no split "
                            "(fields 'train', 'val', 'test')")
        return split

    def units(self) -> list[str]:
        return list(self._units)

    # -- MANO and its UV chart -------------------------------------------------------------------------
    def uv_file(self, side: str) -> Path:
        return self.mano_uv / f"MANO_UV_{side}.obj" if self.mano_uv.is_dir() else self.mano_uv

    def _hand(self, side: str):
        """(UV chart, palmar mask, rest-wrist function) of `side`, checked against the MANO file; per process."""
        cache = self.__dict__.setdefault("_hands", {})
        if side not in cache:
            from hope_data.mano import load_mano_arrays, palm_side, rest_wrist_joint

            arrays = load_mano_arrays(self.mano_dir, side, LEFT_MODEL)
            uv = read_mano_uv(self.uv_file(side))
            check_faces(uv, arrays.faces, arrays.path)
            cache[side] = (uv, palm_side(arrays).palmar, lambda b, a=arrays: rest_wrist_joint(a, b), arrays)
        return cache[side]

    def __getstate__(self):  # workers rebuild the cache (it holds a lambda)
        return {k: v for k, v in self.__dict__.items() if k != "_hands"}

    def store_attrs(self) -> dict:
        import hashlib

        from hope_data.mano import palm_side

        arrays = {s: self._hand(s)[3] for s in ("right", "left")}
        uv_files = {self.uv_file(s).name: hashlib.sha256(self.uv_file(s).read_bytes()).hexdigest() for s in arrays}
        return {
            "source_release": "EgoPressure (eth-siplab/EgoPressure Hugging Face Parquet release)",
            "pressure_unit": "kPa", "contact_rule": {"kind": "force", "threshold": CONTACT_KPA, "unit": "kPa"},
            "mano_origin": "ground_truth", "image_mode": "full", "licence": LICENCE,
            "mano_files": {f"MANO_{s.upper()}.pkl": a.sha256 for s, a in arrays.items()}, "mano_uv_files": uv_files,
            "mano_left_model": LEFT_MODEL, "palm_side": {s: palm_side(a).record() for s, a in arrays.items()},
            "uv_sampling": SEAM_RULE, "pressure_validity": VALIDITY_RULE,
            "split_rule": f"--split-file {self.split_file}" if self.split_file else SPLIT_RULE,
            "cameras": [f"cam-{c}" for c in self.cameras],
            "assumptions": [
                "per-vertex kPa = clip(pressure_map, 0) sampled at the vertex's UV corners x pressure_map_range[1] "
                "(counts) / 2.7125; frames with has_annotation false carry no labels and no MANO",
                "full_pose is 16 x 3 axis-angle, flat-hand (no mean pose, no PCA); mano_* are re-expressed in each "
                "camera's frame about the rest wrist joint; the released refined mesh is egopressure/vertices_refined",
                "world = pad frame, metres, +z down through the pad; static ModelViewMatrix translation in mm, ego "
                "pose per frame in metres (each checked on the data)",
                f"left hands: the {LEFT_MODEL!r} left MANO file (no shapedirs fix), as the release's fits",
                "timestamp_ns = (frame - 1) / 30 fps (the shards hold no timestamps)",
                "a frame whose JPEG fails the check or has another size than the calibration is dropped from that "
                "camera's track; the images are the released JPEGs, not re-encoded"],
        }

    def frame_arrays(self) -> dict[str, FrameArraySpec]:
        return dict(FRAME_ARRAYS)

    # -- one unit --------------------------------------------------------------------------------------
    def convert_unit(self, unit: str) -> Iterator[Track]:
        participant, sequence = unit.split("/")
        side = sequence_side(sequence)
        uv, palmar, rest_wrist, _ = self._hand(side)
        config_file = config_path(self.raw, unit)
        config = read_config(config_file)
        present = [c for c in self.cameras if color_path(self.raw, unit, c).is_file()]
        calibs = {c: camera_calibration(config, config_file, c) for c in present}  # a shard's camera must be calibrated
        labels = sequence_labels(annotation_path(self.raw, unit), pressure_path(self.raw, unit), side, self.mano_dir,
                                 uv, palmar)
        gesture = gesture_of(sequence, participant)
        meta = {"participant": participant, "gesture": gesture, "grasp_edge": is_grasp_edge(gesture),
                "labels": labels.summary}
        tracks, skipped = [], {}
        if self.arguments["cameras"]:  # cameras asked for by name must be there; by default, those downloaded
            skipped = {f"{unit}/cam-{c}": f"{color_path(self.raw, unit, c)}: file is missing"
                       for c in self.cameras if c not in present}
        meta["cameras_absent"] = [f"cam-{c}" for c in self.cameras if c not in present]
        for c in present:
            path = color_path(self.raw, unit, c)
            frames, images = read_color(path)
            frames, images, bad = usable_images(frames, images, calibs[c], self.jpeg_check == "decode")
            if not frames.size:
                skipped[f"{unit}/cam-{c}"] = f"{path}: no usable frame ({next(iter(bad.values()), 'empty shard')})"
                continue
            track_meta = {**meta, "frames_dropped_bad_jpeg": {str(k): v for k, v in list(bad.items())[:20]},
                          "frames_dropped_bad_jpeg_count": len(bad)}  # the list keeps only the first 20
            tracks.append(camera_track(unit, side, self.split_for(unit), calibs[c], frames, images, labels, rest_wrist,
                                       track_meta))
        return unit_tracks(unit, tracks, skipped)

    def before_publish(self, writer) -> dict:
        return {"egopressure": written_summary(writer.track_infos())}


def written_summary(tracks) -> dict:
    """The manifest's `egopressure` entry: the UV labels against the pad projection pooled over the store's
    sequences (each once), the nominal-vs-released mesh offsets, frames, the camera-frames dropped for a bad JPEG
    (over every track) and the split of each participant (the sorted list of them where a per-sequence split file
    puts its sequences in several), and how much of the maps' pressure fell where the pad cannot sense it."""
    agreement, seen, offsets, counts, sums, splits = Agreement(), set(), [], {}, {}, {}
    bad_jpegs = 0
    for t in tracks:
        splits.setdefault(t.meta.get("participant"), set()).add(t.split)
        bad_jpegs += int(t.meta.get("frames_dropped_bad_jpeg_count", 0))  # per camera: every track counts
        if t.sequence in seen:
            continue
        seen.add(t.sequence)
        s = t.meta.get("labels", {})
        agreement.merge(s.get("pad_cross_check", Agreement().state()))
        if "nominal_to_released_mm" in s:
            offsets.append(s["nominal_to_released_mm"]["mean"])
        for k in ("frames", "frames_annotated", "frames_with_map", "frames_annotated_without_map",
                  "negative_texels_clipped", "vertex_frames_valid", "vertex_frames_not_sensed",
                  "vertex_frames_pressed_not_sensed", "vertex_frames_in_contact_not_sensed",
                  "frames_with_range_min_nonzero"):
            counts[k] = counts.get(k, 0) + int(s.get(k, 0))
        for k in ("map_kpa_sum", "map_kpa_sum_not_sensed"):
            sums[k] = sums.get(k, 0.0) + float(s.get(k, 0.0))
    # the share of the UV maps' pressure on vertices the pad cannot sense (dropped, not stored)
    share = sums.get("map_kpa_sum_not_sensed", 0.0) / sums["map_kpa_sum"] if sums.get("map_kpa_sum") else None
    return {"pad_cross_check": agreement.summary(), "sequences": len(seen), **counts,
            "map_pressure_share_not_sensed": share,
            "camera_frames_dropped_bad_jpeg": bad_jpegs,
            "nominal_to_released_mean_mm": float(np.mean(offsets)) if offsets else None,
            "split_of_participant": {p: next(iter(v)) if len(v) == 1 else sorted(v) for p, v in sorted(splits.items())}}

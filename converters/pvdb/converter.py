"""PVDB's converter: its own options, the units (sequences) of the release, the store's attributes, and one
sequence's tracks (one per camera) from the files, the estimates, the fused hand and the lifted labels."""
from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from functools import partial
from pathlib import Path

import numpy as np

from converters.conversion import Converter
from converters.pvdb.estimates import check_estimates_layout, estimates_path, world_views
from converters.pvdb.extras import FRAME_ARRAYS, track_extra, written_summary
from converters.pvdb.fusion import (DEFAULT_OUTLIER_MM, VIEW_MODES, label_disagreement, stats, track_hands,
                                    view_disagreement_mm)
from converters.pvdb.pad_lift import LIFT_MODES, lift_labels, pad_maps_padded
from converters.pvdb.reading import JPEG_CHECKS, read_camera_images, read_cameras, read_force, read_metadata
from converters.pvdb.release import (CONTACT_KPA, EXCLUDE_ACTIONS, FOLD_OF_PARTICIPANT, LEFT_MODEL, LICENCE,
                                     MAX_ABS_BETA, MAX_ROTVEC_RAD, MAX_WRIST_DISTANCE_M, MIN_WRIST_DEPTH_M,
                                     SPLIT_OF_FOLDER, counts_to_kpa, sequence_side)
from converters.pvdb.tracks import camera_frames, camera_track, stored_hand_world
from hope_data.errors import HopeError
from hope_data.pad import PAD_ARRAY, mano_for
from hope_data.store import FrameArraySpec, Track


class PVDBConverter(Converter):
    name = "pvdb"

    def __init__(self, raw, options: Mapping | None = None, /, *, estimates: Path | str | None = None,
                 estimates_format: str = "hope", mano_dir: Path | str | None = None,
                 max_height_mm: float | None = None, fps: float | None = 15.0, split: str | None = None,
                 views: str | None = "fused", fusion_outlier_mm: float | None = DEFAULT_OUTLIER_MM,
                 lift: str | None = "sample", jpeg_check: str | None = "decode"):
        """Each of `hope-convert pvdb`'s own options under its name (the key provenance records). `options`:
        the same options as one mapping, the older call `PVDBConverter(raw, {"estimates": ...})`."""
        if options is not None:
            PVDBConverter.__init__(self, raw, **options)
            return
        super().__init__(raw, {"estimates": None if estimates is None else str(estimates),
                               "estimates_format": estimates_format,
                               "mano_dir": None if mano_dir is None else str(mano_dir),
                               "max_height_mm": max_height_mm, "fps": fps, "split": split, "views": views,
                               "fusion_outlier_mm": fusion_outlier_mm, "lift": lift, "jpeg_check": jpeg_check})
        self._take_options(**self.arguments)
        self.data = self.raw / "data" if (self.raw / "data").is_dir() else self.raw
        self._units, self.excluded = self._scan()

    def _take_options(self, *, estimates, estimates_format, mano_dir, max_height_mm, fps, split, views,
                      fusion_outlier_mm, lift, jpeg_check) -> None:
        """Check the options (a one-line error naming the option) and keep them in the converter's terms."""
        if not estimates:
            raise HopeError("--estimates: required (a folder of per-camera estimates, see `hope-convert pvdb --help`)")
        from hope_data.hand_estimates import FORMATS
        from hope_data.mano import resolve_mano_dir

        self.fmt = estimates_format
        if self.fmt not in FORMATS:
            raise HopeError(f"--estimates-format: expected one of {', '.join(FORMATS)}, got {self.fmt!r}")
        self.estimates = Path(estimates)
        if not self.estimates.is_dir():
            raise HopeError(f"{self.estimates}: --estimates folder not found")
        check_estimates_layout(self.estimates, self.fmt)
        self.mano_dir = str(resolve_mano_dir(mano_dir))
        self.max_height_m = None if max_height_mm is None else float(max_height_mm) / 1000.0
        fps = 15.0 if fps is None else fps
        if not isinstance(fps, (int, float)) or not (math.isfinite(fps) and fps > 0):
            raise HopeError(f"--fps: expected a positive, finite frame rate, got {fps!r}")
        self.fps = float(fps)
        self.split = split
        self.views = views or "fused"
        self.lift = lift or "sample"
        self.outlier_mm = float(fusion_outlier_mm or DEFAULT_OUTLIER_MM)
        self.jpeg_check = jpeg_check or "decode"
        for option, value, allowed in (("--views", self.views, VIEW_MODES), ("--lift", self.lift, LIFT_MODES),
                                       ("--jpeg-check", self.jpeg_check, JPEG_CHECKS)):
            if value not in allowed:
                raise HopeError(f"{option}: expected one of {', '.join(allowed)}, got {value!r}")
        if not self.outlier_mm > 0:
            raise HopeError(f"--fusion-outlier-mm: expected a positive distance, got {self.outlier_mm}")

    def _scan(self) -> tuple[list[str], list[str]]:
        units, excluded = [], []
        for fold in sorted(SPLIT_OF_FOLDER):
            if self.split and self.split not in (fold, SPLIT_OF_FOLDER[fold]):
                continue
            for seq in sorted(self.data.glob(f"{fold}/*/*")):
                if not seq.is_dir():
                    continue
                unit = f"{fold}/{seq.parent.name}/{seq.name}"
                if any(x in unit for x in EXCLUDE_ACTIONS):
                    excluded.append(unit)  # PV's EXCLUDE_ACTIONS: never trained or evaluated on
                else:
                    units.append(unit)
        return units, excluded

    def units(self) -> list[str]:
        return list(self._units)

    def _mano(self, side: str):
        """(layer, palmar vertex ids, faces, arrays) of `side` (hope_data.pad.mano_for: the pad-facing palmar
        vertices hope-eval projects with), refused unless posed with LEFT_MODEL."""
        layer, palmar, faces, arrays = mano_for(self.mano_dir, side)
        if side == "left" and arrays.left_model != LEFT_MODEL:
            raise HopeError(f"{arrays.path}: loaded as the {arrays.left_model!r} left MANO model; PVDB's estimates "
                            f"are for {LEFT_MODEL!r}")
        return layer, palmar, faces, arrays

    def store_attrs(self) -> dict:
        from hope_data.mano import palm_side

        arrays = {s: self._mano(s)[3] for s in ("right", "left")}
        files = {f"MANO_{s.upper()}.pkl": a.sha256 for s, a in arrays.items()}
        lift = {"sample": "bilinear kPa at each palmar vertex's orthogonal foot on the pad (PV's route)",
                "fit": "least-squares per-vertex kPa whose splat onto the pad reproduces the measured map "
                       "(negatives clipped to 0)"}[self.lift]
        return {"source_release": "PressureVisionDB (facebookresearch/PressureVision)", "pressure_unit": "kPa",
                "contact_rule": {"kind": "force", "threshold": CONTACT_KPA, "unit": "kPa"}, "mano_origin": self.fmt,
                "image_mode": "full", "licence": LICENCE, "mano_files": files,
                "mano_left_model": LEFT_MODEL,
                # pressure is lifted onto these palm-side vertices (those over the pad)
                "palm_side": {s: palm_side(a).record() for s, a in arrays.items()},
                "pad_lift": {"mode": self.lift, "method": lift},
                "views": {"mode": self.views, "outlier_mm": self.outlier_mm,
                          "method": "medoid view, views within outlier_mm of it averaged (quaternion mean of "
                                    "rotations, mean betas and wrist); two or more views need two inliers"
                          if self.views == "fused" else "each camera lifted from its own estimate"},
                "pad_maps": {"array": PAD_ARRAY, "unit": "kPa", "dims": ["frame", "pad_row", "pad_col"],
                             "note": "measured Sensel map of every frame, kPa as PV converts counts, not clipped; "
                                     "row r / col c sit at PV-world X = 0.149 - 0.135 r / 105, Z = 0.016 + 0.235 c / 185"},
                "raw_value_checks": {"estimates": {"max_wrist_distance_m": MAX_WRIST_DISTANCE_M,
                                                   "min_wrist_depth_m": MIN_WRIST_DEPTH_M, "max_abs_beta": MAX_ABS_BETA,
                                                   "max_rotvec_rad": MAX_ROTVEC_RAD},
                                     "jpeg": self.jpeg_check},
                "assumptions": [
                    "kPa = counts / 1736 / 0.00125^2 / 1000 (PV's conversion); negative counts clipped to 0 for labels",
                    "pad rectangle and sensel coordinates from PV's homography corners (index = coordinate)",
                    "pressure labels only on palmar vertices over the pad (palm_side); lens distortion ignored as PV does",
                    f"MANO from a reconstructor: left hands posed with the {LEFT_MODEL!r} left model its betas "
                    "belong to",
                    "hand side from the sequence folder name, else from its path (PV's sequence_to_handedness)",
                    f"timestamp_ns = frame index at {self.fps:g} fps (metadata timesteps have unknown units)",
                    "an estimate frame that is NaN or implausible (raw_value_checks) counts as no estimate",
                    "a frame whose JPEG fails the check keeps no image bytes, no MANO and no labels in that camera"]}

    def extra_manifest(self) -> dict:
        return {"excluded_sequences": self.excluded}

    def frame_arrays(self) -> dict[str, FrameArraySpec]:
        """The measured pad maps and the fusion arrays (converters/pvdb/extras.py): every track brings them in
        `Track.extra`, so a store is never complete without them."""
        return dict(FRAME_ARRAYS)

    def before_publish(self, writer) -> dict:
        """The manifest's `pvdb` summary, from the arrays and tracks written."""
        return {"pvdb": written_summary(writer)}

    # -- one unit --------------------------------------------------------------------------------
    def _read_sequence(self, unit: str) -> dict:
        """What a sequence's own files say: side, metadata, cameras and the pad's side of them, the force maps."""
        fold, participant, _ = unit.split("/")
        seq_dir = self.data / unit
        expected = FOLD_OF_PARTICIPANT.get(participant)
        if expected is not None and expected != fold:
            raise HopeError(f"{seq_dir}: participant {participant} belongs to {expected} in PVDB's split, found in {fold}")
        side = sequence_side(unit, seq_dir)
        meta = read_metadata(seq_dir)
        n = meta["num_frames"]
        cameras, up = read_cameras(seq_dir, meta)
        counts = np.stack([read_force(seq_dir / "force" / f"{t:05d}.pkl") for t in range(n)])
        kpa_measured = counts_to_kpa(counts).astype(np.float32)
        kpa_label = np.maximum(kpa_measured, 0)
        return {"dir": seq_dir, "side": side, "meta": meta, "n": n, "cameras": cameras, "up": up,
                "negative": int((counts < 0).sum()), "kpa_measured": kpa_measured, "kpa_label": kpa_label,
                "kpa_padded": pad_maps_padded(kpa_label)}

    def convert_unit(self, unit: str) -> Iterator[Track]:
        from hope_data.mano import rest_wrist_joint

        _, participant, sequence = unit.split("/")
        s = self._read_sequence(unit)
        n, cameras = s["n"], s["cameras"]
        layer, palmar, faces, arrays = self._mano(s["side"])
        rest_wrist = lambda b: rest_wrist_joint(arrays, b)  # noqa: E731

        cams = list(cameras)
        images, unusable = zip(*(read_camera_images(s["dir"], c, n, self.jpeg_check) for c in cams))
        images, unusable = dict(zip(cams, images)), dict(zip(cams, unusable))
        paths = {c: estimates_path(self.estimates, participant, sequence, c, self.fmt) for c in cams}
        ests, implausible, world = world_views(paths, self.fmt, s["side"], n, cameras, layer, arrays, self.mano_dir)
        before_mm = view_disagreement_mm(world["verts"], world["valid"])
        label = partial(self._labels, s, palmar, faces)
        track_hand, fusion_counts = track_hands(self.views, world, cams, layer, rest_wrist, self.outlier_mm, label)

        frames_of, out_verts, out_valid = {}, [], []
        for c in cams:
            fr, ceiling, keep = camera_frames(track_hand[c], cameras[c], unusable[c], n, self.fps, rest_wrist)
            frames_of[c] = (fr, ceiling)
            out_verts.append(stored_hand_world(layer, fr, cameras[c], keep))
            out_valid.append(keep)
        after_mm = view_disagreement_mm(np.stack(out_verts), np.stack(out_valid))
        summary = {"views": self.views, "lift": self.lift, "frames": n, **fusion_counts,
                   "disagreement_before_mm": stats(before_mm), "disagreement_after_mm": stats(after_mm),
                   "contact_label_disagreement": label_disagreement([frames_of[c][0] for c in cams])}
        sequence_meta = {"estimates": paths, "notes": {c: e.notes for c, e in ests.items()}, "negative": s["negative"],
                         "fusion": summary, "implausible": implausible, "unusable": unusable}
        for c in cams:
            yield camera_track(unit, s["side"], c, cameras[c], *frames_of[c], images[c], s["meta"], sequence_meta,
                               track_extra(s["kpa_measured"], before_mm, track_hand[c].views))

    def _labels(self, s: dict, palmar, faces, verts_world, frame_valid):
        """The labels lifted onto a world-frame hand of sequence `s` (pad_lift.lift_labels with this lift)."""
        return lift_labels(verts_world, frame_valid, s["kpa_label"], s["kpa_padded"], s["kpa_measured"], s["up"],
                           palmar, faces, lift=self.lift, max_height_m=self.max_height_m)

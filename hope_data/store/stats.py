"""A store's counts: per split and side, and per-vertex label coverage, as the manifest's `counts` gives them."""
from __future__ import annotations

import numpy as np

from hope_data.schema import NUM_VERTICES
from hope_data.store.tracks import Track


class _Stats:
    """Running per-split counts and per-vertex label coverage, kept across resumes and mergeable
    (workers compute a unit's counts, the writer adds them up)."""

    def __init__(self, state: dict | None = None):
        s = state or {}
        self.frames = int(s.get("frames", 0))
        self.tracks = int(s.get("tracks", 0))
        self.images = int(s.get("images", 0))
        self.distinct_images = int(s.get("distinct_images", 0))
        self.distinct_image_bytes = int(s.get("distinct_image_bytes", 0))
        self.mano_valid = int(s.get("mano_valid", 0))
        self.splits = {k: dict(v) for k, v in s.get("splits", {}).items()}
        self.sides = dict(s.get("sides", {}))
        self.pressure_valid = np.asarray(s.get("pressure_valid", np.zeros(NUM_VERTICES)), dtype=np.int64)
        self.contact_valid = np.asarray(s.get("contact_valid", np.zeros(NUM_VERTICES)), dtype=np.int64)
        self.contact = np.asarray(s.get("contact", np.zeros(NUM_VERTICES)), dtype=np.int64)
        self.pressure_sum = float(s.get("pressure_sum", 0.0))
        self.pressure_max = float(s.get("pressure_max", 0.0))

    def add(self, track: Track) -> None:
        f = track.frames
        n = f["pressure"].shape[0]
        self.frames += n
        self.tracks += 1
        self.images += sum(1 for b in track.images if b)
        self.mano_valid += int(f["mano_valid"].sum())
        sp = self.splits.setdefault(track.split, {"tracks": 0, "frames": 0})
        sp["tracks"] += 1
        sp["frames"] += n
        self.sides[track.side] = self.sides.get(track.side, 0) + 1
        self.pressure_valid += f["pressure_valid"].sum(0)
        self.contact_valid += f["contact_valid"].sum(0)
        self.contact += f["contact"].sum(0)
        pv = f["pressure"][f["pressure_valid"]]
        if pv.size:
            self.pressure_sum += float(pv.sum(dtype=np.float64))
            self.pressure_max = max(self.pressure_max, float(pv.max()))

    def merge(self, other: "_Stats") -> None:
        for name in ("frames", "tracks", "images", "distinct_images", "distinct_image_bytes", "mano_valid",
                     "pressure_sum"):
            setattr(self, name, getattr(self, name) + getattr(other, name))
        for split, c in other.splits.items():
            sp = self.splits.setdefault(split, {"tracks": 0, "frames": 0})
            sp["tracks"] += c["tracks"]
            sp["frames"] += c["frames"]
        for side, c in other.sides.items():
            self.sides[side] = self.sides.get(side, 0) + c
        self.pressure_valid += other.pressure_valid
        self.contact_valid += other.contact_valid
        self.contact += other.contact
        self.pressure_max = max(self.pressure_max, other.pressure_max)

    def state(self) -> dict:
        return {"frames": self.frames, "tracks": self.tracks, "images": self.images,
                "distinct_images": self.distinct_images, "distinct_image_bytes": self.distinct_image_bytes,
                "mano_valid": self.mano_valid, "splits": self.splits, "sides": self.sides,
                "pressure_valid": self.pressure_valid.tolist(), "contact_valid": self.contact_valid.tolist(),
                "contact": self.contact.tolist(), "pressure_sum": self.pressure_sum,
                "pressure_max": self.pressure_max}

    def summary(self) -> dict:
        n = max(self.frames, 1)
        npv = int(self.pressure_valid.sum())
        return {
            "frames": self.frames, "tracks": self.tracks, "frames_with_image": self.images,
            "distinct_images": self.distinct_images, "distinct_image_bytes": self.distinct_image_bytes,
            "frames_with_mano": self.mano_valid, "splits": self.splits, "sides": self.sides,
            "vertex_frames_pressure_valid": npv, "vertex_frames_contact_valid": int(self.contact_valid.sum()),
            "vertex_frames_in_contact": int(self.contact.sum()),
            "mean_valid_pressure": self.pressure_sum / npv if npv else None,
            "max_valid_pressure": self.pressure_max if npv else None,
            "vertices_with_pressure_labels": int((self.pressure_valid > 0).sum()),
            "vertices_with_contact_labels": int((self.contact_valid > 0).sum()),
            # Per-vertex coverage (fraction of frames): which vertices this source supervises.
            "coverage_pressure": np.round(self.pressure_valid / n, 4).tolist(),
            "coverage_contact": np.round(self.contact_valid / n, 4).tolist(),
            "contact_rate": np.round(self.contact / np.maximum(self.contact_valid, 1), 4).tolist(),
        }

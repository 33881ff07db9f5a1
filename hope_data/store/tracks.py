"""The tracks a converter hands to the store writer (`Track`) and the tracks a store lists (`TrackInfo`)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from hope_data.schema import FRAME_FIELDS, fill_value


@dataclass
class Track:
    """One hand seen from one camera over one sequence, as a converter produces it.

    `extra`: the per-frame arrays the converter declares beside the schema's fields
    (`Converter.frame_arrays`, hope_data.store.frame_arrays), first axis the track's frames.
    """

    track_id: str
    split: str
    side: str
    camera: str
    sequence: str
    frames: dict[str, np.ndarray]
    images: list[bytes]
    meta: dict = field(default_factory=dict)
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    @staticmethod
    def empty_labels(n: int) -> dict[str, np.ndarray]:
        """Every per-frame field filled with its 'absent' value (masks false, distance NaN)."""
        out = {}
        for name, spec in FRAME_FIELDS.items():
            out[name] = np.full((n, *spec.tail_shape), fill_value(name), dtype=spec.dtype)
        return out


@dataclass(frozen=True)
class TrackInfo:
    index: int
    track_id: str
    sequence: str
    split: str
    side: str
    camera: str
    start: int
    length: int
    meta: dict

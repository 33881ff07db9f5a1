"""PVDB's per-frame arrays beside the schema's fields: the measured pad maps (`pad/pressure_kpa`, kPa as PV
converts them, not clipped: what hope-eval scores against), the cameras' disagreement before fusion
(`fusion/disagreement_mm`) and the views in each frame's hand (`fusion/views`). Each track brings them in
`Track.extra` and the store writer writes them at the track's rows (`PVDBConverter.frame_arrays` declares
them); the manifest's `pvdb` entry summarises what was written."""
from __future__ import annotations

import numpy as np

from converters.pvdb.fusion import stats
from hope_data.pad import PAD_ARRAY, PAD_COLS, PAD_ROWS
from hope_data.store import FrameArraySpec

DISAGREEMENT_ARRAY = "fusion/disagreement_mm"
VIEWS_ARRAY = "fusion/views"
EXTRA_ARRAYS = {  # name -> (dtype, tail shape, dimension names, fill value, frames per chunk)
    PAD_ARRAY: (np.float32, (PAD_ROWS, PAD_COLS), ("frame", "pad_row", "pad_col"), float("nan"), 16),
    DISAGREEMENT_ARRAY: (np.float32, (), ("frame",), float("nan"), 4096),
    VIEWS_ARRAY: (np.int8, (), ("frame",), 0, 4096),
}
FRAME_ARRAYS = {name: FrameArraySpec(dtype, tail, dims, fill, chunk)
                for name, (dtype, tail, dims, fill, chunk) in EXTRA_ARRAYS.items()}


def track_extra(kpa_measured: np.ndarray, disagreement_mm: np.ndarray, views: np.ndarray) -> dict[str, np.ndarray]:
    """One track's per-frame arrays (`Track.extra`): the sequence's measured maps and disagreement (the same for
    every camera's track), and the views in the hand that track got."""
    return {PAD_ARRAY: kpa_measured, DISAGREEMENT_ARRAY: disagreement_mm, VIEWS_ARRAY: views}


def written_summary(writer) -> dict:
    """The manifest's `pvdb` entry from what `writer` (a StoreWriter before publishing) has written."""
    writer.checkpoint()  # the arrays hold every frame added once the partial last chunks are written
    tracks = writer.track_infos()
    first_track_of_sequence: dict[str, object] = {}
    for t in tracks:
        first_track_of_sequence.setdefault(t.sequence, t)
    return pvdb_summary(tracks, writer.attrs, writer.group[DISAGREEMENT_ARRAY], first_track_of_sequence.values())


def pvdb_summary(tracks, attrs: dict, disagreement, sequence_tracks) -> dict:
    """The manifest's `pvdb` entry: fusion over the store's frames (one track per sequence) and the
    pad round-trip ceiling pooled over every track (as hope-eval pools its samples)."""
    from hope_data.metrics import PadMapIoU

    sequence_tracks = list(sequence_tracks)
    before = np.concatenate([disagreement[t.start:t.start + t.length] for t in sequence_tracks]) if sequence_tracks \
        else np.zeros(0)
    fusion = [t.meta.get("fusion", {}) for t in sequence_tracks]
    counts = {k: int(sum(f.get(k, 0) for f in fusion))
              for k in ("frames", "frames_multi_view", "frames_single_view", "frames_views_disagree", "views_rejected")}
    after_max = max((f.get("disagreement_after_mm", {}).get("max", 0.0) for f in fusion), default=0.0)
    label = [f.get("contact_label_disagreement", {}) for f in fusion]
    label_frames = sum(d.get("frames", 0) for d in label)
    label_mean = (sum(d["mean_fraction"] * d["frames"] for d in label if d.get("frames")) / label_frames
                  if label_frames else None)
    ceiling = PadMapIoU()
    for t in tracks:
        rt = t.meta["pad_roundtrip"]
        ceiling.add_terms([rt["contact_intersection"], rt["contact_union"], rt["volume_min"], rt["volume_max"]], rt["maps"])
    return {"views": attrs.get("views", {}).get("mode"), "lift": attrs.get("pad_lift", {}).get("mode"),
            "fusion": counts | {"disagreement_before_mm": stats(before), "disagreement_after_max_mm": after_max,
                                "contact_label_disagreement": {"frames": label_frames, "mean_fraction": label_mean}},
            "pad_roundtrip_ceiling": ceiling.compute(),
            "arrays": {name: {"dtype": np.dtype(spec[0]).name, "dims": list(spec[2])} for name, spec in EXTRA_ARRAYS.items()}}

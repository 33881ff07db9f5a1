"""One EgoPressure sequence's hand and labels in the world (pad) frame, from its annotation and pressure shards:
the MANO fit checked against the released mesh (the flat-hand convention, +z down), the UV-map pressure at each
vertex, the pad projection beside it, and the validity of each vertex label."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from converters.egopressure.labels import Agreement, pad_projection_kpa, sensed
from converters.egopressure.reading import Annotation, read_annotation, stream_pressure
from converters.egopressure.release import CONTACT_KPA, KPA_PER_COUNT, LEFT_MODEL
from converters.egopressure.uv import ManoUV, sample_vertex_pressure
from hope_data.errors import HopeError

# The nominal MANO mesh is about 1 mm (at most about 8 mm at a vertex) from the refined released one (mano.py
# docstring); a mean beyond this means the pose is read in another convention (e.g. the mean pose added).
MAX_NOMINAL_MEAN_MM = 5.0
# One frame's own mean beyond this is a bad fit (or a misread row) the sequence mean would hide.
MAX_FRAME_MEAN_MM = 10.0
MANO_BATCH = 256


@dataclass
class SequenceLabels:
    anno: Annotation
    pressure: np.ndarray  # (N, 778) kPa, 0 where not valid
    valid: np.ndarray  # (N, 778) bool
    contact: np.ndarray  # (N, 778) bool
    uv_kpa: np.ndarray  # (N, 778) kPa at every vertex on frames with a map, NaN elsewhere
    pad_kpa: np.ndarray  # (N, 778) the pad projection, NaN where no sensel is under a vertex
    mano_ok: np.ndarray  # (N,) bool: annotated
    summary: dict


def nominal_offsets_mm(anno: Annotation, mano_dir: str, side: str) -> np.ndarray:
    """(N,) mean distance (mm) of the nominal MANO mesh (flat-hand pose, no PCA, as-released left file) to the
    released vertices, NaN on frames without annotation."""
    from hope_data.mano import get_layer, mano_vertices

    layer = get_layer(mano_dir, side, left_model=LEFT_MODEL)
    out = np.full(len(anno.frames), np.nan)
    rows = np.flatnonzero(anno.annotated)
    for s in range(0, rows.size, MANO_BATCH):
        r = rows[s:s + MANO_BATCH]
        pose = anno.full_pose[r].astype(np.float64)
        verts = mano_vertices(layer, pose[:, :3], pose[:, 3:], anno.betas[r], anno.transl[r])
        out[r] = np.linalg.norm(verts - anno.vertices[r], axis=-1).mean(-1) * 1000.0
    return out


def check_world_frame(anno: Annotation, offsets_mm: np.ndarray) -> dict:
    """The conventions the note states, on this sequence's data: flat-hand pose and +z down through the pad."""
    if not anno.annotated.any():
        return {"frames_annotated": 0}
    mean = float(np.nanmean(offsets_mm))
    if mean > MAX_NOMINAL_MEAN_MM:
        raise HopeError(f"{anno.path}: field 'full_pose' posed flat-hand (no mean pose, no PCA) lies {mean:.1f} mm "
                        f"from field 'vertices' on average (expected about 1 mm): another pose convention")
    worst = int(np.nanargmax(offsets_mm))
    if offsets_mm[worst] > MAX_FRAME_MEAN_MM:
        raise HopeError(f"{anno.path}: field 'full_pose' posed flat-hand lies {offsets_mm[worst]:.1f} mm from field "
                        f"'vertices' at frame {int(anno.frames[worst])} (mean over the frame's 778 vertices; at most "
                        f"{MAX_FRAME_MEAN_MM:g} mm in any frame, about 1 mm expected): a bad fit on that frame")
    z = float(np.median(anno.vertices[anno.annotated][..., 2]))
    if z >= 0:
        raise HopeError(f"{anno.path}: field 'vertices' has median z {z:+.4f} m; the hand should be above the pad "
                        "at z < 0 (+z points down through the pad)")
    return {"frames_annotated": int(anno.annotated.sum()), "median_vertex_z_m": z,
            "nominal_to_released_mm": {"mean": mean, "max_frame_mean": float(offsets_mm[worst]),
                                       "max_frame": int(anno.frames[worst])}}


def sequence_labels(annotation: Path, pressure: Path, side: str, mano_dir: str, uv: ManoUV,
                    palmar: np.ndarray) -> SequenceLabels:
    anno = read_annotation(annotation, side)
    summary = check_world_frame(anno, nominal_offsets_mm(anno, mano_dir, side))
    n = len(anno.frames)
    uv_kpa = np.full((n, 778), np.nan, np.float32)
    pad_kpa = np.full((n, 778), np.nan, np.float32)
    negative = maps = 0
    range_low = []  # pressure_map_range[0] of the frames used: recorded, since its meaning is not known
    for batch in stream_pressure(pressure):
        rows, found = anno.rows_of(batch.frames)
        if not found.all():  # the annotation shard has a row for every released frame (has_annotation or not)
            raise HopeError(f"{pressure}: field 'frame' holds frame {int(batch.frames[~found][0])}, which has no row "
                            f"in {anno.path.name}")
        use = found & anno.annotated[rows] & np.isfinite(batch.map_max)
        if not use.any():
            continue
        r = rows[use]
        scale = (batch.map_max[use] * KPA_PER_COUNT).astype(np.float32)[:, None]
        uv_kpa[r] = sample_vertex_pressure(np.maximum(batch.pressure_map[use], 0), uv) * scale
        pad_kpa[r] = pad_projection_kpa(anno.vertices[r], batch.force[use])
        negative += batch.negative_texels
        range_low.append(batch.map_min[use])
        maps += int(use.sum())
    valid = np.isfinite(uv_kpa) & sensed(np.nan_to_num(anno.vertices), palmar) & anno.annotated[:, None]
    pressure = np.where(valid, np.nan_to_num(uv_kpa), 0).astype(np.float32)
    contact = valid & (pressure > CONTACT_KPA)
    agreement = Agreement()
    agreement.add(uv_kpa, pad_kpa, valid, CONTACT_KPA)
    with_map = np.isfinite(uv_kpa).any(1)
    mapped = np.nan_to_num(uv_kpa)  # 0 where a frame has no map
    dropped = ~valid & (mapped > 0)  # pressure the map puts where the pad cannot sense it: not stored
    low = np.concatenate(range_low) if range_low else np.zeros(0)
    summary |= {"frames": n, "frames_with_map": maps,
                "frames_annotated_without_map": int((anno.annotated & ~with_map).sum()),
                "negative_texels_clipped": negative,
                "vertex_frames_valid": int(valid.sum()),
                "vertex_frames_not_sensed": int((with_map[:, None] & palmar[None] & ~valid).sum()),
                "vertex_frames_pressed_not_sensed": int(dropped.sum()),
                "vertex_frames_in_contact_not_sensed": int((dropped & (mapped > CONTACT_KPA)).sum()),
                "map_kpa_sum": float(mapped.sum(dtype=np.float64)),
                "map_kpa_sum_not_sensed": float(mapped[dropped].sum(dtype=np.float64)),
                "frames_with_range_min_nonzero": int(np.count_nonzero(low)),
                "range_min_extremes": [float(low.min()), float(low.max())] if low.size else None,
                "pad_cross_check": agreement.state()}
    return SequenceLabels(anno, pressure, valid, contact, uv_kpa, pad_kpa, anno.annotated.copy(), summary)

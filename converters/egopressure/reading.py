"""Reading the released Parquet shards batch by batch (pyarrow), never a whole table at once: the frame
column, flat float lists reshaped per the toolkit's shapes, and the colour JPEGs as stored. Every defect
is a one-line HopeError naming the file and the field (formats/egopressure.md 2a: the toolkit is the
only evidence of these column types, so each is checked here on the data)."""
from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from converters.egopressure.release import ANNOTATION_SHAPES, EGO_COLUMNS, MANO_COLUMNS, PRESSURE_MAP_SHAPE
from hope_data.errors import HopeError

BATCH_ROWS = 128


def _short(e: Exception) -> str:
    return " ".join(str(e).split())[:160]


def open_shard(path: Path, columns: tuple[str, ...]):
    """A pyarrow ParquetFile that holds `columns`; HopeError for a missing, truncated or other file. Pages that
    carry a CRC (Parquet's optional page checksum) are verified as they are read: a damaged page then fails its
    row group instead of reading as changed values. A file written without checksums cannot be checked so."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not path.is_file():
        raise HopeError(f"{path}: file is missing")
    try:
        shard = pq.ParquetFile(path, page_checksum_verification=True)
    except (pa.ArrowException, OSError) as e:
        raise HopeError(f"{path}: field 'footer': truncated or not a Parquet file ({_short(e)})") from None
    names = set(shard.schema_arrow.names)
    for name in columns:
        if name not in names:
            raise HopeError(f"{path}: field '{name}' is missing (columns: {', '.join(sorted(names))})")
    return shard


def iter_batches(path: Path, columns: tuple[str, ...], batch_rows: int | None = None) -> Iterator:
    """The shard's record batches (BATCH_ROWS rows unless told) with only `columns`; a row group that cannot be
    read is a HopeError."""
    import pyarrow as pa

    shard = open_shard(path, columns)
    try:
        yield from shard.iter_batches(batch_size=batch_rows or BATCH_ROWS, columns=list(columns))
    except (pa.ArrowException, OSError) as e:
        raise HopeError(f"{path}: field '{columns[0]}': a row group does not read, the file is truncated or "
                        f"damaged ({_short(e)})") from None


def frame_numbers(batch, path: Path) -> np.ndarray:
    import pyarrow as pa

    col = batch.column("frame")
    if not pa.types.is_integer(col.type) or col.null_count:
        raise HopeError(f"{path}: field 'frame' is {col.type} with {col.null_count} nulls, expected integers")
    return col.to_numpy().astype(np.int64)


def list_rows(col, shape: tuple[int, ...], path: Path, name: str, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rows (n, *shape) float32, NaN where null; present (n,) bool) of a flat-list column."""
    import pyarrow as pa
    import pyarrow.compute as pc

    if not (pa.types.is_list(col.type) or pa.types.is_large_list(col.type) or pa.types.is_fixed_size_list(col.type)):
        raise HopeError(f"{path}: field '{name}' is {col.type}, expected a list of numbers")
    value_type = col.type.value_type
    if not (pa.types.is_floating(value_type) or pa.types.is_integer(value_type)):
        raise HopeError(f"{path}: field '{name}' holds {value_type}, expected numbers")
    size = int(np.prod(shape))
    present = ~col.is_null().to_numpy(zero_copy_only=False)
    out = np.full((len(col), size), np.nan, np.float32)
    if present.any():
        lengths = pc.list_value_length(col).fill_null(size).to_numpy(zero_copy_only=False)
        wrong = np.flatnonzero(lengths != size)
        if wrong.size:
            raise HopeError(f"{path}: field '{name}' has {lengths[wrong[0]]} values at frame {frames[wrong[0]]}, "
                            f"expected {size} ({'x'.join(map(str, shape))})")
        values = pc.list_flatten(col).to_numpy(zero_copy_only=False)
        out[present] = values.astype(np.float32).reshape(-1, size)
    return out.reshape(len(col), *shape), present


@dataclass
class Annotation:
    """One sequence's annotation shard, frame-indexed (frames sorted, from 1)."""

    path: Path
    frames: np.ndarray  # (N,) int64
    annotated: np.ndarray  # (N,) bool: has_annotation
    vertices: np.ndarray  # (N, 778, 3) world metres, the refined released mesh; NaN where not annotated
    betas: np.ndarray  # (N, 10)
    full_pose: np.ndarray  # (N, 48) axis-angle, flat-hand convention
    transl: np.ndarray  # (N, 3) metres, world
    ego_R: np.ndarray  # (N, 3, 3) world -> ego camera
    ego_T: np.ndarray  # (N, 3) metres

    def rows_of(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(row index, found) of each frame number in this shard (joined on `frame`, never on position)."""
        idx = np.clip(np.searchsorted(self.frames, frames), 0, max(len(self.frames) - 1, 0))
        found = self.frames[idx] == frames if len(self.frames) else np.zeros(len(frames), bool)
        return idx, found


ANNOTATION_COLUMNS = ("frame", "has_annotation", "hand_side", *MANO_COLUMNS, *EGO_COLUMNS)


def read_annotation(path: Path, side: str) -> Annotation:
    """The MANO fits and ego poses of a sequence; a null or non-finite MANO field on an annotated row, a null
    ego pose, or a hand side other than the sequence name's is a HopeError naming the field."""
    parts: dict[str, list] = {k: [] for k in ("frame", "has_annotation", *MANO_COLUMNS, *EGO_COLUMNS)}
    for batch in iter_batches(path, ANNOTATION_COLUMNS):
        frames = frame_numbers(batch, path)
        has = annotated_flags(batch.column("has_annotation"), path, frames)
        sides = set(batch.column("hand_side").drop_null().to_pylist())
        if sides - {side}:
            other = sorted(sides - {side})[0]
            raise HopeError(f"{path}: field 'hand_side' is {other!r}, the sequence name says {side!r}")
        for name in (*MANO_COLUMNS, *EGO_COLUMNS):
            rows, present = list_rows(batch.column(name), ANNOTATION_SHAPES[name], path, name, frames)
            finite = np.isfinite(rows.reshape(len(rows), -1)).all(1)
            need = has if name in MANO_COLUMNS else np.ones(len(rows), bool)
            bad = np.flatnonzero(need & ~(present & finite))
            if bad.size:
                why = "null" if not present[bad[0]] else "not finite"
                raise HopeError(f"{path}: field '{name}' is {why} at frame {frames[bad[0]]}"
                                + (" where has_annotation is true" if name in MANO_COLUMNS else ""))
            parts[name].append(rows)
        parts["frame"].append(frames)
        parts["has_annotation"].append(has)
    cat = {k: np.concatenate(v) if v else np.zeros((0, *ANNOTATION_SHAPES.get(k, ())))
           for k, v in parts.items()}
    frames = cat["frame"].astype(np.int64)
    check_frames(frames, path)
    order = np.argsort(frames, kind="stable")
    pick = {k: v[order] for k, v in cat.items()}
    return Annotation(path, pick["frame"].astype(np.int64), pick["has_annotation"].astype(bool), pick["vertices"],
                      pick["betas"], pick["full_pose"], pick["transl"], pick["ego_R"], pick["ego_T"])


def annotated_flags(col, path: Path, frames: np.ndarray) -> np.ndarray:
    """(n,) bool has_annotation; a null is refused, not read as False (that would drop an annotated frame)."""
    if col.null_count:
        null = np.flatnonzero(col.is_null().to_numpy(zero_copy_only=False))
        raise HopeError(f"{path}: field 'has_annotation' is null at frame {frames[null[0]]}")
    return col.to_numpy(zero_copy_only=False).astype(bool)


def check_frames(frames: np.ndarray, path: Path) -> None:
    """Frame numbers start at 1 and occur once (DATA.md): a 0 or a repeat means another numbering."""
    if frames.size and frames.min() < 1:
        raise HopeError(f"{path}: field 'frame' holds {int(frames.min())}, expected frame numbers from 1")
    values, counts = np.unique(frames, return_counts=True)
    if values.size != frames.size:
        raise HopeError(f"{path}: field 'frame' repeats frame {int(values[counts > 1][0])}")


def first_not_finite(rows: np.ndarray, need: np.ndarray) -> int | None:
    """Index of the first row in `need` holding a NaN or an infinity, None if there is none."""
    bad = np.flatnonzero(need & ~np.isfinite(rows.reshape(len(rows), -1)).all(1))
    return int(bad[0]) if bad.size else None


@dataclass
class PressureBatch:
    frames: np.ndarray  # (n,)
    force: np.ndarray  # (n, 105, 185) counts
    pressure_map: np.ndarray  # (n, 224, 224) normalised (uint8 exports divided by 255); NaN where null
    map_max: np.ndarray  # (n,) pressure_map_range[1]: map x this = counts; NaN where null
    map_min: np.ndarray  # (n,) pressure_map_range[0], unused by the release's own de-normalisation; NaN where null
    negative_texels: int  # texels < 0 before clipping (the toolkit clips them)


PRESSURE_COLUMNS = ("frame", "force", "pressure_map", "pressure_map_range")


def stream_pressure(path: Path) -> Iterator[PressureBatch]:
    """pressure.parquet batch by batch; its frame numbers are checked as the other shards' (from 1, unique over
    the whole shard), the force grid to be 105 x 185 and finite, pressure_map to be finite and normalised (<= 1
    after a uint8 export's /255), its range[1] to be finite and >= 0."""
    import pyarrow as pa

    from converters.egopressure.release import FORCE_SHAPE

    seen = np.zeros(0, np.int64)
    for batch in iter_batches(path, PRESSURE_COLUMNS):
        frames = frame_numbers(batch, path)
        seen = np.concatenate([seen, frames])
        check_frames(seen, path)  # a repeat in a later batch is a repeat too
        force, force_ok = list_rows(batch.column("force"), FORCE_SHAPE, path, "force", frames)
        if not force_ok.all():
            raise HopeError(f"{path}: field 'force' is null at frame {frames[np.argmin(force_ok)]}")
        bad = first_not_finite(force, force_ok)  # a NaN cell would read like "no sensel under the vertex"
        if bad is not None:
            raise HopeError(f"{path}: field 'force' is not finite at frame {frames[bad]}")
        col = batch.column("pressure_map")
        maps, has_map = list_rows(col, PRESSURE_MAP_SHAPE + (1,), path, "pressure_map", frames)
        maps = maps[..., 0]
        bad = first_not_finite(maps, has_map)  # a NaN texel would make valid vertices "not sensed"
        if bad is not None:
            raise HopeError(f"{path}: field 'pressure_map' is not finite at frame {frames[bad]}")
        if pa.types.is_integer(col.type.value_type):
            maps = maps / 255.0  # an earlier uint8 export (the original visualiser divides by 255)
        rng, has_range = list_rows(batch.column("pressure_map_range"), (2,), path, "pressure_map_range", frames)
        lost = np.flatnonzero(has_map & ~has_range)
        if lost.size:
            raise HopeError(f"{path}: field 'pressure_map_range' is null at frame {frames[lost[0]]} that has a map")
        over = np.flatnonzero(has_map & (np.where(has_map[:, None, None], maps, 0).max(axis=(1, 2)) > 1 + 1e-4))
        if over.size:
            raise HopeError(f"{path}: field 'pressure_map' exceeds 1 at frame {frames[over[0]]}: not normalised as "
                            "pressure_map_range assumes")
        bad_range = np.flatnonzero(has_map & ~(np.isfinite(rng[:, 1]) & (rng[:, 1] >= 0)))
        if bad_range.size:
            raise HopeError(f"{path}: field 'pressure_map_range' is {rng[bad_range[0]].tolist()} at frame "
                            f"{frames[bad_range[0]]}, expected a finite maximum >= 0")
        negative = int(np.count_nonzero(maps[has_map] < 0))
        yield PressureBatch(frames, force, maps, np.where(has_map, rng[:, 1], np.nan),
                            np.where(has_map, rng[:, 0], np.nan), negative)


COLOR_COLUMNS = ("frame", "image")


def read_color(path: Path) -> tuple[np.ndarray, list[bytes]]:
    """(frame numbers, JPEG bytes as stored) of a camera's colour shard, sorted by frame."""
    import pyarrow as pa

    frames, images = [], []
    for batch in iter_batches(path, COLOR_COLUMNS):
        f = frame_numbers(batch, path)
        col = batch.column("image")
        if not pa.types.is_struct(col.type) or col.type.get_field_index("bytes") < 0:
            raise HopeError(f"{path}: field 'image' is {col.type}, expected a struct with 'bytes'")
        data = col.field("bytes").to_pylist()
        missing = [int(x) for x, d in zip(f, data) if not d]
        if missing:
            raise HopeError(f"{path}: field 'image.bytes' is empty at frame {missing[0]}")
        frames.append(f)
        images += data
    frames_all = np.concatenate(frames) if frames else np.zeros(0, np.int64)
    check_frames(frames_all, path)
    order = np.argsort(frames_all, kind="stable")
    return frames_all[order], [images[i] for i in order]

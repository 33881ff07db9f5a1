"""Export a HOPE store as Parquet for the Hugging Face Hub (`hope-convert export-hub`): one typed row per
frame and one per track, per split, with a dataset card whose configs and features `datasets` reads.

Layout of OUT (``STORE/hub`` unless told otherwise; an unpacked store's own card points there):

    README.md                               the card: configs `default` (frames) and `tracks`, features, sizes
    data/<split>.parquet                    frames (then data/<split>-00001.parquet, ... past --max-file-mb):
                                            a track's frames are consecutive rows, in frame order
    tracks/<split>.parquet                  one row per track (the episodes table)
    export.json                             counts, arguments, and the size and sha256 of every file

Columns and their types are `hope_data.card.hub_frame_columns` / `HUB_TRACK_COLUMNS`: fixed-size lists
(pressure float32[778], camera_K float32[3][3], ...), the image as the Hub's `Image` feature (the JPEG bytes
exactly as stored, null where a frame has none). Every file also carries the `datasets` features in its
schema metadata, so `load_dataset("parquet", data_files=...)` types them without the card.

Bounded memory: tracks are read through `Store.clip` in windows of `READ_WINDOW` frames and rows go out in
row groups of at most `rows_per_group` frames and `ROW_GROUP_BYTES`; nothing holds a split or a track.
Atomic: everything is written into a staging folder beside OUT and renamed into place at the end; an
existing OUT is replaced only when it is an export (has export.json) and `overwrite` says so.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import uuid
from datetime import datetime, timezone
from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import typer

from hope_data.card import (HUB_DIR, HUB_FRAMES, HUB_TRACK_COLUMNS, HUB_TRACKS, hub_card_text, hub_frame_columns,
                            hub_json_features, hub_split)
from hope_data.errors import HopeError
from hope_data.schema import FRAME_FIELDS

EXPORT_FORMAT = "hope-hub-parquet"
EXPORT_VERSION = 1
EXPORT_MANIFEST = "export.json"
CARD = "README.md"
ROWS_PER_GROUP = 100          # what `datasets` itself writes for image datasets; the Hub viewer reads one at a time
ROW_GROUP_BYTES = 64 << 20    # ...and never more than this much (uncompressed) in one row group
MAX_FILE_MB = 500.0           # push_to_hub's default shard size
READ_WINDOW = 256             # frames per Store.clip call
COMPRESSIONS = ("zstd", "snappy", "none")
HUB_SPLIT_RE = re.compile(r"[A-Za-z0-9_]+")


# -- schema ------------------------------------------------------------------------------------------
def _arrow_type(dtype: str, shape: tuple):
    import pyarrow as pa

    if dtype == "image":
        return pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    t = pa.string() if dtype == "string" else pa.from_numpy_dtype(np.dtype(dtype))
    for n in reversed(shape):
        t = pa.list_(t, n)
    return t


def arrow_schema(columns):
    """The Parquet schema of (name, dtype, shape, ...) columns, with the `datasets` features as metadata."""
    import pyarrow as pa

    meta = {"huggingface": json.dumps({"info": {"features": hub_json_features(columns)}})}
    return pa.schema([pa.field(name, _arrow_type(dtype, shape)) for name, dtype, shape, *_ in columns],
                     metadata=meta)


def _fixed(values: np.ndarray, dtype: str):
    """(n, *shape) numbers as nested fixed-size lists (values kept bit for bit; NaN stays NaN, not null)."""
    import pyarrow as pa

    values = np.ascontiguousarray(values, dtype=np.dtype(dtype))
    arr = pa.array(values.reshape(-1))
    for n in reversed(values.shape[1:]):
        arr = pa.FixedSizeListArray.from_arrays(arr, n)
    return arr


def _images(images: list[bytes]):
    import pyarrow as pa

    missing = pa.array([not b for b in images], pa.bool_())
    data = pa.array([b if b else None for b in images], pa.binary())
    return pa.StructArray.from_arrays([data, pa.nulls(len(images), pa.string())], names=["bytes", "path"],
                                      mask=missing)


# -- writing ---------------------------------------------------------------------------------------
def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class _PartsWriter:
    """Rows of one split into `<stem>.parquet`, `<stem>-00001.parquet`, ...: row groups of bounded rows and bytes."""

    def __init__(self, folder: Path, stem: str, schema, rows_per_group: int, file_bytes: int, compression: str):
        self.folder, self.stem, self.schema = folder, stem, schema
        self.rows_per_group, self.file_bytes, self.compression = rows_per_group, file_bytes, compression
        self.pending, self.rows, self.bytes = [], 0, 0
        self.writer, self.paths, self.total_rows = None, [], 0

    def add(self, table, row_bytes: np.ndarray) -> None:
        i = 0
        while i < len(table):
            room = min(self.rows_per_group - self.rows, len(table) - i)
            cum = np.cumsum(row_bytes[i:i + room])
            k = int(np.searchsorted(cum, ROW_GROUP_BYTES - self.bytes, side="right"))
            if k == 0 and self.rows:
                self.flush()
                continue
            k = max(k, 1)
            self.pending.append(table.slice(i, k))
            self.rows += k
            self.bytes += int(cum[k - 1])
            i += k
            if self.rows >= self.rows_per_group or self.bytes >= ROW_GROUP_BYTES:
                self.flush()

    def flush(self) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        if not self.rows:
            return
        table = pa.concat_tables(self.pending)
        if self.writer is None:
            k = len(self.paths)
            path = self.folder / (f"{self.stem}-{k:05d}.parquet" if k else f"{self.stem}.parquet")
            self.paths.append(path)
            # statistics (min/max) only where they help a reader skip row groups: never of JPEGs or label lists
            scalars = [f.name for f in self.schema if not (pa.types.is_fixed_size_list(f.type)
                                                           or pa.types.is_struct(f.type))]
            self.writer = pq.ParquetWriter(path, self.schema, compression=self.compression, write_statistics=scalars,
                                           use_dictionary=["track_id", "sequence", "split", "side", "camera"])
        self.writer.write_table(table, row_group_size=len(table))
        self.total_rows += len(table)
        self.pending, self.rows, self.bytes = [], 0, 0
        if self.paths[-1].stat().st_size >= self.file_bytes:
            self._close_file()

    def _close_file(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None

    def close(self) -> list[Path]:
        """Finish; the files written, in row order (a split without rows gets one empty file)."""
        import pyarrow.parquet as pq

        self.flush()
        self._close_file()
        if not self.paths:
            self.paths.append(self.folder / f"{self.stem}.parquet")
            pq.write_table(self.schema.empty_table(), self.paths[0], compression=self.compression)
        return list(self.paths)

    def abort(self) -> None:
        with contextlib.suppress(Exception):
            self._close_file()


def _frame_table(info, start: int, clip: dict, schema, columns):
    """Rows of frames start..start+n of one track, and each row's (uncompressed) size."""
    import pyarrow as pa

    n = len(clip["images"])
    ids = {"track_index": np.full(n, info.index, np.int32), "frame_index": np.arange(start, start + n, dtype=np.int32),
           "store_frame": np.arange(info.start + start, info.start + start + n, dtype=np.int64)}
    text = {"track_id": info.track_id, "sequence": info.sequence, "split": info.split, "side": info.side,
            "camera": info.camera}
    arrays = []
    for name, dtype, shape, *_ in columns:
        if name == "image":
            arrays.append(_images(clip["images"]))
        elif name in text:
            arrays.append(pa.array([text[name]] * n, pa.string()))
        elif name in ids:
            arrays.append(pa.array(ids[name]))
        else:
            arrays.append(_fixed(clip[name], dtype) if shape else pa.array(np.asarray(clip[name], np.dtype(dtype))))
    table = pa.Table.from_arrays(arrays, schema=schema)
    image_bytes = np.fromiter((len(b) for b in clip["images"]), np.int64, n)
    label_bytes = (table.nbytes - int(image_bytes.sum())) // max(n, 1)
    return table, image_bytes + label_bytes


def _check_out(store_path, out: Path, overwrite: bool) -> None:
    if out.exists() or out.is_symlink():
        if not overwrite:
            raise HopeError(f"{out}: exists; pass --overwrite to replace a previous export")
        if out.is_symlink() or not out.is_dir() or not (out / EXPORT_MANIFEST).is_file():
            raise HopeError(f"{out}: exists and is not an export (no {EXPORT_MANIFEST}); refusing to replace it")
    if isinstance(store_path, Path):
        root, where = store_path.resolve(), out.resolve()
        if where == root or any(where.is_relative_to(root / sub) for sub in ("frames.zarr", "wds")):
            raise HopeError(f"{out}: inside the store's own data; export to {store_path / HUB_DIR} or outside "
                            "the store")


def _manifest_sha256(store_path) -> str | None:
    if isinstance(store_path, Path) and (store_path / "manifest.json").is_file():
        return _sha256(store_path / "manifest.json")
    return None


def export_hub(store_path, out=None, *, overwrite: bool = False, rows_per_group: int = ROWS_PER_GROUP,
               max_file_mb: float = MAX_FILE_MB, compression: str = "zstd", progress: bool | None = None) -> dict:
    """Write the Parquet export of a store into `out` (default STORE/hub); returns its export.json record."""
    from hope_data import open_store
    from hope_data.lock import exclusive_lock

    if compression not in COMPRESSIONS:
        raise HopeError(f"--compression: expected one of {', '.join(COMPRESSIONS)}, got {compression!r}")
    if int(rows_per_group) != rows_per_group or rows_per_group < 1:
        raise HopeError(f"--rows-per-group: expected an integer >= 1, got {rows_per_group!r}")
    if not max_file_mb > 0:
        raise HopeError(f"--max-file-mb: expected > 0, got {max_file_mb!r}")
    is_url = "://" in str(store_path)
    store_path = str(store_path) if is_url else Path(store_path)
    if out is None:
        if is_url:
            raise HopeError(f"{store_path}: a store read from a URL needs an OUT folder to export into")
        out = store_path / HUB_DIR
    out = Path(out)
    _check_out(store_path, out, overwrite)
    inside = not is_url and out.resolve().is_relative_to(store_path.resolve())
    # Writing into the store: hold its writer lock (no pack or conversion replaces it meanwhile).
    with exclusive_lock(store_path, "export-hub") if inside else contextlib.nullcontext():
        store = open_store(store_path)
        _check_out(store_path, out, overwrite)
        out.parent.mkdir(parents=True, exist_ok=True)
        staging = out.parent / f".{out.name}.staging-{uuid.uuid4().hex[:8]}"
        staging.mkdir()
        try:
            record = _write(store, store_path, staging, out, rows_per_group, max_file_mb, compression, progress)
            _publish(staging, out)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
    return record


def _splits(store) -> dict[str, list]:
    by_split: dict[str, list] = {}
    for info in store.tracks:
        by_split.setdefault(info.split, []).append(info)
    names: dict[str, str] = {}
    for split in by_split:
        name = hub_split(split)
        if not HUB_SPLIT_RE.fullmatch(name):
            raise HopeError(f"{store.path}: track {by_split[split][0].track_id}: field 'split' is {split!r}; "
                            "the Hub needs split names of letters, digits, '_' or '-'")
        if name in names:
            raise HopeError(f"{store.path}: splits {names[name]!r} and {split!r} are both {name!r} on the Hub "
                            "(which allows no '-'); rename one")
        names[name] = split
    return dict(sorted(by_split.items()))


def _write(store, store_path, staging: Path, out: Path, rows_per_group, max_file_mb, compression, show) -> dict:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from hope_data.progress import progress

    attrs = store.attrs
    columns = hub_frame_columns(attrs.get("pressure_unit"))
    frame_schema, track_schema = arrow_schema(columns), arrow_schema(HUB_TRACK_COLUMNS)
    codec = None if compression == "none" else compression
    (staging / HUB_FRAMES).mkdir()
    (staging / HUB_TRACKS).mkdir()
    splits = _splits(store)
    fields = list(FRAME_FIELDS)
    bar = progress(total=sum(t.length for t in store.tracks), desc=f"export-hub {Path(str(store_path)).name}",
                   unit="frame", disable=None if show is None else not show)
    summary = {}
    with bar:
        for split, infos in splits.items():
            name = hub_split(split)
            parts = _PartsWriter(staging / HUB_FRAMES, name, frame_schema, rows_per_group,
                                 int(max_file_mb * 1e6), codec)
            rows = {c[0]: [] for c in HUB_TRACK_COLUMNS}
            with_image = with_mano = 0
            try:
                for info in infos:
                    t_image = t_mano = 0
                    for s in range(0, info.length, READ_WINDOW):
                        clip = store.clip(info.index, s, min(READ_WINDOW, info.length - s), fields=fields,
                                          images=True)
                        table, row_bytes = _frame_table(info, s, clip, frame_schema, columns)
                        parts.add(table, row_bytes)
                        t_image += sum(1 for b in clip["images"] if b)
                        t_mano += int(np.count_nonzero(clip["mano_valid"]))
                        bar.update(len(clip["images"]))
                    for key, value in (("track_index", info.index), ("track_id", info.track_id),
                                       ("sequence", info.sequence), ("split", info.split), ("side", info.side),
                                       ("camera", info.camera), ("start", info.start), ("length", info.length),
                                       ("frames_with_image", t_image), ("frames_with_mano", t_mano),
                                       ("source_meta", json.dumps(info.meta, sort_keys=True, default=str))):
                        rows[key].append(value)
                    with_image += t_image
                    with_mano += t_mano
                files = parts.close()
            except BaseException:
                parts.abort()
                raise
            track_file = staging / HUB_TRACKS / f"{name}.parquet"
            pq.write_table(pa.Table.from_pydict(rows, schema=track_schema), track_file, compression=codec)
            summary[split] = {
                "hub_split": name, "tracks": len(infos), "frames": sum(t.length for t in infos),
                "frames_with_image": with_image, "frames_with_mano": with_mano,
                "frames_bytes": sum(p.stat().st_size for p in files), "tracks_bytes": track_file.stat().st_size,
                "files": [p.relative_to(staging).as_posix() for p in files],
                "track_files": [track_file.relative_to(staging).as_posix()]}
    record = {
        "format": EXPORT_FORMAT, "version": EXPORT_VERSION,
        "schema_version": str(store.manifest.get("schema_version", attrs.get("schema_version", "?"))),
        "source": attrs.get("source"), "source_release": attrs.get("source_release"),
        "redistribution": (attrs.get("licence") or {}).get("redistribution", "unknown"),
        "store": str(store_path), "out": str(out), "store_manifest_sha256": _manifest_sha256(store_path),
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "arguments": {"rows_per_group": int(rows_per_group), "max_file_mb": float(max_file_mb),
                      "compression": compression},
        "columns": {"frames": [c[0] for c in columns], "tracks": [c[0] for c in HUB_TRACK_COLUMNS]},
        "splits": summary,
    }
    (staging / CARD).write_text(hub_card_text(attrs, record), encoding="utf-8")
    files = sorted(p for p in staging.rglob("*") if p.is_file())
    record["files"] = {p.relative_to(staging).as_posix(): {"bytes": p.stat().st_size, "sha256": _sha256(p)}
                       for p in files}
    with open(staging / EXPORT_MANIFEST, "w", encoding="utf-8") as f:
        json.dump(record, f, indent=1, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    return record


def _publish(staging: Path, out: Path) -> None:
    """Rename the finished export into place (an old export is moved aside first, then removed)."""
    if not out.exists():
        os.replace(staging, out)
        return
    old = out.parent / f".{out.name}.old-{uuid.uuid4().hex[:8]}"
    os.replace(out, old)
    try:
        os.replace(staging, out)
    except BaseException:
        os.replace(old, out)
        raise
    shutil.rmtree(old, ignore_errors=True)


# -- checking ----------------------------------------------------------------------------------------
def export_defects(out) -> list[str]:
    """Every file of an export against its export.json (size, sha256), and Parquet files it does not list."""
    out = Path(out)
    try:
        record = json.loads((out / EXPORT_MANIFEST).read_text(encoding="utf-8"))
        files = record["files"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        return [f"{out / EXPORT_MANIFEST}: cannot be read ({type(e).__name__}: {e})"]
    defects = []
    for rel, want in sorted(files.items()):
        p = out / rel
        if not p.is_file():
            defects.append(f"{p}: listed in {EXPORT_MANIFEST} but missing")
        elif p.stat().st_size != want["bytes"]:
            defects.append(f"{p}: size {p.stat().st_size} bytes, {EXPORT_MANIFEST} says {want['bytes']}")
        elif _sha256(p) != want["sha256"]:
            defects.append(f"{p}: sha256 differs from {EXPORT_MANIFEST} (changed since export)")
    for p in sorted(out.rglob("*.parquet")):
        if p.relative_to(out).as_posix() not in files:
            defects.append(f"{p}: not listed in {EXPORT_MANIFEST}")
    return defects


# -- command line --------------------------------------------------------------------------------------
def export_command(
    store: Annotated[str, typer.Argument(help="A published HOPE store (path or URL; a folder of --part stores "
                                         "too).")],
    out: Annotated[Optional[Path], typer.Argument(help="Folder to write (default STORE/hub, where the store's own "
                                                  "card points load_dataset).", show_default=False)] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace a previous export in OUT (only a folder "
                                            "holding export.json).")] = False,
    rows_per_group: Annotated[int, typer.Option("--rows-per-group", min=1, help="Frames per Parquet row group at "
                                                "most (also at most 64 MB of them).")] = ROWS_PER_GROUP,
    max_file_mb: Annotated[float, typer.Option("--max-file-mb", min=0.001, help="Start a new Parquet file of a "
                                               "split after this many MB.")] = MAX_FILE_MB,
    compression: Annotated[str, typer.Option("--compression", help="zstd, snappy or none.")] = "zstd",
) -> None:
    """Export a store for the Hugging Face Hub: Parquet with one typed row per frame (ids, image, pressure
    float32[778], masks, object_distance_mm, mano_*, camera_K) and one per track, per split.

    OUT gets README.md (the Hub card: configs `default` and `tracks`, declared features),
    data/<split>*.parquet, tracks/<split>.parquet and export.json (sizes and sha256 of every file).
    Then `datasets.load_dataset("OUT")` gives the frames, `load_dataset("OUT", "tracks")` the tracks; with
    the default OUT, `load_dataset("STORE")` works too. JPEGs are copied as stored, never re-encoded; a
    frame without one has a null image. Push with huggingface_hub:
    `HfApi().upload_folder(folder_path="OUT", repo_id="ORG/NAME", repo_type="dataset")` (OUT/README.md says
    more, and whether the source licence allows it).
    """
    record = export_hub(store, out, overwrite=overwrite, rows_per_group=rows_per_group, max_file_mb=max_file_mb,
                        compression=compression)
    where = record["out"]
    for split, s in sorted(record["splits"].items()):
        typer.echo(f"{split}: {s['frames']} frames of {s['tracks']} tracks in {len(s['files'])} file(s)")
    typer.echo(f"wrote {where}: datasets.load_dataset({where!r}) (frames), "
               f"datasets.load_dataset({where!r}, 'tracks') (tracks)")
    if record["redistribution"] != "allowed":
        typer.echo(f"warning: the source licence's redistribution is '{record['redistribution']}': do not push "
                   "this export to a public repository (see its README.md)", err=True)

"""OpenTouch's annotation tables (every .csv / .tsv under `final_annotations/`, as the official reader finds
them) and how their rows join the clips: by key ("scene::clip", "scene_clip" or a bare clip id that names one
clip), else by timestamp overlap with the rows whose key names no clip (e.g. merged scenes)."""
from __future__ import annotations

import csv
import sys
from pathlib import Path

from converters.opentouch.release import ANNOTATION_SUFFIXES, KEY_COLUMNS
from hope_data.errors import HopeError


def clip_number(clip: str) -> int | None:
    tail = clip.rsplit("_", 1)[-1]
    return int(tail) if tail.isdigit() else None


def clip_key(scene: str, clip: str) -> str:
    return f"{scene}::{clip}"


def normal_key(key: str) -> tuple[str, int | str]:
    scene, _, clip = key.partition("::")
    n = clip_number(clip)
    return scene, (n if n is not None else clip)  # demo_5 and demo_05 are the same clip


def annotation_files(path: Path) -> list[Path]:
    """The annotation tables under `path` (a folder, searched recursively, or one file), in the
    official reader's order (sorted paths; a later file's row wins a key)."""
    path = Path(path)
    if path.is_file():
        return [path]
    return sorted(p for p in path.rglob("*") if p.suffix.lower() in ANNOTATION_SUFFIXES and p.is_file())


def read_annotations(folder: Path | None) -> dict[str, dict]:
    """All rows of every annotation table under `folder` (csv or tsv, recursively), keyed by the value
    of each file's key column (the first of KEY_COLUMNS in its header); rows with an empty key are
    skipped, as the official reader does. The key is "scene::clip", "scene_clip" or a bare clip id
    (see `join_labels`)."""
    rows: dict[str, dict] = {}
    if folder is None:
        return rows
    if not Path(folder).exists():
        raise HopeError(f"{folder}: annotation folder or table not found (--annotations)")
    for path in annotation_files(folder):
        delimiter = ANNOTATION_SUFFIXES.get(path.suffix.lower(), ",")
        try:
            with open(path, newline="", encoding="utf-8-sig") as f:
                reader = csv.DictReader(f, delimiter=delimiter)
                header = [h.strip() for h in reader.fieldnames or []]
                key = next((k for k in KEY_COLUMNS if k in header), None)
                if key is None:
                    kind = "tab-separated" if delimiter == "\t" else "comma-separated"
                    raise HopeError(f"{path}: no key column in the {kind} header (expected one of "
                                    f"{', '.join(KEY_COLUMNS)}; found {', '.join(header[:8]) or 'nothing'})")
                reader.fieldnames = header
                for row in reader:
                    value = (row.get(key) or "").strip()
                    if value:
                        rows[value] = {**{k: (v.strip() if isinstance(v, str) else v) for k, v in row.items()},
                                       "_file": str(path.relative_to(folder)) if path != Path(folder) else path.name,
                                       "_key_column": key}
        except (OSError, UnicodeDecodeError, csv.Error) as e:
            raise HopeError(f"{path}: cannot read the annotation table ({type(e).__name__}: {e})") from None
    return rows


def ts_range(row: dict) -> tuple[int, int] | None:
    try:
        return int(float(row["ts_start"])), int(float(row["ts_end"]))
    except (KeyError, TypeError, ValueError):
        return None


def clean_row(row: dict | None) -> dict | None:
    if row is None:
        return None
    return {k: v for k, v in row.items() if k is not None}


def _key_resolver(clips: list[str], scenes: list[str]):
    """row key -> (the clip it names or None, the key form): "scene::clip", "scene_clip" (the official
    --label-key forms) or a bare clip id that names one clip of one scene."""
    by_norm = {normal_key(k): k for k in clips}
    by_name: dict[str, list[str]] = {}
    by_number: dict[int | str, list[str]] = {}
    for k in clips:
        by_name.setdefault(k.partition("::")[2], []).append(k)
        by_number.setdefault(normal_key(k)[1], []).append(k)
    scenes = sorted(scenes, key=len, reverse=True)  # the longest scene name that prefixes a key

    def resolve(row_key: str) -> tuple[str | None, str]:
        if "::" in row_key:
            return by_norm.get(normal_key(row_key)), "scene::clip"
        scene = next((sc for sc in scenes if row_key.startswith(sc + "_")), None)
        if scene is not None:
            return by_norm.get(normal_key(clip_key(scene, row_key[len(scene) + 1:]))), "scene_clip"
        # a bare clip id joins only the one clip it can name: by exact name, else by number
        hits = by_name.get(row_key) or by_number.get(normal_key(clip_key("", row_key))[1], [])
        return (hits[0], "clip id") if len(hits) == 1 else (None, "")

    return resolve


def _join_by_timestamps(rows: dict[str, dict], orphans: list, clips: list[str], files: dict[str, Path],
                        labels: dict, how: dict) -> None:
    """Give each clip no key joined the orphan row (key naming no clip) whose ts_start..ts_end overlaps its
    timestamps most."""
    import h5py

    for key in clips:
        if key in labels:
            continue
        scene, _, clip = key.partition("::")
        with h5py.File(files[scene], "r") as f:
            ts = f["data"][clip].get("timestamps")
            if ts is None or ts.shape[0] == 0:
                continue
            lo, hi = int(ts[0]), int(ts[-1])
        best, best_overlap = None, 0
        for k, (a, b) in orphans:
            overlap = min(hi, b) - max(lo, a)
            if overlap > best_overlap:
                best, best_overlap = k, overlap
        if best is not None:
            labels[key], how[key] = rows[best], f"timestamp overlap with {best}"


def join_labels(rows: dict[str, dict], clips: list[str], files: dict[str, Path]
                ) -> tuple[dict[str, dict], dict[str, str]]:
    """Join annotation rows to the clips (`files`: scene -> its file) by key: "scene::clip", "scene_clip"
    (the official --label-key forms) or a bare clip id that names one clip of one scene; unmatched clips
    fall back to ts_start/ts_end overlap with the rows whose key names no clip (e.g. merged scenes).
    Returns (row per clip, how each clip was joined: the key form, the overlap, or "unlabelled")."""
    resolve = _key_resolver(clips, list(files))
    labels, how = {}, {}
    taken = set()
    for row_key in rows:
        key, form = resolve(row_key)
        if key is not None:
            labels[key], how[key] = rows[row_key], form
            taken.add(row_key)
    orphans = [(k, ts_range(r)) for k, r in rows.items() if k not in taken and ts_range(r)]
    if orphans:
        _join_by_timestamps(rows, orphans, clips, files, labels, how)
    for key in clips:
        how.setdefault(key, "unlabelled")
    unlabelled = [k for k in clips if how[k] == "unlabelled"]
    if unlabelled:
        print(f"opentouch: {len(unlabelled)} clip(s) have no annotation row (kept, unlabelled): "
              f"{', '.join(unlabelled[:5])}{' ...' if len(unlabelled) > 5 else ''}", file=sys.stderr)
    return labels, how

"""Resuming an interrupted conversion: what progress.json holds, the key a resumed run must match, and
reading progress.json back, bounded and checked field by field."""
from __future__ import annotations

from pathlib import Path

from hope_data.errors import HopeError
from hope_data.schema import NUM_VERTICES
from hope_data.store.layout import MAX_PROGRESS_BYTES, PROGRESS


def _progress_spec() -> dict:
    """What progress.json holds (StoreWriter._write_progress), field by field."""
    from hope_data.bounded import Int, ListOf, MapOf, Nullable, Num

    count = Int(0)
    per_vertex = ListOf(count, NUM_VERTICES)
    stats = {"frames": count, "tracks": count, "images": count, "distinct_images": count,
             "distinct_image_bytes": count, "mano_valid": count, "splits": MapOf({"tracks": count, "frames": count}),
             "sides": MapOf(count), "pressure_valid": per_vertex, "contact_valid": per_vertex, "contact": per_vertex,
             "pressure_sum": Num(), "pressure_max": Num()}
    track = {"track_id": str, "sequence": str, "split": str, "side": str, "camera": str, "meta": dict}
    return {"resume_key": dict, "layout": Int(0), "units_done": MapOf(count), "num_frames": count,
            "image_chunks": count, "image_chunk_bytes": Nullable(Int(1)), "track_meta": ListOf(track),
            "track_lengths": ListOf(Int(1)), "stats": stats, "frame_arrays?": MapOf(dict)}


def _resume_key(attrs: dict) -> dict:
    return {k: v for k, v in attrs.items() if k not in ("created", "converter")} | {
        "arguments": attrs.get("converter", {}).get("arguments")}


def read_progress(path: Path) -> dict:
    """progress.json, read bounded and checked field by field: a damaged or hand-edited one is one line
    naming the field (run again without --resume), never a crash in the resume."""
    from hope_data.bounded import check_json, parse_json, read_bytes

    hint = "the interrupted run cannot be resumed: run again without --resume"
    try:
        raw = read_bytes(path, max_bytes=MAX_PROGRESS_BYTES, what=PROGRESS)
        progress = parse_json(raw, str(path))
    except HopeError as e:
        raise HopeError(f"{e}; {hint}") from None
    need = ("resume_key", "layout", "units_done", "num_frames", "image_chunks", "image_chunk_bytes", "track_meta",
            "track_lengths", "stats")
    missing = [k for k in need if not isinstance(progress, dict) or k not in progress]
    if missing:
        raise HopeError(f"{path}: field '{missing[0]}' missing (written by another toolkit version, or damaged); "
                        "run again without --resume")
    try:
        check_json(progress, _progress_spec(), str(path))
        lengths, meta = progress["track_lengths"], progress["track_meta"]
        if len(lengths) != len(meta):
            raise HopeError(f"{path}: field 'track_lengths' has {len(lengths)} entries, 'track_meta' {len(meta)}")
        if sum(lengths) != progress["num_frames"]:
            raise HopeError(f"{path}: field 'num_frames' is {progress['num_frames']}, the tracks hold {sum(lengths)}")
        ids = [m["track_id"] for m in meta]
        if len(set(ids)) != len(ids):
            raise HopeError(f"{path}: field 'track_meta' lists a track_id twice")
    except HopeError as e:
        raise HopeError(f"{e}; {hint}") from None
    return progress

"""Per-frame arrays a source adds beside the schema's fields (PVDB's measured pad maps, its view-fusion
arrays): declared by the converter (`Converter.frame_arrays`), brought by each track (`Track.extra`)
and written by the store writer at the same rows as the track's other frame fields, so they are
checkpointed, resumed, checksummed and published like every other array."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hope_data.errors import HopeError
from hope_data.schema import FRAME_FIELDS, STORE_FIELDS


@dataclass(frozen=True)
class FrameArraySpec:
    """One per-frame array, stored at frames.zarr/<group>/<leaf> (its name is "group/leaf", e.g.
    "pad/pressure_kpa"): frame i of the store is row i. `tail`: the shape of one frame's value; `dims`:
    the dimension names, the leading "frame" included; `fill`: the array's fill value (the padding of
    its last chunk); `chunk`: frames per chunk."""

    dtype: object
    tail: tuple[int, ...]
    dims: tuple[str, ...]
    fill: object
    chunk: int


def check_frame_array_specs(specs: dict[str, FrameArraySpec], where: str) -> None:
    """HopeError for a declaration the writer could not store as said (a name that is not group/leaf or
    that a schema array takes, dimension names that do not fit the shape, a chunk of no frames)."""
    taken = {*FRAME_FIELDS, *STORE_FIELDS, "tracks"}
    for name, spec in specs.items():
        at = f"{where}: frame array '{name}'"
        parts = str(name).split("/")
        if len(parts) != 2 or not all(parts) or parts[0] in taken:
            raise HopeError(f"{at}: the name is not 'group/leaf' beside the schema's arrays")
        if not isinstance(spec, FrameArraySpec):
            raise HopeError(f"{at}: declared as {type(spec).__name__}, expected a FrameArraySpec")
        if len(spec.dims) != 1 + len(spec.tail) or spec.dims[0] != "frame":
            raise HopeError(f"{at}: dims {tuple(spec.dims)} do not name 'frame' and then each axis of {tuple(spec.tail)}")
        if type(spec.chunk) is not int or spec.chunk < 1:
            raise HopeError(f"{at}: chunk is {spec.chunk!r}, expected a positive number of frames")


def frame_arrays_state(specs: dict[str, FrameArraySpec]) -> dict:
    """The declarations as plain JSON (progress.json): a resumed run must declare the same arrays."""
    return {name: {"dtype": np.dtype(s.dtype).str, "tail": [int(n) for n in s.tail], "dims": [str(d) for d in s.dims],
                   "fill": repr(np.dtype(s.dtype).type(s.fill).item()), "chunk": int(s.chunk)}
            for name, s in sorted(specs.items())}


def check_track_extra(extra: dict, specs: dict[str, FrameArraySpec], n: int, where: str) -> None:
    """HopeError naming the track (`where`) and the array when `extra` lacks a declared array, holds an
    undeclared one, or one whose frames or per-frame shape differ from the track's."""
    for name, spec in specs.items():
        if name not in extra:
            raise HopeError(f"{where}: field 'extra' lacks array '{name}' (declared by the converter's frame_arrays)")
        shape = np.shape(extra[name])
        frames = shape[0] if shape else 0
        if frames != n:
            raise HopeError(f"{where}: array '{name}' in field 'extra' has {frames} frames, the track has {n}")
        if tuple(shape[1:]) != tuple(spec.tail):
            raise HopeError(f"{where}: array '{name}' in field 'extra' has frames of shape {tuple(shape[1:])}, "
                            f"expected {tuple(spec.tail)}")
    undeclared = sorted(set(extra) - set(specs))
    if undeclared:
        raise HopeError(f"{where}: array '{undeclared[0]}' in field 'extra' is not declared by the converter's "
                        "frame_arrays")


def concatenate_extra(tracks, specs: dict[str, FrameArraySpec]) -> dict[str, np.ndarray]:
    """Each declared array, the tracks' values concatenated in the array's dtype."""
    return {name: np.concatenate([np.asarray(t.extra[name], dtype=np.dtype(spec.dtype)) for t in tracks])
            for name, spec in specs.items()}


def create_frame_array(group, name: str, spec: FrameArraySpec):
    """An empty frame array in the staging store: blosc zstd (clevel 3, bit-shuffled), `spec.chunk` frames a
    chunk, every chunk written (a missing chunk stays damage)."""
    from zarr.codecs import BloscCodec

    parent, leaf = name.split("/")
    return group.require_group(parent).create_array(
        leaf, shape=(0, *spec.tail), chunks=(spec.chunk, *spec.tail), dtype=np.dtype(spec.dtype),
        dimension_names=list(spec.dims), compressors=BloscCodec(cname="zstd", clevel=3, shuffle="bitshuffle"),
        fill_value=spec.fill, config={"write_empty_chunks": True})

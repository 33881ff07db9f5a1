"""zarr metadata from elsewhere, checked before zarr sees it: only the codecs the toolkit writes, numeric
data types, chunks of bounded size, and compressed chunks that declare no more than their array holds."""
from __future__ import annotations

import math

import numpy as np

from hope_data.errors import HopeError
from hope_data.store.layout import ALLOWED_CODECS, MAX_CHUNK_BYTES, NUMERIC_DATA_TYPES


def _chunk_allowance(chunk_bytes: int) -> int:
    """Most bytes an encoded chunk of `chunk_bytes` decoded bytes may take (blosc adds at most a header and
    a few bytes a block)."""
    return chunk_bytes + chunk_bytes // 64 + 4096


def _check_node(meta, where: str, name: str) -> tuple[int, str | None] | None:
    """(decoded chunk bytes, compressor 'blosc' / 'zstd' / None) of an array's metadata, None for a group; HopeError for anything the
    toolkit would not decode safely."""
    at = f"{where}: " + (f"member '{name}': " if name else "")
    if not isinstance(meta, dict):
        raise HopeError(f"{at}zarr metadata is not a JSON object")
    node = meta.get("node_type")
    if meta.get("zarr_format") != 3 or node not in ("group", "array"):
        raise HopeError(f"{at}field 'node_type'/'zarr_format' is {node!r}/{meta.get('zarr_format')!r}, expected a "
                        "zarr v3 group or array")
    if node == "group":
        return None
    codecs = meta.get("codecs")
    if not isinstance(codecs, list) or not codecs:
        raise HopeError(f"{at}field 'codecs' is not a list of codecs")
    compressors = []
    for c in codecs:
        cname = c.get("name") if isinstance(c, dict) else c
        if not isinstance(cname, str) or cname not in ALLOWED_CODECS:
            raise HopeError(f"{at}field 'codecs' names codec {str(cname)[:60]!r}, which this toolkit does not decode "
                            f"(allowed: {', '.join(ALLOWED_CODECS)}); not read")
        if cname in ("blosc", "zstd"):
            compressors.append(cname)
    if len(compressors) > 1:
        raise HopeError(f"{at}field 'codecs' chains {' and '.join(compressors)}; one compressor is read")
    dtype = meta.get("data_type")
    if not isinstance(dtype, str) or dtype not in NUMERIC_DATA_TYPES:
        raise HopeError(f"{at}field 'data_type' is {str(dtype)[:60]!r}, expected a numeric type "
                        f"({', '.join(NUMERIC_DATA_TYPES)})")
    grid = meta.get("chunk_grid")
    chunk = grid.get("configuration", {}).get("chunk_shape") if isinstance(grid, dict) else None
    shape = meta.get("shape")
    if (not isinstance(grid, dict) or grid.get("name") != "regular" or not isinstance(chunk, list)
            or not isinstance(shape, list) or len(chunk) != len(shape) or len(shape) > 32
            or not all(type(n) is int and n >= 1 for n in chunk) or not all(type(n) is int and n >= 0 for n in shape)):
        raise HopeError(f"{at}field 'chunk_grid'/'shape' is not a regular grid of positive chunk sizes")
    nbytes = math.prod(chunk) * np.dtype(dtype).itemsize
    if nbytes > MAX_CHUNK_BYTES:
        raise HopeError(f"{at}field 'chunk_grid' declares chunks of {nbytes} bytes, more than the "
                        f"{MAX_CHUNK_BYTES >> 20} MiB this toolkit decodes; not read")
    return nbytes, (compressors[0] if compressors else None)


def _declared_size(data: bytes, compressor: str) -> int | None:
    """Decoded bytes a blosc or zstd chunk declares in its header (None: it declares none)."""
    if compressor == "blosc":  # version, versionlz, flags, typesize, nbytes, blocksize, cbytes
        return int.from_bytes(data[4:8], "little") if len(data) >= 16 else None
    if len(data) < 6 or data[:4] != b"\x28\xb5\x2f\xfd":  # a zstd frame
        return None
    fhd = data[4]
    fcs_flag, single, dict_flag = fhd >> 6, (fhd >> 5) & 1, fhd & 3
    pos = 5 + (0 if single else 1) + (0, 1, 2, 4)[dict_flag]
    size = (1 if single else 0, 2, 4, 8)[fcs_flag]
    if size == 0 or len(data) < pos + size:
        return None
    value = int.from_bytes(data[pos:pos + size], "little")
    return value + 256 if size == 2 else value


def check_zarr_metadata(raw: bytes, where: str) -> dict[str, tuple[int, str | None]]:
    """Parse one zarr.json (depth-capped) and check it and any consolidated member metadata: codecs in
    ALLOWED_CODECS, numeric data types, chunks within MAX_CHUNK_BYTES. Returns {member path ('' for this
    node): (decoded chunk bytes, compressor)} for the arrays it describes."""
    from hope_data.bounded import parse_json

    meta = parse_json(raw, where)
    out = {}
    info = _check_node(meta, where, "")
    if info is not None:
        out[""] = info
    consolidated = meta.get("consolidated_metadata")
    if consolidated is not None:
        members = consolidated.get("metadata") if isinstance(consolidated, dict) else None
        if not isinstance(members, dict):
            raise HopeError(f"{where}: field 'consolidated_metadata' is not an object of member metadata")
        for name, sub in members.items():
            info = _check_node(sub, where, str(name))
            if info is not None:
                out[str(name)] = info
    return out

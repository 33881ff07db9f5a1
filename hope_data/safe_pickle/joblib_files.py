"""`restricted_joblib_load`: joblib dumps (HaWoR results), uncompressed or zlib/gzip/bz2/xz/lzma, inflated in
bounded steps; joblib itself is not needed."""
from __future__ import annotations

import bz2
import io
import lzma
import zlib
from pathlib import Path
from typing import Any

from hope_data.errors import HopeError
from hope_data.safe_pickle.allow_lists import JOBLIB_ALLOWED, TORCH_TENSOR_NAMES, _merged
from hope_data.safe_pickle.limits import allocation_limit
from hope_data.safe_pickle.loading import _label_of, _read_file, _run_load
from hope_data.safe_pickle.refusals import _one_line
from hope_data.safe_pickle.unpickler import _RestrictedUnpickler

_COMPRESSIONS = ((b"\x1f\x8b", "gzip"), (b"BZh", "bz2"), (b"\xfd7zXZ", "xz"), (b"\x5d\x00", "lzma"), (b"\x78", "zlib"))


def _decompressor(kind: str) -> Any:
    if kind in ("gzip", "zlib"):
        return zlib.decompressobj(wbits=31 if kind == "gzip" else 15)
    if kind == "bz2":
        return bz2.BZ2Decompressor()
    return lzma.LZMADecompressor(format=lzma.FORMAT_XZ if kind == "xz" else lzma.FORMAT_ALONE)


def _decompress_bounded(raw: bytes, kind: str, prefix: bytes, limit: int, label: str) -> bytes:
    """Inflate in steps, refusing as soon as the output passes `limit` (the stdlib one-shot calls would
    allocate whatever a bomb expands to)."""
    out = bytearray()
    data = raw
    try:
        while True:
            d = _decompressor(kind)
            while not d.eof:
                chunk = d.decompress(data, limit + 1 - len(out))
                if kind in ("gzip", "zlib"):
                    data = d.unconsumed_tail
                    stalled = not chunk and not data
                else:
                    data = b""
                    stalled = not chunk and d.needs_input
                out += chunk
                if len(out) > limit:
                    raise HopeError(f"{label}: {kind}-compressed joblib file expands past {limit / 2**20:.0f} MiB, "
                                    f"more than this file may allocate; refused")
                if stalled:
                    raise HopeError(f"{label}: broken {kind}-compressed joblib file (it ends early)")
            data = d.unused_data
            if not data:
                return bytes(out)
            if kind == "zlib" or not data.startswith(prefix):  # gzip/bz2/xz may hold several members
                raise HopeError(f"{label}: broken {kind}-compressed joblib file ({len(data)} bytes after its end)")
    except (OSError, EOFError, lzma.LZMAError, zlib.error, ValueError) as e:
        raise HopeError(f"{label}: broken {kind}-compressed joblib file ({_one_line(e)})") from None


def restricted_joblib_load(path: str | Path, *, label: str | None = None, allow_torch_tensors: bool = False) -> Any:
    """Load a joblib dump of dicts/lists/tuples of numeric numpy arrays and scalars (and, with
    `allow_torch_tensors`, plain CPU-loaded torch tensors: no autograd hooks, requires_grad dropped)."""
    label = _label_of(path, label)
    raw = _read_file(path, label, "joblib file")
    file_bytes = len(raw)
    if raw.startswith(b"ZF") or raw.startswith(b"\x04\x22\x4d\x18"):
        raise HopeError(f"{label}: joblib compression format not supported (ZF/lz4); re-dump uncompressed")
    if not raw.startswith(b"\x80"):
        for prefix, kind in _COMPRESSIONS:
            if raw.startswith(prefix):
                raw = _decompress_bounded(raw, kind, prefix, allocation_limit(file_bytes), label)
                break
    allowed = _merged(JOBLIB_ALLOWED, TORCH_TENSOR_NAMES) if allow_torch_tensors else JOBLIB_ALLOWED
    unpickler = _RestrictedUnpickler(io.BytesIO(raw), allowed, label, "latin1", file_bytes=file_bytes, joblib=True,
                                     torch_tensors=allow_torch_tensors)
    return _run_load(unpickler, label)

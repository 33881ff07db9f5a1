"""`load_plain_npz`: an npz of plain arrays (`allow_pickle=False`), its declared sizes checked before anything
is inflated."""
from __future__ import annotations

import io
import math
import os
import zipfile
from pathlib import Path
from typing import BinaryIO

import numpy as np

from hope_data.errors import HopeError
from hope_data.safe_pickle.limits import MAX_PICKLE_BYTES, allocation_limit
from hope_data.safe_pickle.loading import _label_of
from hope_data.safe_pickle.refusals import _one_line


def load_plain_npz(path: str | Path, *, label: str | None = None) -> dict[str, np.ndarray]:
    """Every array of an npz, read with allow_pickle=False (an object array is a HopeError).

    Before anything is inflated, the members' declared sizes must stay within `allocation_limit` of
    the file and each array header must fit its member (numpy allocates the declared shape first).
    """
    from hope_data.bounded import open_regular

    label = _label_of(path, label)
    try:
        raw = open_regular(path)  # a FIFO or a device is refused unopened; one descriptor for every read below
    except HopeError as e:
        raise HopeError(f"{label}: {str(e).removeprefix(f'{os.fspath(path)}: ')}") from None
    except OSError as e:
        raise HopeError(f"{label}: cannot read npz ({e.strerror or _one_line(e)})") from None
    with raw, io.BufferedReader(raw) as fh:
        return _load_plain_npz(fh, os.fstat(raw.fileno()).st_size, label)


def _load_plain_npz(fh: BinaryIO, size: int, label: str) -> dict[str, np.ndarray]:
    from numpy.lib import format as npformat

    try:
        if size > MAX_PICKLE_BYTES:
            raise HopeError(f"{label}: {size} bytes, more than the {MAX_PICKLE_BYTES >> 20} MiB an npz may hold; "
                            "not read")
        limit = allocation_limit(size)
        with zipfile.ZipFile(fh) as zf:
            members = zf.infolist()
            declared = sum(m.file_size for m in members)
            if declared > limit:
                raise HopeError(f"{label}: npz members declare {declared / 2**20:.0f} MiB uncompressed, more than "
                                f"this file may allocate ({limit / 2**20:.0f} MiB)")
            for m in members:
                with zf.open(m) as f:
                    version = npformat.read_magic(f)
                    header = npformat.read_array_header_1_0 if version == (1, 0) else npformat.read_array_header_2_0
                    shape, _, dtype = header(f)
                    need = math.prod(shape) * dtype.itemsize
                    if need > m.file_size:
                        raise HopeError(f"{label}: field '{m.filename.removesuffix('.npy')}' declares shape {shape} "
                                        f"{dtype} ({need} bytes), its member holds {m.file_size}")
        fh.seek(0)
        with np.load(fh, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except HopeError:
        raise
    except OSError as e:
        raise HopeError(f"{label}: cannot read npz ({e.strerror or _one_line(e)})") from None
    except Exception as e:  # noqa: BLE001 - zip, zlib and header defects of a foreign file
        raise HopeError(f"{label}: not a plain npz ({_one_line(e)})") from None

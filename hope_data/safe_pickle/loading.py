"""Reading a foreign file (bounded) and running an unpickler on it with one-line errors; `restricted_load` and
`load_numpy_array`."""
from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np

from hope_data.errors import HopeError
from hope_data.safe_pickle.allow_lists import NUMPY_ARRAY_ONLY
from hope_data.safe_pickle.limits import MAX_PICKLE_BYTES
from hope_data.safe_pickle.refusals import _one_line, _Refused
from hope_data.safe_pickle.unpickler import _RestrictedUnpickler


def _read_file(path: str | Path, label: str, kind: str) -> bytes:
    """A local file's bytes, bounded (`hope_data.bounded`): a regular file of at most MAX_PICKLE_BYTES (a FIFO
    or a device is refused unopened, a growing file refused); every failure one line naming `label`."""
    from hope_data.bounded import read_bytes

    try:
        data = read_bytes(path, max_bytes=MAX_PICKLE_BYTES, what=f"a {kind}", missing_ok=True)
    except HopeError as e:
        text = str(e)
        why = text[len(str(path)) + 2:] if text.startswith(f"{path}: ") else text
        raise HopeError(f"{label}: {why}") from None
    if data is None:
        raise HopeError(f"{label}: cannot read {kind} (no such file)")
    return data


def _label_of(fileobj_or_path: Any, label: str | None) -> str:
    if label is not None:
        return label
    if isinstance(fileobj_or_path, (str, Path)):
        return Path(fileobj_or_path).name
    return str(getattr(fileobj_or_path, "name", "<pickle>"))


def _run_load(unpickler: Any, label: str) -> Any:
    try:
        return unpickler.load()
    except _Refused as e:
        raise HopeError(f"{label}: {' '.join(str(e).split())}") from None
    except HopeError as e:
        if "\n" in str(e) or "\r" in str(e):
            raise HopeError(" ".join(str(e).split())) from None
        raise
    except MemoryError:
        raise HopeError(f"{label}: pickle needs more memory than this machine has free") from None
    except Exception as e:  # noqa: BLE001 - a damaged foreign file can fail in any way; each is a clean error
        raise HopeError(f"{label}: not a readable pickle ({_one_line(e)})") from None


def restricted_load(
    fileobj_or_path: Any,
    allowed: dict[str, set[str]] | None,
    *,
    encoding: str = "latin1",
    label: str | None = None,
) -> Any:
    """Unpickle admitting only `allowed` classes (None means NUMPY_ARRAY_ONLY)."""
    allowed = NUMPY_ARRAY_ONLY if allowed is None else allowed
    label = _label_of(fileobj_or_path, label)
    if isinstance(fileobj_or_path, (str, Path)):
        data = _read_file(fileobj_or_path, label, "pickle")
        return _run_load(_RestrictedUnpickler(io.BytesIO(data), allowed, label, encoding, file_bytes=len(data)), label)
    return _run_load(_RestrictedUnpickler(fileobj_or_path, allowed, label, encoding), label)


def load_numpy_array(path: str | Path, *, label: str | None = None) -> np.ndarray:
    """A pickle that must hold exactly one numeric numpy array."""
    label = _label_of(path, label)
    obj = restricted_load(path, NUMPY_ARRAY_ONLY, label=label)
    if type(obj) is not np.ndarray:
        raise HopeError(f"{label}: pickle holds {type(obj).__name__}, expected a numpy array")
    return obj

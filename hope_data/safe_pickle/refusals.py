"""The defect a loader raises while it reads a file (`_Refused`), the value checks that raise it and the short
descriptions its one-line messages use."""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from hope_data.errors import HopeError
from hope_data.safe_pickle.limits import MAX_NDIM

_NUMERIC_KINDS = frozenset("biufc")


class _Refused(HopeError):
    """A defect found while unpickling; `_run_load` prefixes the file's label."""


def _numeric_array(value: Any, what: str) -> np.ndarray:
    if type(value) is not np.ndarray or value.dtype.kind not in _NUMERIC_KINDS:
        raise _Refused(f"{what} is a {type(value).__name__}, expected a numeric array")
    return value


def _shape_of(shape: Any, what: str) -> tuple[int, ...]:
    if isinstance(shape, list):
        shape = tuple(shape)
    if (type(shape) is not tuple or len(shape) > MAX_NDIM
            or not all(type(n) in (int, np.int64, np.int32) and n >= 0 for n in shape)):
        raise _Refused(f"{what} is {_short(shape)}, expected a shape (a tuple of sizes >= 0)")
    return tuple(int(n) for n in shape)


def _reshaped(arr: np.ndarray, shape: Any, order: Any, what: str) -> np.ndarray:
    shape = _shape_of(shape, what)
    if math.prod(shape) != arr.size or order not in ("C", "F"):
        raise _Refused(f"{what} {shape} (order {_short(order)}) does not fit {arr.size} values")
    return arr.reshape(shape, order=order)


def _printable(text: str) -> str:
    """A name from the file as it can stand in a one-line message (repr when it holds odd characters)."""
    return text if text.isprintable() and len(text) <= 200 else _short(text)


def _short(obj: Any) -> str:
    text = repr(obj)
    return text if len(text) <= 60 else text[:57] + "..."


def _describe(obj: Any) -> str:
    if isinstance(obj, type):
        return f"class {obj.__module__}.{obj.__qualname__}"
    return f"a {type(obj).__name__}"


def _one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0] if text else ''}"[:200]

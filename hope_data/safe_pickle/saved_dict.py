"""`load_saved_dict`: an `np.save`d dict of numeric arrays, numbers and text (ARCTIC's raw_seqs), read without
running its pickle."""
from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np

from hope_data.errors import HopeError
from hope_data.safe_pickle.allow_lists import _REDUCERS, SAVED_DICT_ALLOWED
from hope_data.safe_pickle.loading import _label_of, _read_file, _run_load
from hope_data.safe_pickle.refusals import _one_line
from hope_data.safe_pickle.unpickler import _RestrictedUnpickler

_SAVED_DICT_SUBSTITUTES = {**_REDUCERS, ("numpy", "dtype"): "_dtype_or_object"}


def _numeric_only(obj: Any, label: str, depth: int = 0, where: str = "") -> Any:
    """The leaf rule of load_saved_dict: dicts (up to 3 deep) whose leaves are numeric or bool arrays,
    Python numbers (-> 0-d arrays), or text: a str, or a list/tuple of str (ARCTIC's
    `ego_markers.label` holds marker names). A (nested) list/tuple of numbers becomes a numeric array.
    Nothing else; `where` is the dotted key path, for the message."""
    field = f" field '{where}'" if where else ""
    if isinstance(obj, dict) and depth < 3:
        return {str(k): _numeric_only(v, label, depth + 1, f"{where}.{k}" if where else str(k))
                for k, v in obj.items()}
    if isinstance(obj, np.ndarray) and obj.dtype.kind in "biuf":
        return obj
    if isinstance(obj, (int, float)) and not isinstance(obj, bool):
        return np.asarray(obj)
    if isinstance(obj, str):
        return obj
    if isinstance(obj, np.ndarray) and obj.dtype.kind in "UO" and all(isinstance(x, str) for x in obj.flat):
        return obj.tolist()  # names as a numpy text (or object-of-str) array, should the unpickler admit one
    if isinstance(obj, (list, tuple)) and all(isinstance(x, str) for x in obj):
        return list(obj)
    if isinstance(obj, (list, tuple)) and obj:
        try:  # (nested) lists of numbers; the unpickler has admitted nothing but builtins in them
            arr = np.asarray(obj)
        except ValueError:  # ragged
            arr = None
        if arr is not None and arr.dtype.kind in "biuf":
            return arr
    kind = type(obj).__name__ if not isinstance(obj, (list, tuple)) else \
        f"{type(obj).__name__} of {', '.join(sorted({type(x).__name__ for x in obj})) or 'nothing'}"
    raise HopeError(f"{label}:{field} holds a {kind}, expected numeric arrays, numbers or text")


def load_saved_dict(path: str | Path, *, label: str | None = None) -> dict:
    """`np.save` of a dict (nested up to 3 deep) of numeric arrays, numbers and text, without running its pickle.

    Any class but numpy's array reconstruction is refused; so is any leaf that is not a numeric
    (or bool) array, a Python int/float (those become 0-d arrays), a str or a list/tuple of str
    (see `_numeric_only`). Keys become str.
    """
    from numpy.lib import format as npformat

    label = _label_of(path, label)
    path = Path(path)
    if not path.exists():
        raise HopeError(f"{label}: file is missing")
    with io.BytesIO(_read_file(path, label, "saved dict")) as fh:
        try:
            version = npformat.read_magic(fh)
            header = npformat.read_array_header_1_0 if version == (1, 0) else npformat.read_array_header_2_0
            shape, _, dtype = header(fh)
        except Exception as e:  # noqa: BLE001 - numpy's header parser raises ValueError, TokenError, SyntaxError...
            raise HopeError(f"{label}: not a .npy file ({_one_line(e)})") from None
        if not dtype.hasobject or shape != ():
            raise HopeError(f"{label}: holds a {dtype} array of shape {shape}, expected a saved dict")
        unpickler = _RestrictedUnpickler(fh, SAVED_DICT_ALLOWED, label, "latin1", _SAVED_DICT_SUBSTITUTES,
                                         file_bytes=len(fh.getbuffer()))
        obj = _run_load(unpickler, label)
    if isinstance(obj, np.ndarray) and obj.shape == ():
        obj = obj.item()
    if not isinstance(obj, dict):
        raise HopeError(f"{label}: holds {type(obj).__name__}, expected a dict")
    return _numeric_only(obj, label)

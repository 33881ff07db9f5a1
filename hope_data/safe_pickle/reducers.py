"""What REDUCE may call in place of the numpy, codecs, builtins, copyreg and collections names a pickle gives:
each checks its arguments and bounds its allocation before it makes anything."""
from __future__ import annotations

import math
from collections import OrderedDict
from typing import Any

import numpy as np

from hope_data.safe_pickle.refusals import _NUMERIC_KINDS, _describe, _Refused, _shape_of, _short


class _Reducers:
    """Mixin of `_RestrictedUnpickler` (it supplies `_charge`, `_new` and `_pending`): the reconstructions that
    `allow_lists._REDUCERS` names."""

    # -- what REDUCE may call
    def _dtype(self, code: Any, align: Any = False, copy: Any = True, *, objects: bool = False) -> np.dtype:
        if not isinstance(code, str) or len(code) > 8:
            raise _Refused(f"pickle asks for dtype {_short(code)}, expected a numeric dtype")
        try:
            dtype = np.dtype(code)
        except TypeError:
            raise _Refused(f"pickle asks for dtype {_short(code)}, expected a numeric dtype") from None
        if not (dtype.kind in _NUMERIC_KINDS or (objects and dtype.kind == "O")) or dtype.fields or dtype.subdtype:
            raise _Refused(f"pickle holds an array of dtype {dtype}, expected a numeric dtype")
        fresh = np.dtype(code, False, True)  # a copy: BUILD must never touch numpy's shared dtype objects
        self._pending[id(fresh)] = (fresh, self._build_dtype)
        return fresh

    def _dtype_or_object(self, code: Any, align: Any = False, copy: Any = True) -> np.dtype:
        return self._dtype(code, align, copy, objects=True)

    def _build_dtype(self, dtype: np.dtype, state: Any) -> None:
        ok = (type(state) is tuple and len(state) in (8, 9) and state[0] in (3, 4)
              and state[1] in ("<", ">", "=", "|") and state[2:5] == (None, None, None)
              and (len(state) == 8 or state[8] is None))
        if not ok or (dtype.itemsize > 1 and dtype.kind != "O" and state[1] == "|"):
            raise _Refused(f"pickle gives dtype {dtype} the state {_short(state)}, expected a byte order only")
        dtype.__setstate__((3, state[1], None, None, None, -1, -1, dtype.flags))

    def _reconstruct(self, cls: Any, shape: Any = None, typecode: Any = None) -> np.ndarray:
        if cls is not np.ndarray:
            raise _Refused(f"pickle reconstructs {_describe(cls)}, expected numpy.ndarray")
        arr = np.ndarray.__new__(np.ndarray, (0,), np.uint8)  # the declared shape is not allocated
        self._pending[id(arr)] = (arr, self._build_ndarray)
        return arr

    def _raw_bytes(self, raw: Any, what: str) -> bytes:
        if isinstance(raw, str):  # Python-2 pickles read with latin1 carry bytes as str
            raw = raw.encode("latin1")
        if not isinstance(raw, (bytes, bytearray)):
            raise _Refused(f"{what} holds {_describe(raw)}, expected bytes")
        return raw

    def _build_ndarray(self, arr: np.ndarray, state: Any) -> None:
        if type(state) is tuple and len(state) == 5 and state[0] == 1:
            state = state[1:]
        if type(state) is not tuple or len(state) != 4:
            raise _Refused(f"pickle gives an array the state {_short(state)}")
        shape, dtype, fortran, raw = state
        shape = _shape_of(shape, "array shape")
        if not isinstance(dtype, np.dtype) or id(dtype) in self._pending:
            raise _Refused(f"array of shape {shape} has dtype {_short(dtype)}, expected a finished numpy dtype")
        if type(fortran) not in (bool, int):
            raise _Refused(f"array of shape {shape} has order flag {_short(fortran)}")
        if dtype.kind == "O":  # only the 0-d holder of an np.save'd dict (its dtype handler admits 'O')
            if shape != () or type(raw) is not list or len(raw) != 1:
                raise _Refused(f"pickle holds an object array of shape {shape}, expected a 0-d holder")
            arr.__setstate__((shape, dtype, False, raw))
            return
        nbytes = math.prod(shape) * dtype.itemsize
        self._charge(nbytes, f"an array of shape {shape} {dtype}")
        raw = self._raw_bytes(raw, f"array of shape {shape}")
        if len(raw) != nbytes:
            raise _Refused(f"array of shape {shape} {dtype} needs {nbytes} bytes, the pickle holds {len(raw)}")
        arr.__setstate__((shape, dtype, bool(fortran), raw))

    def _numeric_dtype(self, dtype: Any) -> bool:
        return isinstance(dtype, np.dtype) and dtype.kind in _NUMERIC_KINDS and id(dtype) not in self._pending

    def _frombuffer(self, buf: Any, dtype: Any, shape: Any, order: Any) -> np.ndarray:
        shape = _shape_of(shape, "array shape")
        if not self._numeric_dtype(dtype) or order not in ("C", "F"):
            raise _Refused(f"array of shape {shape} has dtype {_short(dtype)} and order {_short(order)}")
        nbytes = math.prod(shape) * dtype.itemsize
        self._charge(nbytes, f"an array of shape {shape} {dtype}")
        buf = self._raw_bytes(buf, f"array of shape {shape}")
        if len(buf) != nbytes:
            raise _Refused(f"array of shape {shape} {dtype} needs {nbytes} bytes, the pickle holds {len(buf)}")
        return np.frombuffer(buf, dtype=dtype).reshape(shape, order=order)

    def _scalar(self, dtype: Any, data: Any = None) -> Any:
        if not self._numeric_dtype(dtype):
            raise _Refused(f"pickle holds a scalar of dtype {_short(dtype)}, expected a numeric dtype")
        data = self._raw_bytes(data, f"scalar {dtype}")
        if len(data) != dtype.itemsize:
            raise _Refused(f"scalar {dtype} needs {dtype.itemsize} bytes, the pickle holds {len(data)}")
        return np.frombuffer(data, dtype=dtype, count=1)[0]

    def _encode(self, text: Any, encoding: Any = "utf-8") -> bytes:
        # only the text->bytes use that Python-3 protocol-2 pickles make of _codecs.encode
        if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
            raise _Refused(f"pickle asks for _codecs.encode with encoding {_short(encoding)}, which is not allowed")
        # every call makes new bytes, however often the pickle's memo hands it the same text: charge each
        self._charge(len(text), f"bytes of {len(text)} characters from _codecs.encode")
        return text.encode("latin1")

    def _bytes(self, *args: Any) -> bytes:
        if args:
            raise _Refused("pickle calls builtins.bytes with arguments, which is not allowed")
        return b""

    def _reconstructor(self, cls: Any, base: Any, state: Any = None) -> Any:
        # copyreg._reconstructor would call base.__new__/__init__ with file data; allow only object.
        if base is not object or state is not None:
            raise _Refused(f"pickle asks for copyreg._reconstructor with base {_short(base)}, which is not allowed")
        return self._new(cls, ())

    def _ordered_dict(self, *args: Any) -> OrderedDict:
        if args:
            raise _Refused("pickle calls collections.OrderedDict with arguments, which is not allowed")
        return OrderedDict()

"""Stand-ins for the chumpy objects of MANO files: each rebuilds its numpy array; chumpy is never imported."""
from __future__ import annotations

from typing import Any

import numpy as np

from hope_data.safe_pickle.refusals import _numeric_array, _Refused, _reshaped

_BUSY = object()


class ChumpyStub:
    """Stand-in for a pickled chumpy object; `.value()` rebuilds its numpy array.

    `charge(nbytes, what)`, set by the unpickler, is called before each array a stub computes is
    allocated (400 Selects sharing one index array each allocate their own result)."""

    chumpy_name = "chumpy.ch.Ch"
    charge = None

    def _account(self, nbytes: int, what: str) -> None:
        if self.charge is not None:
            self.charge(int(nbytes), f"{self.chumpy_name} {what}")

    def __setstate__(self, state: Any) -> None:
        self.state = state if isinstance(state, dict) else {"x": state}
        self._value = None

    def value(self) -> np.ndarray:
        current = getattr(self, "_value", None)
        if current is _BUSY:
            raise _Refused(f"{self.chumpy_name} refers to itself")
        if current is None:
            if not hasattr(self, "state"):
                raise _Refused(f"{self.chumpy_name} is used before its state is set")
            self._value = _BUSY
            try:
                self._value = self._compute()
            finally:
                if self._value is _BUSY:
                    self._value = None
        return self._value

    def _compute(self) -> np.ndarray:
        return _numeric_array(self.state.get("x"), f"{self.chumpy_name} 'x'")


class ChumpySelectStub(ChumpyStub):
    """chumpy.reordering.Select: `a.r.ravel()[idxs]` reshaped to `preferred_shape`."""

    chumpy_name = "chumpy.reordering.Select"

    def _compute(self) -> np.ndarray:
        a = _numeric_array(chumpy_value(self.state.get("a")), f"{self.chumpy_name} 'a'")
        if not a.flags.c_contiguous:
            self._account(a.nbytes, "copying its array")
        a = a.ravel()
        idxs = _numeric_array(self.state.get("idxs"), f"{self.chumpy_name} 'idxs'")
        if idxs.dtype.kind not in "iu" or idxs.ndim != 1:
            raise _Refused(f"{self.chumpy_name} 'idxs' is {idxs.dtype} {idxs.shape}, expected 1-d integers")
        if idxs.size and (idxs.min() < 0 or idxs.max() >= a.size):
            raise _Refused(f"{self.chumpy_name} 'idxs' reaches outside its {a.size} values")
        self._account(idxs.size * a.itemsize, f"selecting {idxs.size} values")
        out = a[idxs]
        shape = self.state.get("preferred_shape")
        return out if shape is None else _reshaped(out, shape, "C", f"{self.chumpy_name} 'preferred_shape'")


class ChumpyReshapeStub(ChumpyStub):
    """chumpy.reordering.Reshape: `a.r.reshape(newshape, order)`."""

    chumpy_name = "chumpy.reordering.Reshape"

    def _compute(self) -> np.ndarray:
        a = _numeric_array(chumpy_value(self.state.get("a")), f"{self.chumpy_name} 'a'")
        self._account(a.nbytes, "reshaping its array (a copy when the order differs)")
        return _reshaped(a, self.state.get("newshape"), self.state.get("order", "C"), f"{self.chumpy_name} 'newshape'")


def chumpy_value(obj: Any) -> Any:
    """The numpy value of a chumpy stub (or the object itself if it is not one)."""
    return obj.value() if isinstance(obj, ChumpyStub) else obj


_CHUMPY_TYPES = (ChumpyStub, ChumpySelectStub, ChumpyReshapeStub)

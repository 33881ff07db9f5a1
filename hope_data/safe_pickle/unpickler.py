"""`_RestrictedUnpickler`: the restricted machine with what REDUCE may call and the BUILD of each admitted class
(arrays through their placeholders, chumpy stubs, scipy sparse matrices, joblib array records)."""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from hope_data.safe_pickle.chumpy_stubs import _CHUMPY_TYPES, ChumpyStub
from hope_data.safe_pickle.opcodes import _JoblibArrayRecord, _OpcodeMachine
from hope_data.safe_pickle.reducers import _Reducers
from hope_data.safe_pickle.refusals import _numeric_array, _Refused, _shape_of, _short
from hope_data.safe_pickle.torch_tensors import _TorchReducers


class _RestrictedUnpickler(_Reducers, _TorchReducers, _OpcodeMachine):
    """The unpickler every loader runs (see the package's docstring for what it admits)."""

    def _builder(self, cls: Any) -> Any:
        if cls is _JoblibArrayRecord and self._joblib:
            return self._build_joblib_array
        if any(cls is t for t in _CHUMPY_TYPES):
            return self._build_chumpy
        if isinstance(cls, type) and cls.__module__.startswith("scipy.sparse") and cls.__name__ in ("csc_matrix",
                                                                                                     "csr_matrix"):
            return self._build_sparse
        return None

    # -- BUILD of the admitted classes
    def _build_chumpy(self, stub: ChumpyStub, state: Any) -> None:
        stub.__setstate__(state)
        stub.charge = self._charge
        try:
            stub.value()  # validated now, while the file's name is known, and charged against the limit
        finally:
            stub.charge = None  # computed and cached: a later value() allocates nothing

    def _build_sparse(self, matrix: Any, state: Any) -> None:
        import scipy.sparse as sp

        kind = type(matrix).__name__
        if type(state) is not dict:
            raise _Refused(f"{kind} has state {_short(state)}, expected a dict")
        shape = _shape_of(state.get("_shape", state.get("shape")), f"{kind} shape")
        if len(shape) != 2:
            raise _Refused(f"{kind} has shape {shape}, expected 2 dimensions")
        parts = {}
        for key in ("data", "indices", "indptr"):
            parts[key] = _numeric_array(state.get(key), f"{kind} '{key}'")
        if parts["indices"].dtype.kind not in "iu" or parts["indptr"].dtype.kind not in "iu":
            raise _Refused(f"{kind} 'indices'/'indptr' are not integers")
        dense = math.prod(shape) * parts["data"].dtype.itemsize
        if dense > self._limit:  # readers densify J_regressor: bound that too
            raise _Refused(f"{kind} of shape {shape} is {dense / 2**20:.0f} MiB dense, more than this file may "
                           f"allocate ({self._limit / 2**20:.0f} MiB)")
        try:
            built = getattr(sp, kind)((parts["data"], parts["indices"], parts["indptr"]), shape=shape)
            built.check_format(full_check=True)
        except (ValueError, TypeError, IndexError) as e:
            raise _Refused(f"{kind} of shape {shape} is inconsistent ({e})") from None
        matrix.__dict__.update(built.__dict__)

    def _build_joblib_array(self, record: _JoblibArrayRecord, state: Any) -> np.ndarray:
        if type(state) is not dict:
            raise _Refused("joblib array record has no dict state")
        dtype, order = state.get("dtype"), state.get("order", "C")
        if not self._numeric_dtype(dtype):
            raise _Refused(f"joblib array record has dtype {_short(dtype)}, expected a numeric dtype")
        shape = _shape_of(state.get("shape"), "joblib array record 'shape'")
        if state.get("subclass") not in (np.ndarray, np.memmap) or order not in ("C", "F"):
            raise _Refused(f"joblib array record has subclass {_short(state.get('subclass'))} / order {_short(order)}")
        if state.get("numpy_array_alignment_bytes") is not None:
            pad = self.read(1)
            if len(pad) != 1:
                raise _Refused("joblib file ends inside an array")
            self.read(pad[0])
        count = math.prod(shape)
        nbytes = count * dtype.itemsize
        self._charge(nbytes, f"an array of shape {shape} {dtype}")
        data = self.read(nbytes)
        if len(data) != nbytes:
            raise _Refused(f"joblib file ends inside an array of shape {shape}")
        arr = np.frombuffer(data, dtype=dtype, count=count).copy()
        arr = arr.reshape(shape[::-1]).T if order == "F" else arr.reshape(shape)
        return arr.astype(dtype.newbyteorder("="), copy=False)

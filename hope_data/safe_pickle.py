"""Restricted unpickling: load pickles we did not write without running their code.

Every pickle runs on `_RestrictedUnpickler`, a subclass of Python's own pickle machine (the
pure-Python one, the only one whose opcodes can be overridden) in which:
- a global resolves only if it is in the caller's allow-list (`module -> {names}`) *and* this module
  has a safe meaning for it; anything else raises HopeError naming the file and `module.name`;
- REDUCE calls only this module's own reconstruction functions, never the named callable itself;
  NEWOBJ/INST/OBJ make only empty placeholders of the few admitted classes;
- BUILD fills only a placeholder this unpickler made for that purpose, once, from a validated state:
  arrays from (dtype, shape, bytes), dtypes from a fresh copy and a byte order, sparse matrices from
  (data, indices, indptr, shape). BUILD on a class, a function or a finished object is refused, so
  a file cannot patch attributes of any class for the process;
- SETITEM/APPEND/ADDITEMS act only on plain dicts, lists and sets;
- what the pickle returns may hold only plain containers, numbers, strings, numeric numpy arrays,
  scalars and dtypes, and the admitted reconstructions (sparse matrices, chumpy stubs, tensors);
- allocation is bounded before it happens: arrays (declared shape x itemsize), the dense size of a
  sparse matrix, torch storages and decompressed streams each stay within `allocation_limit(size
  of the file)` = max(MIN_ALLOCATION_BYTES, ALLOCATION_PER_FILE_BYTE x file size).

Allow-lists:
- `NUMPY_ARRAY_ONLY`: numpy arrays and numpy scalars inside plain containers (dict/list/tuple/...).
- `MANO_ALLOWED`: that, plus scipy.sparse csc/csr matrices (old module paths such as
  `scipy.sparse.csc` are read as `scipy.sparse`) and the chumpy classes found in MANO files
  (`chumpy.ch.Ch`, `chumpy.reordering.Select`, `chumpy.reordering.Reshape`), rebuilt as plain
  numpy arrays by local stub classes, so chumpy is never imported.

`restricted_joblib_load` reads joblib dumps (HaWoR results): joblib writes each array as a
`joblib.numpy_pickle.NumpyArrayWrapper` record followed by the raw array bytes in the stream.
Supported: uncompressed, zlib, gzip, bz2, xz and lzma files; lz4 and the pre-0.10 multi-file
format are refused. joblib itself is not needed. With `allow_torch_tensors=True` it also admits
plain torch tensors (`TORCH_TENSOR_NAMES`): each storage record (torch's legacy format) is checked
here first (declared sizes against the bytes present), then rebuilt by `torch.load(weights_only=True)`.

`load_saved_dict` reads an `np.save`d dict (a 0-d object array wrapping a dict of numeric arrays and
marker-name strings, ARCTIC's raw_seqs): the object dtype is admitted for that holder only, the
contents are checked after (numeric arrays, numbers, str, lists of str).

`load_plain_npz` reads an npz of plain arrays (`allow_pickle=False`) into a dict, after checking
the declared sizes of its zip members and array headers against the limit.
"""

from __future__ import annotations

import _compat_pickle
import bz2
import io
import lzma
import math
import os
import pickle
import struct
import types
import zipfile
import zlib
from collections import OrderedDict
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from hope_data.errors import HopeError

_NUMERIC_KINDS = frozenset("biufc")

# A pickle may allocate at most max(MIN_ALLOCATION_BYTES, ALLOCATION_PER_FILE_BYTE x its file size)
# in arrays (and, separately, in its decompressed stream): legit files hold their arrays' bytes
# (1:1, or a few times that when compressed); a bomb declares far more than it holds.
MIN_ALLOCATION_BYTES = 256 * 2**20
ALLOCATION_PER_FILE_BYTE = 64
MAX_NDIM = 32
MAX_PICKLE_BYTES = 2 << 30    # a pickle, joblib or npz file larger than this is refused unread
LIST_ITEM_BYTES = 8           # what np.asarray makes of one number of a (nested) list: a float64


def allocation_limit(file_bytes: int) -> int:
    """Bytes a pickle (or npz) of `file_bytes` bytes may allocate."""
    return max(MIN_ALLOCATION_BYTES, ALLOCATION_PER_FILE_BYTE * int(file_bytes))


_NUMPY_NAMES = {
    "numpy": {"ndarray", "dtype"},
    "numpy.core.multiarray": {"_reconstruct", "scalar"},
    "numpy._core.multiarray": {"_reconstruct", "scalar"},
    "numpy.core.numeric": {"_frombuffer"},
    "numpy._core.numeric": {"_frombuffer"},
    # protocol <= 2 pickles written by Python 3 carry bytes as _codecs.encode(str, 'latin1')
    "_codecs": {"encode"},
    "builtins": {"bytes"},  # protocol-2 pickles of empty bytes: bytes()
}

NUMPY_ARRAY_ONLY: dict[str, set[str]] = {k: set(v) for k, v in _NUMPY_NAMES.items()}

_SPARSE_MODULES = (
    "scipy.sparse",
    "scipy.sparse.csc",
    "scipy.sparse._csc",
    "scipy.sparse.csr",
    "scipy.sparse._csr",
    "scipy.sparse.compressed",
    "scipy.sparse._compressed",
)

MANO_ALLOWED: dict[str, set[str]] = {
    **{k: set(v) for k, v in _NUMPY_NAMES.items()},
    **{m: {"csc_matrix", "csr_matrix"} for m in _SPARSE_MODULES},
    "chumpy.ch": {"Ch"},
    "chumpy.reordering": {"Select", "Reshape"},
    "copyreg": {"_reconstructor"},
    "builtins": {"object", "bytes"},
}


class _Refused(HopeError):
    """A defect found while unpickling; `_run_load` prefixes the file's label."""


# ---------------------------------------------------------------- chumpy stand-ins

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


# ---------------------------------------------------------------- the unpickler

class _JoblibArrayRecord:
    """Placeholder for a joblib NumpyArrayWrapper until its raw bytes are read."""


class _TorchStorageType:
    """An inert stand-in for `torch.<X>Storage` while checking a storage record."""

    def __init__(self, name: str, itemsize: int):
        self.name, self.itemsize = name, itemsize


# (module, name) -> the method of _RestrictedUnpickler that REDUCE calls in its place
_REDUCERS: dict[tuple[str, str], str] = {
    **{(m, "_reconstruct"): "_reconstruct" for m in ("numpy.core.multiarray", "numpy._core.multiarray")},
    **{(m, "scalar"): "_scalar" for m in ("numpy.core.multiarray", "numpy._core.multiarray")},
    **{(m, "_frombuffer"): "_frombuffer" for m in ("numpy.core.numeric", "numpy._core.numeric")},
    ("numpy", "dtype"): "_dtype",
    ("_codecs", "encode"): "_encode",
    ("builtins", "bytes"): "_bytes",
    ("copyreg", "_reconstructor"): "_reconstructor",
    ("torch._utils", "_rebuild_tensor_v2"): "_rebuild_tensor",
    ("torch.storage", "_load_from_bytes"): "_torch_storage",
    ("collections", "OrderedDict"): "_ordered_dict",
}


def _inert_class(module: str, name: str) -> Any:
    """Classes a pickle may name: only ever an argument, or a placeholder that NEWOBJ makes and BUILD fills
    (see `_RestrictedUnpickler._builder`); never called."""
    if (module, name) == ("numpy", "ndarray"):
        return np.ndarray
    if (module, name) == ("numpy", "memmap"):  # joblib's record names the dumped subclass; never called
        return np.memmap
    if (module, name) == ("builtins", "object"):
        return object
    if (module, name) == ("joblib.numpy_pickle", "NumpyArrayWrapper"):
        return _JoblibArrayRecord
    if module == "chumpy.ch" and name == "Ch":
        return ChumpyStub
    if module == "chumpy.reordering" and name in ("Select", "Reshape"):
        return ChumpySelectStub if name == "Select" else ChumpyReshapeStub
    if module in _SPARSE_MODULES and name in ("csc_matrix", "csr_matrix"):
        import scipy.sparse as sp

        return getattr(sp, name)
    return None


def _py2_name(module: str, name: str) -> tuple[str, str]:
    # what pickle's default find_class does with fix_imports for Python-2 names
    if (module, name) in _compat_pickle.NAME_MAPPING:
        return _compat_pickle.NAME_MAPPING[(module, name)]
    return _compat_pickle.IMPORT_MAPPING.get(module, module), name


def _describe(obj: Any) -> str:
    if isinstance(obj, type):
        return f"class {obj.__module__}.{obj.__qualname__}"
    return f"a {type(obj).__name__}"


class _RestrictedUnpickler(pickle._Unpickler):  # type: ignore[name-defined]
    dispatch = pickle._Unpickler.dispatch.copy()  # type: ignore[attr-defined]

    def __init__(self, file: BinaryIO, allowed: dict[str, set[str]], label: str, encoding: str = "latin1",
                 substitutes: dict[tuple[str, str], str] | None = None, *, file_bytes: int | None = None,
                 joblib: bool = False, torch_tensors: bool = False):
        data = file.read(MAX_PICKLE_BYTES + 1)  # the whole stream in memory: reads stay bounded by the file
        if not isinstance(data, (bytes, bytearray)):
            raise _Refused("is not a binary file")
        if len(data) > MAX_PICKLE_BYTES:
            raise _Refused(f"is larger than {MAX_PICKLE_BYTES >> 20} MiB; not read")
        self.stream = io.BytesIO(data)
        super().__init__(self.stream, encoding=encoding)
        self._allowed = allowed
        self._label = label
        self._reducers = _REDUCERS if substitutes is None else substitutes
        self._reducer_names = set(self._reducers.values())
        self._joblib = joblib
        self._torch = torch_tensors
        self._limit = allocation_limit(len(data) if file_bytes is None else file_bytes)
        self._allocated = 0
        self._pending: dict[int, tuple[Any, Any]] = {}  # id -> (placeholder, its BUILD method)
        self._storages: dict[int, Any] = {}  # id -> storage (held, so the id stays its own)

    # -- names
    def find_class(self, module: str, name: str) -> Any:
        module, name = _py2_name(module, name)
        if name in self._allowed.get(module, ()):
            if (module, name) in self._reducers:
                return getattr(self, self._reducers[(module, name)])
            cls = _inert_class(module, name)
            if cls is not None and (cls is not _JoblibArrayRecord or self._joblib):
                return cls
        raise HopeError(f"{self._label}: pickle asks for class {_printable(f'{module}.{name}')}, which is not allowed")

    # -- allocation
    def _charge(self, nbytes: int, what: str) -> None:
        self._allocated += nbytes
        if self._allocated > self._limit:
            raise _Refused(f"pickle asks for {what} ({nbytes / 2**20:.1f} MiB), more than this file may "
                           f"allocate ({self._limit / 2**20:.0f} MiB in all)")

    # -- opcodes that call, construct or mutate
    def load_reduce(self) -> None:
        args = self.stack.pop()
        func = self.stack[-1]
        if not (type(func) is types.MethodType and func.__self__ is self and func.__name__ in self._reducer_names):
            raise _Refused(f"pickle calls {_describe(func)}, which is not allowed")
        if type(args) is not tuple:
            raise _Refused("pickle calls a function with arguments that are not a tuple")
        self.stack[-1] = func(*args)

    dispatch[pickle.REDUCE[0]] = load_reduce

    def _new(self, cls: Any, args: Any, kwargs: Any = None) -> Any:
        build = self._builder(cls)
        if build is None:
            raise _Refused(f"pickle makes an instance of {_describe(cls)}, which is not allowed")
        if args or kwargs:
            raise _Refused(f"pickle passes arguments to {_describe(cls)}, which takes none")
        obj = object.__new__(cls)
        self._pending[id(obj)] = (obj, build)
        return obj

    def _builder(self, cls: Any) -> Any:
        if cls is _JoblibArrayRecord and self._joblib:
            return self._build_joblib_array
        if any(cls is t for t in _CHUMPY_TYPES):
            return self._build_chumpy
        if isinstance(cls, type) and cls.__module__.startswith("scipy.sparse") and cls.__name__ in ("csc_matrix",
                                                                                                     "csr_matrix"):
            return self._build_sparse
        return None

    def load_newobj(self) -> None:
        args = self.stack.pop()
        cls = self.stack.pop()
        self.append(self._new(cls, args))

    dispatch[pickle.NEWOBJ[0]] = load_newobj

    def load_newobj_ex(self) -> None:
        kwargs = self.stack.pop()
        args = self.stack.pop()
        cls = self.stack.pop()
        self.append(self._new(cls, args, kwargs))

    dispatch[pickle.NEWOBJ_EX[0]] = load_newobj_ex

    def _instantiate(self, klass: Any, args: Any) -> None:  # INST and OBJ
        self.append(self._new(klass, args))

    def load_build(self) -> None:
        state = self.stack.pop()
        inst = self.stack[-1]
        entry = self._pending.pop(id(inst), None)
        if entry is None or entry[0] is not inst:
            raise _Refused(f"pickle sets the state of {_describe(inst)}, which is not allowed")
        result = entry[1](inst, state)
        if result is not None:
            self.stack[-1] = result

    dispatch[pickle.BUILD[0]] = load_build

    def _container(self, kind: type) -> Any:
        target = self.stack[-1]
        if not isinstance(target, kind) or (kind is dict and type(target) not in (dict, OrderedDict)):
            raise _Refused(f"pickle adds items to {_describe(target)}, which is not allowed")
        return target

    def load_setitem(self) -> None:
        value = self.stack.pop()
        key = self.stack.pop()
        self._container(dict)[key] = value

    dispatch[pickle.SETITEM[0]] = load_setitem

    def load_setitems(self) -> None:
        items = self.pop_mark()
        target = self._container(dict)
        for i in range(0, len(items), 2):
            target[items[i]] = items[i + 1]

    dispatch[pickle.SETITEMS[0]] = load_setitems

    def load_append(self) -> None:
        value = self.stack.pop()
        self._container(list).append(value)

    dispatch[pickle.APPEND[0]] = load_append

    def load_appends(self) -> None:
        items = self.pop_mark()
        self._container(list).extend(items)

    dispatch[pickle.APPENDS[0]] = load_appends

    def load_additems(self) -> None:
        items = self.pop_mark()
        self._container(set).update(items)

    dispatch[pickle.ADDITEMS[0]] = load_additems

    def load_bytearray8(self) -> None:
        # pickle's own version allocates the declared length before reading: read first, then copy
        (size,) = struct.unpack("<Q", self.read(8))
        if size > self._limit:
            raise _Refused(f"pickle declares a bytearray of {size} bytes, more than this file may allocate")
        self._charge(size, f"a bytearray of {size} bytes")
        data = self.read(size)
        if len(data) != size:
            raise _Refused(f"pickle declares a bytearray of {size} bytes and holds {len(data)}")
        self.append(bytearray(data))

    dispatch[pickle.BYTEARRAY8[0]] = load_bytearray8

    def load(self) -> Any:
        obj = super().load()
        if self._pending:
            left = next(iter(self._pending.values()))[0]
            raise _Refused(f"pickle leaves {_describe(left)} unfinished (its state never comes)")
        lists = _check_result(obj, self._torch)
        # A list of lists may share its rows (a 200-byte pickle can make [[[...]*k]*k]*k): what np.asarray (or
        # any reader that walks it) makes of it is charged now, every shared row counted where it is used.
        if lists:
            self._charge(lists * LIST_ITEM_BYTES, f"nested lists of {lists} values (shared rows counted each "
                                                  "time they are used), as numpy arrays")
        return obj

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

    # -- torch tensors (joblib dumps of HaWoR results)
    def _torch_storage(self, data: Any) -> Any:
        import torch

        if not isinstance(data, bytes):
            raise _Refused("torch storage record is not bytes")
        self._charge(_check_torch_storage_record(data, self._label), "a torch storage")
        try:
            storage = torch.load(io.BytesIO(data), weights_only=True, map_location="cpu")
        except (RuntimeError, pickle.UnpicklingError, ValueError, EOFError) as e:
            raise _Refused(f"torch storage record cannot be read ({_one_line(e)})") from None
        if not isinstance(storage, (torch.TypedStorage, torch.UntypedStorage)):
            raise _Refused(f"torch storage record holds {_describe(storage)}")
        self._storages[id(storage)] = storage
        return storage

    def _rebuild_tensor(self, storage: Any, offset: Any, size: Any, stride: Any, requires_grad: Any = False,
                        hooks: Any = None, metadata: Any = None) -> Any:
        import torch
        from torch._utils import _rebuild_tensor_v2

        if id(storage) not in self._storages or hooks or metadata:
            raise _Refused("tensor record is not a plain storage (or carries hooks/metadata)")
        size, stride = _shape_of(size, "tensor size"), _shape_of(stride, "tensor stride")
        if type(offset) is not int or offset < 0 or len(size) != len(stride):
            raise _Refused(f"tensor record has offset {_short(offset)}, size {size}, stride {stride}")
        # torch's set_ *grows* a storage to fit size/stride; so the view must lie inside it, and no two of
        # its elements may share storage (a stride-0 or overlapping view would let a few bytes, or one
        # damaged stride, stand for other values)
        elements = storage._size() if isinstance(storage, torch.TypedStorage) else -1
        reach = 0 if 0 in size else offset + 1 + sum((n - 1) * st for n, st in zip(size, stride))
        span, overlaps = 0, False
        for st, n in sorted((st, n) for n, st in zip(size, stride) if n > 1):
            overlaps |= st <= span
            span += (n - 1) * st
        if reach > elements or overlaps:
            raise _Refused(f"tensor of size {size} (stride {stride}, offset {offset}) does not fit its storage of "
                           f"{elements} elements without overlap")
        try:
            return _rebuild_tensor_v2(storage, offset, size, stride, False, OrderedDict())
        except RuntimeError as e:
            raise _Refused(f"tensor record does not fit its storage ({_one_line(e)})") from None


def _one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0] if text else ''}"[:200]


_TORCH_ITEMSIZE = {"DoubleStorage": 8, "FloatStorage": 4, "HalfStorage": 2, "BFloat16Storage": 2,
                   "LongStorage": 8, "IntStorage": 4, "ShortStorage": 2, "CharStorage": 1, "ByteStorage": 1,
                   "BoolStorage": 1, "ComplexFloatStorage": 8, "ComplexDoubleStorage": 16}


class _TorchRecordScan(_RestrictedUnpickler):
    """Reads the pickles of torch's legacy storage format without torch: persistent ids become records."""

    def __init__(self, file: BinaryIO, label: str):
        super().__init__(file, {}, label)
        self.records: list[tuple] = []

    def find_class(self, module: str, name: str) -> Any:
        if module == "torch" and name in _TORCH_ITEMSIZE:
            return _TorchStorageType(name, _TORCH_ITEMSIZE[name])
        raise _Refused(f"torch storage record asks for class {module}.{name}, which is not allowed")

    def persistent_load(self, pid: Any) -> Any:
        if (type(pid) is not tuple or len(pid) != 6 or pid[0] != "storage" or not isinstance(pid[1], _TorchStorageType)
                or type(pid[2]) is not str or type(pid[4]) is not int or pid[4] < 0 or pid[5] is not None):
            raise _Refused(f"torch storage record has persistent id {_short(pid)}, expected a whole storage")
        self.records.append(pid)
        return None


_TORCH_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C


def _check_torch_storage_record(data: bytes, label: str) -> int:
    """Bytes a torch legacy storage record will allocate, after checking each declared size against the
    bytes the record holds (torch allocates the declared size before it reads the data)."""
    scan = _TorchRecordScan(io.BytesIO(data), label)
    try:
        magic, version, sys_info = scan.load(), scan.load(), scan.load()
        if magic != _TORCH_LEGACY_MAGIC or version != 1001 or not isinstance(sys_info, dict):
            raise _Refused("torch storage record is not torch's legacy storage format")
        if sys_info.get("little_endian") is not True:
            raise _Refused("torch storage record is big-endian, which is not supported")
        scan.load()  # the storage itself: persistent ids only
        keys = scan.load()
        declared: dict[str, tuple[int, int]] = {}
        for pid in scan.records:  # one size per key, however often the key is used
            if declared.setdefault(pid[2], (pid[4], pid[1].itemsize)) != (pid[4], pid[1].itemsize):
                raise _Refused(f"torch storage record gives storage {pid[2]!r} two sizes")
        if type(keys) is not list or sorted(declared) != sorted(keys) or len(keys) != len(declared):
            raise _Refused("torch storage record's key list does not match its storages")
        total = 0
        for key in keys:  # then, per storage in that order: int64 element count and the bytes
            numel, itemsize = declared[key]
            head = scan.stream.read(8)
            if len(head) != 8 or struct.unpack("<q", head)[0] != numel:
                raise _Refused(f"torch storage record declares {numel} elements, its data does not say so")
            nbytes = numel * itemsize
            if len(scan.stream.read(nbytes)) != nbytes:
                raise _Refused(f"torch storage record declares {nbytes} bytes and holds fewer")
            total += nbytes
        return total
    except HopeError:
        raise
    except Exception as e:  # noqa: BLE001 - any defect of a foreign record is the record's
        raise _Refused(f"torch storage record cannot be read ({_one_line(e)})") from None


_PLAIN_TYPES = (type(None), bool, int, float, complex, str, bytes, bytearray)
_CHUMPY_TYPES = (ChumpyStub, ChumpySelectStub, ChumpyReshapeStub)
_WALKED = (dict, OrderedDict, set, frozenset, np.ndarray, *_CHUMPY_TYPES)


def _check_result(obj: Any, torch_tensors: bool) -> int:
    """Refuse anything in the loaded object graph that is not data (a class, a function, a placeholder).

    Returns the values that np.asarray would make of its lists and tuples (`_list_values`)."""
    tensor = None
    if torch_tensors:
        import torch

        tensor = torch.Tensor
    seen: set[int] = set()
    todo = [obj]
    while todo:  # iterative: a deep pickle must not exhaust the interpreter's stack
        x = todo.pop()
        if id(x) in seen:
            continue
        seen.add(id(x))
        t = type(x)
        if t in _PLAIN_TYPES or isinstance(x, (np.dtype, np.number, np.bool_)) or t is tensor:
            continue
        if t in (list, tuple, set, frozenset):
            todo.extend(x)
        elif t in (dict, OrderedDict):
            todo.extend(x.keys())
            todo.extend(x.values())
        elif t is np.ndarray and (x.dtype.kind in _NUMERIC_KINDS or x.dtype.kind == "O"):
            if x.dtype.kind == "O":
                todo.extend(x.reshape(-1))
        elif t in _CHUMPY_TYPES:
            todo.extend(x.state.values())
        elif t.__module__.startswith("scipy.sparse") and t.__name__ in ("csc_matrix", "csr_matrix"):
            continue
        else:
            raise _Refused(f"pickle holds {_describe(x)}, which is not allowed")
    return _list_values(obj)


def _list_values(obj: Any) -> int:
    """How many values all (nested) lists and tuples of a loaded object expand to, a row shared k times
    counted k times: what np.asarray, or any reader that walks them, makes of them. A list reached from
    a non-list container (a dict value, a chumpy state, the top) counts once per reference. A list that
    contains itself is refused; so is nesting deeper than MAX_NDIM."""
    sizes: dict[int, int] = {}
    depth: dict[int, int] = {}
    busy: set[int] = set()
    keep = []  # the lists measured, so their ids stay theirs

    def measure(root) -> int:
        if id(root) in sizes:
            return sizes[id(root)]
        stack = [(root, False)]
        while stack:
            x, done = stack.pop()
            if done:
                total, deepest = 0, 0
                for c in x:
                    if type(c) in (list, tuple):
                        total += sizes[id(c)]
                        deepest = max(deepest, depth[id(c)])
                    else:
                        total += 1
                        if type(c) in _WALKED:
                            todo.append(c)  # a dict (or set, holder) inside a list: its lists count too
                busy.discard(id(x))
                sizes[id(x)], depth[id(x)] = total, deepest + 1
                if deepest + 1 > MAX_NDIM and total:
                    raise _Refused(f"pickle holds lists nested {deepest + 1} deep, more than {MAX_NDIM}")
                keep.append(x)
                continue
            if id(x) in sizes:
                continue
            if id(x) in busy:
                raise _Refused("pickle holds a list that contains itself")
            busy.add(id(x))
            stack.append((x, True))
            for c in x:
                if type(c) in (list, tuple) and id(c) not in sizes:
                    if id(c) in busy:
                        raise _Refused("pickle holds a list that contains itself")
                    stack.append((c, False))
        return sizes[id(root)]

    total = 0
    seen: set[int] = set()
    todo: list = [obj]
    while todo:  # the containers that are not lists: dicts, sets, object arrays, chumpy states
        x = todo.pop()
        t = type(x)
        if t in (list, tuple):
            total += measure(x)
            continue
        if id(x) in seen:
            continue
        seen.add(id(x))
        if t in (dict, OrderedDict):
            todo.extend(x.keys())
            todo.extend(x.values())
        elif t in (set, frozenset):
            todo.extend(x)
        elif t is np.ndarray and x.dtype.kind == "O":
            todo.extend(x.reshape(-1))
        elif t in _CHUMPY_TYPES:
            todo.extend(x.state.values())
    return total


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


# ---------------------------------------------------------------- np.save'd dicts

# numpy's reconstruction names only (as NUMPY_ARRAY_ONLY) but, unlike it, the object dtype, which the
# 0-d holder of an `np.save`d dict needs; what the holder wraps is checked after loading.
SAVED_DICT_ALLOWED: dict[str, set[str]] = {
    "numpy": {"ndarray", "dtype"},
    "numpy.core.multiarray": {"_reconstruct", "scalar"},
    "numpy._core.multiarray": {"_reconstruct", "scalar"},
}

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


# ---------------------------------------------------------------- joblib

JOBLIB_ALLOWED: dict[str, set[str]] = {
    **{k: set(v) for k, v in _NUMPY_NAMES.items()},
    # memmap: only as the name of the dumped array's subclass in a record; never called
    "numpy": {"ndarray", "dtype", "memmap"},
    "joblib.numpy_pickle": {"NumpyArrayWrapper"},
}

# What a plain torch tensor pickles to (torch's Tensor/storage reducers): the storage bytes are a
# torch.save archive, rebuilt by torch's own weights-only loader; backward hooks arrive as an OrderedDict.
TORCH_TENSOR_NAMES: dict[str, set[str]] = {
    "torch._utils": {"_rebuild_tensor_v2"},
    "torch.storage": {"_load_from_bytes"},
    "collections": {"OrderedDict"},
}


def _merged(*allow_lists: dict[str, set[str]]) -> dict[str, set[str]]:
    out: dict[str, set[str]] = {}
    for allowed in allow_lists:
        for module, names in allowed.items():
            out.setdefault(module, set()).update(names)
    return out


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

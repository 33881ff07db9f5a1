"""The restricted pickle machine: which names resolve, which opcodes may call, construct or mutate, and the
allocation budget of one file."""
from __future__ import annotations

import _compat_pickle
import io
import pickle
import struct
import types
from collections import OrderedDict
from typing import Any, BinaryIO

import numpy as np

from hope_data.errors import HopeError
from hope_data.safe_pickle.allow_lists import _REDUCERS, _SPARSE_MODULES
from hope_data.safe_pickle.chumpy_stubs import ChumpyReshapeStub, ChumpySelectStub, ChumpyStub
from hope_data.safe_pickle.limits import LIST_ITEM_BYTES, MAX_PICKLE_BYTES, allocation_limit
from hope_data.safe_pickle.refusals import _describe, _printable, _Refused
from hope_data.safe_pickle.result_checks import _check_result


class _JoblibArrayRecord:
    """Placeholder for a joblib NumpyArrayWrapper until its raw bytes are read."""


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


class _OpcodeMachine(pickle._Unpickler):  # type: ignore[name-defined]
    """Python's own pickle machine (the pure-Python one, the only one whose opcodes can be overridden)
    with every opcode that calls, constructs or mutates replaced; `_RestrictedUnpickler` (unpickler.py)
    adds what REDUCE may call and the BUILD of each admitted class, `_TorchRecordScan` the records of
    torch storages."""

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
        """The method that BUILD calls to fill a placeholder of `cls`, or None: not an admitted class."""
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

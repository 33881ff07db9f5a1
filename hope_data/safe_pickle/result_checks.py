"""What a loaded pickle may hold: only data (no class, function or placeholder), and how many values its
(possibly shared) nested lists expand to."""
from __future__ import annotations

from collections import OrderedDict
from typing import Any

import numpy as np

from hope_data.safe_pickle.chumpy_stubs import _CHUMPY_TYPES
from hope_data.safe_pickle.limits import MAX_NDIM
from hope_data.safe_pickle.refusals import _NUMERIC_KINDS, _describe, _Refused

_PLAIN_TYPES = (type(None), bool, int, float, complex, str, bytes, bytearray)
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

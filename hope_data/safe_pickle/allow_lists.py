"""The classes each loader admits (`module -> {names}`) and what REDUCE calls in place of each callable name."""
from __future__ import annotations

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


# numpy's reconstruction names only (as NUMPY_ARRAY_ONLY) but, unlike it, the object dtype, which the
# 0-d holder of an `np.save`d dict needs; what the holder wraps is checked after loading (saved_dict.py).
SAVED_DICT_ALLOWED: dict[str, set[str]] = {
    "numpy": {"ndarray", "dtype"},
    "numpy.core.multiarray": {"_reconstruct", "scalar"},
    "numpy._core.multiarray": {"_reconstruct", "scalar"},
}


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

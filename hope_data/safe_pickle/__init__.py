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

The package, one job a file: `limits` (the allocation bound), `allow_lists` (the names each loader admits),
`refusals` (the defect a load raises and its message helpers), `chumpy_stubs`, `opcodes` (the restricted
machine), `reducers` and `torch_tensors` (what REDUCE may call), `torch_records` (storage records checked
without torch), `unpickler` (the machine every loader runs), `result_checks` (what a loaded object may hold),
and one module per kind of file: `loading` (pickles), `saved_dict`, `plain_npz`, `joblib_files`.
"""

from __future__ import annotations

from hope_data.safe_pickle.allow_lists import (JOBLIB_ALLOWED, MANO_ALLOWED, NUMPY_ARRAY_ONLY, SAVED_DICT_ALLOWED,
                                               TORCH_TENSOR_NAMES)
from hope_data.safe_pickle.chumpy_stubs import ChumpyReshapeStub, ChumpySelectStub, ChumpyStub, chumpy_value
from hope_data.safe_pickle.joblib_files import restricted_joblib_load
from hope_data.safe_pickle.limits import (ALLOCATION_PER_FILE_BYTE, LIST_ITEM_BYTES, MAX_NDIM, MAX_PICKLE_BYTES,
                                          MIN_ALLOCATION_BYTES, allocation_limit)
from hope_data.safe_pickle.loading import load_numpy_array, restricted_load
from hope_data.safe_pickle.plain_npz import load_plain_npz
from hope_data.safe_pickle.saved_dict import load_saved_dict

__all__ = [
    "ALLOCATION_PER_FILE_BYTE", "JOBLIB_ALLOWED", "LIST_ITEM_BYTES", "MANO_ALLOWED", "MAX_NDIM", "MAX_PICKLE_BYTES",
    "MIN_ALLOCATION_BYTES", "NUMPY_ARRAY_ONLY", "SAVED_DICT_ALLOWED", "TORCH_TENSOR_NAMES", "ChumpyReshapeStub",
    "ChumpySelectStub", "ChumpyStub", "allocation_limit", "chumpy_value", "load_numpy_array", "load_plain_npz",
    "load_saved_dict", "restricted_joblib_load", "restricted_load",
]

"""What REDUCE calls for a plain torch tensor in a joblib dump (HaWoR results): its storage record checked,
then rebuilt by `torch.load(weights_only=True)`, and the tensor view checked against the storage."""
from __future__ import annotations

import io
import pickle
from collections import OrderedDict
from typing import Any

from hope_data.safe_pickle.refusals import _describe, _one_line, _Refused, _shape_of, _short
from hope_data.safe_pickle.torch_records import _check_torch_storage_record


class _TorchReducers:
    """Mixin of `_RestrictedUnpickler` (it supplies `_charge`, `_label` and `_storages`)."""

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

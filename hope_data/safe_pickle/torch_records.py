"""Torch's legacy storage records read without torch: every declared size checked against the bytes present
(torch allocates the declared size before it reads the data)."""
from __future__ import annotations

import io
import struct
from typing import Any, BinaryIO

from hope_data.errors import HopeError
from hope_data.safe_pickle.opcodes import _OpcodeMachine
from hope_data.safe_pickle.refusals import _one_line, _Refused, _short


class _TorchStorageType:
    """An inert stand-in for `torch.<X>Storage` while checking a storage record."""

    def __init__(self, name: str, itemsize: int):
        self.name, self.itemsize = name, itemsize


_TORCH_ITEMSIZE = {"DoubleStorage": 8, "FloatStorage": 4, "HalfStorage": 2, "BFloat16Storage": 2,
                   "LongStorage": 8, "IntStorage": 4, "ShortStorage": 2, "CharStorage": 1, "ByteStorage": 1,
                   "BoolStorage": 1, "ComplexFloatStorage": 8, "ComplexDoubleStorage": 16}


class _TorchRecordScan(_OpcodeMachine):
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

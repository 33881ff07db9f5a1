"""How much a foreign pickle (or npz) may allocate, and the file size past which every loader refuses it."""
from __future__ import annotations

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

"""Reading files and URLs without hanging: the primitives live in hope_data.bounded; the names the shard
modules (and their users) know stay here."""
from __future__ import annotations

from pathlib import Path

from hope_data import bounded
from hope_data.shards.layout import MAX_INDEX_BYTES
from hope_data.store import _is_url, _join

HTTP_TIMEOUT_S = bounded.HTTP_TIMEOUT_S  # remote reads: HOPE_HTTP_TIMEOUT (see hope_data.bounded)
http_timeout = bounded.http_timeout
open_regular = bounded.open_regular
read_errors = bounded.read_errors
_file_kind = bounded.file_kind


def open_input(loc: str, max_bytes: int = 1 << 30):
    """A local regular file or a URL opened for one sequential read (`hope_data.bounded.open_input`):
    special files refused unopened, HTTP streamed in one GET under HOPE_HTTP_TIMEOUT and the
    HOPE_HTTP_MIN_RATE rule, `max_bytes` setting the remote read's total deadline."""
    return bounded.open_input(loc, max_bytes=max_bytes)


def _why(error: Exception) -> str:
    text = " ".join(str(error).split())
    return f"{type(error).__name__}: {text}" if text else type(error).__name__


def parse_json(raw: bytes, where: str):
    """json.loads with every malformed input (deep nesting included) as one HopeError line."""
    return bounded.parse_json(raw, where)


def _manifest_cap() -> int:
    import hope_data.store.manifest as store_module

    return store_module.MAX_MANIFEST_BYTES


def _read_json_opt(loc: str, limit: int = MAX_INDEX_BYTES) -> tuple[object, bytes] | None:
    """(parsed JSON, raw bytes) of a local path or URL, or None when it does not exist."""
    return bounded.read_json(loc, max_bytes=limit, what=loc.rsplit("/", 1)[-1], missing_ok=True)


def _loc(base, *parts) -> str:
    return _join(base, *parts) if _is_url(base) else str(Path(base, *parts))

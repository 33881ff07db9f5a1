"""One writer per store: an exclusive advisory lock on OUT for a whole conversion, pack or republish.

`fcntl.flock` on `OUT/.hope.lock`: the kernel drops the lock when its holder dies (a killed
conversion never leaves a stale lock behind), and a second writer fails at once with a message
naming the holder (host, pid, command, start time) instead of waiting or corrupting the store.
The lock file itself is never part of a published store (it is not listed in the manifest).
"""
from __future__ import annotations

import json
import os
import socket
import sys
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path

from hope_data.errors import HopeError

LOCK_FILE = ".hope.lock"

# Locks this process holds, by resolved path: a nested writer of the same store (a conversion
# that packs, a pack inside republish) re-enters instead of deadlocking on its own lock.
_HELD: dict[str, int] = {}


def _holder_text(raw: str) -> str:
    """The lock holder as the lock file says (at most 4096 bytes, depth-capped JSON; anything else: unknown)."""
    from hope_data.bounded import parse_json

    try:
        h = parse_json(raw, LOCK_FILE)
    except HopeError:
        h = None
    if not isinstance(h, dict):
        return "another process (holder unknown)"
    text = (f"{h.get('purpose', '?')} by pid {h.get('pid', '?')} on {h.get('host', '?')} since "
            f"{h.get('since', '?')} ({h.get('command', '?')})")
    return " ".join(text.split())[:600]


@contextmanager
def exclusive_lock(out: str | Path, purpose: str):
    """Hold the store's writer lock for the duration of the block; HopeError at once if taken.

    Re-entrant within one process. The folder is created if needed (a conversion's OUT may not
    exist yet).
    """
    import fcntl

    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise HopeError(f"{out}: cannot create the store folder ({e.strerror})") from None
    key = str(out.resolve())
    if key in _HELD:
        _HELD[key] += 1
        try:
            yield
        finally:
            _HELD[key] -= 1
        return
    path = out / LOCK_FILE
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as e:
        raise HopeError(f"{path}: cannot open the store's lock file ({e.strerror})") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raw = os.pread(fd, 4096, 0).decode("utf-8", "replace")
            raise HopeError(f"{out}: another writer holds this store: {_holder_text(raw)}; wait for it to finish "
                            f"or stop it (field '{LOCK_FILE}')") from None
        holder = {"purpose": purpose, "pid": os.getpid(), "host": socket.gethostname(),
                  "since": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                  "command": " ".join(sys.argv)[:500]}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(holder).encode(), 0)
        _HELD[key] = 1
        try:
            yield
        finally:
            del _HELD[key]
            try:
                os.ftruncate(fd, 0)
            except OSError:
                pass
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)

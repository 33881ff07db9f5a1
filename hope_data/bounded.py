"""Bounded reads: the one way the toolkit reads a file or URL that came from somewhere else.

Every reader of a store, shard, index, progress file, pickle or npz goes through here, so each
rule holds everywhere (docs/security.md, "Bounded reads"):

- **Regular files only.** A local path is `stat`ed before it is opened and opened with
  `O_NONBLOCK`, then `fstat`ed again: a FIFO, a device, a socket or a directory is refused unread
  (opening a FIFO for reading would block until a writer comes; /dev/zero never ends). With
  `root=`, a path (symbolic links resolved) must stay inside that folder.
- **Bounded size.** A file over the caller's cap is refused before a byte is read; at most its
  size at open + 1 bytes are read (a file that grows while it is read is refused), a URL at most
  cap + 1 bytes.
- **Bounded time over the network.** An http(s) read is one GET: connecting and the answer's
  headers must come within HOPE_HTTP_TIMEOUT seconds (a watchdog closes the socket, so a server
  that trickles its headers cannot hold it); then every wait for data is at most
  HOPE_HTTP_TIMEOUT and the body must keep coming at HOPE_HTTP_MIN_RATE bytes/s on average (a
  server trickling a byte a second is cut off after about HOPE_HTTP_TIMEOUT seconds). Redirects
  are followed only to http(s), at most MAX_REDIRECTS times (a redirect to file:// is refused).
  Stream-level failures are OSError subclasses (FileNotFoundError for 404/410, TimeoutError,
  RemoteError), so `except OSError` sites keep working; `read_bytes` / `read_json` turn every one
  into a one-line HopeError naming the URL.
- **Bounded JSON.** `parse_json` refuses nesting deeper than MAX_JSON_DEPTH (never a
  RecursionError), and `check_json` checks the parsed value's types against a small spec,
  naming the dotted field at fault.

API: `open_regular`, `open_input` (streams), `read_bytes`, `read_json`, `parse_json`,
`check_json` (+ `Int`, `Num`, `Str`, `MapOf`, `ListOf`, `Nullable`, `Any_`), `http_timeout`,
`env_seconds`, `file_kind`.
"""
from __future__ import annotations

import io
import math
import os
import re
import socket
import stat
import threading
import time
from pathlib import Path

from hope_data.errors import HopeError

HTTP_TIMEOUT_S = 60.0        # HOPE_HTTP_TIMEOUT: connect + headers, and every wait for data
HTTP_MIN_RATE = 64 << 10     # HOPE_HTTP_MIN_RATE: bytes/s a body must average after the first timeout
MAX_REDIRECTS = 5
MAX_JSON_DEPTH = 64          # nesting of any JSON file the toolkit reads (its own need at most ~8)
READ_BLOCK = 1 << 20
USER_AGENT = "hope-toolkit"


class RemoteError(OSError):
    """A remote read failed (HTTP status, refused redirect, broken answer): one line, no traceback."""


class TooLarge(HopeError):
    """A file or URL holds more than the reader's cap; `size` is its size when known (local files)."""

    def __init__(self, message: str, size: int | None = None):
        super().__init__(message)
        self.size = size


def env_seconds(name: str, default: float, *, zero_ok: bool = False) -> float:
    """A number of seconds (or a rate) from the environment: finite and > 0 (>= 0 with `zero_ok`), else a
    one-line HopeError naming the variable."""
    raw = os.environ.get(name)
    if raw is None:
        return default
    try:
        value = float(raw)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and (value >= 0 if zero_ok else value > 0)):
        raise HopeError(f"{name}: {raw!r} is not a {'non-negative' if zero_ok else 'positive'} number")
    return value


def http_timeout() -> float:
    """Seconds a remote read may wait: HOPE_HTTP_TIMEOUT (default 60), a positive finite number."""
    return env_seconds("HOPE_HTTP_TIMEOUT", HTTP_TIMEOUT_S)


def http_min_rate() -> float:
    return env_seconds("HOPE_HTTP_MIN_RATE", HTTP_MIN_RATE)


def is_url(loc) -> bool:
    return "://" in str(loc)


def _why(error: BaseException) -> str:
    text = " ".join(str(error).split())
    return f"{type(error).__name__}: {text}" if text else type(error).__name__


# -- local files -------------------------------------------------------------------------------
def file_kind(mode: int) -> str:
    for test, kind in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"), (stat.S_ISLNK, "a symbolic link")):
        if test(mode):
            return kind
    return "not a regular file"


def _inside(path: str, root) -> bool:
    try:
        return Path(path).resolve().is_relative_to(Path(root).resolve())
    except (OSError, RuntimeError):  # a symlink loop
        return False


def open_regular(path, *, root=None) -> io.RawIOBase:
    """A local regular file opened for reading (unbuffered). A FIFO, device, socket or directory is
    refused without opening it for a read that could block (HopeError); with `root`, so is a path
    that resolves outside it. FileNotFoundError / NotADirectoryError pass through."""
    path = os.fspath(path)
    if root is not None and not _inside(path, root):
        raise HopeError(f"{path}: resolves outside {root} (a symbolic link?); not read")
    st = os.stat(path)
    if not stat.S_ISREG(st.st_mode):
        raise HopeError(f"{path}: is {file_kind(st.st_mode)}, not a regular file; not read")
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):  # swapped after the first check
        os.close(fd)
        raise HopeError(f"{path}: is {file_kind(mode)}, not a regular file; not read")
    return os.fdopen(fd, "rb", buffering=0)


def _read_local(path: str, max_bytes: int, what: str, root=None) -> bytes:
    with open_regular(path, root=root) as f:
        size = os.fstat(f.fileno()).st_size
        if size > max_bytes:
            raise TooLarge(f"{path}: {size} bytes, more than the {max_bytes} bytes {what} may hold; not read", size)
        out = bytearray()
        while len(out) <= size:
            chunk = f.read(min(READ_BLOCK, size + 1 - len(out)))
            if not chunk:
                break
            out += chunk
    if len(out) > size:
        raise HopeError(f"{path}: grew while it was read (more than its {size} bytes); not read")
    return bytes(out)


# -- remote files ------------------------------------------------------------------------------
class _Watchdog:
    """Closes a socket when a deadline passes (a blocked recv then returns), once."""

    def __init__(self, seconds: float):
        self.fired = False
        self.sock = None
        self._timer = threading.Timer(seconds, self._fire)
        self._timer.daemon = True
        self._timer.start()

    def _fire(self) -> None:
        self.fired = True
        sock = self.sock
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def cancel(self) -> None:
        self._timer.cancel()


class HttpStream(io.RawIOBase):
    """The body of one http(s) GET, read under the deadline rules of this module (see the top)."""

    def __init__(self, url: str, max_bytes: int = 1 << 30, timeout: float | None = None,
                 min_rate: float | None = None):
        super().__init__()
        import http.client
        import urllib.parse

        self.url = url
        self.timeout = http_timeout() if timeout is None else timeout
        self.min_rate = http_min_rate() if min_rate is None else min_rate
        self._conn = None
        self._resp = None
        start = time.monotonic()
        watchdog = _Watchdog(self.timeout)
        try:
            target = url
            for _ in range(MAX_REDIRECTS + 1):
                parts = urllib.parse.urlsplit(target)
                if parts.scheme not in ("http", "https"):
                    raise RemoteError(f"redirected to {parts.scheme or '?'}:// (only http and https are followed); "
                                      "not read")
                cls = http.client.HTTPSConnection if parts.scheme == "https" else http.client.HTTPConnection
                conn = cls(parts.hostname or "", parts.port, timeout=self.timeout)
                self._conn = conn
                conn.connect()
                watchdog.sock = conn.sock
                if watchdog.fired:
                    raise TimeoutError
                path = (parts.path or "/") + (f"?{parts.query}" if parts.query else "")
                conn.request("GET", path, headers={"User-Agent": USER_AGENT, "Accept-Encoding": "identity"})
                resp = conn.getresponse()
                if resp.status in (301, 302, 303, 307, 308):
                    location = resp.getheader("Location")
                    conn.close()
                    if not location:
                        raise RemoteError(f"HTTP {resp.status} without a Location")
                    target = urllib.parse.urljoin(target, location)
                    continue
                if resp.status in (404, 410):
                    conn.close()
                    raise FileNotFoundError(2, f"HTTP {resp.status}", url)
                if resp.status != 200:
                    conn.close()
                    raise RemoteError(f"HTTP {resp.status} {' '.join(str(resp.reason).split())}".strip())
                self._resp = resp
                break
            else:
                raise RemoteError(f"more than {MAX_REDIRECTS} redirects")
        except (FileNotFoundError, RemoteError):
            self.close()
            raise
        except BaseException as e:
            self.close()
            if watchdog.fired or isinstance(e, (TimeoutError, socket.timeout)):
                raise TimeoutError(f"no answer within {self.timeout:g} s (HOPE_HTTP_TIMEOUT)") from None
            if isinstance(e, (OSError, http.client.HTTPException, ValueError, UnicodeError)):
                raise RemoteError(_why(e)) from None
            raise
        finally:
            watchdog.cancel()
        self._start = start
        self._got = 0
        # the total deadline: the first timeout, then max_bytes at the minimum rate (the rate check in
        # readinto stops a trickle long before; this one also bounds a trickled chunk-size line)
        self._deadline = _Watchdog(self.timeout + max_bytes / self.min_rate)
        self._deadline.sock = self._conn.sock if self._conn is not None else None

    def readable(self) -> bool:
        return True

    def readinto(self, buf) -> int:
        import http.client

        if self._resp is None:
            return 0
        elapsed = time.monotonic() - self._start
        if elapsed > self.timeout and self._got < self.min_rate * (elapsed - self.timeout):
            raise TimeoutError(f"answer slower than {self.min_rate:g} bytes/s after {elapsed:.0f} s "
                               "(HOPE_HTTP_TIMEOUT, HOPE_HTTP_MIN_RATE)")
        view = memoryview(buf).cast("B")
        try:
            data = self._resp.read1(min(len(view), 1 << 16))  # one recv (or one chunk): never loops on a trickle
        except (TimeoutError, socket.timeout):
            raise TimeoutError(f"no data for {self.timeout:g} s (HOPE_HTTP_TIMEOUT)") from None
        except (OSError, http.client.HTTPException, ValueError) as e:
            if self._deadline.fired:
                raise TimeoutError(f"not read within its deadline of {elapsed:.0f} s (HOPE_HTTP_TIMEOUT, "
                                   "HOPE_HTTP_MIN_RATE)") from None
            raise RemoteError(_why(e)) from None
        if not data and self._deadline.fired:
            raise TimeoutError("not read within its deadline (HOPE_HTTP_TIMEOUT, HOPE_HTTP_MIN_RATE)")
        n = len(data)
        view[:n] = data
        self._got += n
        return n

    def close(self) -> None:
        deadline = getattr(self, "_deadline", None)
        if deadline is not None:
            deadline.cancel()
        if self._conn is not None:
            try:
                self._conn.close()
            except OSError:
                pass
            self._conn = None
        self._resp = None
        super().close()


class _FsspecStream(io.RawIOBase):
    """Another fsspec protocol (s3://, gs://, memory://...): its own client's timeouts, plus the rate rule."""

    def __init__(self, url: str):
        super().__init__()
        import fsspec

        self.timeout, self.min_rate = http_timeout(), http_min_rate()
        try:
            self._f = fsspec.open(url, "rb").open()
        except (FileNotFoundError, OSError):
            raise
        except Exception as e:  # noqa: BLE001 - any client's error is a failed read
            raise RemoteError(_why(e)) from None
        self._start, self._got = time.monotonic(), 0

    def readable(self) -> bool:
        return True

    def readinto(self, buf) -> int:
        elapsed = time.monotonic() - self._start
        if elapsed > self.timeout and self._got < self.min_rate * (elapsed - self.timeout):
            raise TimeoutError(f"answer slower than {self.min_rate:g} bytes/s after {elapsed:.0f} s")
        view = memoryview(buf).cast("B")
        try:
            data = self._f.read(min(len(view), READ_BLOCK))
        except OSError:
            raise
        except Exception as e:  # noqa: BLE001
            raise RemoteError(_why(e)) from None
        view[:len(data)] = data
        self._got += len(data)
        return len(data)

    def close(self) -> None:
        f = getattr(self, "_f", None)
        if f is not None:
            try:
                f.close()
            except Exception:  # noqa: BLE001
                pass
            self._f = None
        super().close()


def local_path_of(loc: str) -> str | None:
    """The local path of a file:// URL (None for other URLs)."""
    if str(loc).startswith("file://"):
        from urllib.parse import unquote, urlsplit

        return unquote(urlsplit(str(loc)).path)
    return None


def open_input(loc, *, root=None, max_bytes: int = 1 << 30):
    """A local regular file (see `open_regular`) or a URL, opened for one sequential read with the
    deadline rules above. Raises HopeError (special file), FileNotFoundError, TimeoutError or
    RemoteError (both OSError)."""
    loc = os.fspath(loc) if not isinstance(loc, str) else loc
    if not is_url(loc):
        return open_regular(loc, root=root)
    local = local_path_of(loc)
    if local is not None:
        return open_regular(local, root=root)
    if loc.startswith(("http://", "https://")):
        return HttpStream(loc, max_bytes)
    return _FsspecStream(loc)


def read_errors() -> tuple[type, ...]:
    """What a failing read raises below HopeError: OSError covers this module's stream errors."""
    return (OSError, EOFError)


def read_bytes(loc, *, max_bytes: int, what: str = "this file", missing_ok: bool = False, root=None) -> bytes | None:
    """All bytes of a local regular file or URL, at most `max_bytes` (TooLarge beyond, unread for a
    local file). Every failure is one HopeError line naming `loc`; a missing file is None when
    `missing_ok`, else HopeError."""
    loc = os.fspath(loc) if not isinstance(loc, str) else loc
    local = loc if not is_url(loc) else local_path_of(loc)
    try:
        if local is not None:
            return _read_local(local, max_bytes, what, root)
        with open_input(loc, max_bytes=max_bytes + 1) as f:
            out = bytearray()
            while len(out) <= max_bytes:
                chunk = f.read(min(READ_BLOCK, max_bytes + 1 - len(out)))
                if not chunk:
                    break
                out += chunk
        if len(out) > max_bytes:
            raise TooLarge(f"{loc}: more than the {max_bytes} bytes {what} may hold (read stopped there)")
        return bytes(out)
    except (FileNotFoundError, NotADirectoryError):
        if missing_ok:
            return None
        raise HopeError(f"{loc}: missing") from None
    except HopeError:
        raise
    except (OSError, EOFError) as e:
        why = f"{e.strerror}" if isinstance(e, OSError) and e.strerror and not isinstance(e, (TimeoutError, RemoteError)) \
            else _why(e)
        raise HopeError(f"{loc}: cannot be read ({why})") from None
    except MemoryError:
        raise HopeError(f"{loc}: needs more memory than this machine has free") from None


# -- JSON --------------------------------------------------------------------------------------
def json_depth(value, stop_at: int | None = None) -> int:
    """Deepest nesting of lists and objects in a parsed JSON value (iterative); stops past `stop_at`."""
    deepest = 0
    todo = [(value, 1)] if isinstance(value, (dict, list)) else []
    while todo:
        x, d = todo.pop()
        if d > deepest:
            deepest = d
            if stop_at is not None and d > stop_at:
                break
        for child in (x.values() if isinstance(x, dict) else x):
            if isinstance(child, (dict, list)):
                todo.append((child, d + 1))
    return deepest


def parse_json(raw: bytes | str, where: str, *, max_depth: int = MAX_JSON_DEPTH):
    """json.loads with a depth cap (parsing stops at the interpreter's recursion limit, the value is
    then measured without recursion); every malformed input is one HopeError line."""
    import json

    try:
        value = json.loads(raw)
    except RecursionError:
        value = _TOO_DEEP
    except ValueError as e:  # UnicodeDecodeError included
        raise HopeError(f"{where}: not valid JSON ({' '.join(str(e).split())})") from None
    except MemoryError:
        raise HopeError(f"{where}: JSON needs more memory than this machine has free") from None
    if value is _TOO_DEEP or (isinstance(value, (dict, list)) and json_depth(value, max_depth) > max_depth):
        raise HopeError(f"{where}: JSON nested too deeply (more than {max_depth} levels); refused")
    return value


_TOO_DEEP = object()


def read_json(loc, *, max_bytes: int, what: str = "this JSON file", missing_ok: bool = False, root=None,
              spec=None, max_depth: int = MAX_JSON_DEPTH):
    """(parsed value, raw bytes) of a JSON file or URL read with `read_bytes`, depth-capped and, with
    `spec`, type-checked (`check_json`); None when missing and `missing_ok`."""
    raw = read_bytes(loc, max_bytes=max_bytes, what=what, missing_ok=missing_ok, root=root)
    if raw is None:
        return None
    value = parse_json(raw, str(loc), max_depth=max_depth)
    if spec is not None:
        check_json(value, spec, str(loc))
    return value, raw


# -- JSON type rules ---------------------------------------------------------------------------
class _Rule:
    what = "a value"

    def check(self, value, where: str, field: str) -> None:  # pragma: no cover - overridden
        raise NotImplementedError


def _fail(value, where: str, field: str, what: str):
    text = repr(value)
    text = text if len(text) <= 60 else text[:57] + "..."
    name = f" field '{field}'" if field else ""
    raise HopeError(f"{where}:{name} is {text} ({type(value).__name__}), expected {what}")


class Int(_Rule):
    """An integer (not a bool) in [lo, hi]."""

    def __init__(self, lo: int | None = None, hi: int | None = None):
        self.lo, self.hi = lo, hi
        bounds = [f">= {lo}" if lo is not None else "", f"<= {hi}" if hi is not None else ""]
        self.what = "an integer" + (" " + " and ".join(b for b in bounds if b) if any(bounds) else "")

    def check(self, value, where, field):
        if type(value) is not int or (self.lo is not None and value < self.lo) or (self.hi is not None and value > self.hi):
            _fail(value, where, field, self.what)


class Num(_Rule):
    """A finite number (int or float, not a bool), optionally >= lo."""

    def __init__(self, lo: float | None = None):
        self.lo = lo
        self.what = "a finite number" + (f" >= {lo}" if lo is not None else "")

    def check(self, value, where, field):
        if type(value) not in (int, float) or not math.isfinite(value) or (self.lo is not None and value < self.lo):
            _fail(value, where, field, self.what)


class Str(_Rule):
    """A string, optionally matching a regular expression or one of `choices`."""

    def __init__(self, pattern: str | None = None, choices=None):
        self.re = re.compile(pattern) if pattern else None
        self.choices = tuple(choices) if choices else None
        self.what = "a string" + (f" matching {pattern}" if pattern else "") + \
            (f" (one of {', '.join(self.choices)})" if self.choices else "")

    def check(self, value, where, field):
        if type(value) is not str or (self.re is not None and not self.re.fullmatch(value)) or \
                (self.choices is not None and value not in self.choices):
            _fail(value, where, field, self.what)


class Any_(_Rule):
    """Any value of the given JSON types (dict, list, str, int, float, bool, None)."""

    def __init__(self, *types):
        self.types = types
        names = {dict: "an object", list: "a list", str: "a string", int: "an integer", float: "a number",
                 bool: "true/false", type(None): "null"}
        self.what = " or ".join(names.get(t, t.__name__) for t in types)

    def check(self, value, where, field):
        t = type(value)
        if not any(t is k or (k is float and t is int) for k in self.types):
            _fail(value, where, field, self.what)


class ListOf(_Rule):
    def __init__(self, item, length: int | None = None):
        self.item, self.length = item, length
        self.what = "a list" + (f" of {length}" if length is not None else "")

    def check(self, value, where, field):
        if type(value) is not list or (self.length is not None and len(value) != self.length):
            _fail(value, where, field, self.what)
        for i, v in enumerate(value):
            check_json(v, self.item, where, f"{field}[{i}]")


class MapOf(_Rule):
    """An object whose keys are strings and whose every value follows `value`."""

    what = "an object"

    def __init__(self, value):
        self.value = value

    def check(self, value, where, field):
        if type(value) is not dict:
            _fail(value, where, field, self.what)
        for k, v in value.items():
            check_json(v, self.value, where, f"{field}.{k}" if field else str(k))


class Nullable(_Rule):
    def __init__(self, rule):
        self.rule = rule
        self.what = f"null or {_what(rule)}"

    def check(self, value, where, field):
        if value is not None:
            check_json(value, self.rule, where, field)


def _what(spec) -> str:
    if isinstance(spec, _Rule):
        return spec.what
    if isinstance(spec, dict):
        return "an object"
    return Any_(spec).what


def check_json(value, spec, where: str, field: str = "") -> None:
    """Check a parsed JSON value against `spec`; HopeError naming `where` and the dotted field.

    spec: a `_Rule` (Int, Num, Str, ListOf, MapOf, Nullable, Any_), a plain type (dict, list, str,
    bool), or a dict {key: spec} for an object whose keys are required (a key ending in '?' is
    optional); other keys are allowed.
    """
    if isinstance(spec, _Rule):
        spec.check(value, where, field)
    elif isinstance(spec, dict):
        if type(value) is not dict:
            _fail(value, where, field, "an object")
        for key, sub in spec.items():
            optional = key.endswith("?")
            name = key[:-1] if optional else key
            path = f"{field}.{name}" if field else name
            if name not in value:
                if optional:
                    continue
                raise HopeError(f"{where}: field '{path}' missing")
            check_json(value[name], sub, where, path)
    else:
        Any_(spec).check(value, where, field)

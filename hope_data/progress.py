"""Progress that survives a batch scheduler: a tqdm bar on a terminal, periodic plain lines elsewhere.

A SLURM log (stderr redirected to a file) keeps nothing of a bar that redraws itself with
carriage returns, so when stderr is not a terminal `progress()` prints one self-contained line
every `HOPE_PROGRESS_SECONDS` seconds (default 30) and a last line when the work ends:

    convert opentouch: 120/2958 seq (4.1%) 0.85 seq/s elapsed 0:02:21 eta 0:55:39

`HOPE_PROGRESS=bar|lines|off` forces a style. The object returned has the tqdm methods the
toolkit uses (update, set_postfix, write, close, context manager, iteration).
"""
from __future__ import annotations

import os
import sys
import time


def _hms(seconds: float) -> str:
    s = int(max(seconds, 0))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def _env_interval() -> float:
    """HOPE_PROGRESS_SECONDS (default 30): a number >= 0, else a one-line HopeError naming it."""
    from hope_data.bounded import env_seconds

    return env_seconds("HOPE_PROGRESS_SECONDS", 30.0, zero_ok=True)


class LineProgress:
    """tqdm's interface, printing a plain line at most every `interval` seconds."""

    def __init__(self, iterable=None, total=None, desc="", unit="it", initial=0, interval=None, file=None):
        self.iterable = iterable
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)
        self.total, self.desc, self.unit, self.n = total, desc, unit, initial
        self.interval = _env_interval() if interval is None else interval
        self.file = file or sys.stderr
        self.start = self.last = time.monotonic()
        self.postfix = ""
        self.closed = False
        self._printed_n = None

    def __iter__(self):
        for item in self.iterable:
            yield item
            self.update(1)
        self.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def line(self) -> str:
        elapsed = time.monotonic() - self.start
        rate = (self.n / elapsed) if elapsed > 0 else 0.0
        done = f"{self.n}/{self.total}" if self.total else f"{self.n}"
        pct = f" ({100.0 * self.n / self.total:.1f}%)" if self.total else ""
        eta = f" eta {_hms((self.total - self.n) / rate)}" if self.total and rate > 0 and self.n < self.total else ""
        post = f" {self.postfix}" if self.postfix else ""
        return f"{self.desc}: {done} {self.unit}{pct} {rate:.3g} {self.unit}/s elapsed {_hms(elapsed)}{eta}{post}"

    def _emit(self) -> None:
        print(self.line(), file=self.file, flush=True)
        self._printed_n = self.n
        self.last = time.monotonic()

    def update(self, n: int = 1) -> None:
        self.n += n
        if time.monotonic() - self.last >= self.interval:
            self._emit()

    def set_postfix(self, ordered_dict=None, refresh=True, **kwargs) -> None:
        items = {**(ordered_dict or {}), **kwargs}
        self.postfix = ", ".join(f"{k}={v}" for k, v in items.items())

    def write(self, text: str, file=None) -> None:
        print(text, file=file or self.file, flush=True)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            if self._printed_n != self.n or self.n == 0:
                self._emit()


class _Silent(LineProgress):
    def _emit(self) -> None:
        pass

    def write(self, text: str, file=None) -> None:
        print(text, file=file or self.file, flush=True)


def progress_style(file=None) -> str:
    forced = os.environ.get("HOPE_PROGRESS", "").strip().lower()
    if forced in ("bar", "lines", "off"):
        return forced
    stream = file or sys.stderr
    try:
        return "bar" if stream.isatty() else "lines"
    except (AttributeError, ValueError):
        return "lines"


def progress(iterable=None, *, total=None, desc: str = "", unit: str = "it", disable: bool | None = False,
             initial: int = 0, file=None):
    """A progress reporter for long work; `disable=True` prints nothing (but keeps `write`)."""
    style = "off" if disable else progress_style(file)
    if style == "bar":
        from tqdm import tqdm

        return tqdm(iterable, total=total, desc=desc, unit=unit, initial=initial, file=file)
    cls = _Silent if style == "off" else LineProgress
    return cls(iterable, total=total, desc=desc, unit=unit, initial=initial, file=file)

"""How the demo runs its stages: each one timed and recorded, a failure reported (and re-raised only for a
critical stage), and hope-convert run in this process."""
from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from hope_data.errors import HopeError


def device() -> str:
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"  # the demo uses a GPU when there is one


@dataclass
class Stage:
    name: str
    seconds: float
    ok: bool = True
    note: str = ""


@dataclass
class SourceResult:
    source: str
    ok: bool = False
    store: str | None = None
    command: str = ""
    error: str = ""
    sequences: int = 0
    info: dict = field(default_factory=dict)


class Timer:
    def __init__(self):
        self.stages: list[Stage] = []

    def run(self, name: str, fn, *args, critical: bool = False, **kwargs):
        """Run a stage; a failure of a non-critical stage is recorded and returns None."""
        t0 = time.perf_counter()
        try:
            value = fn(*args, **kwargs)
        except (Exception, SystemExit) as e:  # noqa: BLE001 - every failure is reported in the report
            self.stages.append(Stage(name, time.perf_counter() - t0, False, one_line(e)))
            print(f"[demo] {name}: FAILED: {one_line(e)}", file=sys.stderr, flush=True)
            if critical:
                raise
            return None
        self.stages.append(Stage(name, time.perf_counter() - t0))
        print(f"[demo] {name}: {self.stages[-1].seconds:.1f} s", flush=True)
        return value


def one_line(e: BaseException) -> str:
    if isinstance(e, SystemExit):
        return f"exit code {e.code}"
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0] if text else ''}"


def cli_run(argv: list) -> None:
    """Run `hope-convert ARGS` in this process; raise on a non-zero exit (HopeError passes through)."""
    from converters.cli import app

    rc = app(args=[str(a) for a in argv], standalone_mode=False)
    if isinstance(rc, int) and rc:
        raise HopeError(f"hope-convert {argv[0]} exited with code {rc}")


def shell_line(prog: str, argv: list, root: Path) -> str:
    def show(a):
        s = str(a)
        return os.path.relpath(s, root) if os.path.isabs(s) else s

    return " ".join([prog] + [show(a) for a in argv])

"""The one way every HOPE command runs (`hope-convert`, `hope-synth`, `hope-train`, `hope-eval`,
`hope-predict`, `hope-features`, `python -m hope_apps.demo`): whatever goes wrong ends in one line
on stderr and a non-zero exit, never a traceback.

- `HopeError` (bad input): `error: <message>`, exit 1.
- usage errors (unknown option, missing argument, bad value): `error: <command>: <what> (see
  '<command> --help')`, exit 2; a group called with no command shows its help.
- `OSError` that escaped (disk full, permission denied): `error: <file>: <reason>`, exit 1.
- anything else is a bug: `error: unexpected <Type>: <message> (...)`, exit 1; set
  `HOPE_TRACEBACK=1` to get the traceback instead.

Kept apart from `converters.cli` so that a command imports it without importing every converter.
"""
from __future__ import annotations

import os
import sys
from typing import Any

import typer

from hope_data.errors import HopeError


def _click_exceptions() -> Any:
    try:  # typer >= 0.29 vendors click as typer._click (click is no longer installed with it)
        from typer._click import exceptions
    except ImportError:  # older typer depends on click itself
        from click import exceptions
    return exceptions


def _line(text: Any) -> str:
    return " ".join(str(text).split())


def _fail(message: str, code: int) -> None:
    typer.echo(message, err=True)
    sys.exit(code)


def run_app(application: typer.Typer, argv: list[str] | None = None, *, prog_name: str | None = None) -> None:
    """Run a typer app as a command line program (argv None: sys.argv[1:]); always ends in sys.exit on failure."""
    click_exc = _click_exceptions()
    try:
        rc = application(args=argv, prog_name=prog_name, standalone_mode=False)
    except HopeError as e:
        _fail(f"error: {_line(e)}", 1)
    except typer.Exit as e:
        sys.exit(e.exit_code)
    except (typer.Abort, KeyboardInterrupt):
        _fail("aborted", 130)
    except click_exc.ClickException as e:
        if isinstance(e, getattr(click_exc, "NoArgsIsHelpError", ())):
            e.show()
            sys.exit(e.exit_code)
        ctx = getattr(e, "ctx", None)
        if isinstance(e, click_exc.UsageError) and ctx is not None:
            cmd = ctx.command_path
            _fail(f"error: {cmd}: {_line(e.format_message())} (see '{cmd} --help')", e.exit_code)
        _fail(f"error: {_line(e.format_message())}", e.exit_code)
    except OSError as e:
        where = f"{e.filename}: " if e.filename else ""
        _fail(f"error: {where}{e.strerror or _line(e)}", 1)
    except Exception as e:  # noqa: BLE001 - a bug: one line unless the user asks for the traceback
        if os.environ.get("HOPE_TRACEBACK"):
            raise
        _fail(f"error: unexpected {type(e).__name__}: {_line(e)[:300]} (a bug in HOPE; rerun with HOPE_TRACEBACK=1 "
              "for the traceback and report it)", 1)
    if isinstance(rc, int) and rc:
        sys.exit(rc)

"""The registered sources: one line per folder under converters/ (adding a source is its folder and its line)."""
from __future__ import annotations

import importlib

from hope_data.errors import HopeError

NAMES = (
    "opentouch",
    "pvdb",
    "dexycb",
    "arctic",
    "mow",
    "contactpose",
    "egopressure",
)


def source(name: str):
    """The Source entry of a registered source (converters.<name>.SOURCE)."""
    if name not in NAMES:
        raise HopeError(f"source: field 'SOURCE' is {name!r}, expected one of {', '.join(NAMES)}")
    return importlib.import_module(f"converters.{name}").SOURCE


def sources() -> list:
    return [source(n) for n in NAMES]

"""Per-source adapters. Each module exposes a `command` (typer) and a Converter subclass."""

SOURCES = ["opentouch", "pvdb", "dexycb", "arctic", "mow"]

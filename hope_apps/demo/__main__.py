"""`python -m hope_apps.demo`."""
from __future__ import annotations

from hope_apps.demo.cli import main

main()

"""What the toolkit states once about a source, in its folder's ``__init__.py``: every list of sources
(hope-convert, hope-synth, the demo, the benchmarks, the cross-source tests) reads these entries through
``converters.registry``. The folder holds the rest: ``convert.py`` (the converter and its command),
``synth.py`` (its raw-layout writer for the synthetic world) and whatever lifting code it needs."""
from __future__ import annotations

import importlib
from dataclasses import dataclass
from types import ModuleType


@dataclass(frozen=True)
class Source:
    name: str  # the hope-convert subcommand and the folder name under converters/
    converter: str  # the Converter class in convert.py
    labels: str  # what it supervises: "pressure" (kPa or relative) or "contact"
    reads_estimates: bool  # a hand reconstructor's estimates are its MANO input (else they are attached)
    ground_truth_mano: bool  # the release ships MANO fits

    @property
    def convert(self) -> ModuleType:
        return importlib.import_module(f"converters.{self.name}.convert")

    @property
    def synth(self) -> ModuleType:
        return importlib.import_module(f"converters.{self.name}.synth")

    @property
    def converter_class(self) -> type:
        return getattr(self.convert, self.converter)

    @property
    def help(self) -> str:
        return (self.convert.__doc__ or "").strip().split("\n\n")[0]

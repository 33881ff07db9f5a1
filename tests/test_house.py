"""The house plan, read from the code: layers import downwards only and no two files import each other
in a circle. Every import statement counts, also one inside a function (it is a dependency all the same).

Layers, lowest first: hope_data; converters and hope_model, siblings that import hope_data only; the
applications (hope_apps) on top of all three.
"""
from __future__ import annotations

import ast
import sys
from collections import defaultdict
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ALLOWED = {"hope_data": set(), "converters": {"hope_data"}, "hope_model": {"hope_data"},
           "hope_apps": {"hope_data", "converters", "hope_model"}}


def _modules() -> dict[str, Path]:
    out = {}
    for package in ALLOWED:
        for path in sorted((ROOT / package).rglob("*.py")):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            out[name.removesuffix(".__init__")] = path
    return out


def _imported(module: str, path: Path, node) -> list[str]:
    """Dotted names an import statement refers to (a relative import resolved against its package)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    base = node.module or ""
    if node.level:
        package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
        package = package[:len(package) - node.level + 1]
        base = ".".join(package + ([base] if base else []))
    return [base] + [f"{base}.{a.name}" for a in node.names]


def import_graph() -> tuple[dict[str, set[str]], list[str]]:
    """(file-level edges between our modules, upward imports as 'file:line imports name')."""
    modules = _modules()
    edges, upward = defaultdict(set), []
    for module, path in modules.items():
        layer = module.split(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not isinstance(node, (ast.Import, ast.ImportFrom)):
                continue
            for name in _imported(module, path, node):
                top = name.split(".")[0]
                if top in ALLOWED and top != layer and top not in ALLOWED[layer]:
                    upward.append(f"{path.relative_to(ROOT)}:{node.lineno} imports {name}")
                parts = name.split(".")
                for k in range(len(parts), 0, -1):  # the longest prefix that is one of our files
                    target = ".".join(parts[:k])
                    if target in modules:
                        if target != module:
                            edges[module].add(target)
                        break
    return edges, sorted(set(upward))


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one file (Tarjan, iterative)."""
    index, low, on, stack, found, counter = {}, {}, set(), [], [], [0]
    for start in sorted(edges):
        if start in index:
            continue
        work = [(start, iter(sorted(edges.get(start, ()))))]
        index[start] = low[start] = counter[0]; counter[0] += 1; stack.append(start); on.add(start)
        while work:
            v, children = work[-1]
            w = next(children, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter[0]; counter[0] += 1; stack.append(w); on.add(w)
                    work.append((w, iter(sorted(edges.get(w, ())))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop(); on.discard(w); comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    found.append(sorted(comp))
    return found


def test_layers_import_downwards_only():
    _, upward = import_graph()
    assert upward == []


def test_no_import_cycles_between_files():
    edges, _ = import_graph()
    assert cycles(edges) == []


def test_the_checks_catch_what_they_look_for(tmp_path, monkeypatch):
    """The graph reader finds an upward import and a cycle where they are built on purpose."""
    for package, files in {"hope_data": {"__init__.py": "", "a.py": "from hope_data import b\n",
                                         "b.py": "def f():\n    from hope_data.a import g\n"},
                           "converters": {"__init__.py": ""},
                           "hope_model": {"__init__.py": "", "m.py": "import converters\n"},
                           "hope_apps": {"__init__.py": "from .. import hope_model\n"}}.items():
        (tmp_path / package).mkdir()
        for name, text in files.items():
            (tmp_path / package / name).write_text(text)
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    edges, upward = import_graph()
    assert upward == ["hope_model/m.py:1 imports converters"]
    assert cycles(edges) == [["hope_data.a", "hope_data.b"]]


@pytest.mark.parametrize("name", __import__("converters.registry", fromlist=["NAMES"]).NAMES)
def test_every_registered_source_is_one_folder(name):
    """A source is converters/<name>/: its registry entry, its converter and command, its raw-layout writer."""
    from converters.registry import source

    folder = ROOT / "converters" / name
    assert {"__init__.py", "convert.py", "synth.py"} <= {p.name for p in folder.glob("*.py")}
    entry = source(name)
    assert entry.name == name and callable(entry.convert.command)
    assert entry.converter_class.__module__.startswith(f"converters.{name}.")
    assert {"PLAN", "write", "write_dataset", "release_constraints"} <= set(dir(entry.synth))

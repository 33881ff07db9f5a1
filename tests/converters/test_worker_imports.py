"""A conversion worker's start-up stays small (issue 36): a spawned worker does not import its parent's main
module (`hope-convert`: the CLI, typer's app and every source) nor torch, matplotlib or transformers, and
a converter defined in the main script still runs in workers."""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
HEAVY = ("torch", "matplotlib", "transformers")

# The parent is what the hope-convert console script is (its main module imports converters.cli); it sends a
# worker every registered source's Converter class (unpickling them imports each source's convert module,
# as a worker receiving that source's converter does) and lists the worker's modules. A plain spawned pool
# is the control: its worker re-imports the main module, so the listing would show it.
_PARENT = textwrap.dedent("""
    import json
    import sys
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    from converters.cli import main

    if __name__ == "__main__":
        from converters import registry, workers

        classes = tuple(entry.converter_class for entry in registry.sources())
        # the worker's modules and the name its main module was imported under
        listing = ("[sorted(__import__('sys').modules), "
                   "getattr(__import__('sys').modules['__main__'].__spec__, 'name', None)]")
        pool, _ = workers.start_pool(1, classes)
        lean, lean_main = pool.submit(eval, listing).result()
        pool.shutdown()
        with ProcessPoolExecutor(1, mp_context=get_context("spawn")) as plain:
            control, control_main = plain.submit(eval, listing).result()
        print(json.dumps({"parent": sorted(sys.modules), "lean": lean, "lean_main": lean_main, "control": control,
                          "sources": [c.__module__ for c in classes]}))
""")


def _top_level(modules: list[str]) -> set[str]:
    return {m.split(".")[0] for m in modules}


def test_a_spawned_worker_imports_only_what_its_converter_needs(tmp_path):
    script = tmp_path / "hope_convert_like.py"
    script.write_text(_PARENT)
    res = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert res.returncode == 0, res.stderr
    seen = json.loads(res.stdout.strip().splitlines()[-1])
    assert "converters.cli" in seen["parent"] and "converters.cli" in seen["control"]  # the control sees the main
    lean = set(seen["lean"])
    assert "converters.cli" not in lean and seen["lean_main"] == "converters.worker_main"
    assert not _top_level(seen["lean"]) & set(HEAVY), sorted(_top_level(seen["lean"]) & set(HEAVY))
    assert set(seen["sources"]) <= lean and len(seen["sources"]) >= 7  # every source's module, unpickled
    assert "converters.workers" in lean
    # every module the worker has is one the parent has too: nothing is imported for the worker's sake
    assert lean - {"__mp_main__"} <= set(seen["parent"]), sorted(lean - {"__mp_main__"} - set(seen["parent"]))


_MAIN_CONVERTER = textwrap.dedent("""
    import json
    import sys
    from pathlib import Path

    sys.path[:0] = [{root!r}]
    from tests.converters.test_convert import ToyConverter, _raw

    class MainToy(ToyConverter):  # lives in the main module: workers need it imported to unpickle it
        pass

    if __name__ == "__main__":
        import os

        from converters.conversion import run_conversion

        tmp = Path(sys.argv[1])
        raw = _raw(tmp, n_units=4, bad=False)
        report = run_conversion(MainToy(raw, {{"images": True}}), tmp / "out", workers=2, progress=False)
        pids = {{p.name: int(p.read_text()) for p in (raw / "pids").iterdir()}}
        print(json.dumps({{"converted": report.units_converted, "frames": report.frames, "parent": os.getpid(),
                          "pids": pids}}))
""")


def test_a_converter_defined_in_the_main_script_still_runs_in_workers(tmp_path):
    script = tmp_path / "main_converter.py"
    script.write_text(_MAIN_CONVERTER.format(root=str(ROOT)))
    res = subprocess.run([sys.executable, str(script), str(tmp_path)], capture_output=True, text=True,
                         cwd=ROOT, timeout=300)
    assert res.returncode == 0, res.stderr
    seen = json.loads(res.stdout.strip().splitlines()[-1])
    assert seen["converted"] == 4
    assert seen["frames"] == 2 * sum(4 + i for i in range(4))  # two cameras of 4 + i frames each (test_convert._raw)
    # every unit converts in a worker process, the first one (which sets the store's layout) included
    assert sorted(seen["pids"]) == [f"seq{i:02d}" for i in range(4)]
    assert all(pid != seen["parent"] for pid in seen["pids"].values())

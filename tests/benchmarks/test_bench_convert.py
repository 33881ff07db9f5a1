"""benchmarks/bench_convert.py: which rows it converts, and the release-sized JPEGs it swaps in per view."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import cv2
import numpy as np


def _bench():
    path = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_convert.py"
    spec = importlib.util.spec_from_file_location("bench_convert", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_convert"] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_every_registered_source_has_a_row_and_arctics_cropped_release_follows_its_full_one():
    from converters.registry import NAMES

    bench = _bench()
    keys, missing = bench.benchmarked_sources()
    assert set(keys) == set(bench.BENCH)  # every key names a registered source
    assert keys.index("arctic_cropped") == keys.index("arctic") + 1
    assert bench.registry_source("arctic_cropped") == "arctic" and bench.registry_source("pvdb") == "pvdb"
    by_hand = [n for n in NAMES if n not in {"opentouch", "pvdb", "dexycb", "arctic"} and n not in bench.SEPARATE]
    assert missing == by_hand
    spec = bench.BENCH["arctic_cropped"]
    assert spec.convert_args == ("--images", "cropped_images")
    # the converter derives the cropped egocentric K from misc.json's full size: 0.3 of it is view 0's size
    (_, (h0, w0, _)), _ = spec.jpeg_sizes
    assert (int(spec.camera_size[0] * 0.3), int(spec.camera_size[1] * 0.3)) == (w0, h0) == (840, 600)


def test_replace_jpegs_gives_each_view_its_release_size_and_distinct_bytes(tmp_path):
    bench = _bench()
    tree = tmp_path / "arctic_data" / "data"
    written = [tree / "cropped_images" / "s01" / "box_use_01" / str(view) / f"{n:05d}.jpg"
               for view in (0, 3) for n in (10, 11)]
    written.append(tree / "images" / "s01" / "box_use_01" / "0" / "00010.jpg")  # the full tree: not this row's
    for p in written:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"placeholder")
    assert bench.replace_jpegs(tmp_path, "arctic_cropped") == 4
    shapes = [cv2.imdecode(np.frombuffer(p.read_bytes(), np.uint8), cv2.IMREAD_COLOR).shape[:2] for p in written[:4]]
    assert shapes == [(600, 840)] * 2 + [(1000, 1000)] * 2
    assert all(p.stat().st_size <= 55 * 1.1 * 1024 for p in written[:4])  # the target, as _jpegs meets it
    assert len({p.read_bytes() for p in written[:4]}) == 4
    assert written[4].read_bytes() == b"placeholder"

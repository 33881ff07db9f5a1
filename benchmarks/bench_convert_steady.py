"""Conversion per core once a run's fixed costs are paid: the rate a full release sees (issue 36, item 2).

bench_convert divides a whole 1-worker run's CPU by its images. A run also pays costs that do not grow with the
data: the first use of each reader and of the MANO layer, creating the store, publishing it. On its small
datasets (PVDB: 180 images) those costs weigh as much as the images. Here each source is converted at two
sizes, with bench_convert's datasets, JPEGs and converter, in one warm process, each conversion the faster of
two. The steady rate, each row's value, is the extra images over the extra CPU seconds between the two sizes;
`small_images_per_s_per_core` is the small size's whole-run rate (warm), for comparison.
"""
from __future__ import annotations

import dataclasses
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

# frames per sequence (small, large) for each source; bench_convert's sequences and cameras
SIZES = {"arctic": (30, 90), "pvdb": (15, 60), "dexycb": (30, 120), "opentouch": (60, 240)}
QUICK_SIZES = {"pvdb": (4, 8), "opentouch": (10, 20)}
TARGET = 110  # images/s per core


def _convert_cpu(argv: list, out: Path) -> tuple[float, int]:
    """(CPU seconds, distinct images) of one 1-worker conversion into OUT, the faster of two."""
    from bench_convert import converter_of

    from converters.conversion import run_conversion
    from hope_data.store import open_store

    best = None
    for rep in range(2):
        store = out.with_name(f"{out.name}_{rep}")
        conv = converter_of([store if a == "STORE" else a for a in argv])
        c0 = time.process_time()
        run_conversion(conv, store, workers=1, progress=False)
        cpu = time.process_time() - c0
        best = cpu if best is None else min(best, cpu)
        images = open_store(store).manifest["counts"]["distinct_images"]
    return best, images


def run(quick: bool) -> list[dict]:
    import cv2
    import torch
    from bench_convert import BENCH, write_raw

    from hope_data.standin import write_standin_mano

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    rows = []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        write_standin_mano(tmp / "mano")
        for source, sizes in (QUICK_SIZES if quick else SIZES).items():
            spec = BENCH[source]
            measured = []
            for frames in sizes:
                BENCH[source] = dataclasses.replace(spec, frames=(frames, frames))
                try:
                    argv = write_raw(source, tmp / f"{source}{frames}" / "raw", tmp / "mano", quick)
                finally:
                    BENCH[source] = spec
                measured.append(_convert_cpu(argv, tmp / f"{source}{frames}" / "store"))
            (c1, n1), (c2, n2) = measured
            steady = (n2 - n1) / (c2 - c1) if c2 > c1 else float("nan")
            rows.append({"name": f"convert_steady_{source}", "value": steady, "unit": "images/s/core",
                         "reference": TARGET, "ratio": steady / TARGET, "target": f">= {TARGET}",
                         "small_images_per_s_per_core": n1 / c1, "images": [n1, n2], "cpu_s": [c1, c2],
                         "frames_per_sequence": list(sizes)})
    return rows


if __name__ == "__main__":
    import json

    for row in run("--quick" in sys.argv):
        extra = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in row.items()
                 if k not in ("name", "value", "unit")}
        print(f"{row['name']:<26} {row['value']:>10.2f} {row['unit']:<14} {json.dumps(extra)}")

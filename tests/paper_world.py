"""Tiny synthetic stores laid out as the real releases, for the Makefile's paper targets (test_make_paper.py).

Each source keeps its real split rule: OpenTouch's converter default (no split file: the paper's
proportions, a val part), PVDB's folders (train / val / test), DexYCB's s0 rule, and ARCTIC with
train and val only (its test subject is not released)."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from hope_model import demo

SIZE = replace(demo.SIZES["tiny"], frames=10, width=64, height=48, cameras=1, clip_len=5, stride=5)
# source: (sequences, the split each sequence is written to; None: the converter's own rule decides)
PLAN = {
    "opentouch": (12, None),  # 12 clips: 5 % val -> 1 clip, 10.4 % test -> 1 clip
    "pvdb": (3, ["train", "val", "test"]),
    # DexYCB's s0 rule on the sequence folders of one subject (03): every fifth is test; val exists only for
    # subjects 01-02, so this one-subject store has no val part (the test's configs validate without it)
    "dexycb": (10, None),
    "arctic": (3, ["train", "train", "val"]),  # no test: ARCTIC's test subject is not released
}


def build_stores(root: Path, mano_dir: Path, seed: int = 0, sources=tuple(PLAN), features: bool = True) -> dict[str, Path]:
    from converters.opentouch.synth import FULL_SCALE_KPA as OPENTOUCH_FULL_SCALE_KPA
    from converters.synth_datasets import plan_splits, write_dataset

    out = {}
    for source in sources:
        n, splits = PLAN[source]
        raw, store = root / "raw" / source, root / "stores" / source
        seqs = demo.make_world(source, n, SIZE, seed, mano_dir)
        estimates = "hope" if source in ("pvdb", "opentouch") else None
        ds = write_dataset(source, raw, seqs, mano_dir, estimates=estimates, splits=splits or plan_splits(n))
        argv = ds.commands(store)[0]
        if source == "opentouch":  # the converter's default split rule, not the writer's file
            i = argv.index("--split-file")
            del argv[i:i + 2]
        demo.cli_run(argv + ["--overwrite"])
        if features:
            demo.extract_standin_features(store)
        out[source] = store
    return out

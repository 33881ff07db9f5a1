"""Tiny synthetic stores laid out as the real releases, for the Makefile's paper targets (test_make_paper.py).

Each source keeps its real split rule: OpenTouch's converter default (no split file: the paper's
proportions, a val part), PVDB's folders (train / val / test), DexYCB's s0 rule, and ARCTIC with
train and val only (its test subject is not released)."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from converters import registry
from hope_apps import demo

SIZE = replace(demo.load_config().sizes["tiny"], frames=10, width=64, height=48, cameras=1, clip_len=5, stride=5)
# source: (sequences, the split each sequence is written to; None: the converter's own rule decides,
# options of the written conversion command that are left out so that it does)
PLAN = {
    "opentouch": (12, None, ("--split-file",)),  # 12 clips: 5 % val -> 1 clip, 10.4 % test -> 1 clip
    "pvdb": (3, ["train", "val", "test"], ()),
    # DexYCB's s0 rule on the sequence folders of one subject (03): every fifth is test; val exists only for
    # subjects 01-02, so this one-subject store has no val part (the test's configs validate without it)
    "dexycb": (10, None, ()),
    "arctic": (3, ["train", "train", "val"], ()),  # no test: ARCTIC's test subject is not released
}


def build_stores(root: Path, mano_dir: Path, seed: int = 0, sources=tuple(PLAN),
                 features: bool = True) -> dict[str, Path]:
    from converters.synth_datasets import plan_splits, write_dataset

    out = {}
    for source in sources:
        n, splits, left_out = PLAN[source]
        raw, store = root / "raw" / source, root / "stores" / source
        seqs = demo.make_world(source, n, SIZE, seed, mano_dir)
        estimates = "hope" if registry.source(source).reads_estimates else None
        ds = write_dataset(source, raw, seqs, mano_dir, estimates=estimates, splits=splits or plan_splits(n))
        argv = ds.commands(store)[0]
        for option in left_out:  # the converter's default rule, not the writer's file
            i = argv.index(option)
            del argv[i:i + 2]
        demo.cli_run(argv + ["--overwrite"])
        if features:
            demo.extract_standin_features(store)
        out[source] = store
    return out

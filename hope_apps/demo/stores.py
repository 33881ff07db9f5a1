"""The stores the demo trains on: per source, its synthetic dataset converted with its real converter through
`hope-convert`, the stand-in backbone's image features cached, webdataset shards packed and verified."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

from hope_apps.demo.config import DemoConfig, DemoSize, load_config
from hope_apps.demo.datasets import make_world, source_split_sizes, write_raw
from hope_apps.demo.stages import SourceResult, Timer, cli_run, shell_line


def build_source(source: str, root: Path, size: DemoSize, mano_dir: Path, seed: int, timer: Timer,
                 config: DemoConfig | None = None) -> tuple:
    """(SourceResult, the held-out sequences or None): a failed stage is recorded in the result."""
    config = config or load_config()
    result = SourceResult(source)
    raw, store = root / "raw" / source, root / "stores" / source
    shutil.rmtree(raw, ignore_errors=True)
    n_train, n_test = source_split_sizes(source, size, config)
    seqs = timer.run(f"{source}: synthesise", make_world, source, n_train + n_test, size, seed, mano_dir, config)
    if seqs is None:
        result.error = timer.stages[-1].note
        return result, None
    train, test = seqs[:n_train], seqs[n_train:]
    result.sequences = len(seqs)
    argv = timer.run(f"{source}: write raw layout", write_raw, source, raw, train, test, mano_dir, config)
    if argv is None:
        result.error = timer.stages[-1].note
        return result, None
    argv = [store if a == "STORE" else a for a in argv] + ["--overwrite"]
    result.command = shell_line("hope-convert", argv, root)
    steps = [("convert", cli_run, argv)]
    if size.use_rgb:  # before packing: a store's manifest changes with its features, and shards carry them
        steps.append(("stand-in image features", extract_standin_features, store))
    steps += [("pack shards", cli_run, ["pack", store, "--clip-len", size.clip_len, "--stride", size.stride]),
              ("verify shards", cli_run, ["verify", store])]
    for name, fn, arg in steps:
        if timer.run(f"{source}: {name}", fn, arg) is None and not timer.stages[-1].ok:
            result.error = timer.stages[-1].note
            return result, None
    result.ok, result.store = True, str(store)
    result.info = store_summary(store)
    return result, test


def extract_standin_features(store: Path) -> None:
    from hope_model.backbone import STANDIN_ID, extract_features

    extract_features(store, backbone_id=STANDIN_ID, progress=False)


def store_summary(store: Path) -> dict:
    from hope_data.store import open_store

    s = open_store(store)
    splits = {}
    for t in s.tracks:
        splits.setdefault(t.split, [0, 0])
        splits[t.split][0] += 1
        splits[t.split][1] += t.length
    pack = json.loads((store / "wds" / "pack.json").read_text()) if (store / "wds" / "pack.json").is_file() else {}
    shards = sum(len(json.loads(p.read_text()).get("shards", [])) for p in (store / "wds").glob("*/index.json"))
    has_pressure = s.manifest.get("counts", {}).get("vertex_frames_pressure_valid")
    return {"frames": int(s.num_frames), "tracks": len(s.tracks), "splits": splits,
            "pressure_unit": s.attrs.get("pressure_unit") if has_pressure else "contact only",
            "contact_rule": s.attrs.get("contact_rule"),
            "mano_origin": s.attrs.get("mano_origin"), "shards": shards, "pack": bool(pack) or shards > 0,
            "failed_units": s.manifest.get("failed_units", {})}

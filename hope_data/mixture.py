"""Training mixtures: a small JSON file naming stores, their sampling weights, every per-store
training setting (split, format, hand input, unit scale) and the exact manifest each was mixed from.
`hope-convert mix` writes it (and re-records it in place with --refresh); training reads it with
`load_mixture` and takes every per-store setting from it."""
from __future__ import annotations

import json
import math
import os
from datetime import datetime, timezone
from pathlib import Path
from typing import Annotated, Optional

import typer

from hope_data.errors import HopeError
from hope_data.store import _atomic_write_json, _is_url, open_store

MIXTURE_FORMAT = "hope-mixture"
MIXTURE_VERSION = 2  # 2: entries carry split, format, hand_input and unit_scale
READABLE_VERSIONS = (1, 2)
FORMATS = ("zarr", "wds")
# What a version-1 entry (path, weight and what was described) meant for training
SETTING_DEFAULTS = {"split": "train", "format": "zarr", "hand_input": "gt", "unit_scale": None}
SETTINGS = tuple(SETTING_DEFAULTS)


def _major(version: str) -> int:
    return int(str(version).split(".")[0])


def _pressure_labelled(manifest: dict) -> bool:
    parts = manifest.get("parts", [manifest])
    return any(p.get("counts", {}).get("vertex_frames_pressure_valid", 0) > 0 for p in parts)


def _estimate_sets(store) -> set[str]:
    """Estimate sets attached in every part of the store."""
    manifests = store.manifest.get("parts", [store.manifest])
    sets = [set((m.get("estimates") or {}).keys()) for m in manifests]
    return set.intersection(*sets) if sets else set()


def _describe(store, path: str) -> dict:
    from hope_data.shards import manifest_sha256
    from hope_data.validate import mano_standin_of

    attrs, manifest = store.attrs, store.manifest
    return {"path": str(path), "source": attrs.get("source"), "schema_version": manifest["schema_version"],
            "mano_standin": mano_standin_of(store),
            "pressure_unit": attrs.get("pressure_unit"), "pressure_labelled": _pressure_labelled(manifest),
            "contact_rule": attrs.get("contact_rule"), "mano_origin": attrs.get("mano_origin"),
            "tracks": len(store.tracks), "frames": store.num_frames, "manifest_sha256": manifest_sha256(path)}


def describe_store(path: str) -> dict:
    """What a mixture records about one store (opening it also refuses unreadable schema majors)."""
    return _describe(open_store(path), path)


def parse_unit_scale(value, where: str = "mixture"):
    """None, 'learned' or a positive finite number (kPa per store unit) from a mixture entry or the CLI
    ('none'/'null' -> None)."""
    if value is None or (isinstance(value, str) and value.strip().lower() in ("none", "null", "")):
        return None
    if isinstance(value, str) and value.strip().lower() == "learned":
        return "learned"
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = math.nan
    if isinstance(value, bool) or not math.isfinite(number) or number <= 0:
        raise HopeError(f"{where}: field 'unit_scale' is {value!r}; expected none, learned or a positive number "
                        "(kPa per store unit)")
    return number


def check_settings(store, entry: dict) -> None:
    """Refuse a per-store setting the store cannot serve: a split without tracks, shards that were never
    packed, an estimate set that is not attached, a unit scale on a kPa or contact-only store."""
    where = f"mixture: store {entry['path']}"
    split, fmt, hand_input = entry["split"], entry["format"], entry["hand_input"]
    if fmt not in FORMATS:
        raise HopeError(f"{where}: field 'format' is {fmt!r}, expected one of {', '.join(FORMATS)}")
    if split is not None and not any(t.split == split for t in store.tracks):
        have = sorted({t.split for t in store.tracks})
        raise HopeError(f"{where}: field 'split' is {split!r}, but the store has no track in it (splits: "
                        f"{', '.join(have) or 'none'}; --split all takes every track)")
    if fmt == "wds":
        from hope_data.shards import resolve_shards

        try:
            shards = resolve_shards(str(entry["path"]), split)
        except HopeError as exc:
            raise HopeError(f"{where}: field 'format' is 'wds' but the store has no shards ({exc})") from None
        if not shards:
            raise HopeError(f"{where}: field 'format' is 'wds' but the store has no shards of split {split!r}; "
                            "run `hope-convert pack` first")
    if hand_input != "gt" and hand_input not in _estimate_sets(store):
        have = sorted(_estimate_sets(store))
        raise HopeError(f"{where}: field 'hand_input' names estimate set {hand_input!r}, which the store lacks "
                        f"(attached: {', '.join(have) or 'none'}; or gt); attach it with `hope-convert attach-mano "
                        f"{entry['path']} --name {hand_input} ...`")
    scale = entry["unit_scale"]
    if scale is not None and not entry["pressure_labelled"]:
        raise HopeError(f"{where}: field 'unit_scale' is {scale!r}, but the store has no pressure labels "
                        "(contact only); give it --unit-scale none")
    if scale is not None and entry["pressure_unit"] == "kPa":
        raise HopeError(f"{where}: field 'unit_scale' is {scale!r}, but its pressure is already in kPa; "
                        "give it --unit-scale none")


def check_compatible(stores: list[dict]) -> None:
    """Refuse stores whose schema majors differ, whose pressure units cannot be reconciled, or that mix the
    generated stand-in hand with MANO (a store that used no MANO files, or an older mixture entry,
    has no say). A relative store meets kPa stores only through its recorded `unit_scale` ('learned'
    or kPa per store unit), which needs a kPa store (or a recorded number) to fix what a kPa is."""
    majors = {_major(s["schema_version"]) for s in stores}
    if len(majors) > 1:
        listing = ", ".join(f"{s['path']} (schema {s['schema_version']})" for s in stores)
        raise HopeError(f"mixture: field 'schema_version' has different majors across stores: {listing}")
    standin = {flag: [s["path"] for s in stores if s.get("mano_standin") is flag] for flag in (True, False)}
    if standin[True] and standin[False]:
        raise HopeError(f"mixture: field 'mano_standin' differs: {', '.join(standin[True])} made with the generated "
                        f"stand-in hand, {', '.join(standin[False])} with MANO; a stand-in hand is not MANO, so "
                        "these stores cannot be mixed (convert them all with your MANO files)")
    # A store without pressure labels contributes contact only, so its unit does not matter; one with a
    # unit_scale meets kPa through it.
    labelled = [s for s in stores if s["pressure_labelled"]]
    native = [s for s in labelled if s.get("unit_scale") is None]
    scaled = [s for s in labelled if s.get("unit_scale") is not None]
    units: dict[str, list[str]] = {}
    for s in native:
        units.setdefault(s["pressure_unit"], []).append(s["path"])
    hint = ("give each relative store a unit scale (hope-convert mix ... --unit-scale learned, or a number: kPa "
            "per store unit), convert it with an explicit kPa scale, or leave one out")
    if len(units) > 1:
        listing = "; ".join(f"{u}: {', '.join(paths)}" for u, paths in sorted(units.items(), key=str))
        raise HopeError(f"mixture: field 'pressure_unit' differs between pressure-labelled stores ({listing}); "
                        f"kPa and relative pressure cannot be mixed silently: {hint}")
    if scaled:
        other = [s["path"] for s in native if s["pressure_unit"] != "kPa"]
        if other:
            raise HopeError(f"mixture: field 'pressure_unit' of {', '.join(other)} is not kPa while other stores are "
                            f"scaled to kPa; kPa and relative pressure cannot be mixed silently: {hint}")
        if not native and not any(isinstance(s["unit_scale"], float) for s in scaled):
            raise HopeError("mixture: field 'unit_scale' is 'learned' for every pressure-labelled store; a learned "
                            "scale needs a kPa store (or a store with a number) to fix what a kPa is")


def model_unit(stores: list[dict]) -> str | None:
    """The unit the stores' pressure meets in training (None: contact only)."""
    labelled = [s for s in stores if s["pressure_labelled"]]
    if any(s.get("unit_scale") is not None for s in labelled):
        return "kPa"
    units = sorted({str(s["pressure_unit"]) for s in labelled})
    return units[0] if units else None


def _normalised(weights: list[float], n: int) -> list[float]:
    if not weights:
        return [1.0 / n] * n
    if len(weights) != n:
        raise HopeError(f"mixture: {len(weights)} --weight value(s) for {n} --store value(s); give one per store")
    if any(not math.isfinite(w) or w < 0 for w in weights) or sum(weights) <= 0:
        raise HopeError(f"mixture: field 'weight' must be finite, >= 0 and not all zero, got {weights}")
    total = sum(weights)
    return [w / total for w in weights]


def _per_store(values, n: int, option: str, default, *, only=None) -> list:
    """One value per store: none given -> the default; one -> every store (or those `only` marks, the
    others the default); n -> in store order."""
    values = list(values or [])
    if not values:
        return [default] * n
    if len(values) == 1:
        return [values[0] if only is None or only[i] else default for i in range(n)]
    if len(values) != n:
        raise HopeError(f"mixture: {len(values)} {option} value(s) for {n} --store value(s); give one for every store "
                        "or one per store")
    return values


def _portable(path: str, mixture_dir: Path) -> str:
    # Local stores are recorded relative to the mixture file, so a folder of both can be shared as is.
    return path if _is_url(path) else os.path.relpath(Path(path).resolve(), mixture_dir.resolve())


def write_mixture(out, stores: list[str], weights: list[float] | None = None, *, splits: list | None = None,
                  formats: list[str] | None = None, hand_inputs: list[str] | None = None,
                  unit_scales: list | None = None) -> dict:
    """Write (or overwrite) the mixture file `out`. Each per-store list holds one value per store, or one
    value for every store (a single unit scale goes to the relative pressure-labelled stores only);
    split None = every track."""
    out = Path(out)
    if not stores:
        raise HopeError("mixture: give at least one --store")
    n = len(stores)
    w = _normalised(list(weights or []), n)
    opened = [open_store(s) for s in stores]
    described = [_describe(st, s) for st, s in zip(opened, stores)]
    relative = [d["pressure_labelled"] and d["pressure_unit"] != "kPa" for d in described]
    if unit_scales and len(unit_scales) == 1 and n > 1 and parse_unit_scale(unit_scales[0]) is not None \
            and not any(relative):
        raise HopeError(f"mixture: --unit-scale {unit_scales[0]} given, but no store has relative pressure labels "
                        "(a unit scale converts a relative store's pressure to kPa)")
    settings = {
        "split": _per_store(splits, n, "--split", "train"),
        "format": _per_store(formats, n, "--format", "zarr"),
        "hand_input": _per_store(hand_inputs, n, "--hand-input", "gt"),
        "unit_scale": [parse_unit_scale(v, f"mixture: store {s}") for v, s in
                       zip(_per_store(unit_scales, n, "--unit-scale", None, only=relative), stores)],
    }
    entries = []
    for i, (st, d) in enumerate(zip(opened, described)):
        entry = {**d, **{k: settings[k][i] for k in SETTINGS}, "weight": w[i]}
        check_settings(st, entry)
        entries.append(entry)
    check_compatible(entries)
    mixture = {"format": MIXTURE_FORMAT, "version": MIXTURE_VERSION,
               "schema_major": _major(described[0]["schema_version"]),
               "pressure_unit": model_unit(entries),
               "created": datetime.now(timezone.utc).isoformat(),
               "stores": [{**e, "path": _portable(e["path"], out.parent)} for e in entries]}
    out.parent.mkdir(parents=True, exist_ok=True)
    _atomic_write_json(out, mixture)
    return mixture


def _read(path: Path) -> dict:
    try:
        mixture = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise HopeError(f"{path}: no such mixture file") from None
    except ValueError as e:
        raise HopeError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(mixture, dict) or mixture.get("format") != MIXTURE_FORMAT:
        got = mixture.get("format") if isinstance(mixture, dict) else None
        raise HopeError(f"{path}: field 'format' is {got!r}, expected {MIXTURE_FORMAT!r}")
    if mixture.get("version") not in READABLE_VERSIONS:
        raise HopeError(f"{path}: field 'version' is {mixture.get('version')!r}; this toolkit reads "
                        f"{', '.join(map(str, READABLE_VERSIONS))}")
    return mixture


def stale_stores(mixture: dict) -> list[tuple[dict, str]]:
    """(entry, its manifest's sha256 now) of every store of a loaded mixture whose manifest changed."""
    from hope_data.shards import manifest_sha256

    out = []
    for s in mixture["stores"]:
        now = manifest_sha256(s["path"])
        if now != s["manifest_sha256"]:
            out.append((s, now))
    return out


def load_mixture(path, check: bool = True) -> dict:
    """Read a mixture file; store paths come back resolved and every entry carries split, format,
    hand_input and unit_scale (a version-1 file's entries get train, zarr, gt and none, what they meant).
    `check` refuses a store changed since mixing."""
    path = Path(path)
    mixture = _read(path)
    stores = mixture.get("stores")
    if not isinstance(stores, list) or not stores:
        raise HopeError(f"{path}: field 'stores' is missing or empty")
    for i, s in enumerate(stores):
        if not isinstance(s, dict):
            raise HopeError(f"{path}: field 'stores[{i}]' is not a mapping")
        for key in ("path", "weight", "manifest_sha256", "schema_version", "pressure_unit"):
            if key not in s:
                raise HopeError(f"{path}: a store entry lacks field '{key}'")
        if mixture["version"] >= 2:
            for key in SETTINGS:
                if key not in s:
                    raise HopeError(f"{path}: store entry {s['path']} lacks field '{key}'")
        for key, default in SETTING_DEFAULTS.items():
            s.setdefault(key, default)
        s["unit_scale"] = parse_unit_scale(s["unit_scale"], f"{path}: store {s['path']}")
        s.setdefault("pressure_labelled", True)
        if not _is_url(s["path"]) and not Path(s["path"]).is_absolute():
            s["path"] = str((path.parent / s["path"]).resolve())
    if abs(sum(s["weight"] for s in stores) - 1.0) > 1e-6:
        raise HopeError(f"{path}: field 'weight' does not sum to 1 over the stores")
    check_compatible(stores)
    if check:
        stale = stale_stores(mixture)
        if stale:
            s, now = stale[0]
            more = f" (and {len(stale) - 1} more store(s))" if len(stale) > 1 else ""
            raise HopeError(f"{path}: store {s['path']}{more}: field 'manifest_sha256' no longer matches its "
                            f"manifest.json (recorded {s['manifest_sha256'][:12]}, now {now[:12]}: the store changed "
                            "since mixing, e.g. by hope-features extract or attach-mano); re-record it with "
                            f"`hope-convert mix {path} --refresh` (keeps weights and settings) or re-run your mix command")
    return mixture


def refresh_mixture(path) -> tuple[dict, list[str]]:
    """Re-describe every store of the mixture file `path` (same weights and settings), check it again and
    write the file in place; returns (mixture, one line per store saying what changed)."""
    path = Path(path)
    old = load_mixture(path, check=False)
    stores = old["stores"]
    new = write_mixture(path, [s["path"] for s in stores], [s["weight"] for s in stores],
                        splits=[s["split"] for s in stores], formats=[s["format"] for s in stores],
                        hand_inputs=[s["hand_input"] for s in stores], unit_scales=[s["unit_scale"] for s in stores])
    lines = []
    for before, after in zip(stores, new["stores"]):
        if before["manifest_sha256"] == after["manifest_sha256"]:
            lines.append(f"unchanged  {after['path']}")
            continue
        changed = [f"{k} {before.get(k)} -> {after.get(k)}" for k in ("schema_version", "tracks", "frames",
                                                                      "pressure_unit", "mano_origin")
                   if before.get(k) is not None and before.get(k) != after.get(k)]
        lines.append(f"re-recorded  {after['path']}  (manifest {before['manifest_sha256'][:12]} -> "
                     f"{after['manifest_sha256'][:12]}{'; ' + ', '.join(changed) if changed else ''})")
    return new, lines


def _entry_line(s: dict) -> str:
    if not s["pressure_labelled"]:
        pressure = "contact only"
    elif s.get("unit_scale") is None:
        pressure = f"pressure {s['pressure_unit']}"
    else:
        how = "learned" if s["unit_scale"] == "learned" else f"x {s['unit_scale']:g}"
        pressure = f"pressure {s['pressure_unit']} -> kPa {how}"
    split = "all tracks" if s["split"] is None else f"split {s['split']}"
    return (f"{s['weight']:.3f}  {s['path']}  ({s['source']}, {split}, {s['format']}, hand input {s['hand_input']}, "
            f"{pressure}{', STAND-IN hand, not MANO' if s.get('mano_standin') else ''})")


def mix_command(
    out: Annotated[Path, typer.Argument(help="Mixture file to write (JSON); an existing one is replaced.")],
    store: Annotated[Optional[list[str]], typer.Option("--store", help="A HOPE store (path or URL); repeat per "
                                                       "store.")] = None,
    weight: Annotated[Optional[list[float]], typer.Option("--weight", help="Sampling weight of the matching "
                                                          "--store (normalised; default equal).")] = None,
    split: Annotated[Optional[list[str]], typer.Option("--split", help="Track split to train on: one for every "
                                                       "store or one per --store ('all': every track; default "
                                                       "train).")] = None,
    fmt: Annotated[Optional[list[str]], typer.Option("--format", help="zarr (random access) or wds (its packed "
                                                     "shards, streamed): one for every store or one per --store "
                                                     "(default zarr).")] = None,
    hand_input: Annotated[Optional[list[str]], typer.Option("--hand-input", help="MANO input: gt (the store's own "
                                                            "mano_*) or an attached estimate set's name, e.g. hawor: "
                                                            "one for every store or one per --store (default gt).")] = None,
    unit_scale: Annotated[Optional[list[str]], typer.Option("--unit-scale", help="How a relative store's pressure "
                                                            "meets kPa: learned, or a number (kPa per store unit); "
                                                            "none for kPa and contact-only stores. One value goes "
                                                            "to every relative store; or give one per --store.")] = None,
    refresh: Annotated[bool, typer.Option("--refresh", help="Re-record the stores OUT lists (their manifests' "
                                          "sha256, counts) in place, keeping weights and settings; give no "
                                          "--store.")] = False,
    check: Annotated[bool, typer.Option("--check", help="Only check that no store of OUT changed since mixing "
                                        "(exit 1 naming each that did).")] = False,
) -> None:
    """Write a training mixture: stores, sampling weights and every per-store training setting (split, format,
    hand input, unit scale), which hope-train takes from it. Schema majors must agree, and pressure units
    unless a relative store has a --unit-scale. After a store changes (hope-features extract, attach-mano),
    re-record it with `hope-convert mix OUT --refresh`."""
    try:
        if refresh or check:
            if store or weight or split or fmt or hand_input or unit_scale:
                raise HopeError(f"mixture: --{'refresh' if refresh else 'check'} works on the stores and settings "
                                f"{out} records; give no --store, --weight, --split, --format, --hand-input or "
                                "--unit-scale (to change them, run the mix command again)")
            if check and not refresh:
                mixture = load_mixture(out, check=False)
                stale = stale_stores(mixture)
                for s, now in stale:
                    typer.echo(f"changed  {s['path']}  (manifest {s['manifest_sha256'][:12]} -> {now[:12]})", err=True)
                if stale:
                    typer.echo(f"{out}: {len(stale)} store(s) changed since mixing; re-record with "
                               f"`hope-convert mix {out} --refresh`", err=True)
                    raise typer.Exit(1)
                typer.echo(f"{out}: all {len(mixture['stores'])} store(s) unchanged since mixing")
                return
            mixture, lines = refresh_mixture(out)
            for line in lines:
                typer.echo(line)
            typer.echo(f"refreshed {out}")
            return
        existed = out.exists()
        mixture = write_mixture(out, list(store or []), weight,
                                splits=[None if s == "all" else s for s in split or []], formats=fmt,
                                hand_inputs=hand_input, unit_scales=unit_scale)
    except HopeError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    for s in mixture["stores"]:
        typer.echo(_entry_line(s))
    typer.echo(f"{'replaced' if existed else 'wrote'} {out}")

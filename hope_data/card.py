"""The dataset card (README.md) that travels with every store: what it is, where it came from,
what may be done with it, how its labels were made, and how to check that it arrived intact."""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import yaml

REDISTRIBUTION = {
    "allowed": "the source licence allows sharing this derived store under the same terms; pass this card on with it",
    "not_allowed": "do NOT publish or pass on this store; share it only with people who hold their own licence "
                   "to the source, or let them convert their own copy",
    "unknown": "not established: treat it as not allowed until you have checked the source licence",
}
MANO_ORIGINS = {
    "ground_truth": " (ground-truth parameters from the source)",
    "hawor": " (estimated by HaWoR, not ground truth)",
    "wilor": " (estimated by WiLoR, not ground truth)",
    "hamer": " (estimated by HaMeR, not ground truth)",
    "keypoint_fit": " (fitted to keypoints, not ground truth)",
}


STANDIN_WARNING = (
    "> **WARNING: made with the generated STAND-IN hand, not MANO** (store attribute `mano_standin: true`). "
    "Its hand shape, vertex positions and every label lifted onto it are synthetic: fine for testing "
    "pipelines, meaningless as hand data. Do not train or report on it as MANO.")
# Hub licence identifiers (https://huggingface.co/docs/hub/repositories-licenses) a source licence may name.
HUB_LICENCES = {"apache-2.0", "mit", "bsd-2-clause", "bsd-3-clause", "c-uda", "cc0-1.0", "cc-by-2.0", "cc-by-2.5",
                "cc-by-3.0", "cc-by-4.0", "cc-by-sa-3.0", "cc-by-sa-4.0", "cc-by-nc-2.0", "cc-by-nc-3.0",
                "cc-by-nc-4.0", "cc-by-nd-4.0", "cc-by-nc-nd-3.0", "cc-by-nc-nd-4.0", "cc-by-nc-sa-2.0",
                "cc-by-nc-sa-3.0", "cc-by-nc-sa-4.0", "cdla-sharing-1.0", "cdla-permissive-1.0",
                "cdla-permissive-2.0", "odc-by", "odbl", "pddl", "gpl-3.0", "lgpl-3.0", "unlicense"}
SIZE_CATEGORIES = [(1e3, "n<1K"), (1e4, "1K<n<10K"), (1e5, "10K<n<100K"), (1e6, "100K<n<1M"), (1e7, "1M<n<10M"),
                   (1e8, "10M<n<100M"), (1e9, "100M<n<1B"), (1e10, "1B<n<10B"), (1e11, "10B<n<100B"),
                   (1e12, "100B<n<1T")]


def hub_licence(lic: dict) -> dict:
    """The Hub's `license` keys for a store's licence record (`other` + name + link when not a Hub id)."""
    slug = re.sub(r"[^a-z0-9.]+", "-", str(lic.get("name") or "unknown").lower()).strip("-.")
    if slug in HUB_LICENCES or slug == "unknown":
        return {"license": slug}
    out = {"license": "other", "license_name": slug[:80] or "unknown"}
    if lic.get("url"):
        out["license_link"] = lic["url"]
    return out


def size_category(n: int) -> str:
    return next((name for limit, name in SIZE_CATEGORIES if n < limit), "n>1T")


def hub_split(name: str) -> str:
    return name.replace("-", "_")  # the Hub's split names are \w+


# -- column types for the Hub (Hugging Face `datasets` feature YAML) ------------------------------
def json_type(value):
    """Type of a JSON value: a dtype name, ("list", item type) or {key: type} (a struct)."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "bool"
    if isinstance(value, int):
        return "int64"
    if isinstance(value, float):
        return "float64"
    if isinstance(value, str):
        return "string"
    if isinstance(value, list):
        item = "null"
        for v in value:
            item = merge_json_types(item, json_type(v))
        return ("list", item)
    if isinstance(value, dict):
        return {str(k): json_type(v) for k, v in value.items()}
    raise ValueError(f"not a JSON value: {type(value).__name__}")


def merge_json_types(a, b):
    """One type that holds values of both (a missing struct key or a null is allowed); ValueError if none."""
    if a is None or a == b or a == "null":
        return b
    if b is None or b == "null":
        return a
    if isinstance(a, str) and isinstance(b, str) and {a, b} == {"int64", "float64"}:
        return "float64"
    if isinstance(a, tuple) and isinstance(b, tuple):
        return ("list", merge_json_types(a[1], b[1]))
    if isinstance(a, dict) and isinstance(b, dict):
        return {k: merge_json_types(a.get(k), b.get(k)) for k in {**a, **b}}
    raise ValueError(f"JSON types {a!r} and {b!r} conflict")


def _hf_inner(t):
    if isinstance(t, str):
        return t
    if isinstance(t, tuple):
        return {"list": _hf_inner(t[1])}
    return [_hf_field(k, v) for k, v in t.items()]


def _hf_field(name: str, t) -> dict:
    if isinstance(t, str):
        return {"name": name, "dtype": t}
    if isinstance(t, tuple):
        return {"name": name, "list": _hf_inner(t[1])}
    return {"name": name, "struct": [_hf_field(k, v) for k, v in t.items()]}


def hf_features(pack: dict, meta_type) -> list[dict]:
    """Every column the Hub's webdataset builder makes of a clip: arrays as nested lists, JPEGs as images."""
    def array(entry: dict):
        t = np.dtype(entry["dtype"]).name
        for _ in entry["shape"]:
            t = ("list", t)
        return t

    from hope_data.schema import FRAME_FIELDS

    clip_len = pack["clip_len"]
    cols = [_hf_field("__key__", "string"), _hf_field("__url__", "string")]
    cols += [_hf_field(f"{name}.npy", array({"dtype": spec.dtype.str, "shape": [clip_len, *spec.tail_shape]}))
             for name, spec in FRAME_FIELDS.items()]
    for feats in pack.get("features", {}).values():
        for key in ("patch_tokens", "patch_scale"):
            if key in feats:
                cols.append(_hf_field(feats[key]["member"], array(feats[key])))
    cols.append(_hf_field("json", meta_type))
    width = max(2, len(str(clip_len - 1)))
    cols += [_hf_field(f"frame_{i:0{width}d}.jpg", "image") for i in range(clip_len)]
    return cols


# -- the Parquet export for the Hub (written by hope_data.hub, `hope-convert export-hub`) --------------
HUB_DIR = "hub"          # `hope-convert export-hub STORE` writes STORE/hub; an unpacked store's card points there
HUB_FRAMES = "data"      # one row per frame: <HUB_FRAMES>/<split>.parquet, then <split>-00001.parquet, ...
HUB_TRACKS = "tracks"    # one row per track (the episodes table): <HUB_TRACKS>/<split>.parquet
HUB_FRAME_IDS = [
    ("track_index", "int32", (), None, "row of this frame's track in the `tracks` config (the store's track index)"),
    ("track_id", "string", (), None, "the track's id (one hand, one camera, one sequence)"),
    ("sequence", "string", (), None, "the source sequence"),
    ("split", "string", (), None, "the store's split name"),
    ("side", "string", (), None, "hand side: right or left"),
    ("camera", "string", (), None, "camera id"),
    ("frame_index", "int32", (), None, "frame number within the track (0-based)"),
    ("store_frame", "int64", (), None, "frame number in the store's frames.zarr (its frame axis)"),
    ("image", "image", (), None,
     "the frame's JPEG exactly as stored (never re-encoded); null where the frame has none"),
]
HUB_TRACK_COLUMNS = [
    ("track_index", "int32", (), None, "the store's track index (`track_index` of the frames)"),
    ("track_id", "string", (), None, "the track's id"),
    ("sequence", "string", (), None, "the source sequence"),
    ("split", "string", (), None, "the store's split name"),
    ("side", "string", (), None, "hand side: right or left"),
    ("camera", "string", (), None, "camera id"),
    ("start", "int64", (), None, "the track's first frame in the store's frames.zarr (`store_frame` of frame 0)"),
    ("length", "int64", (), None, "frames in the track (rows of the frames config with this track_index)"),
    ("frames_with_image", "int64", (), None, "frames of the track that have an image"),
    ("frames_with_mano", "int64", (), None, "frames of the track whose mano_valid is true"),
    ("source_meta", "string", (), None, "the track's source metadata, as a JSON object"),
]


def hub_frame_columns(pressure_unit: str | None = None) -> list[tuple]:
    """(name, dtype, fixed shape, unit, meaning) of every column of the frames table: ids, image, schema fields.

    float16 store fields become float32 (exact: every float16 is a float32; NaN stays NaN)."""
    from hope_data.schema import FRAME_FIELDS

    cols = list(HUB_FRAME_IDS)
    for name, spec in FRAME_FIELDS.items():
        dtype = "float32" if spec.dtype == np.float16 else spec.dtype.name
        unit = pressure_unit if name == "pressure" and pressure_unit else spec.unit
        cols.append((name, dtype, tuple(spec.tail_shape), unit, spec.description))
    return cols


def hub_yaml_features(columns) -> list[dict]:
    """The card's `dataset_info.features` of (name, dtype, shape, ...) columns: fixed-length lists, images."""
    out = []
    for name, dtype, shape, *_ in columns:
        t: object = dtype
        for n in reversed(shape[1:]):
            t = {"sequence": t, "length": n}
        out.append({"name": name, "dtype": dtype} if not shape else {"name": name, "sequence": t, "length": shape[0]})
    return out


def hub_json_features(columns) -> dict:
    """The same types as `datasets` stores them in a Parquet file's `huggingface` schema metadata."""
    out = {}
    for name, dtype, shape, *_ in columns:
        t = {"_type": "Image"} if dtype == "image" else {"dtype": dtype, "_type": "Value"}
        for n in reversed(shape):
            t = {"feature": t, "length": n, "_type": "Sequence"}
        out[name] = t
    return out


def hub_configs(splits, base: str = "") -> list[dict]:
    """`configs` of the export: frames per split (default) and the tracks table per split (`tracks`).

    Each split names its first file literally (`data/<split>.parquet`) before the glob of the others
    (`data/<split>-*.parquet`, which does not match it): `datasets` ignores a glob that matches nothing, but a
    missing literal path stops it with "Unable to find '<path>'", so a store not exported yet says which
    file is missing instead of "No (supported) data files found"."""
    names = sorted({hub_split(s) for s in splits})
    return [{"config_name": config, "data_files": [{"split": s, "path": [f"{base}{folder}/{s}.parquet",
                                                                         f"{base}{folder}/{s}-*.parquet"]}
                                                   for s in names]}
            for config, folder in (("default", HUB_FRAMES), (HUB_TRACKS, HUB_TRACKS))]


def _hub_meta(attrs: dict) -> dict:
    """The Hub's licence, name and tags of a store or of its export."""
    standin = bool(attrs.get("mano_standin"))
    return {**hub_licence(attrs.get("licence", {})),
            "pretty_name": f"HOPE {attrs['source']} ({attrs.get('source_release', '?')})"
                           + (" - STAND-IN HAND, NOT MANO" if standin else ""),
            "task_categories": ["image-to-3d", "robotics"],
            "tags": list(dict.fromkeys(["hope", "hand-object-interaction", "pressure-estimation", "contact-estimation",
                                        "mano", attrs["source"], *(["stand-in-hand-not-mano", "synthetic"] if standin
                                                                   else [])]))}


def front_matter(manifest: dict, pack: dict | None, meta_type) -> str:
    """The Hub's YAML metadata: licence, task, size, name, tags and, once packed, the shard configs."""
    meta = _hub_meta(manifest["attrs"])
    packed = {name: s for name, s in (pack or {}).get("splits", {}).items() if s.get("samples")}
    # Before packing the examples are frames; afterwards, the clips the Hub's loader yields.
    meta["size_categories"] = [size_category(sum(s["samples"] for s in packed.values()) if pack is not None
                                             else manifest["counts"]["frames"])]
    if packed:
        meta["configs"] = [{"config_name": "default", "data_files": [
            {"split": hub_split(name), "path": f"wds/{name}/*.tar"} for name in sorted(packed)]}]
        # num_bytes: the shards' size (the Hub wants the field; `datasets` checks only num_examples)
        info = {"splits": [{"name": hub_split(name), "num_bytes": s.get("bytes", 0), "num_examples": s["samples"]}
                           for name, s in sorted(packed.items())]}
        if meta_type is not None:
            info = {"features": hf_features(pack, meta_type), **info}
        meta["dataset_info"] = info
    else:
        # zarr is nothing `datasets` can read: without configs it would list zarr.json files as rows. Point at
        # the typed export instead (`hope-convert export-hub STORE` writes it into STORE/hub); until it exists,
        # load_dataset(STORE) stops with "Unable to find 'STORE/hub/data/<split>.parquet'".
        meta["configs"] = hub_configs(manifest["counts"]["splits"], f"{HUB_DIR}/")
        meta["dataset_info"] = [
            {"config_name": "default", "features": hub_yaml_features(hub_frame_columns(manifest["attrs"].get(
                "pressure_unit")))},
            {"config_name": HUB_TRACKS, "features": hub_yaml_features(HUB_TRACK_COLUMNS)}]
    return "---\n" + yaml.safe_dump(meta, sort_keys=False, allow_unicode=True, width=1000) + "---\n"


def _shard_lines(pack: dict) -> list[str]:
    lines = ["## Webdataset shards", "",
             f"- Clips of {pack['clip_len']} consecutive frames of one track, starting every {pack['stride']} frames "
             "(clips never cross tracks); `wds/<split>/index.json` lists each shard's size and sha256 and a "
             "digest of every clip (xxh3-128), checked before a clip is used.",
             "", "| split | clips | shards |", "|---|---|---|"]
    lines += [f"| {name} | {s['samples']} | {s['shards']} |" for name, s in sorted(pack.get("splits", {}).items())]
    lines.append("")
    for bid, f in sorted(pack.get("features", {}).items()):
        shape = f["patch_tokens"]["shape"]
        lines.append(f"- Cached `{bid}` patch tokens in every clip: `{f['patch_tokens']['member']}` ({f['precision']}, "
                     f"{shape[1]} patches x {shape[2]} channels per frame)"
                     + (f" with per-token scales `{f['patch_scale']['member']}`; float = int8 x scale"
                        if f["precision"] == "int8" else ""))
    lines += [
        "- Members per clip: `<field>.npy` for every schema field, `json` (track, start, source frames, store "
        "attributes) and `frame_NN.jpg` for each frame that has an image (a frame without one has no member).",
        "- Read with the toolkit: `hope_data.shards.ClipStream([\"STORE\"])` (checks every clip, splits by node and "
        "DataLoader worker). With Hugging Face `datasets`: `datasets.load_dataset(\"STORE\")` uses the `configs` "
        "above; it decodes `.npy` members with `allow_pickle=False`, and a frame without an image is `None`. "
        "With stock `webdataset`: set `WDS_SECURE=1` (its default decoders would unpickle `.pyd`/`.pickle` members "
        "of an untrusted shard; these shards hold none) and run `hope-convert verify` first: it does not check "
        "digests.",
        "- One typed row per frame instead of clips (columns that do not depend on `--clip-len`): "
        "`hope-convert export-hub STORE OUT` writes Parquet that `datasets.load_dataset(\"OUT\")` reads.",
    ]
    return lines


def _unpacked_hub_lines() -> list[str]:
    return [
        "## Loading with Hugging Face `datasets`", "",
        "- The frames are zarr arrays, which `datasets` cannot read. **Run `hope-convert export-hub STORE` first**: "
        f"it writes a typed Parquet export into `STORE/{HUB_DIR}/` (one row per frame, named columns, the JPEGs as "
        "stored), which the `configs` above point at; then `datasets.load_dataset(\"STORE\")` gives the frames and "
        "`load_dataset(\"STORE\", \"tracks\")` one row per track. Until then `load_dataset(\"STORE\")` stops with "
        f"`Unable to find '.../{HUB_DIR}/{HUB_FRAMES}/<split>.parquet'`.",
        "- `hope-convert export-hub STORE OUT` writes the export elsewhere (its own README.md says how to push it to "
        "the Hub); `hope-convert pack STORE` writes webdataset shards of clips instead.",
        "- With the toolkit: `hope_data.open_store(\"STORE\")` (`.clip`, `.tracks`, `.read`).",
    ]


def _fmt_rule(rule: dict) -> str:
    if rule.get("kind") == "force":
        return f"contact = pressure > {rule['threshold']} {rule['unit']} where pressure is valid"
    if rule.get("kind") == "distance":
        thr = rule.get("threshold_mm", rule.get("threshold"))
        unit = "mm" if "threshold_mm" in rule else rule.get("unit", "")
        return f"contact = unsigned hand-vertex to object-surface distance < {thr} {unit} (HACO protocol)"
    return "no contact labels"


def _coverage_line(name: str, coverage) -> str:
    cov = np.asarray(coverage or [], dtype=float)
    seen = cov[cov > 0]
    if not seen.size:
        return f"- {name}: no vertex is labelled"
    return (f"- {name}: {seen.size} / {cov.size} vertices labelled in some frame; among them the labelled fraction "
            f"of frames is {seen.min():.2f} min, {seen.mean():.2f} mean, {seen.max():.2f} max")


def _units(attrs: dict) -> list[str]:
    from hope_data.schema import FRAME_FIELDS

    lines = []
    for name, spec in FRAME_FIELDS.items():
        unit = attrs["pressure_unit"] if name == "pressure" else spec.unit
        if unit:
            lines.append(f"| `{name}` | {spec.dtype} | {', '.join(spec.dims)} | {unit} |")
    return ["| array | dtype | dimensions | unit |", "|---|---|---|---|", *lines]


def card_text(manifest: dict, pack: dict | None = None, meta_type=None) -> str:
    """The card of a store; `pack` (wds/pack.json's record) adds the shards and the Hub's configs.

    `meta_type`: the merged `json_type` of every clip's json member (the Hub's column types).
    """
    a = manifest["attrs"]
    c = manifest["counts"]
    lic = a.get("licence", {})
    conv = a.get("converter", {})
    redistribution = lic.get("redistribution", "unknown")
    lines = [
        front_matter(manifest, pack, meta_type),
        f"# HOPE store: {a['source']} ({a.get('source_release', '?')})",
        "",
        *([STANDIN_WARNING, ""] if a.get("mano_standin") else []),
        f"Per-vertex hand pressure and contact labels on the 778 MANO vertices, converted from `{a['source']}` "
        f"release `{a.get('source_release', '?')}` into HOPE schema v{manifest['schema_version']}.",
        "",
        "## Licence and redistribution",
        "",
        f"- Source licence: {lic.get('name', 'unknown')} {lic.get('url', '')}".rstrip(),
        f"- Redistribution of this derived store: **{redistribution}**: "
        f"{REDISTRIBUTION.get(redistribution, REDISTRIBUTION['unknown'])}",
    ]
    if lic.get("note"):
        lines.append(f"- {lic['note']}")
    lines += [
        "- MANO: this store holds MANO *parameters* only, never MANO model data; posing them needs your own "
        "licensed MANO files (https://mano.is.tue.mpg.de).",
        "",
        "## Labels, rules and units",
        "",
        f"- Pressure unit: `{a['pressure_unit']}`"
        + (" (uncalibrated: larger = more pressure within this source only; never mix with kPa)"
           if a["pressure_unit"] == "relative" else ""),
        f"- Contact rule: {_fmt_rule(a['contact_rule'])}",
        f"- MANO origin: `{a['mano_origin']}`{MANO_ORIGINS.get(a['mano_origin'], '')}",
        f"- Images: `{a.get('image_mode', '?')}`",
        "- Validity: a label counts only where its mask (`pressure_valid`, `contact_valid`, `mano_valid`) is true; "
        "elsewhere pressure is 0 and `object_distance_mm` is NaN.",
    ]
    if a.get("distance_clamp_mm") is not None:
        lines.append(f"- `object_distance_mm` clamped at {a['distance_clamp_mm']} mm")
    for note in a.get("assumptions", []):
        lines.append(f"- Assumption: {note}")
    lines += ["", *_units(a), "", "## Counts", "",
              f"- {c['tracks']} tracks, {c['frames']} frames ({c['frames_with_image']} with an image, "
              f"{c['frames_with_mano']} with MANO parameters); sides: "
              + (", ".join(f"{k} {v}" for k, v in sorted(c.get("sides", {}).items())) or "none"),
              f"- Vertex-frames: {c['vertex_frames_pressure_valid']} pressure-labelled, "
              f"{c['vertex_frames_contact_valid']} contact-labelled, {c['vertex_frames_in_contact']} in contact",
              ]
    if c.get("mean_valid_pressure") is not None:
        lines.append(f"- Labelled pressure: mean {c['mean_valid_pressure']:.4g}, max {c['max_valid_pressure']:.4g} "
                     f"{a['pressure_unit']}")
    lines += ["", "| split | tracks | frames |", "|---|---|---|"]
    for name, s in sorted(c["splits"].items()):
        lines.append(f"| {name} | {s['tracks']} | {s['frames']} |")
    lines += ["", "## Label coverage", "",
              f"- Vertices ever supervised: pressure {c['vertices_with_pressure_labels']} / 778, "
              f"contact {c['vertices_with_contact_labels']} / 778",
              _coverage_line("Pressure", c.get("coverage_pressure")),
              _coverage_line("Contact", c.get("coverage_contact")),
              "- Per-vertex values: `hope-convert info` prints them; `manifest.json` holds them under `counts`."]
    if pack is not None:
        lines += ["", *_shard_lines(pack)]
    if not any(s.get("samples") for s in (pack or {}).get("splits", {}).values()):
        lines += ["", *_unpacked_hub_lines()]
    if manifest.get("failed_units"):
        lines += ["", "## Units that failed to convert", ""]
        lines += [f"- `{u}`: {why}" for u, why in sorted(manifest["failed_units"].items())]
    lines += [
        "",
        "## Provenance",
        "",
        f"- Written {a.get('created', '?')} by `{conv.get('name', '?')}` {conv.get('version', '')} "
        f"(git {conv.get('git_commit', 'unknown')})",
        "- Exact arguments, checksums of the MANO files used (never the files) and of raw inputs where cheap:",
        "",
        "```json",
        json.dumps({"arguments": conv.get("arguments"), "mano_files": a.get("mano_files", {}),
                    "raw_checksums": manifest.get("raw_checksums", {})}, indent=1, sort_keys=True),
        "```",
        "",
        "## Checking what you received",
        "",
        "- `hope-convert verify STORE_OR_URL` recomputes every checksum in `manifest.json` and in each "
        "`wds/<split>/index.json` (this card, once rewritten by `pack`, is vouched for by `wds/pack.json`); "
        "`hope-convert validate STORE` also checks schema, masks and ranges.",
        "- Nothing in a store or its shards is a pickle; readers refuse pickles, links and unknown members.",
        "",
        "## How to cite",
        "",
        f"- The source: {a.get('citation') or 'cite the paper of ' + a['source'] + ' ' + a.get('source_release', '')}",
        "- The label format and lifting: Jeon, Kim, Joo, \"HOPE: Hand-Object Pressure Estimation from Monocular "
        "Videos\".",
        "",
    ]
    return "\n".join(lines)


def write_card(out: Path, manifest: dict) -> None:
    Path(out, "README.md").write_text(card_text(manifest), encoding="utf-8")


def _column_rows(columns) -> list[str]:
    rows = ["| column | type | unit | meaning |", "|---|---|---|---|"]
    for name, dtype, shape, unit, meaning in columns:
        t = "Image (JPEG bytes)" if dtype == "image" else dtype + "".join(f"[{n}]" for n in shape)
        rows.append(f"| `{name}` | {t} | {unit or ''} | {meaning} |")
    return rows


def hub_card_text(attrs: dict, record: dict) -> str:
    """The README.md of a Parquet export (`record`: its export.json without `files`): the Hub's YAML
    (configs for frames and tracks, declared features and split sizes) and how to load, push and check it."""
    splits = record["splits"]
    frame_cols = hub_frame_columns(attrs.get("pressure_unit"))

    def info(config: str, columns, count: str) -> dict:
        return {"config_name": config, "features": hub_yaml_features(columns),
                "splits": [{"name": s["hub_split"], "num_bytes": s[f"{count}_bytes"], "num_examples": s[count]}
                           for _, s in sorted(splits.items())]}

    meta = {**_hub_meta(attrs), "size_categories": [size_category(sum(s["frames"] for s in splits.values()))],
            "configs": hub_configs(splits),
            "dataset_info": [info("default", frame_cols, "frames"), info(HUB_TRACKS, HUB_TRACK_COLUMNS, "tracks")]}
    lic = attrs.get("licence", {})
    redistribution = lic.get("redistribution", "unknown")
    rule = attrs.get("contact_rule", {})
    lines = [
        "---\n" + yaml.safe_dump(meta, sort_keys=False, allow_unicode=True, width=1000) + "---\n",
        f"# HOPE {attrs['source']} ({attrs.get('source_release', '?')}): frames and tracks as Parquet",
        "",
        *([STANDIN_WARNING, ""] if attrs.get("mano_standin") else []),
        "Per-vertex hand pressure and contact labels on the 778 MANO vertices, one typed row per frame, exported "
        f"by `hope-convert export-hub` from a HOPE store (schema v{record['schema_version']}, manifest sha256 "
        f"`{record.get('store_manifest_sha256') or '?'}`). The store's own card (its README.md) has the full counts, "
        "label coverage and provenance.",
        "",
        "## Licence and redistribution",
        "",
        f"- Source licence: {lic.get('name', 'unknown')} {lic.get('url', '')}".rstrip(),
        f"- Redistribution of this derived data: **{redistribution}**: "
        f"{REDISTRIBUTION.get(redistribution, REDISTRIBUTION['unknown'])}",
        *([f"- {lic['note']}"] if lic.get("note") else []),
        "- MANO: MANO *parameters* only, never MANO model data; posing them needs your own licensed MANO files "
        "(https://mano.is.tue.mpg.de).",
        "",
        "## Loading",
        "",
        "```python",
        "import datasets",
        "frames = datasets.load_dataset(\"OUT\")            # one split per store split, one row per frame",
        "tracks = datasets.load_dataset(\"OUT\", \"tracks\")  # one row per track (the episodes table)",
        "raw = frames[\"train\"].cast_column(\"image\", datasets.Image(decode=False))  # JPEG bytes instead of PIL",
        "```",
        "",
        "- Without this card the types travel in every file's schema metadata: "
        "`datasets.load_dataset(\"parquet\", data_files={\"train\": [\"OUT/data/train.parquet\", "
        "\"OUT/data/train-*.parquet\"]})` (a split's first file, then the rest of its files, if any); pandas, "
        "polars, DuckDB and pyarrow read the files as they are.",
        f"- Frames of one track are consecutive rows, in frame order; `track_index` joins them to `tracks`. "
        f"Pressure unit: `{attrs.get('pressure_unit', '?')}`; contact rule: {_fmt_rule(rule)}; MANO origin: "
        f"`{attrs.get('mano_origin', '?')}`{MANO_ORIGINS.get(attrs.get('mano_origin'), '')}.",
        "- Validity: a label counts only where its mask (`pressure_valid`, `contact_valid`, `mano_valid`) is true; "
        "elsewhere pressure is 0 and `object_distance_mm` is NaN (stored as float16 in the store, exported as the "
        "same values in float32).",
        "",
        "### Frames (config `default`)",
        "",
        *_column_rows(frame_cols),
        "",
        "### Tracks (config `tracks`)",
        "",
        *_column_rows(HUB_TRACK_COLUMNS),
        "",
        "## Splits and files",
        "",
        "| split | tracks | frames | frames with an image | files |",
        "|---|---|---|---|---|",
        *[f"| {name} | {s['tracks']} | {s['frames']} | {s['frames_with_image']} | {len(s['files'])} |"
          for name, s in sorted(splits.items())],
        "",
        f"- Row groups of at most {record['arguments']['rows_per_group']} frames, files of at most about "
        f"{record['arguments']['max_file_mb']:g} MB, `{record['arguments']['compression']}` compression.",
        "",
        "## Pushing to the Hugging Face Hub",
        "",
    ]
    if redistribution != "allowed":
        lines += [f"> **Redistribution is `{redistribution}`: do not push this export to a public repository.** "
                  "A private repository shared only with people who hold their own licence to the source is the "
                  "most the terms may allow; check them first.", ""]
    lines += [
        "```python",
        "from huggingface_hub import HfApi",
        "api = HfApi()  # after `hf auth login` (or HF_TOKEN)",
        "api.create_repo(\"ORG/NAME\", repo_type=\"dataset\", private=True, exist_ok=True)",
        "api.upload_folder(folder_path=\"OUT\", repo_id=\"ORG/NAME\", repo_type=\"dataset\")",
        "```",
        "",
        "- `upload_folder` keeps every file byte for byte: this card (its configs and features drive the Hub's "
        "viewer and `load_dataset(\"ORG/NAME\")`), the Parquet files and export.json with their checksums.",
        "- Or with `datasets`: `datasets.load_dataset(\"OUT\").push_to_hub(\"ORG/NAME\", private=True)` and "
        "`datasets.load_dataset(\"OUT\", \"tracks\").push_to_hub(\"ORG/NAME\", config_name=\"tracks\", private=True)`; "
        "it rewrites the Parquet files (same values and JPEG bytes) and the card, so export.json's checksums no "
        "longer describe what was pushed: prefer `upload_folder` to share the export as written.",
        "",
        "## Checking what you received",
        "",
        "- `export.json` lists the size and sha256 of every file (this card included) and the split counts; "
        "`hope_data.hub.export_defects(\"OUT\")` recomputes them (an empty list: intact).",
        "",
        "## Provenance",
        "",
        f"- Exported {record.get('created', '?')} from the store `{Path(str(record.get('store', '?'))).name}`; "
        "arguments:",
        "",
        "```json",
        json.dumps(record.get("arguments", {}), indent=1, sort_keys=True),
        "```",
        "",
        "## How to cite",
        "",
        f"- The source: {attrs.get('citation') or 'cite the paper of ' + attrs['source'] + ' '}"
        f"{'' if attrs.get('citation') else attrs.get('source_release', '')}",
        "- The label format and lifting: Jeon, Kim, Joo, \"HOPE: Hand-Object Pressure Estimation from Monocular "
        "Videos\".",
        "",
    ]
    return "\n".join(lines)

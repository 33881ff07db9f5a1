"""The dataset card (README.md) that travels with every store: what it is, where it came from,
what may be done with it, how its labels were made, and how to check that it arrived intact."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import yaml

# hope_data.hub and hope_data.shards import the Hub's names from here (json_type, merge_json_types, HUB_*, ...)
from hope_data.hub_metadata import (HUB_DIR, HUB_FRAME_IDS, HUB_FRAMES, HUB_LICENCES, HUB_TRACK_COLUMNS,  # noqa: F401
                                    HUB_TRACKS, SIZE_CATEGORIES, _hub_meta, hf_features, hub_configs,
                                    hub_frame_columns, hub_json_features, hub_licence, hub_split, hub_yaml_features,
                                    json_type, merge_json_types, size_category)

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
    if rule.get("kind") == "transfer":
        return (f"contact = {rule.get('name', 'an object-side contact map carried onto the hand')}: object points with "
                f"value {rule.get('comparison', '>=')} {rule.get('object_threshold')} mark the MANO vertices within "
                f"{rule.get('radius_mm')} mm")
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
    lines = [
        front_matter(manifest, pack, meta_type),
        f"# HOPE store: {a['source']} ({a.get('source_release', '?')})",
        "",
        *([STANDIN_WARNING, ""] if a.get("mano_standin") else []),
        f"Per-vertex hand pressure and contact labels on the 778 MANO vertices, converted from `{a['source']}` "
        f"release `{a.get('source_release', '?')}` into HOPE schema v{manifest['schema_version']}.",
        "",
        *_licence_lines(a.get("licence", {}), "store"),
        "- MANO: this store holds MANO *parameters* only, never MANO model data; posing them needs your own "
        "licensed MANO files (https://mano.is.tue.mpg.de).",
        "",
        *_label_lines(a),
        "", *_units(a), "",
        *_count_lines(c, a),
        "",
        *_coverage_lines(c),
    ]
    if pack is not None:
        lines += ["", *_shard_lines(pack)]
    if not any(s.get("samples") for s in (pack or {}).get("splits", {}).values()):
        lines += ["", *_unpacked_hub_lines()]
    if manifest.get("failed_units"):
        lines += ["", "## Units that failed to convert", ""]
        lines += [f"- `{u}`: {why}" for u, why in sorted(manifest["failed_units"].items())]
    lines += ["", *_provenance_lines(manifest)]
    return "\n".join(lines)


def _licence_lines(lic: dict, what: str) -> list[str]:
    """The licence section of a card; `what` is the derived thing it describes ("store", "data")."""
    redistribution = lic.get("redistribution", "unknown")
    return [
        "## Licence and redistribution",
        "",
        f"- Source licence: {lic.get('name', 'unknown')} {lic.get('url', '')}".rstrip(),
        f"- Redistribution of this derived {what}: **{redistribution}**: "
        f"{REDISTRIBUTION.get(redistribution, REDISTRIBUTION['unknown'])}",
        *([f"- {lic['note']}"] if lic.get("note") else []),
    ]


def _label_lines(a: dict) -> list[str]:
    """How a store's labels were made: unit, contact rule, MANO origin, images, validity, assumptions."""
    lines = [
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
    return lines


def _count_lines(c: dict, a: dict) -> list[str]:
    """Tracks, frames, vertex-frames and labelled pressure of a store, and its splits."""
    lines = ["## Counts", "",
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
    return lines


def _coverage_lines(c: dict) -> list[str]:
    return ["## Label coverage", "",
            f"- Vertices ever supervised: pressure {c['vertices_with_pressure_labels']} / 778, "
            f"contact {c['vertices_with_contact_labels']} / 778",
            _coverage_line("Pressure", c.get("coverage_pressure")),
            _coverage_line("Contact", c.get("coverage_contact")),
            "- Per-vertex values: `hope-convert info` prints them; `manifest.json` holds them under `counts`."]


def _provenance_lines(manifest: dict) -> list[str]:
    """Provenance, how to check what was received and how to cite: the end of a store's card."""
    a = manifest["attrs"]
    conv = a.get("converter", {})
    return [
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
    frame_cols = hub_frame_columns(attrs.get("pressure_unit"))
    lic = attrs.get("licence", {})
    lines = [
        _hub_export_front_matter(attrs, record["splits"], frame_cols),
        f"# HOPE {attrs['source']} ({attrs.get('source_release', '?')}): frames and tracks as Parquet",
        "",
        *([STANDIN_WARNING, ""] if attrs.get("mano_standin") else []),
        "Per-vertex hand pressure and contact labels on the 778 MANO vertices, one typed row per frame, exported "
        f"by `hope-convert export-hub` from a HOPE store (schema v{record['schema_version']}, manifest sha256 "
        f"`{record.get('store_manifest_sha256') or '?'}`). The store's own card (its README.md) has the full counts, "
        "label coverage and provenance.",
        "",
        *_licence_lines(lic, "data"),
        "- MANO: MANO *parameters* only, never MANO model data; posing them needs your own licensed MANO files "
        "(https://mano.is.tue.mpg.de).",
        "",
        *_hub_loading_lines(attrs),
        "",
        *_hub_table_lines(record, frame_cols),
        "",
        *_hub_push_lines(lic.get("redistribution", "unknown")),
        "",
        *_hub_provenance_lines(attrs, record),
    ]
    return "\n".join(lines)


def _hub_export_front_matter(attrs: dict, splits: dict, frame_cols) -> str:
    """The export card's YAML: configs for frames and tracks, their declared features and split sizes."""
    def info(config: str, columns, count: str) -> dict:
        return {"config_name": config, "features": hub_yaml_features(columns),
                "splits": [{"name": s["hub_split"], "num_bytes": s[f"{count}_bytes"], "num_examples": s[count]}
                           for _, s in sorted(splits.items())]}

    meta = {**_hub_meta(attrs), "size_categories": [size_category(sum(s["frames"] for s in splits.values()))],
            "configs": hub_configs(splits),
            "dataset_info": [info("default", frame_cols, "frames"), info(HUB_TRACKS, HUB_TRACK_COLUMNS, "tracks")]}
    return "---\n" + yaml.safe_dump(meta, sort_keys=False, allow_unicode=True, width=1000) + "---\n"


def _hub_loading_lines(attrs: dict) -> list[str]:
    rule = attrs.get("contact_rule", {})
    return [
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
    ]


def _hub_table_lines(record: dict, frame_cols) -> list[str]:
    """The columns of both tables, the splits and the files."""
    return [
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
          for name, s in sorted(record["splits"].items())],
        "",
        f"- Row groups of at most {record['arguments']['rows_per_group']} frames, files of at most about "
        f"{record['arguments']['max_file_mb']:g} MB, `{record['arguments']['compression']}` compression.",
    ]


def _hub_push_lines(redistribution: str) -> list[str]:
    lines = ["## Pushing to the Hugging Face Hub", ""]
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
    ]
    return lines


def _hub_provenance_lines(attrs: dict, record: dict) -> list[str]:
    """How to check the export, where it came from and how to cite: the end of the export's card."""
    return [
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

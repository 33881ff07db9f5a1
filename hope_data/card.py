"""The dataset card (README.md) that travels with every store: what it is, where it came from,
what may be done with it, how its labels were made, and how to check that it arrived intact."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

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


def card_text(manifest: dict) -> str:
    a = manifest["attrs"]
    c = manifest["counts"]
    lic = a.get("licence", {})
    conv = a.get("converter", {})
    redistribution = lic.get("redistribution", "unknown")
    lines = [
        f"# HOPE store: {a['source']} ({a.get('source_release', '?')})",
        "",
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
        "`wds/<split>/index.json`; `hope-convert validate STORE` also checks schema, masks and ranges.",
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

"""The dataset card (README.md) that travels with every store: what it is, where it came from,
what may be done with it, and how its labels were made."""
from __future__ import annotations

import json
from pathlib import Path


def _fmt_rule(rule: dict) -> str:
    if rule.get("kind") == "force":
        return f"contact = pressure > {rule['threshold']} {rule['unit']} where pressure is valid"
    if rule.get("kind") == "distance":
        thr = rule.get("threshold_mm", rule.get("threshold"))
        unit = "mm" if "threshold_mm" in rule else rule.get("unit", "")
        return f"contact = unsigned hand-vertex to surface distance < {thr} {unit} (HACO protocol)"
    return "no contact labels"


def card_text(manifest: dict) -> str:
    a = manifest["attrs"]
    c = manifest["counts"]
    lic = a.get("licence", {})
    conv = a.get("converter", {})
    lines = [
        f"# HOPE store: {a['source']} ({a.get('source_release', '?')})",
        "",
        f"Schema v{manifest['schema_version']}. Written {a.get('created', '?')} by `{conv.get('name', '?')}` "
        f"{conv.get('version', '')} (git {conv.get('git_commit', 'unknown')}).",
        "",
        "## Licence",
        "",
        f"- Source licence: {lic.get('name', 'unknown')} {lic.get('url', '')}".rstrip(),
        f"- Redistribution of this derived store: **{lic.get('redistribution', 'unknown')}**",
    ]
    if lic.get("note"):
        lines.append(f"- {lic['note']}")
    lines += [
        "- MANO: this store holds MANO *parameters* only, never MANO model data; posing them needs your own "
        "licensed MANO files.",
        "",
        "## Labels and units",
        "",
        f"- Pressure unit: `{a['pressure_unit']}`",
        f"- Contact rule: {_fmt_rule(a['contact_rule'])}",
        f"- MANO origin: `{a['mano_origin']}`",
        f"- Images: `{a.get('image_mode', '?')}`",
    ]
    if a.get("distance_clamp_mm") is not None:
        lines.append(f"- `object_distance_mm` clamped at {a['distance_clamp_mm']} mm")
    for note in a.get("assumptions", []):
        lines.append(f"- Assumption: {note}")
    lines += [
        "",
        "## Counts",
        "",
        f"- {c['tracks']} tracks, {c['frames']} frames ({c['frames_with_image']} with an image, "
        f"{c['frames_with_mano']} with MANO parameters)",
        f"- Vertices ever supervised: pressure {c['vertices_with_pressure_labels']} / 778, "
        f"contact {c['vertices_with_contact_labels']} / 778",
        f"- Vertex-frames: {c['vertex_frames_pressure_valid']} pressure-labelled, "
        f"{c['vertex_frames_contact_valid']} contact-labelled, {c['vertex_frames_in_contact']} in contact",
        "",
        "| split | tracks | frames |",
        "|---|---|---|",
    ]
    for name, s in sorted(c["splits"].items()):
        lines.append(f"| {name} | {s['tracks']} | {s['frames']} |")
    if manifest.get("failed_units"):
        lines += ["", "## Units that failed to convert", ""]
        lines += [f"- `{u}`: {why}" for u, why in sorted(manifest["failed_units"].items())]
    lines += [
        "",
        "## Provenance",
        "",
        "```json",
        json.dumps({"arguments": conv.get("arguments"), "mano_files": a.get("mano_files", {}),
                    "raw_checksums": manifest.get("raw_checksums", {})}, indent=1, sort_keys=True),
        "```",
        "",
        "## How to cite",
        "",
        a.get("citation") or "Cite the source dataset's paper and the HOPE paper (Jeon, Kim, Joo).",
        "",
    ]
    return "\n".join(lines)


def write_card(out: Path, manifest: dict) -> None:
    Path(out, "README.md").write_text(card_text(manifest), encoding="utf-8")

"""`hope-convert info`: what a store holds, in a few lines a person reads."""
from __future__ import annotations

import json
from collections import Counter

import numpy as np

from hope_data.store import open_store
from hope_data.validate import mano_standin_of, store_warnings


def _coverage_line(name: str, cov: np.ndarray) -> str:
    q = np.quantile(cov, [0.0, 0.5, 1.0])
    return (f"  {name:9s} vertices labelled in any frame: {int((cov > 0).sum())}/778; "
            f"per-vertex fraction of frames min {q[0]:.3f} median {q[1]:.3f} max {q[2]:.3f}")


def info_text(path) -> str:
    store = open_store(path)
    manifests = store.manifest.get("parts", [store.manifest])
    a = store.attrs
    lines = [f"{path}: HOPE store, schema {store.manifest['schema_version']}, source {a['source']} "
             f"({a.get('source_release', '?')})" + (f", {len(manifests)} parts" if len(manifests) > 1 else "")]
    frames = sum(m["counts"]["frames"] for m in manifests)
    tracks = sum(m["counts"]["tracks"] for m in manifests)
    lines.append(f"counts: {tracks} tracks, {frames} frames, "
                 f"{sum(m['counts']['frames_with_image'] for m in manifests)} images, "
                 f"{sum(m['counts']['frames_with_mano'] for m in manifests)} frames with MANO")
    splits: dict[str, list[int]] = {}
    for m in manifests:
        for k, v in m["counts"]["splits"].items():
            s = splits.setdefault(k, [0, 0])
            s[0] += v["tracks"]
            s[1] += v["frames"]
    lines.append("splits: " + ", ".join(f"{k} {v[0]} tracks / {v[1]} frames" for k, v in sorted(splits.items())))
    labelled = sum(m["counts"].get("vertex_frames_pressure_valid", 0) for m in manifests) > 0
    pressure = f"pressure {a['pressure_unit']}" if labelled else "contact only (no pressure labels)"
    lines.append(f"units: {pressure}; contact rule {json.dumps(a['contact_rule'])}; "
                 f"MANO origin {a['mano_origin']}; images {a.get('image_mode')}")
    standin = mano_standin_of(store)
    lines.append("MANO files: " + ("GENERATED STAND-IN HAND, NOT MANO (mano_standin: true)" if standin else
                                   "MANO (mano_standin: false)" if standin is False else "none used"))
    palm = a.get("palm_side")
    if isinstance(palm, dict) and palm:
        lines.append("palm side (from the MANO joints): " + "; ".join(
            f"{side} {rec.get('palmar_vertices')} palmar vertices, normal {rec.get('normal')}"
            for side, rec in sorted(palm.items()) if isinstance(rec, dict)))
    lines.append(f"MANO left model: {a.get('mano_left_model', 'fixed (not recorded)')}")
    source = a.get(a.get("source"))  # the source's own attributes (e.g. "opentouch": lifting rules)
    source = source if isinstance(source, dict) else {}
    if "pressure_valid" in source:
        lines.append(f"pressure_valid: {source['pressure_valid']}")
    bridge = source.get("bridge") if isinstance(source.get("bridge"), dict) else {}
    if "mano_vertices_per_taxel" in bridge:  # OpenTouch: how the taxel patches overlap (the paper: 38 and 73.7 %)
        lines.append(f"taxel bridge: {bridge['subdiv_vertices_per_taxel']:g} subdivided vertices per taxel patch, "
                     f"{100 * bridge['subdiv_vertices_in_several_taxels']:.1f} % of them in several taxels (the paper's "
                     f"figures: 38 and 73.7 %); on MANO {bridge['mano_vertices_per_taxel']:g} vertices per patch, "
                     f"{100 * bridge['palmar_vertices_in_several_taxels']:.1f} % of the covered palmar ones in several")
    lines += _track_notes(store.tracks, source)
    for note in a.get("assumptions", []):
        lines.append(f"assumption: {note}")
    conv = a.get("converter", {})
    lines.append(f"provenance: {conv.get('name')} {conv.get('version')} git {conv.get('git_commit')}, "
                 f"created {a.get('created')}, arguments {json.dumps(conv.get('arguments'), sort_keys=True)}")
    n = np.array([m["counts"]["frames"] for m in manifests], dtype=float)[:, None]
    cov_p = (np.array([m["counts"]["coverage_pressure"] for m in manifests]) * n).sum(0) / max(n.sum(), 1)
    cov_c = (np.array([m["counts"]["coverage_contact"] for m in manifests]) * n).sum(0) / max(n.sum(), 1)
    lines.append("label coverage:")
    lines.append(_coverage_line("pressure", cov_p))
    lines.append(_coverage_line("contact", cov_c))
    failed = {u: w for m in manifests for u, w in m.get("failed_units", {}).items()}
    if failed:
        lines.append(f"failed sequences: {len(failed)}")
        lines += [f"  {u}: {w}" for u, w in sorted(failed.items())]
    # the stand-in is said once, on the "MANO files" line above
    lines += [f"warning: {w}" for part in getattr(store, "parts", [store]) for w in store_warnings(part, standin=False)]
    return "\n".join(lines)


def _track_notes(tracks, source_attrs: dict, listed: int = 20) -> list[str]:
    """Dead taxels with their rule, frames masked for bad raw values, tracks skipped in conversion."""
    lines = []
    dead = Counter(tuple(t.meta["dead_taxels"]) for t in tracks if "dead_taxels" in t.meta)
    if dead:
        rule = source_attrs.get("dead_taxel_rule", {})
        lines.append(f"dead taxels (rule {rule.get('name', '?')}: {rule.get('rule', 'see the converter')}):")
        lines += [f"  {', '.join(k) or 'none'}: {n} track(s)" for k, n in sorted(dead.items())]
    masked = Counter()
    for t in tracks:
        for kind, frames in t.meta.get("masked_frames", {}).items():
            masked[kind] += len(frames)
    if masked:
        lines.append("frames masked for NaN/absurd raw values: " +
                     ", ".join(f"{k} {n}" for k, n in sorted(masked.items())))
    skipped = {k: v for t in tracks for k, v in t.meta.get("skipped_tracks", {}).items()}
    if skipped:
        lines.append(f"skipped tracks: {len(skipped)}")
        lines += [f"  {k}: {skipped[k]}" for k in sorted(skipped)[:listed]]
        if len(skipped) > listed:
            lines.append(f"  ... {len(skipped) - listed} more")
    return lines

"""`hope-convert info`: what a store holds, in a few lines a person reads."""
from __future__ import annotations

import json

import numpy as np

from hope_data.store import open_store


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
    lines.append(f"units: pressure {a['pressure_unit']}; contact rule {json.dumps(a['contact_rule'])}; "
                 f"MANO origin {a['mano_origin']}; images {a.get('image_mode')}")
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
    return "\n".join(lines)

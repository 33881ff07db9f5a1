"""The colours of per-vertex labels: contact, pressure through a colour map, coverage fractions, no label."""
from __future__ import annotations

import numpy as np

CONTACT_RGB = np.array([0.86, 0.08, 0.10])  # contact vertices
NO_CONTACT_RGB = np.array([0.80, 0.84, 0.90])  # labelled, not in contact
UNLABELLED_RGB = np.array([0.45, 0.45, 0.45])  # no label at this vertex (outside the validity mask)
PRESSURE_CMAP = "YlOrRd"  # light at zero, so unloaded skin stays readable next to the grey of "no label"
OVERLAY_ALPHA = 0.45  # translucent: the image's hand shows through
OUTLINE_RGB = (40, 220, 255)  # the projected mesh's silhouette: a colour no label uses
CONTACT_LEGEND = (("contact", CONTACT_RGB), ("no contact", NO_CONTACT_RGB), ("no label", UNLABELLED_RGB))


def contact_colors(contact: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """(V,) bool contact (and optional validity) -> (V, 3) RGB in [0, 1]."""
    contact = np.asarray(contact, bool)
    out = np.where(contact[:, None], CONTACT_RGB, NO_CONTACT_RGB)
    if valid is not None:
        out[~np.asarray(valid, bool)] = UNLABELLED_RGB
    return out


def pressure_colors(pressure: np.ndarray, vmax: float, valid: np.ndarray | None = None,
                    cmap: str = PRESSURE_CMAP) -> np.ndarray:
    """(V,) pressure -> (V, 3) RGB through a colour map over [0, vmax]; unlabelled vertices grey."""
    from matplotlib import colormaps

    x = np.clip(np.asarray(pressure, np.float64) / max(float(vmax), 1e-12), 0.0, 1.0)
    out = colormaps[cmap](x)[:, :3]
    if valid is not None:
        out[~np.asarray(valid, bool)] = UNLABELLED_RGB
    return out


def fraction_colors(fraction: np.ndarray, cmap: str = "viridis") -> np.ndarray:
    """(V,) value in [0, 1] (e.g. label coverage) -> (V, 3) RGB; exactly 0 is grey (never labelled)."""
    from matplotlib import colormaps

    f = np.clip(np.asarray(fraction, np.float64), 0.0, 1.0)
    out = colormaps[cmap](f)[:, :3]
    out[f <= 0] = UNLABELLED_RGB
    return out


def vertex_colors_for(frame: dict, pressure_unit: str, vmax: float) -> np.ndarray:
    """Pressure colours where pressure is labelled, else contact colours (one frame's labels)."""
    colors = contact_colors(frame["contact"], frame["contact_valid"])
    pv = np.asarray(frame["pressure_valid"], bool)
    if pv.any():
        colors[pv] = pressure_colors(frame["pressure"], vmax)[pv]
        colors[pv & np.asarray(frame["contact"], bool) & (frame["pressure"] <= 0)] = CONTACT_RGB
    return colors

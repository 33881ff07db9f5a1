"""Hand-side contact from ContactPose's object-side thermal contact map (../shared/formats/contactpose.md section 7).

The published transfer rule (scripts/data_analysis/hand_contact_prob.py, the paper's Fig. 5a): the map's raw
values go through ``texture_proc`` (utilities/misc.py); object points whose value is >= 0.4 are in contact;
each marks the MANO vertices open3d's ``search_hybrid_vector_3d(point, 0.015, 10)`` returns over the hand's
vertices: the (at most) 10 nearest with squared distance below 15 mm squared. Those MANO vertices are in contact.
open3d returns the nearest first and leaves ties unspecified; here a tie at the cap goes to the lower vertex index.

"Not seen": a raw value of exactly 0 means the thermal camera did not observe that object point (not "no
contact"). Such a point could have been in contact, and had it been, the rule would have marked the MANO vertices
it reaches. So a MANO vertex that some unobserved point would mark is not valid unless an observed contact point
marks it: an unobserved value never produces a negative label. Every other vertex is a valid negative (no object
point, observed or not, can mark it).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from converters.contactpose.release import TEXTURE_A, TRANSFER_MAX_NEIGHBOURS, TRANSFER_RADIUS_M, TRANSFER_THRESHOLD

_EXTRA_CANDIDATES = 6  # nearest candidates fetched beyond the cap, so that ties at the cap are seen


class DegenerateMap(ValueError):
    """texture_proc is undefined: every observed value is equal (its logistic divides by max - min)."""


def texture_proc(raw: np.ndarray, a: float = TEXTURE_A) -> np.ndarray:
    """ContactPose's rescaling of a contact map, on a copy (the original edits its input in place): over the
    observed values (> 0) the logistic that maps their minimum to ``a`` and their maximum to ``1 - a``; 0 stays 0.
    Same arithmetic as utilities/misc.py, so thresholds fall on the same side."""
    colors = np.array(raw, dtype=np.float64)
    idx = colors > 0
    ci = colors[idx]
    if len(ci) == 0:
        return colors
    x1, y1 = ci.min(), a
    x2, y2 = ci.max(), 1 - a
    if x1 == x2:
        raise DegenerateMap(f"every observed value is {x1!r}")
    lna = np.log((1 - y1) / y1)
    lnb = np.log((1 - y2) / y2)
    k = (lnb - lna) / (x1 - x2)
    mu = (x2 * lna - x1 * lnb) / (lna - lnb)
    ci = np.exp(k * (ci - mu)) / (1 + np.exp(k * (ci - mu)))
    colors[idx] = ci
    return colors


def marked_vertices(points: np.ndarray, hand_vertices: np.ndarray, radius_m: float = TRANSFER_RADIUS_M,
                    max_neighbours: int = TRANSFER_MAX_NEIGHBOURS) -> np.ndarray:
    """(V,) bool: the hand vertices that some point marks, each point marking the (at most) ``max_neighbours``
    nearest hand vertices with squared distance < radius**2 (float64; ties at the cap to the lower index)."""
    from scipy.spatial import cKDTree

    hand = np.asarray(hand_vertices, np.float64)
    points = np.asarray(points, np.float64).reshape(-1, 3)
    out = np.zeros(len(hand), bool)
    if not len(points):
        return out
    k = min(max_neighbours + _EXTRA_CANDIDATES, len(hand))
    _, idx = cKDTree(hand).query(points, k=k, distance_upper_bound=radius_m * (1 + 1e-6))
    idx = idx.reshape(len(points), k)
    found = idx < len(hand)
    safe = np.where(found, idx, 0)
    d2 = ((hand[safe] - points[:, None, :]) ** 2).sum(-1)  # exact squared distances, as open3d compares them
    ok = found & (d2 < radius_m * radius_m)
    # order each point's candidates by (squared distance, index) and keep the first max_neighbours that qualify
    key_d = np.where(ok, d2, np.inf)
    order = np.lexsort((np.where(ok, safe, len(hand)), key_d), axis=1)
    ranked_ok = np.take_along_axis(ok, order, 1)
    ranked_idx = np.take_along_axis(safe, order, 1)
    # a point whose every fetched candidate qualifies may have more (tied) ones beyond them: decided exactly below
    full = ok.all(axis=1) & (k < len(hand))
    keep = ranked_ok & (np.cumsum(ranked_ok, axis=1) <= max_neighbours) & ~full[:, None]
    out[ranked_idx[keep]] = True
    for p in np.flatnonzero(full):
        d2_all = ((hand - points[p]) ** 2).sum(-1)
        inside = np.flatnonzero(d2_all < radius_m * radius_m)
        out[inside[np.lexsort((inside, d2_all[inside]))][:max_neighbours]] = True
    return out


@dataclass
class TransferLabels:
    contact: np.ndarray  # (V,) bool
    valid: np.ndarray  # (V,) bool: contact, or no unobserved object point would mark it
    contact_points: int  # object points with texture_proc value >= threshold
    unobserved_points: int  # object points with raw value exactly 0

    def summary(self) -> dict:
        return {"contact_vertices": int(self.contact.sum()), "unknown_vertices": int((~self.valid).sum()),
                "object_contact_points": self.contact_points, "object_unobserved_points": self.unobserved_points}


def transfer_labels(object_points: np.ndarray, raw: np.ndarray, hand_vertices: np.ndarray, *,
                    threshold: float = TRANSFER_THRESHOLD, radius_m: float = TRANSFER_RADIUS_M,
                    max_neighbours: int = TRANSFER_MAX_NEIGHBOURS) -> TransferLabels:
    """The transfer rule on one hand (both in the object frame, metres). Raises DegenerateMap where texture_proc
    is undefined."""
    raw = np.asarray(raw, np.float64)
    value = texture_proc(raw)
    in_contact = value >= threshold
    unobserved = raw == 0
    contact = marked_vertices(object_points[in_contact], hand_vertices, radius_m, max_neighbours)
    could_be = marked_vertices(object_points[unobserved], hand_vertices, radius_m, max_neighbours)
    return TransferLabels(contact, contact | ~could_be, int(in_contact.sum()), int(unobserved.sum()))


def transfer_rule(kind: str = "transfer") -> dict:
    """The store's ``contact_rule`` for the transfer rule (schema kind "transfer": its inputs, the object-side map,
    are not in the store, so validate does not re-check it as it does force and distance rules)."""
    return {"kind": kind, "method": "transfer",
            "name": "ContactPose object-to-hand transfer (scripts/data_analysis/hand_contact_prob.py)",
            "object_value": f"texture_proc(raw, a={TEXTURE_A}) of the contact map's vertex colour channel 0 in [0, 1]",
            "object_threshold": TRANSFER_THRESHOLD, "comparison": ">=", "radius_mm": TRANSFER_RADIUS_M * 1000.0,
            "max_hand_vertices_per_object_point": TRANSFER_MAX_NEIGHBOURS,
            "distance": "Euclidean, contact-map vertex to MANO vertex in the object frame, squared < radius squared",
            "ties": "at the cap, the lower MANO vertex index", "per_hand": "each valid hand on its own, as published",
            "unobserved": "raw value 0 (not seen): a MANO vertex an unobserved point would mark is contact_valid "
                          "false unless an observed contact point marks it; never a negative label",
            "moving_hands": "no contact label (one static map per grasp)"}

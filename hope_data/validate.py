"""`hope-convert validate`: every defect of a store, each on one line naming the field, and the
warnings a user must read before training on it (printed, not failing)."""
from __future__ import annotations

import os

import numpy as np

from hope_data.checks import check_jpeg, value_defects
from hope_data.errors import HopeError
from hope_data.schema import FRAME_FIELDS, NUM_VERTICES, check_attrs, check_frames, distance_threshold

# The store's checksum check, `verify`'s too, lives below both (the shard modules never import this one);
# `hope_data.validate.checksum_defects` stays importable.
from hope_data.shards.store_checksums import checksum_defects
from hope_data.store import FRAMES, MANIFEST, open_store

VALIDATE_CHUNK = 4096  # frames per pass: validation streams, it never loads a whole store
IMAGE_CHUNK_BYTES = 256 << 20  # JPEG bytes held at once while decoding every image


def validate_store(path, *, decode_images: bool = True, mano_dir=None) -> list[str]:
    """All defects found; an empty list means the store is valid (its warnings: `validate_report`)."""
    return validate_report(path, decode_images=decode_images, mano_dir=mano_dir)[0]


def validate_report(path, *, decode_images: bool = True, mano_dir=None) -> tuple[list[str], list[str]]:
    """(defects, warnings). Defects make a store invalid (exit 1); warnings are printed and do not
    fail: a stand-in hand, no hand inputs, tracks or sequences left out during conversion.

    ``mano_dir`` (else $HOPE_MANO_DIR): the MANO files to check a pressure store's labels against the
    palm side with (`palm_side_defects`); without one that check is skipped and a warning says so."""
    try:
        store = open_store(path, verify=False)  # validate re-hashes every file itself; a damaged chunk must not stop the content checks
    except HopeError as e:
        return [str(e)], []
    mano_dir = mano_dir or os.environ.get("HOPE_MANO_DIR") or None
    defects, warnings = [], []
    for s in getattr(store, "parts", [store]):
        one, valid_counts = _validate_one(s, decode_images)
        palm_defects, palm_warnings = palm_side_defects(s, valid_counts, mano_dir)
        defects += one + palm_defects
        warnings += store_warnings(s) + palm_warnings
    if not decode_images:
        warnings.append(f"{path}: images were not decoded (--skip-image-decode)")
    return defects, warnings


def mano_standin_of(store) -> bool | None:
    """Whether a store (or any part of a folder of parts) was made with the generated stand-in hand:
    the manifest's copy of the attributes, else the zarr attributes; None when it used no MANO files."""
    flags = [p.manifest.get("attrs", {}).get("mano_standin", p.attrs.get("mano_standin"))
             for p in getattr(store, "parts", [store])]
    return True if True in flags else False if False in flags else None


def _mano_frames(manifest: dict) -> int:
    """Frames with MANO inputs: ground truth / fitted, or the best attached estimate set."""
    estimates = [e.get("frames_valid", 0) for e in manifest.get("estimates", {}).values()]
    return max([manifest.get("counts", {}).get("frames_with_mano", 0), *estimates])


def store_warnings(store, *, standin: bool = True) -> list[str]:
    """What a user must know before training on one store (not a folder of parts), one line each
    (``standin=False``: without the stand-in hand's, for a caller that says it otherwise)."""
    where, manifest = str(store.path), store.manifest
    out = []
    if standin and mano_standin_of(store):
        out.append(f"{where}: made with the generated STAND-IN hand (make-standin-mano; mano_standin: true in the "
                   f"store attributes and manifest), not MANO: for tests and demos only; do not train or share it "
                   f"as MANO data")
    if _mano_frames(manifest) == 0:
        out.append(f"{where}: no frame has MANO hand inputs (frames_with_mano 0, no estimates/ set): VertexFormer "
                   f"cannot train on it; convert again with --estimates or --fit-keypoints (OpenTouch), or run "
                   f"hope-convert attach-mano")
    skipped = {k: v for t in store.tracks for k, v in t.meta.get("skipped_tracks", {}).items()}
    if skipped:
        first = sorted(skipped)[0]
        out.append(f"{where}: {len(skipped)} track(s) were skipped during conversion (first {first}: "
                   f"{skipped[first]}); see hope-convert info")
    failed = manifest.get("failed_units", {})
    if failed:
        out.append(f"{where}: {len(failed)} sequence(s) failed to convert (manifest.json failed_units)")
    return out


PALMAR_FRACTION_MIN = 0.9  # of pressure-valid vertex-frames; a glove or a pad measures the palm side


def palm_side_defects(store, valid_counts: dict[str, np.ndarray], mano_dir) -> tuple[list[str], list[str]]:
    """(defects, warnings) of a pressure store's palm side.

    ``valid_counts``: per hand side, how many frames have a pressure label at each vertex. A store
    with pressure labels must record `palm_side` (the joint rule, `mano.palm_side`); with MANO files
    of the same kind as the store's (stand-in or not), at least PALMAR_FRACTION_MIN of its
    pressure-valid vertex-frames must lie on the palmar vertices those files give. A store made without
    MANO files (no `mano_standin` attribute) placed no label by a palm rule and is not checked."""
    where = str(store.path)
    labelled = {side: c for side, c in valid_counts.items() if c.sum() > 0}
    if not labelled or "mano_standin" not in store.attrs:  # no labels, or none placed with MANO files
        return [], []
    recorded = store.attrs.get("palm_side")
    if not isinstance(recorded, dict) or not all(isinstance(recorded.get(s), dict) and "joints" in
                                                 str(recorded[s].get("rule", "")) for s in labelled):
        return [f"{where}: attribute 'palm_side' is missing or names no joint rule for the "
                f"{'/'.join(sorted(labelled))} hand: its pressure labels were placed by an older palm rule (one "
                f"that picks the back of the real MANO hand); convert again"], []
    if not mano_dir:
        return [], [f"{where}: the palm side of the pressure labels was not checked against MANO files (pass "
                    f"--mano-dir or set HOPE_MANO_DIR)"]
    from hope_data.mano import load_mano_arrays, palm_side

    defects, warnings = [], []
    for side, counts in sorted(labelled.items()):
        try:
            arrays = load_mano_arrays(mano_dir, side)
            palm = palm_side(arrays)
        except HopeError as e:
            return [f"{where}: palm side not checked: {e}"], []
        if bool(arrays.is_standin) != bool(store.attrs.get("mano_standin")):
            warnings.append(f"{where}: palm side not checked: the store was made with "
                            f"{'the stand-in hand' if store.attrs.get('mano_standin') else 'MANO files'}, "
                            f"{mano_dir} holds {'the stand-in' if arrays.is_standin else 'MANO files'}")
            continue
        fraction = float(counts[palm.palmar].sum() / counts.sum())
        if fraction < PALMAR_FRACTION_MIN:
            defects.append(f"{where}: field 'pressure_valid': only {100 * fraction:.1f} % of the {side} hand's "
                           f"pressure-valid vertex-frames lie on the palm side that {arrays.path}'s joints give "
                           f"(at least {100 * PALMAR_FRACTION_MIN:.0f} % expected): labels on the back of the hand; "
                           f"convert again")
        if recorded[side].get("palmar_vertices") != palm.palmar_count:
            warnings.append(f"{where}: attribute 'palm_side' records {recorded[side].get('palmar_vertices')} palmar "
                            f"{side} vertices, {arrays.path} gives {palm.palmar_count}: other MANO files than the "
                            f"conversion's?")
    return defects, warnings


def _label_defects(frames: dict, attrs: dict) -> tuple[int, int]:
    """(vertex-frames, first frame offset) where re-thresholding object_distance_mm at the store's
    distance rule disagrees with the stored contact on a contact-valid vertex that has a distance
    (exactly: no tolerance; a label without a stored distance, e.g. a released one, is not checked)."""
    rule = distance_threshold(attrs["contact_rule"])
    if rule is None:
        return 0, -1
    d = frames["object_distance_mm"].astype(np.float64)
    c, cv = frames["contact"], frames["contact_valid"]
    with np.errstate(invalid="ignore"):
        wrong = cv & np.isfinite(d) & (c != (d < rule[0]))
    bad = np.flatnonzero(wrong.any(1))
    return int(wrong.sum()), (int(bad[0]) if bad.size else -1)


def _image_defects(store, where: str, limit: int = 20) -> list[str]:
    """Decode every stored JPEG (hope_data.checks.check_jpeg), streaming in chunks of about
    IMAGE_CHUNK_BYTES; threads, since OpenCV's decoder releases the GIL."""
    from concurrent.futures import ThreadPoolExecutor

    n = store.num_frames
    total = int(store.array("image_bytes").shape[0])
    step = max(1, min(VALIDATE_CHUNK, int(IMAGE_CHUNK_BYTES * max(n, 1) / max(total, 1))))
    bad, count = [], 0
    with ThreadPoolExecutor(max(1, min(8, os.cpu_count() or 1))) as pool:
        for a in range(0, n, step):
            b = min(n, a + step)
            try:
                images = store.images(a, b)
            except HopeError as e:
                return [str(e)]
            for i, why in enumerate(pool.map(lambda x: check_jpeg(x) if x else None, images)):
                if why:
                    count += 1
                    if len(bad) < limit:
                        bad.append(f"{where}: image of frame {a + i}: {why}")
    if count > limit:
        bad.append(f"{where}: {count - limit} more undecodable image(s)")
    return bad


def _validate_one(store, decode_images: bool = True) -> tuple[list[str], dict[str, np.ndarray]]:
    """(defects, per hand side the count of pressure-valid frames at each vertex)."""
    where = str(store.path)
    defects = []
    valid_counts = {"right": np.zeros(NUM_VERTICES, np.int64), "left": np.zeros(NUM_VERTICES, np.int64)}
    try:
        check_attrs(store.attrs, f"{where}/{FRAMES} attributes")
    except HopeError as e:
        defects.append(str(e))
        return defects, valid_counts
    n = store.num_frames
    for name, spec in {**FRAME_FIELDS, **store.store_fields}.items():
        arr = store.array(name)
        if arr.dtype != spec.dtype:
            defects.append(f"{where}: array '{name}' has dtype {arr.dtype}, expected {spec.dtype}")
        dims = tuple(arr.metadata.dimension_names or ())
        if dims != spec.dims:
            defects.append(f"{where}: array '{name}' has dimension names {dims}, expected {spec.dims}")
        if name in FRAME_FIELDS and arr.shape != (n, *spec.tail_shape):
            defects.append(f"{where}: array '{name}' has shape {arr.shape}, expected ({n}, ...)")
    defects += store.image_layout_defects()
    expected_start = 0
    track = store.read("track")
    for t in store.tracks:
        if t.start != expected_start or t.length < 1:
            defects.append(f"{where}: track table entry {t.index} ({t.track_id}) starts at {t.start} with length "
                           f"{t.length}; expected start {expected_start}, length >= 1")
        elif np.any(track[t.start:t.start + t.length] != t.index):
            defects.append(f"{where}: array 'track' disagrees with the track table for track {t.track_id}")
        if t.side not in ("right", "left"):
            defects.append(f"{where}: track {t.track_id}: field 'side' is {t.side!r}")
        expected_start = t.start + t.length
    if expected_start != n:
        defects.append(f"{where}: track table covers {expected_start} frames, arrays hold {n}")
    if len({t.track_id for t in store.tracks}) != len(store.tracks):
        defects.append(f"{where}: track table: field 'track_id' is not unique")
    relabel, relabel_first = 0, -1
    tracks_of_side = {side: [t.index for t in store.tracks if t.side == side] for side in valid_counts}
    for a in range(0, n, VALIDATE_CHUNK):
        b = min(n, a + VALIDATE_CHUNK)
        try:
            frames = {k: store.read(k, a, b) for k in FRAME_FIELDS}
        except HopeError as e:
            defects.append(str(e))
            continue
        try:
            check_frames(frames, store.attrs, f"{where}: frames {a}..{b - 1}")
        except HopeError as e:
            defects.append(str(e))
        defects += [f"{where}: {d}" for d in value_defects(frames, a)]  # the writer's and readers' value rules
        for side, indices in tracks_of_side.items():
            valid_counts[side] += frames["pressure_valid"][np.isin(track[a:b], indices)].sum(0)
        wrong, first = _label_defects(frames, store.attrs)
        relabel += wrong
        relabel_first = a + first if relabel_first < 0 and first >= 0 else relabel_first
    if relabel:
        thr = distance_threshold(store.attrs["contact_rule"])
        defects.append(f"{where}: field 'object_distance_mm' re-thresholded at the contact rule (< {thr[0]:g} "
                       f"{thr[1]}) disagrees with field 'contact' on {relabel} contact-valid vertex-frame(s) (first "
                       f"frame {relabel_first})")
    if decode_images:
        defects += _image_defects(store, where)
    manifest = store.manifest
    c = manifest.get("counts", {})
    if c.get("frames") != n or c.get("tracks") != len(store.tracks):
        defects.append(f"{where}: {MANIFEST} counts ({c.get('tracks')} tracks, {c.get('frames')} frames) differ from "
                       f"the arrays ({len(store.tracks)} tracks, {n} frames)")
    defects += [f"{where}/{d}" for d in checksum_defects(store.path, manifest)]
    return defects, valid_counts

"""OpenTouch (tactile glove + Aria RGB): per-vertex relative pressure on MANO from the 16x16 glove grid.

Reads the public release (one `<scene>.hdf5` per scene, the annotation tables: every .csv / .tsv
under `final_annotations/`, as the official reader finds them) as described in
`shared/formats/opentouch.md`. One unit of work is one clip `scene::clip`; a clip gives one track
per instrumented hand (`right_*`, and optional `left_*` datasets; a left grid finds its layout keys
by `--left-grid`, recorded, since the official exporters disagree). Taxels are lifted onto the 778
MANO vertices through the layout JSON and its subdivided mesh (see converters/opentouch/lift.py):
by default the paper's rules, a vertex is the uniform mean of the live taxels covering it (eq. 1),
smoothed geodesically, and `pressure_valid` is the palmar vertices a live taxel covers. Raw 0 is
the glove's full-scale pressure, so a taxel is dead only when the layout erases it or it reads one
constant value below rest through the whole scene file (DEAD_TAXEL_RULE); its vertices then leave
`pressure_valid` unless another live taxel covers them. One glove's bad data costs its track only.

Splits: `--split-file` (JSON {"train": ["scene::clip", ...], "val": [...], ...}); otherwise a
deterministic split by clip in the paper's proportions (1,637 / 190 training / test clips: sorted
`scene::clip` keys shuffled with random.Random(42), the first 5 % val, the next 190/1,827 = 10.4 % test,
the rest train; the rule is recorded in the store's attributes under `split`). This is NOT the
authors' split, whose order depends on their own preprocessed frame table.
"""
from __future__ import annotations

import csv
import hashlib
from collections import OrderedDict
import json
import random
import sys
from pathlib import Path
from typing import Annotated, Optional

import numpy as np
import typer

from converters.opentouch.lift import (DEFAULT_LEFT_GRID, GRID, LEFT_GRIDS, LiftingOperator, bridge_statistics,
                                       bridge_weights, left_grid_as_right, load_layout, load_subdiv_vertices)
from hope_data.checks import check_jpeg, finite_mano_mask, mask_mano, unit_tracks
from converters.options import (Format, Limit, ManoDir, Overwrite, Part, Resume, Split, Strict, Workers, exit_with,
                                  run_cli)
from converters.conversion import Converter
from hope_data.errors import HopeError
from hope_data.store import Track

RAW_MAX = 3072.0  # firmware full scale: unloaded (higher raw = less pressure)
DEFAULT_THRESHOLD = {"relative": 0.05, "kPa": 1.0}  # 5% of full scale; the paper's tau_p = 1 kPa
SIDES = ("right", "left")
CAMERA_ID = "aria_rgb"
LICENCE = {"name": "unknown", "url": "https://github.com/OpenTouch-MIT/opentouch", "redistribution": "unknown",
           "note": "The OpenTouch release and code carry no licence file; ask the authors before sharing "
                   "derived stores. The layout JSON / subdivided OBJ are user-supplied, never shipped."}
CITATION = ("Y. R. Song et al., OPENTOUCH: Bringing Full-Hand Touch to Real-World Interaction, "
            "arXiv 2512.16842 (2025)")
# Annotation tables as the official reader finds them (build_label_data.py): every *.csv / *.tsv under
# the folder, recursively, tab-separated by the .tsv extension; the key column is the first of these
# that the header holds.
ANNOTATION_SUFFIXES = {".csv": ",", ".tsv": "\t"}
KEY_COLUMNS = ("key", "scene_clip", "clip_id", "clip", "clip_name")
# The left MANO model of every hand input this converter stores: keypoint fits go through our layer
# with it, and the reconstructors (HaWoR, WiLoR, HaMeR) fit the same fixed left model
# (hope_data.mano.LEFT_MODELS; hope_data.hand_estimates.LEFT_MODEL).
LEFT_MODEL = "fixed"
# Raw 0 is full-scale pressure, so "reads 0" cannot mean dead on its own. Tracks carry the rule's
# name, the store attributes its text.
DEAD_TAXEL_RULE_NAME = "erased-or-constant-over-recording"
DEAD_TAXEL_RULE = ("erased by the layout, or the same raw value below the 3072 rest in every frame of every clip of "
                   "the scene file (the recording): a node whose firmware calibration failed outputs a constant 0, "
                   "and a constant reading measures nothing; a taxel at 0 (full scale) through one clip is a press, "
                   "not a dead taxel; with --baseline percentile, also a taxel whose recording percentile is 0")
# An erased cell carries no sensor and reads about 0; one whose median reading is above half
# scale is a sensor the layout does not know (another glove's layout, or a mis-wired grid).
ERASED_MAX_MEDIAN = RAW_MAX / 2
_RECORDINGS: "OrderedDict[tuple, dict]" = OrderedDict()  # per process: scene-file taxel statistics
RECORDINGS_CACHED = 4


# ---------------------------------------------------------------------------------------------- raw files

def scene_files(raw: Path) -> list[Path]:
    """`<scene>.hdf5` files in RAW or RAW/data (the download script puts them in data/)."""
    for folder in (raw, raw / "data"):
        found = sorted(folder.glob("*.hdf5")) + sorted(folder.glob("*.h5"))
        if found:
            return found
    return []


def list_clips(path: Path) -> list[str] | None:
    """Clip names under /data, or None when the file is unreadable or has no `data` group."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            group = f.get("data")
            if not isinstance(group, h5py.Group):
                return None
            return sorted(k for k, v in group.items() if isinstance(v, h5py.Group))
    except OSError:
        return None


def _clip_number(clip: str) -> int | None:
    tail = clip.rsplit("_", 1)[-1]
    return int(tail) if tail.isdigit() else None


def jpeg_bytes(element, where: str) -> bytes:
    """One `rgb_images_jpeg` element (bytes, numpy uint8 array or opaque void) as JPEG bytes."""
    if isinstance(element, (bytes, bytearray)):
        data = bytes(element)
    elif isinstance(element, np.void):
        data = element.tobytes()
    elif isinstance(element, np.ndarray) and element.dtype in (np.uint8, np.int8) or \
            isinstance(element, np.ndarray) and element.dtype.kind in "SV":
        data = element.tobytes()
    else:
        raise HopeError(f"{where}: element type {type(element).__name__} is neither bytes nor a uint8 array")
    data = data.rstrip(b"\x00") if data.endswith(b"\x00") else data  # fixed-length opaque storage pads with NULs
    why = check_jpeg(data)
    if why:
        raise HopeError(f"{where}: {why}")
    return data


# ---------------------------------------------------------------------------------------------- annotations

def annotation_files(path: Path) -> list[Path]:
    """The annotation tables under `path` (a folder, searched recursively, or one file), in the
    official reader's order (sorted paths; a later file's row wins a key)."""
    path = Path(path)
    if path.is_file():
        return [path]
    return sorted(p for p in path.rglob("*") if p.suffix.lower() in ANNOTATION_SUFFIXES and p.is_file())


def read_annotations(folder: Path | None) -> dict[str, dict]:
    """All rows of every annotation table under `folder` (csv or tsv, recursively), keyed by the value
    of each file's key column (the first of KEY_COLUMNS in its header); rows with an empty key are
    skipped, as the official reader does. The key is "scene::clip", "scene_clip" or a bare clip id
    (see `_join_labels`)."""
    rows: dict[str, dict] = {}
    if folder is None:
        return rows
    if not Path(folder).exists():
        raise HopeError(f"{folder}: annotation folder or table not found (--annotations)")
    for path in annotation_files(folder):
        delimiter = ANNOTATION_SUFFIXES.get(path.suffix.lower(), ",")
        try:
            with open(path, newline="", encoding="utf-8-sig") as f:
                reader = csv.DictReader(f, delimiter=delimiter)
                header = [h.strip() for h in reader.fieldnames or []]
                key = next((k for k in KEY_COLUMNS if k in header), None)
                if key is None:
                    kind = "tab-separated" if delimiter == "\t" else "comma-separated"
                    raise HopeError(f"{path}: no key column in the {kind} header (expected one of "
                                    f"{', '.join(KEY_COLUMNS)}; found {', '.join(header[:8]) or 'nothing'})")
                reader.fieldnames = header
                for row in reader:
                    value = (row.get(key) or "").strip()
                    if value:
                        rows[value] = {**{k: (v.strip() if isinstance(v, str) else v) for k, v in row.items()},
                                       "_file": str(path.relative_to(folder)) if path != Path(folder) else path.name,
                                       "_key_column": key}
        except (OSError, UnicodeDecodeError, csv.Error) as e:
            raise HopeError(f"{path}: cannot read the annotation table ({type(e).__name__}: {e})") from None
    return rows


def _ts_range(row: dict) -> tuple[int, int] | None:
    try:
        return int(float(row["ts_start"])), int(float(row["ts_end"]))
    except (KeyError, TypeError, ValueError):
        return None


def _clip_key(scene: str, clip: str) -> str:
    return f"{scene}::{clip}"


def _normal_key(key: str) -> tuple[str, int | str]:
    scene, _, clip = key.partition("::")
    n = _clip_number(clip)
    return scene, (n if n is not None else clip)  # demo_5 and demo_05 are the same clip


# The paper's OpenTouch split: 1,637 training and 190 test clips (190 / 1,827 = 10.4 % test). The paper
# states no validation part; ours is 5 % of the clips, taken from the paper's training part, so that the
# paper's test share holds and validation (configs/paper.yaml data.val_stores) never sees a test clip.
PAPER_TEST_FRACTION = 190 / 1827
DEFAULT_VAL_FRACTION = 0.05
DEFAULT_SPLIT_SEED = 42


def default_splits(keys: list[str], seed: int = DEFAULT_SPLIT_SEED, *, test_fraction: float = PAPER_TEST_FRACTION,
                   val_fraction: float = DEFAULT_VAL_FRACTION) -> dict[str, str]:
    """Deterministic split by clip: sorted keys shuffled with random.Random(seed); the first
    round(val_fraction n) are val, the next round(test_fraction n) test, the rest train. The defaults are
    the paper's test share (190 / 1,827) and a 5 % val part carved from its training part
    (`test_fraction=0.1, val_fraction=0.1` is the toolkit's earlier 80/10/10)."""
    order = sorted(keys)
    random.Random(seed).shuffle(order)
    n_val = round(val_fraction * len(order))
    n_test = round(test_fraction * len(order))
    return {k: ("val" if i < n_val else "test" if i < n_val + n_test else "train") for i, k in enumerate(order)}


def default_split_rule() -> str:
    return (f"deterministic by clip, seed {DEFAULT_SPLIT_SEED}: val {DEFAULT_VAL_FRACTION:.0%}, test "
            f"{PAPER_TEST_FRACTION:.4f} (the paper's 190 of 1,827 clips), train the rest (not the authors' order)")


def read_split_file(path: Path, keys: list[str]) -> dict[str, str]:
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise HopeError(f"{path}: cannot read the split file ({e})") from None
    if not isinstance(doc, dict) or not all(isinstance(v, list) for v in doc.values()):
        raise HopeError(f"{path}: expected an object mapping split name -> list of 'scene::clip' keys")
    lookup = {_normal_key(k): k for k in keys}
    out = {}
    for split, entries in doc.items():
        for entry in entries:
            key = "::".join(map(str, entry)) if isinstance(entry, list) else str(entry).replace("/", "::")
            if _normal_key(key) in lookup:
                out[lookup[_normal_key(key)]] = str(split)
    return {k: out.get(k, "unassigned") for k in keys}


# ---------------------------------------------------------------------------------------------- images

def crop_box(points_px: np.ndarray, width: int, height: int, margin: float = 1.6, min_side: float = 48.0):
    """Square box (x0, y0, side) around 2-D points, widened by `margin`."""
    lo, hi = points_px.min(0), points_px.max(0)
    centre = 0.5 * (lo + hi)
    side = max(float((hi - lo).max()) * margin, min_side)
    return centre[0] - side / 2, centre[1] - side / 2, side


def crop_image(jpeg: bytes, box, size: int, where: str) -> bytes:
    import cv2

    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise HopeError(f"{where}: JPEG does not decode")
    x0, y0, side = box
    s = size / side
    # pixel centres at integers in both images: u' = s (u - x0)
    m = np.array([[s, 0, -s * x0], [0, s, -s * y0]])
    out = cv2.warpAffine(img, m, (size, size), flags=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, 95])
    if not ok:
        raise HopeError(f"{where}: cannot encode the crop")
    return buf.tobytes()


def crop_intrinsics(K: np.ndarray, box, size: int) -> np.ndarray:
    x0, y0, side = box
    s = size / side
    out = K.astype(np.float64).copy()
    out[0, :] = s * (K[0, :] - x0 * K[2, :])
    out[1, :] = s * (K[1, :] - y0 * K[2, :])
    return out


# ---------------------------------------------------------------------------------------------- converter

class OpenTouchConverter(Converter):
    name = "opentouch"

    def __init__(self, raw: Path, *, mano_dir, layout: Path, subdiv_mesh: Path, image_mode: str = "full",
                 baseline: str = "fixed", baseline_percentile: float = 99.0, kpa_scale: float | None = None,
                 contact_threshold: float | None = None, fit_keypoints: bool = False, estimates: Path | None = None,
                 estimates_format: str | None = None, split_file: Path | None = None, annotations: Path | None = None,
                 only_split: str | None = None, sigma: float = 0.005, iterations: int = 2,
                 taxel_weighting: str = "uniform", pressure_valid: str = "palmar-covered", crop_size: int = 224,
                 left_grid: str = DEFAULT_LEFT_GRID,
                 max_fit_error_mm: float = 15.0, fit_iterations: int = 300, support_min_weight: float = 0.0,
                 arguments: dict | None = None):
        super().__init__(raw, arguments)
        from hope_data.geometry import gaussian_smoothing_operator
        from hope_data.mano import load_mano_arrays, palm_side, resolve_mano_dir

        if image_mode not in ("full", "crop"):
            raise HopeError(f"--image-mode: expected full or crop, got {image_mode!r}")
        if baseline not in ("fixed", "percentile"):
            raise HopeError(f"--baseline: expected fixed or percentile, got {baseline!r}")
        if not 0 < baseline_percentile <= 100:
            raise HopeError(f"--baseline-percentile: expected 0 < q <= 100, got {baseline_percentile}")
        if kpa_scale is not None and not kpa_scale > 0:
            raise HopeError(f"--kpa-scale: expected a positive number, got {kpa_scale}")
        if left_grid not in LEFT_GRIDS:
            raise HopeError(f"--left-grid: expected one of {', '.join(LEFT_GRIDS)}, got {left_grid!r}")
        if (estimates is None) != (estimates_format is None):
            raise HopeError("--estimates and --estimates-format go together")
        if not self.raw.exists():
            raise HopeError(f"{self.raw}: RAW folder not found")
        self.mano_dir = resolve_mano_dir(mano_dir)
        self.image_mode, self.crop_size = image_mode, int(crop_size)
        self.baseline, self.baseline_percentile = baseline, float(baseline_percentile)
        self.kpa_scale = kpa_scale
        self.unit = "kPa" if kpa_scale is not None else "relative"
        self.threshold = float(DEFAULT_THRESHOLD[self.unit] if contact_threshold is None else contact_threshold)
        self.fit_keypoints = bool(fit_keypoints) and estimates is None
        self.estimates = Path(estimates) if estimates is not None else None
        self.estimates_format = estimates_format
        self.left_grid = left_grid
        self.max_fit_error = max_fit_error_mm / 1000.0
        self.fit_iterations = int(fit_iterations)

        # The bridge and the smoothing live on the flat, zero-shape right template (the layout's hand).
        arrays = load_mano_arrays(self.mano_dir, "right")
        self.mano_sha256 = arrays.sha256
        layout_path, mesh_path = Path(layout), Path(subdiv_mesh)
        if not layout_path.is_file():
            raise HopeError(f"{layout_path}: layout file not found (pass --layout handLayoutNewest_meshid.json)")
        subdiv = load_subdiv_vertices(mesh_path)
        self.layout = load_layout(layout_path, subdiv.shape[0])
        w = bridge_weights(self.layout, subdiv, arrays.v_template, arrays.faces, mesh_label=str(mesh_path),
                           template_label=f"MANO template of {self.mano_dir}")
        smoothing = gaussian_smoothing_operator(arrays.v_template, arrays.faces, sigma=sigma, iterations=iterations)
        self.palm = palm_side(arrays)
        palmar = self.palm.palmar
        self.lifter = LiftingOperator(w, smoothing, weighting=taxel_weighting, validity=pressure_valid, palmar=palmar,
                                      support_min_weight=support_min_weight)
        used = np.unique(np.concatenate([v for v in self.layout.vertex_ids if len(v)]))
        covered = np.asarray(w.sum(0)).ravel() > 0
        # patch sizes and overlaps on MANO and on the subdivided mesh (the paper's 38 / 73.7 % are the latter)
        self.bridge_stats = {"live_taxels": int(self.layout.live.sum()), "subdiv_vertices_used": int(used.size),
                             "mano_vertices_covered": int(np.count_nonzero(covered)),
                             "covered_vertices_not_palmar": int(np.count_nonzero(covered & ~palmar)),
                             **bridge_statistics(self.layout, w, palmar)}
        self.files_sha = {layout_path.name: _sha256(layout_path), mesh_path.name: _sha256(mesh_path)}
        self.mano_files = {"MANO_RIGHT.pkl": self.mano_sha256}
        left_file = self.mano_dir / "MANO_LEFT.pkl"
        if (self.fit_keypoints or self.estimates is not None) and left_file.is_file():  # left gloves' hands
            self.mano_files["MANO_LEFT.pkl"] = load_mano_arrays(self.mano_dir, "left", LEFT_MODEL).sha256
        self.sigma, self.iterations, self.taxel_weighting = float(sigma), int(iterations), taxel_weighting

        # Listings (cheap): clips per scene file; a broken file is one unit that fails with its reason.
        self.files: dict[str, Path] = {}
        self.broken: dict[str, Path] = {}
        self.clips: list[str] = []
        for path in scene_files(self.raw):
            clips = list_clips(path)
            if clips is None:
                self.broken[path.stem] = path
                continue
            self.files[path.stem] = path
            self.clips += [_clip_key(path.stem, c) for c in clips]
        ann = annotations if annotations is not None else next(
            (p for p in (self.raw / "final_annotations", self.raw / "data" / "final_annotations") if p.is_dir()), None)
        self.annotations_dir = Path(ann) if ann is not None else None
        self.labels, self.label_join = self._join_labels(read_annotations(self.annotations_dir))
        self.splits = read_split_file(split_file, self.clips) if split_file else default_splits(self.clips)
        self.split_source = str(split_file) if split_file else default_split_rule()
        self.only_split = only_split

    # ------------------------------------------------------------------ labels
    def _join_labels(self, rows: dict[str, dict]) -> tuple[dict[str, dict], dict[str, str]]:
        """Join annotation rows by key: "scene::clip", "scene_clip" (the official --label-key forms) or
        a bare clip id that names one clip of one scene; unmatched clips fall back to ts_start/ts_end
        overlap with the rows whose key names no clip (e.g. merged scenes)."""
        by_norm = {_normal_key(k): k for k in self.clips}
        by_name: dict[str, list[str]] = {}
        by_number: dict[int | str, list[str]] = {}
        for k in self.clips:
            by_name.setdefault(k.partition("::")[2], []).append(k)
            by_number.setdefault(_normal_key(k)[1], []).append(k)
        scenes = sorted(self.files, key=len, reverse=True)  # the longest scene name that prefixes a key

        def resolve(row_key: str) -> tuple[str | None, str]:
            if "::" in row_key:
                return by_norm.get(_normal_key(row_key)), "scene::clip"
            scene = next((sc for sc in scenes if row_key.startswith(sc + "_")), None)
            if scene is not None:
                return by_norm.get(_normal_key(_clip_key(scene, row_key[len(scene) + 1:]))), "scene_clip"
            # a bare clip id joins only the one clip it can name: by exact name, else by number
            hits = by_name.get(row_key) or by_number.get(_normal_key(_clip_key("", row_key))[1], [])
            return (hits[0], "clip id") if len(hits) == 1 else (None, "")

        labels, how = {}, {}
        taken = set()
        for row_key in rows:
            key, form = resolve(row_key)
            if key is not None:
                labels[key], how[key] = rows[row_key], form
                taken.add(row_key)
        orphans = [(k, _ts_range(r)) for k, r in rows.items() if k not in taken and _ts_range(r)]
        if orphans:
            import h5py

            for key in self.clips:
                if key in labels:
                    continue
                scene, _, clip = key.partition("::")
                with h5py.File(self.files[scene], "r") as f:
                    ts = f["data"][clip].get("timestamps")
                    if ts is None or ts.shape[0] == 0:
                        continue
                    lo, hi = int(ts[0]), int(ts[-1])
                best, best_overlap = None, 0
                for k, (a, b) in orphans:
                    overlap = min(hi, b) - max(lo, a)
                    if overlap > best_overlap:
                        best, best_overlap = k, overlap
                if best is not None:
                    labels[key], how[key] = rows[best], f"timestamp overlap with {best}"
        for key in self.clips:
            how.setdefault(key, "unlabelled")
        unlabelled = [k for k in self.clips if how[k] == "unlabelled"]
        if unlabelled:
            print(f"opentouch: {len(unlabelled)} clip(s) have no annotation row (kept, unlabelled): "
                  f"{', '.join(unlabelled[:5])}{' ...' if len(unlabelled) > 5 else ''}", file=sys.stderr)
        return labels, how

    # ------------------------------------------------------------------ Converter API
    def store_attrs(self) -> dict:
        assumptions = ["timestamps are int64 nanoseconds on the Aria clock (inferred, not documented)",
                       f"left glove (--left-grid {self.left_grid}): {LEFT_GRIDS[self.left_grid]}; the official "
                       f"exporters disagree and the release has no left-glove data to settle it"]
        if self.kpa_scale is not None:
            assumptions.insert(0, f"pressure_kPa = {self.kpa_scale} x relative pressure: a user-supplied scale, "
                                  "the glove has no kPa calibration")
        origin = (self.estimates_format if self.estimates is not None else
                  "keypoint_fit" if self.fit_keypoints else "none")
        return {
            "source_release": "OpenTouch public release (26 scene HDF5 files + final_annotations CSVs)",
            "pressure_unit": self.unit,
            "contact_rule": {"kind": "force", "threshold": self.threshold, "unit": self.unit},
            "mano_origin": origin,
            "image_mode": self.image_mode,
            "licence": LICENCE,
            "citation": CITATION,
            "assumptions": assumptions,
            "mano_files": self.mano_files,
            "mano_left_model": LEFT_MODEL,
            # Both gloves' labels index the right template's vertices (vertex v is the same anatomical
            # vertex on either side): its palm side, recorded per hand side as validate reads it.
            "palm_side": {"right": self.palm.record(),
                          "left": {**self.palm.record(), "note": "left tracks use the right template's palmar ids"}},
            "opentouch": {
                "lifting": ("vertex = uniform mean of the live taxels covering it (eq. 1)" if self.taxel_weighting ==
                            "uniform" else "vertex = coverage-weighted mean of the live taxels covering it (eq. 1 "
                            "variant)") + ", then K geodesic Gaussian passes",
                "taxel_weighting": self.taxel_weighting, "sigma_m": self.sigma, "iterations": self.iterations,
                "pressure_valid": {
                    "palmar-covered": "palmar vertices covered by a live taxel (before smoothing; the paper's palmar "
                                      "Omega^p); values are the smoothed field",
                    "palmar-reached": "palmar vertices in the support of the smoothed field",
                    "support": "every vertex in the support of the smoothed field"}[self.lifter.validity] + (
                    f" (smoothing mass from covered vertices > {self.lifter.support_min_weight:g})"
                    if self.lifter.support_min_weight > 0 and self.lifter.validity != "palmar-covered" else ""),
                "pressure_valid_rule": self.lifter.validity,
                "dead_taxel_rule": {"name": DEAD_TAXEL_RULE_NAME, "rule": DEAD_TAXEL_RULE},
                "baseline": self.baseline if self.baseline == "fixed" else
                f"per-taxel p{self.baseline_percentile:g} of the recording (scene file)",
                "relative_pressure": "clip((b - raw) / b, 0, 1), b = 3072 (fixed) or the per-taxel percentile",
                "layout_files": self.files_sha, "bridge": self.bridge_stats,
                "left_grid": {"convention": self.left_grid, "rule": LEFT_GRIDS[self.left_grid]},
                "split": self.split_source, "crop_size": self.crop_size if self.image_mode == "crop" else None,
            },
        }

    def units(self) -> list[str]:
        keys = [k for k in self.clips if self.only_split is None or self.splits[k] == self.only_split]
        return sorted(keys + list(self.broken))

    def extra_manifest(self) -> dict:
        return {"unlabelled_clips": sorted(k for k, v in self.label_join.items() if v == "unlabelled"),
                "timestamp_joined_clips": {k: v for k, v in sorted(self.label_join.items()) if v.startswith("timestamp")}}

    def convert_unit(self, unit: str) -> list[Track]:
        if unit in self.broken:
            raise HopeError(f"{self.broken[unit]}: no 'data' group (or not a readable HDF5 file)")
        import h5py

        scene, _, clip = unit.partition("::")
        path = self.files[scene]
        with h5py.File(path, "r") as f:
            group = f["data"][clip]
            where = f"{path.name}: clip {clip}"
            sides = [s for s in SIDES if f"{s}_pressure" in group]
            if not sides:
                raise HopeError(f"{where}: field 'right_pressure' missing (no glove dataset)")
            calib = _read_calibration(f, path.name)
            per_frame = ["timestamps", "rgb_images_jpeg", *(f"{s}_pressure" for s in sides),
                         *(f"{s}_hand_landmarks" for s in sides if f"{s}_hand_landmarks" in group),
                         *(["camera_poses"] if "camera_poses" in group else [])]
            for name in ("timestamps", "rgb_images_jpeg"):
                if name not in group:
                    raise HopeError(f"{where}: field '{name}' missing")
            lengths = {name: int(group[name].shape[0]) if group[name].shape else 0 for name in per_frame}
            n = min(lengths.values())
            if n < 1:
                short = min(lengths, key=lengths.get)
                raise HopeError(f"{where}: field '{short}' has {lengths[short]} frames; a clip needs at least one")
            ts = _check_timestamps(np.asarray(group["timestamps"][:n]), f"{where} field 'timestamps'")
            images = [jpeg_bytes(e, f"{where} field 'rgb_images_jpeg' frame {i}")
                      for i, e in enumerate(group["rgb_images_jpeg"][:n])]
            poses = np.asarray(group["camera_poses"][:n], np.float64) if "camera_poses" in group else None
            quality = _read_quality(group)
            data = {s: (np.asarray(group[f"{s}_pressure"][:n]),
                        np.asarray(group[f"{s}_hand_landmarks"][:n], np.float64)
                        if f"{s}_hand_landmarks" in group else None) for s in sides}
            pressure_attrs = {s: dict(group[f"{s}_pressure"].attrs) for s in sides}
            recordings = {s: self._recording(f, path, s) for s in sides}
        image_size = _image_size(images[0], calib, where)
        base_meta = {"scene": scene, "clip": clip, "file": path.name, "frames": n,
                     "labels": _clean_row(self.labels.get(unit)), "label_join": self.label_join.get(unit, "unlabelled"),
                     "quality": quality, "image_size_wh": image_size,
                     "image_size_attr_order": calib.get("image_size_order") if calib else None}
        if len(set(lengths.values())) > 1:
            base_meta["trimmed_from"] = lengths
        tracks, skipped = [], {}
        for side in sides:
            raw, landmarks = data[side]
            try:  # one glove's bad data costs its track, not the other glove's
                tracks.append(self._track(unit, side, raw, landmarks, ts, images, poses, calib, pressure_attrs[side],
                                          dict(base_meta), where, recordings[side]))
            except HopeError as e:
                skipped[f"{scene}:{clip}:{side}"] = str(e)
        return unit_tracks(unit, tracks, skipped)

    def _recording(self, f, path: Path, side: str) -> dict:
        """Per-taxel statistics of one glove over the whole scene file (the recording), for the dead
        rule and the percentile baseline: {"lo", "hi"[, "baseline"]} (256,) each. Cached per process
        (every clip of a scene needs the same numbers); clips whose grid is unreadable are left out."""
        st = path.stat()
        key = (str(path), st.st_mtime_ns, st.st_size, side, self.left_grid, self.baseline, self.baseline_percentile,
               np.packbits(self.layout.live).tobytes(), np.packbits(self.layout.erased).tobytes())
        if key in _RECORDINGS:
            _RECORDINGS.move_to_end(key)
            return _RECORDINGS[key]
        live = self.layout.live
        rows = []
        for name, group in f["data"].items():
            ds = group.get(f"{side}_pressure") if hasattr(group, "get") else None
            if ds is None:
                continue
            try:
                grid = _as_grid(np.asarray(ds[()]), dict(ds.attrs), name)
            except HopeError:
                continue
            if side == "left":
                grid = left_grid_as_right(grid, self.left_grid)
            flat = grid.reshape(grid.shape[0], GRID * GRID).astype(np.float64)
            flat = flat[np.isfinite(flat[:, live]).all(1)]
            # a clip that its own conversion refuses does not speak for the recording
            if flat.size and 0 <= flat[:, live].min() and flat[:, live].max() <= RAW_MAX + 0.5 \
                    and self._erased_problem(flat, side) is None:
                rows.append(flat)
        allrows = np.concatenate(rows) if rows else np.zeros((0, GRID * GRID))
        stats = {"lo": allrows.min(0) if len(allrows) else np.full(GRID * GRID, np.nan),
                 "hi": allrows.max(0) if len(allrows) else np.full(GRID * GRID, np.nan), "frames": len(allrows)}
        if self.baseline == "percentile":
            stats["baseline"] = (np.percentile(allrows, self.baseline_percentile, axis=0) if len(allrows)
                                 else np.full(GRID * GRID, np.nan))
        _RECORDINGS[key] = stats
        while len(_RECORDINGS) > RECORDINGS_CACHED:
            _RECORDINGS.popitem(last=False)
        return stats

    # ------------------------------------------------------------------ one track
    def _track(self, unit, side, raw, landmarks, ts, images, poses, calib, attrs, meta, where, recording) -> Track:
        n = ts.shape[0]
        frames = Track.empty_labels(n)
        frames["timestamp_ns"] = ts
        frames["source_frame"] = np.arange(n, dtype=np.int64)
        field = f"{side}_pressure"
        grid = _as_grid(raw, attrs, f"{where} field '{field}'")
        if side == "left":
            grid = left_grid_as_right(grid, self.left_grid)
        pressure, valid, taxel_meta = self.taxel_pressure(grid.reshape(n, GRID * GRID), f"{where} field '{field}'",
                                                          recording, side=side)
        lifted, support = self.lifter.lift(pressure, taxel_meta.pop("_mask"))
        pv = support[None, :] & valid[:, None]
        p = np.where(pv, np.maximum(lifted, 0.0), 0.0).astype(np.float32)
        frames["pressure"], frames["pressure_valid"] = p, pv
        frames["contact"], frames["contact_valid"] = pv & (p > self.threshold), pv.copy()
        meta.update(taxel_meta)

        lm_ok = np.zeros(n, bool)
        lm_cam = None
        if landmarks is not None:
            if landmarks.shape[1:] != (21, 3):
                raise HopeError(f"{where} field '{side}_hand_landmarks': shape {landmarks.shape}, expected (T, 21, 3)")
            finite = np.isfinite(landmarks).all(axis=(1, 2))
            stale = np.zeros(n, bool)
            stale[1:] = (landmarks[1:].view(np.int64) == landmarks[:-1].view(np.int64)).all(axis=(1, 2)) & finite[1:]
            lm_ok = finite & ~stale
            meta["nan_landmark_frames"] = np.flatnonzero(~finite).tolist()
            meta["stale_landmark_frames"] = np.flatnonzero(stale).tolist()
            if self.fit_keypoints:
                problem = _joint_order_problem(landmarks, lm_ok)
                if problem:
                    raise HopeError(f"{where} field '{side}_hand_landmarks': {problem}")
            if poses is not None and calib is not None:
                lm_cam = _world_to_camera(landmarks, poses, calib["T_device_camera"])
                lm_ok &= np.isfinite(lm_cam).all(axis=(1, 2))
                front = (lm_cam[lm_ok][..., 2] > 0).all(-1)
                if (self.fit_keypoints or self.image_mode == "crop") and front.size and front.mean() < 0.5:
                    raise HopeError(f"{where} field '{side}_hand_landmarks': {100 * (1 - front.mean()):.0f}% of frames "
                                    f"lie behind the camera after T_device_camera . inv(camera_poses); the camera "
                                    f"chain does not hold for this file")
        K = calib["K"] if calib is not None else np.zeros((3, 3))
        frames["camera_K"] = np.repeat(K[None].astype(np.float32), n, 0)
        out_images = images
        if self.image_mode == "crop":
            if calib is None:
                raise HopeError(f"{where}: field 'calibration/rgb' missing, needed by --image-mode crop")
            out_images, frames["camera_K"] = self._crop(images, lm_cam, lm_ok, K, meta["image_size_wh"], where)
        self._mano(frames, meta, side, lm_cam, lm_ok, landmarks, unit, where, K)
        bad = frames["mano_valid"] & ~finite_mano_mask(frames)  # NaN or absurd fits/estimates: masked
        if bad.any():
            mask_mano(frames, bad)
            meta["masked_frames"] = {"mano": np.flatnonzero(bad).tolist()}
        scene, clip = meta["scene"], meta["clip"]
        return Track(track_id=f"{scene}:{clip}:{side}", split=self.splits.get(unit, "unassigned"), side=side,
                     camera=CAMERA_ID, sequence=f"{scene}/{clip}", frames=frames, images=out_images, meta=meta)

    def taxel_pressure(self, raw: np.ndarray, where: str, recording: dict | None = None, side: str = "right"
                       ) -> tuple[np.ndarray, np.ndarray, dict]:
        """(T, 256) raw readings -> (T, 256) pressure in the store's unit, (T,) frame validity, metadata
        (with the live-taxel mask under '_mask').

        `recording`: per-taxel {"lo", "hi"[, "baseline"]} over the whole scene file (see `_recording`);
        by default the clip itself is the recording. Dead taxels (DEAD_TAXEL_RULE) are masked out, so
        the vertices only they cover leave pressure_valid."""
        raw = raw.astype(np.float64)
        live = self.layout.live
        finite = np.isfinite(raw[:, live]).all(1)
        rl = raw[finite][:, live]
        if rl.size and (rl.min() < 0 or rl.max() > RAW_MAX + 0.5):
            raise HopeError(f"{where}: values span {rl.min():g}..{rl.max():g}, expected raw glove readings in "
                            f"0..{RAW_MAX:g} (3072 = unloaded)")
        problem = self._erased_problem(raw[finite], side)
        if problem:
            raise HopeError(f"{where}: {problem}")
        if recording is None:
            ok = raw[finite]
            recording = {"lo": ok.min(0) if len(ok) else np.full(raw.shape[1], np.nan),
                         "hi": ok.max(0) if len(ok) else np.full(raw.shape[1], np.nan)}
            if self.baseline == "percentile":
                recording["baseline"] = (np.percentile(ok, self.baseline_percentile, axis=0) if len(ok)
                                         else np.full(raw.shape[1], np.nan))
        dead = live & (recording["lo"] == recording["hi"]) & (recording["lo"] < RAW_MAX)
        if self.baseline == "fixed":
            b = np.full(raw.shape[1], RAW_MAX)
        else:
            b = recording["baseline"]
            dead |= live & ~(b > 0)
        mask = live & ~dead
        with np.errstate(all="ignore"):
            peak = np.nanmax(np.where(finite[:, None], raw, np.nan), axis=0) if finite.any() else np.zeros(raw.shape[1])
        rest = peak[mask]
        if rest.size and np.median(rest) < RAW_MAX / 2:
            raise HopeError(f"{where}: median taxel peak over the clip is {np.median(rest):g}, expected near "
                            f"{RAW_MAX:g} (unloaded); the pressure polarity or scale is not the glove's")
        with np.errstate(divide="ignore", invalid="ignore"):
            rel = np.clip((b[None, :] - raw) / b[None, :], 0.0, 1.0)
        rel = np.where(mask[None, :] & finite[:, None], rel, 0.0)
        if self.kpa_scale is not None:
            rel = rel * self.kpa_scale
        names = lambda m: [f"{i // GRID}-{i % GRID}" for i in np.flatnonzero(m)]  # noqa: E731
        meta = {"_mask": mask, "dead_taxels": names(dead), "dead_taxel_rule": DEAD_TAXEL_RULE_NAME,
                "invalid_pressure_frames": np.flatnonzero(~finite).tolist(),
                "erased_cells_max_raw": float(np.nanmax(raw[finite][:, ~live])) if (~live).any() and finite.any()
                else None}
        return rel, finite, meta

    def _erased_problem(self, raw: np.ndarray, side: str = "right") -> str | None:
        """Why finite frames (T, 256) disagree with the layout's erased list, or None: an erased cell
        carries no sensor and reads about 0."""
        erased = self.layout.erased
        if not len(raw) or not erased.any():
            return None
        med = np.median(raw[:, erased], axis=0)
        loud = np.flatnonzero(erased)[med > ERASED_MAX_MEDIAN]
        if not loud.size:
            return None
        return (f"{loud.size} cell(s) that the layout's erasedNodes lists read like live taxels (cell "
                f"{loud[0] // GRID}-{loud[0] % GRID}: median {np.median(raw[:, loud[0]]):g}; erased cells read about "
                f"0): the layout {self.layout.path.name} does not match this glove's data" +
                (f" (read with --left-grid {self.left_grid}; the other convention is "
                 f"{next(k for k in LEFT_GRIDS if k != self.left_grid)})" if side == "left" else ""))

    # ------------------------------------------------------------------ images
    def _crop(self, images, lm_cam, lm_ok, K, image_size, where):
        n = len(images)
        w, h = image_size
        boxes = [None] * n
        if lm_cam is not None and lm_ok.any():
            z = lm_cam[..., 2:3]
            px = np.concatenate([K[0, 0] * lm_cam[..., :1] / z + K[0, 2], K[1, 1] * lm_cam[..., 1:2] / z + K[1, 2]], -1)
            good = np.flatnonzero(lm_ok & (z[..., 0] > 0).all(1))
            for i in good:
                boxes[i] = crop_box(px[i], w, h)
            if good.size:
                nearest = good[np.abs(np.arange(n)[:, None] - good[None, :]).argmin(1)]
                boxes = [boxes[j] for j in nearest]
        default = ((w - min(w, h)) / 2, (h - min(w, h)) / 2, float(min(w, h)))
        boxes = [b if b is not None else default for b in boxes]
        out = [crop_image(images[i], boxes[i], self.crop_size, f"{where} field 'rgb_images_jpeg' frame {i}")
               for i in range(n)]
        ks = np.stack([crop_intrinsics(K, b, self.crop_size) for b in boxes]).astype(np.float32)
        return out, ks

    # ------------------------------------------------------------------ MANO
    def _mano(self, frames, meta, side, lm_cam, lm_ok, landmarks, unit, where, K):
        n = frames["mano_valid"].shape[0]
        if self.estimates is not None:
            self._attach_estimates(frames, meta, side, unit, n, K)
            return
        if not self.fit_keypoints:
            return
        if landmarks is None:
            meta["mano_note"] = f"no {side}_hand_landmarks: MANO not fitted"
            return
        if lm_cam is None:
            raise HopeError(f"{where}: field 'camera_poses' or 'calibration/rgb/T_device_camera' missing, needed to put "
                            f"landmarks in the camera frame for --fit-keypoints")
        from converters.keypoint_fit import fit_keypoints
        from hope_data.mano import get_layer

        fit = fit_keypoints(get_layer(self.mano_dir, side, left_model=LEFT_MODEL), lm_cam, lm_ok,
                            iterations=self.fit_iterations)
        ok = lm_ok & (fit.error_m <= self.max_fit_error)
        for name, value in (("mano_global_orient", fit.global_orient), ("mano_hand_pose", fit.hand_pose),
                            ("mano_betas", fit.betas), ("mano_transl", fit.transl)):
            frames[name] = np.where(ok[:, None], value, 0.0).astype(np.float32)
        frames["mano_valid"] = ok
        meta["keypoint_fit_error_mm"] = [None if not np.isfinite(e) else round(float(e) * 1e3, 3) for e in fit.error_m]
        if lm_ok.any() and np.nanmedian(fit.error_m[lm_ok]) > self.max_fit_error:
            meta["mano_note"] = (f"median keypoint fit error {np.nanmedian(fit.error_m[lm_ok]) * 1e3:.1f} mm: mirrored "
                                 f"landmarks? (the official fit negates x)")

    def _attach_estimates(self, frames, meta, side, unit, n, K):
        from hope_data.hand_estimates import load_estimates
        from hope_data.mano import get_layer, rest_wrist_joint

        scene, _, clip = unit.partition("::")
        folder = self.estimates / scene
        # <clip>_<side>.* for either hand; a bare <clip>.* is the right hand (the release is right-handed)
        names = [f"{clip}_{side}"] + ([clip] if side == "right" else [])
        entries = sorted(folder.iterdir()) if folder.is_dir() else []
        candidates = [p for name in names for p in entries if p.stem == name or p.name == name]
        if not candidates:
            meta["mano_note"] = f"no estimates under {folder} for {clip}"
            return
        est = load_estimates(candidates[0], self.estimates_format, side=side, num_frames=None, mano_dir=self.mano_dir)
        if side == "left" and est.left_model != LEFT_MODEL:
            raise HopeError(f"{candidates[0]}: estimates for the {est.left_model!r} left MANO model; OpenTouch stores "
                            f"hold the {LEFT_MODEL!r} one (mano_left_model)")
        if est.num_frames < n:
            raise HopeError(f"{candidates[0]}: estimates cover {est.num_frames} frames, clip {clip} has {n}")
        if est.camera_K is not None:
            est = est.in_camera(K, rest_wrist_joint(get_layer(self.mano_dir, side, left_model=LEFT_MODEL), est.betas))
        for name, value in (("mano_global_orient", est.global_orient), ("mano_hand_pose", est.hand_pose),
                            ("mano_betas", est.betas), ("mano_transl", est.transl)):
            frames[name] = np.asarray(value[:n], np.float32)
        frames["mano_valid"] = np.asarray(est.valid[:n], bool)
        meta["estimates_file"] = str(candidates[0])
        meta["estimates_notes"] = list(est.notes)


# ---------------------------------------------------------------------------------------------- helpers

def _sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _as_grid(raw: np.ndarray, attrs: dict, where: str) -> np.ndarray:
    if raw.ndim == 3 and raw.shape[1:] == (GRID, GRID):
        return raw
    shape = tuple(int(x) for x in np.asarray(attrs.get("grid_shape", ()))) if "grid_shape" in attrs else None
    if raw.ndim == 2 and raw.shape[1] == GRID * GRID and shape in (None, (GRID, GRID)):
        return raw.reshape(-1, GRID, GRID)
    raise HopeError(f"{where}: shape {raw.shape}, expected (T, 16, 16)")


def _check_timestamps(ts: np.ndarray, where: str) -> np.ndarray:
    """int64 ns, as inferred; a float or a per-frame step far from video rates means another unit."""
    if ts.dtype.kind == "f" and not np.all(ts == np.round(ts)):
        raise HopeError(f"{where}: dtype {ts.dtype} with fractional values, expected int64 nanoseconds")
    ts = ts.astype(np.int64)
    if ts.size > 1:
        step = float(np.median(np.diff(ts)))
        if not 1e6 <= step <= 1e9:  # 1 ms .. 1 s per frame in ns
            raise HopeError(f"{where}: median frame step is {step:g}, expected nanoseconds (about 3.3e7 at 30 Hz)")
    return ts


def _joint_order_problem(landmarks: np.ndarray, ok: np.ndarray) -> str | None:
    from converters.keypoint_fit import check_joint_order

    return check_joint_order(landmarks, ok)


def _read_calibration(f, name: str) -> dict | None:
    rgb = f.get("calibration/rgb")
    if rgb is None:
        return None
    try:
        focal = float(np.asarray(rgb["focal_length"][()]).reshape(-1)[0])
        pp = np.asarray(rgb["principal_point"][()], np.float64).reshape(-1)
        t_dc = np.asarray(rgb["T_device_camera"][()], np.float64) if "T_device_camera" in rgb else None
        size = np.asarray(rgb["image_size"][()]).reshape(-1) if "image_size" in rgb else None
    except KeyError as e:
        raise HopeError(f"{name}: field 'calibration/rgb/{e.args[0]}' missing") from None
    if pp.shape != (2,) or not np.isfinite(focal) or focal <= 0:
        raise HopeError(f"{name}: field 'calibration/rgb' has focal_length {focal} and principal_point {pp.tolist()}")
    if t_dc is not None and t_dc.shape != (4, 4):
        raise HopeError(f"{name}: field 'calibration/rgb/T_device_camera' has shape {t_dc.shape}, expected (4, 4)")
    K = np.array([[focal, 0, pp[0]], [0, focal, pp[1]], [0, 0, 1]])
    return {"K": K, "T_device_camera": t_dc, "image_size": None if size is None else size.astype(int).tolist()}


def _image_size(jpeg: bytes, calib: dict | None, where: str) -> list[int]:
    """(W, H) of the first frame from its JPEG header; the attribute's order is checked against it."""
    import cv2

    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise HopeError(f"{where} field 'rgb_images_jpeg' frame 0: JPEG does not decode")
    wh = [int(img.shape[1]), int(img.shape[0])]
    if calib is not None and calib["image_size"] is not None:
        calib["image_size_order"] = ("WH" if calib["image_size"] == wh else
                                     "HW" if calib["image_size"] == wh[::-1] else "differs from the JPEG size")
    return wh


def _read_quality(group) -> dict | None:
    if "labels" not in group:
        return None
    rec = group["labels"][()]
    rec = rec[0] if getattr(rec, "shape", ()) else rec
    names = rec.dtype.names or ()
    return {k: int(rec[k]) for k in names}


def _clean_row(row: dict | None) -> dict | None:
    if row is None:
        return None
    return {k: v for k, v in row.items() if k is not None}


def _world_to_camera(points: np.ndarray, poses: np.ndarray, t_dc: np.ndarray | None) -> np.ndarray:
    """p_cam = T_device_camera . inv(camera_pose_t) . p_world (the chain checked by third parties)."""
    good = np.isfinite(poses).all(axis=(1, 2))
    good[good] = np.abs(np.linalg.det(poses[good])) > 1e-9
    t = np.full_like(poses, np.nan)  # a missing or singular pose puts that frame's landmarks at NaN
    t[good] = np.linalg.inv(poses[good])
    if t_dc is not None:
        t = t_dc[None] @ t
    return np.einsum("tij,tkj->tki", t[:, :3, :3], points) + t[:, None, :3, 3]


# ---------------------------------------------------------------------------------------------- CLI

def command(
    raw: Annotated[Path, typer.Argument(help="Folder with the scene .hdf5 files (or its parent with data/).")],
    out: Annotated[Path, typer.Argument(help="Output HOPE store folder.")],
    mano_dir: ManoDir = None,
    layout: Annotated[Path, typer.Option("--layout", help="handLayoutNewest_meshid.json from the OpenTouch code.")] = ...,
    subdiv_mesh: Annotated[Path, typer.Option("--subdiv-mesh", help="mano_right_neutral_subdiv.obj (the mesh the "
                                              "layout's mano_vid ids index).")] = ...,
    image_mode: Annotated[str, typer.Option(help="full: source JPEGs unchanged; crop: 224 px square hand crop.")] = "full",
    baseline: Annotated[str, typer.Option(help="fixed: b = 3072; percentile: per-taxel high percentile of the clip.")] = "fixed",
    baseline_percentile: Annotated[float, typer.Option(help="Percentile for --baseline percentile.")] = 99.0,
    kpa_scale: Annotated[Optional[float], typer.Option(help="kPa per unit of relative pressure (an assumption, "
                                                     "recorded in the store); default: store relative pressure.")] = None,
    contact_threshold: Annotated[Optional[float], typer.Option(help="Contact when pressure > this, in the store's "
                                                             "unit (default 0.05 relative, 1.0 kPa).")] = None,
    fit_keypoints: Annotated[bool, typer.Option("--fit-keypoints", help="Fit MANO to the release's 21 landmarks "
                                                "(the release has no MANO; without this or --estimates the store "
                                                "has no hand inputs and cannot train).")] = False,
    fit_iterations: Annotated[int, typer.Option(help="Optimiser steps of --fit-keypoints.")] = 300,
    max_fit_error_mm: Annotated[float, typer.Option(help="--fit-keypoints: a frame whose mean joint error exceeds "
                                                    "this has no MANO.")] = 15.0,
    estimates: Annotated[Optional[Path], typer.Option(help="Folder of reconstructor output: <scene>/<clip>[_side].*")] = None,
    estimates_format: Annotated[Optional[str], typer.Option(help="hawor | hamer | wilor | hope")] = None,
    split_file: Annotated[Optional[Path], typer.Option(help="JSON {split: ['scene::clip', ...]}.")] = None,
    annotations: Annotated[Optional[Path], typer.Option(help="Annotation folder (every .csv / .tsv in it, "
                                                      "recursively) or one table (default RAW/final_annotations).")]
    = None,
    sigma_mm: Annotated[float, typer.Option(help="Geodesic Gaussian smoothing sigma (mm).")] = 5.0,
    smoothing_iterations: Annotated[int, typer.Option(help="Smoothing passes K.")] = 2,
    left_grid: Annotated[str, typer.Option(help="How a left-glove cell (r, c) finds its layout key (recorded): "
                                           "identity (key r-c, the right layout as is, as the official "
                                           "export_tactile_mano renders left_pressure) | anti-transpose (key "
                                           "(15-c)-(15-r), the mirror of the official collection preview).")]
    = DEFAULT_LEFT_GRID,
    taxel_weighting: Annotated[str, typer.Option(help="uniform: a vertex is the plain mean of the taxels covering "
                                                 "it (the paper's eq. 1); coverage: weighted by each taxel's "
                                                 "barycentric coverage (recorded).")] = "uniform",
    pressure_valid: Annotated[str, typer.Option(help="Which vertices hold a measured label: palmar-covered (palmar "
                                                "vertices a live taxel covers; the paper's palmar set), "
                                                "palmar-reached (palmar vertices the smoothed field reaches), "
                                                "support (every vertex it reaches, dorsal ones too).")] = "palmar-covered",
    support_min_weight: Annotated[float, typer.Option(help="With --pressure-valid palmar-reached or support: only "
                                                      "vertices drawing more than this fraction of their smoothing "
                                                      "mass from covered vertices (0: the exact support).")] = 0.0,
    workers: Workers = 1, limit: Limit = None, resume: Resume = False, overwrite: Overwrite = False,
    part: Part = None, strict: Strict = False, fmt: Format = "zarr", split: Split = None,
) -> None:
    """OpenTouch tactile glove: per-vertex relative pressure (or kPa with --kpa-scale) on MANO."""
    arguments = {k: (str(v) if isinstance(v, Path) else v) for k, v in locals().items()}
    converter = OpenTouchConverter(
        raw, mano_dir=mano_dir, layout=layout, subdiv_mesh=subdiv_mesh, image_mode=image_mode, baseline=baseline,
        baseline_percentile=baseline_percentile, kpa_scale=kpa_scale, contact_threshold=contact_threshold,
        fit_keypoints=fit_keypoints, estimates=estimates, estimates_format=estimates_format, split_file=split_file,
        annotations=annotations, only_split=split, sigma=sigma_mm / 1000.0, iterations=smoothing_iterations,
        left_grid=left_grid, taxel_weighting=taxel_weighting, pressure_valid=pressure_valid,
        fit_iterations=fit_iterations, max_fit_error_mm=max_fit_error_mm,
        support_min_weight=support_min_weight, arguments=arguments)
    exit_with(run_cli(converter, out, workers=workers, limit=limit, resume=resume, overwrite=overwrite, part=part,
                      strict=strict, fmt=fmt))

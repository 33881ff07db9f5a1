"""How the Hugging Face Hub sees a store and its Parquet export: licence ids, size categories, split names, the
column types (of clips and of the export's tables) and the configs that point the Hub's loader at the files."""
from __future__ import annotations

import re

import numpy as np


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

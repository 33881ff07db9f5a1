"""HACO's files for MOW: its split lists (mow_{train,test}.npy), its released per-image contact labels and the
folders where they lie."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from hope_data.errors import HopeError


def read_haco_label(path: Path) -> np.ndarray:
    """One of HACO's released per-image labels (preprocessed_data/<split>/contact_data/<image_id>.npy):
    778 values of 0 or 1 (np.save of float32 contact_h), read without pickle -> bool (778,)."""
    try:
        arr = np.load(path, allow_pickle=False)
    except ValueError as e:
        why = "a pickled object array" if "allow_pickle" in str(e) else f"not a readable .npy file ({e})"
        raise HopeError(f"{path}: HACO contact label is {why}") from None
    except (OSError, EOFError) as e:
        raise HopeError(f"{path}: HACO contact label is not a readable .npy file ({e})") from None
    if arr.shape != (778,) or not np.issubdtype(arr.dtype, np.number):
        raise HopeError(f"{path}: HACO contact label has dtype {arr.dtype} shape {arr.shape}, expected 778 numbers")
    values = arr.astype(np.float64)
    if not np.all((values == 0) | (values == 1)):
        raise HopeError(f"{path}: HACO contact label holds values other than 0 and 1 (e.g. {values[(values != 0) & (values != 1)][0]!r})")
    return values == 1


def read_split_file(path: Path) -> list[str]:
    """A mow_{train,test}.npy list of image ids. HACO reads it with np.load's default
    allow_pickle=False, so the real file is a plain string array; an object array is refused."""
    if not Path(path).is_file():
        raise HopeError(f"{path}: split file not found")
    try:
        ids = np.load(path, allow_pickle=False)
    except ValueError as e:
        if "allow_pickle" in str(e):
            raise HopeError(f"{path}: split file is a pickled object array; re-save it as a string array "
                            "(np.save(path, np.array(ids, dtype=str)))") from None
        raise HopeError(f"{path}: not a readable .npy file ({e})") from None
    except (OSError, EOFError) as e:
        raise HopeError(f"{path}: not a readable .npy file ({e})") from None
    if ids.dtype.kind == "S":
        ids = np.char.decode(ids, "utf-8")
    if ids.dtype.kind != "U" or ids.ndim != 1:
        raise HopeError(f"{path}: split file holds dtype {ids.dtype} shape {ids.shape}, expected a 1-D list of image ids")
    return [str(x) for x in ids]


def split_name(split_file: Path | None) -> str:
    """mow_test.npy -> 'test', mow_train.npy -> 'train'; without a split file every image is 'all'."""
    if split_file is None:
        return "all"
    stem = Path(split_file).stem.lower()
    for name in ("test", "train", "val"):
        if name in stem.split("_") or stem.endswith(name):
            return name
    return re.sub(r"[^a-z0-9_]", "_", stem)


def haco_label_dirs(raw: Path, split: str, explicit: Path | str | None = None) -> list[Path]:
    """Folders of HACO's released labels: `explicit`, else HACO's layout found beside or inside RAW
    (data/MOW/preprocessed_data/<split>/contact_data next to data/MOW/data = RAW)."""
    if explicit is not None:
        path = Path(explicit)
        if not path.is_dir():
            raise HopeError(f"{path}: --haco-labels folder not found")
        return [path]
    splits = [split] if split in ("test", "train") else ["test", "train"]
    found = [base / "preprocessed_data" / s / "contact_data" for base in (Path(raw), Path(raw).parent) for s in splits]
    return [d for d in found if d.is_dir()]

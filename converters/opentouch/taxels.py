"""Raw glove readings -> taxel pressure in the store's unit: the baseline (fixed 3072 or a per-taxel recording
percentile), the dead-taxel rule over the recording (the scene file), and the check that the layout's erased
cells read like erased cells."""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from converters.opentouch.lift import TaxelLayout, left_grid_as_right
from converters.opentouch.reading import as_grid
from converters.opentouch.release import DEAD_TAXEL_RULE_NAME, ERASED_MAX_MEDIAN, GRID, LEFT_GRIDS, RAW_MAX
from hope_data.errors import HopeError

_RECORDINGS: "OrderedDict[tuple, dict]" = OrderedDict()  # per process: scene-file taxel statistics
RECORDINGS_CACHED = 4


@dataclass(frozen=True)
class TaxelReading:
    """How this conversion reads a glove's raw grid (the converter's --baseline, --baseline-percentile,
    --kpa-scale and --left-grid, and the layout)."""

    layout: TaxelLayout
    baseline: str  # "fixed" | "percentile"
    baseline_percentile: float
    kpa_scale: float | None  # kPa per unit of relative pressure; None: relative
    left_grid: str  # LEFT_GRIDS

    def _stats(self, rows: np.ndarray, width: int) -> dict:
        """Per-taxel {"lo", "hi"[, "baseline"]} over finite frames `rows` (NaN where there is none)."""
        stats = {"lo": rows.min(0) if len(rows) else np.full(width, np.nan),
                 "hi": rows.max(0) if len(rows) else np.full(width, np.nan)}
        if self.baseline == "percentile":
            stats["baseline"] = (np.percentile(rows, self.baseline_percentile, axis=0) if len(rows)
                                 else np.full(width, np.nan))
        return stats

    def recording(self, f, path: Path, side: str) -> dict:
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
                grid = as_grid(np.asarray(ds[()]), dict(ds.attrs), name)
            except HopeError:
                continue
            if side == "left":
                grid = left_grid_as_right(grid, self.left_grid)
            flat = grid.reshape(grid.shape[0], GRID * GRID).astype(np.float64)
            flat = flat[np.isfinite(flat[:, live]).all(1)]
            # a clip that its own conversion refuses does not speak for the recording
            if flat.size and 0 <= flat[:, live].min() and flat[:, live].max() <= RAW_MAX + 0.5 \
                    and self.erased_problem(flat, side) is None:
                rows.append(flat)
        allrows = np.concatenate(rows) if rows else np.zeros((0, GRID * GRID))
        stats = {**self._stats(allrows, GRID * GRID), "frames": len(allrows)}
        _RECORDINGS[key] = stats
        while len(_RECORDINGS) > RECORDINGS_CACHED:
            _RECORDINGS.popitem(last=False)
        return stats

    def pressure(self, raw: np.ndarray, where: str, recording: dict | None = None, side: str = "right"
                 ) -> tuple[np.ndarray, np.ndarray, dict]:
        """(T, 256) raw readings -> (T, 256) pressure in the store's unit, (T,) frame validity, metadata
        (with the live-taxel mask under '_mask').

        `recording`: per-taxel {"lo", "hi"[, "baseline"]} over the whole scene file (see `recording`);
        by default the clip itself is the recording. Dead taxels (DEAD_TAXEL_RULE) are masked out, so
        the vertices only they cover leave pressure_valid."""
        raw = raw.astype(np.float64)
        live = self.layout.live
        finite = np.isfinite(raw[:, live]).all(1)
        rl = raw[finite][:, live]
        if rl.size and (rl.min() < 0 or rl.max() > RAW_MAX + 0.5):
            raise HopeError(f"{where}: values span {rl.min():g}..{rl.max():g}, expected raw glove readings in "
                            f"0..{RAW_MAX:g} (3072 = unloaded)")
        problem = self.erased_problem(raw[finite], side)
        if problem:
            raise HopeError(f"{where}: {problem}")
        if recording is None:
            recording = self._stats(raw[finite], raw.shape[1])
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

    def erased_problem(self, raw: np.ndarray, side: str = "right") -> str | None:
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

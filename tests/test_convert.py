"""The shared conversion machinery: per-unit failures, resume after a crash, workers, parts, CLI."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hope_data.convert import Converter, in_part, run_conversion
from hope_data.errors import HopeError
from hope_data.store import MANIFEST, STAGING, Track, open_store
from hope_data.validate import validate_store

THRESHOLD = 1.0


class ToyConverter(Converter):
    """Reads RAW/<unit>.npy: a (frames, 778) pressure field in kPa. A unit named bad_* is broken."""

    name = "toy"

    def store_attrs(self) -> dict:
        return {"source_release": "toy-1", "pressure_unit": "kPa",
                "contact_rule": {"kind": "force", "threshold": THRESHOLD, "unit": "kPa"},
                "mano_origin": "none", "image_mode": "none",
                "licence": {"name": "test", "redistribution": "allowed"}}

    def units(self) -> list[str]:
        return sorted(p.stem for p in self.raw.glob("*.npy"))

    def convert_unit(self, unit: str):
        crash_on = self.arguments.get("crash_on")
        if unit == crash_on:
            raise KeyboardInterrupt  # a kill mid-run: nothing of this unit may land
        path = self.raw / f"{unit}.npy"
        pressure = np.load(path, allow_pickle=False)
        if pressure.ndim != 2 or pressure.shape[1] != 778:
            raise HopeError(f"{path}: field 'pressure' has shape {pressure.shape}, expected (frames, 778)")
        n = pressure.shape[0]
        f = Track.empty_labels(n)
        f["pressure"] = pressure.astype(np.float32)
        f["pressure_valid"][:] = True
        f["contact_valid"][:] = True
        f["contact"] = f["pressure"] > THRESHOLD
        f["source_frame"] = np.arange(n, dtype=np.int64)
        for cam in ("a", "b"):
            yield Track(f"{unit}:{cam}", "train", "right", cam, unit, f, [b""] * n)


def _raw(tmp_path: Path, n_units: int = 5, bad: bool = True) -> Path:
    raw = tmp_path / "raw"
    raw.mkdir()
    rng = np.random.default_rng(0)
    for i in range(n_units):
        np.save(raw / f"seq{i:02d}.npy", rng.uniform(0, 2, size=(4 + i, 778)))
    if bad:
        np.save(raw / "bad_shape.npy", np.zeros((3, 5)))
    return raw


def _expected(raw: Path, unit: str) -> np.ndarray:
    return np.load(raw / f"{unit}.npy").astype(np.float32)


def test_broken_unit_is_reported_and_others_convert(tmp_path):
    raw = _raw(tmp_path)
    report = run_conversion(ToyConverter(raw), tmp_path / "out", progress=False)
    assert report.units_converted == 5
    assert set(report.failed) == {"bad_shape"}
    assert "bad_shape.npy: field 'pressure' has shape (3, 5)" in report.failed["bad_shape"]
    store = open_store(tmp_path / "out")
    assert len(store.tracks) == 10
    manifest = json.loads((tmp_path / "out" / MANIFEST).read_text())
    assert "bad_shape" in manifest["failed_units"]
    t = next(t for t in store.tracks if t.track_id == "seq03:b")
    got = store.track_frames(t.index)
    np.testing.assert_array_equal(got["pressure"], _expected(raw, "seq03"))
    np.testing.assert_array_equal(got["contact"], _expected(raw, "seq03") > THRESHOLD)
    assert validate_store(tmp_path / "out") == []


def test_crash_leaves_no_complete_store_and_resume_finishes(tmp_path):
    raw = _raw(tmp_path, bad=False)
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        run_conversion(ToyConverter(raw, {"crash_on": "seq03"}), out, progress=False)
    assert not (out / MANIFEST).exists()
    with pytest.raises(HopeError, match="no manifest.json"):
        open_store(out)
    progress = json.loads((out / STAGING / "progress.json").read_text())
    assert sorted(progress["units_done"]) == ["seq00", "seq01", "seq02"]
    # Resume with other arguments is refused; with the same ones it converts only what is left.
    with pytest.raises(HopeError, match="resume_key"):
        run_conversion(ToyConverter(raw, {"crash_on": "other"}), out, resume=True, progress=False)
    conv = ToyConverter(raw, {"crash_on": "seq03"})
    conv.convert_unit = ToyConverter(raw).convert_unit  # the fault is gone; arguments unchanged
    report = run_conversion(conv, out, resume=True, progress=False)
    assert report.units_skipped_resume == 3 and report.units_converted == 2
    store = open_store(out)
    assert [t.track_id for t in store.tracks] == [f"seq{i:02d}:{c}" for i in range(5) for c in "ab"]
    for t in store.tracks:
        np.testing.assert_array_equal(store.track_frames(t.index)["pressure"], _expected(raw, t.sequence))
    assert validate_store(out) == []


def test_complete_store_needs_overwrite(tmp_path):
    raw = _raw(tmp_path, n_units=2, bad=False)
    out = tmp_path / "out"
    run_conversion(ToyConverter(raw), out, progress=False)
    with pytest.raises(HopeError, match="--overwrite"):
        run_conversion(ToyConverter(raw), out, progress=False)
    run_conversion(ToyConverter(raw), out, overwrite=True, progress=False)
    assert validate_store(out) == []


def test_workers_give_the_same_store_as_one_process(tmp_path):
    raw = _raw(tmp_path, n_units=4)
    run_conversion(ToyConverter(raw), tmp_path / "one", progress=False)
    run_conversion(ToyConverter(raw), tmp_path / "two", workers=2, progress=False)
    a, b = open_store(tmp_path / "one"), open_store(tmp_path / "two")
    assert [t.track_id for t in a.tracks] == [t.track_id for t in b.tracks]
    np.testing.assert_array_equal(a.read("pressure"), b.read("pressure"))


def test_parts_partition_the_units_and_open_as_one(tmp_path):
    raw = _raw(tmp_path, n_units=6, bad=False)
    for i in range(3):
        run_conversion(ToyConverter(raw), tmp_path / "out", part=f"{i}/3", progress=False)
    units = ToyConverter(raw).units()
    expected = [u for i in range(3) for u in units if in_part(u, (i, 3))]
    ds = open_store(tmp_path / "out")
    assert sorted({t.sequence for t in ds.tracks}) == sorted(units)
    assert [t.sequence for t in ds.tracks][::2] == expected
    t = ds.tracks[-1]
    np.testing.assert_array_equal(ds.clip(t.index, 1, 2, images=False)["pressure"], _expected(raw, t.sequence)[1:3])
    assert validate_store(tmp_path / "out") == []


def _cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hope_data.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=120)


def test_cli_validate_and_info(tmp_path):
    raw = _raw(tmp_path, n_units=2, bad=False)
    out = tmp_path / "out"
    run_conversion(ToyConverter(raw), out, progress=False)
    ok = _cli("validate", out)
    assert ok.returncode == 0, ok.stderr
    info = _cli("info", out)
    assert "4 tracks, 18 frames" in info.stdout and "778/778" in info.stdout
    # Tamper with one chunk: validate names the file, exits 1.
    chunk = next(p for p in sorted((out / "frames.zarr" / "pressure").rglob("*")) if p.is_file() and p.name != "zarr.json")
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))
    bad = _cli("validate", out)
    assert bad.returncode == 1
    assert "frames.zarr/pressure/" in bad.stderr and "sha256 mismatch" in bad.stderr


def test_cli_error_is_one_line(tmp_path):
    res = _cli("info", tmp_path / "missing")
    assert res.returncode == 1
    assert res.stderr.strip().count("\n") == 0 and res.stderr.startswith("error: ")
    assert str(tmp_path / "missing") in res.stderr


class DuplicateIdConverter(ToyConverter):
    """seq01's second track reuses the first one's id: a defect only the writer's checks see."""

    def convert_unit(self, unit: str):
        tracks = list(super().convert_unit(unit))
        if unit == "seq01":
            tracks[1].track_id = tracks[0].track_id
        yield from tracks


def test_a_unit_failing_the_writer_checks_lands_not_at_all(tmp_path):
    raw = _raw(tmp_path, n_units=3, bad=False)
    report = run_conversion(DuplicateIdConverter(raw), tmp_path / "out", progress=False)
    assert set(report.failed) == {"seq01"} and "'track_id' is not unique" in report.failed["seq01"]
    store = open_store(tmp_path / "out")
    assert [t.track_id for t in store.tracks] == ["seq00:a", "seq00:b", "seq02:a", "seq02:b"]
    assert store.num_frames == 2 * (4 + 6)
    assert validate_store(tmp_path / "out") == []

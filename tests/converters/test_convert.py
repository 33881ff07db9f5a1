"""The shared conversion machinery: per-unit failures, resume after a crash, workers, parts, CLI."""
from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from converters.conversion import Converter, in_part, run_conversion
from hope_data.errors import HopeError
from hope_data.store import IMAGE_CHUNK_BYTES, MANIFEST, STAGING, Track, open_store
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
        _hold(self.raw, unit)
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
        images = [_jpeg(unit, k) for k in range(n)] if self.arguments.get("images") else [b""] * n
        for cam in ("a", "b"):  # two cameras showing the same frames: each image is stored once
            yield Track(f"{unit}:{cam}", "train", "right", cam, unit, f, images)


class SomeBlank(ToyConverter):
    """The toy with unit ab_blank converted without images."""

    def convert_unit(self, unit: str):
        for t in super().convert_unit(unit):
            yield t if unit != "ab_blank" else Track(t.track_id, t.split, t.side, t.camera, t.sequence, t.frames,
                                                     [b""] * len(t.images))


def _jpeg(unit: str, k: int) -> bytes:
    import zlib

    import cv2

    rng = np.random.default_rng(zlib.crc32(f"{unit}/{k}".encode()))
    return cv2.imencode(".jpg", rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))[1].tobytes()


def _hold(raw: Path, unit: str) -> None:
    """Test hooks in RAW: record which process converts each unit; wait while RAW/hold_all or
    RAW/hold_<unit> exists."""
    (raw / "pids").mkdir(exist_ok=True)
    tmp = raw / "pids" / f".{unit}.{os.getpid()}"
    tmp.write_text(str(os.getpid()))
    os.replace(tmp, raw / "pids" / unit)  # readers never see an empty file
    while (raw / "hold_all").exists() or (raw / f"hold_{unit}").exists():
        time.sleep(0.05)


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


def test_no_unit_converting_leaves_no_staging(tmp_path):
    raw = tmp_path / "raw"
    raw.mkdir()
    for name in ("bad_a", "bad_b"):
        np.save(raw / f"{name}.npy", np.zeros((3, 5)))
    out = tmp_path / "out"
    with pytest.raises(HopeError, match=r"none of 2 toy sequences converted; first error: .*bad_a.npy: field 'pressure'"):
        run_conversion(ToyConverter(raw), out, progress=False)
    assert not (out / STAGING).exists() and not (out / MANIFEST).exists()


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
    # an interrupted feature extraction of the old store is part of what --overwrite replaces
    (out / ".features-staging" / "standin-patchstats").mkdir(parents=True)
    run_conversion(ToyConverter(raw), out, overwrite=True, progress=False)
    assert validate_store(out) == []
    assert not (out / ".features-staging").exists()


def test_workers_give_the_same_store_as_one_process(tmp_path):
    raw = _raw(tmp_path, n_units=4)
    run_conversion(ToyConverter(raw, {"images": True}), tmp_path / "one", progress=False)
    report = run_conversion(ToyConverter(raw, {"images": True}), tmp_path / "two", workers=2, progress=False)
    assert set(report.failed) == {"bad_shape"}
    pids = {p.read_text() for p in (raw / "pids").iterdir() if not p.name.startswith(".")}
    assert len(pids - {str(os.getpid())}) >= 1  # units were converted (and their images written) by workers
    _same_store(tmp_path / "one", tmp_path / "two")
    assert validate_store(tmp_path / "two") == []


def test_the_pool_converts_every_unit_while_the_first_sets_the_image_chunks(tmp_path):
    """The first unit to convert chooses the store's image chunk size; the other units convert meanwhile
    (none in the converting process), and the store equals one process's, also when the first unit fails
    or has no image (the next converted unit chooses, or the writer's default, as in one process)."""
    raw = _raw(tmp_path, n_units=4, bad=False)
    run_conversion(ToyConverter(raw, {"images": True}), tmp_path / "one", progress=False)
    (raw / "hold_seq00").write_text("")
    started = []

    def release() -> None:
        end = time.monotonic() + 60
        while time.monotonic() < end and not (raw / "pids" / "seq01").exists():
            time.sleep(0.02)
        started.append(sorted(p.name for p in (raw / "pids").iterdir() if not p.name.startswith(".")))
        (raw / "hold_seq00").unlink()

    for p in (raw / "pids").iterdir():
        p.unlink()
    releaser = threading.Thread(target=release)
    releaser.start()
    run_conversion(ToyConverter(raw, {"images": True}), tmp_path / "two", workers=2, progress=False)
    releaser.join()
    assert started == [["seq00", "seq01"]]  # the second worker took seq01 while seq00 was held
    pids = {p.read_text() for p in (raw / "pids").iterdir() if not p.name.startswith(".")}
    assert str(os.getpid()) not in pids
    _same_store(tmp_path / "one", tmp_path / "two")

    # the first unit broken, the second without images: one process takes the writer's default chunk,
    # and so does the pool (its workers would choose a smaller one from their own few bytes). The broken
    # unit fails last, after the blank one has finished and seq00 waits for the choice.
    np.save(raw / "aa_bad.npy", np.zeros((3, 5)))
    np.save(raw / "ab_blank.npy", np.zeros((2, 778)))
    run_conversion(SomeBlank(raw, {"images": True}), tmp_path / "one_b", progress=False)
    for p in (raw / "pids").iterdir():
        p.unlink()
    (raw / "hold_aa_bad").write_text("")

    def release_bad() -> None:
        _wait_for(lambda: (raw / "pids" / "seq00").exists(), what="seq00 to start")
        time.sleep(0.3)  # seq00 converted and waiting for the chunk size
        (raw / "hold_aa_bad").unlink()

    releaser = threading.Thread(target=release_bad)
    releaser.start()
    # a unit left waiting for the choice would hang the run: SIGTERM stops it (ConversionStopped) instead
    watchdog = threading.Timer(60, os.kill, (os.getpid(), signal.SIGTERM))
    watchdog.start()
    try:
        report = run_conversion(SomeBlank(raw, {"images": True}), tmp_path / "two_b", workers=2, progress=False)
    finally:
        watchdog.cancel()
        releaser.join()
    assert set(report.failed) == {"aa_bad"}
    _same_store(tmp_path / "one_b", tmp_path / "two_b")
    assert open_store(tmp_path / "two_b").array("image_bytes").chunks == (IMAGE_CHUNK_BYTES,)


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
    return subprocess.run([sys.executable, "-m", "converters.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=120)


def test_cli_validate_and_info(tmp_path, capsys):
    from converters.cli import main

    raw = _raw(tmp_path, n_units=2, bad=False)
    out = tmp_path / "out"
    run_conversion(ToyConverter(raw), out, progress=False)
    main(["validate", str(out)])
    main(["info", str(out)])
    info = capsys.readouterr().out
    assert "4 tracks, 18 frames" in info and "778/778" in info
    # Tamper with one chunk: validate names the file, exits 1.
    chunk = next(p for p in sorted((out / "frames.zarr" / "pressure").rglob("*")) if p.is_file() and p.name != "zarr.json")
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))
    with pytest.raises(SystemExit) as e:
        main(["validate", str(out)])
    err = capsys.readouterr().err
    assert e.value.code == 1
    assert "frames.zarr/pressure/" in err and "blake3 mismatch" in err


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


# -- one writer, killed runs, failing disks, start-up ------------------------------------------------------
ROOT = Path(__file__).resolve().parents[2]
_TOY_CLI = textwrap.dedent("""
    import sys
    from pathlib import Path
    sys.path[:0] = [{root!r}]
    import typer
    from tests.converters.test_convert import ToyConverter
    from converters.options import fail, run_cli
    from hope_data.errors import HopeError

    def toy(raw: Path, out: Path, workers: int = 1, resume: bool = False, images: bool = False,
            checkpoint: float = 30.0) -> None:
        import os
        os.environ["HOPE_CHECKPOINT_SECONDS"] = str(checkpoint)
        try:  # what hope-convert does with a HopeError (converters.cli.run_app), without loading every source
            code = run_cli(ToyConverter(raw, {{"images": images}}), out, workers=workers, resume=resume)
        except HopeError as e:
            fail(str(e))
        raise typer.Exit(code)

    typer.run(toy)
""").format(root=str(ROOT))


def _toy_cli(*args, preexec_fn=None, wait=True):
    cmd = [sys.executable, "-c", _TOY_CLI, *map(str, args)]
    if not wait:
        return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=preexec_fn)
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300, preexec_fn=preexec_fn)


def _wait_for(cond, timeout=60.0, what="condition"):
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def _same_store(a, b) -> None:
    sa, sb = open_store(a), open_store(b)
    assert [(t.track_id, t.start, t.length) for t in sa.tracks] == [(t.track_id, t.start, t.length) for t in sb.tracks]
    for name in ("pressure", "contact", "source_frame", "track"):
        np.testing.assert_array_equal(sa.read(name), sb.read(name), err_msg=name)
    assert sa.images(0, sa.num_frames) == sb.images(0, sb.num_frames)
    assert sa.array("image_bytes").chunks == sb.array("image_bytes").chunks  # the same layout, not only content


@pytest.mark.attack("a second conversion into the OUT of a running one",
                    "it fails at once naming the holder (pid, command); the running one publishes a valid store")
def test_second_writer_fails_at_once_and_the_first_finishes(tmp_path):
    raw = _raw(tmp_path, n_units=3, bad=False)
    (raw / "hold_all").write_text("")
    first = _toy_cli(raw, tmp_path / "out", wait=False)
    try:
        _wait_for(lambda: (raw / "pids").is_dir() and any((raw / "pids").iterdir()), what="the first conversion")
        t0 = time.monotonic()
        with pytest.raises(HopeError, match=rf"another writer holds this store: conversion by pid {first.pid} "):
            run_conversion(ToyConverter(raw), tmp_path / "out", overwrite=True, progress=False)
        assert time.monotonic() - t0 < 10  # at once, not after the first one finishes
        assert (tmp_path / "out" / STAGING / "progress.json").exists()  # its staging untouched
    finally:
        (raw / "hold_all").unlink()
    out, err = first.communicate(timeout=300)
    assert first.returncode == 0, err
    assert validate_store(tmp_path / "out") == []
    assert len(open_store(tmp_path / "out").tracks) == 6


@pytest.mark.attack("the conversion's parent process is killed (SIGKILL) while its workers convert",
                    "the workers exit within seconds; --resume then gives the same store as an uninterrupted run")
def test_killed_parent_stops_workers_and_resume_matches(tmp_path):
    raw = _raw(tmp_path, n_units=6, bad=False)
    run_conversion(ToyConverter(raw, {"images": True}), tmp_path / "ref", progress=False)
    for p in (raw / "pids").iterdir():
        p.unlink()
    held = [f"seq{i:02d}" for i in range(1, 6)]
    for unit in held:  # every unit but the first waits in its worker
        (raw / f"hold_{unit}").write_text("")
    parent = _toy_cli(raw, tmp_path / "out", "--workers", 2, "--images", "--checkpoint", 0, wait=False)
    pids_dir = raw / "pids"
    progress = tmp_path / "out" / STAGING / "progress.json"
    _wait_for(lambda: progress.exists() and "seq00" in progress.read_text(), what="the first unit checkpointed")

    def worker_pids():
        if not pids_dir.is_dir():
            return set()
        return {int(p.read_text()) for p in pids_dir.iterdir() if not p.name.startswith(".")} - {parent.pid}

    _wait_for(lambda: len(worker_pids()) >= 2, what="two busy workers")
    workers = worker_pids()
    parent.send_signal(signal.SIGKILL)
    parent.wait(30)

    def alive(pid):
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            return False
        return state != "Z"

    _wait_for(lambda: not any(alive(p) for p in workers), timeout=15, what="the orphaned workers to exit")
    for unit in held:
        (raw / f"hold_{unit}").unlink()
    report = run_conversion(ToyConverter(raw, {"images": True}), tmp_path / "out", resume=True, progress=False)
    assert report.units_skipped_resume == 1  # the unit converted before the kill was checkpointed
    _same_store(tmp_path / "out", tmp_path / "ref")
    assert validate_store(tmp_path / "out") == []


@pytest.mark.attack("SIGTERM (a scheduler's requeue) halfway through a conversion, then the same command with "
                    "--resume twice", "exit 1 with 'stopped by SIGTERM after 5 of 10 sequences'; the first resume "
                    "converts only the other 5 and equals an uninterrupted run; the second says nothing to do, exit 0")
@pytest.mark.parametrize("workers", [1, 2])
def test_sigterm_keeps_finished_units_and_resume_is_idempotent(tmp_path, workers):
    raw = _raw(tmp_path, n_units=10, bad=False)
    run_conversion(ToyConverter(raw, {"images": True}), tmp_path / "ref", progress=False)
    for p in (raw / "pids").iterdir():
        p.unlink()
    (raw / "hold_seq05").write_text("")  # the 6th unit waits: 5 are finished when the signal comes
    run = _toy_cli(raw, tmp_path / "out", "--workers", workers, "--images", wait=False)
    _wait_for(lambda: (raw / "pids" / "seq05").exists(), what="the conversion to reach seq05")
    if workers > 1:  # the writer has recorded every unit before seq05
        _wait_for(lambda: (raw / "pids" / "seq07").exists(), what="the pool to run ahead")
        time.sleep(1.0)
    run.send_signal(signal.SIGTERM)
    out, err = run.communicate(timeout=120)
    assert run.returncode == 1
    assert f"{tmp_path / 'out'}: stopped by SIGTERM after 5 of 10 sequences (each finished one is kept); run the " \
           "same command with --resume" in err
    (raw / "hold_seq05").unlink()
    again = _toy_cli(raw, tmp_path / "out", "--workers", workers, "--images", "--resume")
    assert again.returncode == 0, again.stderr
    assert "5 of 10 sequences converted (5 already done), 10 tracks" in again.stdout
    _same_store(tmp_path / "out", tmp_path / "ref")
    assert validate_store(tmp_path / "out") == []
    third = _toy_cli(raw, tmp_path / "out", "--resume", "--images")  # a requeued array task on a finished store
    assert third.returncode == 0, third.stderr
    assert f"{tmp_path / 'out'}: complete already (10 sequences, 20 tracks, " in third.stdout
    assert "nothing to do" in third.stdout
    other = _toy_cli(raw, tmp_path / "out", "--resume")  # other arguments (no images): refused, store untouched
    assert other.returncode == 1 and "a complete store made with other arguments exists" in other.stderr
    _same_store(tmp_path / "out", tmp_path / "ref")


def _file_size_limit(limit: int):
    def apply():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a too-large write fails with EFBIG instead
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return apply


@pytest.mark.attack("the disk refuses a write in the middle of a conversion (file-size limit: the same failed "
                    "write as a full disk)", "one line 'error: <file>: cannot write the store', exit 1, no "
                    "temporary file left; --resume afterwards completes the store")
def test_failing_disk_is_one_line_and_resumable(tmp_path):
    raw = _raw(tmp_path, n_units=4, bad=False)
    out = tmp_path / "out"
    res = _toy_cli(raw, out, "--images", preexec_fn=_file_size_limit(40_000))  # image chunks are 64 KiB
    assert res.returncode == 1, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "cannot write the store (File too large)" in lines[0]
    assert "Traceback" not in res.stderr
    assert not [p for p in out.rglob("*") if p.name.endswith((".tmp", ".partial"))]
    assert not list((out / STAGING / "units").iterdir()) if (out / STAGING / "units").exists() else True
    assert not (out / MANIFEST).exists()
    run_conversion(ToyConverter(raw, {"images": True}), out, resume=True, progress=False)
    run_conversion(ToyConverter(raw, {"images": True}), tmp_path / "ref", progress=False)
    _same_store(out, tmp_path / "ref")


def _drop_root_override() -> None:
    """In a child about to exec: without CAP_DAC_OVERRIDE even root obeys a folder's mode bits."""
    import ctypes

    if ctypes.CDLL(None, use_errno=True).prctl(24, 1, 0, 0, 0) != 0:  # PR_CAPBSET_DROP, CAP_DAC_OVERRIDE
        raise OSError(ctypes.get_errno(), "prctl(PR_CAPBSET_DROP)")


@pytest.mark.attack("converting into an OUT folder that cannot be written (read-only)",
                    "one line 'error: ...' naming the folder, exit 1, nothing written")
def test_read_only_out_is_one_line(tmp_path):
    raw = _raw(tmp_path, n_units=2, bad=False)
    out = tmp_path / "out"
    out.mkdir()
    out.chmod(0o555)
    try:
        as_user = _drop_root_override if os.geteuid() == 0 else None
        probe = subprocess.run(["touch", str(out / "probe")], preexec_fn=as_user, capture_output=True)
        if probe.returncode == 0:
            pytest.skip("this machine lets the test user write into a read-only folder")
        res = _toy_cli(raw, out, preexec_fn=as_user)
        assert res.returncode == 1
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"error: {out}") and "Permission denied" in lines[0], res.stderr
        assert list(out.iterdir()) == []
    finally:
        out.chmod(0o755)


@pytest.mark.attack("--resume with a truncated or hand-edited .staging/progress.json",
                    "a one-line HopeError naming progress.json and the fault; a run without --resume starts over "
                    "and succeeds")
@pytest.mark.parametrize("content, message", [("{\"units_done\": {", "not valid JSON"),
                                              ('{"resume_key": {}}', "field 'layout' missing")])
def test_corrupt_progress_is_one_line(tmp_path, content, message):
    raw = _raw(tmp_path, n_units=3, bad=False)
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        run_conversion(ToyConverter(raw, {"crash_on": "seq02"}), out, progress=False)
    (out / STAGING / "progress.json").write_text(content)
    with pytest.raises(HopeError) as e:
        run_conversion(ToyConverter(raw, {"crash_on": "seq02"}), out, resume=True, progress=False)
    assert str(e.value).startswith(str(out / STAGING / "progress.json")) and message in str(e.value)
    assert "\n" not in str(e.value)
    run_conversion(ToyConverter(raw), out, progress=False)
    assert validate_store(out) == []


def test_start_up_imports_stay_light():
    """`hope-convert --help` and a worker's start load neither zarr nor torch (seconds of start-up each)."""
    code = ("import sys\nimport converters.conversion, converters.options, converters.workers, hope_data.store\n"
            "converters.workers.worker_init()\n"
            "print(sorted(m for m in ('zarr', 'torch', 'fsspec', 'tqdm') if m in sys.modules))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert res.stdout.strip() == "[]", res.stderr

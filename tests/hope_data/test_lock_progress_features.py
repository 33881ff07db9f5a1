"""The writer lock, batch-scheduler progress lines and the feature quantisation rule."""
from __future__ import annotations

import io
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from hope_data.errors import HopeError
from hope_data.features import dequantize, quantize
from hope_data.lock import exclusive_lock
from hope_data.progress import LineProgress, progress


def test_second_writer_fails_at_once_naming_the_holder(tmp_path):
    out = tmp_path / "store"
    holder = textwrap.dedent(f"""
        import sys, time
        from hope_data.lock import exclusive_lock
        with exclusive_lock({str(out)!r}, "conversion"):
            print("held", flush=True)
            time.sleep(30)
    """)
    proc = subprocess.Popen([sys.executable, "-c", holder], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        with pytest.raises(HopeError, match=rf"another writer holds this store: conversion by pid {proc.pid}"):
            with exclusive_lock(out, "pack"):
                pass
    finally:
        proc.kill()
        proc.wait()
    # the kernel released the dead holder's lock: a new writer gets it, and re-enters it
    with exclusive_lock(out, "pack"):
        with exclusive_lock(out, "pack inside"):
            pass


def test_plain_lines_when_not_a_terminal(monkeypatch):
    monkeypatch.delenv("HOPE_PROGRESS", raising=False)
    buf = io.StringIO()  # not a TTY, as a SLURM log
    bar = progress(total=4, desc="convert demo", unit="seq", file=buf)
    assert isinstance(bar, LineProgress)
    bar.interval = 0.0
    for _ in range(4):
        bar.update()
    bar.close()
    lines = buf.getvalue().splitlines()
    assert len(lines) == 4 and "\r" not in buf.getvalue()
    assert lines[-1].startswith("convert demo: 4/4 seq (100.0%)")
    assert progress(total=1, disable=True, file=io.StringIO()).line().startswith(": 0/1")


def test_int8_tokens_round_trip_within_half_a_scale():
    rng = np.random.default_rng(0)
    x = rng.normal(scale=3.0, size=(5, 196, 768)).astype(np.float32)
    x[0, 0] = 0.0  # a token of zeros stays zeros
    q = quantize(x, "int8")
    assert q["patch_tokens"].dtype == np.int8 and q["patch_scale"].shape == (5, 196)
    back = dequantize(q["patch_tokens"], q["patch_scale"])
    assert np.all(np.abs(back - x) <= q["patch_scale"][..., None] / 2 + 1e-6)
    assert np.all(back[0, 0] == 0.0)
    f16 = quantize(x, "float16")
    assert set(f16) == {"patch_tokens"} and np.array_equal(dequantize(f16["patch_tokens"]), x.astype(np.float16).astype(np.float32))
    with pytest.raises(HopeError, match="--precision"):
        quantize(x, "int4")

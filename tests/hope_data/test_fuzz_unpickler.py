"""Property test of the restricted unpickler on damaged files: random byte replacements and truncations
of a MANO stand-in pickle, a PVDB force pickle and HaWoR joblib results (plain and zlib-compressed).

Every outcome must be a HopeError or data identical to the original except where the damage is: the
same containers, keys, shapes and dtypes, with at most one value differing per replaced byte (a pickle
has no checksum, so a replaced byte inside an array's payload legitimately changes that value). A
truncated file must always be a HopeError. No case may crash, hang (an alarm bounds each load) or
allocate past the loader's limit. Seeds are fixed, so every run checks the same cases.

HaWoR results hold torch tensors, which may legitimately be views (a slice of a larger storage), so a
damaged size can give a smaller, valid view; there the property is checked where the toolkit uses the
file, `load_estimates`: a HopeError, or at most one frame different per replaced byte.
"""
from __future__ import annotations

import functools
import math
import pickle
import pickletools
import re
import signal

import numpy as np
import pytest

from hope_data.errors import HopeError
from hope_data.safe_pickle import (MANO_ALLOWED, ChumpyStub, load_numpy_array, restricted_joblib_load,
                                   restricted_load)

CASE_SECONDS = 5  # per load: far above the ~0.1 s a 5 MB MANO file takes (even on a shared machine)


class _Different(AssertionError):
    pass


def _differences(a, b) -> int:
    """Values that differ between a and b (same structure required: else _Different)."""
    import scipy.sparse as sp
    import torch

    if type(a) is not type(b):
        raise _Different(f"{type(a).__name__} became {type(b).__name__}")
    if isinstance(a, dict):
        if len(a) != len(b):
            raise _Different(f"dict of {len(a)} keys became {len(b)}")
        return sum(_differences(ka, kb) + _differences(va, vb) for (ka, va), (kb, vb) in zip(a.items(), b.items()))
    if isinstance(a, (list, tuple)):
        if len(a) != len(b):
            raise _Different(f"{type(a).__name__} of {len(a)} became {len(b)}")
        return sum(_differences(x, y) for x, y in zip(a, b))
    if isinstance(a, torch.Tensor):
        return _differences(a.numpy(), b.numpy())
    if isinstance(a, ChumpyStub):
        return _differences(a.value(), b.value())
    if sp.issparse(a):
        return sum(_differences(getattr(a, k), getattr(b, k)) for k in ("data", "indices", "indptr")) + \
            _differences(a.shape, b.shape)
    if isinstance(a, np.ndarray):
        if a.shape != b.shape or a.dtype.kind != b.dtype.kind or a.dtype.itemsize != b.dtype.itemsize:
            raise _Different(f"array {a.dtype}{a.shape} became {b.dtype}{b.shape}")
        # compare the stored elements as bytes (a byte-order or order flag is a legit, re-read, difference)
        ea = np.frombuffer(a.tobytes(order="A"), np.uint8).reshape(-1, a.dtype.itemsize) if a.size else None
        eb = np.frombuffer(b.tobytes(order="A"), np.uint8).reshape(-1, b.dtype.itemsize) if b.size else None
        return 0 if ea is None else int((ea != eb).any(axis=1).sum())
    if isinstance(a, (str, bytes)):
        if len(a) != len(b):
            raise _Different(f"{type(a).__name__} of length {len(a)} became {len(b)}")
        return sum(x != y for x, y in zip(a, b))
    if isinstance(a, float) and math.isnan(a):
        return 0 if math.isnan(b) else 1
    return int(a != b)


class _Hang(Exception):
    pass


def _alarm(signum, frame):
    raise _Hang


def _outcome(load, data: bytes, path):
    path.write_bytes(data)
    previous = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(CASE_SECONDS)
    try:
        return load(path)
    except HopeError as e:
        assert "\n" not in str(e) and str(e).startswith(path.name) or str(e).startswith(str(path)), str(e)
        return e
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def _opcode_positions(data: bytes) -> np.ndarray:
    """Byte offsets of the pickle's opcodes and their first argument bytes (where damage changes structure)."""
    try:
        ops = [pos for _, _, pos in pickletools.genops(data)]
    except Exception:  # noqa: BLE001 - joblib streams interleave raw array bytes; keep what parsed
        ops = []
    return np.unique(np.clip(np.array(ops + [p + 1 for p in ops] + [p + 2 for p in ops], np.int64), 0, len(data) - 1))


def _check_file(load, original: bytes, path, seed: int, flips: int, cuts: int, differences=_differences):
    rng = np.random.default_rng(seed)
    reference = _outcome(load, original, path)
    assert not isinstance(reference, HopeError), reference
    structural = _opcode_positions(original)
    tally = {"error": 0, "identical": 0, "values": 0}
    for case in range(flips):
        data = bytearray(original)
        k = int(rng.integers(1, 4))
        pool = structural if case % 2 == 0 and structural.size else np.arange(len(data))
        where = rng.choice(pool, size=k, replace=False)
        for w in where:
            data[w] = (data[w] + int(rng.integers(1, 256))) % 256  # always a different byte
        out = _outcome(load, bytes(data), path)
        if isinstance(out, HopeError):
            tally["error"] += 1
            continue
        try:
            changed = differences(reference, out)
        except _Different as e:
            raise AssertionError(f"seed {seed} case {case}: bytes {sorted(where.tolist())} changed the structure "
                                 f"without an error: {e}") from None
        assert changed <= k, f"seed {seed} case {case}: {k} replaced bytes changed {changed} values"
        tally["identical" if changed == 0 else "values"] += 1
    for cut in rng.choice(len(original), size=cuts, replace=False):
        out = _outcome(load, original[: int(cut)], path)
        assert isinstance(out, HopeError), f"seed {seed}: the file cut at {cut} of {len(original)} bytes loaded"
        tally["error"] += 1
    return tally


@pytest.mark.attack("MANO stand-in pickle with 1-3 random bytes replaced (half on opcodes) or cut short",
                    "HopeError, or the same data with at most one value per replaced byte different; never a crash/hang")
def test_fuzz_mano_standin(mano_dir, tmp_path):
    original = (mano_dir / "MANO_RIGHT.pkl").read_bytes()
    tally = _check_file(lambda p: restricted_load(p, MANO_ALLOWED), original, tmp_path / "MANO_RIGHT.pkl", seed=16,
                        flips=20, cuts=6)
    assert tally["error"] >= 6 and tally["identical"] + tally["values"] >= 1, tally


@pytest.mark.attack("PVDB force pickle (105x185 float32) with 1-3 random bytes replaced or cut short",
                    "HopeError, or the same array with at most one value per replaced byte different")
def test_fuzz_pvdb_force(tmp_path):
    counts = np.random.default_rng(3).gamma(2.0, 40.0, (105, 185)).astype(np.float32)
    original = pickle.dumps(counts, protocol=4)  # exactly as the PVDB writer and PV's recorder dump it
    tally = _check_file(load_numpy_array, original, tmp_path / "00000.pkl", seed=105, flips=160, cuts=40)
    assert tally["error"] >= 40 and tally["values"] >= 1, tally


def _canonical_storage_keys(data: bytes) -> bytes:
    """torch names each storage record by its memory address; write the same-length '11...1' instead, so the
    file (and the fuzz cases) repeat from run to run."""
    def same_length_ones(m):
        return m.group(0) if len(m.group(2)) != m.group(1)[0] else m.group(0)[:5] + b"1" * len(m.group(2))
    return re.sub(rb"X([\x08-\x14])\x00\x00\x00(\d+)", same_length_ones, data)


def _differing_frames(a, b) -> int:
    fields = ("global_orient", "hand_pose", "betas", "transl")
    differ = ~np.all([np.all(getattr(a, f) == getattr(b, f), axis=1) for f in fields], axis=0) | (a.valid != b.valid)
    return int(differ.sum())


@pytest.mark.parametrize("compress", [0, 3])
@pytest.mark.attack("HaWoR world_space_res.pth (joblib: torch tensors + numpy mask; plain and zlib) with 1-3 bytes "
                    "replaced or cut short", "HopeError, or estimates with at most one frame per replaced byte "
                    "different")
def test_fuzz_hawor_joblib(tmp_path, mano_dir, compress, monkeypatch):
    joblib = pytest.importorskip("joblib")
    import hope_data.mano
    from hope_data.hand_estimates import load_estimates
    from hope_data.synth import estimates_writer as w

    rng = np.random.default_rng(0)
    n = 5
    hand = w.CameraHand(side="right", global_orient=rng.normal(0, 0.8, (n, 3)), hand_pose=rng.normal(0, 0.3, (n, 45)),
                        betas=np.repeat(rng.normal(0, 0.5, (1, 10)), n, 0),
                        transl=np.c_[rng.normal(0, 0.05, (n, 2)), rng.uniform(0.4, 0.7, n)], present=np.ones(n, bool))
    folder = w.write_hawor(tmp_path / "video", hand, np.array([[600.0, 0, 32], [0, 600, 24], [0, 0, 1]]), (64, 48),
                           mano_dir)
    path = folder / "world_space_res.pth"
    if compress:
        joblib.dump(joblib.load(path), path, compress=("zlib", compress))  # our own file: joblib may read it
    original = path.read_bytes() if compress else _canonical_storage_keys(path.read_bytes())
    # the MANO file is read once, not per case (it is not what is fuzzed here)
    monkeypatch.setattr(hope_data.mano, "load_mano_arrays", functools.lru_cache(hope_data.mano.load_mano_arrays))

    def load(p):
        return load_estimates(folder, "hawor", side="right", num_frames=n, mano_dir=mano_dir)

    tally = _check_file(load, original, path, seed=7 + compress, flips=40 if compress else 80, cuts=20,
                        differences=_differing_frames)
    assert tally["error"] >= 20 and tally["values"] >= (0 if compress else 1), tally

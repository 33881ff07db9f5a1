"""Property-based fuzzing (hypothesis) of every reader that takes files from elsewhere.

Readers: the restricted unpickler (numpy-only and MANO allow-lists, opcode sequences built from the
pickle machine's own vocabulary as well as damaged real pickles), np.save'd dicts, joblib dumps, plain
npz, manifest.json, progress.json, index.json, zarr metadata (alone and inside an opened store), the
tar members of a shard, and JPEG checks. For each generated input the outcome must be success or a
HopeError of one line (the shard parser's internal ShardError counts as its refusal; check_jpeg
returns None or a reason) - never another exception, never a hang.

The harness runs in a child process under a memory limit (RLIMIT_AS, 4 GiB by default) and an alarm per
input, so a reader that allocates without bound or hangs fails the run instead of the machine:

    python tests/test_fuzz_readers.py --examples 100           # CI: the test below (~15 s on 2 cores)
    python tests/test_fuzz_readers.py --examples 3000 --random  # `make fuzz` (FUZZ_EXAMPLES=...)

CI runs it derandomized (the same inputs every run); `--random` draws new ones. A failure prints the
reader, the input's size and the exception, and writes the input to $HOPE_FUZZ_FAILURES/<reader>.bin
(default: hope-fuzz-failures/ in the system's temporary folder).
"""
from __future__ import annotations

import argparse
import copy
import io
import json
import os
import pickle
import resource
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
MEMORY_LIMIT = 4 << 30
CASE_SECONDS = 10


# ------------------------------------------------------------------------------------- the CI test
@pytest.mark.attack("hypothesis-generated inputs (damaged real files, random pickle opcode sequences, JSON of every "
                    "shape) fed to every reader: pickles, np.save'd dicts, joblib, npz, manifest/progress/index JSON, "
                    "zarr metadata, shard tar members, JPEG checks, under a 4 GiB address-space limit",
                    "every outcome is success or a one-line HopeError (ShardError inside the shard parser); no other "
                    "exception, no hang, no memory error")
def test_every_reader_survives_the_fuzzer():
    examples = int(os.environ.get("HOPE_FUZZ_EXAMPLES", "100"))
    res = subprocess.run([sys.executable, str(Path(__file__)), "--examples", str(examples)],
                         capture_output=True, text=True, timeout=600, cwd=HERE.parents[1])
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-4000:]
    assert "all readers passed" in res.stdout, res.stdout


# ------------------------------------------------------------------------------------- outcomes
class BadOutcome(AssertionError):
    pass


class _Timeout(BaseException):
    pass


def _alarm(*_):
    raise _Timeout


def check_outcome(name: str, fn) -> None:
    """Run fn(); anything but success or a one-line HopeError is a BadOutcome."""
    from hope_data.errors import HopeError
    from hope_data.shards import ShardError

    signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(CASE_SECONDS)
    try:
        fn()
    except (HopeError, ShardError) as e:
        if "\n" in str(e) or not str(e).strip():
            raise BadOutcome(f"{name}: error is not one line: {str(e)[:300]!r}") from None
    except _Timeout:
        raise BadOutcome(f"{name}: took longer than {CASE_SECONDS} s") from None
    except MemoryError:
        raise BadOutcome(f"{name}: MemoryError (past the {MEMORY_LIMIT >> 30} GiB limit)") from None
    except Exception as e:  # noqa: BLE001 - the finding
        import traceback

        raise BadOutcome(f"{name}: {type(e).__name__}: {str(e)[:300]}\n{traceback.format_exc()[-1500:]}") from None
    finally:
        signal.alarm(0)


# ------------------------------------------------------------------------------------- strategies
def strategies():
    from hypothesis import strategies as st

    position = st.integers(0, 1 << 30)
    op = st.one_of(
        st.tuples(st.just("xor"), position, st.integers(1, 255)),
        st.tuples(st.just("set"), position, st.binary(min_size=1, max_size=8)),
        st.tuples(st.just("cut"), position),
        st.tuples(st.just("insert"), position, st.binary(max_size=16)),
        st.tuples(st.just("repeat"), position, st.integers(1, 64), st.integers(2, 40)),
        st.tuples(st.just("delete"), position, st.integers(1, 64)),
    )

    def apply(seed: bytes, ops) -> bytes:
        b = bytearray(seed)
        for o in ops:
            if not b:
                break
            i = o[1] % len(b)
            if o[0] == "xor":
                b[i] ^= o[2]
            elif o[0] == "set":
                b[i:i + len(o[2])] = o[2]
            elif o[0] == "cut":
                del b[i:]
            elif o[0] == "insert":
                b[i:i] = o[2]
            elif o[0] == "repeat":
                b[i:i] = bytes(b[i:i + o[2]]) * o[3]
            elif o[0] == "delete":
                del b[i:i + o[2]]
        return bytes(b)

    def damaged(seeds: list[bytes], raw_too: bool = True):
        mutated = st.tuples(st.sampled_from(seeds), st.lists(op, min_size=1, max_size=6)).map(lambda t: apply(*t))
        return st.one_of(mutated, st.binary(max_size=256)) if raw_too else mutated

    scalars = st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70),
                        st.floats(allow_nan=False, allow_infinity=False), st.text(max_size=12))
    json_values = st.recursive(scalars, lambda c: st.one_of(st.lists(c, max_size=4),
                                                            st.dictionaries(st.text(max_size=10), c, max_size=4)),
                               max_leaves=24)

    def edited_json(seeds: list):
        """A valid document with a few values replaced by JSON of any shape, at random paths."""
        @st.composite
        def build(draw):
            doc = copy.deepcopy(draw(st.sampled_from(seeds)))
            for _ in range(draw(st.integers(1, 4))):
                node, key = None, None
                cur = doc
                for _ in range(draw(st.integers(0, 6))):
                    if isinstance(cur, dict) and cur:
                        k = draw(st.sampled_from(sorted(cur, key=str)))
                    elif isinstance(cur, list) and cur:
                        k = draw(st.integers(0, len(cur) - 1))
                    else:
                        break
                    node, key, cur = cur, k, cur[k]
                value = draw(json_values)
                if node is None:
                    if isinstance(doc, dict) and draw(st.booleans()):
                        doc[draw(st.text(max_size=8))] = value
                    else:
                        doc = value
                elif draw(st.integers(0, 4)) == 0 and isinstance(node, dict):
                    del node[key]
                else:
                    node[key] = value
            return json.dumps(doc).encode()

        return build()

    def any_json(seeds: list, raw: list[bytes]):
        return st.one_of(edited_json(seeds), json_values.map(lambda v: json.dumps(v).encode()), damaged(raw, False))

    # the pickle machine's vocabulary: opcodes with small arguments and the names the allow-lists admit
    glob = [b"cnumpy\nndarray\n", b"cnumpy\ndtype\n", b"cnumpy.core.multiarray\n_reconstruct\n",
            b"cnumpy._core.multiarray\nscalar\n", b"cnumpy.core.numeric\n_frombuffer\n", b"c_codecs\nencode\n",
            b"cbuiltins\nbytes\n", b"cbuiltins\nobject\n", b"ccopyreg\n_reconstructor\n",
            b"cscipy.sparse\ncsc_matrix\n", b"cchumpy.ch\nCh\n", b"cchumpy.reordering\nSelect\n",
            b"cchumpy.reordering\nReshape\n", b"cos\nsystem\n"]
    opcodes = st.one_of(
        st.sampled_from(glob + [b"(", b")", b"]", b"}", b"N", b"\x88", b"\x89", b"t", b"\x85", b"\x86", b"\x87",
                                b"R", b"b", b"\x81", b"s", b"u", b"a", b"e", b"0", b"2", b"1", b"l", b"d", b"\x8f",
                                b"\x90", b"\x94", b".", b"\x91"]),
        st.integers(0, 255).map(lambda i: b"q" + bytes([i])),
        st.integers(0, 255).map(lambda i: b"h" + bytes([i])),
        st.integers(-2**31, 2**31 - 1).map(lambda i: b"J" + i.to_bytes(4, "little", signed=True)),
        st.integers(0, 255).map(lambda i: b"K" + bytes([i])),
        st.text(max_size=8).map(lambda s: b"X" + len(s.encode()).to_bytes(4, "little") + s.encode()),
        st.sampled_from(["<f4", "<f8", "|b1", "<i8", "O8", "latin1", "C", "F"])
        .map(lambda s: b"X" + len(s).to_bytes(4, "little") + s.encode()),
        st.binary(max_size=64).map(lambda b: b"C" + bytes([len(b)]) + b),
        st.integers(0, 2**40).map(lambda n: b"\x96" + n.to_bytes(8, "little")),  # BYTEARRAY8
        st.floats(allow_nan=True).map(lambda f: b"G" + __import__("struct").pack(">d", f)),
    )
    pickles = st.lists(opcodes, max_size=40).map(lambda ops: b"\x80\x02" + b"".join(ops) + b".")
    return st, damaged, any_json, pickles


# ------------------------------------------------------------------------------------- seeds and readers
def _pickle_seeds() -> list[bytes]:
    import numpy as np

    data = {"a": np.arange(12.0).reshape(3, 4), "b": np.arange(5, dtype=">i4"), "s": np.float32(2.5),
            "rows": [[1.0, 2.0]] * 3, "t": ("x", 1, None), "e": np.zeros((0, 3), np.bool_)}
    return [pickle.dumps(data, protocol=p) for p in (2, 4, 5)] + [pickle.dumps(np.ones((4, 3), np.float32), 2)]


def _mano_seed() -> bytes:
    import types

    import numpy as np
    import scipy.sparse as sp

    mods = {n: types.ModuleType(n) for n in ("chumpy", "chumpy.ch", "chumpy.reordering")}
    mods["chumpy.ch"].Ch = type("Ch", (), {"__module__": "chumpy.ch"})
    mods["chumpy.reordering"].Select = type("Select", (), {"__module__": "chumpy.reordering"})
    sys.modules.update(mods)
    try:
        inner = mods["chumpy.ch"].Ch()
        inner.__dict__.update(x=np.arange(24.0).reshape(4, 6))
        sel = mods["chumpy.reordering"].Select()
        sel.__dict__.update(a=inner, idxs=np.array([0, 5, 7]), preferred_shape=(3,))
        return pickle.dumps({"J_regressor": sp.csc_matrix(np.eye(4)[:2]), "shapedirs": sel, "f": np.arange(9)}, 2)
    finally:
        for n in mods:
            sys.modules.pop(n, None)


def build_readers(tmp: Path) -> dict:
    """{name: (strategy, run(data: bytes))}."""
    import numpy as np

    st, damaged, any_json, pickles = strategies()
    from hope_data import safe_pickle as sp
    from hope_data.bounded import parse_json
    from hope_data.checks import check_jpeg
    from hope_data.shards import ShardRef, _index_refs, iter_shard, pack_store
    from hope_data.store import StoreWriter, check_zarr_metadata, open_store, read_manifest
    from tests.hope_data.test_store import tiny_jpeg, write_store

    readers = {}
    seeds = _pickle_seeds()

    def from_bytes(allowed):
        return lambda data: sp.restricted_load(io.BytesIO(data), allowed, label="fuzz.pkl")

    readers["pickle (numpy allow-list)"] = (st.one_of(damaged(seeds), pickles), from_bytes(sp.NUMPY_ARRAY_ONLY))
    readers["pickle (MANO allow-list)"] = (st.one_of(damaged([_mano_seed()]), pickles), from_bytes(sp.MANO_ALLOWED))

    buf = io.BytesIO()
    np.save(buf, {"pose": np.arange(6.0).reshape(2, 3), "n": 3, "names": ["a", "b"], "d": {"x": [1.0, 2.0]}},
            allow_pickle=True)

    def to_file(name):
        path = tmp / name

        def write(data):
            path.write_bytes(data)
            return path
        return write

    saved = to_file("saved.npy")
    readers["np.save'd dict"] = (damaged([buf.getvalue()]), lambda d: sp.load_saved_dict(saved(d)))

    import joblib

    jl = []
    for compress in (0, 3):
        p = tmp / f"seed{compress}.joblib"
        joblib.dump({"mask": np.ones(4, bool), "pose": np.arange(8.0).reshape(2, 4), "n": [1, 2]}, p,
                    compress=compress)
        jl.append(p.read_bytes())
    jfile = to_file("fuzz.joblib")
    readers["joblib dump"] = (damaged(jl), lambda d: sp.restricted_joblib_load(jfile(d)))

    npz = []
    for save in (np.savez, np.savez_compressed):
        b = io.BytesIO()
        save(b, pose=np.arange(12.0).reshape(3, 4), valid=np.ones(3, bool))
        npz.append(b.getvalue())
    nfile = to_file("fuzz.npz")
    readers["plain npz"] = (damaged(npz), lambda d: sp.load_plain_npz(nfile(d)))

    # a small published and packed store: the seeds of every JSON and of the shard
    store = tmp / "s"
    write_store(store, [9, 7])
    index = pack_store(store, clip_len=3, stride=3, max_samples=2, progress=False)["train"]
    manifest_raw = (store / "manifest.json").read_bytes()
    mfolder = tmp / "m"
    mfolder.mkdir()

    def manifest(data):
        (mfolder / "manifest.json").write_bytes(data)
        read_manifest(mfolder)

    readers["manifest.json"] = (any_json([json.loads(manifest_raw)], [manifest_raw]), manifest)

    w = StoreWriter(tmp / "p", {"schema_version": "2.0.0", **json.loads(manifest_raw)["attrs"]}, chunk_frames=16)
    from tests.hope_data.test_store import make_track

    w.add_track(make_track(0, 5))
    w.mark_unit_done("seq0", 1)
    w.close()
    progress_raw = (tmp / "p" / ".staging" / "progress.json").read_bytes()
    pfile = to_file("progress.json")
    readers["progress.json"] = (any_json([json.loads(progress_raw)], [progress_raw]),
                                lambda d: StoreWriter._read_progress(None, pfile(d)))

    index_raw = (store / "wds" / "train" / "index.json").read_bytes()
    readers["index.json"] = (any_json([json.loads(index_raw)], [index_raw]),
                             lambda d: _index_refs(str(tmp / "index.json"), parse_json(d, "index.json"), None))

    metas = [(store / "frames.zarr" / n / "zarr.json").read_bytes() for n in ("", "contact", "tracks")]
    readers["zarr.json"] = (any_json([json.loads(m) for m in metas], metas),
                            lambda d: check_zarr_metadata(d, "zarr.json"))

    # zarr.json inside an opened store (the manifest re-vouched): open, then read every field
    target = store / "frames.zarr" / "mano_betas" / "zarr.json"
    original_meta, original_manifest = target.read_bytes(), manifest_raw

    def store_meta(data):
        import hashlib

        doc = json.loads(original_manifest)
        doc["files"]["frames.zarr/mano_betas/zarr.json"] = {"bytes": len(data),
                                                            "sha256": hashlib.sha256(data).hexdigest()}
        target.write_bytes(data)
        (store / "manifest.json").write_text(json.dumps(doc))
        try:
            s = open_store(store)
            s.read("mano_betas")
            s.clip(0, 0, 3)
        finally:
            target.write_bytes(original_meta)
            (store / "manifest.json").write_bytes(original_manifest)

    readers["zarr.json in a store"] = (any_json([json.loads(original_meta)], [original_meta]), store_meta)

    shard = index["shards"][0]
    shard_raw = (store / "wds" / "train" / shard["name"]).read_bytes()
    spec = _index_refs(str(store / "wds" / "train" / "index.json"), json.loads(index_raw), None)[0].spec
    sfile = to_file("fuzz.tar")

    def tar(data):
        path = sfile(data)
        for check in (True, False):
            ref = ShardRef(str(path), "train", shard["samples"], len(data), shard["sha256"],
                           tuple(shard["sample_digests"]), spec)
            for _ in iter_shard(ref, check_clips=check):
                pass

    readers["shard tar members"] = (damaged([shard_raw], raw_too=False), tar)

    jpegs = [tiny_jpeg(1), tiny_jpeg(2, size=40)]

    def jpeg(data):
        for decode in (True, False):
            why = check_jpeg(data, decode=decode, expect_size=(16, 16))
            if why is not None and not isinstance(why, str):
                raise TypeError(f"check_jpeg returned {why!r}")

    readers["JPEG check"] = (damaged(jpegs), jpeg)
    return readers


def run(examples: int, randomize: bool, only: str | None = None) -> int:
    from hypothesis import HealthCheck, Phase, given, settings

    failures = 0
    with tempfile.TemporaryDirectory() as tmp:
        readers = build_readers(Path(tmp))
        for name, (strategy, reader) in readers.items():
            if only and only not in name:
                continue
            seen = {"n": 0, "last": b""}

            @settings(max_examples=examples, deadline=None, database=None, derandomize=not randomize,
                      suppress_health_check=list(HealthCheck), report_multiple_bugs=False,
                      phases=[Phase.generate, Phase.shrink] if randomize else [Phase.generate])
            @given(strategy)
            def prop(data):
                seen["n"] += 1
                seen["last"] = data
                check_outcome(name, lambda: reader(data))

            start = time.monotonic()
            try:
                prop()
                print(f"{name}: {seen['n']} inputs, every outcome data or a one-line error "
                      f"({time.monotonic() - start:.1f} s)", flush=True)
            except BadOutcome as e:
                failures += 1
                out = Path(os.environ.get("HOPE_FUZZ_FAILURES", Path(tempfile.gettempdir()) / "hope-fuzz-failures"))
                out.mkdir(parents=True, exist_ok=True)
                (out / f"{''.join(c if c.isalnum() else '_' for c in name)}.bin").write_bytes(seen["last"])
                print(f"FAILED {name} ({len(seen['last'])}-byte input): {e}", flush=True)
    print("all readers passed" if not failures else f"{failures} reader(s) failed", flush=True)
    return 1 if failures else 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--examples", type=int, default=100, help="inputs per reader")
    parser.add_argument("--random", action="store_true", help="new inputs each run (default: derandomized)")
    parser.add_argument("--memory", type=float, default=MEMORY_LIMIT / 2**30, help="address-space limit, GiB")
    parser.add_argument("--only", help="run the readers whose name contains this")
    args = parser.parse_args(argv)
    limit = int(args.memory * 2**30)
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    sys.path.insert(0, str(HERE.parents[1]))  # the repository: the fuzzer imports tests.hope_data.test_store
    return run(args.examples, args.random, args.only)


if __name__ == "__main__":
    sys.exit(main())

"""Restricted unpickler: admits numeric arrays (and MANO's classes), refuses everything else."""

from __future__ import annotations

import bz2
import collections
import gzip
import io
import lzma
import os
import pickle
import struct
import sys
import tracemalloc
import types
import zipfile
import zlib

import numpy as np
import pytest

from hope_data.errors import HopeError
from hope_data.safe_pickle import (MANO_ALLOWED, NUMPY_ARRAY_ONLY, ChumpyReshapeStub, ChumpySelectStub,
                                   ChumpyStub, load_numpy_array, load_plain_npz, load_saved_dict,
                                   restricted_joblib_load, restricted_load)


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def _arrays():
    rng = np.random.default_rng(1)
    return {
        "f32": rng.normal(size=(4, 5)).astype(np.float32),
        "fortran": np.asfortranarray(rng.integers(0, 9, size=(3, 7))),
        "bool": rng.random(6) > 0.5,
        "complex": rng.normal(size=3) + 1j * rng.normal(size=3),
        "zero_d": np.array(3.5),
        "big_endian": np.arange(5, dtype=">f8"),
        "empty": np.zeros((0, 3)),
    }


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_numeric_arrays_round_trip(tmp_path, protocol):
    data = {**_arrays(), "scalar": np.float64(2.25), "nested": [1, (2.0, "x"), None]}
    path = tmp_path / "ok.pkl"
    path.write_bytes(pickle.dumps(data, protocol=protocol))
    back = restricted_load(path, NUMPY_ARRAY_ONLY)
    reference = pickle.loads(path.read_bytes())  # our own file: the unrestricted loader as oracle
    assert back.keys() == data.keys()
    for key, value in _arrays().items():
        assert back[key].dtype == reference[key].dtype, key
        assert back[key].shape == value.shape and np.array_equal(back[key], value), key
    assert back["scalar"] == 2.25 and back["nested"] == [1, (2.0, "x"), None]


def test_refuses_os_system_naming_file_and_class(tmp_path):
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"x": _Evil()}, protocol=2))
    with pytest.raises(HopeError, match=r"evil\.pkl: pickle asks for class (posix|os)\.system"):
        restricted_load(path, MANO_ALLOWED)


@pytest.mark.parametrize("obj", [collections.OrderedDict(a=1), {1, 2}, eval, np.ma.masked_array([1.0])])
def test_refuses_other_classes(obj):
    with pytest.raises(HopeError, match="which is not allowed"):
        restricted_load(io.BytesIO(pickle.dumps(obj, protocol=2)), NUMPY_ARRAY_ONLY, label="x.pkl")


@pytest.mark.parametrize("arr", [np.array([object(), 1], dtype=object)[1:], np.array(["ab", "c"])])
def test_refuses_non_numeric_dtypes(arr):
    with pytest.raises(HopeError, match="x.pkl: pickle holds an array of dtype"):
        restricted_load(io.BytesIO(pickle.dumps(arr, protocol=2)), NUMPY_ARRAY_ONLY, label="x.pkl")


def test_broken_and_missing_files(tmp_path):
    path = tmp_path / "cut.pkl"
    path.write_bytes(pickle.dumps(np.arange(100.0), protocol=2)[:-20])
    with pytest.raises(HopeError, match="cut.pkl: not a readable pickle"):
        restricted_load(path, None)
    with pytest.raises(HopeError, match="nope.pkl: cannot read"):
        restricted_load(tmp_path / "nope.pkl", None)


def test_load_numpy_array_wants_exactly_an_array(tmp_path):
    path = tmp_path / "a.pkl"
    path.write_bytes(pickle.dumps(np.eye(3), protocol=4))
    assert np.array_equal(load_numpy_array(path), np.eye(3))
    path.write_bytes(pickle.dumps([np.eye(3)], protocol=4))
    with pytest.raises(HopeError, match="a.pkl: pickle holds list, expected a numpy array"):
        load_numpy_array(path)


def test_chumpy_stubs_rebuild_values():
    rng = np.random.default_rng(0)
    inner = ChumpyStub()
    inner.__setstate__({"x": rng.normal(size=(5, 3, 4)), "_depends_on_deps": {}})
    idxs = rng.permutation(60)[:30]
    sel = ChumpySelectStub()
    sel.__setstate__({"a": inner, "idxs": idxs, "preferred_shape": (5, 3, 2)})
    direct = np.array([inner.state["x"].flat[i] for i in idxs]).reshape(5, 3, 2)
    assert np.array_equal(sel.value(), direct)
    resh = ChumpyReshapeStub()
    resh.__setstate__({"a": inner, "newshape": (15, 4)})
    assert np.array_equal(resh.value(), inner.state["x"].reshape(15, 4))


def test_sparse_old_module_path_maps_to_scipy_sparse():
    import scipy.sparse as sp

    m = sp.csc_matrix(np.array([[0, 1.5], [2.0, 0]]))
    data = pickle.dumps(m, protocol=2).replace(b"cscipy.sparse._csc\n", b"cscipy.sparse.csc\n")
    assert b"scipy.sparse.csc\n" in data
    back = restricted_load(io.BytesIO(data), MANO_ALLOWED, label="m.pkl")
    assert np.array_equal(back.toarray(), m.toarray())
    with pytest.raises(HopeError, match="scipy.sparse._csc.csc_matrix"):
        restricted_load(io.BytesIO(pickle.dumps(m, protocol=2)), NUMPY_ARRAY_ONLY, label="m.pkl")


# ---------------------------------------------------------------- joblib

@pytest.mark.parametrize("compress", [0, 3, ("gzip", 3), ("bz2", 3), ("xz", 3), ("lzma", 3)])
def test_joblib_dumps_load_without_joblib_code(tmp_path, compress):
    joblib = pytest.importorskip("joblib")
    data = {"arrays": _arrays(), "list": [np.float32(1.5), 7, "name"], "tuple": (np.arange(4), None)}
    path = tmp_path / "result.pkl"
    joblib.dump(data, path, compress=compress)
    back = restricted_joblib_load(path)
    for key, value in _arrays().items():
        got = back["arrays"][key]
        assert got.shape == value.shape and np.array_equal(got, value), key
    assert back["list"] == [1.5, 7, "name"] and np.array_equal(back["tuple"][0], np.arange(4))


def test_joblib_refuses_objects_and_classes(tmp_path):
    joblib = pytest.importorskip("joblib")
    path = tmp_path / "bad.pkl"
    joblib.dump({"x": np.array([object()], dtype=object)}, path)
    with pytest.raises(HopeError, match="bad.pkl: pickle holds an array of dtype object"):
        restricted_joblib_load(path)
    joblib.dump({"x": _Evil()}, path)
    with pytest.raises(HopeError, match="bad.pkl: pickle asks for class (posix|os).system"):
        restricted_joblib_load(path)
    path.write_bytes(path.read_bytes()[:40])
    with pytest.raises(HopeError, match="bad.pkl"):
        restricted_joblib_load(path)


@pytest.mark.parametrize("compress", [0, 3])
def test_joblib_torch_tensors_only_when_asked(tmp_path, compress):
    torch = pytest.importorskip("torch")
    joblib = pytest.importorskip("joblib")
    tensors = [torch.arange(12, dtype=torch.float32).reshape(3, 4), torch.tensor([[1, 2], [3, 4]]).t()]
    path = tmp_path / "res.pth"
    joblib.dump(tensors + [np.ones((2, 3), bool)], path, compress=compress)
    back = restricted_joblib_load(path, allow_torch_tensors=True)
    for got, want in zip(back[:2], tensors):  # strided views keep their values and strides
        assert got.dtype == want.dtype and torch.equal(got, want) and got.stride() == want.stride()
    assert np.array_equal(back[2], np.ones((2, 3), bool))
    with pytest.raises(HopeError, match=r"res.pth: pickle asks for class torch\._utils\._rebuild_tensor_v2"):
        restricted_joblib_load(path)
    joblib.dump([tensors[0], _Evil()], path, compress=compress)  # tensors admitted, nothing else
    with pytest.raises(HopeError, match="res.pth: pickle asks for class (posix|os).system"):
        restricted_joblib_load(path, allow_torch_tensors=True)


# ---------------------------------------------------------------- np.save'd dicts and npz

def test_saved_dict_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    data = {"right": {"rot": rng.normal(size=(4, 3)), "shape": rng.normal(size=10).astype(np.float32)},
            "mask": rng.random(5) > 0.5, 7: 3, "err": 0.25}
    path = tmp_path / "seq.mano.npy"
    np.save(path, data)
    back = load_saved_dict(path)
    reference = np.load(path, allow_pickle=True).item()  # our own file: the unrestricted loader as oracle
    assert back.keys() == {"right", "mask", "7", "err"}
    for key in ("rot", "shape"):
        got, want = back["right"][key], reference["right"][key]
        assert got.dtype == want.dtype and np.array_equal(got, want)
    assert np.array_equal(back["mask"], data["mask"]) and back["7"] == 3 and back["err"] == 0.25


def test_saved_dict_refuses_classes_and_other_contents(tmp_path):
    marker = tmp_path / "ran"

    class _Runs:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    path = tmp_path / "evil.npy"
    np.save(path, {"right": {"rot": _Runs()}})
    with pytest.raises(HopeError, match=r"evil\.npy: pickle asks for class (posix|os)\.system, which is not allowed"):
        load_saved_dict(path)
    assert not marker.exists()
    np.save(path, {"x": collections.OrderedDict(a=1)})
    with pytest.raises(HopeError, match="evil.npy: pickle asks for class collections.OrderedDict"):
        load_saved_dict(path)
    np.save(path, {"name": {1, 2}})  # names (str) are data ARCTIC ships; a set is not
    with pytest.raises(HopeError, match="evil.npy: field 'name' holds a set, expected numeric arrays, numbers or text"):
        load_saved_dict(path)
    np.save(path, {"x": np.array(["a"])})
    with pytest.raises(HopeError, match="evil.npy: pickle holds an array of dtype <U1"):
        load_saved_dict(path)
    np.save(path, np.arange(3.0))
    with pytest.raises(HopeError, match=r"evil.npy: holds a float64 array of shape \(3,\), expected a saved dict"):
        load_saved_dict(path)
    np.save(path, np.array([1, "a"], dtype=object))
    with pytest.raises(HopeError, match="evil.npy: holds a object array of shape"):
        load_saved_dict(path)
    np.save(path, {"x": np.arange(100.0)})
    path.write_bytes(path.read_bytes()[:-30])
    with pytest.raises(HopeError, match="evil.npy: not a readable pickle"):
        load_saved_dict(path)
    with pytest.raises(HopeError, match="gone.npy: file is missing"):
        load_saved_dict(tmp_path / "gone.npy")


def test_plain_npz(tmp_path):
    path = tmp_path / "a.npz"
    np.savez(path, x=np.arange(3), side=np.array("left"))
    back = load_plain_npz(path)
    assert back.keys() == {"x", "side"} and np.array_equal(back["x"], np.arange(3)) and back["side"] == "left"
    np.savez(path, x=np.array([{"a": 1}], dtype=object))
    with pytest.raises(HopeError, match="a.npz: not a plain npz"):
        load_plain_npz(path)


# ---------------------------------------------------------------- hostile pickles (issue 16)
# Each attack is built here, byte by byte where pickle would not write it, and run through the loader.

def _global(module: str, name: str) -> bytes:
    return b"c" + module.encode() + b"\n" + name.encode() + b"\n"


def _text(s: str) -> bytes:
    b = s.encode()
    return b"X" + struct.pack("<I", len(b)) + b


def _long(n: int) -> bytes:
    b = n.to_bytes(8, "little", signed=True)
    return b"\x8a\x08" + b


def _replace_in_frame(data: bytes, old: bytes, new: bytes) -> bytes:
    """Replace bytes inside a protocol-4 pickle's first frame, keeping its declared length right."""
    assert data[2:3] == b"\x95" and data.count(old) == 1
    size = struct.unpack("<Q", data[3:11])[0] + len(new) - len(old)
    return data[:3] + struct.pack("<Q", size) + data[11:].replace(old, new)


def _peak_mib(fn) -> tuple[object, float]:
    """Run fn under tracemalloc (numpy reports its buffers to it); return (outcome, peak MiB)."""
    tracemalloc.start()
    try:
        try:
            out = fn()
        except HopeError as e:
            out = e
        return out, tracemalloc.get_traced_memory()[1] / 2**20
    finally:
        tracemalloc.stop()


@pytest.mark.attack("joblib file calls numpy.memmap(path, mode='w+') and writes a sitecustomize.py through it",
                    "HopeError naming the file and numpy.memmap; no file is created")
def test_joblib_memmap_cannot_write_files(tmp_path):
    target = tmp_path / "sitecustomize.py"
    code = b"import os\n"
    writes = b"".join(b"K" + bytes([i]) + b"K" + bytes([c]) + b"s" for i, c in enumerate(code))
    data = (b"\x80\x02" + _global("numpy", "memmap") + b"(" + _text(str(target)) + _text("uint8") + _text("w+")
            + b"K\x00K" + bytes([len(code)]) + b"\x85tR" + writes + b".")
    path = tmp_path / "world_space_res.pth"
    path.write_bytes(data)
    with pytest.raises(HopeError, match=r"world_space_res\.pth: pickle calls class numpy\.memmap, which is not allowed"):
        restricted_joblib_load(path, allow_torch_tensors=True)
    assert not target.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["world_space_res.pth"]


@pytest.mark.attack("BUILD opcode on an admitted class (scipy csc_matrix, numpy.memmap) sets attributes on the class "
                    "for the whole process", "HopeError 'pickle sets the state of class ...'; the class is unchanged")
@pytest.mark.parametrize("loader", ["mano", "joblib"])
def test_build_on_a_class_is_refused(tmp_path, loader):
    import scipy.sparse as sp

    cls, name = (sp.csc_matrix, _global("scipy.sparse", "csc_matrix")) if loader == "mano" else \
        (np.memmap, _global("numpy", "memmap"))
    data = b"\x80\x02" + name + b"N}" + _text("hope_patched") + b"K\x01s\x86b."
    path = tmp_path / "patch.pkl"
    path.write_bytes(data)
    with pytest.raises(HopeError, match=r"patch\.pkl: pickle sets the state of class .*(csc_matrix|memmap), which is not"):
        restricted_load(path, MANO_ALLOWED) if loader == "mano" else restricted_joblib_load(path)
    assert not hasattr(cls, "hope_patched")


@pytest.mark.attack("array pickle declares a 2**40-element shape (in _reconstruct and in its state) over 24 bytes",
                    "the _reconstruct shape is never allocated; the state's shape is refused before allocation")
def test_huge_array_shapes_are_not_allocated(tmp_path):
    good = pickle.dumps(np.arange(3.0), protocol=3)
    assert good.count(b"K\x00\x85") == 1 and good.count(b"K\x03\x85") == 1
    huge_reconstruct = good.replace(b"K\x00\x85", _long(2**40) + b"\x85")
    out, peak = _peak_mib(lambda: restricted_load(io.BytesIO(huge_reconstruct), None, label="r.pkl"))
    assert np.array_equal(out, np.arange(3.0)) and peak < 8
    huge_state = good.replace(b"K\x03\x85", _long(2**40) + b"\x85")
    out, peak = _peak_mib(lambda: restricted_load(io.BytesIO(huge_state), None, label="s.pkl"))
    assert isinstance(out, HopeError) and peak < 8
    assert str(out).startswith("s.pkl: pickle asks for an array of shape (1099511627776,) float64")
    # joblib's record: the declared shape must fit the file before anything is read
    path = tmp_path / "j.pkl"
    joblib = pytest.importorskip("joblib")
    joblib.dump(np.zeros(3), path)
    path.write_bytes(_replace_in_frame(path.read_bytes(), b"shape\x94K\x03\x85", b"shape\x94" + _long(2**40) + b"\x85"))
    out, peak = _peak_mib(lambda: restricted_joblib_load(path))
    assert isinstance(out, HopeError) and "j.pkl: pickle asks for an array of shape (1099511627776,)" in str(out)
    assert peak < 8


@pytest.mark.attack("numpy.ndarray called directly by REDUCE (an uninitialised array of the file's chosen size)",
                    "HopeError 'pickle calls class numpy.ndarray'")
def test_reduce_on_a_class_is_refused():
    data = b"\x80\x02" + _global("numpy", "ndarray") + _long(2**40) + b"\x85\x85R."
    with pytest.raises(HopeError, match=r"x\.pkl: pickle calls class numpy\.ndarray, which is not allowed"):
        restricted_load(io.BytesIO(data), None, label="x.pkl")


@pytest.mark.attack("array placeholder left without its state (BUILD dropped): a silent empty array",
                    "HopeError 'pickle leaves a ndarray unfinished'")
def test_unfinished_array_is_an_error_not_an_empty_array():
    data = pickle.dumps(np.arange(3.0), protocol=3)
    head = data[: data.index(b"R") + 1]  # _reconstruct(...) REDUCE, then straight to STOP
    with pytest.raises(HopeError, match=r"x\.pkl: pickle leaves a ndarray unfinished"):
        restricted_load(io.BytesIO(head + b"."), None, label="x.pkl")


@pytest.mark.attack("SETITEM on a finished array overwrites its values", "HopeError 'pickle adds items to a ndarray'")
def test_setitem_on_an_array_is_refused():
    data = pickle.dumps(np.arange(3.0), protocol=3)[:-1] + b"K\x00K\x07s."
    with pytest.raises(HopeError, match=r"x\.pkl: pickle adds items to a ndarray, which is not allowed"):
        restricted_load(io.BytesIO(data), None, label="x.pkl")


@pytest.mark.attack("scipy.sparse matrix declares shape (10**6, 10**6) over 2 values (8 TB once densified)",
                    "HopeError naming the dense size; nothing densified")
def test_sparse_shape_bomb_is_refused():
    import scipy.sparse as sp

    data = pickle.dumps(sp.csc_matrix(np.eye(2)), protocol=2)
    assert data.count(b"K\x02K\x02\x86") == 1
    bomb = data.replace(b"K\x02K\x02\x86", b"J" + struct.pack("<i", 10**6) + b"J" + struct.pack("<i", 10**6) + b"\x86")
    with pytest.raises(HopeError, match=r"m\.pkl: csc_matrix of shape \(1000000, 1000000\) is 7629395 MiB dense"):
        restricted_load(io.BytesIO(bomb), MANO_ALLOWED, label="m.pkl")
    bad_index = pickle.dumps(sp.csc_matrix((np.ones(1), np.array([5], np.int32), np.array([0, 1, 1], np.int32)),
                                           shape=(2, 2)), protocol=2)
    with pytest.raises(HopeError, match=r"m\.pkl: csc_matrix of shape \(2, 2\) is inconsistent"):
        restricted_load(io.BytesIO(bad_index), MANO_ALLOWED, label="m.pkl")


class _FakeChumpy:
    """Classes named like chumpy's, registered only while pickling (chumpy itself is never imported)."""

    def __enter__(self):
        self.mods = {n: types.ModuleType(n) for n in ("chumpy", "chumpy.ch", "chumpy.reordering")}
        self.mods["chumpy.ch"].Ch = type("Ch", (), {"__module__": "chumpy.ch"})
        self.mods["chumpy.reordering"].Select = type("Select", (), {"__module__": "chumpy.reordering"})
        sys.modules.update(self.mods)
        return self.mods["chumpy.ch"].Ch, self.mods["chumpy.reordering"].Select

    def __exit__(self, *exc):
        for n in self.mods:
            sys.modules.pop(n, None)


@pytest.mark.attack("chumpy Select whose idxs reach outside its array, or which selects from itself",
                    "HopeError at load naming the file (not an IndexError or a recursion later)")
def test_chumpy_select_is_checked_at_load():
    with _FakeChumpy() as (Ch, Select):
        inner = Ch()
        inner.__dict__.update(x=np.arange(6.0))
        sel = Select()
        sel.__dict__.update(a=inner, idxs=np.array([0, 99]), preferred_shape=(2,))
        out_of_range = pickle.dumps({"shapedirs": sel}, protocol=2)
        sel.__dict__.update(a=sel, idxs=np.array([0]))
        itself = pickle.dumps({"shapedirs": sel}, protocol=2)
    with pytest.raises(HopeError, match=r"m\.pkl: chumpy\.reordering\.Select 'idxs' reaches outside its 6 values"):
        restricted_load(io.BytesIO(out_of_range), MANO_ALLOWED, label="m.pkl")
    with pytest.raises(HopeError, match=r"m\.pkl: chumpy\.reordering\.Select (refers to itself|is used before)"):
        restricted_load(io.BytesIO(itself), MANO_ALLOWED, label="m.pkl")


@pytest.mark.attack("pickle returns a class or a function object instead of data",
                    "HopeError 'pickle holds class ...'")
def test_result_must_be_data():
    data = b"\x80\x02" + _global("numpy", "ndarray") + b"."
    with pytest.raises(HopeError, match=r"x\.pkl: pickle holds class numpy\.ndarray, which is not allowed"):
        restricted_load(io.BytesIO(data), None, label="x.pkl")


def _bomb(kind: str, size: int) -> bytes:
    zeros = bytes(size)
    return {"gzip": lambda: gzip.compress(zeros, 9), "zlib": lambda: zlib.compress(zeros, 9),
            "bz2": lambda: bz2.compress(zeros, 9), "xz": lambda: lzma.compress(zeros, preset=0)}[kind]()


@pytest.mark.attack("compressed joblib member (gzip/zlib/bz2/xz) expanding 1000x (the issue's 1 MB -> 2.1 GB)",
                    "HopeError 'expands past N MiB' once the output passes the limit; memory stays near the limit")
@pytest.mark.parametrize("kind", ["gzip", "zlib", "bz2", "xz"])
def test_decompression_bomb_is_cut_off(tmp_path, monkeypatch, kind):
    import hope_data.safe_pickle.limits as sp_mod

    monkeypatch.setattr(sp_mod, "MIN_ALLOCATION_BYTES", 2**20)  # the floor, scaled down so the test stays small
    path = tmp_path / "world_space_res.pth"
    path.write_bytes(_bomb(kind, 32 * 2**20))
    limit = sp_mod.allocation_limit(path.stat().st_size)
    assert limit < 8 * 2**20
    out, peak = _peak_mib(lambda: restricted_joblib_load(path))
    assert isinstance(out, HopeError), out
    assert str(out).startswith(f"world_space_res.pth: {kind}-compressed joblib file expands past {limit / 2**20:.0f} MiB")
    assert peak < 12  # MiB: a few times the limit, never the 32 MiB the bomb holds


@pytest.mark.attack("torch storage record inside a joblib file declares 2**40 elements over 12 bytes "
                    "(torch allocates the declared size before reading)",
                    "HopeError 'torch storage record declares ...' before torch.load runs")
def test_torch_storage_size_bomb_is_refused(tmp_path):
    torch = pytest.importorskip("torch")
    record = torch.arange(3.0).untyped_storage()
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        blob = torch.arange(3.0).storage().__reduce__()[1][0]
    assert record.nbytes() == 12 and blob.count(b"K\x03N") == 1
    bomb = blob.replace(b"K\x03N", _long(2**40) + b"N")
    data = (b"\x80\x02" + _global("torch.storage", "_load_from_bytes") + b"B" + struct.pack("<I", len(bomb)) + bomb
            + b"\x85R.")
    path = tmp_path / "res.pth"
    path.write_bytes(data)
    with pytest.raises(HopeError, match=r"res\.pth: torch storage record declares 1099511627776 elements"):
        restricted_joblib_load(path, allow_torch_tensors=True)


@pytest.mark.attack("npz member whose header declares 2**40 elements, an npz whose members inflate past the limit, "
                    "and a .npy passed as an npz", "HopeError naming the file (and the field), nothing allocated")
def test_npz_bombs_and_non_zip(tmp_path, monkeypatch):
    import hope_data.safe_pickle.limits as sp_mod

    path = tmp_path / "est.npz"
    big = io.BytesIO()
    header = b"\x93NUMPY\x01\x00" + struct.pack("<H", 118) + (
        "{'descr': '<f8', 'fortran_order': False, 'shape': (%d,), }" % 2**40).encode().ljust(117) + b"\n"
    with zipfile.ZipFile(big, "w") as zf:
        zf.writestr("transl.npy", header + bytes(96))
    path.write_bytes(big.getvalue())
    out, peak = _peak_mib(lambda: load_plain_npz(path))
    assert isinstance(out, HopeError) and peak < 8
    assert str(out).startswith("est.npz: field 'transl' declares shape (1099511627776,) float64")
    monkeypatch.setattr(sp_mod, "MIN_ALLOCATION_BYTES", 2**20)
    np.savez_compressed(path, transl=np.zeros(2**21))  # 16 MiB of zeros in a ~16 KB file
    with pytest.raises(HopeError, match=r"est\.npz: npz members declare 16 MiB uncompressed, more than this file may"):
        load_plain_npz(path)
    np.save(tmp_path / "plain.npy", np.zeros(3))
    with pytest.raises(HopeError, match=r"plain\.npy: not a plain npz \(BadZipFile"):
        load_plain_npz(tmp_path / "plain.npy")


@pytest.mark.attack("BYTEARRAY8 opcode declaring 2**40 bytes in a 20-byte pickle (pickle's own loader allocates the "
                    "declared size before reading; found by the fuzz test)", "HopeError before any allocation")
@pytest.mark.parametrize("loader", ["pickle", "joblib"])
def test_bytearray8_size_bomb(tmp_path, loader):
    path = tmp_path / "b.pkl"
    path.write_bytes(b"\x80\x05\x96" + struct.pack("<Q", 2**40) + b"abc.")
    load = (lambda: restricted_load(path, None)) if loader == "pickle" else (lambda: restricted_joblib_load(path))
    out, peak = _peak_mib(load)
    assert isinstance(out, HopeError) and peak < 8
    assert str(out) == "b.pkl: pickle declares a bytearray of 1099511627776 bytes, more than this file may allocate"


@pytest.mark.attack("object dtype smuggled into a numeric-only pickle (dtype('O8', ...) with an extra argument)",
                    "HopeError; the object dtype stays limited to np.save'd dict holders")
def test_object_dtype_cannot_be_smuggled():
    holder = pickle.dumps(np.array({"a": 1}, dtype=object), protocol=3)
    assert b"X\x02\x00\x00\x00O8q" in holder
    with pytest.raises(HopeError, match=r"x\.pkl: pickle holds an array of dtype object, expected a numeric dtype"):
        restricted_load(io.BytesIO(holder), None, label="x.pkl")
    mark = holder.index(b"X\x02\x00\x00\x00O8")
    tuple3 = holder.index(b"\x87", mark)  # (code, align, copy) TUPLE3 -> (code, align, copy, True) via MARK/TUPLE
    smuggled = holder[:mark] + b"(" + holder[mark:tuple3] + b"\x88t" + holder[tuple3 + 1:]
    with pytest.raises(HopeError, match=r"x\.pkl: not a readable pickle \(TypeError"):
        restricted_load(io.BytesIO(smuggled), None, label="x.pkl")


# -- accounting complete: every allocation a pickle can cause counts (issue 35) -----------------------
def _shared_nested_list(width: int = 10, depth: int = 9) -> list:
    row = [1.0] * width
    for _ in range(depth - 1):
        row = [row] * width  # one row, used `width` times: pickle stores it once
    return row


@pytest.mark.attack("a 302-byte pickle of a nested list whose rows are shared (10**9 values once np.asarray makes "
                    "an array of it: 8 GB), loaded plainly and as an np.save'd dict",
                    "HopeError 'nested lists of 1000000000 values' at load, before any caller converts it; memory "
                    "stays flat")
def test_shared_nested_lists_are_charged(tmp_path):
    data = pickle.dumps({"hand_pose": _shared_nested_list()}, protocol=2)
    assert len(data) < 310
    out, peak = _peak_mib(lambda: restricted_load(io.BytesIO(data), NUMPY_ARRAY_ONLY, label="p.pkl"))
    assert isinstance(out, HopeError) and "p.pkl: pickle asks for nested lists of 1000000000 values" in str(out), out
    assert peak < 20, peak
    path = tmp_path / "d.npy"
    np.save(path, {"pose": _shared_nested_list()}, allow_pickle=True)
    with pytest.raises(HopeError, match=r"d\.npy: pickle asks for nested lists of 1000000000 values"):
        load_saved_dict(path)
    ok = pickle.dumps({"rows": [[1.0, 2.0]] * 3, "names": ["a", "b"]}, protocol=2)  # small sharing is data
    assert restricted_load(io.BytesIO(ok), NUMPY_ARRAY_ONLY)["rows"] == [[1.0, 2.0]] * 3
    cyclic = []
    cyclic.append(cyclic)
    with pytest.raises(HopeError, match="a list that contains itself"):
        restricted_load(io.BytesIO(pickle.dumps({"x": cyclic}, protocol=2)), NUMPY_ARRAY_ONLY)


@pytest.mark.attack("a 1 MB protocol-2 pickle calling _codecs.encode 1000 times on one memoised 1 MB text (1 GB "
                    "of bytes)", "HopeError once the encoded bytes pass the file's allocation limit; peak memory "
                    "near the limit, not 1 GB")
def test_codecs_encode_is_charged():
    text = "a" * (1 << 20)
    calls = _global("_codecs", "encode") + b"q\x00" + _text(text) + b"q\x01" + b"]q\x02("
    calls += (b"h\x00h\x01" + _text("latin1") + b"\x86R") * 1000
    data = b"\x80\x02" + calls + b"e."
    out, peak = _peak_mib(lambda: restricted_load(io.BytesIO(data), NUMPY_ARRAY_ONLY, label="c.pkl"))
    assert isinstance(out, HopeError) and "c.pkl: pickle asks for bytes of 1048576 characters from _codecs.encode" \
        in str(out) and "more than this file may allocate (256 MiB in all)" in str(out), out
    assert peak < 300, peak
    few = b"\x80\x02" + _global("_codecs", "encode") + _text("ab") + _text("latin1") + b"\x86R."
    assert restricted_load(io.BytesIO(few), NUMPY_ARRAY_ONLY) == b"ab"


@pytest.mark.attack("400 chumpy Selects sharing one 8 MB index array (3.2 GB of selected values from an 8 MB file)",
                    "HopeError naming the Select once the selections pass the file's allocation limit; peak memory "
                    "near the limit")
def test_chumpy_selects_sharing_an_index_array_are_charged():
    with _FakeChumpy() as (Ch, Select):
        inner = Ch()
        inner.__dict__.update(x=np.arange(10.0))
        idxs = np.zeros(1 << 20, np.int64)
        sels = []
        for _ in range(400):
            sel = Select()
            sel.__dict__.update(a=inner, idxs=idxs, preferred_shape=None)
            sels.append(sel)
        data = pickle.dumps({"shapedirs": sels}, protocol=2)
        one = pickle.dumps({"shapedirs": sels[:2]}, protocol=2)
    assert len(data) < 10 << 20
    out, peak = _peak_mib(lambda: restricted_load(io.BytesIO(data), MANO_ALLOWED, label="m.pkl"))
    assert isinstance(out, HopeError) and "m.pkl: pickle asks for chumpy.reordering.Select selecting 1048576 values" \
        in str(out), out
    assert peak < 800, peak  # the limit is 64 x 8 MB = 512 MiB
    back = restricted_load(io.BytesIO(one), MANO_ALLOWED)["shapedirs"]
    assert [b.value().shape for b in back] == [(1 << 20,)] * 2


@pytest.mark.attack("a FIFO and /dev/zero given to every pickle/npz loader (plain, array, saved dict, npz, joblib)",
                    "each refused unopened in one line naming the file ('is a FIFO' / 'is a character device'); "
                    "no hang, no memory growth")
@pytest.mark.parametrize("loader", [lambda p: restricted_load(p, None), load_numpy_array, load_saved_dict,
                                    load_plain_npz, restricted_joblib_load])
def test_special_files_are_refused_by_every_loader(tmp_path, loader):
    import threading

    fifo = tmp_path / "force.pkl"
    os.mkfifo(fifo)
    zero = tmp_path / "zero.pkl"
    zero.symlink_to("/dev/zero")
    for path, why in ((fifo, "is a FIFO"), (zero, "is a character device")):
        out = {}
        t = threading.Thread(target=lambda: out.setdefault("e", _catch(lambda: loader(path))), daemon=True)
        t.start()
        t.join(20)
        assert not t.is_alive(), f"{path} hung"
        assert isinstance(out["e"], HopeError) and why in str(out["e"]) and path.name in str(out["e"]), out["e"]
        assert "\n" not in str(out["e"])


def _catch(fn):
    try:
        return fn()
    except Exception as e:  # noqa: BLE001 - handed back to the test
        return e

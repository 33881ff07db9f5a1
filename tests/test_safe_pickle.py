"""Restricted unpickler: admits numeric arrays (and MANO's classes), refuses everything else."""

from __future__ import annotations

import collections
import io
import os
import pickle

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
    np.save(path, {"name": "s01"})
    with pytest.raises(HopeError, match="evil.npy: holds a str, expected dicts of numeric arrays"):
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

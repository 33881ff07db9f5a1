"""Sharing stores and shards between labs: verify, remote reading, mixtures, versions, untrusted input."""
from __future__ import annotations

import contextlib
import functools
import hashlib
import http.server
import io
import json
import pickle
import tarfile
import threading

import numpy as np
import pytest
from typer.testing import CliRunner

from hope_data.errors import HopeError
from hope_data.mixture import load_mixture, write_mixture
from hope_data.shards import ClipStream, pack_store, verify
from hope_data.store import open_store
from hope_data.validate import validate_store
from test_store import FORCE_ATTRS, _set_version, assert_clip_equals, write_store


@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    root = tmp_path_factory.mktemp("shared")
    tracks = write_store(root / "s", [21, 17], ["train", "test"])
    pack_store(root / "s", clip_len=5, stride=4, max_samples=2)
    return root, tracks


@contextlib.contextmanager
def serve(folder):
    """A real HTTP server on localhost serving `folder`; stops when the block ends."""
    class Quiet(http.server.SimpleHTTPRequestHandler):
        def log_message(self, *args):
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(Quiet, directory=str(folder)))
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    watchdog = threading.Timer(120, server.shutdown)  # a hung test still ends the server
    watchdog.daemon = True
    watchdog.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        watchdog.cancel()
        server.shutdown()
        server.server_close()
        thread.join(5)


def _keyed(stream):
    return [(c["meta"]["track_index"], c["meta"]["start"], c) for c in stream]


def test_localhost_http_store_and_shards_equal_local(shared):
    root, tracks = shared
    local = _keyed(ClipStream([root / "s"]))
    with serve(root) as url:
        remote = _keyed(ClipStream([f"{url}/s"]))
        assert [(t, s) for t, s, _ in remote] == [(t, s) for t, s, _ in local] and len(local) == 9
        for (_, _, a), (_, _, b) in zip(local, remote):
            for k in a:
                if k == "meta":
                    assert a[k] == b[k]
                elif k == "images":
                    assert a[k] == b[k]
                else:
                    np.testing.assert_array_equal(a[k], b[k])
        assert len(list(ClipStream([f"{url}/s/wds/test"]))) == 4
        store = open_store(f"{url}/s")
        assert [t.track_id for t in store.tracks] == ["trk0", "trk1"]
        assert_clip_equals(store.clip(1, 2, 6), tracks[1], 2, 6)
        assert verify(f"{url}/s") == []
        assert verify(f"{url}/s/wds/train") == []
        assert validate_store(f"{url}/s") == []


def test_verify_finds_a_tampered_byte_in_one_shard(tmp_path):
    write_store(tmp_path / "s", [21, 17], ["train", "test"])
    pack_store(tmp_path / "s", clip_len=5, stride=4, max_samples=2)
    assert verify(tmp_path / "s") == []
    victim = sorted((tmp_path / "s" / "wds" / "test").glob("*.tar"))[1]
    data = bytearray(victim.read_bytes())
    data[2000] ^= 0x01
    victim.write_bytes(bytes(data))
    for target in (tmp_path / "s", tmp_path / "s" / "wds", tmp_path / "s" / "wds" / "test"):
        problems = verify(target)
        assert len(problems) == 1 and victim.name in problems[0] and "sha256" in problems[0], problems
    chunk = tmp_path / "s" / "frames.zarr" / "mano_betas" / "c" / "0" / "0"
    chunk.write_bytes(chunk.read_bytes()[:-1])
    problems = verify(tmp_path / "s")
    assert len(problems) == 2 and any("frames.zarr/mano_betas/c/0/0: size" in p for p in problems)
    from hope_data.cli import app

    result = CliRunner().invoke(app, ["verify", str(tmp_path / "s")])
    assert result.exit_code == 1 and "2 mismatch" in result.output


def _crafted(tmp_path, add_members, name="evil-train-000000.tar"):
    """A shard with one good sample followed by crafted members, listed in a valid index.json."""
    from hope_data.schema import FRAME_FIELDS

    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.USTAR_FORMAT) as tf:
        def add(member_name, data, **kw):
            ti = tarfile.TarInfo(member_name)
            ti.size = len(data)
            for k, v in kw.items():
                setattr(ti, k, v)
            tf.addfile(ti, io.BytesIO(data) if data else None)

        for f, spec in FRAME_FIELDS.items():
            b = io.BytesIO()
            np.save(b, np.zeros((2, *spec.tail_shape), spec.dtype))
            add(f"k000000_s000000.{f}.npy", b.getvalue())
        add("k000000_s000000.json", b'{"track_index": 0, "start": 0}')
        add_members(add, tf)
    folder = tmp_path / "wds" / "train"
    folder.mkdir(parents=True)
    data = buf.getvalue()
    (folder / name).write_bytes(data)
    index = {"schema_version": "1.0.0", "split": "train", "clip_len": 2, "samples": 2,
             "shards": [{"name": name, "samples": 2, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}]}
    (folder / "index.json").write_text(json.dumps(index))
    return folder


def _refused(folder, match):
    with pytest.raises(HopeError, match=match):
        list(ClipStream([folder], strict=True))
    stream = ClipStream([folder])
    with pytest.warns(RuntimeWarning, match=match):
        got = list(stream)
    assert stream.skipped_shards == 1 and len(got) <= 1


def test_member_with_dotdot_path_is_refused(tmp_path):
    folder = _crafted(tmp_path, lambda add, tf: add("../../escape.json", b"{}"))
    _refused(folder, r"'\.\.' path component")


def test_absolute_member_path_is_refused(tmp_path):
    folder = _crafted(tmp_path, lambda add, tf: add("/etc/k000001_s000000.json", b"{}"))
    _refused(folder, "absolute path")


def test_symlink_and_device_members_are_refused(tmp_path):
    link = _crafted(tmp_path / "a", lambda add, tf: add("k000001_s000000.json", b"", type=tarfile.SYMTYPE,
                                                          linkname="/etc/passwd"))
    _refused(link, "symbolic link")
    dev = _crafted(tmp_path / "b", lambda add, tf: add("k000001_s000000.json", b"", type=tarfile.CHRTYPE))
    _refused(dev, "character device")
    hard = _crafted(tmp_path / "c", lambda add, tf: add("k000001_s000000.json", b"", type=tarfile.LNKTYPE,
                                                          linkname="k000000_s000000.json"))
    _refused(hard, "hard link")


class Boom:
    def __reduce__(self):
        return (print, ("pickle ran",))


@pytest.mark.parametrize("ext", ["pyd", "pickle", "pkl", "pth", "txt"])
def test_pickle_and_unknown_members_are_refused(tmp_path, ext, capsys):
    folder = _crafted(tmp_path, lambda add, tf: add(f"k000001_s000000.{ext}", pickle.dumps(Boom())))
    _refused(folder, rf"type \.{ext} is not allowed")
    assert "pickle ran" not in capsys.readouterr().out


def test_object_npy_is_refused_without_unpickling(tmp_path, capsys):
    def add_object_npy(add, tf):
        b = io.BytesIO()
        np.save(b, np.array([Boom(), 1], dtype=object), allow_pickle=True)
        add("k000001_s000000.json", b"{}")
        add("k000001_s000000.pressure.npy", b.getvalue())

    _refused(_crafted(tmp_path, add_object_npy), "only plain numeric arrays")
    assert "pickle ran" not in capsys.readouterr().out


def test_oversized_member_is_refused_unread(tmp_path):
    def huge_header(add, tf):
        ti = tarfile.TarInfo("k000001_s000000.frame_00.jpg")
        ti.size = 4 << 30  # declares 4 GiB; the data is not there and must not be read
        tf.fileobj.write(ti.tobuf(tarfile.USTAR_FORMAT))

    _refused(_crafted(tmp_path / "a", huge_header), "refused unread")

    def big_npy(add, tf):  # a field member far larger than the clip's declared shape allows
        b = io.BytesIO()
        np.save(b, np.zeros((2000, 778), np.float32))
        add("k000001_s000000.pressure.npy", b.getvalue())

    _refused(_crafted(tmp_path / "b", big_npy), "refused unread")


def test_index_pointing_outside_its_folder_is_refused(tmp_path):
    folder = _crafted(tmp_path, lambda add, tf: None)
    idx = json.loads((folder / "index.json").read_text())
    idx["shards"][0]["name"] = "../../../etc/passwd"
    (folder / "index.json").write_text(json.dumps(idx))
    with pytest.raises(HopeError, match="not a plain shard file name"):
        ClipStream([folder])


def test_major_version_2_is_refused_with_readable_versions(tmp_path):
    write_store(tmp_path / "s", [12])
    pack_store(tmp_path / "s", clip_len=4, stride=4)
    _set_version(tmp_path / "s", "2.0.0")
    with pytest.raises(HopeError) as e:
        open_store(tmp_path / "s")
    msg = str(e.value)
    assert "2.0.0" in msg and "1.x" in msg and "manifest.json" in msg and "\n" not in msg
    assert "2.0.0" in validate_store(tmp_path / "s")[0]
    idx_path = tmp_path / "s" / "wds" / "train" / "index.json"
    idx = json.loads(idx_path.read_text())
    idx["schema_version"] = "2.1.0"
    idx_path.write_text(json.dumps(idx))
    with pytest.raises(HopeError, match=r"index\.json: field .schema_version. is 2\.1\.0, not readable .*1\.x"):
        ClipStream([tmp_path / "s" / "wds" / "train"])


def test_validate_names_the_field_that_is_off(tmp_path):
    write_store(tmp_path / "s", [12])
    zj = tmp_path / "s" / "frames.zarr" / "mano_transl" / "zarr.json"
    meta = json.loads(zj.read_text())
    meta["dimension_names"] = ["frame", "xyz_wrong"]
    zj.write_text(json.dumps(meta))
    defects = validate_store(tmp_path / "s")
    assert any("array 'mano_transl' has dimension names" in d for d in defects), defects


def test_mixture_weights_units_and_majors(tmp_path):
    write_store(tmp_path / "kpa_a", [8])
    write_store(tmp_path / "kpa_b", [6], seed=1)
    rel = {**FORCE_ATTRS, "pressure_unit": "relative",
           "contact_rule": {"kind": "force", "threshold": 1.0, "unit": "relative"}}
    write_store(tmp_path / "rel", [6], attrs=rel, pressure=True)
    write_store(tmp_path / "rel_contact_only", [6], attrs=rel, pressure=False)

    mix = write_mixture(tmp_path / "mix" / "m.json", [str(tmp_path / "kpa_a"), str(tmp_path / "kpa_b")], [1, 3])
    assert [s["weight"] for s in mix["stores"]] == [0.25, 0.75]
    loaded = load_mixture(tmp_path / "mix" / "m.json")
    assert loaded["stores"][0]["path"] == str((tmp_path / "kpa_a").resolve())
    assert loaded["stores"][1]["manifest_sha256"] == hashlib.sha256((tmp_path / "kpa_b" / "manifest.json")
                                                                     .read_bytes()).hexdigest()
    assert loaded["pressure_unit"] == "kPa" and loaded["schema_major"] == 1

    with pytest.raises(HopeError, match="kPa and relative pressure cannot be mixed"):
        write_mixture(tmp_path / "bad.json", [str(tmp_path / "kpa_a"), str(tmp_path / "rel")])
    ok = write_mixture(tmp_path / "ok.json", [str(tmp_path / "kpa_a"), str(tmp_path / "rel_contact_only")])
    assert [s["weight"] for s in ok["stores"]] == [0.5, 0.5] and ok["pressure_unit"] == "kPa"
    with pytest.raises(HopeError, match="one per store"):
        write_mixture(tmp_path / "bad.json", [str(tmp_path / "kpa_a")], [1, 2])

    from hope_data.cli import app

    result = CliRunner().invoke(app, ["mix", str(tmp_path / "cli.json"), "--store", str(tmp_path / "kpa_a"),
                                      "--weight", "2", "--store", str(tmp_path / "kpa_b"), "--weight", "2"])
    assert result.exit_code == 0, result.output
    assert [s["weight"] for s in json.loads((tmp_path / "cli.json").read_text())["stores"]] == [0.5, 0.5]

    _set_version(tmp_path / "kpa_b", "1.3.0")  # an older/newer minor mixes; the changed manifest is noticed
    with pytest.raises(HopeError, match="manifest_sha256"):
        load_mixture(tmp_path / "mix" / "m.json")
    m = json.loads((tmp_path / "cli.json").read_text())
    m["stores"][1]["schema_version"] = "2.0.0"
    (tmp_path / "cli.json").write_text(json.dumps(m))
    with pytest.raises(HopeError, match="different majors"):
        load_mixture(tmp_path / "cli.json", check=False)
    _set_version(tmp_path / "kpa_b", "2.0.0")
    with pytest.raises(HopeError, match="2.0.0"):
        write_mixture(tmp_path / "bad.json", [str(tmp_path / "kpa_a"), str(tmp_path / "kpa_b")])


def test_dataset_card_describes_the_store(tmp_path):
    attrs = {**FORCE_ATTRS, "licence": {"name": "CC BY-NC 4.0", "url": "https://example.org/l",
                                        "redistribution": "not_allowed"},
             "mano_files": {"MANO_RIGHT.pkl": "ab" * 32}, "citation": "Source et al. 2024"}
    write_store(tmp_path / "s", [10, 6], ["train", "test"], attrs=attrs)
    card = (tmp_path / "s" / "README.md").read_text()
    for text in ("CC BY-NC 4.0", "**not_allowed**", "do NOT publish", "Pressure unit: `kPa`",
                 "contact = pressure > 1.0 kPa", "MANO origin: `ground_truth`", "| `mano_transl` |",
                 "2 tracks, 16 frames", "| train | 1 | 10 |", "| test | 1 | 6 |",
                 "pressure 200 / 778, contact 300 / 778", "Pressure: 200 / 778 vertices labelled",
                 "ab" * 32, '"seed": 0', "hope-convert verify", "Source et al. 2024", "HOPE"):
        assert text in card, text
    manifest = json.loads((tmp_path / "s" / "manifest.json").read_text())
    assert manifest["files"]["README.md"]["sha256"] == hashlib.sha256(card.encode()).hexdigest()

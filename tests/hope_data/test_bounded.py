"""Bounded reads (hope_data.bounded) and the readers that use them: special files, sizes, JSON depth and
types, codecs, network deadlines, and the value rules checked where data enters and leaves a store.

Each attack is built here; each outcome is a one-line HopeError (or exit 1 with one line) within seconds.
"""
from __future__ import annotations

import contextlib
import hashlib
import http.server
import io
import json
import os
import socket
import tarfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from hope_data import bounded
from hope_data.errors import HopeError
from hope_data.shards import ClipStream, _digest_member, _sample_hasher, pack_store, verify
from hope_data.store import STAGING, StoreWriter, open_store
from tests.hope_data.test_store import FORCE_ATTRS, make_track, write_store

DEEP = b"[" * 100000 + b"]" * 100000


def _bounded(fn, seconds=30):
    """fn() in a thread: (finished, result or exception); a hang fails the test instead of the suite."""
    from tests.hope_data.test_sharing import _run_bounded

    return _run_bounded(fn, seconds)


def _one_line_error(fn, *texts, seconds=30):
    finished, got = _bounded(fn, seconds)
    assert finished, "hung"
    assert isinstance(got, HopeError), repr(got)
    message = str(got)
    assert "\n" not in message and "unexpected" not in message, message
    for text in texts:
        assert text in message, message
    return message


def _cli(argv, capsys):
    from converters.cli import main

    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 1 and err.count("\n") == 1 and err.startswith("error: "), err
    assert "unexpected" not in err and "Traceback" not in err, err
    return err


def _relist(store: Path, *rels: str) -> None:
    """Make the manifest vouch for files changed after publishing (a store crafted whole by an attacker)."""
    mpath = store / "manifest.json"
    manifest = json.loads(mpath.read_text())
    for rel in rels:
        data = (store / rel).read_bytes()
        manifest["files"][rel] = {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    mpath.write_text(json.dumps(manifest))


@pytest.fixture
def store(tmp_path):
    write_store(tmp_path / "s", [20])
    return tmp_path / "s"


# -- the primitive -------------------------------------------------------------------------------
@pytest.mark.attack("a FIFO, /dev/zero (and a symlink to it), a socket, a directory, a symlink leaving its root, "
                    "and a file whose size lies (/proc) read through hope_data.bounded",
                    "each refused unread (no hang, no memory growth) with one line naming the path and its kind")
def test_read_bytes_refuses_what_is_not_a_bounded_regular_file(tmp_path):
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    zero = tmp_path / "zero"
    zero.symlink_to("/dev/zero")
    sock = socket.socket(socket.AF_UNIX)
    sock.bind(str(tmp_path / "sock"))
    (tmp_path / "root").mkdir()
    (tmp_path / "secret").write_bytes(b"secret")
    (tmp_path / "root" / "link").symlink_to(tmp_path / "secret")
    cases = [(fifo, "is a FIFO"), (zero, "is a character device"), (Path("/dev/zero"), "is a character device"),
             (tmp_path / "sock", "is a socket"), (tmp_path, "is a directory")]
    try:
        for path, why in cases:
            _one_line_error(lambda: bounded.read_bytes(path, max_bytes=1 << 20), f"{path}: {why}", "not read")
        _one_line_error(lambda: bounded.read_bytes(tmp_path / "root" / "link", max_bytes=100, root=tmp_path / "root"),
                        "resolves outside")
        _one_line_error(lambda: bounded.read_bytes("/proc/self/status", max_bytes=1 << 20), "grew while it was read")
        (tmp_path / "big").write_bytes(b"x" * 1000)
        _one_line_error(lambda: bounded.read_bytes(tmp_path / "big", max_bytes=999), "1000 bytes, more than the 999")
        assert bounded.read_bytes(tmp_path / "nothing", max_bytes=9, missing_ok=True) is None
        assert bounded.read_bytes(tmp_path / "big", max_bytes=1000) == b"x" * 1000
    finally:
        sock.close()


def test_json_depth_and_type_rules():
    with pytest.raises(HopeError, match=r"x\.json: JSON nested too deeply"):
        bounded.parse_json(DEEP, "x.json")
    with pytest.raises(HopeError, match=r"x\.json: JSON nested too deeply"):
        bounded.parse_json(b'{"a": ' * 70 + b"1" + b"}" * 70, "x.json")
    assert bounded.parse_json(b'{"a": "[[[[[[[[", "b": [[1]]}', "x") == {"a": "[[[[[[[[", "b": [[1]]}
    spec = {"files": bounded.MapOf({"bytes": bounded.Int(0), "sha256": str}), "n?": bounded.Int(1)}
    bounded.check_json({"files": {"a": {"bytes": 3, "sha256": "x"}}}, spec, "m.json")
    for value, field in (({"files": "abc"}, "'files' is 'abc' (str), expected an object"),
                         ({"files": {"a": {"bytes": True, "sha256": "x"}}}, "'files.a.bytes' is True"),
                         ({"files": {}, "n": 0}, "'n' is 0 (int), expected an integer >= 1"),
                         ({}, "field 'files' missing")):
        with pytest.raises(HopeError, match="m.json: field " + field.split("field ")[-1].replace("(", r"\(")
                           .replace(")", r"\)").replace("[", r"\[")):
            bounded.check_json(value, spec, "m.json")


# -- stores: manifest.json, zarr.json, chunks ------------------------------------------------------
@pytest.mark.attack("manifest.json or a zarr chunk replaced by a FIFO, zarr.json by a symlink to /dev/zero (leaving "
                    "the store)",
                    "open_store, info and validate end at once with one line naming the file (no hang, no memory "
                    "growth), exit 1")
@pytest.mark.parametrize("target, kind", [("manifest.json", "fifo"), ("frames.zarr/contact/c/0/0", "fifo"),
                                          ("frames.zarr/pressure/zarr.json", "zero")])
def test_special_files_in_a_store_are_not_read(store, target, kind, capsys):
    path = store / target
    path.unlink()
    os.mkfifo(path) if kind == "fifo" else path.symlink_to("/dev/zero")
    why = "is a FIFO" if kind == "fifo" else "resolves outside"  # the link leaves the store: never opened

    def read():
        s = open_store(store)
        return s.read("contact", 0, 20)

    _one_line_error(read, target.split("/")[-1], why, "not read")
    def run(command):
        from converters.cli import main

        capsys.readouterr()
        try:
            main([command, str(store)])
            code = 0
        except SystemExit as e:
            code = e.code
        return code, capsys.readouterr().err

    finished, got = _bounded(lambda: run("validate"))  # exit 1 listing the defect, one line each
    assert finished and got[0] == 1 and why in got[1] and "not read" in got[1], got
    assert "Traceback" not in got[1] and "unexpected" not in got[1]
    finished, got = _bounded(lambda: run("info"))  # info reads the manifest and attributes: it finishes or refuses
    assert finished and got[0] in (0, 1) and "Traceback" not in got[1] and "unexpected" not in got[1], got


@pytest.mark.attack("manifest.json, zarr.json and a track table nested 100000 levels deep; manifest 'files: \"abc\"'"
                    " and other fields of the wrong type", "one-line HopeError naming the file (and the field), "
                    "never RecursionError or AttributeError; info exits 1 with that line")
@pytest.mark.parametrize("target, content, message", [
    ("manifest.json", DEEP, "manifest.json: JSON nested too deeply"),
    ("manifest.json", None, "manifest.json: field 'files' is 'abc' (str), expected an object"),
    ("manifest.json", {"files": {"frames.zarr/zarr.json": {"bytes": "12", "sha256": "ab"}}},
     "field 'files.frames.zarr/zarr.json.bytes' is '12' (str), expected an integer >= 0"),
    ("manifest.json", {"counts": {"splits": {"train": {"tracks": "1", "frames": 20}}}}, "field 'counts.splits.train"),
    ("frames.zarr/zarr.json", DEEP, "frames.zarr/zarr.json: JSON nested too deeply"),
    ("frames.zarr/tracks/zarr.json", {"attributes": {"tracks": "abc"}}, "field 'tracks' is 'abc'"),
    ("frames.zarr/tracks/zarr.json", {"attributes": {"tracks": [{"track_id": 5}]}}, "field 'tracks[0].track_id' is 5"),
])
def test_json_of_a_store_is_depth_capped_and_type_checked(store, target, content, message, capsys):
    path = store / target
    if content is None:
        doc = json.loads(path.read_text())
        doc["files"] = "abc"
        path.write_text(json.dumps(doc))
    elif isinstance(content, dict):
        doc = json.loads(path.read_text())
        for key, value in content.items():
            if isinstance(value, dict) and isinstance(doc.get(key), dict):
                doc[key].update(value)
            else:
                doc[key] = value
        path.write_text(json.dumps(doc))
    else:
        path.write_bytes(content)
    if target != "manifest.json":
        _relist(store, target)
    _one_line_error(lambda: open_store(store), message)
    assert message in _cli(["info", str(store)], capsys)


@pytest.mark.attack("zarr.json naming the numcodecs.pickle codec (and a sharding codec), vouched for by the manifest",
                    "refused in one line naming the zarr.json and the codec, before any chunk is decoded; info exits 1")
@pytest.mark.parametrize("codec", ["numcodecs.pickle", "sharding_indexed"])
@pytest.mark.parametrize("verified", [True, False])
def test_codecs_outside_the_allow_list_are_refused(store, codec, verified, capsys):
    rel = "frames.zarr/contact/zarr.json"
    meta = json.loads((store / rel).read_text())
    meta["codecs"] = [{"name": "bytes", "configuration": {"endian": "little"}}, {"name": codec, "configuration": {}}]
    (store / rel).write_text(json.dumps(meta))
    _relist(store, rel)
    message = _one_line_error(lambda: open_store(store, verify=verified),
                              f"{rel}: field 'codecs' names codec '{codec}'", "not read")
    assert "allowed: bytes, blosc" in message
    assert f"codec '{codec}'" in _cli(["info", str(store)], capsys)


@pytest.mark.attack("a 60-byte blosc chunk whose header declares 2 GB decoded, vouched for by the manifest; an array "
                    "declaring 2**40-element chunks", "refused before decoding (one line naming the chunk, or the "
                    "zarr.json and its chunk size); nothing is allocated")
def test_chunk_size_bombs_are_refused_before_decoding(store):
    rel = "frames.zarr/pressure/c/0/0"
    raw = bytearray((store / rel).read_bytes())
    raw[4:8] = (2**31 - 1).to_bytes(4, "little")
    (store / rel).write_bytes(bytes(raw))
    _relist(store, rel)
    s = open_store(store)
    _one_line_error(lambda: s.read("pressure", 0, 5), "pressure/c/0/0: blosc chunk declares 2147483647 decoded bytes",
                    "refused before decoding")
    rel = "frames.zarr/contact/zarr.json"
    meta = json.loads((store / rel).read_text())
    meta["chunk_grid"]["configuration"]["chunk_shape"] = [2**40, 778]
    (store / rel).write_text(json.dumps(meta))
    _relist(store, rel)
    _one_line_error(lambda: open_store(store), "contact/zarr.json: field 'chunk_grid' declares chunks of")


# -- progress.json --------------------------------------------------------------------------------
def _interrupted(out: Path) -> Path:
    w = StoreWriter(out, dict(FORCE_ATTRS), chunk_frames=16)
    for i in range(2):
        t = make_track(i, 12)
        w.add_track(t)
        w.mark_unit_done(t.sequence, 1)
    w.close()  # checkpoint: progress.json holds both tracks
    return out / STAGING / "progress.json"


@pytest.mark.attack("--resume with a progress.json whose fields have the wrong types or disagree (a string length, "
                    "a list for units_done, 777 coverage counts, frames that do not add up, 100000-deep nesting, a FIFO)",
                    "one-line HopeError naming progress.json and the field, telling to run without --resume; a run "
                    "without --resume starts over")
@pytest.mark.parametrize("change, field", [
    (lambda p: p.update(track_lengths=["12", 12]), "field 'track_lengths[0]' is '12' (str)"),
    (lambda p: p.update(units_done=["seq0"]), "field 'units_done' is ['seq0'] (list), expected an object"),
    (lambda p: p["stats"].update(pressure_valid=[0] * 777), "field 'stats.pressure_valid' is"),
    (lambda p: p.update(num_frames=25), "field 'num_frames' is 25, the tracks hold 24"),
    (lambda p: p.update(image_chunk_bytes=-1), "field 'image_chunk_bytes' is -1"),
    (lambda p: p["track_meta"][1].update(meta="x"), "field 'track_meta[1].meta' is 'x'"),
    ("deep", "JSON nested too deeply"),
    ("fifo", "is a FIFO, not a regular file"),
])
def test_progress_with_wrong_types_is_one_line(tmp_path, change, field):
    path = _interrupted(tmp_path / "out")
    if change == "deep":
        path.write_bytes(DEEP)
    elif change == "fifo":
        path.unlink()
        os.mkfifo(path)
    else:
        progress = json.loads(path.read_text())
        change(progress)
        path.write_text(json.dumps(progress))
    message = _one_line_error(lambda: StoreWriter(tmp_path / "out", dict(FORCE_ATTRS), resume=True),
                              str(path), field)
    assert "run again without --resume" in message
    w = StoreWriter(tmp_path / "out", dict(FORCE_ATTRS))  # without --resume: starts over
    w.add_track(make_track(0, 12))
    w.mark_unit_done("seq0", 1)
    w.publish()
    assert open_store(tmp_path / "out").num_frames == 12


# -- values: where data enters and leaves ----------------------------------------------------------
@pytest.mark.attack("tracks handed to the store writer with NaN camera_K, fx 0, an INT64_MIN timestamp (a NaN fps) "
                    "or 1e38 kPa pressure (3e38 sensel counts)",
                    "the writer refuses the track with one line naming the field and the frame; nothing is written")
@pytest.mark.parametrize("field, damage", [
    ("camera_K", lambda f: f["camera_K"].__setitem__((3, 0, 0), np.nan)),
    ("camera_K", lambda f: f["camera_K"].__setitem__((3, 0, 0), 0.0)),
    ("timestamp_ns", lambda f: f["timestamp_ns"].__setitem__(3, np.iinfo(np.int64).min)),
    ("pressure", lambda f: (f["pressure"].__setitem__((3, 5), 1.1e38), f["contact"].__setitem__((3, 5), True))),
])
def test_the_writer_refuses_implausible_values(tmp_path, field, damage):
    track = make_track(0, 10)
    damage(track.frames)
    w = StoreWriter(tmp_path / "out", dict(FORCE_ATTRS), chunk_frames=16)
    try:
        _one_line_error(lambda: w.add_track(track), f"field '{field}' at frame 3")
    finally:
        w.close()
    assert not (tmp_path / "out" / "manifest.json").exists()


def _repack(split_dir: Path, change) -> str:
    """Rewrite the first shard of a split with `change(members)` applied to its first sample, with fresh
    sample digests, sizes and sha256 in index.json and pack.json: damage no checksum can see."""
    idx = json.loads((split_dir / "index.json").read_text())
    entry = idx["shards"][0]
    path = split_dir / entry["name"]
    with tarfile.open(path) as tf:
        members = [(m.name, tf.extractfile(m).read()) for m in tf.getmembers()]
    key0 = members[0][0].split(".", 1)[0]
    sample = {n.split(".", 1)[1]: d for n, d in members if n.startswith(key0 + ".")}
    change(sample)
    members = [(n, sample[n.split(".", 1)[1]] if n.startswith(key0 + ".") else d) for n, d in members]
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.USTAR_FORMAT) as tf:
        for n, d in members:
            info = tarfile.TarInfo(n)
            info.size, info.mode = len(d), 0o444
            tf.addfile(info, io.BytesIO(d))
    path.write_bytes(buf.getvalue())
    digests, h, key = [], None, None
    for n, d in members:
        k = n.split(".", 1)[0]
        if k != key:
            if h is not None:
                digests.append(h.hexdigest())
            h, key = _sample_hasher(), k
        _digest_member(h, n, d)
    digests.append(h.hexdigest())
    entry.update(bytes=len(buf.getvalue()), sha256=hashlib.sha256(buf.getvalue()).hexdigest(), sample_digests=digests)
    (split_dir / "index.json").write_text(json.dumps(idx))
    pack_path = split_dir.parent / "pack.json"
    pack = json.loads(pack_path.read_text())
    pack["splits"][split_dir.name]["sha256"] = hashlib.sha256((split_dir / "index.json").read_bytes()).hexdigest()
    pack_path.write_text(json.dumps(pack))
    return str(path)


def _npy(arr) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


def _with_nan_pressure(sample):
    p = np.load(io.BytesIO(sample["pressure.npy"]))
    p[0, 0] = np.nan  # vertex 0 is pressure-valid in the test tracks
    sample["pressure.npy"] = _npy(p)


def _with_bad_meta(sample):
    meta = json.loads(sample["json"])
    meta["start"], meta["track_index"] = -4, "zero"
    sample["json"] = json.dumps(meta).encode()


@pytest.mark.attack("a re-packed shard (fresh digests, sizes, sha256, index.json and pack.json) whose pressure is NaN "
                    "where valid, or whose clip JSON has a negative start and a non-numeric track",
                    "verify reports the sample and the field; the stream skips the shard with a warning naming it "
                    "(strict: one-line HopeError); no such clip is yielded")
@pytest.mark.parametrize("change, field", [(_with_nan_pressure, "field 'pressure' at frame 0"),
                                           (_with_bad_meta, "field 'start', 'track_index' or 'length'")])
@pytest.mark.filterwarnings("ignore:.*shard skipped:RuntimeWarning")
def test_repacked_shards_with_bad_values_do_not_pass(tmp_path, change, field):
    write_store(tmp_path / "s", [21])
    index = pack_store(tmp_path / "s", clip_len=5, stride=4, max_samples=2)["train"]
    shard = _repack(tmp_path / "s" / "wds" / "train", change)
    problems = verify(tmp_path / "s" / "wds" / "train")
    assert len(problems) == 1 and problems[0].startswith(shard) and field in problems[0], problems
    stream = ClipStream([tmp_path / "s"])
    clips = list(stream)
    assert len(clips) == index["samples"] - index["shards"][0]["samples"] and stream.skipped_shards == 1
    assert field in stream.skipped[0]
    _one_line_error(lambda: list(ClipStream([tmp_path / "s"], strict=True)), shard, field)


@pytest.mark.attack("a published store whose camera_K chunk was rewritten with NaN (the manifest re-vouched)",
                    "Store.clip and track_frames refuse with one line naming the track, field and frame; pack stops")
def test_store_reads_refuse_values_the_writer_would_not_write(store):
    import zarr

    g = zarr.open_group(store / "frames.zarr", mode="r+", zarr_format=3)
    k = g["camera_K"][:]
    k[7, 1, 1] = np.nan
    g["camera_K"][:] = k
    _relist(store, *[p.relative_to(store).as_posix() for p in (store / "frames.zarr" / "camera_K").rglob("*")
                     if p.is_file()])
    s = open_store(store)
    _one_line_error(lambda: s.clip(0, 5, 5), "track trk0: field 'camera_K' at frame 7")
    _one_line_error(lambda: s.track_frames(0), "field 'camera_K' at frame 7")
    _one_line_error(lambda: pack_store(store, clip_len=5, stride=5), "field 'camera_K' at frame 7")


# -- over the network ------------------------------------------------------------------------------
@contextlib.contextmanager
def _server(folder, *, trickle=(), endless=(), redirect=None, stall=False):
    """A static server on `folder`: paths in `trickle` answer one byte every 0.2 s, `endless` never end,
    every path redirects to `redirect` when given; `stall` accepts connections and never answers."""
    if stall:  # the same stalled server as the sharing tests
        from tests.hope_data.test_sharing import serve_with

        with serve_with(folder, stall=True) as url:
            yield url
        return

    class Handler(http.server.SimpleHTTPRequestHandler):
        def log_message(self, *args):
            pass

        def do_GET(self):
            path = self.path.lstrip("/")
            try:
                if redirect is not None:
                    self.send_response(302)
                    self.send_header("Location", redirect)
                    self.end_headers()
                elif path in endless:
                    self.send_response(200)
                    self.end_headers()
                    while True:
                        self.wfile.write(b" " * 65536)
                elif path in trickle:
                    self.send_response(200)
                    self.end_headers()
                    for byte in (Path(folder) / path).read_bytes():
                        self.wfile.write(bytes([byte]))
                        self.wfile.flush()
                        time.sleep(0.2)
                else:
                    super().do_GET()
            except OSError:
                return

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), lambda *a: Handler(*a, directory=str(folder)))
    server.daemon_threads = True
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()


@pytest.mark.attack("open_store and verify against a server that never answers, one that trickles manifest.json a "
                    "byte every 0.2 s, one that sends manifest.json without end, and one that redirects to file://",
                    "each ends within a few seconds (HOPE_HTTP_TIMEOUT=1) in one line naming the URL: a timeout, "
                    "the size cap, or the refused redirect; nothing under file:// is read")
@pytest.mark.parametrize("how", ["stall", "trickle", "endless", "redirect"])
def test_remote_reads_have_a_deadline_and_a_cap(tmp_path, monkeypatch, how):
    monkeypatch.setenv("HOPE_HTTP_TIMEOUT", "1")
    monkeypatch.setattr("hope_data.store.manifest.MAX_MANIFEST_BYTES", 4 << 20)
    write_store(tmp_path / "s", [12])
    kw = {"stall": {"stall": True}, "trickle": {"trickle": {"s/manifest.json"}},
          "endless": {"endless": {"s/manifest.json"}},
          "redirect": {"redirect": f"file://{tmp_path}/s/manifest.json"}}[how]
    expect = {"stall": "TimeoutError", "trickle": "TimeoutError", "endless": "more than the 4194304 bytes",
              "redirect": "redirected to file://"}[how]
    with _server(tmp_path, **kw) as url:
        start = time.monotonic()
        for call in (lambda: open_store(f"{url}/s"), lambda: verify(f"{url}/s")):
            message = _one_line_error(call, f"{url}/s/manifest.json", expect, seconds=20)
            assert "cannot be read" in message or how == "endless", message
        assert time.monotonic() - start < 15


def test_remote_chunks_are_read_bounded(tmp_path, monkeypatch):
    monkeypatch.setenv("HOPE_HTTP_TIMEOUT", "1")
    tracks = write_store(tmp_path / "s", [20])
    with _server(tmp_path, endless={"s/frames.zarr/contact/c/0/0"}) as url:
        s = open_store(f"{url}/s")
        np.testing.assert_array_equal(s.read("pressure", 0, 20), tracks[0].frames["pressure"])
        _one_line_error(lambda: s.read("contact", 0, 5), "contact/c/0/0", "manifest.json says")


def test_http_timeout_must_be_a_positive_number(monkeypatch):
    for bad in ("abc", "0", "-1", "nan", "inf"):
        monkeypatch.setenv("HOPE_HTTP_TIMEOUT", bad)
        with pytest.raises(HopeError, match="HOPE_HTTP_TIMEOUT: .* is not a positive number"):
            bounded.http_timeout()

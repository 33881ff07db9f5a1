"""Store round trip (write, publish, open, validate, pack, stream) and the writer's refusals.

`make_track` / `write_store` are also used by test_shards.py and test_sharing.py.
"""
from __future__ import annotations

import json
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import zarr

from hope_data.errors import HopeError
from hope_data.store import StoreWriter, Track, open_store
from hope_data.validate import validate_store

FORCE_ATTRS = dict(source="synthetic", source_release="test", pressure_unit="kPa",
                   contact_rule={"kind": "force", "threshold": 1.0, "unit": "kPa"}, mano_origin="ground_truth",
                   image_mode="full", licence={"name": "test licence", "redistribution": "allowed"},
                   converter={"name": "test", "version": "0", "arguments": {"seed": 0}})


def tiny_jpeg(seed: int, size: int = 16) -> bytes:
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
    return cv2.imencode(".jpg", img)[1].tobytes()


def make_track(i: int, n: int, split: str = "train", seed: int = 0, pressure: bool = True) -> Track:
    """A track whose every field carries values that identify frame and track."""
    rng = np.random.default_rng(seed * 1000 + i)
    f = Track.empty_labels(n)
    if pressure:
        f["pressure_valid"][:, :200] = True
        f["pressure"][:, :200] = rng.random((n, 200), dtype=np.float32) * 3
        f["contact_valid"][:, :300] = True
        f["contact"][:, :200] = f["pressure"][:, :200] > 1.0
    f["object_distance_mm"][:, 500:510] = rng.random((n, 10)).astype(np.float16) * 50
    f["mano_valid"][:] = True
    f["mano_hand_pose"][:] = rng.normal(size=(n, 45)).astype(np.float32)
    f["mano_global_orient"][:] = rng.normal(size=(n, 3)).astype(np.float32)
    f["mano_transl"][:] = rng.normal(size=(n, 3)).astype(np.float32)
    f["mano_betas"][:] = rng.normal(size=(1, 10)).astype(np.float32)
    f["camera_K"][:] = np.array([[500, 0, 8], [0, 500, 8], [0, 0, 1]], np.float32)
    f["timestamp_ns"][:] = np.arange(n) * 33_333_333 + i * 10**12
    f["source_frame"][:] = np.arange(n) + 100 * i
    images = [tiny_jpeg(seed * 100000 + i * 1000 + k) if k % 7 != 3 else b"" for k in range(n)]
    return Track(f"trk{i}", split, "left" if i % 2 else "right", f"cam{i % 3}", f"seq{i}", f, images,
                 {"subject": f"s{i}"})


def write_store(out, lengths, splits=None, seed=0, attrs=None, pressure=True) -> list[Track]:
    """Publish a store of tracks with the given lengths; returns the tracks written (the expected values)."""
    w = StoreWriter(out, dict(attrs or FORCE_ATTRS), chunk_frames=16)
    tracks = []
    for i, n in enumerate(lengths):
        t = make_track(i, n, (splits or ["train"] * len(lengths))[i], seed, pressure)
        w.add_track(t)
        w.mark_unit_done(t.sequence, 1)
        tracks.append(t)
    w.publish()
    return tracks


def expected_clips(lengths, clip_len, stride):
    """(track, start) of every clip, counted the obvious way."""
    out = []
    for t, n in enumerate(lengths):
        s = 0
        while s + clip_len <= n:
            out.append((t, s))
            s += stride
    return out


def assert_clip_equals(clip, track: Track, start: int, length: int):
    for name, arr in track.frames.items():
        np.testing.assert_array_equal(clip[name], arr[start:start + length], err_msg=name)
    assert list(clip["images"]) == track.images[start:start + length]


def test_round_trip_write_open_validate_pack_stream(tmp_path):
    from hope_data.shards import ClipStream, pack_store

    lengths, splits = [23, 5, 31], ["train", "train", "test"]
    tracks = write_store(tmp_path / "s", lengths, splits)
    assert (tmp_path / "s" / "manifest.json").exists() and not (tmp_path / "s" / ".staging").exists()
    store = open_store(tmp_path / "s")
    assert [(t.start, t.length) for t in store.tracks] == [(0, 23), (23, 5), (28, 31)]
    assert store.num_frames == sum(lengths)
    assert [t.side for t in store.tracks] == ["right", "left", "right"]
    assert store.tracks[2].meta == {"subject": "s2"}
    assert_clip_equals(store.clip(2, 7, 9), tracks[2], 7, 9)
    assert validate_store(tmp_path / "s") == []
    counts = store.manifest["counts"]
    assert counts["frames"] == 59 and counts["splits"]["test"] == {"tracks": 1, "frames": 31}
    assert counts["vertex_frames_pressure_valid"] == 59 * 200

    result = pack_store(tmp_path / "s", clip_len=6, stride=4, max_samples=3)
    want = expected_clips(lengths, 6, 4)
    assert result["train"]["samples"] + result["test"]["samples"] == len(want)
    assert result["train"]["tracks_too_short"] == ["trk1"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = {}
        for split in ("train", "test"):
            for clip in ClipStream([tmp_path / "s"], split=split):
                assert clip["meta"]["split"] == split
                got[(clip["meta"]["track_index"], clip["meta"]["start"])] = clip
    assert sorted(got) == want
    for (t, s), clip in got.items():
        assert_clip_equals(clip, tracks[t], s, 6)
        assert clip["meta"]["source_frames"] == list(range(100 * t + s, 100 * t + s + 6))
        assert clip["meta"]["store"]["pressure_unit"] == "kPa"
        assert clip["meta"]["store"]["schema_version"] == "1.0.0"


def test_resume_after_crash_continues_after_last_completed_unit(tmp_path):
    out = tmp_path / "s"
    w = StoreWriter(out, FORCE_ATTRS)
    t0, t1, t2 = make_track(0, 12), make_track(1, 9), make_track(2, 14)
    for t in (t0, t1):
        w.add_track(t)
        w.mark_unit_done(t.sequence, 1)
    w.add_track(t2)  # the crash comes before this unit is marked done
    del w
    with pytest.raises(HopeError, match="manifest"):
        open_store(out)  # an interrupted run never looks complete
    w = StoreWriter(out, FORCE_ATTRS, resume=True)
    assert sorted(w.units_done) == ["seq0", "seq1"]
    w.add_track(t2)
    w.mark_unit_done(t2.sequence, 1)
    w.publish()
    store = open_store(out)
    assert [(t.track_id, t.start, t.length) for t in store.tracks] == [("trk0", 0, 12), ("trk1", 12, 9),
                                                                        ("trk2", 21, 14)]
    assert_clip_equals(store.clip(2, 0, 14), t2, 0, 14)
    assert_clip_equals(store.clip(1, 0, 9), t1, 0, 9)
    assert validate_store(out) == []


def test_complete_store_is_never_overwritten_without_flag(tmp_path):
    write_store(tmp_path / "s", [8])
    before = (tmp_path / "s" / "manifest.json").read_bytes()
    with pytest.raises(HopeError, match="--overwrite"):
        StoreWriter(tmp_path / "s", FORCE_ATTRS)
    assert (tmp_path / "s" / "manifest.json").read_bytes() == before
    w = StoreWriter(tmp_path / "s", FORCE_ATTRS, overwrite=True)
    assert not (tmp_path / "s" / "manifest.json").exists()
    w.add_track(make_track(5, 4))
    w.mark_unit_done("seq5", 1)
    w.publish()
    assert [t.track_id for t in open_store(tmp_path / "s").tracks] == ["trk5"]


def test_store_without_manifest_is_refused(tmp_path):
    write_store(tmp_path / "s", [8])
    (tmp_path / "s" / "manifest.json").unlink()
    with pytest.raises(HopeError, match=r"no manifest\.json"):
        open_store(tmp_path / "s")
    assert validate_store(tmp_path / "s")[0].startswith(str(tmp_path / "s"))


def _broken(kind: str) -> Track:
    t = make_track(0, 6)
    f = t.frames
    if kind == "unknown field":
        f["pressure_kpa"] = f["pressure"].copy()
    elif kind == "wrong dtype":
        f["pressure"] = f["pressure"].astype(np.float64)
    elif kind == "wrong shape":
        f["mano_betas"] = np.zeros((6, 11), np.float32)
    elif kind == "nan pressure":
        f["pressure"][2, 5] = np.nan
    elif kind == "negative pressure":
        f["pressure"][2, 5] = -0.5
    elif kind == "contact without contact_valid":
        f["contact"][1, 700] = True
    elif kind == "contact against force rule":
        f["pressure"][3, 10], f["contact"][3, 10] = 0.2, True
    return t


@pytest.mark.parametrize("kind, field", [("unknown field", "pressure_kpa"), ("wrong dtype", "pressure"),
                                         ("wrong shape", "mano_betas"), ("nan pressure", "pressure"),
                                         ("negative pressure", "pressure"),
                                         ("contact without contact_valid", "contact"),
                                         ("contact against force rule", "contact")])
def test_schema_violations_are_rejected_on_write(tmp_path, kind, field):
    w = StoreWriter(tmp_path / "s", FORCE_ATTRS)
    with pytest.raises(HopeError) as e:
        w.add_track(_broken(kind))
    assert field in str(e.value) and "trk0" in str(e.value)
    assert "\n" not in str(e.value)


def test_validate_finds_corrupted_chunk_and_tampered_mask(tmp_path):
    write_store(tmp_path / "a", [40])
    chunk = tmp_path / "a" / "frames.zarr" / "pressure" / "c" / "1" / "0"
    raw = bytearray(chunk.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    chunk.write_bytes(bytes(raw))
    defects = validate_store(tmp_path / "a")
    assert any("frames.zarr/pressure/c/1/0" in d and "sha256" in d for d in defects), defects

    write_store(tmp_path / "b", [40])
    g = zarr.open_group(tmp_path / "b" / "frames.zarr", mode="r+")
    contact = g["contact"][:]
    contact[5, 770] = True  # contact_valid is false there
    g["contact"][:] = contact
    defects = validate_store(tmp_path / "b")
    assert any("field 'contact' is set where contact_valid is false" in d for d in defects), defects
    assert any("frames.zarr/contact/" in d for d in defects)  # its checksum changed too


def test_folder_of_part_stores_opens_as_one(tmp_path):
    a = write_store(tmp_path / "all" / "part-1-of-2", [7, 9], seed=1)
    b = write_store(tmp_path / "all" / "part-2-of-2", [11], seed=2)
    ds = open_store(tmp_path / "all")
    assert [t.length for t in ds.tracks] == [7, 9, 11]
    assert [t.start for t in ds.tracks] == [0, 7, 16]
    assert ds.num_frames == 27
    assert_clip_equals(ds.clip(2, 3, 5), b[0], 3, 5)
    assert_clip_equals(ds.clip(1, 0, 9), a[1], 0, 9)
    np.testing.assert_array_equal(ds.read("source_frame", 5, 20),
                                  np.concatenate([t.frames["source_frame"] for t in a + b])[5:20])
    assert validate_store(tmp_path / "all") == []


def test_older_minor_versions_are_read(tmp_path):
    write_store(tmp_path / "s", [6])
    for version in ("1.0.0", "1.4.2"):
        _set_version(tmp_path / "s", version)
        assert open_store(tmp_path / "s").tracks[0].length == 6


def _set_version(store: Path, version: str) -> None:
    m = json.loads((store / "manifest.json").read_text())
    m["schema_version"] = m["attrs"]["schema_version"] = version
    (store / "manifest.json").write_text(json.dumps(m))
    zj = store / "frames.zarr" / "zarr.json"
    meta = json.loads(zj.read_text())
    meta["attributes"]["hope"]["schema_version"] = version
    zj.write_text(json.dumps(meta))


def test_undecodable_chunk_is_a_one_line_error(tmp_path, capsys):
    from hope_data.cli import main

    write_store(tmp_path / "s", [40])
    chunk = tmp_path / "s" / "frames.zarr" / "pressure" / "c" / "1" / "0"
    chunk.write_bytes(chunk.read_bytes()[:40])
    with pytest.raises(HopeError, match=r"frames\.zarr/pressure: elements 0\.\.39 cannot be decoded"):
        open_store(tmp_path / "s").read("pressure")
    with pytest.raises(SystemExit) as e:
        main(["validate", str(tmp_path / "s")])
    err = capsys.readouterr().err
    assert e.value.code == 1 and "frames.zarr/pressure" in err

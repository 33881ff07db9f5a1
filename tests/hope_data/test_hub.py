"""The Parquet export for the Hugging Face Hub (hope_data.hub, `hope-convert export-hub`): what
`datasets.load_dataset` makes of it (values, JPEG bytes, declared types, splits, the tracks table),
the unpacked store's card that refuses `load_dataset(STORE)` clearly, bounded reads, row groups,
checksums and the atomic replacement of an export. Everything offline, on a store of three tracks."""
from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from hope_data.errors import HopeError
from hope_data.hub import EXPORT_MANIFEST, export_defects, export_hub
from hope_data.schema import FRAME_FIELDS
from hope_data.store import open_store
from tests.hope_data.test_store import write_store

LENGTHS, SPLITS = [21, 17, 9], ["train", "test", "train"]


@pytest.fixture
def offline(monkeypatch, tmp_path):
    """`datasets` without the network, with its cache under tmp_path; returns a load_dataset that uses both."""
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_DATASETS_OFFLINE", "1")
    import datasets

    monkeypatch.setattr(datasets.config, "HF_HUB_OFFLINE", True)
    return lambda *args, **kw: datasets.load_dataset(*args, cache_dir=str(tmp_path / "hf"), **kw)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """(store, export folder, the tracks written): small row groups and files, so a split has several of each."""
    root = tmp_path_factory.mktemp("hub")
    tracks = write_store(root / "s", LENGTHS, SPLITS)
    record = export_hub(root / "s", root / "out", rows_per_group=4, max_file_mb=0.02, progress=False)
    return root / "s", root / "out", tracks, record


def _front_matter(path) -> dict:
    return yaml.safe_load(path.read_text(encoding="utf-8").split("---\n", 2)[1])


def _numpy_rows(ds):
    """Every column of a split as numpy (lists of fixed length become arrays), images as raw bytes or None."""
    import datasets

    raw = ds.cast_column("image", datasets.Image(decode=False))
    images = [None if im is None else im["bytes"] for im in raw["image"]]
    cols = raw.remove_columns("image").with_format("numpy")[:]
    return cols, images


def test_load_dataset_gives_every_frame_of_the_store_with_its_values_and_jpeg_bytes(exported, offline):
    store_path, out, tracks, _ = exported
    ds = offline(str(out))
    store = open_store(store_path)
    assert sorted(ds) == sorted(set(SPLITS))
    for split in ds:
        cols, images = _numpy_rows(ds[split])
        mine = [t for t in store.tracks if t.split == split]
        assert len(images) == sum(t.length for t in mine)
        # rows: the split's tracks in store order, each track's frames consecutive and in order
        want_track = np.concatenate([np.full(t.length, t.index) for t in mine])
        want_frame = np.concatenate([np.arange(t.length) for t in mine])
        np.testing.assert_array_equal(cols["track_index"], want_track)
        np.testing.assert_array_equal(cols["frame_index"], want_frame)
        np.testing.assert_array_equal(cols["store_frame"], np.concatenate([t.start + np.arange(t.length)
                                                                            for t in mine]))
        for row in range(len(images)):
            info = store.tracks[int(cols["track_index"][row])]
            k = int(cols["frame_index"][row])
            clip = store.clip(info.index, k, 1)
            written = tracks[info.index]  # what the writer was given: computed without the store
            for name, spec in FRAME_FIELDS.items():
                got = np.asarray(cols[name][row])
                assert got.shape == spec.tail_shape, name
                np.testing.assert_array_equal(got, clip[name][0].astype(got.dtype), err_msg=name)
                np.testing.assert_array_equal(got, written.frames[name][k].astype(got.dtype), err_msg=name)
            assert (images[row] or b"") == clip["images"][0] == written.images[k]
            assert (cols["track_id"][row], cols["sequence"][row], cols["split"][row], cols["side"][row],
                    cols["camera"][row]) == (written.track_id, written.sequence, written.split, written.side,
                                             written.camera)


def test_the_declared_column_types_are_what_load_dataset_gives(exported, offline):
    import datasets
    from datasets import Image, List, Value

    _, out, _, _ = exported
    ds = offline(str(out))["train"]
    f = ds.features
    assert f["pressure"] == List(Value("float32"), length=778)
    assert f["object_distance_mm"] == List(Value("float32"), length=778)  # float16 in the store, same values
    for mask in ("pressure_valid", "contact", "contact_valid"):
        assert f[mask] == List(Value("bool"), length=778)
    assert f["mano_hand_pose"] == List(Value("float32"), length=45)
    assert f["mano_global_orient"] == f["mano_transl"] == List(Value("float32"), length=3)
    assert f["mano_betas"] == List(Value("float32"), length=10)
    assert f["mano_valid"] == Value("bool")
    assert f["camera_K"] == List(List(Value("float32"), length=3), length=3)
    assert f["image"] == Image()
    assert f["timestamp_ns"] == f["source_frame"] == f["store_frame"] == Value("int64")
    assert f["track_index"] == f["frame_index"] == Value("int32")
    assert f["track_id"] == f["split"] == Value("string")
    # the card declares exactly these, and so does every file's own schema metadata
    info = {c["config_name"]: c for c in _front_matter(out / "README.md")["dataset_info"]}
    assert datasets.Features._from_yaml_list(info["default"]["features"]) == f
    parquet = offline("parquet", data_files={"train": [str(out / "data" / "train.parquet"),
                                                       str(out / "data" / "train-*.parquet")]})["train"]
    assert parquet.features == f and len(parquet) == len(ds)
    tracks = offline(str(out), "tracks")["train"]
    assert datasets.Features._from_yaml_list(info["tracks"]["features"]) == tracks.features
    assert tracks.features["start"] == tracks.features["length"] == Value("int64")


def test_a_missing_image_is_null_and_a_present_one_decodes(exported, offline):
    import cv2

    _, out, tracks, _ = exported
    ds = offline(str(out))["test"]  # track 1 alone: 17 frames, frames 3 and 10 written without an image
    assert [i for i, im in enumerate(ds["image"]) if im is None] == [3, 10]
    assert [k for k, b in enumerate(tracks[1].images) if not b] == [3, 10]
    want = cv2.cvtColor(cv2.imdecode(np.frombuffer(tracks[1].images[0], np.uint8), cv2.IMREAD_COLOR),
                        cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(np.asarray(ds[0]["image"]), want)  # a PIL image of the stored JPEG


def test_the_tracks_config_has_one_row_per_track(exported, offline):
    _, out, tracks, _ = exported
    ds = offline(str(out), "tracks")
    assert sorted(ds) == ["test", "train"]
    rows = [r for split in ds for r in ds[split]]
    assert sorted(r["track_index"] for r in rows) == [0, 1, 2]
    starts = np.cumsum([0, *LENGTHS[:-1]])
    for r in rows:
        t = tracks[r["track_index"]]
        assert (r["track_id"], r["sequence"], r["split"], r["side"], r["camera"]) == (
            t.track_id, t.sequence, t.split, t.side, t.camera)
        assert (r["start"], r["length"]) == (starts[r["track_index"]], LENGTHS[r["track_index"]])
        assert r["frames_with_image"] == sum(1 for b in t.images if b)
        assert r["frames_with_mano"] == int(t.frames["mano_valid"].sum())
        assert json.loads(r["source_meta"]) == t.meta


def test_files_row_groups_and_checksums(exported):
    import pyarrow.parquet as pq

    _, out, _, record = exported
    manifest = json.loads((out / EXPORT_MANIFEST).read_text())
    assert manifest["files"] == record["files"]
    on_disk = sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file() and p.name != EXPORT_MANIFEST)
    assert sorted(manifest["files"]) == on_disk
    for rel, want in manifest["files"].items():
        data = (out / rel).read_bytes()
        assert want == {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    train = manifest["splits"]["train"]
    assert train["files"][0] == "data/train.parquet" and len(train["files"]) > 1  # cut at --max-file-mb
    assert [f"data/train-{k:05d}.parquet" for k in range(1, len(train["files"]))] == train["files"][1:]
    groups = [pq.ParquetFile(out / f).metadata for f in train["files"]]
    sizes = [m.row_group(g).num_rows for m in groups for g in range(m.num_row_groups)]
    assert max(sizes) == 4 and sum(sizes) == train["frames"] == LENGTHS[0] + LENGTHS[2]
    assert (train["tracks"], train["frames_with_image"]) == (2, 18 + 8)
    assert export_defects(out) == []
    assert not [p for p in out.parent.iterdir() if ".staging-" in p.name or ".old-" in p.name]


def test_export_defects_names_a_changed_or_unlisted_file(exported, tmp_path):
    import shutil

    _, out, _, _ = exported
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    (copy / "data" / "test.parquet").write_bytes((copy / "data" / "test.parquet").read_bytes()[:-1] + b"x")
    (copy / "data" / "extra.parquet").write_bytes(b"PAR1")
    assert export_defects(copy) == [
        f"{copy / 'data' / 'test.parquet'}: sha256 differs from {EXPORT_MANIFEST} (changed since export)",
        f"{copy / 'data' / 'extra.parquet'}: not listed in {EXPORT_MANIFEST}"]


def test_reads_are_bounded_windows_of_a_track(tmp_path, monkeypatch):
    import hope_data.hub as hub
    from hope_data.store import Store

    write_store(tmp_path / "s", [40, 3])
    seen = []
    real = Store.clip

    def spy(self, track, start, length, fields=None, images=True):
        seen.append((track, start, length))
        return real(self, track, start, length, fields, images)

    monkeypatch.setattr(Store, "clip", spy)
    monkeypatch.setattr(hub, "READ_WINDOW", 16)
    export_hub(tmp_path / "s", tmp_path / "out", progress=False)
    assert seen == [(0, 0, 16), (0, 16, 16), (0, 32, 8), (1, 0, 3)]  # never a whole split, never > 16 frames


def _strip_configs(card: str) -> str:
    """The card as it was before the store's card declared configs (for the 'before' behaviour)."""
    _, front, body = card.split("---\n", 2)
    meta = {k: v for k, v in yaml.safe_load(front).items() if k not in ("configs", "dataset_info")}
    return "---\n" + yaml.safe_dump(meta, sort_keys=False) + "---\n" + body


@pytest.mark.attack("datasets.load_dataset on an unpacked store (zarr, which it cannot read)",
                    "stops with \"Unable to find '.../hub/data/<split>.parquet'\"; the card says to run "
                    "hope-convert export-hub; after it the same call gives typed frames")
def test_load_dataset_on_an_unpacked_store_says_what_to_do(tmp_path, offline):
    import datasets

    write_store(tmp_path / "s", LENGTHS, SPLITS)
    card = (tmp_path / "s" / "README.md").read_text()
    before = tmp_path / "before"
    import shutil

    shutil.copytree(tmp_path / "s", before)
    (before / "README.md").write_text(_strip_configs(card))
    old = offline(str(before))  # before: zarr.json files read as rows, silently
    assert "zarr_format" in next(iter(old.values())).column_names

    with pytest.raises(FileNotFoundError, match=r"Unable to find '.*/s/hub/data/test\.parquet'"):
        offline(str(tmp_path / "s"))
    assert "Run `hope-convert export-hub STORE` first" in card
    meta = _front_matter(tmp_path / "s" / "README.md")
    assert [c["config_name"] for c in meta["configs"]] == ["default", "tracks"]
    assert all(p.startswith("hub/") for c in meta["configs"] for f in c["data_files"] for p in f["path"])

    export_hub(tmp_path / "s", progress=False)  # default OUT: STORE/hub, where the store's card points
    ds = offline(str(tmp_path / "s"))
    assert sorted(ds) == ["test", "train"] and ds["train"].num_rows == LENGTHS[0] + LENGTHS[2]
    assert ds["test"].features["pressure"] == datasets.List(datasets.Value("float32"), length=778)
    assert offline(str(tmp_path / "s"), "tracks")["train"].num_rows == 2
    from hope_data.validate import validate_store

    assert validate_store(tmp_path / "s") == []  # the export inside the store does not make it invalid


@pytest.mark.attack("hope-convert export-hub onto an existing folder, or one that is no export, or into the "
                    "store's own data",
                    "refused without --overwrite; a folder without export.json or inside frames.zarr is never "
                    "replaced; a failed export leaves the previous one intact and no staging folder")
def test_export_refuses_to_overwrite_and_replaces_atomically(tmp_path, monkeypatch):
    import hope_data.hub as hub

    write_store(tmp_path / "s", [12, 5], ["train", "val"])
    out = tmp_path / "out"
    first = export_hub(tmp_path / "s", out, progress=False)
    with pytest.raises(HopeError, match="exists; pass --overwrite"):
        export_hub(tmp_path / "s", out, progress=False)
    (tmp_path / "other").mkdir()
    with pytest.raises(HopeError, match="is not an export"):
        export_hub(tmp_path / "s", tmp_path / "other", overwrite=True, progress=False)
    with pytest.raises(HopeError, match="inside the store's own data"):
        export_hub(tmp_path / "s", tmp_path / "s" / "frames.zarr" / "x", progress=False)

    def boom(*args, **kw):
        raise HopeError("disk full (simulated)")

    monkeypatch.setattr(hub, "_frame_table", boom)
    with pytest.raises(HopeError, match="simulated"):
        export_hub(tmp_path / "s", out, overwrite=True, progress=False)
    assert json.loads((out / EXPORT_MANIFEST).read_text())["files"] == first["files"] and export_defects(out) == []
    monkeypatch.undo()
    second = export_hub(tmp_path / "s", out, overwrite=True, progress=False)
    assert second["splits"]["val"]["frames"] == 5 and export_defects(out) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["other", "out", "s"]


def test_the_command_line(tmp_path, capsys):
    from converters.cli import app, main

    write_store(tmp_path / "s", [6, 4], ["train", "test"])
    runner = CliRunner()
    help_text = " ".join(runner.invoke(app, ["export-hub", "--help"], terminal_width=200).output.split())
    for words in ("load_dataset", "upload_folder", "--rows-per-group", "--max-file-mb", "--overwrite"):
        assert words in help_text
    result = runner.invoke(app, ["export-hub", str(tmp_path / "s"), str(tmp_path / "out")])
    assert result.exit_code == 0, result.output
    assert "train: 6 frames of 1 tracks in 1 file(s)" in result.output
    assert export_defects(tmp_path / "out") == []
    with pytest.raises(SystemExit) as exit_:
        main(["export-hub", str(tmp_path / "s"), str(tmp_path / "out")])
    assert exit_.value.code == 1
    assert capsys.readouterr().err.strip().splitlines() == [
        f"error: {tmp_path / 'out'}: exists; pass --overwrite to replace a previous export"]


def test_split_names_that_meet_on_the_hub_are_refused(tmp_path):
    write_store(tmp_path / "s", [4, 4], ["val-a", "val_a"])
    with pytest.raises(HopeError, match=r"splits 'val-a' and 'val_a' are both 'val_a' on the Hub"):
        export_hub(tmp_path / "s", tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists() and sorted(p.name for p in tmp_path.iterdir()) == ["s"]

"""EgoPressure's shards damaged one field at a time, on the known-pose sequence of test_egopressure.py written by
the synthetic raw writer and edited with pyarrow: each damage fails its own sequence with one line naming the
file and the field, while a clean sequence beside it still converts; and the bad-JPEG count beside its list."""
from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from converters.egopressure import reading, synth
from hope_data.store import open_store
from tests.converters.egopressure.test_egopressure import _convert, known_sequence


def _edit_column(path, name, change) -> None:
    """Rewrite column `name` of a written shard as change(its rows as Python values), keeping its type."""
    table = pq.read_table(path)
    field = table.schema.field(name)
    rows = change(table.column(name).to_pylist())
    table = table.set_column(table.schema.get_field_index(name), field, pa.array(rows, field.type))
    pq.write_table(table, path, row_group_size=synth.ROW_GROUP)


def _set_row(rows: list, index: int, value) -> list:
    return [value if i == index else r for i, r in enumerate(rows)]


def _bad_beside_good(tmp_path, mano_dir, damage, **kw):
    """(report, bad unit, bad folder): p_001's sequence damaged by damage(folder), p_002's left clean."""
    raw = tmp_path / "raw"
    good, _ = known_sequence(raw, mano_dir, participant="p_002", **kw)
    bad, _ = known_sequence(raw, mano_dir, **kw)
    damage(raw / "data" / bad)
    return _convert(raw, mano_dir, tmp_path / "out"), bad, good


def _assert_fails_alone(tmp_path, report, bad: str, good: str, message: str) -> None:
    assert report.failed == {bad: message}  # exactly this one line, for this sequence only
    assert "\n" not in message
    assert report.units_converted == 1 and report.tracks == 2  # the clean sequence's cam-d and cam-1
    assert {t.sequence for t in open_store(tmp_path / "out").tracks} == {good}


def _frames_from_0(folder):
    _edit_column(folder / "pressure.parquet", "frame", lambda f: [x - 1 for x in f])


def _frame_repeated(folder):
    _edit_column(folder / "pressure.parquet", "frame", lambda f: [1, 2, 2])


def _frame_without_annotation(folder):
    _edit_column(folder / "pressure.parquet", "frame", lambda f: [1, 2, 4])


@pytest.mark.attack("EgoPressure pressure.parquet numbered from 0, repeating a frame in a later batch, or holding "
                    "a frame the annotation shard has no row for", "that sequence fails with one line naming "
                    "pressure.parquet and field 'frame'; the clean sequence beside it converts")
@pytest.mark.parametrize("damage, why", [
    (_frames_from_0, "holds 0, expected frame numbers from 1"),
    (_frame_repeated, "repeats frame 2"),
    (_frame_without_annotation, "holds frame 4, which has no row in annotation.parquet")])
def test_pressure_frames_are_checked_like_the_other_shards(tmp_path, mano_dir, monkeypatch, damage, why):
    monkeypatch.setattr(reading, "BATCH_ROWS", 2)  # frames [1, 2] then [2]: the repeat is in another batch
    report, bad, good = _bad_beside_good(tmp_path, mano_dir, damage)
    path = tmp_path / "raw/data" / bad / "pressure.parquet"
    if damage is _frame_repeated:
        assert [b.column("frame").to_pylist() for b in reading.iter_batches(path, ("frame",))] == [[1, 2], [2]]
    _assert_fails_alone(tmp_path, report, bad, good, f"{path}: field 'frame' {why}")


@pytest.mark.attack("EgoPressure pressure.parquet with NaN texels in an annotated frame's pressure_map",
                    "that sequence fails: \"pressure.parquet: field 'pressure_map' is not finite at frame 2\"")
def test_nan_texels_are_refused(tmp_path, mano_dir):
    def nan_texels(folder):
        def change(maps):
            m = np.array(maps[1], np.float32).reshape(224, 224)
            m[60:160, 20:100] = np.nan  # on the palmar chart, where valid vertices sample it
            return _set_row(maps, 1, m.ravel().tolist())
        _edit_column(folder / "pressure.parquet", "pressure_map", change)

    report, bad, good = _bad_beside_good(tmp_path, mano_dir, nan_texels)
    path = tmp_path / "raw/data" / bad / "pressure.parquet"
    _assert_fails_alone(tmp_path, report, bad, good, f"{path}: field 'pressure_map' is not finite at frame 2")


@pytest.mark.attack("EgoPressure annotation.parquet with has_annotation null on an annotated frame",
                    "that sequence fails: \"annotation.parquet: field 'has_annotation' is null at frame 2\"")
def test_null_has_annotation_is_refused(tmp_path, mano_dir):
    report, bad, good = _bad_beside_good(tmp_path, mano_dir, lambda folder: _edit_column(
        folder / "annotation.parquet", "has_annotation", lambda flags: _set_row(flags, 1, None)))
    path = tmp_path / "raw/data" / bad / "annotation.parquet"
    _assert_fails_alone(tmp_path, report, bad, good, f"{path}: field 'has_annotation' is null at frame 2")


@pytest.mark.attack("EgoPressure pressure.parquet with one NaN force cell", "that sequence fails: "
                    "\"pressure.parquet: field 'force' is not finite at frame 3\" (not read as 'no sensel there')")
def test_non_finite_force_is_refused(tmp_path, mano_dir):
    def nan_cell(folder):
        def change(grids):
            g = np.array(grids[2], np.float32).reshape(105, 185)
            g[50, 90] = np.nan  # one cell inside the pressed patch
            return _set_row(grids, 2, g.ravel().tolist())
        _edit_column(folder / "pressure.parquet", "force", change)

    report, bad, good = _bad_beside_good(tmp_path, mano_dir, nan_cell)
    path = tmp_path / "raw/data" / bad / "pressure.parquet"
    _assert_fails_alone(tmp_path, report, bad, good, f"{path}: field 'force' is not finite at frame 3")


def _shift_frame_3(folder, metres: float):
    def change(rows):
        v = np.array(rows[2], np.float64).reshape(778, 3)
        v[:, 0] += metres  # along the pad: the hand stays above it, only the fit is off
        return _set_row(rows, 2, v.ravel().tolist())
    _edit_column(folder / "annotation.parquet", "vertices", change)


@pytest.mark.attack("EgoPressure: one frame of five whose released vertices lie 12 mm off the flat-hand MANO fit "
                    "(sequence mean 3 mm, under the 5 mm mean check)", "that sequence fails naming "
                    "annotation.parquet, field 'full_pose' and frame 3; a frame 8 mm off passes and is recorded")
def test_one_frame_far_from_the_fit_is_refused(tmp_path, mano_dir):
    raw = tmp_path / "raw"
    good, _ = known_sequence(raw, mano_dir, participant="p_002", num_frames=5)
    bad, _ = known_sequence(raw, mano_dir, num_frames=5)
    _shift_frame_3(raw / "data" / good, 0.008)
    _shift_frame_3(raw / "data" / bad, 0.012)
    report = _convert(raw, mano_dir, tmp_path / "out")
    path = raw / "data" / bad / "annotation.parquet"
    # the writer's vertices are the nominal mesh itself, so frame 3's offset is the shift: 12.0 mm
    _assert_fails_alone(tmp_path, report, bad, good, (
        f"{path}: field 'full_pose' posed flat-hand lies 12.0 mm from field 'vertices' at frame 3 (mean over the "
        "frame's 778 vertices; at most 10 mm in any frame, about 1 mm expected): a bad fit on that frame"))
    kept = open_store(tmp_path / "out").tracks[0].meta["labels"]["nominal_to_released_mm"]
    assert kept["max_frame"] == 3
    np.testing.assert_allclose([kept["mean"], kept["max_frame_mean"]], [8.0 / 4, 8.0], atol=1e-3)  # 4 annotated


def test_bad_jpegs_are_counted_beyond_the_listed_20(tmp_path, mano_dir):
    raw = tmp_path / "raw"
    unit, _ = known_sequence(raw, mano_dir, num_frames=24)  # cam-1 holds frames 1, 3..24
    _edit_column(raw / "data" / unit / "cam-1.color.parquet", "image",
                 lambda images: [images[0]] + [{**im, "bytes": b"not a jpeg"} for im in images[1:]])
    report = _convert(raw, mano_dir, tmp_path / "out")
    assert not report.failed
    meta = {t.camera: t.meta for t in open_store(tmp_path / "out").tracks}
    assert meta["cam-1"]["frames_dropped_bad_jpeg_count"] == 22 and len(meta["cam-1"]["frames_dropped_bad_jpeg"]) == 20
    assert list(meta["cam-1"]["frames_dropped_bad_jpeg"])[:2] == ["3", "4"]
    assert meta["cam-d"]["frames_dropped_bad_jpeg_count"] == 0
    assert report.manifest["egopressure"]["camera_frames_dropped_bad_jpeg"] == 22


@pytest.mark.attack("EgoPressure annotation.parquet written with page checksums, 256 bytes of a data page zeroed "
                    "(the footer intact)", "that sequence fails with one line naming annotation.parquet: the page's "
                    "CRC does not match; without checksums in the file the same damage is not detectable")
def test_a_damaged_page_with_a_checksum_is_refused(tmp_path, mano_dir):
    def damaged_page(folder):
        path = folder / "annotation.parquet"
        pq.write_table(pq.read_table(path), path, row_group_size=synth.ROW_GROUP, write_page_checksum=True,
                       compression="none")
        data = bytearray(path.read_bytes())
        start = data.index(np.asarray(pq.read_table(path).column("vertices").to_pylist()[2][0],
                                      np.float32).tobytes())  # frame 3's first vertex, inside a data page
        data[start : start + 256] = bytes(256)
        path.write_bytes(bytes(data))
        assert pq.ParquetFile(path).read().num_rows == 3  # read without verification: no error, changed values

    report, bad, good = _bad_beside_good(tmp_path, mano_dir, damaged_page)
    path = tmp_path / "raw/data" / bad / "annotation.parquet"
    message = report.failed[bad]
    assert message.startswith(f"{path}: field ") and "damaged" in message and "CRC" in message, message
    _assert_fails_alone(tmp_path, report, bad, good, message)

"""The OpenTouch fixture writer: real names, shapes, dtypes and polarity; taxel readings from the truth."""
from __future__ import annotations

import csv
import json

import h5py
import numpy as np
import pytest

from converters.opentouch import synth as writer
from converters.opentouch.synth import press_sequence as toy_sequence


@pytest.fixture(scope="module")
def written(tmp_path_factory, mano_dir):
    seqs = [toy_sequence(mano_dir, frames=10, seed=i, seq_id=f"s{i}") for i in range(4)]
    out = tmp_path_factory.mktemp("ot_raw")
    info = writer.write(out, seqs, mano_dir=mano_dir, left_hand=True, truncated_jpeg=True, empty_clip=True,
                        full_press_taxel=True)
    return out, seqs, info


def test_hdf5_names_shapes_dtypes(written):
    out, seqs, info = written
    with h5py.File(out / "data" / "fablab_ml_p1.hdf5") as f:
        assert sorted(f.keys()) == ["calibration", "data", "transform_slam_to_rgb"]
        rgb = f["calibration/rgb"]
        assert rgb["focal_length"].shape == () and rgb["focal_length"].dtype == np.float64
        assert rgb["principal_point"].dtype == np.int64 and rgb["principal_point"].shape == (2,)
        assert rgb["image_size"][()].tolist() == [160, 120]
        assert rgb["T_device_camera"].shape == (4, 4)
        g = f["data/demo_00"]
        assert g["right_pressure"].dtype == np.float32 and g["right_pressure"].shape == (10, 16, 16)
        assert g["right_hand_landmarks"].dtype == np.float64 and g["right_hand_landmarks"].shape == (10, 21, 3)
        assert g["timestamps"].dtype == np.int64
        assert np.all(np.diff(g["timestamps"][()]) == writer.STEP_NS)
        assert g["camera_poses"].shape == (10, 4, 4)
        assert g["labels"].dtype.names == ("low_light", "hand_out_of_frame")
        assert g["rgb_images_jpeg"].dtype == object and g["rgb_images_jpeg"].shape == (11,)  # one longer
        assert bytes(g["rgb_images_jpeg"][0][:2]) == b"\xff\xd8"
        raw = g["right_pressure"][()]
        assert np.all(raw == np.round(raw)) and raw.min() >= 0 and raw.max() <= 3072
        assert np.all(raw[:, ~writer.valid_cells().reshape(16, 16)] == 0)  # erased cells read 0
        # left glove: the same readings through the default wiring (the layout's key r-c at cell [r, c])
        left = g["left_pressure"][()]
        assert info["left_wiring"] == "identity" and np.array_equal(left, raw[: len(left)])
        assert sorted(f["data"].keys()) == ["demo_00", "demo_01", "demo_02"]  # demo_02: the empty clip
        assert f["data/demo_02/right_pressure"].shape == (0, 16, 16)
    with h5py.File(out / "data" / "office_ml_p1.hdf5") as f:
        assert sorted(f["data"].keys()) == ["demo_000", "demo_001"]


def test_opaque_jpeg_storage_reads_back(tmp_path, mano_dir):
    from converters.opentouch.convert import jpeg_bytes

    seq = toy_sequence(mano_dir, frames=4)
    writer.write(tmp_path, [seq], mano_dir=mano_dir, jpeg_storage="opaque", scenes=("fablab_ml_p1",))
    with h5py.File(tmp_path / "data" / "fablab_ml_p1.hdf5") as f:
        ds = f["data/demo_00/rgb_images_jpeg"]
        assert ds.dtype.kind == "V"
        first = ds[0]
        assert isinstance(first, np.void)
        data = jpeg_bytes(first, "x")
    import cv2

    assert cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR).shape == (120, 160, 3)


def test_layout_schema_and_mesh(written, mano_dir):
    from hope_data.geometry import PointMeshDistance
    from hope_data.mano import load_mano_arrays, palm_side

    out, _, info = written
    doc = json.loads(info["layout"].read_text())
    assert len(doc["positions"]) == 256 and len(doc["erasedNodes"]) == 92 and len(set(doc["erasedNodes"])) == 87
    valid = [k for k in doc["positions"] if k not in set(doc["erasedNodes"])]
    assert len(valid) == 169 and all(doc["positions"][k]["mano_vid"] for k in valid)
    assert all(not doc["positions"][k]["mano_vid"] for k in doc["erasedNodes"])
    sub = np.array([[float(x) for x in line.split()[1:]] for line in info["subdiv_mesh"].read_text().splitlines()
                    if line.startswith("v ")])
    arrays = load_mano_arrays(mano_dir, "right")
    dist = PointMeshDistance(arrays.v_template, arrays.faces).query(sub)[0]
    assert dist.max() < 1e-7  # on the template surface
    # a different order: the template's own vertices are present, but not at their MANO ids
    nearest = np.linalg.norm(sub[:, None] - arrays.v_template[None, :50], axis=2).argmin(0)
    assert not np.array_equal(nearest, np.arange(50))
    # every listed vertex is on the palmar side (all of its weight on palmar template vertices)
    palmar = palm_side(arrays).palmar
    listed = np.unique(np.concatenate([doc["positions"][k]["mano_vid"] for k in valid]))
    assert np.all((palmar[info["sub_src"][listed]] * info["sub_bary"][listed]).sum(1) > 0.99)


def test_left_glove_wirings(tmp_path, mano_dir):
    """anti-transpose: cell [r, c] of the left grid holds the right layout's key (15-c)-(15-r)."""
    info = writer.write(tmp_path, [toy_sequence(mano_dir, frames=3)], mano_dir=mano_dir, scenes=("fablab_ml_p1",),
                        left_hand=True, left_wiring="anti-transpose", mismatched_lengths=False)
    with h5py.File(tmp_path / "data" / "fablab_ml_p1.hdf5") as f:
        raw, left = f["data/demo_00/right_pressure"][()], f["data/demo_00/left_pressure"][()]
    for r, c in ((0, 0), (3, 7), (12, 5), (15, 2)):
        assert np.array_equal(left[:, r, c], raw[:, 15 - c, 15 - r])
    assert info["left_wiring"] == "anti-transpose"
    with pytest.raises(ValueError, match="left_wiring 'mirror'"):
        writer.write(tmp_path / "x", [toy_sequence(mano_dir, frames=3)], mano_dir=mano_dir, left_hand=True,
                     left_wiring="mirror")


def test_layout_at_the_real_density(written):
    """About the real file's 13,614 subdivided vertices and 38.1 listed ids per live taxel (22.7 on the
    finger rows, 49.5 on the palm rows)."""
    out, _, info = written
    n_sub = sum(1 for line in info["subdiv_mesh"].read_text().splitlines() if line.startswith("v "))
    assert 13_000 <= n_sub <= 14_200
    doc = json.loads(info["layout"].read_text())
    erased = set(doc["erasedNodes"])
    sizes = {k: len(v["mano_vid"]) for k, v in doc["positions"].items() if k not in erased}
    fingers = [n for k, n in sizes.items() if int(k.split("-")[0]) <= 8]
    palm = [n for k, n in sizes.items() if int(k.split("-")[0]) >= 9]
    assert (len(fingers), len(palm)) == (72, 97)  # the real footprint's row groups
    assert set(fingers) == {writer.TAXEL_LIST_SIZES[0]} and set(palm) == {writer.TAXEL_LIST_SIZES[1]}
    assert 36 <= np.mean(list(sizes.values())) <= 40


def test_taxel_readings_from_truth_brute_force(written):
    """raw = rest * (1 - clip(mean over listed subdivided vertices / p_max)), recomputed by loops."""
    out, seqs, info = written
    doc = json.loads(info["layout"].read_text())
    erased = set(doc["erasedNodes"])
    seq = seqs[1]  # office_ml_p1::demo_000
    raw = info["clips"]["office_ml_p1::demo_000"]["raw"]
    with h5py.File(out / "data" / "office_ml_p1.hdf5") as f:
        assert np.array_equal(f["data/demo_000/right_pressure"][()], raw)
    t = int(np.argmax(seq.pressure_kpa.sum(1)))
    for key, entry in doc["positions"].items():
        r, c = map(int, key.split("-"))
        if key in erased or key in info["dead_taxels"]:
            assert raw[t, r, c] == 0
            continue
        vals = []
        for s in entry["mano_vid"]:
            src, w = info["sub_src"][s], info["sub_bary"][s]
            vals.append(sum(w[i] * seq.pressure_kpa[t, src[i]] for i in range(3)))
        rest = info["clips"]["office_ml_p1::demo_000"]["rest"][t, r * 16 + c]
        assert abs(rest - (writer.LOW_REST if key == writer.LOW_REST_TAXEL else 3072.0)) <= 1
        expect = round(rest * (1 - min(max(np.mean(vals) / info["p_max_kpa"], 0), 1)))
        assert raw[t, r, c] == expect
    assert raw[t].min() < 3000  # the blob presses something


def test_csv_rows(written):
    out, _, info = written
    ann = out / "data" / "final_annotations"
    with open(ann / "fablab_ml_p1_merged.csv") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0].keys()) == writer.CSV_COLUMNS
    assert [r["clip_id"] for r in rows] == ["fablab_ml_p1::demo_00"]  # demo_01 is labelled via a merged row
    # the second scene's table: tab-separated, in a subfolder, keyed by scene_clip ("<scene>_<clip>")
    tsv = ann / "tsv" / "office_ml_p1_merged.tsv"
    assert info["annotations"]["office_ml_p1"] == {"path": tsv, "key_column": "scene_clip"}
    lines = tsv.read_text().splitlines()
    assert lines[0].split("\t") == ["scene_clip"] + writer.CSV_COLUMNS[1:]
    assert [ln.split("\t")[0] for ln in lines[1:]] == ["office_ml_p1_demo_000"]  # demo_001 unlabelled
    assert "," in lines[1] and len(lines[1].split("\t")) == len(writer.CSV_COLUMNS)  # commas stay inside fields
    assert sorted(p.name for p in ann.glob("*merged_by_ts*")) == ["fablab_ml_p1_p3_p4_merged_by_ts_merged.csv"]
    with open(ann / "fablab_ml_p1_p3_p4_merged_by_ts_merged.csv") as f:
        (row,) = list(csv.DictReader(f))
    with h5py.File(out / "data" / "fablab_ml_p1.hdf5") as f:
        ts = f["data/demo_01/timestamps"][()]
    assert ts[0] < int(row["ts_start"]) < int(row["ts_end"]) < ts[-1]


def test_dead_full_press_and_drifting_taxels(written):
    """Dead taxels read 0 in every clip of every scene; the full-press taxel reads 0 through the first
    clip only; the low-rest taxel jitters by one count around 2900 (noise, not a stuck reading)."""
    out, _, info = written
    cells = lambda key: tuple(map(int, key.split("-")))  # noqa: E731
    with h5py.File(out / "data" / "fablab_ml_p1.hdf5") as f:
        first = f["data/demo_00/right_pressure"][()]
        second = f["data/demo_01/right_pressure"][()]
    for key in info["dead_taxels"]:
        for clip in info["clips"].values():
            assert np.all(clip["raw"][(slice(None), *cells(key))] == 0)
    press = info["full_press"]
    assert press["clip"] == "fablab_ml_p1::demo_00" and press["taxel"] not in info["dead_taxels"]
    assert np.all(first[(slice(None), *cells(press["taxel"]))] == 0)
    assert np.any(second[(slice(None), *cells(press["taxel"]))] > 0)
    low = np.concatenate([c["raw"][(slice(None), *cells(writer.LOW_REST_TAXEL))] for c in info["clips"].values()])
    assert low.max() <= 2901 and np.ptp(low) > 0


def test_every_world_sequence_keeps_its_rendered_frames(tmp_path, mano_dir):
    """A scene file holds one head-camera calibration: release_constraints gives each sequence its
    scene's field of view, so every clip stores the frames the world rendered (before, clips other than
    a scene's first were drawn with their own field of view and written as grey frames with dots)."""
    from hope_data import mesh_rasterizer as raster
    from converters.synth_datasets import make_sequences

    seqs = make_sequences("opentouch", 4, 3, seed=5, mano_dir=mano_dir, width=64, height=48)
    info = writer.write(tmp_path, seqs, mano_dir=mano_dir, nan_landmark_frames=False)
    for scene, fov in zip(writer.SCENES, writer.SCENE_FOVS_DEG):
        with h5py.File(tmp_path / "data" / f"{scene}.hdf5") as f:
            focal = float(f["calibration/rgb/focal_length"][()])
            assert focal == pytest.approx(raster.intrinsics(64, 48, fov)[0, 0])
            for clip in info["scenes"][scene]:
                seq = next(s for s in seqs if s.sequence_id == info["clips"][f"{scene}::{clip}"]["sequence_id"])
                stored = [bytes(b) for b in f[f"data/{clip}/rgb_images_jpeg"][()]]
                rendered = [bytes(b) for b in seq.cameras[0].images]
                assert len(rendered) == 3 and stored[:3] == rendered  # the first clip has one JPEG too many
    assert sum(len(v) for v in info["scenes"].values()) == 4


def test_rendered_frames_of_another_camera_are_refused(tmp_path, mano_dir):
    from hope_data.errors import HopeError
    from hope_data.synth.world import make_sequence

    seqs = [make_sequence("box", "fingertip_press", 3, seed=i, mano_dir=mano_dir, width=64, height=48,
                          camera_style="ego", camera_fovs=(fov,), sequence_id=f"fov{fov}")
            for i, fov in enumerate((60.0, 75.0))]
    with pytest.raises(HopeError, match=r"sequence fov75\.0: field 'camera_K'.*differs from its scene's calibration"):
        writer.write(tmp_path, seqs, mano_dir=mano_dir, scenes=("fablab_ml_p1",))

"""The EgoPressure fixture writer produces the released layout with the real quirks and conventions."""
from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from converters.egopressure import synth as writer
from converters.egopressure.release import KPA_PER_COUNT


@pytest.fixture(scope="module")
def written(tmp_path_factory, mano_dir):
    from hope_data.synth.world import make_sequence

    seq = make_sequence("pad", "palm_press", 12, 4, mano_dir, num_cameras=3, camera_style="ego+orbit", render=False,
                        left_model="as-released")
    root = tmp_path_factory.mktemp("ego_w")
    return seq, root, writer.write(root, [seq], mano_dir=mano_dir, participants=["p_003"])


def test_layout_columns_and_quirks(written):
    seq, root, records = written
    unit = records[0]["unit"]
    assert unit == "p_003/p_003_press_palm_low_x5_right" or unit.endswith("_left")
    seq_dir = root / "data" / unit
    assert sorted(p.name for p in seq_dir.iterdir()) == [
        "annotation.parquet", "cam-1.color.parquet", "cam-2.color.parquet", "cam-d.color.parquet", "pressure.parquet"]
    anno = pq.read_table(seq_dir / "annotation.parquet")
    assert {"frame", "has_annotation", "hand_side", "vertices", "joint_position", "betas", "full_pose", "transl",
            "normals", "displacement", "visible_vertices", "ego_R", "ego_T"} == set(anno.column_names)
    assert anno.column("frame").to_pylist() == list(range(1, 13))  # frames from 1
    assert anno.column("has_annotation").to_pylist()[0] is False
    assert anno.column("full_pose").to_pylist()[0] is None and anno.column("ego_R").to_pylist()[0] is not None
    assert len(anno.column("vertices").to_pylist()[1]) == 778 * 3
    assert pq.ParquetFile(seq_dir / "annotation.parquet").num_row_groups > 0
    ego = pq.read_table(seq_dir / "cam-d.color.parquet")
    static = pq.read_table(seq_dir / "cam-1.color.parquet")
    assert ego.column("frame").to_pylist() == list(range(1, 13))  # the ego stream is complete
    assert 0 < static.num_rows < 12  # a static camera dropped frames
    assert pa.types.is_struct(ego.schema.field("image").type)
    assert ego.column("image").combine_chunks().field("bytes")[0].as_py()[:2] == b"\xff\xd8"
    pressure = pq.read_table(seq_dir / "pressure.parquet")
    assert pressure.column("pressure_map").to_pylist()[0] is None
    assert pressure.column("force").to_pylist()[0] is not None


def test_config_units_and_mano_convention(written, mano_dir):
    from hope_data.mano import get_layer, mano_vertices

    seq, root, records = written
    unit = records[0]["unit"]
    config = json.loads((root / "configs" / f"{unit}.json").read_text())
    calib = config["camera_calibrations"]
    assert set(calib) == {"0", "1", "2"} and "ModelViewMatrix" not in calib["0"]
    to_ego = writer.PAD_TO_EGO @ np.linalg.inv(seq.pad_to_world)
    mvm = np.asarray(calib["1"]["ModelViewMatrix"])
    w2c = np.asarray(seq.cameras[1].world_to_cam) @ np.linalg.inv(to_ego)
    np.testing.assert_allclose(mvm[:3, 3], w2c[:3, 3] * 1000)  # millimetres
    anno = pq.read_table(root / "data" / unit / "annotation.parquet").to_pylist()
    row = anno[5]
    verts = np.reshape(row["vertices"], (778, 3))
    assert np.median(verts[:, 2]) < 0  # +z down through the pad: the hand is at negative z
    pose = np.asarray(row["full_pose"], np.float64)
    nominal = mano_vertices(get_layer(mano_dir, seq.hand.side, left_model="as-released"), pose[None, :3],
                            pose[None, 3:], np.asarray(row["betas"]), np.asarray(row["transl"])[None])[0]
    refined = nominal + np.asarray(row["displacement"])[:, None] * np.reshape(row["normals"], (778, 3))
    np.testing.assert_allclose(verts, refined, atol=2e-5)  # flat-hand pose + displacement along the normals
    world = seq.hand.vertices[5] @ to_ego[:3, :3].T + to_ego[:3, 3]
    np.testing.assert_allclose(verts, world, atol=writer.DISPLACEMENT_M + 1e-5)


def test_force_sits_under_the_pressed_vertices(written):
    from converters.egopressure.labels import pad_projection_kpa

    seq, root, records = written
    unit = records[0]["unit"]
    pressure = pq.read_table(root / "data" / unit / "pressure.parquet").to_pylist()
    to_ego = writer.PAD_TO_EGO @ np.linalg.inv(seq.pad_to_world)
    f = int(np.argmax(seq.pressure_kpa.max(1)))
    force = np.reshape(pressure[f]["force"], (1, 105, 185))
    verts = seq.hand.vertices[f] @ to_ego[:3, :3].T + to_ego[:3, 3]
    pad = pad_projection_kpa(verts[None], force)[0]
    loaded = seq.pressure_kpa[f] > 2.0
    assert loaded.any() and np.nanmean(pad[loaded]) > 0.5 * seq.pressure_kpa[f][loaded].mean()
    # the UV map: normalised, its range's maximum in counts
    rng = pressure[f]["pressure_map_range"]
    assert max(pressure[f]["pressure_map"]) == pytest.approx(1.0) and rng[0] == 0
    assert rng[1] * KPA_PER_COUNT == pytest.approx(seq.pressure_kpa[f].max(), rel=0.05)


def test_uv_file_is_the_obj_format_with_a_seam(written, mano_dir):
    from converters.egopressure.uv import check_faces, read_mano_uv
    from hope_data.mano import load_mano_arrays

    _, root, _ = written
    for side in ("right", "left"):
        path = root / "mano_uv" / f"MANO_UV_{side}.obj"
        text = path.read_text().splitlines()
        assert sum(line.startswith("v ") for line in text) == 778
        assert all("/" in c for line in text if line.startswith("f ") for c in line.split()[1:])
        uv = read_mano_uv(path)
        check_faces(uv, load_mano_arrays(mano_dir, side, "as-released").faces, "MANO")
        assert uv.seam_vertices > 0 and len(uv.vt) > 778

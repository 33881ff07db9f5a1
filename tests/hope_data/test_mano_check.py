"""`hope-convert check-mano`: what a MANO folder gives, and refusals of implausible files."""
from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from hope_data import mano
from converters.cli import app
from hope_data.standin import mano_pickle_bytes, standin_arrays


def write_models(d, right, left):
    d.mkdir(parents=True, exist_ok=True)
    (d / "MANO_RIGHT.pkl").write_bytes(mano_pickle_bytes(right))
    (d / "MANO_LEFT.pkl").write_bytes(mano_pickle_bytes(left))
    return d


def run(*args, env=None):
    return CliRunner().invoke(app, ["check-mano", *map(str, args)], env=env or {})


def test_reports_what_the_toolkit_reads(mano_dir):
    res = run(mano_dir)
    assert res.exit_code == 0, res.output
    out = res.output
    for side in ("right", "left"):
        palm = mano.palm_side(mano.load_mano_arrays(mano_dir, side))
        assert f"palmar vertices {palm.palmar_count} / 778" in out
    assert out.count("vertices 778, faces 1538, joints 16 (kinematic tree MANO's)") == 2
    assert "GENERATED STAND-IN, NOT MANO" in out
    assert "shapedirs chumpy Select, J_regressor csc_matrix, f ndarray uint32" in out
    assert "scipy.sparse.csc.csc_matrix" in out and "kintree root stored as 4294967295" in out
    assert "left mirrors right in x: largest gap 0.000 mm; same triangles: True" in out
    assert "equals the right's (the released-file bug, smplx issue 48): yes" in out
    assert out.rstrip().endswith("verdict: plausible")


def test_folder_from_the_environment(mano_dir):
    res = run(env={"HOPE_MANO_DIR": str(mano_dir)})
    assert res.exit_code == 0 and "verdict: plausible" in res.output


def test_template_in_millimetres_is_implausible(tmp_path):
    right, left = standin_arrays()
    for model in (right, left):
        model["v_template"] = model["v_template"] * 1000
    res = run(write_models(tmp_path / "mm", right, left))
    assert res.exit_code == 1
    assert "MANO_RIGHT.pkl: key 'v_template': wrist to middle fingertip is 173" in res.output
    assert "verdict: 2 problem(s)" in res.output


def test_swapped_finger_joints_contradict_the_fingertips(tmp_path):
    right, left = standin_arrays()
    for model in (right, left):  # index and little MCP rows exchanged: the joint rule flips, the tips do not
        j = np.array(model["J_regressor"])
        j[[mano.INDEX_MCP, mano.PINKY_MCP]] = j[[mano.PINKY_MCP, mano.INDEX_MCP]]
        model["J_regressor"] = j
    res = run(write_models(tmp_path / "swap", right, left))
    assert res.exit_code == 1
    assert "the palm normal from the MCP joints and from the fingertip vertices disagree (cos -1.00)" in res.output


def test_left_file_that_is_not_the_mirror(tmp_path):
    right, _ = standin_arrays()
    res = run(write_models(tmp_path / "two_rights", right, dict(right)))
    assert res.exit_code == 1
    assert "MANO_LEFT.pkl: the left template is not the right one mirrored in x" in res.output


def test_already_fixed_left_file_is_said(tmp_path):
    right, left = standin_arrays()
    left = dict(left, shapedirs20=left["shapedirs20"] * np.array([-1.0, 1.0, 1.0])[None, :, None])
    res = run(write_models(tmp_path / "fixed", right, left))
    assert res.exit_code == 0 and "no: the file is already fixed" in res.output


@pytest.mark.parametrize("args, message", [
    ((), "--mano-dir: no MANO directory given"),
    (("/no/such/folder",), "/no/such/folder: MANO directory does not exist"),
    (("--mano", "x"), "No such option: --mano"),
])
def test_usage_errors(args, message, capsys, monkeypatch):
    from converters.cli import main

    monkeypatch.delenv("HOPE_MANO_DIR", raising=False)
    with pytest.raises(SystemExit) as exc:
        main(["check-mano", *args])
    err = capsys.readouterr().err
    assert exc.value.code != 0 and message in err and "Traceback" not in err

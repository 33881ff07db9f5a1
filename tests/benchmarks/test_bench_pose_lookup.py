"""benchmarks/bench_pose_lookup.py: the nearest-training-pose contact lookup that docs/training.md cites."""
import importlib.util
from pathlib import Path

import numpy as np
import pytest


def _bench():
    path = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_pose_lookup.py"
    spec = importlib.util.spec_from_file_location("bench_pose_lookup", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _frames(x, contact, left, sequence, valid=None):
    contact = np.array(contact, bool)
    return {"x": np.array(x, np.float32), "contact": contact,
            "valid": np.ones_like(contact) if valid is None else np.array(valid, bool),
            "left": np.array(left, bool), "sequence": np.array(sequence)}


# three training frames of a two-vertex hand (6 coordinates each); frame 2 is a left hand
TRAIN = _frames(x=[[0.1, 0, 0, 0, 0.1, 0], [0.5, 0, 0, 0, 0.5, 0], [-0.3, 0, 0, 0, 0.3, 0]],
                contact=[[1, 0], [0, 1], [1, 1]], left=[False, False, True], sequence=["a", "b", "c"])


def test_the_nearest_pose_gives_its_labels_and_a_left_hand_is_matched_as_a_mirror():
    bench = _bench()
    # query 0 is nearest to training frame 0 (labels [1, 0]); query 1, a right hand at (0.3, 0, 0),
    # (0, 0.3, 0), is nearest to the left frame 2 mirrored in x (labels [1, 1])
    query = _frames(x=[[0.12, 0, 0, 0, 0.1, 0], [0.3, 0, 0, 0, 0.3, 0]], contact=[[1, 1], [0, 1]],
                    left=[False, False], sequence=["q", "q"])
    tp, fp, fn = bench.lookup_counts(TRAIN, query)
    # query 0: predicted [1, 0] against [1, 1]: tp 1, fn 1; query 1: [1, 1] against [0, 1]: tp 1, fp 1
    assert (tp, fp, fn) == (2, 1, 1)
    assert bench.f1((tp, fp, fn)) == pytest.approx(2 * 2 / (2 * 2 + 1 + 1))


def test_leaving_the_query_sequence_out_takes_the_next_nearest_and_unlabelled_vertices_do_not_count():
    bench = _bench()
    query = _frames(x=[[0.1, 0, 0, 0, 0.1, 0]], contact=[[1, 0]], left=[False], sequence=["a"], valid=[[1, 0]])
    assert tuple(bench.lookup_counts(TRAIN, query)) == (1, 0, 0)  # its own frame: a perfect copy
    # without sequence "a", the nearest is frame 2 (mirrored: distance 0.08) rather than frame 1 (0.32);
    # its labels [1, 1] are scored on the one labelled vertex only
    assert tuple(bench.lookup_counts(TRAIN, query, leave_sequence_out=True)) == (1, 0, 0)
    query["contact"][0] = [0, 0]
    assert tuple(bench.lookup_counts(TRAIN, query, leave_sequence_out=True)) == (0, 1, 0)


def test_the_nearest_pose_of_another_sequence_gives_its_labels():
    bench = _bench()
    train = _frames(x=[[0.0, 0, 0], [1.0, 0, 0], [0.1, 0, 0]], contact=[[1], [0], [0]], left=[False] * 3,
                    sequence=[0, 1, 2])
    query = _frames(x=[[0.04, 0, 0], [0.5, 0, 0]], contact=[[0], [0]], left=[False] * 2, sequence=[0, 5],
                    valid=[[1], [0]])
    labels, found = bench.nearest_pose_labels(train, query)
    assert labels[0, 0] and list(found) == [True, False]  # frame 0, 0.04 away; query 1 has no label
    labels, found = bench.nearest_pose_labels(train, query, leave_sequence_out=True)
    assert not labels[0, 0] and found[0]  # frame 2 (0.06 away): frame 0 is the query's own sequence

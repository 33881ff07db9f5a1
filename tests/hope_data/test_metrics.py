"""Each metric against small examples computed by hand (values in the comments)."""
import math

import numpy as np
import pytest

from hope_data.metrics import ContactPressureMetrics, PadMapIoU, haco_sample_prf, precision_recall_f1


def _example():
    # 4 frames x 4 vertices. Frame 3 has no contact label at all: the pooled and frame-level scores
    # never see it; HACO's per-sample mean counts it as a sample scoring 0.
    gt = np.array([[1, 1, 0, 0], [0, 0, 0, 0], [1, 0, 0, 0], [1, 1, 1, 1]], bool)
    prob = np.array([[0.9, 0.2, 0.7, 0.1], [0.1, 0.1, 0.1, 0.1], [0.4, 0.3, 0.2, 0.1], [0.9] * 4])
    cvalid = np.ones((4, 4), bool)
    cvalid[3] = False
    return gt, prob, cvalid


def test_contact_scores_hand_computed():
    gt, prob, cvalid = _example()
    m = ContactPressureMetrics()
    zeros = np.zeros((4, 4))
    m.update(prob, zeros, gt, cvalid, zeros, np.zeros((4, 4), bool))
    r = m.compute()
    # vertices: tp = 1 (f0 v0), fp = 1 (f0 v2), fn = 2 (f0 v1, f2 v0)
    assert r["vertex_precision"] == pytest.approx(0.5)
    assert r["vertex_recall"] == pytest.approx(1 / 3)
    assert r["vertex_f1"] == pytest.approx(0.4)
    # frames: f0 tp, f1 tn, f2 fn
    assert (r["frame_precision"], r["frame_recall"]) == (1.0, 0.5)
    assert r["frame_f1"] == pytest.approx(2 / 3)
    # HACO per sample: f0 (0.5, 0.5, 0.5); f1 undefined -> (0, 0, 0); f2 (0 [undef], 0, 0); f3 unlabelled -> 0
    assert (r["contact_samples"], r["contact_frames_labelled"]) == (4, 3)
    for key in ("haco_precision", "haco_recall", "haco_f1"):
        assert r[key] == pytest.approx(0.5 / 4)


def test_haco_mean_runs_over_the_given_samples_only():
    gt, prob, cvalid = _example()
    m = ContactPressureMetrics()
    zeros = np.zeros((4, 4))
    # frame 0 is the overlap of a shifted tail window (not a sample); frames 1-3 are
    m.update(prob, zeros, gt, cvalid, zeros, np.zeros((4, 4), bool), samples=np.array([False, True, True, True]))
    r = m.compute()
    assert r["contact_samples"] == 3 and r["haco_f1"] == 0.0  # f1, f2, f3 all score 0


def test_threshold_is_inclusive_and_masks_apply():
    m = ContactPressureMetrics(threshold=0.5)
    gt = np.array([[1, 0]], bool)
    m.update(np.array([[0.5, 0.9]]), np.zeros((1, 2)), gt, np.array([[True, False]]), np.zeros((1, 2)), np.zeros((1, 2), bool))
    r = m.compute()
    assert (r["vertex_precision"], r["vertex_recall"], r["haco_f1"]) == (1.0, 1.0, 1.0)


def test_all_positive_and_empty_edge_cases():
    ones = np.ones((3, 5), bool)
    m = ContactPressureMetrics()
    m.update(np.ones((3, 5)), np.zeros((3, 5)), ones, ones, np.zeros((3, 5)), ~ones)
    r = m.compute()
    for k in ("frame", "vertex", "haco"):
        assert (r[f"{k}_precision"], r[f"{k}_recall"], r[f"{k}_f1"]) == (1.0, 1.0, 1.0)
    # no pressure label: nothing to measure is None (n/a), never a plausible 0; the count says 0
    assert r["pressure_vertices_all"] == 0
    assert all(r[f"{e}_{s}"] is None for e in ("mae", "rmse") for s in ("all", "contact", "non_contact"))

    empty = ContactPressureMetrics()
    empty.update(np.ones((2, 5)), np.ones((2, 5)), ones[:2], ~ones[:2], np.zeros((2, 5)), ~ones[:2])
    r = empty.compute()
    assert r["contact_samples"] == 2 and r["contact_frames_labelled"] == 0  # two samples, nothing labelled
    assert all(r[k] is None for k in r if k.endswith(("precision", "recall", "f1")))
    # HACO's rule for one sample without any GT contact and nothing predicted: all three count 0
    assert haco_sample_prf(np.zeros((1, 4), bool), np.zeros((1, 4), bool), np.ones((1, 4), bool)).tolist() == [[0, 0, 0]]
    assert precision_recall_f1(0, 0, 0) == {"precision": None, "recall": None, "f1": None}


def test_na_only_where_there_is_nothing_to_measure():
    """precision n/a without a predicted contact, recall and F1 n/a without a labelled one; a total miss
    of labelled contact is F1 0, false alarms on a contact-free split are precision 0."""
    # tp, fp, fn by hand: nothing predicted, 4 labelled -> P n/a, R 0, F1 0
    assert precision_recall_f1(0, 0, 4) == {"precision": None, "recall": 0.0, "f1": 0.0}
    # 3 false alarms, nothing labelled -> P 0, R n/a, F1 n/a
    assert precision_recall_f1(0, 3, 0) == {"precision": 0.0, "recall": None, "f1": None}
    # tp 2, fp 2, fn 6 -> P 1/2, R 1/4, F1 = 2 * 2 / (2 * 2 + 2 + 6) = 1/3
    r = precision_recall_f1(2, 2, 6)
    assert (r["precision"], r["recall"]) == (0.5, 0.25) and r["f1"] == pytest.approx(1 / 3)

    # a split without contact: every frame labelled, no vertex in contact, pressure labelled (all 0)
    contact = np.zeros((3, 4), bool)
    valid = np.ones((3, 4), bool)
    prob = np.zeros((3, 4))
    prob[1, 2] = 0.8  # one false alarm
    pressure_pred = np.full((3, 4), 0.5)
    m = ContactPressureMetrics()
    m.update(prob, pressure_pred, contact, valid, np.zeros((3, 4)), valid)
    r = m.compute()
    assert (r["vertex_precision"], r["vertex_recall"], r["vertex_f1"]) == (0.0, None, None)
    assert (r["frame_precision"], r["frame_recall"], r["frame_f1"]) == (0.0, None, None)
    assert (r["haco_precision"], r["haco_recall"], r["haco_f1"]) == (None, None, None)
    # pressure: all 12 vertices are non-contact, each off by 0.5; no contact vertex -> mae_contact n/a
    assert (r["mae_all"], r["mae_non_contact"], r["rmse_all"]) == (0.5, 0.5, 0.5)
    assert (r["mae_contact"], r["rmse_contact"], r["pressure_vertices_contact"]) == (None, None, 0)


def test_pressure_errors_split_by_contact():
    gt_p = np.array([[2.0, 1.0, 0.0, 7.0]])
    pred_p = np.array([[1.0, 1.0, 0.5, 0.0]])
    contact = np.array([[1, 1, 0, 1]], bool)
    pvalid = np.array([[1, 1, 1, 0]], bool)  # vertex 3 has no pressure label: its error of 7 must not count
    m = ContactPressureMetrics()
    m.update(np.zeros((1, 4)), pred_p, contact, pvalid, gt_p, pvalid)
    r = m.compute()
    assert r["mae_all"] == pytest.approx(0.5)  # |-1| + 0 + 0.5 over 3
    assert r["rmse_all"] == pytest.approx(math.sqrt(1.25 / 3))
    assert (r["mae_contact"], r["rmse_contact"]) == (pytest.approx(0.5), pytest.approx(math.sqrt(0.5)))
    assert (r["mae_non_contact"], r["rmse_non_contact"]) == (pytest.approx(0.5), pytest.approx(0.5))
    assert (r["pressure_vertices_contact"], r["pressure_vertices_non_contact"]) == (2, 1)


def test_streaming_equals_one_shot():
    rng = np.random.default_rng(0)
    args = [rng.random((6, 9)), rng.random((6, 9)), rng.random((6, 9)) > 0.6, rng.random((6, 9)) > 0.2,
            rng.random((6, 9)), rng.random((6, 9)) > 0.3]
    whole, parts = ContactPressureMetrics(), ContactPressureMetrics()
    whole.update(*args)
    parts.update(*[a[:2] for a in args])
    parts.update(*[a[2:] for a in args])
    assert whole.compute() == pytest.approx(parts.compute())


def test_pad_iou_pooled_not_averaged():
    m = PadMapIoU()
    # map 1: pred > 1 at (0,1),(1,0); gt > 1 at (0,0),(0,1) (1.0 is not > 1): inter 1, union 3
    m.update(np.array([[0.0, 2.0], [3.0, 0.5]]), np.array([[1.5, 2.0], [0.0, 1.0]]))
    r = m.compute()
    assert r["pad_contact_iou"] == pytest.approx(1 / 3)
    assert r["pad_volumetric_iou"] == pytest.approx(2.5 / 7.5)  # sum min / sum max
    # map 2 identical maps: pooled -> (1+1)/(3+1) and (2.5+5)/(7.5+5), not the mean of per-map IoUs
    m.update(np.array([[5.0, 0.0], [0.0, 0.0]]), np.array([[5.0, 0.0], [0.0, 0.0]]))
    r = m.compute()
    assert r["pad_contact_iou"] == pytest.approx(0.5)
    assert r["pad_volumetric_iou"] == pytest.approx(0.6)
    assert r["pad_maps"] == 2
    empty = PadMapIoU()
    empty.update(np.zeros((2, 3, 3)), np.zeros((2, 3, 3)))
    # nothing pressed on either side: PV's 0/0 is n/a, never a plausible 0 or 1
    assert empty.compute() == {"pad_contact_iou": None, "pad_volumetric_iou": None, "pad_maps": 2}

"""PadMapIoU: PressureVision's evaluator, pooled, with its strict 1 kPa rule and its 0 / 0 case."""
from __future__ import annotations

import numpy as np
import pytest

from hope_data.metrics import PadMapIoU, pad_map_terms


def test_pooled_terms_by_hand():
    # map 1: pred > 1 at (0,1),(1,0); gt > 1 at (0,0),(0,1) (1.0 is not > 1): inter 1, union 3; min 2.5, max 7.5
    pred1, gt1 = np.array([[0.0, 2.0], [3.0, 0.5]]), np.array([[1.5, 2.0], [0.0, 1.0]])
    # map 2: identical -> inter 1, union 1, min 5, max 5
    pred2, gt2 = np.array([[5.0, 0.0], [0.0, 0.0]]), np.array([[5.0, 0.0], [0.0, 0.0]])
    np.testing.assert_array_equal(pad_map_terms(np.stack([pred1, pred2]), np.stack([gt1, gt2])),
                                  [[1, 3, 2.5, 7.5], [1, 1, 5, 5]])
    m = PadMapIoU()
    m.update(pred1, gt1)
    m.update(pred2[None], gt2[None])
    r = m.compute()
    assert r["pad_contact_iou"] == pytest.approx(2 / 4) and r["pad_volumetric_iou"] == pytest.approx(7.5 / 12.5)
    assert r["pad_maps"] == 2
    # the same sums pooled from elsewhere give the same result
    other = PadMapIoU()
    other.add_terms([2, 4, 7.5, 12.5], 2)
    assert other.compute() == r


def test_empty_maps_add_nothing_and_nothing_at_all_is_undefined():
    m = PadMapIoU()
    m.update(np.zeros((3, 4, 4)), np.zeros((3, 4, 4)))  # PV: 0 / 0 is NaN, not a score
    assert m.compute() == {"pad_contact_iou": None, "pad_volumetric_iou": None, "pad_maps": 3}
    m.update(np.full((4, 4), 2.0), np.full((4, 4), 2.0))
    assert m.compute() == {"pad_contact_iou": 1.0, "pad_volumetric_iou": 1.0, "pad_maps": 4}  # empties add nothing
    below = PadMapIoU()
    below.update(np.full((2, 2), 0.5), np.full((2, 2), 1.0))  # pressure, but none above 1 kPa
    assert below.compute()["pad_contact_iou"] is None and below.compute()["pad_volumetric_iou"] == 0.5
    with pytest.raises(ValueError, match="differ in shape"):
        m.update(np.zeros((2, 2)), np.zeros((2, 3)))

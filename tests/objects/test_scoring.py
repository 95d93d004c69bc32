"""Instance matching and scores on hand-made boxes."""

from __future__ import annotations

import numpy as np
import pytest

from sgtool.objects.boxes import aabb_of, obb_of
from sgtool.objects.schema import ObjectInstance
from sgtool.objects.scoring import match, score_objects


def _obj(i: int, cls: int, lo, hi) -> ObjectInstance:
    pts = np.array([lo, hi], dtype=np.float64)
    return ObjectInstance(i, cls, f"c{cls}", pts.mean(0), aabb_of(pts), obb_of(pts))


def test_match_is_same_class_one_to_one_by_iou():
    gt = [_obj(0, 1, (0, 0, 0), (1, 1, 1)), _obj(1, 1, (3, 0, 0), (4, 1, 1))]
    pred = [
        _obj(0, 1, (0.1, 0, 0), (1.1, 1, 1)),  # IoU 0.818 with gt 0
        _obj(1, 1, (0, 0, 0), (1, 1, 0.5)),  # IoU 0.5 with gt 0: loses to pred 0
        _obj(2, 2, (3, 0, 0), (4, 1, 1)),  # right place, wrong class
    ]
    pairs = match(pred, gt)
    assert [(i, j) for i, j, _ in pairs] == [(0, 0)]
    assert pairs[0][2] == pytest.approx(0.9 / 1.1)


def test_scores_count_only_seen_objects():
    gt = [
        _obj(0, 1, (0, 0, 0), (1, 1, 1)),
        _obj(1, 1, (3, 0, 0), (4, 1, 1)),
        _obj(2, 2, (0, 3, 0), (1, 4, 1)),  # not seen
    ]
    pred = [
        _obj(0, 1, (0.1, 0, 0), (1.1, 1, 1)),  # TP, centroid off by 10 cm
        _obj(1, 1, (6, 6, 6), (7, 7, 7)),  # FP
        _obj(2, 2, (0, 3, 0), (1, 4, 1)),  # on the unseen object: neither way
    ]
    s = score_objects(pred, gt, np.array([True, True, False]))
    assert s.matched == 1 and s.seen == 2 and s.predicted == 2
    assert s.precision == pytest.approx(0.5) and s.recall == pytest.approx(0.5)
    assert s.centroid_error_cm_median == pytest.approx(10.0)
    assert s.box_iou_median == pytest.approx(0.9 / 1.1)
    assert s.unseen == [2]
    assert set(s.summary()) == {
        "precision",
        "recall",
        "centroid_error_cm_median",
        "box_iou_median",
        "matched",
        "seen",
    }


def test_a_fragment_inside_an_unseen_object_counts_neither_way():
    gt = [_obj(0, 1, (0, 0, 0), (1, 1, 1)), _obj(1, 2, (2, 0, 0), (4, 2, 0.01))]  # 1: rug
    pred = [
        _obj(0, 1, (0, 0, 0), (1, 1, 1)),
        _obj(1, 2, (3.0, 0.5, -0.01), (3.2, 0.9, 0.012)),  # a piece of the unseen rug
        _obj(2, 2, (3.0, 3.0, 0.0), (3.2, 3.4, 0.01)),  # beside it: a false positive
    ]
    s = score_objects(pred, gt, np.array([True, False]))
    assert s.matched == 1 and s.predicted == 2 and s.precision == pytest.approx(0.5)

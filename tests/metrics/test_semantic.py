"""Semantic metrics on hand-made cases computed by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sgtool.metrics.semantic import ConfusionMatrix, PerFrameMIoU, frame_miou

# 4 classes; class 3 never appears. gt / pred over 10 pixels, one void pixel (-1).
GT = np.array([0, 0, 0, 0, 1, 1, 1, 2, 2, -1])
PRED = np.array([0, 0, 0, 1, 1, 1, 2, 2, 0, 3])
# counted pixels (9): confusion rows gt, cols pred
#   gt0: pred0 x3, pred1 x1       gt1: pred1 x2, pred2 x1      gt2: pred2 x1, pred0 x1
# IoU0 = 3 / (4 + 4 - 3) = 3/5 ; IoU1 = 2 / (3 + 3 - 2) = 2/4 ; IoU2 = 1 / (2 + 2 - 1) = 1/3
# class 3 is predicted only on the void pixel, which is not counted -> absent


def test_hand_computed_confusion_case():
    cm = ConfusionMatrix(4).update(PRED, GT)
    expected = np.array([[3, 1, 0, 0], [0, 2, 1, 0], [1, 0, 1, 0], [0, 0, 0, 0]])
    np.testing.assert_array_equal(cm.counts, expected)
    iou = cm.per_class_iou()
    np.testing.assert_allclose(iou[:3], [60.0, 50.0, 100.0 / 3.0])
    assert math.isnan(iou[3])
    assert cm.absent_classes() == [3]
    assert cm.present_classes() == [0, 1, 2]
    assert cm.miou() == pytest.approx((60.0 + 50.0 + 100.0 / 3.0) / 3.0)
    assert cm.pixel_accuracy() == pytest.approx(6 / 9 * 100.0)
    assert cm.total == 9


def test_predicted_only_class_counts_with_iou_zero():
    """A class only in the prediction is present (IoU 0), so it lowers the mean."""
    gt = np.array([0, 0, 1, 1])
    pred = np.array([0, 2, 1, 1])
    cm = ConfusionMatrix(3).update(torch.from_numpy(pred), torch.from_numpy(gt))
    # IoU0 = 1/2, IoU1 = 2/2, IoU2 = 0/1
    assert cm.miou() == pytest.approx((50.0 + 100.0 + 0.0) / 3.0)
    assert cm.absent_classes() == []


def test_per_frame_average_differs_from_global():
    pf = PerFrameMIoU(3)
    # frame A: perfect on class 0 (100 pixels); frame B: 1 pixel of class 1 predicted as 2
    a = np.zeros((10, 10), np.int64)
    assert pf.update(a, a) == pytest.approx(100.0)
    b_gt, b_pred = np.array([[1]]), np.array([[2]])
    assert pf.update(b_pred, b_gt) == pytest.approx(0.0)  # IoU1 = 0, IoU2 = 0
    assert pf.mean() == pytest.approx(50.0)
    # global: IoU0 = 100, IoU1 = 0, IoU2 = 0 -> 33.3
    assert pf.global_cm.miou() == pytest.approx(100.0 / 3.0)
    assert frame_miou(b_pred, b_gt, 3) == pytest.approx(0.0)


def test_all_void_frame_is_skipped_in_average():
    pf = PerFrameMIoU(2)
    pf.update(np.array([0, 1]), np.array([0, 1]))
    assert math.isnan(pf.update(np.array([0, 0]), np.array([-1, -1])))
    assert pf.mean() == pytest.approx(100.0)
    assert math.isnan(ConfusionMatrix(2).miou())
    assert math.isnan(ConfusionMatrix(2).pixel_accuracy())


def test_bad_inputs():
    cm = ConfusionMatrix(3)
    with pytest.raises(ValueError, match=r"in \[0, 3\)"):
        cm.update(np.array([0, 5]), np.array([0, 1]))
    with pytest.raises(ValueError, match="same shape"):
        cm.update(np.array([0]), np.array([0, 1]))
    with pytest.raises(TypeError, match="integer"):
        cm.update(np.array([0.5]), np.array([0]))
    with pytest.raises(ValueError, match="different sizes"):
        cm.merge(ConfusionMatrix(4))

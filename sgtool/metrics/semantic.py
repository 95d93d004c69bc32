"""Semantic segmentation metrics from a confusion matrix.

``ConfusionMatrix`` accumulates ``counts[gt, pred]`` over every pixel whose ground truth is not
``ignore_index`` (sgtool's ``IGNORE_LABEL`` = -1). From it:

    IoU_c = TP_c / (TP_c + FP_c + FN_c)         (percent)
    mIoU  = mean of IoU_c over the classes present in the ground truth or the prediction
    pixel accuracy = sum_c TP_c / all counted pixels

Classes that appear in neither the ground truth nor the prediction have no defined IoU; they
are left out of the mean and listed by :meth:`ConfusionMatrix.absent_classes`.
The SemGauss-SLAM authors average a per-frame mIoU over frames instead of pooling all pixels
(:class:`PerFrameMIoU`); both are reported.
"""

from __future__ import annotations

import numpy as np
import torch


def _as_labels(x, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    a = np.asarray(x)
    if not np.issubdtype(a.dtype, np.integer):
        raise TypeError(f"{name} must hold integer class ids, got dtype {a.dtype}")
    return a.astype(np.int64, copy=False)


class ConfusionMatrix:
    """A C x C confusion matrix ``counts[gt, pred]`` (int64) over many images.

    Args:
        num_classes: C; class ids are 0..C-1.
        ignore_index: ground-truth id of pixels that are not counted (void).

    Example:
        >>> cm = ConfusionMatrix(3)
        >>> cm.update(pred_labels, gt_labels)   # [H, W] int arrays
        >>> cm.miou(), cm.absent_classes()
    """

    def __init__(self, num_classes: int, ignore_index: int = -1):
        if num_classes < 1:
            raise ValueError(f"num_classes must be >= 1, got {num_classes}")
        self.num_classes = int(num_classes)
        self.ignore_index = int(ignore_index)
        self.counts = np.zeros((self.num_classes, self.num_classes), dtype=np.int64)

    def update(self, pred, gt) -> ConfusionMatrix:
        """Add one image (any shape, same for both): pred and gt integer class ids.

        Pixels with ``gt == ignore_index`` are skipped; other gt ids and all pred ids must be
        in ``[0, num_classes)`` (ValueError otherwise).
        """
        p, g = _as_labels(pred, "pred"), _as_labels(gt, "gt")
        if p.shape != g.shape:
            raise ValueError(
                f"pred {list(p.shape)} and gt {list(g.shape)} must have the same shape"
            )
        keep = g != self.ignore_index
        p, g = p[keep], g[keep]
        c = self.num_classes
        for name, a in (("pred", p), ("gt", g)):
            if a.size and (a.min() < 0 or a.max() >= c):
                raise ValueError(
                    f"{name} class ids must be in [0, {c}), got [{a.min()}, {a.max()}]"
                )
        self.counts += np.bincount(g * c + p, minlength=c * c).reshape(c, c)
        return self

    def merge(self, other: ConfusionMatrix) -> ConfusionMatrix:
        if other.num_classes != self.num_classes:
            raise ValueError("cannot merge confusion matrices of different sizes")
        self.counts += other.counts
        return self

    @property
    def total(self) -> int:
        return int(self.counts.sum())

    def present_classes(self) -> list[int]:
        """Classes with at least one pixel in the ground truth or the prediction."""
        union = self.counts.sum(0) + self.counts.sum(1)
        return [int(c) for c in np.flatnonzero(union > 0)]

    def absent_classes(self) -> list[int]:
        """Classes in neither the ground truth nor the prediction (left out of mIoU)."""
        present = set(self.present_classes())
        return [c for c in range(self.num_classes) if c not in present]

    def per_class_iou(self) -> np.ndarray:
        """[C] IoU in percent, NaN for absent classes."""
        tp = np.diag(self.counts).astype(np.float64)
        union = self.counts.sum(0) + self.counts.sum(1) - np.diag(self.counts)
        with np.errstate(invalid="ignore", divide="ignore"):
            iou = np.where(union > 0, tp / union, np.nan)
        return iou * 100.0

    def miou(self) -> float:
        """Mean IoU (percent) over present classes; NaN when nothing was counted."""
        iou = self.per_class_iou()
        if np.isnan(iou).all():
            return float("nan")
        return float(np.nanmean(iou))

    def pixel_accuracy(self) -> float:
        """Percent of counted pixels whose predicted class equals the ground truth."""
        if self.total == 0:
            return float("nan")
        return float(np.trace(self.counts) / self.total * 100.0)


def frame_miou(pred, gt, num_classes: int, ignore_index: int = -1) -> float:
    """mIoU (percent) of a single image over the classes present in it (gt or pred)."""
    return ConfusionMatrix(num_classes, ignore_index).update(pred, gt).miou()


class PerFrameMIoU:
    """The authors' convention: mIoU of each frame, averaged over frames.

    Also keeps the pooled (global) confusion matrix, so one pass gives both numbers.
    """

    def __init__(self, num_classes: int, ignore_index: int = -1):
        self.global_cm = ConfusionMatrix(num_classes, ignore_index)
        self.num_classes = num_classes
        self.ignore_index = ignore_index
        self.frame_values: list[float] = []

    def update(self, pred, gt) -> float:
        """Add one frame; returns its mIoU (NaN if it has no counted pixels)."""
        cm = ConfusionMatrix(self.num_classes, self.ignore_index).update(pred, gt)
        self.global_cm.merge(cm)
        v = cm.miou()
        self.frame_values.append(v)
        return v

    def mean(self) -> float:
        """Average of the per-frame mIoUs (frames without counted pixels skipped)."""
        vals = [v for v in self.frame_values if not np.isnan(v)]
        return float(np.mean(vals)) if vals else float("nan")

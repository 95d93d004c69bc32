"""Score a run's object instances against ground truth (``sgtool objects RUN --gt``).

Matching: within each class, every (prediction, GT) pair with axis-aligned 3D box IoU >=
``iou_min`` is a candidate; candidates are taken greedily by decreasing IoU, one-to-one.
Only GT objects the run *saw* count (:mod:`sgtool.objects.visibility`); a prediction matched
to an unseen GT object, or lying mostly inside one (at least ``INSIDE_MIN`` of its box volume
within that object's box grown by ``INSIDE_TOL_M`` on every side: a fragment of something the
run barely saw; the growth is the visibility test's 2 cm, so a 1 cm rug's fragment counts),
counts neither way.

    precision                 matched / (predictions - those on unseen objects)
    recall                    matched / seen GT objects
    centroid_error_cm_median  median distance between matched centroids, centimetres
    box_iou_median            median axis-aligned box IoU of the matched pairs
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sgtool.objects.boxes import Box, aabb_iou
from sgtool.objects.schema import ObjectInstance

IOU_MIN = 0.25
INSIDE_MIN = 0.5
INSIDE_TOL_M = 0.02


def inside_share(a: Box, b: Box) -> float:
    """Share (0..1) of box ``a``'s volume inside box ``b`` (0 for an empty ``a``)."""
    inter = np.prod(np.clip(np.minimum(a.max, b.max) - np.maximum(a.min, b.min), 0.0, None))
    return float(inter / a.volume) if a.volume > 0 else 0.0


@dataclass
class ObjectScore:
    """Instance-level scores (fractions in 0..1; the JSON has the same keys)."""

    precision: float
    recall: float
    centroid_error_cm_median: float
    box_iou_median: float
    matched: int
    seen: int
    predicted: int
    pairs: list[tuple[int, int, float, float]] = field(default_factory=list)  # pred, gt, iou, cm
    unseen: list[int] = field(default_factory=list)  # GT ids not seen

    def summary(self) -> dict:
        """The one-line JSON of ``--json``."""
        return {
            "precision": self.precision,
            "recall": self.recall,
            "centroid_error_cm_median": self.centroid_error_cm_median,
            "box_iou_median": self.box_iou_median,
            "matched": self.matched,
            "seen": self.seen,
        }


def _grown(box: Box, m: float) -> Box:
    return Box(box.min - m, box.max + m)


def match(
    pred: list[ObjectInstance], gt: list[ObjectInstance], iou_min: float = IOU_MIN
) -> list[tuple[int, int, float]]:
    """Greedy one-to-one same-class matches ``(pred index, gt index, iou)``, IoU >= iou_min."""
    cand = []
    for i, p in enumerate(pred):
        for j, g in enumerate(gt):
            if p.class_id == g.class_id:
                iou = aabb_iou(p.aabb, g.aabb)
                if iou >= iou_min:
                    cand.append((iou, i, j))
    cand.sort(key=lambda t: (-t[0], t[1], t[2]))
    used_p, used_g, out = set(), set(), []
    for iou, i, j in cand:
        if i not in used_p and j not in used_g:
            used_p.add(i)
            used_g.add(j)
            out.append((i, j, iou))
    return out


def score_objects(
    pred: list[ObjectInstance],
    gt: list[ObjectInstance],
    seen: np.ndarray,  # [G] bool
    iou_min: float = IOU_MIN,
) -> ObjectScore:
    """Precision, recall, centroid error and box IoU over the seen GT objects."""
    seen = np.asarray(seen, dtype=bool)
    pairs = match(pred, gt, iou_min)
    good = [(i, j, iou) for i, j, iou in pairs if seen[j]]
    on_unseen = {i for i, j, _ in pairs if not seen[j]}
    matched_p = {i for i, _, _ in good}
    for i, p in enumerate(pred):  # unmatched predictions on an unseen object are not false
        if i in matched_p or i in on_unseen:
            continue
        for j, g in enumerate(gt):
            if (
                not seen[j]
                and p.class_id == g.class_id
                and (
                    aabb_iou(p.aabb, g.aabb) >= iou_min
                    or inside_share(p.aabb, _grown(g.aabb, INSIDE_TOL_M)) >= INSIDE_MIN
                )
            ):
                on_unseen.add(i)
                break
    n_pred = len(pred) - len(on_unseen)
    n_seen = int(seen.sum())
    err = [100 * float(np.linalg.norm(pred[i].centroid - gt[j].centroid)) for i, j, _ in good]
    ious = [iou for _, _, iou in good]
    return ObjectScore(
        precision=len(good) / n_pred if n_pred else float("nan"),
        recall=len(good) / n_seen if n_seen else float("nan"),
        centroid_error_cm_median=float(np.median(err)) if err else float("nan"),
        box_iou_median=float(np.median(ious)) if ious else float("nan"),
        matched=len(good),
        seen=n_seen,
        predicted=n_pred,
        pairs=[(pred[i].id, gt[j].id, iou, e) for (i, j, iou), e in zip(good, err, strict=True)],
        unseen=[g.id for g, s in zip(gt, seen, strict=True) if not s],
    )

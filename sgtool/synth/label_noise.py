"""Labels as a 2D segmenter would make them (``sgtool synth --label-noise P``).

Three kinds of error, each seeded per frame (so they flicker from frame to frame) and scaled by
``P`` in [0, 1]:

1. **Boundary shifts**: every object class in the frame is dilated or eroded (chosen at
   random) by ``round(3 P)`` pixels, so region borders move by a few pixels.
2. **Blobs of a wrong class**: ``Poisson(6 P)`` elliptic blobs, semi-axes 3-10 % of the
   image size, each given another class seen in the frame than the one under its centre
   (segmenters confuse what is there; a hallucinated absent class would add a zero-IoU class
   to the mean and make mIoU jump with every blob).
3. **Whole-region confusions**: with probability ``P / 3`` one object class in the frame is
   relabelled as another class seen in it, for that frame only.

Void pixels (-1) stay void. The clean labels are written beside the noisy ones for evaluation.
"""

from __future__ import annotations

import cv2
import numpy as np


def _disk(r: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def noisy_labels(
    labels: np.ndarray,  # [H, W] int64 class ids, -1 = void
    p: float,
    rng: np.random.Generator,
    num_classes: int,
    structure: tuple[int, ...] = (),
) -> np.ndarray:  # fmt: skip
    """[H, W] int64 labels with the module's three kinds of error at strength ``p``.

    ``structure`` lists class ids (walls, floor, ceiling) that are never dilated or
    confused as a whole region (blobs may still cover them).
    """
    if p <= 0:
        return labels.copy()
    h, w = labels.shape
    out = labels.copy()
    seen = [int(c) for c in np.unique(labels) if c >= 0]
    present = [c for c in seen if c not in structure]
    r = int(round(3 * p))
    for c in rng.permutation(present) if r > 0 else []:
        mask = (labels == c).astype(np.uint8)
        if rng.random() < 0.5:
            grown = cv2.dilate(mask, _disk(r)).astype(bool)
            out[grown & (labels >= 0)] = c
        else:
            kept = cv2.erode(mask, _disk(r)).astype(bool)
            lost = mask.astype(bool) & ~kept
            # eroded pixels take the most common other class around the region
            ring = cv2.dilate(mask, _disk(r + 1)).astype(bool) & ~mask.astype(bool)
            around = labels[ring & (labels >= 0)]
            if around.size:
                out[lost] = np.bincount(around, minlength=num_classes).argmax()
    for _ in range(rng.poisson(6 * p)):
        cy, cx = int(rng.integers(0, h)), int(rng.integers(0, w))
        under = int(labels[cy, cx])
        choices = [c for c in seen if c != under]
        if not choices:
            break
        wrong = int(rng.choice(choices))
        ax = (
            max(1, int(rng.uniform(0.03, 0.10) * w)),
            max(1, int(rng.uniform(0.03, 0.10) * h)),
        )
        blob = np.zeros((h, w), np.uint8)
        cv2.ellipse(blob, (cx, cy), ax, float(rng.uniform(0, 180)), 0, 360, 1, -1)
        out[blob.astype(bool) & (labels >= 0)] = wrong
    if len(seen) > 1 and present and rng.random() < p / 3:
        c = int(rng.choice(present))
        other = int(rng.choice([k for k in seen if k != c]))
        out[labels == c] = other
    return out

"""Boxes that reach the wall or floor an object stands against (one-sided views).

A camera never sees the face of an object that touches a wall or the floor (a picture's
back, a cabinet's back), so the points of a run stop at the visible front and a 3 cm picture
gets a 0.5 cm deep box. Here each of the six axis-aligned sides of an instance's box is
tested for a *supporting plane*: structure points (wall / floor / ceiling) that

    lie beyond that side by more than 0 and at most ``max_gap`` metres along the axis,
    fall within the box's extent on the other two axes grown by ``ring`` metres (the wall
        *behind* the object is hidden by it; what is seen is the ring around it), and
    form a plane facing the side: at least ``min_points`` of them, whose coordinates along
        the axis have a 10-90 % quantile range of at most ``flat`` metres (a wall continuing
        *past* the side spreads uniformly over the gap and fails this).

A side with a supporting plane is moved onto it (the median coordinate of those points):
the instance gets extra points, its own points projected onto that plane, so the AABB and
the OBB both reach it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class SupportOptions:
    """When a box side is extended to a wall / floor behind it (metres)."""

    max_gap: float = 0.05  # furthest a supporting plane may lie beyond the side
    ring: float = 0.1  # the other two axes' extent grown by this to find it
    flat: float = 0.01  # 10-90 % quantile range of the plane points along the axis
    min_points: int = 20  # structure points needed


def support_points(
    points: np.ndarray,  # [M, 3] metres, the instance's points
    structure: np.ndarray,  # [S, 3] metres, wall / floor / ceiling points
    options: SupportOptions | None = None,
    trim: float = 0.0,
) -> tuple[np.ndarray, list[tuple[int, int, float]]]:
    """Extra points [K, 3] that extend the instance's box onto its supporting planes, and the
    planes found as ``(axis, side -1 | +1, coordinate)`` (see the module docstring); the box's
    sides are the ``trim`` quantiles of ``points`` (as in :func:`sgtool.objects.boxes.aabb_of`)."""
    options = options or SupportOptions()
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    structure = np.asarray(structure, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0 or len(structure) == 0:
        return np.zeros((0, 3)), []
    lo, hi = np.quantile(points, [trim, 1 - trim], axis=0)
    extra, planes = [], []
    for a in range(3):
        b, c = [i for i in range(3) if i != a]
        near = (
            (structure[:, b] >= lo[b] - options.ring)
            & (structure[:, b] <= hi[b] + options.ring)
            & (structure[:, c] >= lo[c] - options.ring)
            & (structure[:, c] <= hi[c] + options.ring)
        )
        for side, face in ((-1, lo[a]), (1, hi[a])):
            gap = side * (structure[:, a] - face)
            sel = near & (gap > 0) & (gap <= options.max_gap)
            if sel.sum() < options.min_points:
                continue
            q10, q50, q90 = np.quantile(structure[sel, a], [0.1, 0.5, 0.9])
            if q90 - q10 > options.flat:
                continue
            proj = points.copy()
            proj[:, a] = q50
            extra.append(proj)
            planes.append((a, side, float(q50)))
    return (np.concatenate(extra) if extra else np.zeros((0, 3))), planes

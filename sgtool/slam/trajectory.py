"""Trajectory bookkeeping of the SLAM loop: which extra frames bundle adjustment refines
(:func:`spread`) and how its corrections move the frames it did not refine
(:func:`propagate_corrections`, blending the anchors' corrections with :func:`blend_poses`).

Poses are [4, 4] float64 numpy c2w matrices, one per processed frame.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from sgtool.geometry.se3 import matrix_to_quaternion, quaternion_to_matrix

__all__ = ["blend_poses", "propagate_corrections", "spread"]


def spread(items: list, n: int) -> list:
    """At most ``n`` of ``items``, evenly spaced, the last one always included (order kept)."""
    if n <= 0 or not items:
        return []
    if len(items) <= n:
        return list(items)
    last = len(items) - 1
    picks = sorted({last - round(k * last / n) for k in range(n)})
    return [items[i] for i in picks]


def blend_poses(a: np.ndarray, b: np.ndarray, w: float) -> np.ndarray:
    """[4, 4] pose between ``a`` (w = 0) and ``b`` (w = 1): rotation slerp, centre linear."""
    qa, qb = (matrix_to_quaternion(torch.from_numpy(p[:3, :3])) for p in (a, b))
    dot = float((qa * qb).sum())
    if dot < 0:
        qb, dot = -qb, -dot
    theta = math.acos(min(1.0, dot))
    if theta < 1e-9:
        q = qa
    else:
        q = (math.sin((1 - w) * theta) * qa + math.sin(w * theta) * qb) / math.sin(theta)
    out = np.eye(4)
    out[:3, :3] = quaternion_to_matrix(q / q.norm()).numpy()
    out[:3, 3] = (1 - w) * a[:3, 3] + w * b[:3, 3]
    return out


def propagate_corrections(
    poses: list[np.ndarray], old: dict[int, np.ndarray], new: dict[int, np.ndarray]
) -> list[np.ndarray]:
    """The trajectory after bundle adjustment moved some poses (``SlamPipeline._bundle_adjust``).

    Args:
        poses: [4, 4] c2w per processed frame, before BA.
        old, new: frame index -> [4, 4] c2w of the anchors (keyframes and BA frames) before
            and after BA; anchors BA did not move have ``old == new``.

    Returns:
        new list: moved anchors at their new pose; frame j between anchors a < j < b at the blend
        of ``D_a @ pose_j`` and ``D_b @ pose_j`` (``D = new @ old^-1``) with weight
        (j - a) / (b - a); frames after the last anchor at ``D_last @ pose_j``; frames before
        the first anchor and between two unmoved anchors unchanged.
    """
    out = [p.copy() for p in poses]
    if not old:
        return out
    idx = sorted(old)
    delta = {k: new[k] @ np.linalg.inv(old[k]) for k in idx if not np.array_equal(old[k], new[k])}
    for k in delta:  # an unmoved anchor keeps its exact pose (keyframe copies are float32)
        if k < len(out):
            out[k] = new[k].copy()
    for a, b in zip(idx, idx[1:] + [None], strict=True):
        stop = len(out) if b is None else min(b, len(out))
        if a not in delta and (b is None or b not in delta):
            continue
        da = delta.get(a, np.eye(4))
        db = delta.get(b, np.eye(4)) if b is not None else da
        for j in range(a + 1, stop):
            ca = da @ poses[j]
            out[j] = ca if b is None else blend_poses(ca, db @ poses[j], (j - a) / (b - a))
    return out

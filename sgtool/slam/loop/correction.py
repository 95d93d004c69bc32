"""Map correction after a pose-graph solve: the trajectory, the Gaussians, the duplicates.

A solve moves keyframe poses (``old`` -> ``new``, keyframe id -> [4, 4] c2w). Then:

1. :func:`corrected_trajectory`: every processed frame follows (the rule of
   :func:`sgtool.slam.trajectory.propagate_corrections`, batched: frames between two
   keyframes blend their corrections, frames after the last keyframe move with it);
2. :func:`move_gaussians`: each Gaussian moves rigidly with the correction
   ``D_a = new_pose_a @ inv(old_pose_a)`` of the frame ``a`` it is anchored to
   (``GaussianMap.anchors``; unanchored ones with frame 0's). Radii are isotropic, so only the
   centres move;
3. :func:`merge_duplicates`: where the drifted trajectory mapped a surface a second time,
   the moved copy now lies on the first one; of two Gaussians closer than their radii whose
   birth frames are far apart (and at least one of which moved), the newer is removed.

The few mapping iterations over the moved keyframes are the closer's (it holds the mapper).
"""

from __future__ import annotations

import logging

import numpy as np
import torch

from sgtool.map.gaussian_map import GaussianMap

log = logging.getLogger(__name__)

__all__ = ["corrected_trajectory", "frame_corrections", "merge_duplicates", "move_gaussians"]


def corrected_trajectory(
    poses: list[np.ndarray], old: dict[int, np.ndarray], new: dict[int, np.ndarray]
) -> list[np.ndarray]:
    """[T] c2w after the keyframes moved from ``old`` to ``new`` (keyframe id -> [4, 4]):
    keyframes exactly at ``new``, the other frames blended between their keyframes.

    The rule of :func:`sgtool.slam.trajectory.propagate_corrections` (which blends one frame
    at a time, ~10 ms a frame: 5 s of every correction of a 600-frame run), with every blend
    of one call done in one batch (:func:`blend_poses_batch`); equal to it within 1e-12."""
    out = [p.copy() for p in poses]
    if not old:
        return out
    idx = sorted(old)
    delta = {k: new[k] @ np.linalg.inv(old[k]) for k in idx if not np.array_equal(old[k], new[k])}
    for k in delta:  # an unmoved keyframe keeps its exact pose
        if k < len(out):
            out[k] = new[k].copy()
    rows, a_side, b_side, weights = [], [], [], []
    for a, b in zip(idx, idx[1:] + [None], strict=True):
        stop = len(out) if b is None else min(b, len(out))
        if a not in delta and (b is None or b not in delta):
            continue
        da = delta.get(a, np.eye(4))
        if b is None:
            for j in range(a + 1, stop):
                out[j] = da @ poses[j]
            continue
        db = delta.get(b, np.eye(4))
        for j in range(a + 1, stop):
            rows.append(j)
            a_side.append(da @ poses[j])
            b_side.append(db @ poses[j])
            weights.append((j - a) / (b - a))
    if rows:
        blended = blend_poses_batch(np.stack(a_side), np.stack(b_side), np.asarray(weights))
        for j, pose in zip(rows, blended, strict=True):
            out[j] = pose
    return out


def blend_poses_batch(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """[M, 4, 4] poses between ``a`` (w = 0) and ``b`` (w = 1), w [M]: rotation slerp, centre
    linear (:func:`sgtool.slam.trajectory.blend_poses` for many poses at once)."""
    from sgtool.geometry.se3 import matrix_to_quaternion, quaternion_to_matrix

    w_t = torch.from_numpy(np.asarray(w, dtype=np.float64))[:, None]
    qa = matrix_to_quaternion(torch.from_numpy(np.ascontiguousarray(a[:, :3, :3])))
    qb = matrix_to_quaternion(torch.from_numpy(np.ascontiguousarray(b[:, :3, :3])))
    dot = (qa * qb).sum(-1, keepdim=True)
    qb = torch.where(dot < 0, -qb, qb)
    theta = torch.acos(dot.abs().clamp(max=1.0))
    small = theta < 1e-9
    s = torch.where(small, torch.ones_like(theta), torch.sin(theta))
    q = (torch.sin((1 - w_t) * theta) * qa + torch.sin(w_t * theta) * qb) / s
    q = torch.where(small, qa, q)
    out = np.tile(np.eye(4), (len(a), 1, 1))
    out[:, :3, :3] = quaternion_to_matrix(q / q.norm(dim=-1, keepdim=True)).numpy()
    out[:, :3, 3] = (1 - w[:, None]) * a[:, :3, 3] + w[:, None] * b[:, :3, 3]
    return out


def frame_corrections(before: list[np.ndarray], after: list[np.ndarray]) -> np.ndarray:
    """[T, 4, 4] float64 ``D_j = after_j @ inv(before_j)`` (identity where nothing moved)."""
    out = np.tile(np.eye(4), (len(before), 1, 1))
    for j, (a, b) in enumerate(zip(before, after, strict=True)):
        if not np.array_equal(a, b):
            out[j] = b @ np.linalg.inv(a)
    return out


def moved_frames(deltas: np.ndarray, tol: float = 1e-12) -> np.ndarray:
    """[T] bool: frames whose correction is not the identity."""
    return np.abs(deltas - np.eye(4)).reshape(len(deltas), -1).max(1) > tol


@torch.no_grad()
def move_gaussians(gmap: GaussianMap, deltas: np.ndarray) -> int:
    """Move every Gaussian rigidly with its anchor frame's correction, in place.

    Args:
        gmap: the map (``anchors`` [N] processed-frame indices; -1 = frame 0).
        deltas: [T, 4, 4] float64 world-frame corrections per processed frame
            (:func:`frame_corrections`); anchors beyond T move with the last one.

    Returns:
        how many Gaussians moved (rows of unmoved frames keep their exact values).
    """
    n = len(gmap)
    if n == 0 or len(deltas) == 0:
        return 0
    moved = moved_frames(deltas)
    anchor = gmap.anchors.clamp(0, len(deltas) - 1).cpu().numpy()
    rows = np.nonzero(moved[anchor])[0]
    if rows.size == 0:
        return 0
    means = gmap.params["means"].detach()
    mu = means[torch.from_numpy(rows).to(means.device)].cpu().double().numpy()  # [M, 3]
    d = deltas[anchor[rows]]  # [M, 4, 4]
    out = np.einsum("mij,mj->mi", d[:, :3, :3], mu) + d[:, :3, 3]
    new = means.clone()
    new[torch.from_numpy(rows).to(means.device)] = torch.from_numpy(out).to(means)
    gmap.params["means"] = new
    return int(rows.size)


@torch.no_grad()
def merge_duplicates(
    gmap: GaussianMap,
    moved: np.ndarray,
    *,
    min_frame_gap: int,
    distance_factor: float = 1.0,
) -> int:
    """Remove the newer of each pair of Gaussians that duplicate one surface, in place.

    A pair is a duplicate when its centres are closer than ``distance_factor`` x the mean of
    its radii, its birth frames (anchors) are at least ``min_frame_gap`` apart (Gaussians
    mapped from nearby frames are neighbours, not copies) and at least one of the two was
    moved by the correction (``moved`` [T] bool per processed frame).

    Returns:
        how many Gaussians were removed.
    """
    from scipy.spatial import cKDTree

    n = len(gmap)
    if n < 2 or not moved.any():
        return 0
    means = gmap.means.detach().cpu().double().numpy()
    radii = gmap.radii.detach().cpu().double().numpy()
    anchor = gmap.anchors.cpu().numpy()
    was_moved = moved[np.clip(anchor, 0, len(moved) - 1)]
    tree = cKDTree(means)
    reach = distance_factor * float(np.quantile(radii, 0.99))
    pairs = tree.query_pairs(reach, output_type="ndarray")  # [P, 2], i < j
    if pairs.size == 0:
        return 0
    i, j = pairs[:, 0], pairs[:, 1]
    dist = np.linalg.norm(means[i] - means[j], axis=1)
    dup = dist < distance_factor * 0.5 * (radii[i] + radii[j])
    dup &= np.abs(anchor[i] - anchor[j]) >= min_frame_gap
    dup &= was_moved[i] | was_moved[j]
    if not dup.any():
        return 0
    i, j = i[dup], j[dup]
    newer = np.where(anchor[i] > anchor[j], i, j)
    drop = np.zeros(n, dtype=bool)
    drop[newer] = True
    gmap.keep(torch.from_numpy(~drop).to(gmap.device))
    return int(drop.sum())

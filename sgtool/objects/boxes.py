"""Boxes of point sets: axis-aligned (AABB), gravity-aligned oriented (OBB), and their IoU.

World frame is z up (as in ``sgtool synth`` and the floor plan). An OBB here turns about z
only (a yaw): its ``rotation`` [3, 3] has columns = the box axes in world coordinates, the
third one (0, 0, 1). ``extent`` is the full side lengths (not half), metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Box:
    """An axis-aligned box [min, max] in metres."""

    min: np.ndarray  # [3]
    max: np.ndarray  # [3]

    @property
    def volume(self) -> float:
        return float(np.prod(np.maximum(self.max - self.min, 0.0)))

    @property
    def centre(self) -> np.ndarray:
        return (self.min + self.max) / 2


@dataclass
class OrientedBox:
    """A gravity-aligned oriented box: ``centre`` [3], ``extent`` [3] full sides, ``rotation``
    [3, 3] (columns: box axes in world coordinates; a rotation about z)."""

    centre: np.ndarray
    extent: np.ndarray
    rotation: np.ndarray


def _extent(lo: np.ndarray, hi: np.ndarray, trim: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis min of ``lo`` [N, 3] and max of ``hi`` [N, 3], or their ``trim`` quantiles."""
    if trim <= 0:
        return lo.min(0), hi.max(0)
    return np.quantile(lo, trim, axis=0), np.quantile(hi, 1 - trim, axis=0)


def _pad_along_axes(pad: np.ndarray, normals: np.ndarray | None, n: int) -> np.ndarray:
    """[N, 3] growth of each point along the frame's axes: ``pad`` [N] on every axis, or with
    ``normals`` [N, 3] (unit, in that frame) the extent of a disc of radius ``pad`` in the
    point's tangent plane, ``pad x sqrt(1 - n_a^2)`` (a surface point stands for a piece of
    surface, which has no depth along its normal)."""
    pad = np.broadcast_to(np.asarray(pad, dtype=np.float64).reshape(-1), (n,))
    if normals is None:
        return np.repeat(pad[:, None], 3, axis=1)
    nrm = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    return pad[:, None] * np.sqrt(np.clip(1.0 - nrm**2, 0.0, 1.0))


def aabb_of(
    points: np.ndarray,
    pad: np.ndarray | float = 0.0,
    trim: float = 0.0,
    normals: np.ndarray | None = None,
) -> Box:
    """Axis-aligned box of ``points`` [N, 3], each point grown by ``pad`` ([N] or scalar, m;
    with ``normals`` [N, 3] only within its tangent plane, see :func:`_pad_along_axes`);
    with ``trim`` > 0 each side is the ``trim`` quantile instead of the extreme point (so a
    few stray points, e.g. mislabelled ones at an object's border, do not set the box)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    grow = _pad_along_axes(pad, normals, len(points))
    return Box(*_extent(points - grow, points + grow, trim))


def aabb_iou(a: Box, b: Box) -> float:
    """Intersection over union of two axis-aligned boxes (0 when either is empty)."""
    inter = np.prod(np.clip(np.minimum(a.max, b.max) - np.maximum(a.min, b.min), 0.0, None))
    union = a.volume + b.volume - inter
    return float(inter / union) if union > 0 else 0.0


def obb_of(
    points: np.ndarray,
    pad: np.ndarray | float = 0.0,
    trim: float = 0.0,
    normals: np.ndarray | None = None,
) -> OrientedBox:
    """Gravity-aligned minimum-area oriented box of ``points`` [N, 3] (yaw from the smallest
    rectangle around the xy convex hull, OpenCV ``minAreaRect``; z from min/max), each point
    grown by ``pad`` ([N] or scalar, metres; with ``normals`` [N, 3] world, only within its
    tangent plane); ``trim`` as in :func:`aabb_of`."""
    import cv2

    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    xy0 = points[:, :2].mean(0)
    (cx, cy), (w, h), angle = cv2.minAreaRect((points[:, :2] - xy0).astype(np.float32))
    yaw = np.deg2rad(angle)
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    # exact extents in the box frame (minAreaRect works in float32), padded per point
    local = (points - [xy0[0], xy0[1], 0.0]) @ rot
    grow = _pad_along_axes(pad, None if normals is None else np.asarray(normals) @ rot, len(points))
    lo, hi = _extent(local - grow, local + grow, trim)
    centre_local = (lo + hi) / 2
    centre = rot @ centre_local + [xy0[0], xy0[1], 0.0]
    return OrientedBox(centre, hi - lo, rot)


def box_corners(box: OrientedBox) -> np.ndarray:
    """[8, 3] corners of an oriented box."""
    signs = np.array([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)], dtype=np.float64)
    return box.centre + ((signs - 0.5) * box.extent) @ box.rotation.T


def point_normals(points: np.ndarray, knn: int = 16) -> np.ndarray:
    """[N, 3] unit normals of ``points`` [N, 3] (metres): the smallest principal axis of each
    point's ``knn`` nearest neighbours (Open3D; the sign is arbitrary). Fewer than 3 points
    get zero normals (their pad then grows every axis)."""
    import open3d as o3d

    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(points) < 3:
        return np.zeros_like(points)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(min(knn, len(points))))
    return np.asarray(pcd.normals, dtype=np.float64)

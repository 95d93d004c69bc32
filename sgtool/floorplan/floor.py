"""The floor of a run without labels: the dominant horizontal plane below the cameras.

A run with a ``floor`` class finds its floor from the labels (:mod:`sgtool.floorplan.occupancy`);
one without (``--semantics none``, every TUM / SUN3D run) needs geometry only. The plane is found
by RANSAC on the surface points among planes whose normal is within ``max_tilt_deg`` of the
cameras' mean up direction (their -y axis: cameras are held roughly upright) and that lie at
least ``min_clearance_m`` below the mean camera centre; the one with the most points within
``inlier_m`` wins, refined by a least-squares fit of its inliers. When its normal is more than
``level_tol_deg`` off world z (a world frame that is not z-up, e.g. SUN3D's first camera, y
down), the floor plan is drawn in a floor frame: world rotated by the smallest rotation taking
the normal to z (``floorplan.json`` ``world_to_plan``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FloorPlane:
    """The plane ``normal . x = offset`` (world, metres), normal pointing up (to the cameras)."""

    normal: np.ndarray  # [3] unit
    offset: float  # metres
    inliers: int  # surface points within the inlier distance


def camera_up(c2w: np.ndarray) -> np.ndarray:
    """[3] unit: the mean of the cameras' up axes (-y of each ``c2w`` [K, 4, 4], OpenCV)."""
    up = -np.asarray(c2w)[:, :3, 1].mean(0)
    n = float(np.linalg.norm(up))
    return up / n if n > 1e-9 else np.array([0.0, 0.0, 1.0])


def find_floor(
    points: np.ndarray,  # [P, 3] world, metres
    c2w: np.ndarray,  # [K, 4, 4] camera-to-world
    *,
    max_tilt_deg: float = 45.0,
    min_clearance_m: float = 0.2,
    inlier_m: float = 0.02,
    iterations: int = 300,
    max_points: int = 20000,
    seed: int = 0,
) -> FloorPlane | None:
    """The dominant horizontal plane below the cameras (module docstring); None when no
    candidate plane holds at least 3 % of the points. Seeded: the same input, the same plane."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 3:
        return None
    rng = np.random.default_rng(seed)
    if len(pts) > max_points:
        pts = pts[rng.choice(len(pts), max_points, replace=False)]
    up = camera_up(c2w)
    centre = np.asarray(c2w)[:, :3, 3].mean(0)
    cos_tilt = np.cos(np.deg2rad(max_tilt_deg))
    best: tuple[int, np.ndarray, float] | None = None
    for _ in range(iterations):
        a, b, c = pts[rng.choice(len(pts), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = float(np.linalg.norm(n))
        if norm < 1e-12:
            continue
        n = n / norm
        if n @ up < 0:
            n = -n
        if n @ up < cos_tilt:
            continue
        d = float(n @ a)
        if n @ centre - d < min_clearance_m:
            continue
        count = int((np.abs(pts @ n - d) < inlier_m).sum())
        if best is None or count > best[0]:
            best = (count, n, d)
    if best is None or best[0] < 0.03 * len(pts):
        return None
    _, n, d = best
    inl = pts[np.abs(pts @ n - d) < inlier_m]
    mean = inl.mean(0)
    normal = np.linalg.svd(inl - mean, full_matrices=False)[2][-1]
    if normal @ n < 0:
        normal = -normal
    all_pts = np.asarray(points, dtype=np.float64)
    offset = float(normal @ mean)
    count = int((np.abs(all_pts @ normal - offset) < inlier_m).sum())
    return FloorPlane(normal, offset, count)


def rotation_to_z(normal: np.ndarray) -> np.ndarray:
    """[3, 3] the smallest rotation R with R @ normal = (0, 0, 1) (Rodrigues)."""
    n = np.asarray(normal, dtype=np.float64) / np.linalg.norm(normal)
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(n, z)
    s, c = float(np.linalg.norm(v)), float(n @ z)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]]) / s
    return np.eye(3) + s * k + (1 - c) * (k @ k)

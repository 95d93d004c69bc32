"""Flat same-class pieces joined across a gap that no view observed.

A flat object the run saw only in parts (a rug whose middle stayed under the camera, out of
every view) comes out of the clustering as two same-class, coplanar pieces with a gap
between them. Whether the gap separates two objects or hides one object's unseen middle is
what the run's views say about the gap:

    bridge    the part of the pieces' common plane between them: along each in-plane axis the
              interval between their boxes where they are apart, their overlap where they
              overlap; on the flat axis the mean of their planes
    samples   a grid on the bridge, every ``step`` metres
    evidence  per sample and view (the map rendered at the run's frames,
              :class:`sgtool.objects.views.ViewStack`), with z the sample's camera depth and
              D, L the rendered depth and class at its pixel:
                outside the image, behind the camera, nothing rendered, or D < z - tol
                (occluded): no evidence
                D > z + tol: the view looked through the sample at something behind it:
                seen empty, *against*
                |D - z| <= tol: the map's surface is at the sample: *for* when L is the
                pieces' class, *against* otherwise (the floor between two rugs)
              a sample is *contradicted* when more views are against it than for it
    join      when at most ``max_contradicted`` (10 %) of the bridge's samples are
              contradicted: a gap seen empty or seen as something else separates two
              objects, a gap never seen does not

Only flat pieces (thickness <= ``flat_max`` along an axis: rugs, pictures, boards) on the same
plane (the same thin axis, planes within ``plane_tol``) are tested. For them the gap lies on a
known surface, which a view either observed or not. The gap between two solids is a volume,
and a volume's inside is hidden from every view whether it is one object's inside or the air
between two objects; "never seen" would then join, for example, two chairs whose gap stayed
hidden behind them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sgtool.objects.views import ViewStack


@dataclass
class GapOptions:
    """When flat pieces are joined (metres and shares)."""

    flat_max: float = 0.05  # thickness (trim quantile range) of a flat piece
    plane_tol: float = 0.03  # planes of coplanar pieces at most this far apart
    step: float = 0.02  # bridge sample spacing
    depth_tol: float = 0.03  # |rendered - sample depth| within this: the surface is there
    max_contradicted: float = 0.1  # join when at most this share of the samples says "apart"
    trim: float = 0.01  # box quantile of the pieces' points


def flat_axis(points: np.ndarray, options: GapOptions) -> int | None:
    """The axis (0..2) along which ``points`` [N, 3] are at most ``flat_max`` thick (the
    thinnest), or None when no axis is."""
    if len(points) < 3:
        return None
    lo, hi = np.quantile(points, [options.trim, 1 - options.trim], axis=0)
    thick = hi - lo
    a = int(np.argmin(thick))
    return a if thick[a] <= options.flat_max else None


def bridge_samples(a: np.ndarray, b: np.ndarray, axis: int, options: GapOptions) -> np.ndarray:
    """[S, 3] grid samples on the bridge between the flat pieces ``a`` [N, 3] and ``b``
    [M, 3] (thin along ``axis``); empty when their boxes overlap in the plane (no gap)."""
    q = options.trim
    lo_a, hi_a = np.quantile(a, [q, 1 - q], axis=0)
    lo_b, hi_b = np.quantile(b, [q, 1 - q], axis=0)
    ranges = []
    apart = False
    for k in range(3):
        if k == axis:
            ranges.append(np.array([(np.median(a[:, k]) + np.median(b[:, k])) / 2]))
            continue
        lo, hi = max(lo_a[k], lo_b[k]), min(hi_a[k], hi_b[k])
        if lo > hi:  # apart along k: the interval between them
            lo, hi = hi, lo
            apart = True
        n = max(1, int(np.ceil((hi - lo) / options.step)))
        ranges.append(lo + (np.arange(n) + 0.5) * (hi - lo) / n)
    if not apart:
        return np.zeros((0, 3))
    return np.stack(np.meshgrid(*ranges, indexing="ij"), -1).reshape(-1, 3)


def gap_votes(
    samples: np.ndarray, class_id: int, views: ViewStack, depth_tol: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per sample [S]: the number of views for it (the class's surface is there) and against
    it (seen empty, or another class's surface there); see the module docstring."""
    cam = views.camera
    pts = np.asarray(samples, dtype=np.float64).reshape(-1, 3)
    n_for = np.zeros(len(pts), dtype=np.int64)
    n_against = np.zeros(len(pts), dtype=np.int64)
    for c2w, depth, labels in zip(views.c2w, views.depth, views.labels, strict=True):
        w2c = np.linalg.inv(c2w)
        pc = pts @ w2c[:3, :3].T + w2c[:3, 3]
        z = pc[:, 2]
        ok = z > 0.05
        zs = np.where(ok, z, 1.0)
        u = np.floor(cam.fx * pc[:, 0] / zs + cam.cx + 0.5).astype(np.int64)
        v = np.floor(cam.fy * pc[:, 1] / zs + cam.cy + 0.5).astype(np.int64)
        ok &= (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        idx = np.nonzero(ok)[0]
        d = depth[v[idx], u[idx]].astype(np.float64)
        lab = labels[v[idx], u[idx]]
        zi = z[idx]
        mapped = d > 0
        empty = mapped & (d > zi + depth_tol)
        at = mapped & (np.abs(d - zi) <= depth_tol)
        n_for[idx[at & (lab == class_id)]] += 1
        n_against[idx[empty | (at & (lab != class_id))]] += 1
    return n_for, n_against


def gap_unseen(
    a: np.ndarray, b: np.ndarray, class_id: int, views: ViewStack, options: GapOptions
) -> bool:
    """True when the flat, coplanar pieces ``a`` and ``b`` (positions [N, 3], [M, 3]) of class
    ``class_id`` have a bridge at most ``max_contradicted`` of which the views contradict."""
    axis = flat_axis(a, options)
    if axis is None or flat_axis(b, options) != axis:
        return False
    if abs(float(np.median(a[:, axis]) - np.median(b[:, axis]))) > options.plane_tol:
        return False
    samples = bridge_samples(a, b, axis, options)
    if len(samples) == 0:
        return False
    n_for, n_against = gap_votes(samples, class_id, views, options.depth_tol)
    return float(np.mean(n_against > n_for)) <= options.max_contradicted


def join_unseen_gaps(
    points: np.ndarray,  # [N, 3] metres
    groups: list[np.ndarray],  # index arrays into points, one class's instances
    class_id: int,
    views: ViewStack,
    options: GapOptions | None = None,
) -> list[np.ndarray]:
    """``groups`` with every pair whose gap no view observed joined (transitively, in the
    order given; see the module docstring)."""
    options = options or GapOptions()
    parent = list(range(len(groups)))

    def root(i: int) -> int:
        while parent[i] != i:
            i = parent[i]
        return i

    for i in range(len(groups)):
        for j in range(i + 1, len(groups)):
            ri, rj = root(i), root(j)
            if ri == rj:
                continue
            a = points[np.concatenate([groups[k] for k in range(len(groups)) if root(k) == ri])]
            b = points[np.concatenate([groups[k] for k in range(len(groups)) if root(k) == rj])]
            if gap_unseen(a, b, class_id, views, options):
                parent[rj] = ri
    roots = sorted({root(i) for i in range(len(groups))})
    return [np.concatenate([groups[k] for k in range(len(groups)) if root(k) == r]) for r in roots]

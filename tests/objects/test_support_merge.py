"""One-sided views: tangent-plane pad, boxes extended onto the wall behind, parts merged."""

from __future__ import annotations

import numpy as np
import pytest

from sgtool.objects.boxes import aabb_of, point_normals
from sgtool.objects.instances import ExtractOptions, extract_instances
from sgtool.objects.support import support_points

NAMES = ["floor", "wall", "ceiling", "picture", "lamp"]


def _grid(x, y, z) -> np.ndarray:
    return np.stack(np.meshgrid(x, y, z, indexing="ij"), -1).reshape(-1, 3)


def _wall(x0: float = 0.0) -> np.ndarray:
    """The wall x = x0, y, z in [0, 2] on a 1 cm grid."""
    return _grid([x0], np.arange(0, 2.0, 0.01), np.arange(0, 2.0, 0.01))


def _picture_front() -> np.ndarray:
    """Only the visible front (x = 0.03) of a 3 cm deep picture on the wall x = 0."""
    return _grid([0.03], np.arange(0.5, 1.5, 0.01), np.arange(1.0, 1.6, 0.01))


def test_tangent_pad_grows_a_flat_face_only_sideways():
    front = _picture_front()
    n = point_normals(front)
    np.testing.assert_allclose(np.abs(n[:, 0]), 1.0, atol=1e-6)
    flat = aabb_of(front, pad=0.01, normals=n)
    assert flat.max[0] - flat.min[0] == pytest.approx(0.0, abs=1e-6)
    assert flat.max[1] - flat.min[1] == pytest.approx(0.99 + 0.02, abs=1e-6)
    round_ = aabb_of(front, pad=0.01)  # no normals: every axis grows
    assert round_.max[0] - round_.min[0] == pytest.approx(0.02)


def test_support_plane_behind_a_picture_and_none_beside_it():
    wall = _wall()
    # the wall around the picture is visible, the part behind it is not
    behind = (wall[:, 1] > 0.5) & (wall[:, 1] < 1.5) & (wall[:, 2] > 1.0) & (wall[:, 2] < 1.6)
    extra, planes = support_points(_picture_front(), wall[~behind])
    assert planes == [(0, -1, 0.0)]  # x-min side onto the wall at x = 0
    box = aabb_of(np.concatenate([_picture_front(), extra]))
    front = _picture_front()
    np.testing.assert_allclose(box.min, [0.0, *front.min(0)[1:]], atol=1e-9)
    np.testing.assert_allclose(box.max, front.max(0), atol=1e-9)
    # a wall that goes on past a side (below the picture) spreads over the gap: no plane
    far = _picture_front() + [0.3, 0, 0]  # 33 cm from the wall: too far for any side
    assert support_points(far, wall)[1] == []


def test_parts_whose_boxes_touch_are_one_instance():
    """A lamp: base + pole + shade (a ring 15 cm around the pole's top). DBSCAN does not chain
    the pole to the shade (15 cm > eps), but their boxes overlap, which is the GT instance
    definition (same-class pieces whose boxes touch); a second lamp 2 m away stays apart."""
    a = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    ring = np.stack([0.15 * np.cos(a), 0.15 * np.sin(a)], 1)
    zs = np.arange(1.45, 1.75, 0.02)
    shade = np.concatenate([np.c_[ring, np.full(len(ring), z)] for z in zs])
    base = _grid(np.arange(-0.1, 0.1, 0.02), np.arange(-0.1, 0.1, 0.02), [0.0, 0.02])
    pole = _grid([0.0], [0.0], np.arange(0.03, 1.6, 0.01))
    far = shade + [2.0, 0.0, 0.0]
    pts = np.concatenate([base, pole, shade, far])
    probs = np.zeros((len(pts), len(NAMES)))
    probs[:, 4] = 1.0
    opts = ExtractOptions(eps=0.04, min_gaussians=30, support=False)
    objs = extract_instances(pts, np.zeros(len(pts)), np.ones(len(pts)), probs, NAMES, opts)
    assert sorted(o.num_gaussians for o in objs) == [len(far), len(base) + len(pole) + len(shade)]
    lamp = max(objs, key=lambda o: o.num_gaussians)
    assert lamp.aabb.min[2] == pytest.approx(0.0, abs=0.02)
    assert lamp.aabb.max[2] == pytest.approx(zs.max(), abs=1e-9)
    np.testing.assert_allclose(lamp.centroid, (lamp.aabb.min + lamp.aabb.max) / 2)

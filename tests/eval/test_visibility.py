"""seen_mask: the GT points a run's cameras see (frustum + occlusion), on a wall with a
known visible area."""

from __future__ import annotations

import numpy as np

from sgtool.eval.visibility import seen_mask
from sgtool.export.meshio import MeshData
from sgtool.geometry.camera import Camera


def _square(x0, x1, y0, y1, z) -> tuple[np.ndarray, np.ndarray]:
    v = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], float)
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def _mesh(*squares) -> MeshData:
    vs, fs, n = [], [], 0
    for v, f in squares:
        vs.append(v)
        fs.append(f + n)
        n += len(v)
    return MeshData(np.concatenate(vs), np.concatenate(fs), None)


def _wall_points(step=0.02) -> np.ndarray:
    g = np.arange(-2 + step / 2, 2, step)
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, 2.0)], 1)


# 100x100 pixels, f = 100: tan(half field of view) = 0.5, so the camera at the origin looking
# down +z sees x, y in [-1, 1] of the wall at z = 2 (4 of its 16 m^2)
CAM = Camera(width=100, height=100, fx=100.0, fy=100.0, cx=49.5, cy=49.5)


def test_frustum_of_one_view_sees_a_quarter_of_the_wall():
    wall = _mesh(_square(-2, 2, -2, 2, 2.0))
    seen = seen_mask(_wall_points(), wall, CAM, np.eye(4)[None])
    assert abs(seen.mean() - 4 / 16) < 0.01


def test_an_occluder_hides_its_shadow_and_a_view_from_behind_sees_nothing():
    # a 0.5 m square at z = 1 casts a 1 m square shadow on the wall: 3 of 16 m^2 stay seen
    mesh = _mesh(_square(-2, 2, -2, 2, 2.0), _square(0.0, 0.5, 0.0, 0.5, 1.0))
    pts = _wall_points()
    seen = seen_mask(pts, mesh, CAM, np.eye(4)[None])
    assert abs(seen.mean() - 3 / 16) < 0.01
    shadow = (pts[:, 0] > 0.05) & (pts[:, 0] < 0.95) & (pts[:, 1] > 0.05) & (pts[:, 1] < 0.95)
    assert not seen[shadow].any()
    back = np.eye(4)
    back[:3, :3] = np.diag([-1.0, 1.0, -1.0])  # turned round: looks down -z
    assert not seen_mask(pts, mesh, CAM, back[None]).any()
    # two views: the union
    side = np.eye(4)
    side[0, 3] = 1.0
    both = seen_mask(pts, mesh, CAM, np.stack([np.eye(4), side]))
    assert both.sum() > seen.sum() and both[seen].all()

"""Flat same-class pieces joined across a gap no view observed, and kept apart otherwise.

The views are ray-cast from small box meshes (Open3D), independent of the Gaussian renderer:
each pixel's depth is the first hit's camera z and its label the hit triangle's class.
"""

from __future__ import annotations

import numpy as np
import pytest

from sgtool.geometry.camera import Camera
from sgtool.objects.gaps import GapOptions, bridge_samples, flat_axis, gap_votes, join_unseen_gaps
from sgtool.objects.instances import ExtractOptions, extract_instances
from sgtool.objects.views import ViewStack
from sgtool.synth.geometry import MeshBuilder

from ..export.make_run import look_at

NAMES = ["floor", "wall", "ceiling", "rug", "chair", "picture"]
FLOOR, WALL, RUG, CHAIR, PICTURE = 0, 1, 3, 4, 5


def _grid(x, y, z) -> np.ndarray:
    return np.stack(np.meshgrid(x, y, z, indexing="ij"), -1).reshape(-1, 3)


def _raycast(boxes, c2w: np.ndarray, camera: Camera) -> ViewStack:
    """Depth and labels of the floor z = 0 (x, y in [-2, 4]) plus ``boxes`` (class, lo, hi)."""
    import open3d as o3d
    import open3d.core as o3c

    b = MeshBuilder(cell_m=0.5)
    b.face(2, 1, 0.0, np.array([-2.0, -2.0, 0.0]), np.array([4.0, 4.0, 0.0]), FLOOR)
    for c, lo, hi in boxes:
        b.box(lo, hi, c)
    verts, _, tris, tri_labels = b.build()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3c.Tensor(verts.astype(np.float32)), o3c.Tensor(tris.astype(np.uint32)))
    v, u = np.mgrid[0 : camera.height, 0 : camera.width]
    d_cam = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones(u.shape)])
    d_cam = d_cam.reshape(3, -1).T
    depths, labels = [], []
    for pose in c2w:
        d = d_cam @ pose[:3, :3].T
        norm = np.linalg.norm(d, axis=1, keepdims=True)
        rays = np.concatenate([np.broadcast_to(pose[:3, 3], d.shape), d / norm], 1)
        hit = scene.cast_rays(o3c.Tensor(rays.astype(np.float32)))
        t = hit["t_hit"].numpy().astype(np.float64)
        ok = np.isfinite(t)
        depth = np.where(ok, t / norm[:, 0], 0.0)
        prim = hit["primitive_ids"].numpy().astype(np.int64)
        lab = np.where(ok, tri_labels[np.where(ok, prim, 0)], -1)
        depths.append(depth.reshape(camera.height, camera.width).astype(np.float32))
        labels.append(lab.reshape(camera.height, camera.width))
    frames = np.arange(len(c2w))
    return ViewStack(camera, np.asarray(c2w), np.stack(depths), np.stack(labels), frames)


def _down(x: float, y: float, z: float) -> np.ndarray:
    """A camera at (x, y, z) looking straight down."""
    return look_at((x, y, z), (x, y, 0.0), up=(0.0, 1.0, 0.0))


NARROW = Camera(64, 64, 128.0, 128.0, 31.5, 31.5)  # 0.5 m wide at 1 m
WIDE = Camera(64, 64, 16.0, 16.0, 31.5, 31.5)  # 8 m wide at 2 m

# the rug is 2.0 x 1.4 m; the run mapped its two ends (x < 0.6 and x > 1.4), 1 cm up
END_A = _grid(np.arange(0.0, 0.6, 0.02), np.arange(0.0, 1.4, 0.02), [0.01])
END_B = _grid(np.arange(1.4, 2.0, 0.02), np.arange(0.0, 1.4, 0.02), [0.01])
WHOLE_RUG = [(RUG, (0.0, 0.0, 0.0), (2.0, 1.4, 0.01))]
TWO_RUGS = [(RUG, (0.0, 0.0, 0.0), (0.6, 1.4, 0.01)), (RUG, (1.4, 0.0, 0.0), (2.0, 1.4, 0.01))]
#: cameras 1 m above the two ends: each sees a 0.5 m square of its end, never the middle
ENDS_ONLY = np.stack([_down(x, y, 1.0) for x in (0.3, 1.7) for y in (0.3, 0.7, 1.1)])
OVERHEAD = _down(1.0, 0.7, 2.0)[None]


def _join(pieces, views: ViewStack, class_id: int = RUG) -> list[int]:
    pts = np.concatenate(pieces)
    groups, start = [], 0
    for p in pieces:
        groups.append(np.arange(start, start + len(p)))
        start += len(p)
    return sorted(len(g) for g in join_unseen_gaps(pts, groups, class_id, views))


def test_bridge_is_the_plane_between_the_pieces():
    s = bridge_samples(END_A, END_B, 2, GapOptions())
    assert flat_axis(END_A, GapOptions()) == 2
    assert s[:, 0].min() > END_A[:, 0].max() - 0.02 and s[:, 0].max() < 1.4 + 0.02
    assert s[:, 0].min() < 0.6 and s[:, 0].max() > 1.38
    np.testing.assert_allclose(s[:, 2], 0.01)
    assert s[:, 1].min() < 0.03 and s[:, 1].max() > 1.35


def test_a_rug_whose_middle_no_view_saw_is_one_instance():
    views = _raycast(WHOLE_RUG, ENDS_ONLY, NARROW)
    samples = bridge_samples(END_A, END_B, 2, GapOptions())
    n_for, n_against = gap_votes(samples, RUG, views, 0.03)
    assert n_for.sum() == 0 and n_against.sum() == 0  # no view reaches the middle
    assert _join([END_A, END_B], views) == [len(END_A) + len(END_B)]


def test_two_rugs_with_floor_seen_between_stay_apart():
    views = _raycast(TWO_RUGS, OVERHEAD, WIDE)
    n_for, n_against = gap_votes(bridge_samples(END_A, END_B, 2, GapOptions()), RUG, views, 0.03)
    assert np.mean(n_against > n_for) > 0.9  # the floor is there
    assert _join([END_A, END_B], views) == [len(END_A), len(END_B)]
    # the same pieces under a whole rug seen from above (the middle's Gaussians were lost):
    # the views show rug between them, so they are one
    assert _join([END_A, END_B], _raycast(WHOLE_RUG, OVERHEAD, WIDE)) == [len(END_A) + len(END_B)]


def test_two_boards_with_the_floor_seen_through_the_gap_stay_apart():
    """Flat pieces 0.8 m up: the views see the floor *behind* the gap (seen empty)."""
    a = _grid(np.arange(0.0, 0.6, 0.02), np.arange(0.0, 0.6, 0.02), [0.8])
    b = a + [1.0, 0.0, 0.0]
    boards = [(RUG, (0.0, 0.0, 0.78), (0.6, 0.6, 0.8)), (RUG, (1.0, 0.0, 0.78), (1.6, 0.6, 0.8))]
    views = _raycast(boards, _down(0.8, 0.3, 2.5)[None], WIDE)
    n_for, n_against = gap_votes(bridge_samples(a, b, 2, GapOptions()), RUG, views, 0.03)
    assert n_for.sum() == 0 and np.mean(n_against > 0) > 0.9
    assert _join([a, b], views) == [len(a), len(b)]


def test_two_pictures_with_the_wall_seen_between_stay_apart():
    """Coplanar on the wall x = 0 (flat along x), 0.4 m of wall between them in view."""
    a = _grid([0.03], np.arange(0.0, 0.6, 0.02), np.arange(1.0, 1.5, 0.02))
    b = a + [0.0, 1.0, 0.0]
    scene = [
        (WALL, (-0.1, -1.0, 0.0), (0.0, 3.0, 2.5)),
        (PICTURE, (0.0, 0.0, 1.0), (0.03, 0.6, 1.5)),
        (PICTURE, (0.0, 1.0, 1.0), (0.03, 1.6, 1.5)),
    ]
    views = _raycast(scene, look_at((2.0, 0.8, 1.3), (0.0, 0.8, 1.25))[None], WIDE)
    assert _join([a, b], views, PICTURE) == [len(a), len(b)]


def test_with_no_evidence_flat_pieces_join_and_solids_do_not():
    """No view at all: the rug's ends are one rug, but two chairs side by side (30 cm apart,
    not flat) stay two: a gap inside a volume is hidden from every view either way."""
    empty = ViewStack(
        NARROW,
        np.zeros((0, 4, 4)),
        np.zeros((0, 64, 64)),
        np.zeros((0, 64, 64)),
        np.zeros(0, dtype=np.int64),
    )
    assert _join([END_A, END_B], empty) == [len(END_A) + len(END_B)]
    seat = _grid(np.arange(0.0, 0.42, 0.02), np.arange(0.0, 0.42, 0.02), np.arange(0, 0.9, 0.03))
    other = seat + [0.72, 0.0, 0.0]
    assert flat_axis(seat, GapOptions()) is None
    assert _join([seat, other], empty, CHAIR) == [len(seat), len(other)]
    # and two pictures one above the other on different planes (3 cm vs 10 cm off the wall)
    pic = _grid([0.03], np.arange(0.0, 0.6, 0.02), np.arange(1.0, 1.3, 0.02))
    assert _join([pic, pic + [0.07, 0.0, 0.5]], empty, PICTURE) == [len(pic), len(pic)]


@pytest.mark.parametrize(
    ("boxes", "c2w", "camera", "expected"),
    [
        (WHOLE_RUG, ENDS_ONLY, NARROW, 1),
        (TWO_RUGS, OVERHEAD, WIDE, 2),
    ],
)
def test_extract_instances_joins_only_with_the_views_consent(boxes, c2w, camera, expected):
    floor = _grid(np.arange(-1.0, 3.0, 0.05), np.arange(-1.0, 2.4, 0.05), [0.0])
    pts = np.concatenate([END_A, END_B, floor])
    probs = np.zeros((len(pts), len(NAMES)))
    probs[: len(END_A) + len(END_B), RUG] = 1.0
    probs[len(END_A) + len(END_B) :, FLOOR] = 1.0
    args = (pts, np.full(len(pts), 0.005), np.ones(len(pts)), probs, NAMES)
    views = _raycast(boxes, c2w, camera)
    objs = extract_instances(*args, ExtractOptions(eps=0.08, support=False), views=views)
    assert len(objs) == expected
    if expected == 1:
        assert objs[0].aabb.min[0] == pytest.approx(0.0, abs=0.02)
        assert objs[0].aabb.max[0] == pytest.approx(1.98, abs=0.03)
    # without views (or with join_gaps off) nothing is joined
    assert len(extract_instances(*args, ExtractOptions(eps=0.08, support=False))) == 2
    off = ExtractOptions(eps=0.08, support=False, join_gaps=False)
    assert len(extract_instances(*args, off, views=views)) == 2

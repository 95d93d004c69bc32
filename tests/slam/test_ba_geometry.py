"""The geometric BA term (sgtool.slam.ba_geometry) and the guard, on ray-cast depth of a room."""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest
import torch
from torch import Tensor

from sgtool.config import BAConfig, MappingConfig, RenderConfig
from sgtool.geometry.camera import Camera
from sgtool.geometry.se3 import pose_from_quaternion_translation
from sgtool.geometry.warp import backproject
from sgtool.map.gaussian_map import GaussianMap
from sgtool.render import Renderer
from sgtool.slam.ba_geometry import GeoSettings, consistency, depth_view, gauss_newton
from sgtool.slam.bundle_adjustment import bundle_adjust

CAM = Camera(80, 60, 60.0, 60.0, 39.5, 29.5)
K = torch.as_tensor(CAM.K, dtype=torch.float64)
# the room's planes n . x = d (world frame, camera looks along +z): back wall, floor, left
# wall, right wall, ceiling, and a box face in front of the back wall
PLANES = [
    ([0.0, 0.0, 1.0], 3.0),
    ([0.0, 1.0, 0.0], 1.0),
    ([1.0, 0.0, 0.0], -1.0),
    ([1.0, 0.0, 0.0], 0.9),
    ([0.0, 1.0, 0.0], -1.1),
]
BOX = ([0.0, 0.0, 1.0], 2.2, (-0.4, 0.5), (-0.3, 0.6))  # z = 2.2 for x, y in the ranges


@dataclass
class _View:
    frame_index: int
    c2w: Tensor
    rgb: Tensor
    depth: Tensor
    labels: Tensor | None = None
    feature_target: Tensor | None = None


def _pose(axis_angle, t) -> Tensor:
    a = torch.tensor(axis_angle, dtype=torch.float64)
    angle = a.norm()
    q = torch.tensor([1.0, 0, 0, 0], dtype=torch.float64)
    if float(angle) > 0:
        q = torch.cat([torch.cos(angle / 2)[None], torch.sin(angle / 2) * a / angle])
    return pose_from_quaternion_translation(q, torch.tensor(t, dtype=torch.float64))


def _raycast(c2w: Tensor) -> Tensor:
    """[H, W] exact depth (camera z, metres) of the room seen from ``c2w``."""
    v, u = torch.meshgrid(
        torch.arange(CAM.height, dtype=torch.float64),
        torch.arange(CAM.width, dtype=torch.float64),
        indexing="ij",
    )
    rays = torch.stack([(u - CAM.cx) / CAM.fx, (v - CAM.cy) / CAM.fy, torch.ones_like(u)], -1)
    dirs = rays @ c2w[:3, :3].T  # world direction per unit camera z
    o = c2w[:3, 3]
    best = torch.full(u.shape, math.inf, dtype=torch.float64)
    for n, d in PLANES:
        n = torch.tensor(n, dtype=torch.float64)
        s = (d - o @ n) / (dirs @ n)
        best = torch.where((s > 0) & (s < best), s, best)
    n, d, (x0, x1), (y0, y1) = BOX
    s = (d - o[2]) / dirs[..., 2]
    hit = o + s[..., None] * dirs
    on_box = (s > 0) & (hit[..., 0] > x0) & (hit[..., 0] < x1) & (hit[..., 1] > y0)
    on_box &= hit[..., 1] < y1
    best = torch.where(on_box & (s < best), s, best)
    return torch.where(torch.isfinite(best), best, torch.zeros_like(best)).float()


GT = [
    _pose([0.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
    _pose([0.02, 0.06, 0.0], [0.08, -0.03, 0.05]),
    _pose([-0.03, 0.1, 0.02], [0.15, 0.02, 0.1]),
]


def _views() -> list[_View]:
    return [
        _View(5 * k, c.float().clone(), torch.zeros(CAM.height, CAM.width, 3), _raycast(c))
        for k, c in enumerate(GT)
    ]


def _error_mm(a: Tensor, b: Tensor) -> float:
    return 1000.0 * float((a[:3, 3].double() - b[:3, 3].double()).norm())


PAIRS = [(i, j) for i in range(3) for j in range(3) if i != j]


def test_geometric_minimum_is_at_the_true_poses():
    views = [depth_view(v.depth, K, 600, 0.05) for v in _views()]
    settings = GeoSettings()
    # from the truth, Gauss-Newton stays there (the residual's minimum is at the true poses)
    poses, info = gauss_newton(views, GT, PAIRS, CAM, settings, 10)
    for p, g in zip(poses, GT, strict=True):
        assert _error_mm(p, g) < 0.2  # measured <= 0.09 mm (80x60: normals near the creases)
    assert info["loss_before"] < 1e-6  # metres (mean Huber loss); measured 1e-8
    # from 1-2 cm and ~1 degree off it comes back to the truth
    start = [GT[0], GT[1] @ _pose([0.01, -0.015, 0.0], [0.012, -0.008, 0.01]),
             GT[2] @ _pose([0.0, 0.01, 0.02], [-0.01, 0.015, 0.005])]  # fmt: skip
    assert min(_error_mm(s, g) for s, g in zip(start[1:], GT[1:], strict=True)) > 15
    poses, info = gauss_newton(views, start, PAIRS, CAM, settings, 15)
    assert torch.equal(poses[0], GT[0])  # the gauge
    for p, g in zip(poses[1:], GT[1:], strict=True):
        assert _error_mm(p, g) < 0.2, _error_mm(p, g)
    assert info["loss_after"] < 0.01 * info["loss_before"]
    # the held-out measure agrees: better at the truth than at the perturbed start
    at_start = consistency(views, start, PAIRS, CAM, settings, 0.01)
    at_truth = consistency(views, GT, PAIRS, CAM, settings, 0.01)
    assert at_truth["residual_mm"] < 0.1 * at_start["residual_mm"]
    assert at_truth["inlier_share"] > 0.99 > at_start["inlier_share"]


def _ba(views, shift: float = 0.0, step: int = 2, radius_px: float = 1.2, **ba):
    cfg = BAConfig(enabled=True, window=8, **ba)
    renderer = Renderer.from_config(RenderConfig(backend="dense"), "cpu")
    gmap = _map_of(views[0], shift, step, radius_px)
    return bundle_adjust(gmap, views, CAM, cfg, MappingConfig(), renderer, select=False), gmap


def _map_of(view: _View, shift: float, step: int, radius_px: float) -> GaussianMap:
    """Gaussians on view 0's back-projected depth (every ``step``-th pixel, ``radius_px``
    pixels wide), moved ``shift`` metres along the world z axis."""
    d = view.depth[::step, ::step]
    pts = backproject(view.depth, K.float())[::step, ::step][d > 0]
    pts = pts @ view.c2w[:3, :3].T + view.c2w[:3, 3] + torch.tensor([0.0, 0.0, shift])
    radii = radius_px * pts[:, 2] / CAM.fx
    n = len(pts)
    return GaussianMap.from_points(pts, radii, torch.zeros(n, 3), torch.zeros(n, 4), 0.99)


def test_accepted_ba_moves_a_perturbed_pose_to_the_truth():
    views = _views()
    views[1].c2w = (GT[1] @ _pose([0.0, 0.02, 0.0], [0.015, 0.01, -0.01])).float()
    before = _error_mm(views[1].c2w, GT[1])
    gauge = views[0].c2w.clone()
    stats, _ = _ba(views, terms=["geo"], optimise="poses", geo_samples=600)
    assert not stats["reverted"] and stats["geo_steps"] > 0, stats
    assert stats["reason"].startswith("accepted: held-out residual")
    assert stats["guard_after"]["residual_mm"] < stats["guard_before"]["residual_mm"]
    assert torch.equal(views[0].c2w, gauge)
    assert before > 15 and _error_mm(views[1].c2w, GT[1]) < 0.2
    assert _error_mm(views[2].c2w, GT[2]) < 0.2


@pytest.mark.slow  # two render-stage BA calls on the dense renderer: ~10 s idle, a minute busy
def test_guard_reverts_a_ba_that_worsens_held_out_consistency():
    # the render stage alone (no geometric term, any decrease accepted) pulls the poses
    # toward a map that is 5 cm off the observations: the depth maps stop agreeing
    # with each other, the guard sees it on the held-out pixels and reverts everything
    views = _views()
    poses = [v.c2w.clone() for v in views]

    def run(guard: bool):
        for v, p in zip(views, poses, strict=True):
            v.c2w = p.clone()
        return _ba(
            views, shift=0.05, step=3, radius_px=3.5, terms=["depth"], optimise="poses",
            guard=guard, min_gain=0.0, iterations=4, lr_trans=0.01, lr_quat=0.01,
            geo_samples=600, sil_threshold=0.5,
        )  # fmt: skip

    stats, _ = run(guard=False)
    moved = max(_error_mm(v.c2w, p) for v, p in zip(views, poses, strict=True))
    assert not stats["reverted"] and moved > 1.0, stats  # without the guard the poses move
    stats, _ = run(guard=True)
    assert stats["reverted"] and stats["reason"].startswith("guard: held-out residual"), stats
    assert stats["guard_after"]["residual_mm"] > stats["guard_before"]["residual_mm"]
    for v, p in zip(views, poses, strict=True):
        assert torch.equal(v.c2w, p)


# the guard's photometric check: observed colours through the observed depth ----------------
def _textured(c2w: Tensor, depth: Tensor) -> Tensor:
    """[H, W, 3] colour of the room seen from ``c2w`` with ``depth``: a smooth function of the
    world point (periods of 0.2-0.4 m, several pixels at 80x60), so a pose shift shows."""
    pts = backproject(depth.double(), K) @ c2w[:3, :3].T + c2w[:3, 3]
    x, y, z = pts.unbind(-1)
    rgb = torch.stack(
        [
            0.5 + 0.4 * torch.sin(2 * math.pi * (x + 0.5 * z) / 0.3),
            0.5 + 0.4 * torch.sin(2 * math.pi * (y - 0.3 * x) / 0.25),
            0.5 + 0.4 * torch.cos(2 * math.pi * (z + y) / 0.4),
        ],
        -1,
    )
    return torch.where(depth[..., None] > 0, rgb, torch.zeros_like(rgb)).float()


def _textured_views(depth_offset=None) -> list[_View]:
    """The room's views with colour; with ``depth_offset`` [4, 4], view 1's depth map is
    ray-cast from ``GT[1] @ depth_offset`` (a depth camera off the colour camera: the
    colour/depth misregistration or time offset of real RGB-D sensors)."""
    views = []
    for k, c in enumerate(GT):
        depth = _raycast(c)
        rgb = _textured(c, depth)
        if k == 1 and depth_offset is not None:
            depth = _raycast(c @ depth_offset)
        views.append(_View(5 * k, c.float().clone(), rgb, depth))
    return views


def test_guard_accepts_a_ba_that_improves_geometry_and_colour():
    views = _textured_views()
    views[1].c2w = (GT[1] @ _pose([0.0, 0.015, 0.0], [0.012, 0.008, -0.01])).float()
    before = _error_mm(views[1].c2w, GT[1])
    stats, _ = _ba(views, terms=["geo"], optimise="poses", geo_samples=600)
    assert not stats["reverted"], stats
    assert "held-out colour L1" in stats["reason"], stats["reason"]
    g0, g1 = stats["guard_before"], stats["guard_after"]
    assert g1["rgb_l1"] < 0.5 * g0["rgb_l1"], (g0, g1)  # the colours agree better
    assert g1["residual_mm"] < 0.1 * g0["residual_mm"]
    assert before > 15 and _error_mm(views[1].c2w, GT[1]) < 0.2


def test_guard_reverts_a_ba_that_fits_the_depth_camera_off_the_colour_camera():
    # view 1's depth comes from a camera 2 cm beside its colour camera; its pose (and the
    # map, the colour and the ground truth) are the colour camera's. The geometric stage
    # moves view 1 onto the depth camera: the depth maps agree better (held-out residual
    # down), the observed colours less: the photometric check reverts the call
    offset = _pose([0.0, 0.0, 0.0], [0.02, 0.0, 0.0])
    poses = [v.c2w.clone() for v in _textured_views(offset)]

    def run(photo: bool):
        views = _textured_views(offset)
        return _ba(views, terms=["geo"], optimise="poses", geo_samples=600,
                   guard_photo=photo), views  # fmt: skip

    (stats, _), views = run(photo=False)
    assert not stats["reverted"], stats
    assert stats["guard_after"]["residual_mm"] < stats["guard_before"]["residual_mm"]
    moved = _error_mm(views[1].c2w, GT[1])
    assert moved > 10, moved  # towards the depth camera, 20 mm away
    (stats, _), views = run(photo=True)
    assert stats["reverted"], stats
    assert stats["reason"].startswith("guard: held-out colour L1"), stats["reason"]
    assert stats["guard_after"]["rgb_l1"] > stats["guard_before"]["rgb_l1"]
    for v, p in zip(views, poses, strict=True):
        assert torch.equal(v.c2w, p)  # reverted: bit for bit the poses before the call

"""Init from a frame, densification candidates and pruning, on hand-made inputs."""

from __future__ import annotations

import pytest
import torch

from sgtool.geometry.camera import Camera
from sgtool.map.densify import DensifyStrategy
from sgtool.map.gaussian_map import GaussianMap
from sgtool.map.init import gaussians_from_frame
from sgtool.map.prune import PruneStrategy

CAM = Camera(8, 6, 10.0, 12.0, 3.5, 2.5)


def _frame():
    depth = torch.full((6, 8), 2.0)
    depth[0, 0] = 0.0  # invalid
    depth[5, 7] = 4.0
    rgb = torch.rand(6, 8, 3, generator=torch.Generator().manual_seed(0))
    feat = torch.arange(6 * 8 * 2, dtype=torch.float32).reshape(6, 8, 2)
    return rgb, depth, feat


def test_init_backprojects_every_valid_pixel():
    rgb, depth, feat = _frame()
    c2w = torch.eye(4)
    c2w[:3, 3] = torch.tensor([1.0, -2.0, 0.5])
    g = gaussians_from_frame(rgb, depth, feat, CAM, c2w, opacity=0.7, radius_factor=0.8)
    assert len(g) == 6 * 8 - 1
    # pixel (u=7, v=5) with depth 4 -> camera point ((7-3.5)/10*4, (5-2.5)/12*4, 4)
    k = (g.means[:, 2] - 0.5 - 4.0).abs().argmin()
    expect = torch.tensor([(7 - 3.5) / 10 * 4 + 1.0, (5 - 2.5) / 12 * 4 - 2.0, 4.5])
    torch.testing.assert_close(g.means[k], expect)
    assert float(g.radii[k]) == pytest.approx(0.8 * 4.0 / 11.0)
    torch.testing.assert_close(g.rgb[k], rgb[5, 7])
    torch.testing.assert_close(g.embeddings[k], feat[5, 7])
    torch.testing.assert_close(g.opacity, torch.full((len(g),), 0.7))


def test_init_subsample_scales_radius():
    rgb, depth, feat = _frame()
    g = gaussians_from_frame(rgb, depth, feat, CAM, torch.eye(4), subsample=2)
    assert len(g) == 3 * 4 - 1  # (0, 0) is invalid
    assert float(g.radii.min()) == pytest.approx(2 * 2.0 / 11.0)


def test_densify_candidates():
    s = DensifyStrategy(sil_threshold=0.5, depth_error_factor=50.0)
    depth = torch.full((4, 4), 2.0)
    depth[0, 0] = 0.0
    sil = torch.ones(4, 4)
    sil[1, 1] = 0.2  # hole
    sil[0, 0] = 0.0  # hole without depth: never a candidate
    rdepth = depth + 0.001  # median error 1 mm
    rdepth[2, 2] = 2.2  # rendered 20 cm behind: > 50 x 1 mm
    rdepth[3, 3] = 1.8  # rendered 20 cm in front: not a candidate
    cand = s.candidates(sil, rdepth, depth)
    expect = torch.zeros(4, 4, dtype=torch.bool)
    expect[1, 1] = expect[2, 2] = True
    assert torch.equal(cand, expect)


def test_densify_appends_at_candidates():
    rgb, depth, feat = _frame()
    g = gaussians_from_frame(rgb, depth, feat, CAM, torch.eye(4))
    n0 = len(g)
    sil = torch.ones(6, 8)
    sil[2:4, 2:4] = 0.1
    added = DensifyStrategy().step_pre_mapping(
        g, sil, depth.clone(), rgb, depth, feat, CAM, torch.eye(4)
    )
    assert added == 4 and len(g) == n0 + 4


def test_prune_opacity_radius_and_nonfinite():
    means = torch.zeros(5, 3)
    means[4, 0] = float("nan")
    radii = torch.tensor([0.01, 0.01, 0.5, 0.01, 0.01])
    g = GaussianMap.from_points(means, radii, torch.zeros(5, 3), torch.zeros(5, 4), opacity=0.5)
    g.params["opacity_logits"][1] = torch.logit(torch.tensor(0.001))
    removed = PruneStrategy(min_opacity=0.005, max_radius_fraction=0.1).step_post_mapping(g, 2.0)
    assert removed == 3  # low opacity, radius 0.5 > 0.2, NaN mean
    assert len(g) == 2
    torch.testing.assert_close(g.radii, torch.tensor([0.01, 0.01]))

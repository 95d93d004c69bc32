"""The dense oracle and the projection against an independent per-pixel loop (the CUDA-kernel
way of stating the contract: walk the depth-sorted list, skip, stop before T < 1e-4)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sgtool.geometry.camera import Camera
from sgtool.render.bench_scene import random_test_scene
from sgtool.render.dense import render_dense
from sgtool.render.projection import project_gaussians
from sgtool.render.types import ALPHA_MAX, ALPHA_MIN, POWER_MAX, T_MIN


def _loop_render(means, radii, rgb, opacity, feats, cam: Camera, w2c, near=0.01):
    """Per-pixel sequential compositing in float64 numpy, written from the contract only."""
    means, radii, rgb, opacity, feats, w2c = (
        np.asarray(x.detach(), dtype=np.float64) for x in (means, radii, rgb, opacity, feats, w2c)
    )
    p = means @ w2c[:3, :3].T + w2c[:3, 3]
    gs = []
    for i in range(len(means)):
        d = p[i, 2]
        if d < near or radii[i] <= 0:
            continue
        u = cam.fx * p[i, 0] / d + cam.cx
        v = cam.fy * p[i, 1] / d + cam.cy
        gs.append((d, i, u, v, cam.fx * radii[i] / d, cam.fy * radii[i] / d))
    gs.sort(key=lambda g: (g[0], g[1]))  # by depth, ties by index
    chans = np.concatenate([rgb, feats], 1)
    img = np.zeros((cam.height, cam.width, chans.shape[1]))
    depth = np.zeros((cam.height, cam.width))
    sil = np.zeros((cam.height, cam.width))
    stopped = np.zeros((cam.height, cam.width), dtype=bool)
    for y in range(cam.height):
        for x in range(cam.width):
            t = 1.0
            for d, i, u, v, su, sv in gs:
                power = 0.5 * (((x - u) / su) ** 2 + ((y - v) / sv) ** 2)
                if power > POWER_MAX:
                    continue
                a = min(ALPHA_MAX, opacity[i] * math.exp(-power))
                if a < ALPHA_MIN:
                    continue
                if t * (1 - a) < T_MIN:
                    stopped[y, x] = True
                    break
                img[y, x] += a * t * chans[i]
                depth[y, x] += a * t * d
                sil[y, x] += a * t
                t *= 1 - a
    return img, depth, sil, stopped


@pytest.mark.parametrize(("width", "height", "n", "seed"), [(13, 9, 40, 0), (10, 7, 60, 1)])
def test_dense_matches_per_pixel_loop(width, height, n, seed):
    scene = random_test_scene(n, width, height, features=2, seed=seed, dtype=torch.float64)
    out = render_dense(*scene.inputs())
    img, depth, sil, _ = _loop_render(*scene.inputs())
    assert sil.max() > 0.5
    np.testing.assert_allclose(out.rgb.numpy(), img[..., :3], atol=1e-12)
    np.testing.assert_allclose(out.features.numpy(), img[..., 3:], atol=1e-12)
    np.testing.assert_allclose(out.depth.numpy(), depth, atol=1e-12)
    np.testing.assert_allclose(out.silhouette.numpy(), sil, atol=1e-12)


def test_dense_early_termination_matches_loop():
    # many opaque, overlapping Gaussians: most pixels terminate
    scene = random_test_scene(60, 8, 6, features=1, seed=3, opacity=(0.9, 1.0),
                              sigma_px=(3.0, 6.0), dtype=torch.float64)  # fmt: skip
    out = render_dense(*scene.inputs())
    _, depth, sil, stopped = _loop_render(*scene.inputs())
    assert stopped.mean() > 0.5  # most pixels really terminate early
    np.testing.assert_allclose(out.silhouette.numpy(), sil, atol=1e-12)
    np.testing.assert_allclose(out.depth.numpy(), depth, atol=1e-12)


def test_projection_by_hand():
    cam = Camera(40, 30, 50.0, 60.0, 19.5, 14.5)
    w2c = torch.eye(4)
    w2c[:3, 3] = torch.tensor([0.5, -0.25, 1.0])
    means = torch.tensor([[0.5, 0.25, 1.0], [0.0, 0.0, -2.0], [-0.5, 0.25, -0.995]])
    radii = torch.tensor([0.1, 0.1, 0.1])
    proj = project_gaussians(means, radii, cam, w2c, near=0.01)
    # first: camera point (1, 0, 2): u = 50 * 0.5 + 19.5, v = 14.5, sigma = (50, 60) * 0.1 / 2
    torch.testing.assert_close(proj.uv[0], torch.tensor([44.5, 14.5]))
    torch.testing.assert_close(proj.sigma[0], torch.tensor([2.5, 3.0]))
    torch.testing.assert_close(proj.depth[0], torch.tensor(2.0))
    assert float(proj.radii_px[0]) == pytest.approx(9.0)  # 3 sigma of the larger axis
    # second: depth -1 -> culled; third: depth 0.005 < near -> culled
    assert proj.visible.tolist() == [True, False, False]
    assert proj.radii_px[1:].tolist() == [0.0, 0.0]


def test_visibility_uses_the_3_sigma_box():
    cam = Camera(20, 20, 20.0, 20.0, 9.5, 9.5)
    # centre at u = -3.4 with sigma 1 px: box reaches -0.4 >= -0.5 -> visible; at u = -3.6 not
    z = 2.0
    means = torch.tensor([[(-3.4 - 9.5) * z / 20, 0.0, z], [(-3.6 - 9.5) * z / 20, 0.0, z]])
    radii = torch.tensor([z / 20, z / 20])
    proj = project_gaussians(means, radii, cam, torch.eye(4))
    assert proj.visible.tolist() == [True, False]

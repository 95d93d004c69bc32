"""The Renderer handle: resolved once, render_map equals render(*gmap.render_inputs())."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from sgtool.errors import ConfigError
from sgtool.geometry.camera import Camera
from sgtool.map.gaussian_map import GaussianMap
from sgtool.render import Renderer, render, resolve_backend

CAM = Camera(33, 21, 28.0, 28.0, 16.0, 10.5)  # not multiples of 16


def _map(n: int = 40) -> GaussianMap:
    g = torch.Generator().manual_seed(5)
    means = torch.randn(n, 3, generator=g) * 0.3 + torch.tensor([0.0, 0.0, 2.0])
    radii = 0.05 + 0.05 * torch.rand(n, generator=g)
    rgb, emb = torch.rand(n, 3, generator=g), torch.randn(n, 4, generator=g)
    return GaussianMap.from_points(means, radii, rgb, emb, 0.6)


@pytest.mark.parametrize("backend", ["reference", "dense"])
def test_render_map_is_render_of_the_map_inputs(backend):
    gmap = _map()
    w2c = torch.eye(4)
    w2c[0, 3] = 0.05
    r = Renderer.resolve(backend, "cpu", near=0.3)
    out = r.render_map(gmap, CAM, w2c)
    ref = render(*gmap.render_inputs(), CAM, w2c, backend=backend, near=0.3)
    # bitwise by design: render_map calls render() on the same inputs, the same code path
    for name in ("rgb", "depth", "silhouette", "features"):
        assert torch.equal(getattr(out, name), getattr(ref, name)), name
    assert out.features.shape == (21, 33, 4)
    plain = r.render_map(gmap, CAM, w2c, features=False)
    assert plain.features.shape == (21, 33, 0)
    # not bitwise: the reference composites the 3 + F + 2 channels in one matmul, so F changes
    # the BLAS kernel and its summation order (1 ulp on an AVX2 host); float32 sums of < 1
    for name in ("rgb", "depth", "silhouette"):
        torch.testing.assert_close(getattr(plain, name), getattr(ref, name), atol=1e-6, rtol=1e-5)
    # the near plane is the handle's: a farther one culls more
    far = Renderer.resolve(backend, "cpu", near=2.0).render_map(gmap, CAM, w2c)
    assert float(far.silhouette.sum()) < float(out.silhouette.sum())


def test_resolve_once_and_from_config():
    from sgtool.config import RenderConfig

    r = Renderer.resolve("auto", "cpu")
    assert r.backend == resolve_backend("auto", "cpu") != "auto"
    assert r.near == 0.01 and r.device == torch.device("cpu")
    c = Renderer.from_config(RenderConfig(backend="reference", near=0.2), "cpu")
    assert (c.backend, c.near) == ("reference", 0.2)
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.near = 1.0  # type: ignore[misc]
    with pytest.raises(ConfigError, match="unknown render backend 'fast'"):
        Renderer.resolve("fast", "cpu")

"""The gsplat CUDA backend against the torch reference (skipped without CUDA and gsplat).

gsplat projects with the full EWA Jacobian and has no 3-sigma cut, so the scene keeps
Gaussians near the optical axis and opacities below 0.34 (then opacity * exp(-4.5) < 1/255 and
both backends cover the same pixels); tolerances are loose accordingly.
"""

from __future__ import annotations

import pytest
import torch

from sgtool.render import gsplat_backend, render, resolve_backend
from sgtool.render.bench_scene import random_test_scene

pytestmark = [
    pytest.mark.cuda,
    pytest.mark.skipif(not gsplat_backend.is_available(), reason="needs CUDA and gsplat"),
]

OUTPUTS = ("rgb", "depth", "silhouette", "features")


def _scene():
    return random_test_scene(
        400, 64, 48, 6, seed=0, sigma_px=(0.8, 2.5), opacity=(0.1, 0.33), margin_px=0.0,
        behind=0.0, device="cuda",
    )  # fmt: skip


def _run(backend):
    s = _scene().requires_grad_()
    out = render(*s.inputs(), backend=backend)
    g = torch.Generator(device="cuda").manual_seed(0)
    loss = sum((getattr(out, k) * torch.rand(getattr(out, k).shape, generator=g, device="cuda"))
               .sum() for k in OUTPUTS)  # fmt: skip
    grads = torch.autograd.grad(loss, [s.means, s.radii, s.rgb, s.opacity, s.features, s.w2c])
    return out, grads


def test_auto_picks_gsplat_on_cuda():
    assert resolve_backend("auto", "cuda") == "gsplat"


def test_gsplat_close_to_reference_values_and_gradients():
    out_g, grads_g = _run("gsplat")
    out_r, grads_r = _run("reference")
    assert out_g.rgb.shape == out_r.rgb.shape == (48, 64, 3)
    assert out_g.features.shape == (48, 64, 6)
    for k in OUTPUTS:
        a, b = getattr(out_g, k), getattr(out_r, k)
        scale = float(b.abs().max())
        assert float((a - b).abs().mean()) < 0.01 * scale, k
    for gg, gr in zip(grads_g, grads_r, strict=True):
        cos = torch.nn.functional.cosine_similarity(gg.flatten(), gr.flatten(), dim=0)
        assert float(cos) > 0.95

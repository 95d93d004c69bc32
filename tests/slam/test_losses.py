"""Loss terms on known inputs, compared against hand computations and sgtool.eval."""

from __future__ import annotations

import math

import pytest
import torch

from sgtool.metrics.image import ssim as eval_ssim
from sgtool.slam.losses import (
    cross_entropy_loss,
    feature_l1_loss,
    l1_loss,
    rgb_mapping_loss,
    ssim,
    ssim_conv,
    tracking_loss,
)


def test_l1_masked_mean():
    pred = torch.tensor([[0.0, 1.0], [2.0, 4.0]])
    target = torch.tensor([[1.0, 1.0], [0.0, 0.0]])
    assert float(l1_loss(pred, target)) == pytest.approx((1 + 0 + 2 + 4) / 4)
    mask = torch.tensor([[True, False], [True, False]])
    assert float(l1_loss(pred, target, mask)) == pytest.approx((1 + 2) / 2)
    assert float(l1_loss(pred, target, torch.zeros(2, 2, dtype=torch.bool))) == 0.0
    # channels are averaged: |[1, 3]| -> 2
    assert float(l1_loss(torch.tensor([[[1.0, 3.0]]]), torch.zeros(1, 1, 2))) == pytest.approx(2.0)


def test_ssim_matches_eval_and_is_one_for_identical():
    g = torch.Generator().manual_seed(0)
    a = torch.rand(24, 30, 3, generator=g)
    b = (a + 0.3 * torch.randn(24, 30, 3, generator=g)).clamp(0, 1)
    assert float(ssim(a, a)) == pytest.approx(1.0, abs=1e-6)
    assert float(ssim(a, b)) == pytest.approx(eval_ssim(b, a), abs=1e-4)
    assert float(ssim(a, b)) < 0.9


@pytest.mark.parametrize("shape", [(24, 30), (11, 11), (120, 160), (37, 53)])
def test_banded_ssim_matches_conv2d_values_and_gradients(shape):
    """The matmul SSIM against the grouped-conv2d form, float64 (rounding-level agreement)."""
    g = torch.Generator().manual_seed(sum(shape))
    a = torch.rand(*shape, 3, generator=g, dtype=torch.float64)
    b = (a + 0.2 * torch.randn(*shape, 3, generator=g, dtype=torch.float64)).clamp(0, 1)
    pa = a.clone().requires_grad_(True)
    pc = a.clone().requires_grad_(True)
    va, vc = ssim(pa, b), ssim_conv(pc, b)
    up = float(torch.rand((), generator=g, dtype=torch.float64)) + 0.5  # random upstream grad
    (va * up).backward()
    (vc * up).backward()
    torch.testing.assert_close(va, vc, rtol=0, atol=1e-12)
    torch.testing.assert_close(pa.grad, pc.grad, rtol=1e-9, atol=1e-14)
    assert float(pa.grad.abs().sum()) > 0
    # float32 (what SLAM uses) within rounding of the float64 value
    assert float(ssim(a.float(), b.float())) == pytest.approx(float(va), abs=1e-5)


def test_ssim_smaller_than_its_window_is_an_error():
    with pytest.raises(ValueError, match="smaller than the 11x11 window"):
        ssim(torch.rand(10, 30, 3), torch.rand(10, 30, 3))


def test_rgb_mapping_loss_combination():
    g = torch.Generator().manual_seed(1)
    a = torch.rand(16, 16, 3, generator=g)
    b = torch.rand(16, 16, 3, generator=g)
    expect = 0.8 * float((a - b).abs().mean()) + 0.2 * (1 - float(ssim(a, b)))
    assert float(rgb_mapping_loss(a, b, None, 0.2)) == pytest.approx(expect, rel=1e-5)
    assert float(rgb_mapping_loss(a, b, None, 0.0)) == pytest.approx(float((a - b).abs().mean()))


def test_cross_entropy_known_value_and_ignore():
    logits = torch.tensor([[[2.0, 0.0], [0.0, 0.0]]])  # [1, 2, 2]
    labels = torch.tensor([[0, -1]])
    expect = -math.log(math.exp(2) / (math.exp(2) + 1))
    assert float(cross_entropy_loss(logits, labels)) == pytest.approx(expect)
    labels = torch.tensor([[0, 1]])
    expect2 = (expect + math.log(2)) / 2
    assert float(cross_entropy_loss(logits, labels)) == pytest.approx(expect2)
    assert float(cross_entropy_loss(logits, torch.full((1, 2), -1))) == 0.0


def test_feature_and_tracking_loss():
    f = torch.zeros(2, 2, 4)
    t = torch.ones(2, 2, 4)
    mask = torch.tensor([[True, True], [False, False]])
    assert float(feature_l1_loss(f, t, mask)) == pytest.approx(1.0)
    rgb = torch.zeros(2, 2, 3)
    trgb = torch.full((2, 2, 3), 0.5)
    depth = torch.ones(2, 2)
    tdepth = torch.full((2, 2), 1.2)
    val = tracking_loss(rgb, depth, trgb, tdepth, mask, 0.5, 1.0)
    assert float(val) == pytest.approx(0.5 * 0.5 + 1.0 * 0.2)


def test_losses_are_differentiable():
    a = torch.rand(12, 12, 3, requires_grad=True)
    b = torch.rand(12, 12, 3)
    rgb_mapping_loss(a, b, torch.ones(12, 12, dtype=torch.bool)).backward()
    assert (
        a.grad is not None and bool(torch.isfinite(a.grad).all()) and float(a.grad.abs().sum()) > 0
    )

"""Fused native losses and FusedAdam (sgtool.slam.fused) against torch autograd.

The oracle is sgtool.slam.losses evaluated in float64 on the same (float32) inputs; the
fused float32 kernels must agree within VALUE_RTOL (loss) and GRAD_RTOL (gradient, max abs
error over max abs gradient). Measured: losses ~1e-7 relative, L1 gradients ~1e-7, SSIM
gradients ~1e-6 (torch's own float32 SSIM gradient is ~2e-6 from float64).
"""

from __future__ import annotations

import math

import pytest
import torch

from sgtool.render import native_build
from sgtool.slam import fused, losses

if native_build.compiler() is None:
    pytest.skip("no C++ compiler: the native kernels cannot be built", allow_module_level=True)

VALUE_RTOL = 1e-6
GRAD_RTOL = 1e-5
#: SSIM is ~1 and summed from float32 window sums: its absolute error is ~2e-7 (torch's too)
SSIM_ATOL = 1e-6


@pytest.fixture(scope="module", autouse=True)
def _built():
    # with a compiler present the kernels must build and load: failing here is a real failure
    assert fused.native_available()


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    """max |a - b| / max |b| (0 when both are 0)."""
    scale = float(b.abs().max())
    err = float((a.double() - b.double()).abs().max())
    return err / scale if scale > 0 else err


def _compare(fused_fn, torch_fn, preds, others, weight=1.0, abs_tol=1e-12):
    """Loss values and gradients (w.r.t. preds) of fused_fn (float32) and torch_fn (float64);
    the loss is multiplied by ``weight`` before backward (the backward scales its gradient)."""
    a = [p.clone().requires_grad_(True) for p in preds]
    la = fused_fn(*a, *others)
    (la * weight).backward()
    b = [p.double().requires_grad_(True) for p in preds]
    lb = torch_fn(*b, *[o.double() if o.is_floating_point() else o for o in others])
    (lb * weight).backward()
    assert la.dtype == torch.float32 and la.ndim == 0
    la, lb = float(la.detach()), float(lb.detach())
    assert math.isclose(la, lb, rel_tol=VALUE_RTOL, abs_tol=abs_tol), (la, lb)
    for pa, pb in zip(a, b, strict=True):
        assert _rel(pa.grad, pb.grad) < GRAD_RTOL
    return la, [p.grad for p in a]


def _count(mask, h: int, w: int) -> int:
    return h * w if mask is None else int(mask.sum())


def _masks(h: int, w: int, g: torch.Generator):
    return {
        "random": torch.rand(h, w, generator=g) > 0.3,
        "none": None,
        "all": torch.ones(h, w, dtype=torch.bool),
        "empty": torch.zeros(h, w, dtype=torch.bool),
    }


@pytest.mark.parametrize("channels", [0, 1, 3, 16, 17])
@pytest.mark.parametrize("size", [(1, 1), (3, 5), (37, 53), (116, 156)])
def test_l1_matches_torch(channels, size):
    h, w = size
    g = _gen(channels * 100 + h)
    shape = (h, w) if channels == 0 else (h, w, channels)
    pred, target = torch.rand(shape, generator=g), torch.rand(shape, generator=g)
    for mask in _masks(h, w, g).values():
        la, (grad,) = _compare(
            lambda p, t, m=mask: fused.l1_loss(p, t, m),
            lambda p, t, m=mask: losses.l1_loss(p, t, m),
            [pred],
            [target],
            weight=0.7,
        )
        if _count(mask, h, w) == 0:  # empty mask: loss 0, gradient 0 (as torch)
            assert la == 0.0 and not grad.any()
        else:
            assert la > 0 and grad.abs().max() > 0
            if h * w > 100:
                assert 0.3 < la < 0.37  # mean |U - U'| = 1/3


def test_l1_gradient_is_torch_float32_bitwise():
    """With weight 1 the gradient is ±(1 / count) / C exactly as torch's autograd forms it."""
    g = _gen(3)
    pred, target = torch.rand(29, 31, 3, generator=g), torch.rand(29, 31, 3, generator=g)
    mask = torch.rand(29, 31, generator=g) > 0.5
    a, b = pred.clone().requires_grad_(), pred.clone().requires_grad_()
    fused.l1_loss(a, target, mask).backward()
    losses.l1_loss(b, target, mask).backward()
    assert torch.equal(a.grad, b.grad)


def test_l1_nan_outside_mask_propagates_like_torch():
    pred, target = torch.rand(12, 14), torch.rand(12, 14)
    mask = torch.ones(12, 14, dtype=torch.bool)
    mask[0, 0] = False
    pred[0, 0] = math.nan
    assert math.isnan(float(fused.l1_loss(pred, target, mask)))
    assert math.isnan(float(losses.l1_loss(pred, target, mask)))


@pytest.mark.parametrize("size", [(1, 2), (7, 9), (120, 160), (116, 156)])
def test_tracking_loss_matches_torch(size):
    h, w = size
    g = _gen(h * w)
    rgb, trgb = torch.rand(h, w, 3, generator=g), torch.rand(h, w, 3, generator=g)
    depth, tdepth = 3 * torch.rand(h, w, generator=g), 3 * torch.rand(h, w, generator=g)
    for mask in _masks(h, w, g).values():
        la, _grads = _compare(
            lambda r, d, tr, td, m=mask: fused.tracking_loss(r, d, tr, td, m, 0.5, 1.0),
            lambda r, d, tr, td, m=mask: losses.tracking_loss(r, d, tr, td, m, 0.5, 1.0),
            [rgb, depth],
            [trgb, tdepth],
        )
        assert (la == 0.0) == (_count(mask, h, w) == 0)


def test_tracking_loss_through_a_graph():
    """Predictions that are not leaves (depth / silhouette, as the tracker forms them)."""
    g = _gen(5)
    rgb, trgb = torch.rand(20, 30, 3, generator=g), torch.rand(20, 30, 3, generator=g)
    d, sil, td = (
        torch.rand(20, 30, generator=g),
        torch.rand(20, 30, generator=g),
        torch.rand(20, 30),
    )
    mask = sil > 0.4
    grads = []
    for fn, dtype in ((fused.tracking_loss, torch.float32), (losses.tracking_loss, torch.float64)):
        dd = d.to(dtype, copy=True).requires_grad_()
        s = sil.to(dtype, copy=True).requires_grad_()
        rdepth = dd / s.clamp_min(1e-3)
        fn(rgb.to(dtype), rdepth, trgb.to(dtype), td.to(dtype), mask, 0.5, 1.0).backward()
        grads.append((dd.grad, s.grad))
    for a, b in zip(grads[0], grads[1], strict=True):
        assert _rel(a, b) < GRAD_RTOL


@pytest.mark.parametrize("size", [(11, 11), (12, 13), (37, 53), (120, 160), (116, 156)])
@pytest.mark.parametrize("ssim_lambda", [0.2, 1.0])
def test_rgb_mapping_loss_matches_torch(size, ssim_lambda):
    h, w = size
    g = _gen(h + w)
    pred = torch.rand(h, w, 3, generator=g)
    target = (pred + 0.1 * torch.randn(h, w, 3, generator=g)).clamp(0, 1)
    for name, mask in _masks(h, w, g).items():
        la, (grad,) = _compare(
            lambda p, t, m=mask: fused.rgb_mapping_loss(p, t, m, ssim_lambda),
            lambda p, t, m=mask: losses.rgb_mapping_loss(p, t, m, ssim_lambda),
            [pred],
            [target],
            weight=2.0,
            abs_tol=SSIM_ATOL,
        )
        if name == "empty":  # every pixel replaced by the target: SSIM 1, loss 0, no gradient
            assert abs(la) < 1e-6 and not grad.any()
        else:
            assert la > 0.01


def test_rgb_mapping_loss_reuses_its_scratch_without_carrying_anything_over():
    # the kernel keeps its buffers between calls (per thread): a call after calls at other
    # sizes (a transposed shape with the same pixel count moves the zero padding), without a
    # gradient, or with NaN predictions must give bitwise the result of the first call
    def run(h, w, seed, grad=True, nan=False):
        g = _gen(seed)
        pred = torch.rand(h, w, 3, generator=g)
        if nan:
            pred[::3] = float("nan")
        pred.requires_grad_(grad)
        target = (pred.detach() + 0.1 * torch.randn(h, w, 3, generator=g)).clamp(0, 1)
        mask = torch.rand(h, w, generator=g) > 0.3
        loss = fused.rgb_mapping_loss(pred, target, mask, 0.2)
        if not grad:
            return loss.detach(), None
        loss.backward()
        return loss.detach(), pred.grad

    first = run(24, 40, 5)
    for h, w, grad, nan in ((40, 24, True, True), (24, 40, False, False), (12, 13, True, True)):
        run(h, w, 6, grad, nan)
        again = run(24, 40, 5)
        assert torch.equal(again[0], first[0]) and torch.equal(again[1], first[1])
    assert first[1].abs().sum() > 0


def test_rgb_mapping_loss_without_ssim_is_l1():
    g = _gen(9)
    pred, target = torch.rand(5, 6, 3, generator=g), torch.rand(5, 6, 3, generator=g)
    mask = torch.rand(5, 6, generator=g) > 0.5
    got = fused.rgb_mapping_loss(pred, target, mask, 0.0)
    assert math.isclose(float(got), float(losses.l1_loss(pred, target, mask)), rel_tol=1e-6)


@pytest.mark.parametrize("size", [(10, 40), (40, 10), (3, 3)])
def test_rgb_mapping_loss_rejects_images_smaller_than_the_window(size):
    pred = torch.rand(*size, 3)
    with pytest.raises(ValueError, match="at least 11x11"):
        fused.rgb_mapping_loss(pred, pred, None, 0.2)


def test_mapping_loss_terms_match_the_separate_losses():
    g = _gen(11)
    h, w, f = 33, 41, 16
    rgb, trgb = torch.rand(h, w, 3, generator=g), torch.rand(h, w, 3, generator=g)
    d, td = torch.rand(h, w, generator=g), torch.rand(h, w, generator=g)
    feat, tfeat = torch.rand(h, w, f, generator=g), torch.rand(h, w, f, generator=g)
    valid = td > 0.2
    fmask = valid & (torch.rand(h, w, generator=g) > 0.5)
    terms = fused.mapping_loss_terms(rgb, d, trgb, td, valid, 0.2, feat, tfeat, fmask)
    want = {
        "rgb": losses.rgb_mapping_loss(rgb.double(), trgb.double(), valid, 0.2),
        "depth": losses.l1_loss(d.double(), td.double(), valid),
        "feature": losses.feature_l1_loss(feat.double(), tfeat.double(), fmask),
    }
    assert set(terms) == set(want)
    for k, v in want.items():
        assert math.isclose(float(terms[k]), float(v), rel_tol=VALUE_RTOL), k


def _semantic_inputs(h: int, w: int, f: int, c: int, g: torch.Generator, mask: str = "random"):
    """Rendered features, their target, labels (-1 on ~20 % of pixels), valid depth and a
    Linear(f -> c) head with logits of a few units (as SLAM's prototype head)."""
    feat = torch.randn(h, w, f, generator=g)
    target = torch.randn(h, w, f, generator=g)
    labels = torch.randint(0, c, (h, w), generator=g)
    labels[torch.rand(h, w, generator=g) < 0.2] = -1
    valid = {
        "random": torch.rand(h, w, generator=g) > 0.3,
        "all": torch.ones(h, w, dtype=torch.bool),
        "empty": torch.zeros(h, w, dtype=torch.bool),
    }[mask]
    head = torch.nn.Linear(f, c)
    with torch.no_grad():
        head.weight.copy_(torch.randn(c, f, generator=g) * 2.0)
        head.bias.copy_(torch.randn(c, generator=g))
    return feat, target, labels, valid, head


def _semantic_oracle(feat, target, labels, valid, head, wf, wc):
    """The mapper's torch formulation (sgtool.slam.losses) in float64."""
    h64 = torch.nn.Linear(head.in_features, head.out_features, dtype=torch.float64)
    with torch.no_grad():
        h64.weight.copy_(head.weight.double())
        h64.bias.copy_(head.bias.double())
    f64 = feat.double().requires_grad_(True)
    feature = losses.feature_l1_loss(f64, target.double(), (labels >= 0) & valid)
    ce = losses.cross_entropy_loss(h64(f64), torch.where(valid, labels, -1))
    (wf * feature + wc * ce).backward()
    return float(feature.detach()), float(ce.detach()), f64.grad, h64.weight.grad, h64.bias.grad


@pytest.mark.parametrize("size", [(1, 1), (7, 9), (120, 160)])
@pytest.mark.parametrize("mask", ["random", "all", "empty"])
@pytest.mark.parametrize("weights", [(0.01, 0.01), (1.0, 0.5)])
@pytest.mark.parametrize("head", [(16, 13), (16, 16), (16, 17), (5, 3)])
def test_semantic_loss_matches_torch(size, mask, weights, head):
    """Value, the two terms and the gradients of features, head weight and bias (and a
    non-unit upstream gradient) against torch autograd in float64; heads of 16 features and
    up to 16 classes take the AVX2 path, the others the generic loop."""
    h, w = size
    g = _gen(h * 1000 + w)
    feat, target, labels, valid, head = _semantic_inputs(h, w, *head, g, mask)
    wf, wc = weights
    fe = feat.clone().requires_grad_(True)
    total, feature, ce = fused.semantic_loss(fe, target, labels, valid, head, wf, wc)
    (total * 3.0).backward()
    want_f, want_ce, g_feat, g_w, g_b = _semantic_oracle(feat, target, labels, valid, head, wf, wc)
    assert total.dtype == torch.float32 and total.ndim == 0
    assert math.isclose(float(feature), want_f, rel_tol=VALUE_RTOL, abs_tol=1e-12)
    assert math.isclose(float(ce), want_ce, rel_tol=VALUE_RTOL, abs_tol=1e-12)
    assert math.isclose(float(total), wf * want_f + wc * want_ce, rel_tol=VALUE_RTOL, abs_tol=1e-12)
    for got, want in ((fe.grad, g_feat), (head.weight.grad, g_w), (head.bias.grad, g_b)):
        assert _rel(got, 3.0 * want) < GRAD_RTOL
    if mask == "empty":
        assert float(total) == 0.0 and not fe.grad.any() and not head.weight.grad.any()


def test_semantic_loss_without_bias_and_frozen_head():
    g = _gen(21)
    feat, target, labels, valid, head = _semantic_inputs(30, 40, 16, 5, g)
    nobias = torch.nn.Linear(16, 5, bias=False)
    with torch.no_grad():
        nobias.weight.copy_(head.weight)
        head.bias.zero_()
    nobias.weight.requires_grad_(False)
    fe = feat.clone().requires_grad_(True)
    total, _, _ = fused.semantic_loss(fe, target, labels, valid, nobias, 0.1, 0.2)
    total.backward()
    assert nobias.weight.grad is None
    _, _, g_feat, _, _ = _semantic_oracle(feat, target, labels, valid, head, 0.1, 0.2)
    assert _rel(fe.grad, g_feat) < GRAD_RTOL


def test_semantic_loss_rejects_a_label_beyond_the_head():
    g = _gen(22)
    feat, target, labels, valid, head = _semantic_inputs(8, 8, 16, 4, g, "all")
    labels[3, 3] = 4
    with pytest.raises(ValueError, match="label is >= the classifier's 4 classes"):
        fused.semantic_loss(feat, target, labels, valid, head)


def test_semantic_loss_float64_runs_torch():
    g = _gen(23)
    feat, target, labels, valid, head = _semantic_inputs(9, 12, 16, 6, g)
    head = head.double()
    total, feature, ce = fused.semantic_loss(feat.double(), target.double(), labels, valid, head)
    want = losses.cross_entropy_loss(head(feat.double()), torch.where(valid, labels, -1))
    assert total.dtype == torch.float64 and torch.equal(ce, want)


def test_fallback_to_torch_off_cpu_float32(monkeypatch):
    """float64 inputs, or no library, run the torch functions (same graph, same values)."""
    g = _gen(13)
    pred, target = torch.rand(16, 18, 3, generator=g), torch.rand(16, 18, 3, generator=g)
    got = fused.rgb_mapping_loss(pred.double(), target.double(), None, 0.2)
    assert got.dtype == torch.float64
    assert torch.equal(got, losses.rgb_mapping_loss(pred.double(), target.double(), None, 0.2))
    native = fused.rgb_mapping_loss(pred, target, None, 0.2)
    monkeypatch.setitem(fused._state, "lib", None)
    assert not fused.native_available()
    slow = fused.rgb_mapping_loss(pred, target, None, 0.2)
    assert torch.equal(slow, losses.rgb_mapping_loss(pred, target, None, 0.2))
    assert math.isclose(float(native), float(slow), rel_tol=1e-5)


def _run_all(threads: int):
    torch.set_num_threads(threads)
    g = _gen(17)
    h, w = 120, 160
    pred = torch.rand(h, w, 3, generator=g).requires_grad_()
    target = torch.rand(h, w, 3, generator=g)
    depth = torch.rand(h, w, generator=g).requires_grad_()
    feat = torch.rand(h, w, 16, generator=g).requires_grad_()
    mask = torch.rand(h, w, generator=g) > 0.3
    vals = [
        fused.rgb_mapping_loss(pred, target, mask, 0.2),
        fused.tracking_loss(pred, depth, target, target[..., 0], mask),
        fused.l1_loss(feat, torch.zeros_like(feat), mask),
    ]
    _, ftarget, labels, valid, head = _semantic_inputs(h, w, 16, 13, g)
    vals.append(fused.semantic_loss(feat, ftarget, labels, valid, head, 0.5, 0.5)[0])
    sum(vals).backward()
    p = torch.randn(50_000, 16, generator=g)
    opt = fused.FusedAdam([p], lr=1e-2)
    for _ in range(3):
        p.grad = torch.randn(50_000, 16, generator=g)
        opt.step()
    return [v.detach() for v in vals] + [
        pred.grad,
        depth.grad,
        feat.grad,
        head.weight.grad,
        head.bias.grad,
        p.detach(),
    ]


def test_bitwise_deterministic_for_any_thread_count():
    before = torch.get_num_threads()
    try:
        one, two, again = _run_all(1), _run_all(2), _run_all(2)
    finally:
        torch.set_num_threads(before)
    for a, b, c in zip(one, two, again, strict=True):
        assert torch.equal(a, b) and torch.equal(b, c)


def _adam_pair(sizes, lrs, seed=0):
    g = _gen(seed)
    ps = [torch.randn(s, generator=g) for s in sizes]
    qs = [p.clone() for p in ps]
    groups_a = [{"params": [p], "lr": lr} for p, lr in zip(ps, lrs, strict=True)]
    groups_b = [{"params": [q], "lr": lr} for q, lr in zip(qs, lrs, strict=True)]
    return ps, qs, torch.optim.Adam(groups_a), fused.FusedAdam(groups_b), g


def test_fused_adam_matches_torch_over_20_steps_with_lr_changes():
    # the mapper's groups (means, log_radii, rgb, opacity, embeddings) plus a tracker pose
    sizes = [(30_011, 3), (30_011,), (30_011, 3), (30_011,), (30_011, 16), (4,), (3,)]
    lrs = [1e-4, 1e-3, 2.5e-3, 5e-2, 5e-3, 2e-3, 1e-3]
    ps, qs, a, b, g = _adam_pair(sizes, lrs)
    init = [p.clone() for p in ps]
    sched_a = torch.optim.lr_scheduler.ExponentialLR(a, 0.95)
    sched_b = torch.optim.lr_scheduler.ExponentialLR(b, 0.95)
    for it in range(20):
        scale = 10.0 ** (it % 4 - 2)  # gradients from 1e-2 to 10
        for p, q in zip(ps, qs, strict=True):
            grad = scale * torch.randn(p.shape, generator=g)
            p.grad, q.grad = grad.clone(), grad.clone()
        if it == 7:  # a missing gradient: that parameter is skipped (its step count too)
            ps[1].grad = qs[1].grad = None
        a.step()
        b.step()
        sched_a.step()
        sched_b.step()
        if it % 5 == 4:  # the tracker's backtracking shortens the steps by hand
            for ga, gb in zip(a.param_groups, b.param_groups, strict=True):
                ga["lr"] *= 0.5
                gb["lr"] *= 0.5
    assert [gr["lr"] for gr in a.param_groups] == [gr["lr"] for gr in b.param_groups]
    assert a.state[ps[1]]["step"] == 19
    for p, q, p0, lr in zip(ps, qs, init, lrs, strict=True):
        assert a.state[p]["step"] == b.state[q]["step"]
        assert (q - p0).abs().max() > lr  # the parameters moved (steps are ~lr each)
        # rounding differences only: m and v are torch's bitwise except on torch's scalar tail
        # elements, p differs in ~0.02 % of the elements by an ulp (torch's vector sqrt)
        for key in ("exp_avg", "exp_avg_sq"):
            assert _rel(b.state[q][key], a.state[p][key]) < 1e-6
        assert _rel(q, p) < 1e-6


def test_fused_adam_moves_the_parameters_like_adam():
    """First step: exactly lr * sign(grad) (bias-corrected m / sqrt(v)), as Adam's."""
    p = torch.zeros(1000)
    opt = fused.FusedAdam([p], lr=0.01)
    p.grad = torch.linspace(-1, 1, 1000)
    opt.step()
    expect = -0.01 * torch.sign(torch.linspace(-1, 1, 1000))
    assert torch.allclose(p, expect, rtol=1e-5, atol=1e-9)
    opt.zero_grad(set_to_none=True)
    assert p.grad is None


def test_fused_adam_non_contiguous_and_float64_use_torch():
    g = _gen(23)
    base = torch.randn(40, 6, generator=g)
    p = base.t()  # non-contiguous: the torch path
    p64 = torch.randn(50, generator=g, dtype=torch.float64)
    ref, ref64 = p.clone(), p64.clone()
    a = torch.optim.Adam([ref, ref64], lr=1e-2)
    b = fused.FusedAdam([p, p64], lr=1e-2)
    for _ in range(5):
        grad, grad64 = torch.randn(p.shape, generator=g), torch.randn(50, generator=g).double()
        ref.grad, p.grad, ref64.grad, p64.grad = grad, grad.clone(), grad64, grad64.clone()
        a.step()
        b.step()
    assert torch.equal(ref, p) and torch.equal(ref64, p64)


def test_bench_losses_cli_rows():
    import json

    from typer.testing import CliRunner

    from sgtool.cli import app

    args = ["bench", "losses", "--resolution", "24x17", "--gaussians", "300", "--repeats", "3"]
    result = CliRunner().invoke(app, [*args, "--json"])
    assert result.exit_code == 0, result.output
    rows = [json.loads(line) for line in result.output.strip().splitlines()]
    cases = ["tracking_loss", "rgb_mapping_loss", "depth_l1", "feature_l1_f16",
             "semantic_loss_f16_c13", "adam_step"]  # fmt: skip
    assert [r["case"] for r in rows] == cases
    assert [r["size"] for r in rows] == ["24x17"] * 5 + ["300 gaussians"]
    for r in rows:
        assert r["torch_ms"] > 0 and r["fused_ms"] > 0 and r["native"] and r["repeats"] == 3
        assert r["speedup"] == pytest.approx(r["torch_ms"] / r["fused_ms"], rel=0.02)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--resolution", "160"], "is not WxH"),
        (["--resolution", "10x120"], "at least 11"),
        (["--gaussians", "0"], "--gaussians must be at least 1"),
        (["--repeats", "0"], "--repeats must be at least 1"),
    ],
)
def test_bench_losses_cli_rejects_bad_options(args, message):
    from typer.testing import CliRunner

    from sgtool.cli import app
    from sgtool.errors import ConfigError

    result = CliRunner().invoke(app, ["bench", "losses", *args])
    assert isinstance(result.exception, ConfigError)
    assert message in str(result.exception)


def test_backward_twice_with_retain_graph_accumulates():
    """The backward hands out the saved gradient itself when the upstream gradient is 1; a
    retained graph must still give the same gradient on every call (3 calls = 3x)."""
    g = _gen(29)
    pred, target = torch.rand(20, 22, 3, generator=g), torch.rand(20, 22, 3, generator=g)
    mask = torch.rand(20, 22, generator=g) > 0.5
    for fn in (
        lambda p: fused.l1_loss(p, target, mask),
        lambda p: fused.rgb_mapping_loss(p, target, mask, 0.2),
        lambda p: fused.tracking_loss(p, p[..., 0], target, target[..., 1], mask),
    ):
        once = pred.clone().requires_grad_()
        fn(once).backward()
        thrice = pred.clone().requires_grad_()
        loss = fn(thrice)
        for _ in range(3):
            loss.backward(retain_graph=True)
        assert torch.allclose(thrice.grad, 3 * once.grad, rtol=1e-6, atol=0)
        assert once.grad.abs().max() > 0

"""The tiled torch reference backend against the dense oracle, finite differences and hand math."""

from __future__ import annotations

import math

import pytest
import torch

from sgtool.geometry.camera import Camera
from sgtool.geometry.se3 import pose_from_quaternion_translation
from sgtool.render import render
from sgtool.render.bench_scene import BenchScene, random_test_scene
from sgtool.render.dense import render_dense
from sgtool.render.reference import render_reference

OUTPUTS = ("rgb", "depth", "silhouette", "features")


def _outputs_and_grads(fn, scene: BenchScene, seed: int = 1):
    scene.requires_grad_()
    out = fn(*scene.inputs())
    g = torch.Generator().manual_seed(seed)
    loss = 0.0
    for k in OUTPUTS:
        x = getattr(out, k)
        loss = loss + (x * torch.randn(x.shape, generator=g).to(x.device, x.dtype)).sum()
    leaves = [scene.means, scene.radii, scene.rgb, scene.opacity, scene.features, scene.w2c]
    grads = torch.autograd.grad(loss, leaves)
    return out, grads


@pytest.mark.parametrize(
    ("width", "height", "n", "seed", "budget"),
    [
        (37, 23, 300, 0, None),
        (50, 33, 500, 1, None),
        (16, 16, 120, 2, None),
        (50, 33, 500, 3, 2**16),  # many tiny chunks: the checkpointed multi-chunk path
        (1, 40, 30, 4, None),
    ],
)
def test_reference_matches_dense_values_and_gradients(width, height, n, seed, budget):
    scene = random_test_scene(n, width, height, features=5, seed=seed)

    def ref(*args):
        kw = {} if budget is None else {"chunk_budget_bytes": budget}
        return render_reference(*args, **kw)

    dense_out, dense_grads = _outputs_and_grads(render_dense, scene)
    ref_out, ref_grads = _outputs_and_grads(ref, random_test_scene(n, width, height, 5, seed=seed))
    assert ref_out.rgb.shape == (height, width, 3)
    assert ref_out.features.shape == (height, width, 5)
    assert float(dense_out.silhouette.detach().max()) > 0.5  # the scene actually covers pixels
    for k in OUTPUTS:
        torch.testing.assert_close(getattr(ref_out, k), getattr(dense_out, k), atol=1e-5, rtol=0)
    torch.testing.assert_close(ref_out.radii_px, dense_out.radii_px)
    assert torch.equal(ref_out.visible, dense_out.visible)
    for name, gr, gd in zip(("means", "radii", "rgb", "opacity", "features", "w2c"), ref_grads,
                            dense_grads, strict=True):  # fmt: skip
        scale = 1.0 + float(gd.abs().max())
        torch.testing.assert_close(gr, gd, atol=2e-6 * scale, rtol=1e-5, msg=name)


def test_gradcheck_float64_all_parameters_and_pose():
    # 4 Gaussians, opacities 0.45..0.8 (alpha at the 3-sigma rim stays above 1/255, never hits
    # the 0.99 clamp, transmittance stays far above 1e-4) and well separated depths
    cam = Camera(11, 9, 12.0, 13.0, 5.2, 3.9)
    p_cam = torch.tensor(
        [[0.0, 0.0, 2.0], [0.3, 0.1, 2.5], [-0.4, 0.2, 3.0], [0.1, -0.3, 3.6]], dtype=torch.float64
    )
    radii = torch.tensor([0.3, 0.25, 0.5, 0.4], dtype=torch.float64)
    rgb = torch.rand(4, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    opacity = torch.tensor([0.45, 0.6, 0.7, 0.8], dtype=torch.float64)
    feats = torch.randn(4, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    q0 = torch.tensor([0.99, 0.05, -0.08, 0.03], dtype=torch.float64)
    t0 = torch.tensor([0.05, -0.02, 0.1], dtype=torch.float64)
    w2c0 = pose_from_quaternion_translation(q0, t0)
    means = (p_cam - w2c0[:3, 3]) @ w2c0[:3, :3]  # world points that land at p_cam

    def f(means, radii, rgb, opacity, feats, q, t):
        out = render(means, radii, rgb, opacity, feats, cam, pose_from_quaternion_translation(q, t),
                     backend="reference")  # fmt: skip
        return out.rgb, out.depth, out.silhouette, out.features

    inputs = tuple(x.clone().requires_grad_() for x in (means, radii, rgb, opacity, feats, q0, t0))
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6, rtol=1e-4)


def test_empty_scene_renders_zeros():
    cam = Camera(20, 10, 20.0, 20.0, 9.5, 4.5)
    z = torch.zeros(0, 3)
    out = render(z, torch.zeros(0), z, torch.zeros(0), torch.zeros(0, 16), cam, torch.eye(4),
                 backend="reference")  # fmt: skip
    assert out.rgb.shape == (10, 20, 3) and out.features.shape == (10, 20, 16)
    for k in OUTPUTS:
        assert torch.count_nonzero(getattr(out, k)) == 0
    assert out.visible.shape == (0,) and out.radii_px.shape == (0,)


def test_gaussians_behind_camera_render_zeros_and_are_invisible():
    scene = random_test_scene(50, 24, 18, seed=5, behind=1.0).requires_grad_()
    out = render_reference(*scene.inputs())
    assert not out.visible.any()
    assert torch.count_nonzero(out.radii_px) == 0
    for k in OUTPUTS:
        assert torch.count_nonzero(getattr(out, k)) == 0
    # still differentiable (an optimiser step over an empty view must not crash); zero gradient
    (out.rgb.sum() + out.depth.sum()).backward()
    assert torch.count_nonzero(scene.means.grad) == 0


def _single(u: float, v: float, d: float, sigma_px: float, cam: Camera):
    mean = torch.tensor([[(u - cam.cx) * d / cam.fx, (v - cam.cy) * d / cam.fy, d]])
    return mean, torch.tensor([sigma_px * d / cam.fx])


def test_single_gaussian_centre_pixel_and_pixel_convention():
    cam = Camera(32, 24, 30.0, 30.0, 15.5, 11.5)
    mean, radius = _single(10.0, 7.0, 2.0, 1.5, cam)  # centre exactly on pixel (10, 7)
    colour = torch.tensor([[0.2, 0.5, 0.9]])
    op = 0.7
    out = render(mean, radius, colour, torch.tensor([op]), torch.tensor([[1.0, -2.0]]), cam,
                 torch.eye(4), backend="reference")  # fmt: skip
    torch.testing.assert_close(out.rgb[7, 10], op * colour[0])
    torch.testing.assert_close(out.depth[7, 10], torch.tensor(op * 2.0))
    torch.testing.assert_close(out.silhouette[7, 10], torch.tensor(op))
    torch.testing.assert_close(out.features[7, 10], torch.tensor([op, -2 * op]))
    # neighbours one pixel away: alpha = op * exp(-0.5 / sigma^2), symmetric around (10, 7)
    a1 = op * math.exp(-0.5 / 1.5**2)
    for vv, uu in ((7, 9), (7, 11), (6, 10), (8, 10)):
        torch.testing.assert_close(out.silhouette[vv, uu], torch.tensor(a1))
    # outside the 3-sigma ellipse (4.5 px > 3 * 1.5 px): nothing
    assert float(out.silhouette[7, 15]) == 0.0
    assert float(out.silhouette[7, 14]) > 0.0  # 4 px away: inside
    assert int(out.silhouette.argmax()) == 7 * 32 + 10
    assert bool(out.visible[0]) and float(out.radii_px[0]) == pytest.approx(4.5)


def test_two_gaussians_on_one_pixel_by_hand():
    cam = Camera(8, 8, 10.0, 10.0, 3.5, 3.5)
    m1, r1 = _single(3.0, 4.0, 1.5, 1.0, cam)  # in front
    m2, r2 = _single(3.5, 4.0, 2.5, 2.0, cam)  # behind
    means, radii = torch.cat([m2, m1]), torch.cat([r2, r1])  # input order != depth order
    c = torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    o = torch.tensor([0.6, 0.8])
    out = render(means, radii, c, o, None, cam, torch.eye(4), backend="reference")
    a1 = 0.8  # pixel (3, 4) is m1's centre
    a2 = 0.6 * math.exp(-0.5 * (0.5 / 2.0) ** 2)
    want = a1 * c[1] + a2 * (1 - a1) * c[0]
    torch.testing.assert_close(out.rgb[4, 3], want)
    torch.testing.assert_close(out.depth[4, 3], torch.tensor(a1 * 1.5 + a2 * (1 - a1) * 2.5))
    torch.testing.assert_close(out.silhouette[4, 3], torch.tensor(a1 + a2 * (1 - a1)))
    assert out.features.shape == (8, 8, 0)


def test_early_termination_gives_later_gaussians_zero_weight():
    # 8 Gaussians stacked on pixel (5, 5), alpha 0.95 each, depths 1..8 (input order shuffled).
    # Transmittance before each: 1, 0.05, 2.5e-3, 1.25e-4, then the 4th would leave 6.25e-6 < 1e-4:
    # compositing stops before it, so Gaussians 4..8 get weight 0.
    cam = Camera(12, 12, 10.0, 10.0, 5.5, 5.5)
    depths = [3.0, 1.0, 7.0, 2.0, 8.0, 4.0, 6.0, 5.0]
    ms, rs = zip(*(_single(5.0, 5.0, d, 2.0, cam) for d in depths), strict=True)
    n = len(depths)
    feats = torch.eye(n).requires_grad_()  # one-hot: the composited feature is the weight
    out = render(torch.cat(ms), torch.cat(rs), torch.rand(n, 3), torch.full((n,), 0.95), feats,
                 cam, torch.eye(4), backend="reference")  # fmt: skip
    by_depth = torch.tensor(depths).argsort()
    w = out.features[5, 5][by_depth]
    torch.testing.assert_close(w[:3], torch.tensor([0.95, 0.95 * 0.05, 0.95 * 0.0025]))
    assert torch.count_nonzero(w[3:]) == 0
    torch.testing.assert_close(out.silhouette[5, 5], torch.tensor(1 - 1.25e-4), atol=1e-6, rtol=0)
    out.features[5, 5].sum().backward()
    assert torch.count_nonzero(feats.grad[by_depth[3:]]) == 0
    assert torch.all(feats.grad[by_depth[:3]].sum(1) > 0)


def test_gaussian_straddling_the_border():
    cam = Camera(37, 23, 30.0, 30.0, 18.0, 11.0)
    mean, radius = _single(-1.0, 22.5, 2.0, 2.0, cam)  # centre outside the bottom-left corner
    out = render(mean, radius, torch.ones(1, 3), torch.tensor([0.9]), None, cam, torch.eye(4),
                 backend="reference")  # fmt: skip
    assert bool(out.visible[0])
    want = 0.9 * math.exp(-0.5 * (1.0**2 + 0.5**2) / 2.0**2)
    torch.testing.assert_close(out.silhouette[22, 0], torch.tensor(want))
    dense = render(mean, radius, torch.ones(1, 3), torch.tensor([0.9]), None, cam, torch.eye(4),
                   backend="dense")  # fmt: skip
    torch.testing.assert_close(out.silhouette, dense.silhouette, atol=1e-6, rtol=0)
    assert float(out.silhouette[:, 8:].abs().max()) == 0.0


def test_large_gaussians_over_many_tiles_and_float64():
    scene = random_test_scene(40, 70, 45, features=3, seed=7, sigma_px=(5.0, 20.0),
                              dtype=torch.float64)  # fmt: skip
    ref = render_reference(*scene.inputs())
    dense = render_dense(*scene.inputs())
    assert ref.rgb.dtype == torch.float64
    for k in OUTPUTS:
        torch.testing.assert_close(getattr(ref, k), getattr(dense, k), atol=1e-12, rtol=0)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_reference_on_cuda_matches_cpu():
    cpu = random_test_scene(400, 45, 29, seed=8)
    gpu = random_test_scene(400, 45, 29, seed=8, device="cuda")
    a, ga = _outputs_and_grads(render_reference, cpu)
    b, gb = _outputs_and_grads(render_reference, gpu)
    for k in OUTPUTS:
        torch.testing.assert_close(getattr(b, k).cpu(), getattr(a, k), atol=1e-5, rtol=0)
    for x, y in zip(ga, gb, strict=True):
        torch.testing.assert_close(y.cpu(), x, atol=1e-4 * (1 + float(x.abs().max())), rtol=1e-4)

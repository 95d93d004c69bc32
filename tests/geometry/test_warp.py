"""Tests for sgtool.geometry.warp: identity, known shifts, pixel convention, masks, gradients."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F  # noqa: N812

from sgtool.geometry.se3 import c2w_to_w2c, pose_from_quaternion_translation
from sgtool.geometry.warp import backproject, pixel_grid, pixel_to_grid, warp_to

H, W = 12, 16
FX = FY = 20.0


def _K(dtype=torch.float32) -> torch.Tensor:  # noqa: N802
    return torch.tensor([[FX, 0, (W - 1) / 2], [0, FY, (H - 1) / 2], [0, 0, 1]], dtype=dtype)


def _translation(tx=0.0, ty=0.0, tz=0.0, dtype=torch.float32) -> torch.Tensor:
    m = torch.eye(4, dtype=dtype)
    m[:3, 3] = torch.tensor([tx, ty, tz], dtype=dtype)
    return m


def _pose(axis_angle, t, dtype=torch.float64) -> torch.Tensor:
    a = torch.tensor(axis_angle, dtype=dtype)
    angle = a.norm()
    q = torch.cat([torch.cos(angle / 2)[None], torch.sin(angle / 2) * a / angle])
    return pose_from_quaternion_translation(q, torch.tensor(t, dtype=dtype))


def test_pixel_to_grid_matches_grid_sample_convention():
    # sampling at integer pixel centres must return the pixels exactly (align_corners=False)
    img = torch.rand(1, 2, H, W)
    grid = pixel_to_grid(pixel_grid(H, W), H, W)
    out = F.grid_sample(img, grid[None], mode="bilinear", align_corners=False)
    torch.testing.assert_close(out, img, atol=1e-6, rtol=0)
    # and half way between two centres gives their mean
    uv = torch.tensor([[[3.5, 4.0]]])
    val = F.grid_sample(img, pixel_to_grid(uv, H, W)[None], align_corners=False)[0, :, 0, 0]
    torch.testing.assert_close(val, 0.5 * (img[0, :, 4, 3] + img[0, :, 4, 4]))


def test_backproject_inverts_projection():
    depth = 1.0 + torch.rand(H, W)
    pts = backproject(depth, _K())
    u = FX * pts[..., 0] / pts[..., 2] + (W - 1) / 2
    v = FY * pts[..., 1] / pts[..., 2] + (H - 1) / 2
    torch.testing.assert_close(torch.stack([u, v], -1), pixel_grid(H, W), atol=1e-5, rtol=0)
    torch.testing.assert_close(pts[..., 2], depth)


def test_identity_when_source_equals_destination():
    img = torch.rand(H, W, 5)
    depth = 0.5 + torch.rand(H, W)
    pose = _pose([0.1, -0.2, 0.3], [0.5, 0.1, -0.3], dtype=torch.float32)
    out = warp_to(depth, img, _K(), pose, c2w_to_w2c(pose), target_depth=depth)
    assert out.valid.all()
    torch.testing.assert_close(out.warped, img, atol=1e-4, rtol=0)
    torch.testing.assert_close(out.projected_depth, depth, atol=1e-5, rtol=0)


@pytest.mark.parametrize("shift_px", [2.0, -3.0, 0.5])
def test_known_translation_shifts_pixels(shift_px):
    # fronto-parallel plane at d; destination camera moved by b along +x sees every point at
    # u' = u - fx * b / d, so warped[:, u] = target[:, u - shift]
    d = 2.0
    b = shift_px * d / FX
    img = torch.rand(H, W, 3)
    depth = torch.full((H, W), d)
    out = warp_to(depth, img, _K(), torch.eye(4), c2w_to_w2c(_translation(tx=b)),
                  target_depth=torch.full((H, W), d))  # fmt: skip
    u = torch.arange(W, dtype=torch.float32)
    expect_valid = ((u - shift_px) >= 0) & ((u - shift_px) <= W - 1)
    assert torch.equal(out.valid, expect_valid[None].expand(H, W))
    torch.testing.assert_close(out.uv[..., 0], (u - shift_px)[None].expand(H, W), atol=1e-4, rtol=0)
    cols = torch.nonzero(expect_valid).squeeze(1)
    if float(shift_px).is_integer():
        expected = img[:, cols - int(shift_px)]
    else:  # half a pixel: the mean of the two neighbouring columns
        lo = torch.floor(cols - shift_px).long()
        expected = 0.5 * (img[:, lo] + img[:, lo + 1])
    torch.testing.assert_close(out.warped[:, cols], expected, atol=1e-5, rtol=0)
    assert (out.warped[:, ~expect_valid] == 0).all()


def test_forward_motion_and_ramp_sampling():
    # a ramp image whose value is its own u coordinate samples back exactly the projected u;
    # points up to the edge tolerance outside the image are valid and sample the border
    # pixel (padding "border"), so the expected value is the projection clamped to the image
    ramp = pixel_grid(H, W)  # [H, W, 2] channels (u, v)
    depth = 1.0 + 0.5 * torch.rand(H, W, generator=torch.Generator().manual_seed(3))
    pose_dst = _pose([0.02, 0.03, -0.01], [0.03, -0.02, 0.2], dtype=torch.float32)
    out = warp_to(depth, ramp, _K(), torch.eye(4), c2w_to_w2c(pose_dst))
    assert out.valid.sum() > H * W // 3
    limit = torch.tensor([W - 1.0, H - 1.0])
    expect = torch.minimum(out.uv.clamp(min=0.0), limit)
    torch.testing.assert_close(out.warped[out.valid], expect[out.valid], atol=1e-4, rtol=0)
    # projected depth is the z of the moved point, computed independently here
    p = backproject(depth, _K()).reshape(-1, 3)
    p_dst = (torch.cat([p, torch.ones(len(p), 1)], 1) @ c2w_to_w2c(pose_dst).T)[:, 2]
    torch.testing.assert_close(out.projected_depth.reshape(-1), p_dst, atol=1e-5, rtol=0)


def test_occlusion_and_invalid_depth_are_masked():
    d = 2.0
    depth = torch.full((H, W), d)
    depth[0, 0] = 0.0  # invalid source depth
    target_depth = torch.full((H, W), d)
    target_depth[3:7, 4:9] = 1.0  # something in front in the destination view
    target_depth[10, 12] = 0.0  # hole in destination depth
    img = torch.rand(H, W, 3)
    out = warp_to(depth, img, _K(), torch.eye(4), torch.eye(4),
                  target_depth=target_depth, occlusion_threshold=0.1)  # fmt: skip
    expect = torch.ones(H, W, dtype=torch.bool)
    expect[0, 0] = False
    expect[3:7, 4:9] = False
    expect[10, 12] = False
    assert torch.equal(out.valid, expect)
    # a looser threshold accepts the 1 m disagreement
    loose = warp_to(depth, img, _K(), torch.eye(4), torch.eye(4),
                    target_depth=target_depth, occlusion_threshold=1.5)  # fmt: skip
    assert loose.valid[3:7, 4:9].all()
    # behind the destination camera -> invalid
    behind = warp_to(depth, img, _K(), torch.eye(4), c2w_to_w2c(_translation(tz=3.0)))
    assert not behind.valid.any()


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="src_depth"):
        warp_to(torch.ones(H, W, 1), torch.ones(H, W, 3), _K(), torch.eye(4), torch.eye(4))
    with pytest.raises(ValueError, match="target_depth"):
        warp_to(torch.ones(H, W), torch.ones(H, W, 3), _K(), torch.eye(4), torch.eye(4),
                target_depth=torch.ones(H, W + 1))  # fmt: skip


def test_gradients_match_finite_differences():
    torch.manual_seed(0)
    h, w = 5, 6
    K = torch.tensor([[6.0, 0, 2.5], [0, 6.0, 2.0], [0, 0, 1]], dtype=torch.float64)  # noqa: N806
    depth = (1.5 + torch.rand(h, w, dtype=torch.float64)).requires_grad_()
    target = torch.rand(h, w, 2, dtype=torch.float64, requires_grad=True)
    target_depth = (1.5 + torch.rand(h, w, dtype=torch.float64)).requires_grad_()
    # poses as (axis-angle, translation) vectors so gradcheck can perturb them freely
    src_vec = torch.tensor([0.02, -0.01, 0.03, 0.01, 0.02, -0.01], dtype=torch.float64,
                           requires_grad=True)  # fmt: skip
    dst_vec = torch.tensor([-0.01, 0.02, 0.01, 0.05, -0.03, 0.02], dtype=torch.float64,
                           requires_grad=True)  # fmt: skip

    def pose(vec):
        angle = vec[:3].norm()
        q = torch.cat([torch.cos(angle / 2)[None], torch.sin(angle / 2) * vec[:3] / angle])
        return pose_from_quaternion_translation(q, vec[3:])

    def fn(depth, target, target_depth, src_vec, dst_vec):
        out = warp_to(depth, target, K, pose(src_vec), c2w_to_w2c(pose(dst_vec)),
                      target_depth=target_depth, occlusion_threshold=10.0)  # fmt: skip
        return out.warped, out.projected_depth

    out = warp_to(depth, target, K, pose(src_vec), c2w_to_w2c(pose(dst_vec)))
    assert out.valid.sum() >= h * w // 2  # enough pixels in view for the check to mean something
    # no projected coordinate within 1e-3 px of a bilinear kink (integer position)
    frac = out.uv[out.valid].detach() - torch.round(out.uv[out.valid].detach())
    assert frac.abs().min() > 1e-3
    assert torch.autograd.gradcheck(
        fn, (depth, target, target_depth, src_vec, dst_vec), eps=1e-6, atol=1e-6
    )
    assert math.isfinite(float(out.warped.detach().sum()))

"""Projection of isotropic Gaussians into a pinhole camera (shared by the torch backends)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from sgtool.geometry.camera import Camera
from sgtool.render.types import POWER_MAX


@dataclass
class Projected:
    """Screen-space Gaussians. N Gaussians.

    Attributes:
        uv: [N, 2] centre in pixels (pixel (u, v) has its centre at (u, v)).
        depth: [N] camera z in metres.
        sigma: [N, 2] standard deviation in pixels along u and v: (fx r / d, fy r / d).
        radii_px: [N] 3-sigma footprint radius in pixels (max over u, v), 0 where culled.
        visible: [N] bool: depth >= near and the 3-sigma box overlaps the image.
    """

    uv: Tensor
    depth: Tensor
    sigma: Tensor
    radii_px: Tensor
    visible: Tensor


def camera_points(means: Tensor, w2c: Tensor) -> Tensor:
    """[N, 3] camera-frame points ``R m + t`` of world points ``means`` [N, 3], w2c [4, 4].

    Evaluated element by element in a fixed order, ``((R0 m0 + R1 m1) + R2 m2) + t`` per row
    (no matrix product, whose summation order and fused multiply-adds depend on the BLAS), so
    the native kernel reproduces it bit for bit.
    """
    m0, m1, m2 = means[:, 0], means[:, 1], means[:, 2]
    rows = [((w2c[k, 0] * m0 + w2c[k, 1] * m1) + w2c[k, 2] * m2) + w2c[k, 3] for k in range(3)]
    return torch.stack(rows, -1)


def project_gaussians(
    means: Tensor,  # [N, 3] world, metres
    radii: Tensor,  # [N] metres
    camera: Camera,
    w2c: Tensor,  # [4, 4]
    near: float = 0.01,
) -> Projected:
    """Project Gaussian centres and radii; differentiable in means, radii and w2c."""
    p_cam = camera_points(means, w2c)
    z = p_cam[:, 2]
    in_front = z >= near
    z_safe = torch.where(in_front, z, torch.ones_like(z))
    u = camera.fx * p_cam[:, 0] / z_safe + camera.cx
    v = camera.fy * p_cam[:, 1] / z_safe + camera.cy
    su = camera.fx * radii / z_safe
    sv = camera.fy * radii / z_safe
    ext = (2.0 * POWER_MAX) ** 0.5  # 3 sigma
    overlaps = (
        (u + ext * su >= -0.5)
        & (u - ext * su <= camera.width - 0.5)
        & (v + ext * sv >= -0.5)
        & (v - ext * sv <= camera.height - 0.5)
    )
    visible = in_front & overlaps & (radii > 0)
    radii_px = torch.where(visible, ext * torch.maximum(su, sv), torch.zeros_like(su))
    return Projected(
        uv=torch.stack([u, v], -1),
        depth=z,
        sigma=torch.stack([su, sv], -1),
        radii_px=radii_px.detach(),
        visible=visible,
    )


#: backends whose culling is exactly :func:`project_gaussians`' ``visible`` (a Gaussian they
#: cull gets no pixel and a zero gradient); gsplat culls by its own rules
CULLS_LIKE_PROJECTION = ("native", "reference", "dense")


@torch.no_grad()
def visible_in_any(
    means: Tensor,  # [N, 3] world, metres
    radii: Tensor,  # [N] metres
    camera: Camera,
    w2cs: list[Tensor],  # V [4, 4] world-to-camera
    near: float = 0.01,
) -> Tensor:
    """[N] bool: Gaussians that :func:`project_gaussians` keeps (in front of ``near`` and with
    a 3-sigma box overlapping the image) in at least one of the views ``w2cs``.

    Bitwise the culling of the native, reference and dense renderers (the same element-wise
    operations in the same order as :func:`project_gaussians`, evaluated for all V views at
    once on [V, N] tensors), so a Gaussian outside this mask adds nothing to any of these
    renders and gets an exact zero gradient from them."""
    n = means.shape[0]
    if not w2cs or n == 0:
        return torch.zeros(n, dtype=torch.bool, device=means.device)
    w = torch.stack([t.to(device=means.device, dtype=means.dtype) for t in w2cs])  # [V, 4, 4]
    m0, m1, m2 = (means[:, k].contiguous() for k in range(3))

    def row(k: int) -> Tensor:  # [V, N]: camera_points' ((R0 m0 + R1 m1) + R2 m2) + t
        c = w[:, k, :, None]
        r = c[:, 0] * m0
        r += c[:, 1] * m1
        r += c[:, 2] * m2
        r += c[:, 3]
        return r

    # project_gaussians' expressions, in place where a temporary is not needed again
    z = row(2)
    visible = z >= near
    z_safe = torch.where(visible, z, 1.0)
    ext = (2.0 * POWER_MAX) ** 0.5  # 3 sigma
    u = row(0).mul_(camera.fx).div_(z_safe).add_(camera.cx)  # fx x / z + cx
    su = ((camera.fx * radii) / z_safe).mul_(ext)  # ext * (fx r / z)
    visible &= (u + su) >= -0.5
    visible &= u.sub_(su) <= camera.width - 0.5
    v = row(1).mul_(camera.fy).div_(z_safe).add_(camera.cy)
    sv = ((camera.fy * radii) / z_safe).mul_(ext)
    visible &= (v + sv) >= -0.5
    visible &= v.sub_(sv) <= camera.height - 0.5
    return visible.any(0) & (radii > 0)

"""Gaussians from an RGB-D frame: one isotropic Gaussian per (sub-sampled) valid pixel."""

from __future__ import annotations

import torch
from torch import Tensor

from sgtool.geometry.camera import Camera
from sgtool.map.gaussian_map import GaussianMap


def backproject_pixels(
    depth: Tensor,  # [H, W] metres, 0 = invalid
    camera: Camera,
    c2w: Tensor,  # [4, 4]
    mask: Tensor | None = None,  # [H, W] bool, pixels to use
) -> tuple[Tensor, Tensor]:
    """World points [M, 3] and their flat pixel indices [M] of valid (masked) pixels."""
    h, w = depth.shape
    valid = depth > 0
    if mask is not None:
        valid = valid & mask
    idx = torch.nonzero(valid.reshape(-1)).squeeze(1)
    v = torch.div(idx, w, rounding_mode="floor").to(depth.dtype)
    u = (idx % w).to(depth.dtype)
    d = depth.reshape(-1)[idx]
    pc = torch.stack([(u - camera.cx) / camera.fx * d, (v - camera.cy) / camera.fy * d, d], -1)
    c2w = c2w.to(depth.dtype)
    return pc @ c2w[:3, :3].T + c2w[:3, 3], idx


def gaussians_from_frame(
    rgb: Tensor,  # [H, W, 3]
    depth: Tensor,  # [H, W] metres, 0 = invalid
    feature_target: Tensor,  # [H, W, F]
    camera: Camera,
    c2w: Tensor,  # [4, 4] camera-to-world of the frame
    mask: Tensor | None = None,  # [H, W] bool: only these pixels
    subsample: int = 1,
    opacity: float = 0.5,
    radius_factor: float = 1.0,
) -> GaussianMap:
    """One Gaussian per valid pixel (every ``subsample``-th row and column).

    Centre = the back-projected pixel; radius = radius_factor x depth / mean focal length (the
    footprint of one pixel, times ``subsample`` so sub-sampled Gaussians still cover the image);
    colour = the pixel's colour; embedding = the pixel's feature target; opacity = ``opacity``.
    """
    h, w = depth.shape
    m = torch.zeros(h, w, dtype=torch.bool, device=depth.device)
    m[::subsample, ::subsample] = True
    if mask is not None:
        m = m & mask
    means, idx = backproject_pixels(depth, camera, c2w, m)
    d = depth.reshape(-1)[idx]
    f = 0.5 * (camera.fx + camera.fy)
    radii = radius_factor * subsample * d / f
    return GaussianMap.from_points(
        means.float(),
        radii.float(),
        rgb.reshape(-1, 3)[idx].float(),
        feature_target.reshape(-1, feature_target.shape[-1])[idx].float(),
        opacity=opacity,
    )

"""Brute-force dense renderer: every pixel against every Gaussian.

O(pixels x Gaussians) memory -- only for tiny test scenes. It is the simplest possible
statement of the math contract in :mod:`sgtool.render.types` and the oracle the tiled
reference backend is tested against.
"""

from __future__ import annotations

import torch
from torch import Tensor

from sgtool.geometry.camera import Camera
from sgtool.render.projection import project_gaussians
from sgtool.render.types import ALPHA_MAX, ALPHA_MIN, POWER_MAX, T_MIN, RenderOutput


def render_dense(
    means: Tensor,  # [N, 3]
    radii: Tensor,  # [N]
    rgb: Tensor,  # [N, 3]
    opacity: Tensor,  # [N]
    features: Tensor,  # [N, F]
    camera: Camera,
    w2c: Tensor,  # [4, 4]
    near: float = 0.01,
) -> RenderOutput:
    H, W = camera.height, camera.width  # noqa: N806
    proj = project_gaussians(means, radii, camera, w2c, near)
    idx = torch.nonzero(proj.visible).squeeze(1)
    order = idx[torch.argsort(proj.depth[idx], stable=True)]
    uv, sig, d = proj.uv[order], proj.sigma[order], proj.depth[order]
    vs, us = torch.meshgrid(
        torch.arange(H, dtype=means.dtype, device=means.device),
        torch.arange(W, dtype=means.dtype, device=means.device),
        indexing="ij",
    )
    pix = torch.stack([us.reshape(-1), vs.reshape(-1)], -1)  # [P, 2]
    delta = (pix[:, None, :] - uv[None, :, :]) / sig[None, :, :]  # [P, M, 2]
    power = 0.5 * (delta**2).sum(-1)
    alpha = torch.clamp(opacity[order][None, :] * torch.exp(-power), max=ALPHA_MAX)
    alpha = torch.where((power <= POWER_MAX) & (alpha >= ALPHA_MIN), alpha, torch.zeros_like(alpha))
    t_incl = torch.cumprod(1.0 - alpha, dim=1)
    t_excl = torch.cat([torch.ones_like(t_incl[:, :1]), t_incl[:, :-1]], dim=1)
    keep = t_incl >= T_MIN
    weight = torch.where(keep, alpha * t_excl, torch.zeros_like(alpha))  # [P, M]
    out_rgb = weight @ rgb[order]
    out_feat = weight @ features[order]
    out_depth = weight @ d
    out_sil = weight.sum(1)
    F = features.shape[1]  # noqa: N806
    return RenderOutput(
        rgb=out_rgb.reshape(H, W, 3),
        depth=out_depth.reshape(H, W),
        silhouette=out_sil.reshape(H, W),
        features=out_feat.reshape(H, W, F),
        radii_px=proj.radii_px,
        visible=proj.visible,
    )

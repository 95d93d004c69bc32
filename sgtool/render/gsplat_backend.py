"""CUDA backend through gsplat's ``rasterization`` (optional extra ``sgtool[cuda]``).

Isotropic Gaussians are handed to gsplat as scales = radius repeated 3 times and identity
rotations; colours are rgb and the features in one [N, 3 + F] matrix, and ``render_mode="RGB+D"``
adds gsplat's accumulated (not normalised) depth, which is our ``sum_i d_i alpha_i T_i``.
The silhouette is gsplat's accumulated alpha.

Known differences from the contract in :mod:`sgtool.render.types` (so results match the
reference only approximately, and best for Gaussians near the optical axis):

- gsplat projects with the full EWA Jacobian, so off-axis footprints are slightly elliptical
  where ours use sigma = f r / d on both axes;
- gsplat clamps alpha at 0.999 (ours 0.99) and has no 3-sigma cut inside a Gaussian's tiles
  (ours drops pixels with power > 4.5);
- ``eps2d`` is set to 0 (gsplat's default 0.3 px^2 blur would widen small Gaussians).

``radii_px`` and ``visible`` come from :func:`sgtool.render.projection.project_gaussians`, so
they mean the same as for the other backends. Only float32 CUDA tensors are rendered (others
are cast). This backend is not exercised on CPU-only machines; see docs/native.md.
"""

from __future__ import annotations

import importlib.util
import logging

import torch
from torch import Tensor

from sgtool.errors import ConfigError
from sgtool.geometry.camera import Camera
from sgtool.render.projection import project_gaussians
from sgtool.render.types import RenderOutput

__all__ = ["is_available", "render_gsplat"]

log = logging.getLogger(__name__)


def is_available() -> bool:
    """True when CUDA is usable and gsplat is installed (gsplat is not imported here)."""
    try:
        return torch.cuda.is_available() and importlib.util.find_spec("gsplat") is not None
    except (ImportError, ValueError):
        return False


def render_gsplat(
    means: Tensor,  # [N, 3] world, metres
    radii: Tensor,  # [N] metres
    rgb: Tensor,  # [N, 3]
    opacity: Tensor,  # [N] in [0, 1]
    features: Tensor | None,  # [N, F]
    camera: Camera,
    w2c: Tensor,  # [4, 4] world-to-camera
    near: float = 0.01,
) -> RenderOutput:
    """Render through ``gsplat.rasterization`` on CUDA; arguments and outputs as
    :func:`sgtool.render.render` (differentiable in all of them, pose included).

    Raises:
        ConfigError: inputs are not CUDA tensors, or gsplat is not installed.
    """
    if means.device.type != "cuda":
        raise ConfigError(
            f"the gsplat backend needs CUDA tensors, got {means.device}; "
            "use backend='native' or 'reference' on the CPU"
        )
    try:
        from gsplat import rasterization
    except ImportError as exc:
        raise ConfigError(
            "backend='gsplat' needs gsplat; install it with `pip install sgtool[cuda]`"
        ) from exc
    dtype = means.dtype
    if features is None:
        features = means.new_zeros((means.shape[0], 0))
    means, radii, rgb, opacity, features, w2c = (
        t.float() for t in (means, radii, rgb, opacity, features, w2c)
    )
    n, f = means.shape[0], features.shape[1]
    H, W = camera.height, camera.width  # noqa: N806
    proj = project_gaussians(means, radii, camera, w2c, near)
    if n == 0:
        zeros = means.new_zeros((H, W, 4 + f)).to(dtype)
        return RenderOutput(
            zeros[..., :3], zeros[..., 3 + f], zeros[..., 3 + f], zeros[..., 3 : 3 + f],
            proj.radii_px.to(dtype), proj.visible,
        )  # fmt: skip
    # gsplat puts the centre of pixel (i, j) at (i + 0.5, j + 0.5); ours is at (i, j)
    K = torch.tensor(  # noqa: N806
        [[camera.fx, 0.0, camera.cx + 0.5], [0.0, camera.fy, camera.cy + 0.5], [0.0, 0.0, 1.0]],
        device=means.device,
    )
    quats = means.new_zeros((n, 4))
    quats[:, 0] = 1.0
    colors = torch.cat([rgb, features], 1)
    out, alphas, _meta = rasterization(
        means,
        quats,
        radii[:, None].expand(n, 3),
        opacity,
        colors,
        w2c[None],
        K[None],
        W,
        H,
        near_plane=near,
        eps2d=0.0,
        packed=False,
        render_mode="RGB+D",
    )
    img = out[0].to(dtype)  # [H, W, 3 + F + 1]
    return RenderOutput(
        rgb=img[..., :3],
        depth=img[..., 3 + f],
        silhouette=alphas[0, ..., 0].to(dtype),
        features=img[..., 3 : 3 + f],
        radii_px=proj.radii_px.to(dtype),
        visible=proj.visible,
    )

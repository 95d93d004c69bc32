"""Render result type and the constants every backend shares (the math contract)."""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

#: contributions with alpha below this are skipped
ALPHA_MIN = 1.0 / 255.0
#: alpha is clamped to at most this
ALPHA_MAX = 0.99
#: compositing of a pixel stops before the Gaussian that would bring transmittance below this
T_MIN = 1e-4
#: a Gaussian contributes only inside its 3-sigma ellipse: 0.5 * (du^2/su^2 + dv^2/sv^2) <= this
POWER_MAX = 4.5
#: tile size in pixels (the reference and native backends bin Gaussians into 16x16 tiles)
TILE = 16


@dataclass
class RenderOutput:
    """What ``render`` returns. H, W image size; F feature channels; N Gaussians.

    Attributes:
        rgb: [H, W, 3] composited colour (background 0).
        depth: [H, W] metres, sum_i d_i alpha_i T_i (not normalised by silhouette).
        silhouette: [H, W] accumulated opacity sum_i alpha_i T_i, in [0, 1].
        features: [H, W, F] composited embeddings (F = 0 when no features were given).
        radii_px: [N] 3-sigma footprint radius on screen in pixels, 0 where culled.
        visible: [N] bool, in front of the near plane and overlapping the image.
    """

    rgb: Tensor
    depth: Tensor
    silhouette: Tensor
    features: Tensor
    radii_px: Tensor
    visible: Tensor

"""Densification strategy: add Gaussians where the map does not explain the observation.

gsplat-style: a small dataclass with hyper-parameters as fields and one hook,
:meth:`DensifyStrategy.step_pre_mapping`, the mapper calls before optimising a frame. Its
defaults are those of the ``[densify]`` config section (:class:`sgtool.config.DensifyConfig`,
which builds it with :meth:`~sgtool.config.DensifyConfig.strategy`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from sgtool.config import DensifyConfig
from sgtool.geometry.camera import Camera
from sgtool.map.gaussian_map import GaussianMap
from sgtool.map.init import gaussians_from_frame

_DEFAULTS = DensifyConfig()


@dataclass
class DensifyStrategy:
    sil_threshold: float = _DEFAULTS.sil_threshold  # add where the rendered silhouette is below
    depth_error_factor: float = _DEFAULTS.depth_error_factor  # ... or rendered depth is behind
    # by > factor x median error
    subsample: int = _DEFAULTS.subsample  # every k-th candidate pixel along rows and columns
    init_opacity: float = _DEFAULTS.init_opacity  # opacity of new Gaussians
    radius_factor: float = _DEFAULTS.radius_factor  # radius = factor x depth / focal length

    def candidates(
        self,
        silhouette: Tensor,  # [H, W] rendered
        rendered_depth: Tensor,  # [H, W] rendered, metres
        depth: Tensor,  # [H, W] observed, metres, 0 = invalid
    ) -> Tensor:
        """[H, W] bool: valid-depth pixels with silhouette < threshold, or where the rendered
        depth lies behind the observed one by more than factor x the median depth error."""
        valid = depth > 0
        err = (rendered_depth - depth).abs()
        med = err[valid].median() if bool(valid.any()) else err.new_zeros(())
        behind = (rendered_depth > depth) & (err > self.depth_error_factor * med)
        return valid & ((silhouette < self.sil_threshold) | behind)

    @torch.no_grad()
    def step_pre_mapping(
        self,
        gmap: GaussianMap,
        silhouette: Tensor,  # [H, W]
        rendered_depth: Tensor,  # [H, W]
        rgb: Tensor,  # [H, W, 3]
        depth: Tensor,  # [H, W]
        feature_target: Tensor,  # [H, W, F]
        camera: Camera,
        c2w: Tensor,  # [4, 4]
    ) -> int:
        """Append new Gaussians at candidate pixels; returns how many were added."""
        mask = self.candidates(silhouette, rendered_depth, depth)
        if not bool(mask.any()):
            return 0
        new = gaussians_from_frame(
            rgb, depth, feature_target, camera, c2w, mask=mask, subsample=self.subsample,
            opacity=self.init_opacity, radius_factor=self.radius_factor,
        )  # fmt: skip
        gmap.append(new)
        return len(new)
